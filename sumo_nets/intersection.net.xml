<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-13T13:20:24.271811+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="intersection.nod.xml"/>
        <edge-files value="intersection.edg.xml"/>
    </input>

    <output>
        <output-file value="intersection.net.xml"/>
    </output>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

    <report>
        <no-warnings value="true"/>
    </report>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="150.00,150.00" convBoundary="0.00,0.00,300.00,300.00" origBoundary="-150.00,-150.00,150.00,150.00" projParameter="!"/>

    <edge id=":C_0" function="internal">
        <lane id=":C_0_0" index="0" speed="6.62" length="9.27" width="3.50" shape="148.25,157.50 147.89,154.98 146.81,153.19 145.02,152.11 142.50,151.75"/>
    </edge>
    <edge id=":C_1" function="internal">
        <lane id=":C_1_0" index="0" speed="13.89" length="15.00" width="3.50" shape="148.25,157.50 148.25,142.50"/>
    </edge>
    <edge id=":C_2" function="internal">
        <lane id=":C_2_0" index="0" speed="8.01" length="14.13" width="3.50" shape="148.25,157.50 149.08,154.22 151.24,151.24 154.22,149.08 157.50,148.25"/>
    </edge>
    <edge id=":C_3" function="internal">
        <lane id=":C_3_0" index="0" speed="6.62" length="9.27" width="3.50" shape="157.50,151.75 154.98,152.11 153.19,153.19 152.11,154.98 151.75,157.50"/>
    </edge>
    <edge id=":C_4" function="internal">
        <lane id=":C_4_0" index="0" speed="13.89" length="15.00" width="3.50" shape="157.50,151.75 142.50,151.75"/>
    </edge>
    <edge id=":C_5" function="internal">
        <lane id=":C_5_0" index="0" speed="8.01" length="4.50" width="3.50" shape="157.50,151.75 154.22,150.92 153.31,150.26"/>
    </edge>
    <edge id=":C_12" function="internal">
        <lane id=":C_12_0" index="0" speed="8.01" length="9.63" width="3.50" shape="153.31,150.26 151.24,148.76 149.08,145.78 148.25,142.50"/>
    </edge>
    <edge id=":C_6" function="internal">
        <lane id=":C_6_0" index="0" speed="6.62" length="9.27" width="3.50" shape="151.75,142.50 152.11,145.02 153.19,146.81 154.98,147.89 157.50,148.25"/>
    </edge>
    <edge id=":C_7" function="internal">
        <lane id=":C_7_0" index="0" speed="13.89" length="15.00" width="3.50" shape="151.75,142.50 151.75,157.50"/>
    </edge>
    <edge id=":C_8" function="internal">
        <lane id=":C_8_0" index="0" speed="8.01" length="14.13" width="3.50" shape="151.75,142.50 150.92,145.78 148.76,148.76 145.78,150.92 142.50,151.75"/>
    </edge>
    <edge id=":C_9" function="internal">
        <lane id=":C_9_0" index="0" speed="6.62" length="9.27" width="3.50" shape="142.50,148.25 145.02,147.89 146.81,146.81 147.89,145.02 148.25,142.50"/>
    </edge>
    <edge id=":C_10" function="internal">
        <lane id=":C_10_0" index="0" speed="13.89" length="15.00" width="3.50" shape="142.50,148.25 157.50,148.25"/>
    </edge>
    <edge id=":C_11" function="internal">
        <lane id=":C_11_0" index="0" speed="8.01" length="4.50" width="3.50" shape="142.50,148.25 145.78,149.08 146.69,149.74"/>
    </edge>
    <edge id=":C_13" function="internal">
        <lane id=":C_13_0" index="0" speed="8.01" length="9.63" width="3.50" shape="146.69,149.74 148.76,151.24 150.92,154.22 151.75,157.50"/>
    </edge>

    <edge id="C2E" from="C" to="E" priority="2">
        <lane id="C2E_0" index="0" speed="13.89" length="142.50" width="3.50" shape="157.50,148.25 300.00,148.25"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="1">
        <lane id="C2N_0" index="0" speed="13.89" length="142.50" width="3.50" shape="151.75,157.50 151.75,300.00"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="1">
        <lane id="C2S_0" index="0" speed="13.89" length="142.50" width="3.50" shape="148.25,142.50 148.25,0.00"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="2">
        <lane id="C2W_0" index="0" speed="13.89" length="142.50" width="3.50" shape="142.50,151.75 0.00,151.75"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="2">
        <lane id="E2C_0" index="0" speed="13.89" length="142.50" width="3.50" shape="300.00,151.75 157.50,151.75"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="1">
        <lane id="N2C_0" index="0" speed="13.89" length="142.50" width="3.50" shape="148.25,300.00 148.25,157.50"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="1">
        <lane id="S2C_0" index="0" speed="13.89" length="142.50" width="3.50" shape="151.75,0.00 151.75,142.50"/>
    </edge>
    <edge id="W2C" from="W" to="C" priority="2">
        <lane id="W2C_0" index="0" speed="13.89" length="142.50" width="3.50" shape="0.00,148.25 142.50,148.25"/>
    </edge>

    <junction id="C" type="priority" x="150.00" y="150.00" incLanes="N2C_0 E2C_0 S2C_0 W2C_0" intLanes=":C_0_0 :C_1_0 :C_2_0 :C_3_0 :C_4_0 :C_12_0 :C_6_0 :C_7_0 :C_8_0 :C_9_0 :C_10_0 :C_13_0" shape="146.50,157.50 153.50,157.50 153.94,155.28 154.50,154.50 155.28,153.94 156.28,153.61 157.50,153.50 157.50,146.50 155.28,146.06 154.50,145.50 153.94,144.72 153.61,143.72 153.50,142.50 146.50,142.50 146.06,144.72 145.50,145.50 144.72,146.06 143.72,146.39 142.50,146.50 142.50,153.50 144.72,153.94 145.50,154.50 146.06,155.28 146.39,156.28">
        <request index="0"  response="000000010000" foes="000100010000" cont="0"/>
        <request index="1"  response="111000110000" foes="111100110000" cont="0"/>
        <request index="2"  response="110011110000" foes="110011110000" cont="0"/>
        <request index="3"  response="000000000000" foes="100010000000" cont="0"/>
        <request index="4"  response="000000000000" foes="100110000111" cont="0"/>
        <request index="5"  response="011000000000" foes="011110000110" cont="1"/>
        <request index="6"  response="010000000000" foes="010000000100" cont="0"/>
        <request index="7"  response="110000111000" foes="110000111100" cont="0"/>
        <request index="8"  response="110000110011" foes="110000110011" cont="0"/>
        <request index="9"  response="000000000000" foes="000000100010" cont="0"/>
        <request index="10" response="000000000000" foes="000111100110" cont="0"/>
        <request index="11" response="000000011000" foes="000110011110" cont="1"/>
    </junction>
    <junction id="E" type="dead_end" x="300.00" y="150.00" incLanes="C2E_0" intLanes="" shape="300.00,150.00 300.00,146.50 300.00,150.00"/>
    <junction id="N" type="dead_end" x="150.00" y="300.00" incLanes="C2N_0" intLanes="" shape="150.00,300.00 153.50,300.00 150.00,300.00"/>
    <junction id="S" type="dead_end" x="150.00" y="0.00" incLanes="C2S_0" intLanes="" shape="150.00,0.00 146.50,0.00 150.00,0.00"/>
    <junction id="W" type="dead_end" x="0.00" y="150.00" incLanes="C2W_0" intLanes="" shape="0.00,150.00 0.00,153.50 0.00,150.00"/>

    <junction id=":C_12_0" type="internal" x="153.31" y="150.26" incLanes=":C_5_0 W2C_0" intLanes=":C_1_0 :C_2_0 :C_7_0 :C_8_0 :C_9_0 :C_10_0"/>
    <junction id=":C_13_0" type="internal" x="146.69" y="149.74" incLanes=":C_11_0 E2C_0" intLanes=":C_1_0 :C_2_0 :C_3_0 :C_4_0 :C_7_0 :C_8_0"/>

    <connection from="E2C" to="C2N" fromLane="0" toLane="0" via=":C_3_0" dir="r" state="M"/>
    <connection from="E2C" to="C2W" fromLane="0" toLane="0" via=":C_4_0" dir="s" state="M"/>
    <connection from="E2C" to="C2S" fromLane="0" toLane="0" via=":C_5_0" dir="l" state="m"/>
    <connection from="N2C" to="C2W" fromLane="0" toLane="0" via=":C_0_0" dir="r" state="m"/>
    <connection from="N2C" to="C2S" fromLane="0" toLane="0" via=":C_1_0" dir="s" state="m"/>
    <connection from="N2C" to="C2E" fromLane="0" toLane="0" via=":C_2_0" dir="l" state="m"/>
    <connection from="S2C" to="C2E" fromLane="0" toLane="0" via=":C_6_0" dir="r" state="m"/>
    <connection from="S2C" to="C2N" fromLane="0" toLane="0" via=":C_7_0" dir="s" state="m"/>
    <connection from="S2C" to="C2W" fromLane="0" toLane="0" via=":C_8_0" dir="l" state="m"/>
    <connection from="W2C" to="C2S" fromLane="0" toLane="0" via=":C_9_0" dir="r" state="M"/>
    <connection from="W2C" to="C2E" fromLane="0" toLane="0" via=":C_10_0" dir="s" state="M"/>
    <connection from="W2C" to="C2N" fromLane="0" toLane="0" via=":C_11_0" dir="l" state="m"/>

    <connection from=":C_0" to="C2W" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":C_1" to="C2S" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_2" to="C2E" fromLane="0" toLane="0" dir="l" state="M"/>
    <connection from=":C_3" to="C2N" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":C_4" to="C2W" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_5" to="C2S" fromLane="0" toLane="0" via=":C_12_0" dir="l" state="m"/>
    <connection from=":C_12" to="C2S" fromLane="0" toLane="0" dir="l" state="M"/>
    <connection from=":C_6" to="C2E" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":C_7" to="C2N" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_8" to="C2W" fromLane="0" toLane="0" dir="l" state="M"/>
    <connection from=":C_9" to="C2S" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":C_10" to="C2E" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_11" to="C2N" fromLane="0" toLane="0" via=":C_13_0" dir="l" state="m"/>
    <connection from=":C_13" to="C2N" fromLane="0" toLane="0" dir="l" state="M"/>

</net>
