<?xml version="1.0" encoding="UTF-8"?>
<!-- Each incoming lane carries one movement: inner lane left, middle straight, outer right; each reaches all 3 exit lanes. -->
<connections xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/connections_file.xsd">
    <connection from="south_in" to="west_out" fromLane="2" toLane="0"/>
    <connection from="south_in" to="west_out" fromLane="2" toLane="1"/>
    <connection from="south_in" to="west_out" fromLane="2" toLane="2"/>
    <connection from="south_in" to="north_out" fromLane="1" toLane="0"/>
    <connection from="south_in" to="north_out" fromLane="1" toLane="1"/>
    <connection from="south_in" to="north_out" fromLane="1" toLane="2"/>
    <connection from="south_in" to="east_out" fromLane="0" toLane="0"/>
    <connection from="south_in" to="east_out" fromLane="0" toLane="1"/>
    <connection from="south_in" to="east_out" fromLane="0" toLane="2"/>
    <connection from="east_in" to="south_out" fromLane="2" toLane="0"/>
    <connection from="east_in" to="south_out" fromLane="2" toLane="1"/>
    <connection from="east_in" to="south_out" fromLane="2" toLane="2"/>
    <connection from="east_in" to="west_out" fromLane="1" toLane="0"/>
    <connection from="east_in" to="west_out" fromLane="1" toLane="1"/>
    <connection from="east_in" to="west_out" fromLane="1" toLane="2"/>
    <connection from="east_in" to="north_out" fromLane="0" toLane="0"/>
    <connection from="east_in" to="north_out" fromLane="0" toLane="1"/>
    <connection from="east_in" to="north_out" fromLane="0" toLane="2"/>
    <connection from="north_in" to="east_out" fromLane="2" toLane="0"/>
    <connection from="north_in" to="east_out" fromLane="2" toLane="1"/>
    <connection from="north_in" to="east_out" fromLane="2" toLane="2"/>
    <connection from="north_in" to="south_out" fromLane="1" toLane="0"/>
    <connection from="north_in" to="south_out" fromLane="1" toLane="1"/>
    <connection from="north_in" to="south_out" fromLane="1" toLane="2"/>
    <connection from="north_in" to="west_out" fromLane="0" toLane="0"/>
    <connection from="north_in" to="west_out" fromLane="0" toLane="1"/>
    <connection from="north_in" to="west_out" fromLane="0" toLane="2"/>
    <connection from="west_in" to="north_out" fromLane="2" toLane="0"/>
    <connection from="west_in" to="north_out" fromLane="2" toLane="1"/>
    <connection from="west_in" to="north_out" fromLane="2" toLane="2"/>
    <connection from="west_in" to="east_out" fromLane="1" toLane="0"/>
    <connection from="west_in" to="east_out" fromLane="1" toLane="1"/>
    <connection from="west_in" to="east_out" fromLane="1" toLane="2"/>
    <connection from="west_in" to="south_out" fromLane="0" toLane="0"/>
    <connection from="west_in" to="south_out" fromLane="0" toLane="1"/>
    <connection from="west_in" to="south_out" fromLane="0" toLane="2"/>
</connections>
