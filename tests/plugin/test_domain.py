"""The driving domain read from SUMO (risk_plugin/plugin/domain.py): a replay in real SUMO, and the
served monitor around each vehicle, with distances and scores worked out by hand."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from risk_plugin.model.domain import UNSEEN, DrivingDomain
from risk_plugin.plugin.domain import DomainMonitor, replay_types


def _domain(**kw):
    base = dict(junction_types=("priority", "traffic_light"), vclasses=("passenger",),
                ranges={"tau": (0.4, 1.0), "minGap": (2.5, 2.5), "jmIgnoreFoeProb": (0.0, 0.0)})
    return DrivingDomain(**{**base, **kw})


def test_a_replay_reads_each_type_as_sumo_resolves_it(tmp_path):
    """The parameters a vType sets, and SUMO's passenger defaults for the ones it leaves out."""
    from tests.helpers import build_tiny_net

    flows = ('<vType id="tg" tau="0.25" minGap="0.5" accel="3.5" lcAssertive="5" jmIgnoreFoeProb="0.3"/>'
             '<flow id="ab" begin="0" end="30" period="4" from="aj" to="jb" type="tg"/>'
             '<flow id="ba" begin="1" end="30" period="5" from="bj" to="ja"/>')
    cfg = build_tiny_net(tmp_path / "net", flows=flows)
    types, junctions = replay_types(cfg, end_s=10.0)
    by_tau = {round(p["tau"], 3): (c, p) for c, p in types}
    assert set(by_tau) == {0.25, 1.0} and junctions == ["dead_end", "priority"]
    c, tg = by_tau[0.25]
    assert c == "passenger" and tg["minGap"] == 0.5 and tg["accel"] == 3.5 and tg["decel"] == 4.5
    assert tg["lcAssertive"] == 5.0 and tg["jmIgnoreFoeProb"] == pytest.approx(0.3)
    _, default = by_tau[1.0]  # SUMO's DEFAULT_VEHTYPE: Krauss, sigma 0.5, 2.6 / 4.5 m/s2, 2.5 m gap
    assert default["sigma"] == 0.5 and default["accel"] == 2.6 and default["minGap"] == 2.5
    assert default["jmIgnoreFoeProb"] == 0.0 and default["jmDriveAfterRedTime"] == -1.0


def _state(vid, x, y, type_id):
    return SimpleNamespace(vehicle_id=vid, centre_xy=(x, y), type_id=type_id)


class _FakeSim:
    """The TraCI calls the monitor makes, with each type's class and tau, and each vehicle's road."""

    def __init__(self, types, roads, to_junction):
        getters = {g: (lambda t, g=g: types[t][1].get(g, 1.0)) for g in
                   ("getTau", "getMinGap", "getAccel", "getDecel", "getImperfection", "getSpeedFactor",
                    "getSpeedDeviation", "getLength", "getWidth")}
        self.calls = 0

        def vclass(t):
            self.calls += 1
            return types[t][0]
        self.vehicletype = SimpleNamespace(getVehicleClass=vclass, getParameter=lambda t, k: "", **getters)
        self.vehicle = SimpleNamespace(getParameter=lambda v, k: "", getRoadID=lambda v: roads[v])
        self.edge = SimpleNamespace(getToJunction=lambda e: to_junction[e])


def test_the_monitor_scores_the_vehicles_within_its_radius_and_the_junction_ahead():
    d = _domain(ranges={"tau": (0.4, 1.0)}, radius_m=50.0)
    sim = _FakeSim({"car": ("passenger", {"getTau": 1.0}), "tg": ("passenger", {"getTau": 0.25}),
                    "bike": ("bicycle", {"getTau": 1.0})},
                   roads={"e0": "in", "e1": ":J2_3", "e2": "in"}, to_junction={"in": "J1"})
    monitor = DomainMonitor(d, sim, {"J1": "priority", "J2": "allway_stop"})
    states = [_state("e0", 0, 0, "car"), _state("t", 30, 40, "tg"),  # 50 m from e0: within
              _state("e1", 500, 0, "car"), _state("e2", 1000, 0, "car"), _state("b", 1000, 50.1, "bike")]
    # e0: the tailgater 50 m away scores 1.5; e1: alone, in an all-way stop; e2: the bicycle is 50.1 m off
    assert monitor.scores(["e0", "e1", "e2"], states).tolist() == pytest.approx([1.5, UNSEEN, 0.0])
    calls = sim.calls
    monitor.scores(["e0", "e1", "e2"], states)
    assert sim.calls == calls  # each type is read from SUMO once
    # without the net's junction types the junction is not checked
    assert DomainMonitor(d, sim).scores(["e1"], states).tolist() == [0.0]
    assert DomainMonitor(d, sim).scores(["e1"], []).tolist() == [0.0]
