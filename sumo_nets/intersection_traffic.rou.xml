<?xml version="1.0" encoding="UTF-8"?>
<!-- Ordinary traffic through the intersection: straight and turning flows on all four arms,
     about 1,100 vehicles per hour in all. Used by `risk-plugin bench step`, the long soak run
     and as an example of running the plugin on a .sumocfg. -->
<routes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/routes_file.xsd">
    <vType id="car" length="4.5" width="1.8" height="1.5" accel="2.6" decel="4.5" sigma="0.5" maxSpeed="13.89" color="0.2,0.4,0.9"/>
    <vType id="van" length="5.5" width="2.0" height="2.2" accel="2.0" decel="4.0" sigma="0.5" maxSpeed="12.5" color="0.9,0.9,0.9"/>
    <flow id="WE" type="car" begin="0" end="86400" vehsPerHour="240" from="W2C" to="C2E" departSpeed="max" departLane="best"/>
    <flow id="EW" type="car" begin="0" end="86400" vehsPerHour="240" from="E2C" to="C2W" departSpeed="max" departLane="best"/>
    <flow id="SN" type="van" begin="0" end="86400" vehsPerHour="150" from="S2C" to="C2N" departSpeed="max" departLane="best"/>
    <flow id="NS" type="car" begin="0" end="86400" vehsPerHour="150" from="N2C" to="C2S" departSpeed="max" departLane="best"/>
    <flow id="WN" type="car" begin="0" end="86400" vehsPerHour="90" from="W2C" to="C2N" departSpeed="max" departLane="best"/>
    <flow id="ES" type="van" begin="0" end="86400" vehsPerHour="90" from="E2C" to="C2S" departSpeed="max" departLane="best"/>
    <flow id="SW" type="car" begin="0" end="86400" vehsPerHour="70" from="S2C" to="C2W" departSpeed="max" departLane="best"/>
    <flow id="NE" type="car" begin="0" end="86400" vehsPerHour="70" from="N2C" to="C2E" departSpeed="max" departLane="best"/>
</routes>
