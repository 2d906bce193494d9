"""The shipped made-up town (sumo_nets/town.osm): exactly what town_osm.py writes, and a net with
what a real city brings once netconvert imports it (signals, bicycle-only and pedestrian-only ways)."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import sumolib

from risk_plugin.data.factory import FactoryConfig, build_factory
from sumo_nets.town_osm import ORIGIN_LAT, ORIGIN_LON, SIGNALS, STREETS, TOWN_OSM, town_osm_xml

NETS = Path(__file__).resolve().parents[2] / "sumo_nets"


@pytest.fixture(scope="module")
def town_net(tmp_path_factory) -> sumolib.net.Net:
    """The town imported the way ``risk-plugin factory --osm`` imports it (netconvert, osmBuild's options)."""
    out = tmp_path_factory.mktemp("town") / "nets"
    result = build_factory(out, FactoryConfig(nets=1, osm_file=str(TOWN_OSM), insert_until_s=10))
    assert result.built == ["osm-0000"] and result.rejected == {}
    return sumolib.net.readNet(str(out / "osm-0000" / "net.net.xml"), withInternal=True)


def test_shipped_town_is_what_the_script_writes():
    assert TOWN_OSM == NETS / "town.osm"
    assert TOWN_OSM.read_text() == town_osm_xml()
    assert town_osm_xml() == town_osm_xml()  # no clock, no randomness


def test_town_osm_nodes_and_ways_by_hand():
    root = ET.fromstring(town_osm_xml())
    nodes = {n.get("id"): n for n in root.findall("node")}
    ways = root.findall("way")
    points = {p for _, pts in STREETS for p in pts}
    assert len(nodes) == len(points) and len(ways) == len(STREETS) == 8
    # every way's node refs exist, and its tags are the ones written
    for way, (tags, pts) in zip(ways, STREETS, strict=True):
        refs = [nd.get("ref") for nd in way.findall("nd")]
        assert len(refs) == len(pts) and set(refs) <= set(nodes)
        assert {t.get("k"): t.get("v") for t in way.findall("tag")} == tags
    # the first node is (-300, 0) m: on the origin's latitude, 300 m west. 1 deg of longitude at
    # 52.5163 N is 111320 * cos(52.5163 deg) = 67742 m, so 300 m is 0.0044285 deg.
    first = nodes["1"]
    assert float(first.get("lat")) == pytest.approx(ORIGIN_LAT, abs=1e-7)
    assert float(first.get("lon")) == pytest.approx(ORIGIN_LON - 300 / 67742.0, abs=1e-6)
    assert float(first.get("lon")) == pytest.approx(13.3732714, abs=1e-6)
    # (0, 250) m, the secondary's north end: 250 / 111320 deg north of the origin
    north = [n for n in nodes.values() if float(n.get("lat")) == max(float(m.get("lat")) for m in nodes.values())]
    assert float(north[0].get("lat")) == pytest.approx(52.5163 + 250 / 111320, abs=1e-7)
    tagged = {n.get("id"): {t.get("k"): t.get("v") for t in n.findall("tag")} for n in nodes.values() if n.find("tag") is not None}
    assert sorted(v["highway"] for v in tagged.values()) == ["crossing", "traffic_signals", "traffic_signals"]
    assert len(SIGNALS) == 2


def test_netconvert_imports_signals_bicycle_lanes_and_sidewalks(town_net):
    net = town_net
    # the streets span x in [-300, 300] m and y in [-250, 250] m: netconvert's projection keeps metres
    (x0, y0), (x1, y1) = net.getBBoxXY()
    assert x1 - x0 == pytest.approx(600.0, abs=3.0) and y1 - y0 == pytest.approx(500.0, abs=3.0)
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    # the two signals at (0, 0) and (0, 150) m become the net's traffic lights, 150 m apart north-south
    lights = sorted((n for n in net.getNodes() if n.getType() == "traffic_light"), key=lambda n: n.getCoord()[1])
    assert len(lights) == 2 and len(net.getTrafficLights()) == 2
    (ax, ay), (bx, by) = (n.getCoord() for n in lights)
    assert math.hypot(ax - centre[0], ay - centre[1]) < 3.0  # the (0, 0) crossroads is the middle of the town
    assert math.hypot(bx - ax, by - ay) == pytest.approx(150.0, abs=1.0)
    assert by - ay == pytest.approx(150.0, abs=1.0)  # north of it (the UTM grid turns it by ~1.3 deg only)

    def classes(lane) -> frozenset[str]:
        return frozenset(c for c in ("passenger", "bus", "truck", "bicycle", "pedestrian") if lane.allows(c))

    normal = [e for e in net.getEdges(withInternal=False)]
    bicycle_only = [e for e in normal if all(classes(ln) == {"bicycle"} for ln in e.getLanes())]
    pedestrian_only = [e for e in normal if all(classes(ln) == {"pedestrian"} for ln in e.getLanes())]
    # the Radweg (cycleway from (-200, -60) to (0, -60)) both ways, and the Parkweg footway
    assert len(bicycle_only) == 2 and {e.getID().lstrip("-") for e in bicycle_only} == {"1006"}
    for e in bicycle_only:
        (fx, fy), (tx, ty) = e.getFromNode().getCoord(), e.getToNode().getCoord()
        assert abs(fx - tx) == pytest.approx(200.0, abs=3.0) and abs(fy - ty) < 6.0
        assert (fy + ty) / 2 - centre[1] == pytest.approx(-60.0, abs=4.0)
    assert [e.getID() for e in pedestrian_only] == ["1007"]
    (fx, fy), (tx, ty) = pedestrian_only[0].getFromNode().getCoord(), pedestrian_only[0].getToNode().getCoord()
    assert math.hypot(tx - fx, ty - fy) == pytest.approx(150.0, abs=2.0)  # (-100, 0) -> (-100, 150)
    # the primary (way 1000: lanes=4, cycleway=lane, sidewalk=both): per direction a sidewalk, a bicycle
    # lane and two lanes for motor traffic, on every piece of it
    primary = [e for e in normal if e.getID().lstrip("-").split("#")[0] == "1000"]
    assert len(primary) >= 2 and {e.getID()[0] == "-" for e in primary} == {True, False}
    for e in primary:
        assert [classes(ln) for ln in e.getLanes()] == [{"pedestrian"}, {"bicycle"},
                                                       {"passenger", "bus", "truck"}, {"passenger", "bus", "truck"}]
    # sidewalks were guessed on the other streets too, and walkingareas/crossings join them
    walkable = [e for e in normal if any("pedestrian" in classes(ln) for ln in e.getLanes())]
    assert len(walkable) > len(normal) / 2
    functions = {e.getFunction() for e in net.getEdges(withInternal=True)}
    assert {"crossing", "walkingarea"} <= functions
    # the Einbahnstrasse (way 1005) is one-way: no edge the other way
    assert any(e.getID().startswith("1005") for e in normal) and not any(e.getID().startswith("-1005") for e in normal)
