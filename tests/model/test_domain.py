"""The driving domain (risk_plugin/model/domain.py): scores worked out by hand, the block, the net's
junction types, a replay in real SUMO, and the served monitor around each vehicle."""
from __future__ import annotations

import gzip
import math
from types import SimpleNamespace

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.model.domain import (
    UNSEEN,
    DomainMonitor,
    DrivingDomain,
    domain_of,
    junction_types,
    replay_types,
)


def _domain(**kw):
    base = dict(junction_types=("priority", "traffic_light"), vclasses=("passenger",),
                ranges={"tau": (0.4, 1.0), "minGap": (2.5, 2.5), "jmIgnoreFoeProb": (0.0, 0.0)})
    return DrivingDomain(**{**base, **kw})


def test_a_vehicle_scores_its_distance_outside_each_range_in_tenths_of_its_magnitude():
    d = _domain()
    assert d.score_vehicle("passenger", {"tau": 0.7, "minGap": 2.5, "jmIgnoreFoeProb": 0.0}) == 0.0
    # tau 0.25: 0.15 below 0.4, in units of 0.1 * max(|0.4|, |1.0|) = 0.1 -> 1.5
    assert d.score_vehicle("passenger", {"tau": 0.25}) == pytest.approx(1.5)
    # minGap 0.5: 2.0 below 2.5, in units of 0.25 -> 8; the largest parameter decides
    assert d.score_vehicle("passenger", {"tau": 0.25, "minGap": 0.5}) == pytest.approx(8.0)
    # a range fitted at 0 alone has the floor 0.1 as its magnitude: 0.05 over -> 0.05 / 0.01 = 5
    assert d.score_vehicle("passenger", {"jmIgnoreFoeProb": 0.05}) == pytest.approx(5.0)
    # a tenth outside is exactly 1 (tau 1.1 over [0.4, 1.0])
    assert d.score_vehicle("passenger", {"tau": 1.1}) == pytest.approx(1.0)
    # NaN (a parameter its model lacks) and parameters the domain has no range of are not compared
    assert d.score_vehicle("passenger", {"tau": math.nan, "lcAssertive": 9.0}) == 0.0
    assert d.score_vehicle("bicycle", {"tau": 0.7}) == UNSEEN
    assert d.score_vehicle("bicycle", {"minGap": 0.5}) == pytest.approx(8.0)  # the larger of the two


def test_a_junction_type_the_fit_never_saw_is_unseen():
    d = _domain()
    assert d.score_junction("priority") == 0.0 and d.score_junction(None) == 0.0
    assert d.score_junction("allway_stop") == UNSEEN


def test_the_domain_of_vehicles_spans_their_ranges_and_classes():
    d = domain_of([("passenger", {"tau": 1.0, "minGap": 2.5}), ("passenger", {"tau": 0.4, "minGap": math.nan}),
                   ("bus", {"tau": 0.8, "minGap": 3.0})], ["priority", "dead_end", "priority"])
    assert d.ranges == {"tau": (0.4, 1.0), "minGap": (2.5, 3.0)}
    assert d.vclasses == ("bus", "passenger") and d.junction_types == ("dead_end", "priority")
    with pytest.raises(UserError, match="no vehicles"):
        domain_of([], ["priority"])


def test_the_block_round_trips_and_bad_blocks_are_one_line_errors():
    d = _domain()
    assert DrivingDomain.from_block(d.to_block()) == d
    bad = [("not a dict", "must be an object"), ({**d.to_block(), "radius": 5}, "radius is not a field"),
           ({**d.to_block(), "vclasses": "passenger"}, "vclasses must be a list"),
           ({**d.to_block(), "ranges": {"tau": [1.0, 0.4]}}, "lo <= hi"),
           ({**d.to_block(), "ranges": {"speed": [1, 2]}}, "not a parameter"),
           ({**d.to_block(), "ranges": {"tau": [1.0]}}, r"\[lo, hi\]"),
           ({**d.to_block(), "tolerance": 0}, "tolerance must be > 0"),
           ({**d.to_block(), "radius_m": "far"}, "radius_m must be a number")]
    for block, message in bad:
        with pytest.raises(UserError, match=message) as e:
            DrivingDomain.from_block(block)
        assert "\n" not in str(e.value)


def test_junction_types_of_a_net_plain_or_gzipped(tmp_path):
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path / "net")
    net = cfg.parent / "t.net.xml"
    types = junction_types(net)
    assert types["j"] == "priority" and set(types) == {"a", "b", "c", "j"}  # no internal junctions
    (tmp_path / "t.net.xml.gz").write_bytes(gzip.compress(net.read_bytes()))
    assert junction_types(tmp_path / "t.net.xml.gz") == types
    (tmp_path / "broken.net.xml").write_text("<net><junction id='x' type='priority'>")
    with pytest.raises(UserError, match="cannot read the junctions of net"):
        junction_types(tmp_path / "broken.net.xml")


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


def test_the_served_ood_is_the_larger_of_the_density_and_the_domain():
    from risk_plugin.model.familiarity import Familiarity, GaussianFit

    fit = GaussianFit(np.zeros(2), np.eye(2)[:1], np.ones(1), 1.0, 1.0)  # d2 = |x|^2
    fam = Familiarity({"fused": fit}, {"domain": _domain().to_block()})
    x = np.asarray([[0.5, 0.0], [2.0, 0.0], [0.0, 0.0]])
    assert fam.ood({"fused": x, "domain": np.asarray([0.0, 0.0, 3.0])}).tolist() == pytest.approx([0.25, 4.0, 3.0])
    with pytest.raises(UserError, match="domain features that these features lack"):
        fam.ood({"fused": x})
    assert Familiarity({"fused": fit}, {}).domain is None
