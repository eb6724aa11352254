<?xml version="1.0" encoding="UTF-8"?>
<!-- 100 m arms from the junction border (25 m from the centre); 3 lanes of 3.75 m per direction,
     spread to the right of the centre line; lane speed 12 m/s. SUMO lane 0 is the outer (right-turn) lane. -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="south_in"  from="S" to="C" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="0,-125 0,-25"/>
    <edge id="south_out" from="C" to="S" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="0,-25 0,-125"/>
    <edge id="north_in"  from="N" to="C" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="0,125 0,25"/>
    <edge id="north_out" from="C" to="N" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="0,25 0,125"/>
    <edge id="east_in"   from="E" to="C" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="125,0 25,0"/>
    <edge id="east_out"  from="C" to="E" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="25,0 125,0"/>
    <edge id="west_in"   from="W" to="C" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="-125,0 -25,0"/>
    <edge id="west_out"  from="C" to="W" numLanes="3" speed="12.0" width="3.75" priority="1" spreadType="right" shape="-25,0 -125,0"/>
</edges>
