<?xml version="1.0" encoding="UTF-8"?>
<!-- Two-way six-lane intersection, intersection frame: origin at the centre, x east, y north. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="C" x="0.0" y="0.0" type="traffic_light" tl="C"/>
    <node id="S" x="0.0" y="-125.0" type="dead_end"/>
    <node id="N" x="0.0" y="125.0" type="dead_end"/>
    <node id="E" x="125.0" y="0.0" type="dead_end"/>
    <node id="W" x="-125.0" y="0.0" type="dead_end"/>
</nodes>
