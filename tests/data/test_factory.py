"""The net-and-demand factory: a deterministic plan from (seed, index), real SUMO files, resume, refusals."""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.data import factory as factory_mod
from risk_plugin.data.factory import (
    FACTORY_JSON,
    JUNCTION_TYPES,
    NET_KINDS,
    FactoryConfig,
    build_factory,
    plan_nets,
    read_factory,
)
from risk_plugin.errors import FieldError, UserError
from tests.helpers import one_line_error, run_cli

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
