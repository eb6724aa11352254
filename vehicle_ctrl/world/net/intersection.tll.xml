<?xml version="1.0" encoding="UTF-8"?>
<!-- The authors' 4-phase program: 33 s green north-south, 3 s yellow, 33 s green east-west, 3 s yellow.
     Link order: north_in, east_in, south_in, west_in; per arm outer (right) lane first; left turns yield (g). -->
<tlLogics xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/tllogic_file.xsd">
    <tlLogic id="C" type="static" programID="0" offset="0">
        <phase duration="33" state="GGGGGGgggrrrrrrrrrGGGGGGgggrrrrrrrrr"/>
        <phase duration="3"  state="yyyyyyyyyrrrrrrrrryyyyyyyyyrrrrrrrrr"/>
        <phase duration="33" state="rrrrrrrrrGGGGGGgggrrrrrrrrrGGGGGGggg"/>
        <phase duration="3"  state="rrrrrrrrryyyyyyyyyrrrrrrrrryyyyyyyyy"/>
    </tlLogic>
</tlLogics>
