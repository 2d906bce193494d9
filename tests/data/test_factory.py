"""The net-and-demand factory: a deterministic plan from (seed, index), real SUMO files, resume, refusals."""
from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.config import from_mapping, to_dict
from risk_plugin.data import factory as factory_mod
from risk_plugin.data.factory import (
    CARELESS_STYLES,
    FACTORY_JSON,
    JUNCTION_TYPES,
    MIX_VCLASSES,
    NET_KINDS,
    FactoryConfig,
    build_factory,
    parse_vehicle_mix,
    plan_nets,
    read_factory,
    vtypes_xml,
)
from risk_plugin.errors import FieldError, UserError
from risk_plugin.sim.equip import SUMO_VCLASSES
from sumo_nets.town_osm import TOWN_OSM
from tests.helpers import one_line_error, run_cli

REPO = Path(__file__).resolve().parents[2]
NETS_DIR = REPO / "sumo_nets"

NET_FILES = ("net.net.xml", "vtypes.add.xml", "trips.rou.xml", "scenario.sumocfg", "spec.json")
# one net of every kind (kinds round-robin: grid-0000, spider-0001, random-0002, junction-0003)
SMALL = FactoryConfig(nets=4, seed=0, insert_until_s=20, careless_share=0.3)


@pytest.fixture(scope="module")
def small_factory(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("factory") / "nets"
    result = build_factory(out, SMALL)
    assert result.rejected == {}
    return out


def _gaps(angles_deg: list[float]) -> list[float]:
    """Circular differences between neighbouring arms (degrees), computed by hand."""
    a = sorted(angles_deg)
    return [a[i + 1] - a[i] for i in range(len(a) - 1)] + [360.0 - a[-1] + a[0]]


# -- the plan -----------------------------------------------------------------------------------
def test_plan_is_deterministic_prefix_stable_and_round_robin():
    cfg = FactoryConfig(nets=9, seed=7)
    specs = plan_nets(cfg)
    assert specs == plan_nets(FactoryConfig(nets=9, seed=7))
    assert [s.kind for s in specs] == [NET_KINDS[i % 4] for i in range(9)]
    assert [s.net_id for s in specs[:5]] == ["grid-0000", "spider-0001", "random-0002", "junction-0003", "grid-0004"]
    assert [s.index for s in specs] == list(range(9))
    # a bigger corpus keeps the nets of a smaller one: net i depends on (seed, i) alone
    assert plan_nets(FactoryConfig(nets=20, seed=7))[:9] == specs
    assert plan_nets(FactoryConfig(nets=3, seed=7)) == specs[:3]
    other = plan_nets(FactoryConfig(nets=9, seed=8))
    assert [s.kind for s in other] == [s.kind for s in specs]
    assert all(a.speed_mps != b.speed_mps and a.shape != b.shape for a, b in zip(other, specs, strict=True))
    assert len({s.seed for s in specs + other}) == 18  # SUMO tool seeds differ per net and corpus seed
    two = plan_nets(FactoryConfig(nets=6, seed=7, kinds=("junction", "grid")))
    assert [s.net_id for s in two] == ["junction-0000", "grid-0001", "junction-0002", "grid-0003",
                                       "junction-0004", "grid-0005"]
    # the draws of index i do not depend on the kinds' order: same junction type, lanes, speed, period
    assert [(s.junction_type, s.lanes, s.speed_mps, s.period_s) for s in two] == \
        [(s.junction_type, s.lanes, s.speed_mps, s.period_s) for s in specs[:6]]


def test_junction_arms_meet_at_45_to_135_degrees():
    arm_counts = {3: 0, 4: 0}
    off_right = 0
    for seed in range(60):
        for spec in plan_nets(FactoryConfig(nets=5, seed=seed, kinds=("junction",))):
            angles = spec.shape["angles_deg"]
            assert len(angles) in (3, 4) and all(0.0 <= a < 360.0 for a in angles)
            gaps = _gaps(angles)
            assert sum(gaps) == pytest.approx(360.0, abs=1e-9)
            top = 135.0 if len(angles) == 4 else 180.0
            assert all(45.0 - 2e-3 <= g <= top + 2e-3 for g in gaps), (seed, spec.net_id, angles, gaps)
            assert 150.0 <= spec.shape["arm_m"] <= 250.0
            arm_counts[len(angles)] += 1
            off_right += sum(abs(g - 90.0) > 15.0 for g in gaps)
    assert arm_counts[3] > 50 and arm_counts[4] > 50  # both shapes drawn (300 nets)
    assert off_right > 200  # not only right angles


def test_drawn_parameters_stay_in_the_configured_ranges():
    cfg = FactoryConfig(nets=60, seed=3, junction_types=("priority", "allway_stop"), lanes=(2, 3),
                        speed_kmh=(40.0, 50.0), period_s=(1.0, 1.5))
    specs = plan_nets(cfg)
    assert {s.junction_type for s in specs} == {"priority", "allway_stop"}
    assert {s.lanes for s in specs} == {2, 3}
    for s in specs:
        assert 40.0 / 3.6 - 5e-4 <= s.speed_mps <= 50.0 / 3.6 + 5e-4  # m/s, from km/h
        assert 1.0 <= s.period_s <= 1.5
        if s.kind == "grid":
            assert 2 <= s.shape["number"] <= 4 and 80.0 <= s.shape["length_m"] <= 200.0
        elif s.kind == "spider":
            assert 3 <= s.shape["arms"] <= 6 and 1 <= s.shape["circles"] <= 3 and 60 <= s.shape["radius_m"] <= 140
        elif s.kind == "random":
            assert 15 <= s.shape["iterations"] < 50
            assert 60 <= s.shape["min_distance_m"] <= 100 < 150 <= s.shape["max_distance_m"] <= 250
    speeds = [s.speed_mps * 3.6 for s in specs]
    assert min(speeds) < 42 and max(speeds) > 48  # drawn across the range, not a constant
    one = plan_nets(FactoryConfig(nets=10, seed=3, lanes=(2, 2), speed_kmh=(36.0, 36.0), period_s=(2.0, 2.0)))
    assert {(s.lanes, s.speed_mps, s.period_s) for s in one} == {(2, 10.0, 2.0)}
    assert {s.junction_type for s in plan_nets(FactoryConfig(nets=40, seed=1))} == set(JUNCTION_TYPES)


# -- the files ----------------------------------------------------------------------------------
def test_factory_builds_real_sumo_files(small_factory):
    import sumolib

    doc = json.loads((small_factory / FACTORY_JSON).read_text())
    assert doc["built"] == ["grid-0000", "spider-0001", "random-0002", "junction-0003"] and doc["rejected"] == {}
    assert doc["config"]["careless_share"] == 0.3 and doc["config"]["nets"] == 4
    assert read_factory(small_factory).built == doc["built"]
    assert sorted(p.name for p in small_factory.iterdir()) == sorted([FACTORY_JSON, *doc["built"]])  # no leftovers
    for spec in plan_nets(SMALL):
        d = small_factory / spec.net_id
        assert sorted(p.name for p in d.iterdir()) == sorted(NET_FILES)
        assert json.loads((d / "spec.json").read_text()) == json.loads(json.dumps(spec.to_json()))
        net = sumolib.net.readNet(str(d / "net.net.xml"))
        edges = net.getEdges()
        assert edges and {e.getLaneNumber() for e in edges} == {spec.lanes}
        assert {round(e.getSpeed(), 2) for e in edges} == {round(spec.speed_mps, 2)}
        assert spec.junction_type in {n.getType() for n in net.getNodes()}
        # demand: one trip every period_s until insert_until_s, over edges of this net, of the vType distribution
        trips = ET.parse(d / "trips.rou.xml").getroot().findall("trip")
        assert len(trips) >= 5
        edge_ids = {e.getID() for e in edges}
        departs = np.array([float(t.get("depart")) for t in trips])
        assert departs.min() >= 0 and departs.max() < SMALL.insert_until_s
        steps = departs / spec.period_s  # departures on the period's grid (randomTrips rounds to 0.01 s)
        np.testing.assert_allclose(steps, np.round(steps), atol=0.01 / spec.period_s + 1e-9)
        for t in trips:
            assert t.get("type") == "traffic" and t.get("from") in edge_ids and t.get("to") in edge_ids
        cfg_root = ET.parse(d / "scenario.sumocfg").getroot()
        assert float(cfg_root.find("time/end").get("value")) == SMALL.insert_until_s + 120
        assert cfg_root.find("processing/collision.action").get("value") == "warn"
        # the vType distribution: careless drivers with the configured share
        dist = ET.parse(d / "vtypes.add.xml").getroot().find("vTypeDistribution")
        assert dist.get("id") == "traffic"
        probs = {v.get("id"): float(v.get("probability")) for v in dist.findall("vType")}
        assert probs == {"normal": pytest.approx(0.7), "careless": pytest.approx(0.3)}
        careless = next(v for v in dist.findall("vType") if v.get("id") == "careless")
        assert float(careless.get("jmIgnoreFoeProb")) > 0 and float(careless.get("tau")) < 1.0


def test_junction_kind_centre_has_drawn_type_lanes_and_arms(tmp_path):
    import sumolib

    cfg = FactoryConfig(nets=8, seed=1, kinds=("junction",), insert_until_s=15)
    result = build_factory(tmp_path / "j", cfg)
    assert result.rejected == {} and len(result.built) == 8
    seen_types = set()
    for spec in plan_nets(cfg):
        net = sumolib.net.readNet(str(tmp_path / "j" / spec.net_id / "net.net.xml"))
        centre = net.getNode("C")
        arms = len(spec.shape["angles_deg"])
        assert centre.getType() == spec.junction_type
        seen_types.add(centre.getType())
        assert len(centre.getIncoming()) == len(centre.getOutgoing()) == arms
        for e in centre.getIncoming() + centre.getOutgoing():
            assert e.getLaneNumber() == spec.lanes
            assert e.getLength() == pytest.approx(spec.shape["arm_m"], rel=0.15)  # trimmed by the junction
        # the arms leave the centre in the drawn directions (SUMO's coordinates are shifted, not rotated)
        cx, cy = centre.getCoord()
        drawn = sorted(spec.shape["angles_deg"])
        built = sorted(math.degrees(math.atan2(n.getCoord()[1] - cy, n.getCoord()[0] - cx)) % 360.0
                       for n in (e.getToNode() for e in centre.getOutgoing()))
        np.testing.assert_allclose(built, drawn, atol=0.05)
    assert len(seen_types) >= 3  # several junction types drawn over 8 nets


def test_same_config_gives_byte_identical_files(small_factory, tmp_path):
    again = build_factory(tmp_path / "again", SMALL)
    assert again.built == read_factory(small_factory).built
    for net_id in again.built:
        for name in NET_FILES:
            assert (tmp_path / "again" / net_id / name).read_bytes() == (small_factory / net_id / name).read_bytes(), \
                (net_id, name)
    net_text = (small_factory / "grid-0000" / "net.net.xml").read_text()
    assert "generated on" not in net_text and str(small_factory) not in net_text


def test_resume_keeps_nets_refuses_other_config_and_skips_rejected(tmp_path, monkeypatch):
    cfg = FactoryConfig(nets=3, seed=2, kinds=("junction", "grid"), insert_until_s=15)
    out = tmp_path / "nets"
    real = factory_mod.call_tool

    def refuse_one(cmd, cwd, what):
        if "grid-0001" in what:
            raise UserError(f"{what} failed: Error: refused for the test")
        return real(cmd, cwd, what)

    monkeypatch.setattr(factory_mod, "call_tool", refuse_one)
    logged: list[str] = []
    first = build_factory(out, cfg, log=logged.append)
    assert first.built == ["junction-0000", "junction-0002"]
    assert list(first.rejected) == ["grid-0001"] and "refused for the test" in first.rejected["grid-0001"]
    assert len(logged) == 1 and "grid-0001" in logged[0]
    doc = json.loads((out / FACTORY_JSON).read_text())
    assert doc["built"] == first.built and doc["rejected"] == first.rejected
    assert sorted(p.name for p in out.iterdir()) == [FACTORY_JSON, "junction-0000", "junction-0002"]  # no half net
    assert [p.name for p in first.sumocfgs()] == ["scenario.sumocfg"] * 2

    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("junction-*/*")}
    monkeypatch.setattr(factory_mod, "call_tool", real)  # SUMO accepts it now: the resume builds only it
    second = build_factory(out, cfg)
    assert second.built == ["junction-0000", "grid-0001", "junction-0002"] and second.rejected == {}
    assert {p: p.stat().st_mtime_ns for p in out.glob("junction-*/*")} == mtimes  # kept, not rebuilt
    assert read_factory(out).built == second.built
    fresh = build_factory(tmp_path / "fresh", cfg)  # resumed equals uninterrupted
    for net_id in fresh.built:
        for name in NET_FILES:
            assert (out / net_id / name).read_bytes() == (tmp_path / "fresh" / net_id / name).read_bytes()

    with pytest.raises(UserError, match="another config.*differs in insert_until_s, seed"):
        build_factory(out, FactoryConfig(nets=3, seed=3, kinds=("junction", "grid"), insert_until_s=20))
    assert read_factory(out).built == second.built  # the refusal changed nothing
    with pytest.raises(UserError, match="another config.*differs in nets"):  # fewer nets would drop some
        build_factory(out, replace(cfg, nets=2))
    # more nets: the same first three, kept, and the fourth built
    said: list[str] = []
    grown = build_factory(out, replace(cfg, nets=4), log=said.append)
    assert grown.built == [*second.built, "grid-0003"] and said == [
        f"factory: extending {out} from 3 to 4 nets (the plan's first 3 are the same nets)"]
    assert {p: p.stat().st_mtime_ns for p in out.glob("junction-*/*")} == mtimes
    with pytest.raises(UserError, match="not found: build the factory first"):
        read_factory(tmp_path / "nowhere")


# -- SUMO runs it -------------------------------------------------------------------------------
def test_built_scenario_runs_in_libsumo_with_careless_drivers(small_factory):
    from risk_plugin.sim.session import SessionConfig, SumoSession

    cfg_path = small_factory / "grid-0000" / "scenario.sumocfg"
    trip_ids = {t.get("id") for t in ET.parse(cfg_path.parent / "trips.rou.xml").getroot().findall("trip")}
    types: dict[str, str] = {}
    with SumoSession(SessionConfig(sumocfg=str(cfg_path), seed=0)) as session:
        sim = session.sim
        while session.time_s < SMALL.insert_until_s + 5.0:
            session.step()
            for vid in sim.simulation.getDepartedIDList():
                types[vid] = str(sim.vehicle.getTypeID(vid))
        # the distribution's members are the vehicles' types, with their own parameters
        assert sim.vehicletype.getTau("careless") == pytest.approx(0.4)
        assert sim.vehicletype.getImperfection("careless") == pytest.approx(0.9)
        assert sim.vehicletype.getTau("normal") == pytest.approx(1.0)
    assert len(types) >= 0.7 * len(trip_ids) and set(types) <= trip_ids
    assert set(types.values()) == {"normal", "careless"}
    share = sum(t == "careless" for t in types.values()) / len(types)
    assert 0.05 <= share <= 0.6  # careless_share 0.3


# -- refusals -----------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "field"), [
    ({"kinds": ("hexagon",)}, "kinds"),
    ({"kinds": ()}, "kinds"),
    ({"kinds": ("grid", "grid")}, "kinds"),
    ({"junction_types": ("roundabout",)}, "junction_types"),
    ({"lanes": (3, 1)}, "lanes"),
    ({"lanes": (1, 5)}, "lanes"),
    ({"speed_kmh": (5.0, 50.0)}, "speed_kmh"),
    ({"period_s": (2.0, 1.0)}, "period_s"),
    ({"period_s": (1.0, math.inf)}, "period_s"),
    ({"careless_share": 1.5}, "careless_share"),
    ({"insert_until_s": 5.0}, "insert_until_s"),
    ({"nets": 0}, "nets"),
    ({"seed": -1}, "seed"),
])
def test_bad_factory_config_names_the_field(kwargs, field):
    with pytest.raises(FieldError) as info:
        FactoryConfig(**kwargs)
    assert info.value.field == field and info.value.owner == "FactoryConfig"
    assert str(info.value).startswith(f"FactoryConfig.{field} ")


def test_cli_factory_refusals_are_one_line(tmp_path):
    line = one_line_error(*run_cli(["factory", str(tmp_path / "out"), "--kinds", "hexagon"])[::2])
    assert "--kinds" in line and "hexagon" in line and "grid, spider, random, junction" in line
    assert not (tmp_path / "out").exists()
    line = one_line_error(*run_cli(["factory", str(tmp_path / "out"), "--junction-types", "roundabout"])[::2])
    assert "--junction-types" in line and "roundabout" in line
    rc, out, err = run_cli(["factory", str(tmp_path / "ok"), "--nets", "2", "--kinds", "junction",
                            "--insert-until", "12", "--seed", "4", "--json"])
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["built"] == 2 and doc["rejected"] == {}
    assert doc["sumocfgs"] == [str(tmp_path / "ok" / n / "scenario.sumocfg") for n in ("junction-0000", "junction-0001")]
    assert json.loads((tmp_path / "ok" / "junction-0000" / "spec.json").read_text()) == \
        plan_nets(FactoryConfig(nets=1, seed=4, kinds=("junction",), insert_until_s=12))[0].to_json()
    line = one_line_error(*run_cli(["factory", str(tmp_path / "ok"), "--nets", "2", "--kinds", "junction",
                                    "--insert-until", "20", "--seed", "4"])[::2])
    assert "another config" in line and "insert_until_s" in line


# -- your own net: an OSM extract or a .net.xml, a vehicle-class mix, pedestrians --------------
TOWN_MIX = (("bus", 0.1), ("truck", 0.1), ("bicycle", 0.15), ("motorcycle", 0.1))
TOWN = FactoryConfig(nets=1, seed=0, osm_file=str(TOWN_OSM), vehicle_mix=TOWN_MIX, pedestrian_period_s=3.0,
                     insert_until_s=60.0)
TOWN_ROUTES = ("trips.rou.xml", "trips_bus.rou.xml", "trips_truck.rou.xml", "trips_bicycle.rou.xml",
               "trips_motorcycle.rou.xml", "persons.rou.xml")
TOWN_FILES = ("net.net.xml", "vtypes.add.xml", "scenario.sumocfg", "spec.json", *TOWN_ROUTES)
# SUMO's own sizes of these vClasses (sumo.dlr.de/docs/Vehicle_Type_Parameter_Defaults.html): length, width
SUMO_SIZES = {"passenger": (5.0, 1.8), "bus": (12.0, 2.5), "truck": (7.1, 2.4), "bicycle": (1.6, 0.65),
              "motorcycle": (2.2, 0.9)}


@pytest.fixture(scope="module")
def town_factory(tmp_path_factory) -> Path:
    """The shipped town through the CLI: ``factory OUT --osm town.osm --vehicle-mix ... --pedestrian-period 3``."""
    out = tmp_path_factory.mktemp("town") / "nets"
    rc, stdout, err = run_cli(["factory", str(out), "--osm", str(TOWN_OSM), "--vehicle-mix",
                               "bus:0.1,truck:0.1, bicycle:0.15,motorcycle:0.1", "--pedestrian-period", "3",
                               "--nets", "1", "--seed", "0", "--insert-until", "60", "--json"])
    assert rc == 0, err
    assert json.loads(stdout)["sumocfgs"] == [str(out / "osm-0000" / "scenario.sumocfg")]
    return out


def _departs(path: Path, tag: str) -> tuple[list[ET.Element], np.ndarray]:
    items = ET.parse(path).getroot().findall(tag)
    return items, np.array([float(t.get("depart")) for t in items])


def test_osm_factory_builds_every_class_its_own_trips_and_persons(town_factory):
    import sumolib

    doc = json.loads((town_factory / FACTORY_JSON).read_text())
    assert doc["built"] == ["osm-0000"] and doc["rejected"] == {} and doc["kinds"] == {"osm-0000": "osm"}
    assert doc["config"] == to_dict(TOWN)  # the CLI's flags are this config
    d = town_factory / "osm-0000"
    assert sorted(p.name for p in d.iterdir()) == sorted(TOWN_FILES)
    assert sorted(p.name for p in town_factory.iterdir()) == [FACTORY_JSON, "osm-0000"]  # no .building left
    spec = json.loads((d / "spec.json").read_text())
    assert spec == plan_nets(TOWN)[0].to_json()
    assert spec["kind"] == "osm" and spec["net_id"] == "osm-0000"
    assert spec["shape"] == {"source": str(TOWN_OSM.resolve()),
                             "sha256": hashlib.sha256(TOWN_OSM.read_bytes()).hexdigest()}
    period = spec["period_s"]
    assert 0.8 <= period <= 2.5
    # the sumocfg loads every route file
    cfg_root = ET.parse(d / "scenario.sumocfg").getroot()
    assert cfg_root.find("input/route-files").get("value") == ",".join(TOWN_ROUTES)
    assert float(cfg_root.find("time/end").get("value")) == 60 + 120
    # one vType per mixed class, named after it; the careless share is among the passenger cars
    add = ET.parse(d / "vtypes.add.xml").getroot()
    assert {v.get("id"): v.get("vClass") for v in add.findall("vType")} == {c: c for c, _ in TOWN_MIX}
    probs = {v.get("id"): float(v.get("probability")) for v in add.find("vTypeDistribution").findall("vType")}
    assert probs == {"normal": pytest.approx(0.75), "careless": pytest.approx(0.25)}

    net = sumolib.net.readNet(str(d / "net.net.xml"))
    passenger = 1.0 - sum(s for _, s in TOWN_MIX)  # 0.55 of the departures are left to passenger cars
    assert passenger == pytest.approx(0.55)
    for name, vtype, share, prefix in [("trips.rou.xml", "traffic", passenger, ""),
                                       *((f"trips_{c}.rou.xml", c, s, f"{c}_") for c, s in TOWN_MIX)]:
        trips, departs = _departs(d / name, "trip")
        # class c departs every period / share: all classes together, one every period_s
        every = period / share
        assert 1 <= len(trips) <= len(np.arange(0.0, 60.0, every)), (name, len(trips))
        assert departs.min() >= 0 and departs.max() < 60
        steps = departs / every  # on that class's grid (randomTrips rounds departures to 0.01 s)
        np.testing.assert_allclose(steps, np.round(steps), atol=0.006 / every + 1e-9)
        vclass = "passenger" if vtype == "traffic" else vtype
        for t in trips:
            assert t.get("type") == vtype
            assert t.get("id").startswith(prefix) and t.get("id")[len(prefix):].isdigit()
            for end in (t.get("from"), t.get("to")):  # routed for its own class
                assert net.getEdge(end).allows(vclass), (name, end)
    ids = [t.get("id") for name in TOWN_ROUTES[:-1] for t in ET.parse(d / name).getroot().findall("trip")]
    assert len(ids) == len(set(ids))  # no two vehicles share an id across the files
    # the bus: every 2.4 / 0.1 = 24 s, so 3 departures (0, 24, 48 s) before 60 s
    _, bus_departs = _departs(d / "trips_bus.rou.xml", "trip")
    assert list(bus_departs) == pytest.approx([0.0, round(period / 0.1, 2), round(2 * period / 0.1, 2)], abs=0.011)
    # persons: one every 3 s (0, 3, ..., 57: 20 of them, fewer if a walk could not be routed)
    persons, departs = _departs(d / "persons.rou.xml", "person")
    assert 10 <= len(persons) <= 20
    np.testing.assert_allclose(departs / 3.0, np.round(departs / 3.0), atol=1e-9)
    for p in persons:
        assert p.get("id").startswith("ped_")
        walks = p.findall("walk")
        assert len(walks) == 1 and len(list(p)) == 1
        for end in (walks[0].get("from"), walks[0].get("to")):
            assert net.getEdge(end).allows("pedestrian")


def test_osm_factory_is_byte_identical_again_and_rebuilt_when_the_file_changes(town_factory, tmp_path):
    again = build_factory(tmp_path / "again", TOWN)  # the API, not the CLI: the same files
    assert again.built == ["osm-0000"] and again.rejected == {}
    for name in TOWN_FILES:
        data = (tmp_path / "again" / "osm-0000" / name).read_bytes()
        assert data == (town_factory / "osm-0000" / name).read_bytes(), name
        assert b"generated on" not in data and str(tmp_path).encode() not in data, name
    assert (tmp_path / "again" / FACTORY_JSON).read_bytes() == (town_factory / FACTORY_JSON).read_bytes()

    # a changed input file: same config (same path), but the net is rebuilt from the new bytes
    mine = tmp_path / "mine.osm"
    mine.write_text(TOWN_OSM.read_text())
    cfg = FactoryConfig(nets=1, osm_file=str(mine), insert_until_s=10)
    out = tmp_path / "mine"
    build_factory(out, cfg)
    spec = json.loads((out / "osm-0000" / "spec.json").read_text())
    assert spec["shape"]["sha256"] == hashlib.sha256(TOWN_OSM.read_bytes()).hexdigest()
    before = (out / "osm-0000" / "spec.json").stat().st_mtime_ns
    build_factory(out, cfg)  # unchanged: kept
    assert (out / "osm-0000" / "spec.json").stat().st_mtime_ns == before
    mine.write_text(TOWN_OSM.read_text().replace("Hauptstrasse", "Hauptstraße"))
    build_factory(out, cfg)
    spec = json.loads((out / "osm-0000" / "spec.json").read_text())
    assert spec["shape"]["sha256"] == hashlib.sha256(mine.read_bytes()).hexdigest() != \
        hashlib.sha256(TOWN_OSM.read_bytes()).hexdigest()


def test_osm_scenario_runs_in_libsumo_with_each_class_at_its_sumo_size_and_persons(town_factory):
    from risk_plugin.sim.session import PERSON_PREFIX, SessionConfig, SumoSession, snapshot_persons

    cfg_path = town_factory / "osm-0000" / "scenario.sumocfg"
    seen: dict[str, tuple[str, str, float, float]] = {}
    persons: dict[str, object] = {}
    with SumoSession(SessionConfig(sumocfg=str(cfg_path), seed=0)) as session:
        sim = session.sim
        while session.time_s < 30.0:
            session.step()
            for vid in sim.simulation.getDepartedIDList():
                seen[vid] = (str(sim.vehicle.getVehicleClass(vid)), str(sim.vehicle.getTypeID(vid)),
                             float(sim.vehicle.getLength(vid)), float(sim.vehicle.getWidth(vid)))
            walking = snapshot_persons(sim)
            assert len(walking) == len(sim.person.getIDList())  # nobody rides: every walking person is drawn
            for p in walking:
                pid = p.vehicle_id[len(PERSON_PREFIX):]
                assert p.vehicle_id.startswith(PERSON_PREFIX) and pid in sim.person.getIDList()
                assert (p.x_front_m, p.y_front_m) == pytest.approx(sim.person.getPosition(pid))
                assert 0.0 <= p.speed_mps < 2.5 and p.type_id == "DEFAULT_PEDTYPE"
                persons.setdefault(pid, p)
            assert not any(v.startswith(PERSON_PREFIX) for v in sim.vehicle.getIDList())
    classes = {c for c, *_ in seen.values()}
    assert classes == {"passenger", "bus", "truck", "bicycle", "motorcycle"}  # each departs at t = 0
    for vid, (vclass, vtype, length, width) in seen.items():
        if vclass == "passenger":
            assert vtype in ("normal", "careless") and vid.isdigit()
        else:
            assert vtype == vclass and vid.startswith(f"{vclass}_")
        assert (length, width) == pytest.approx(SUMO_SIZES[vclass]), vid
    size = {c: SUMO_SIZES[c] for c in classes}
    assert size["bus"][0] > size["truck"][0] > size["passenger"][0] > size["motorcycle"][0] > size["bicycle"][0]
    assert size["bicycle"][1] < size["motorcycle"][1] < size["passenger"][1]
    # persons departed every 3 s from t = 0: SUMO's pedestrian size (0.215 m long, 0.478 m wide, 1.719 m tall)
    assert len(persons) >= 5 and all(p.startswith("ped_") for p in persons)
    for p in persons.values():
        assert (p.length_m, p.width_m, p.height_m) == pytest.approx((0.215, 0.478, 1.719))


def test_user_net_file_gz_or_plain_is_kept_as_given(tmp_path):
    raw = (NETS_DIR / "intersection.net.xml").read_bytes()
    gz = tmp_path / "mine.net.xml.gz"
    gz.write_bytes(gzip.compress(raw, mtime=0))
    cfg = FactoryConfig(nets=2, seed=5, net_file=str(gz), vehicle_mix=(("bicycle", 0.2),), pedestrian_period_s=5.0,
                        insert_until_s=20)
    result = build_factory(tmp_path / "nets", cfg)
    assert result.built == ["net-0000", "net-0001"] and result.rejected == {}
    specs = plan_nets(cfg)
    assert [s.kind for s in specs] == ["net", "net"]
    assert specs[0].seed != specs[1].seed  # each scenario its own demand over the same net
    for spec in specs:
        d = tmp_path / "nets" / spec.net_id
        assert sorted(p.name for p in d.iterdir()) == sorted(
            ["net.net.xml", "vtypes.add.xml", "scenario.sumocfg", "spec.json", "trips.rou.xml",
             "trips_bicycle.rou.xml", "persons.rou.xml"])
        assert (d / "net.net.xml").read_bytes() == raw  # unzipped, not rewritten
        assert spec.shape == {"source": str(gz.resolve()), "sha256": hashlib.sha256(gz.read_bytes()).hexdigest()}
        assert json.loads((d / "spec.json").read_text()) == spec.to_json()
    first = [ET.parse(tmp_path / "nets" / s.net_id / "trips.rou.xml").getroot().findall("trip") for s in specs]
    assert [(t.get("from"), t.get("to")) for t in first[0]] != [(t.get("from"), t.get("to")) for t in first[1]]
    # a plain .net.xml gives the same net and demand (its digest differs, it is another file)
    plain = tmp_path / "mine.net.xml"
    plain.write_bytes(raw)
    other = build_factory(tmp_path / "plain", replace(cfg, net_file=str(plain), nets=1))
    for name in ("net.net.xml", "trips.rou.xml", "trips_bicycle.rou.xml", "persons.rou.xml", "vtypes.add.xml"):
        assert (tmp_path / "plain" / "net-0000" / name).read_bytes() == (tmp_path / "nets" / "net-0000" / name).read_bytes()
    assert other.built == ["net-0000"]
    # SUMO loads it: the bicycles and persons of the mix are on the road within seconds
    from risk_plugin.sim.session import SessionConfig, SumoSession

    with SumoSession(SessionConfig(sumocfg=str(result.sumocfgs()[0]), seed=0)) as session:
        vclasses, walkers = set(), 0
        while session.time_s < 8.0:
            session.step()
            vclasses |= {session.sim.vehicle.getVehicleClass(v) for v in session.sim.vehicle.getIDList()}
            walkers = max(walkers, session.sim.person.getIDCount())
    assert vclasses == {"passenger", "bicycle"} and walkers >= 1


# -- refusals of your own net and of the mix ----------------------------------------------------
def test_net_and_osm_exclude_each_other():
    with pytest.raises(FieldError) as info:
        FactoryConfig(net_file=str(NETS_DIR / "intersection.net.xml"), osm_file=str(TOWN_OSM))
    assert info.value.field == "net_file" and info.value.fields == ("net_file", "osm_file")
    assert str(info.value) == "FactoryConfig.net_file and FactoryConfig.osm_file exclude each other: give one net"


def test_user_net_missing_file_is_refused_and_a_relative_path_resolved(tmp_path):
    for name in ("net_file", "osm_file"):
        with pytest.raises(FieldError, match="not found") as info:
            FactoryConfig(**{name: str(tmp_path / "nowhere.xml")})
        assert info.value.field == name
    rel = FactoryConfig(osm_file=str(Path(os.path.relpath(TOWN_OSM))))
    assert rel.osm_file == str(TOWN_OSM.resolve()) and rel.user_net == rel.osm_file  # resolved once


@pytest.mark.parametrize(("mix", "words"), [
    ((("plane", 0.1),), ["unknown", "'plane'"]),
    ((("tram", 0.1),), ["'tram'", "bus, coach"]),  # a SUMO vClass, but not a road one a mix takes
    ((("passenger", 0.1),), ["'passenger'", "passenger cars are the rest"]),
    ((("bus", 0.5), ("truck", 0.5)), ["leave passenger cars a share"]),
    ((("bus", 0.6), ("truck", 0.3), ("bicycle", 0.2)), ["leave passenger cars a share"]),
    ((("bus", 0.0),), ["(0, 1)"]),
    ((("bus", -0.1),), ["(0, 1)"]),
    ((("bus", math.nan),), ["(0, 1)"]),
    ((("bus", 0.1), ("bus", 0.2)), ["twice"]),
])
def test_bad_vehicle_mix_is_refused(mix, words):
    with pytest.raises(FieldError) as info:
        FactoryConfig(vehicle_mix=mix)
    assert info.value.field == "vehicle_mix"
    for w in words:
        assert w in str(info.value)


def test_parse_vehicle_mix_by_hand():
    assert parse_vehicle_mix("bus:0.05,bicycle:0.1") == (("bus", 0.05), ("bicycle", 0.1))
    assert parse_vehicle_mix(" bus : 0.05 , ,truck:1e-1,") == (("bus", 0.05), ("truck", 0.1))
    assert parse_vehicle_mix("") == ()
    for bad in ("bus", "bus0.05", "bus:", "bus:x", "bus:0.1,truck"):
        with pytest.raises(UserError, match="is not CLASS:SHARE"):
            parse_vehicle_mix(bad)
    assert FactoryConfig(vehicle_mix=parse_vehicle_mix("bus:0.05,bicycle:0.1")).vehicle_mix == \
        (("bus", 0.05), ("bicycle", 0.1))
    assert set(MIX_VCLASSES) <= set(SUMO_VCLASSES) and "passenger" not in MIX_VCLASSES
    for bad in (0.0, -1.0, math.inf, 5000.0):
        with pytest.raises(FieldError) as info:
            FactoryConfig(pedestrian_period_s=bad)
        assert info.value.field == "pedestrian_period_s"


def _bad_inputs(tmp_path: Path) -> dict[str, Path]:
    files = {"garbage.osm": "hello\n", "open.osm": '<osm version="0.6"><node id="1" lat="52" lon="13">',
             "empty.osm": '<osm version="0.6"></osm>\n', "broken.net.xml": "<net><edge id=",
             "routes.net.xml": "<routes/>\n"}
    out = {}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        out[name] = tmp_path / name
    (tmp_path / "cut.net.xml.gz").write_bytes(gzip.compress((NETS_DIR / "intersection.net.xml").read_bytes())[:40])
    out["cut.net.xml.gz"] = tmp_path / "cut.net.xml.gz"
    return out


@pytest.mark.parametrize(("argv", "words"), [
    (["--osm", "{garbage.osm}"], ["netconvert", "garbage.osm"]),
    (["--osm", "{open.osm}"], ["netconvert", "open.osm"]),
    (["--osm", "{empty.osm}", "--nets", "3"], ["netconvert", "empty.osm"]),  # the first net's failure, not 3 skips
    (["--net", "{broken.net.xml}"], ["malformed", "{broken.net.xml}"]),
    (["--net", "{routes.net.xml}"], ["not a SUMO net", "{routes.net.xml}"]),
    (["--net", "{cut.net.xml.gz}"], ["not a readable gzip", "{cut.net.xml.gz}"]),
    (["--osm", "{missing.osm}"], ["--osm", "not found"]),
    (["--net", "{missing.osm}"], ["--net", "not found"]),
    (["--osm", "{town}", "--net", "{intersection}"], ["--net", "--osm", "exclude each other"]),
    (["--osm", "{town}", "--vehicle-mix", "plane:0.1"], ["--vehicle-mix", "plane"]),
    (["--osm", "{town}", "--vehicle-mix", "tram:0.1"], ["--vehicle-mix", "tram"]),
    (["--osm", "{town}", "--vehicle-mix", "bus:0.6,truck:0.4"], ["--vehicle-mix", "passenger cars a share"]),
    (["--osm", "{town}", "--vehicle-mix", "bus0.1"], ["--vehicle-mix", "'bus0.1'", "CLASS:SHARE"]),
    (["--osm", "{town}", "--vehicle-mix", "bus:lots"], ["--vehicle-mix", "'bus:lots'"]),
    (["--osm", "{town}", "--pedestrian-period", "0"], ["--pedestrian-period", "0.05"]),
])
def test_cli_user_net_refusals_are_one_line_and_leave_nothing_half_written(tmp_path, argv, words):
    files = {**_bad_inputs(tmp_path), "missing.osm": tmp_path / "missing.osm", "town": TOWN_OSM,
             "intersection": NETS_DIR / "intersection.net.xml"}

    def fill(text: str) -> str:
        for key, path in files.items():
            text = text.replace("{" + key + "}", str(path))
        return text

    out = tmp_path / "out"
    line = one_line_error(*run_cli(["factory", str(out), "--insert-until", "10", *map(fill, argv)])[::2])
    for w in words:
        assert fill(w) in line, line
    assert ".building" not in line  # the user's file is named, not our copy of it
    assert not out.exists() or list(out.iterdir()) == []  # no factory.json, no .<id>.building folder


def test_generate_and_traffic_eval_take_the_user_net_flags(tmp_path):
    missing = str(tmp_path / "missing.osm")
    line = one_line_error(*run_cli(["generate", "--out", str(tmp_path / "g"), "--vehicle-mix", "bus:0.1"])[::2])
    assert "--vehicle-mix" in line and "--factory-nets" in line
    line = one_line_error(*run_cli(["generate", "--out", str(tmp_path / "g"), "--factory-osm", str(TOWN_OSM)])[::2])
    assert "--factory-osm" in line and "--factory-nets" in line
    line = one_line_error(*run_cli(["generate", "--out", str(tmp_path / "g"), "--factory-nets", "1",
                                    "--factory-osm", missing])[::2])
    assert "--factory-osm" in line and "not found" in line
    line = one_line_error(*run_cli(["generate", "--out", str(tmp_path / "g"), "--factory-nets", "1",
                                    "--factory-net", str(TOWN_OSM), "--vehicle-mix", "tram:0.1"])[::2])
    assert "--vehicle-mix" in line and "tram" in line
    line = one_line_error(*run_cli(["traffic-eval", "--out", str(tmp_path / "te"), "--osm", missing])[::2])
    assert "--osm" in line and "not found" in line
    line = one_line_error(*run_cli(["traffic-eval", "--out", str(tmp_path / "te"), "--osm", str(TOWN_OSM),
                                    "--vehicle-mix", "bus:2"])[::2])
    assert "--vehicle-mix" in line
    assert not (tmp_path / "g").exists() and not (tmp_path / "te").exists()


# -- old configs and generated factories are unchanged ------------------------------------------
OLD_FACTORY_KEYS = {"nets", "seed", "kinds", "junction_types", "insert_until_s", "period_s", "speed_kmh", "lanes",
                    "careless_share"}


def test_to_dict_leaves_the_new_fields_out_at_their_defaults():
    assert set(to_dict(FactoryConfig())) == OLD_FACTORY_KEYS
    assert set(to_dict(SMALL)) == OLD_FACTORY_KEYS
    assert set(FactoryConfig.ADDED_AT_DEFAULT) == {"net_file", "osm_file", "vehicle_mix", "pedestrian_period_s",
                                                   "careless_style"}
    d = to_dict(FactoryConfig(careless_style="tailgate"))
    assert set(d) == OLD_FACTORY_KEYS | {"careless_style"} and d["careless_style"] == "tailgate"
    # each one appears once it is set, and only it
    d = to_dict(FactoryConfig(vehicle_mix=(("bus", 0.05),)))
    assert set(d) == OLD_FACTORY_KEYS | {"vehicle_mix"} and d["vehicle_mix"] == [["bus", 0.05]]
    d = to_dict(FactoryConfig(pedestrian_period_s=4.0))
    assert set(d) == OLD_FACTORY_KEYS | {"pedestrian_period_s"} and d["pedestrian_period_s"] == 4.0
    d = to_dict(FactoryConfig(net_file=str(NETS_DIR / "intersection.net.xml")))
    assert set(d) == OLD_FACTORY_KEYS | {"net_file"} and d["net_file"] == str((NETS_DIR / "intersection.net.xml").resolve())
    d = to_dict(TOWN)
    assert set(d) == OLD_FACTORY_KEYS | {"osm_file", "vehicle_mix", "pedestrian_period_s"}
    # and a saved config reads back to the same config (lists become tuples again)
    assert from_mapping(FactoryConfig, d) == TOWN and to_dict(from_mapping(FactoryConfig, d)) == d
    # other dataclasses are as before: every field, nested ones too
    from risk_plugin.judge.traffic_eval import TrafficEvalConfig

    ev = to_dict(TrafficEvalConfig(factory=FactoryConfig()))
    assert set(ev["factory"]) == OLD_FACTORY_KEYS
    assert set(ev) == {f.name for f in dataclasses.fields(TrafficEvalConfig)} - set(TrafficEvalConfig.ADDED_AT_DEFAULT)
    plugin_type = type(TrafficEvalConfig().plugin)
    assert set(ev["plugin"]) == {f.name for f in dataclasses.fields(plugin_type)} - set(plugin_type.ADDED_AT_DEFAULT)


def test_saved_factory_configs_of_the_shipped_models_keep_their_bytes():
    """The calibrations of the shipped models name the factories they were fitted on: each reads
    back to a config whose to_dict is that saved dict (so their comparisons still match)."""
    saved = []

    def find(o):
        if isinstance(o, dict):
            if "careless_share" in o and "insert_until_s" in o:
                saved.append({k: v for k, v in o.items() if k != "dir"})
            for v in o.values():
                find(v)
        elif isinstance(o, list):
            for v in o:
                find(v)

    for name in ("shipped_model", "traffic48_model"):
        find(json.loads((REPO / "risk_plugin" / "model" / name / "model.json").read_text()))
    assert len(saved) >= 4
    for d in saved:
        assert json.dumps(to_dict(from_mapping(FactoryConfig, d))) == json.dumps(d)


# the plan of FactoryConfig(nets=12, seed=0) as factory.py drew it before own nets existed (sha256 of
# its sorted-keys JSON): a default factory keeps its nets
PLAN_12_SEED_0_SHA256 = "d5b46381d5d0b26f0a16352c023adf931e960239c8721fe04e252530211d9015"
OLD_SUMOCFG_360 = (
    '<configuration>\n  <input><net-file value="net.net.xml"/><additional-files value="vtypes.add.xml"/>'
    '<route-files value="trips.rou.xml"/></input>\n  <time><end value="360"/></time>\n  <processing>'
    '<ignore-route-errors value="true"/><collision.action value="warn"/><collision.check-junctions value="true"/>'
    '<time-to-teleport value="60"/></processing>\n  <report><no-warnings value="true"/><no-step-log value="true"/>'
    '</report>\n</configuration>\n')


def test_generated_factories_are_unchanged():
    specs = plan_nets(FactoryConfig(nets=12, seed=0))
    plan = json.dumps([s.to_json() for s in specs], sort_keys=True)
    assert hashlib.sha256(plan.encode()).hexdigest() == PLAN_12_SEED_0_SHA256
    shape_keys = {"grid": {"number", "length_m"}, "spider": {"arms", "circles", "radius_m"},
                  "random": {"iterations", "min_distance_m", "max_distance_m"}, "junction": {"angles_deg", "arm_m"}}
    for s in specs:
        assert set(s.shape) == shape_keys[s.kind] and s.net_id.startswith(f"{s.kind}-")
    assert factory_mod.sumocfg_xml(360.0) == OLD_SUMOCFG_360
    assert factory_mod.demand_files(FactoryConfig()) == ("trips.rou.xml",)
    vtypes = ET.fromstring(factory_mod.vtypes_xml(0.25))
    assert [v.get("id") for v in vtypes.iter("vType")] == ["normal", "careless"]
    assert factory_mod.vtypes_xml(0.25) == factory_mod.vtypes_xml(0.25, ())


def test_small_factory_json_and_sumocfgs_have_no_new_keys_or_files(small_factory):
    doc = json.loads((small_factory / FACTORY_JSON).read_text())
    assert set(doc["config"]) == OLD_FACTORY_KEYS
    for net_id in doc["built"]:
        text = (small_factory / net_id / "scenario.sumocfg").read_text()
        assert text == factory_mod.sumocfg_xml(SMALL.insert_until_s + 120.0)
        assert ET.fromstring(text).find("input/route-files").get("value") == "trips.rou.xml"
        assert len(ET.fromstring((small_factory / net_id / "vtypes.add.xml").read_text()).findall("vType")) == 0


def test_careless_styles_by_hand():
    from risk_plugin.data.factory import vtypes_xml

    # the default is byte for byte the careless vType every factory, corpus and model was built with
    assert ('<vType id="careless" vClass="passenger" sigma="0.9" tau="0.4" impatience="1.0" speedFactor="1.15" '
            'speedDev="0.1" jmIgnoreFoeProb="0.8" jmIgnoreFoeSpeed="100" jmIgnoreJunctionFoeProb="0.8" '
            'jmDriveAfterRedTime="3" jmDriveAfterYellowTime="3" jmTimegapMinor="0" color="1,0.3,0" '
            'probability="0.25"/>') in vtypes_xml(0.25)
    tail = vtypes_xml(0.25, style="tailgate")
    # tailgaters keep every right of way (no junction-model overrides) but follow at 0.25 s and 0.5 m
    assert 'tau="0.25"' in tail and 'minGap="0.5"' in tail and 'speedFactor="1.3"' in tail
    assert "jmIgnore" not in tail and "jmDriveAfterRed" not in tail
    with pytest.raises(FieldError, match="careless_style"):
        FactoryConfig(careless_style="reckless")


# -- several careless styles share the careless drivers -----------------------------------------
def test_several_careless_styles_split_the_share_evenly():
    config = FactoryConfig(careless_share=0.3, careless_style=" ignore_foes , tailgate")
    assert config.careless_style == "ignore_foes,tailgate"  # normalised, so a saved config reads back the same
    root = ET.fromstring(vtypes_xml(config.careless_share, (), config.careless_style))
    types = {v.get("id"): v for v in root.find("vTypeDistribution").findall("vType")}
    assert {k: float(v.get("probability")) for k, v in types.items()} == {
        "normal": pytest.approx(0.7), "careless_ignore_foes": pytest.approx(0.15),
        "careless_tailgate": pytest.approx(0.15)}
    # each keeps its own style's parameters
    assert types["careless_ignore_foes"].get("jmIgnoreFoeProb") == "0.8"
    assert types["careless_tailgate"].get("tau") == "0.25" and "jmIgnoreFoeProb" not in types["careless_tailgate"].attrib
    # one style keeps the id every older net holds
    one = ET.fromstring(vtypes_xml(0.25, (), "tailgate")).find("vTypeDistribution")
    assert [v.get("id") for v in one.findall("vType")] == ["normal", "careless"]
    assert set(CARELESS_STYLES) == {"ignore_foes", "tailgate"}


@pytest.mark.parametrize("style", ["", "foo", "tailgate,tailgate", "ignore_foes,,foo"])
def test_a_bad_careless_style_is_named(style):
    with pytest.raises(FieldError, match="careless_style"):
        FactoryConfig(careless_style=style)
