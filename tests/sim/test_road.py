"""The road sensor: right of way at the junction ahead from SUMO's link states, distances worked
out by hand on a stand-in simulation, then read from a real SUMO run of a priority T-junction."""
from __future__ import annotations

from pathlib import Path

import pytest

from risk_plugin.sim.road import ROAD_COLUMNS, ROAD_RANGE_M, Road, link_columns
from risk_plugin.sim.session import SessionConfig, SumoSession


def _link(state: str, *, foe: bool = False, open_: bool = True) -> tuple:
    # SUMO's (lane, hasPrio, isOpen, hasFoe, via, state, direction, length)
    return ("out_0", state in "GMO", open_, foe, ":j_0_0", state, "s", 10.0)


@pytest.mark.parametrize(("state", "column"), [
    ("M", "link_major"), ("G", "link_major"), ("O", "link_major"),
    ("m", "link_yield"), ("g", "link_yield"), ("o", "link_yield"), ("Z", "link_yield"),
    ("s", "link_stop"), ("w", "link_stop"), ("=", "link_stop"),
    ("r", "link_red"), ("R", "link_red"), ("u", "link_red"), ("y", "link_red"), ("Y", "link_red"),
])
def test_each_link_state_sets_exactly_its_right_of_way(state, column):
    cols = ROAD_COLUMNS[2:8]
    out = dict(zip(cols, link_columns(_link(state, foe=True, open_=False)).tolist(), strict=True))
    assert out == {**dict.fromkeys(cols[:4], 0.0), column: 1.0, "link_foe": 1.0, "link_open": 0.0}


def test_no_link_and_an_unknown_state_set_nothing():
    assert link_columns(None).tolist() == [0.0] * 6
    assert link_columns(_link("-", open_=True)).tolist() == [0, 0, 0, 0, 0, 1.0]  # a dead end: open, no rank


class _Vehicle:
    def __init__(self) -> None:
        self.lane, self.pos, self.route, self.at, self.tls = "aj_0", 30.0, ("aj", "jb"), 0, ()

    def getLaneID(self, vid): return self.lane
    def getLanePosition(self, vid): return self.pos
    def getRoute(self, vid): return self.route
    def getRouteIndex(self, vid): return self.at
    def getNextTLS(self, vid): return self.tls


class _Lane:
    """aj's right lane turns into jc only; its left lane goes on into jb (a minor road: must yield)."""

    links = {"aj_0": (("jc_0", False, True, False, ":j_0_0", "m", "r", 9.0),),
             "aj_1": (("jb_0", False, True, True, ":j_1_0", "m", "s", 12.0),
                      ("jb_1", False, True, True, ":j_1_1", "m", "s", 12.0)),
             "long_0": (("x_0", True, True, False, ":k_0_0", "M", "s", 5.0),)}

    def getLength(self, lane): return {"aj_0": 80.0, "aj_1": 80.0, "long_0": 250.0}[lane]
    def getLinks(self, lane): return self.links[lane]


class _Edge:
    def getLaneNumber(self, edge): return {"aj": 2, "long": 1}[edge]


class _Sim:
    def __init__(self) -> None:
        self.vehicle, self.lane, self.edge = _Vehicle(), _Lane(), _Edge()


def _read(road: Road, sim: _Sim) -> dict[str, float]:
    return dict(zip(ROAD_COLUMNS, road.read(sim, "ego").tolist(), strict=True))


def test_distances_and_the_link_kept_while_crossing():
    """30 m along an 80-m lane: 50 m to the junction. The right lane only turns off the route, so the
    link is the left lane's into the route's next edge (a minor road: must yield, a foe coming);
    inside the junction the distance is 0 and the link crossed is still the one approached; on the
    route's last edge nothing is ahead."""
    sim, road = _Sim(), Road()
    r = _read(road, sim)
    assert r == {"junction_dist_m": 50.0, "in_junction": 0.0, "link_major": 0.0, "link_yield": 1.0,
                 "link_stop": 0.0, "link_red": 0.0, "link_foe": 1.0, "link_open": 1.0, "signal_dist_m": ROAD_RANGE_M}
    sim.vehicle.route = ("aj", "jc")  # the same lane on a route that turns right: its own link
    assert (_read(road, sim)["link_foe"], _read(road, sim)["link_yield"]) == (0.0, 1.0)
    sim.vehicle.route = ("aj", "jb")
    _read(road, sim)
    sim.vehicle.lane = ":j_1_0"  # in the junction
    r = _read(road, sim)
    assert (r["junction_dist_m"], r["in_junction"], r["link_yield"], r["link_foe"]) == (0.0, 1.0, 1.0, 1.0)
    sim.vehicle.lane, sim.vehicle.pos, sim.vehicle.at = "aj_1", 79.0, 1  # the route's last edge
    r = _read(road, sim)
    assert r["junction_dist_m"] == ROAD_RANGE_M and sum(r[c] for c in ROAD_COLUMNS[1:8]) == 0.0
    sim.vehicle.lane = ":j_1_0"  # a junction entered without an approach seen
    assert sum(_read(road, sim)[c] for c in ROAD_COLUMNS[2:8]) == 0.0
    sim.vehicle.lane, sim.vehicle.pos, sim.vehicle.at = "aj_0", 30.0, 0
    sim.vehicle.route = ("aj", "elsewhere")  # no lane of aj leads there
    r = _read(road, sim)
    assert r["junction_dist_m"] == 50.0 and sum(r[c] for c in ROAD_COLUMNS[2:8]) == 0.0


def test_far_junctions_and_signals_are_capped_at_the_range():
    """10 m along a 250-m lane: 240 m to go, read as 100; a signal 42.5 m ahead reads 42.5, one
    180 m ahead as none (100)."""
    sim, road = _Sim(), Road()
    sim.vehicle.lane, sim.vehicle.pos, sim.vehicle.route = "long_0", 10.0, ("long", "x")
    sim.vehicle.tls = (("tl", 3, 42.5, "r"),)
    r = _read(road, sim)
    assert (r["junction_dist_m"], r["signal_dist_m"]) == (ROAD_RANGE_M, 42.5)
    sim.vehicle.tls = (("tl", 3, 180.0, "G"), ("tl2", 0, 400.0, "r"))
    assert _read(road, sim)["signal_dist_m"] == ROAD_RANGE_M


def _read_run(cfg, vehicles: tuple[str, ...], end_s: float) -> dict[str, list[tuple[float, float, dict]]]:
    seen: dict[str, list[tuple[float, float, dict]]] = {v: [] for v in vehicles}
    roads = {v: Road() for v in vehicles}
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=0)) as s:
        while s.time_s < end_s - 1e-9:
            s.step()
            here = set(s.sim.vehicle.getIDList())
            for v in vehicles:
                if v in here:
                    row = dict(zip(ROAD_COLUMNS, roads[v].read(s.sim, v).tolist(), strict=True))
                    seen[v].append((s.time_s, float(s.sim.vehicle.getSpeed(v)), row))
    return seen


def test_a_real_priority_junction_main_road_versus_side_road(tmp_path):
    """build_tiny_net's priority T-junction: p on the main road aj -> jb (13.9 m/s, 68.6 m from the
    junction at 0.05 s, so in it at 5 s) has right of way, m on the side road cj -> jb must yield. Between two 0.05-s steps at speed v the distance to the junction
    shrinks by v * 0.05 (to SUMO's Euler step); after the junction, on the route's last lane, nothing."""
    from tests.helpers import build_tiny_net

    flows = ('<vType id="car" speedDev="0"/>'
             '<vehicle id="p" type="car" depart="0" departPos="5" departSpeed="max"><route edges="aj jb"/></vehicle>'
             '<vehicle id="m" type="car" depart="0" departPos="5" departSpeed="max"><route edges="cj jb"/></vehicle>')
    seen = _read_run(build_tiny_net(tmp_path, flows=flows), ("p", "m"), end_s=20.0)
    for vid, rank in (("p", "link_major"), ("m", "link_yield")):
        rows = seen[vid]
        approach = [r for _, _, r in rows if r["in_junction"] == 0.0 and r["junction_dist_m"] < ROAD_RANGE_M]
        assert len(approach) > 20 and all(r[rank] == 1.0 for r in approach), vid
        crossing = [r for _, _, r in rows if r["in_junction"] == 1.0]
        assert crossing and all(r[rank] == 1.0 and r["junction_dist_m"] == 0.0 for r in crossing), vid
        after = [r for _, _, r in rows[rows.index(next(x for x in rows if x[2]["in_junction"] == 1.0)):]
                 if r["in_junction"] == 0.0]
        assert after and all(r["junction_dist_m"] == ROAD_RANGE_M for r in after), vid  # jb ends the route
        steps = 0
        for (_, _, a), (_, v_b, b) in zip(rows, rows[1:], strict=False):
            if a["in_junction"] == b["in_junction"] == 0.0 and b["junction_dist_m"] < a["junction_dist_m"] < 90:
                # SUMO's default (Euler) update moves a vehicle by its new speed times the step
                assert a["junction_dist_m"] - b["junction_dist_m"] == pytest.approx(v_b * 0.05, abs=1e-6)
                steps += 1
        assert steps > 20
        assert all(r["signal_dist_m"] == ROAD_RANGE_M for _, _, r in rows)  # no traffic light on this net
    # SUMO's foe and open flags are live: p, on the priority road, has no foe to respect and may always
    # enter; m has a foe while p comes (p enters the junction at 5 s), may not enter for a while as p
    # gets close, and has neither once p has passed (6.5 s)
    p_app = [r for _, _, r in seen["p"] if r["in_junction"] == 0.0 and r["junction_dist_m"] < ROAD_RANGE_M]
    assert all(r["link_foe"] == 0.0 and r["link_open"] == 1.0 for r in p_app)
    m_app = [(t, r) for t, _, r in seen["m"] if r["in_junction"] == 0.0 and r["junction_dist_m"] < ROAD_RANGE_M]
    assert all(r["link_foe"] == 1.0 for t, r in m_app if 0.5 <= t <= 6.0)
    assert any(r["link_open"] == 0.0 for t, r in m_app if t < 5.0)
    assert all(r["link_foe"] == 0.0 and r["link_open"] == 1.0 for t, r in m_app if t >= 6.5)


def test_a_real_traffic_light_reads_red_and_its_distance(tmp_path):
    """The same T-junction under a traffic light: on the approach the signal is the junction, so
    signal_dist_m equals junction_dist_m, and the side road's car sees red (and stops) at some point."""
    import subprocess

    from risk_plugin.sim.session import sumo_binary
    from tests.helpers import build_tiny_net

    flows = ('<vType id="car" speedDev="0"/>'
             '<flow id="m" type="car" begin="0" end="60" period="6" from="cj" to="jb" departSpeed="max"/>')
    cfg = build_tiny_net(tmp_path, flows=flows)
    nodes = tmp_path / "t.nod.xml"
    nodes.write_text(nodes.read_text().replace('type="priority"', 'type="traffic_light"'))
    subprocess.run([str(Path(sumo_binary(gui=False)).with_name("netconvert")), "-n", "t.nod.xml", "-e", "t.edg.xml",
                    "-o", "t.net.xml", "--no-turnarounds"], cwd=tmp_path, check=True, capture_output=True)
    seen = _read_run(cfg, ("m.0", "m.1", "m.2", "m.3", "m.4"), end_s=60.0)
    approach = [r for rows in seen.values() for _, _, r in rows if r["in_junction"] == 0.0
                and r["junction_dist_m"] < ROAD_RANGE_M]
    assert len(approach) > 100
    assert all(r["signal_dist_m"] == pytest.approx(r["junction_dist_m"], abs=1e-6) for r in approach)
    red = [r for r in approach if r["link_red"] == 1.0]
    green = [r for r in approach if r["link_major"] == 1.0 or r["link_yield"] == 1.0]
    assert red and green and len(red) + len(green) == len(approach)  # every approach frame has one signal state
    assert min(r["junction_dist_m"] for r in red) < 5.0  # a car waited at the stop line


def _positions(cfg, *, read) -> list[tuple]:
    """Every vehicle's position after every step of 60 s, reading ``read(sim, vid)`` for each first."""
    out = []
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=3)) as s:
        while s.time_s < 60.0 - 1e-9:
            s.step()
            ids = s.sim.vehicle.getIDList()
            for vid in ids:
                read(s.sim, vid)
            out.append(tuple((vid, s.sim.vehicle.getPosition(vid)) for vid in ids))
    return out


def test_reading_the_road_leaves_the_traffic_as_it_was(tmp_path):
    """Drivers that ignore foes at random (jmIgnoreFoeProb 0.5) draw from their random stream when a
    link is asked whether it is open for them. The road sensor asks no such question: a run read by
    it every step is the unread run, position for position. (``vehicle.getNextLinks`` fails this on
    this very run: the reason the sensor goes by the route and ``lane.getLinks``.)"""
    from tests.helpers import build_tiny_net

    flows = ('<vType id="careless" jmIgnoreFoeProb="0.5" jmIgnoreFoeSpeed="100" impatience="1" sigma="0.9"/>'
             '<flow id="ab" begin="0" end="60" period="3" from="aj" to="jb" departSpeed="max"/>'
             '<flow id="cb" type="careless" begin="1" end="60" period="4" from="cj" to="jb" departSpeed="max"/>'
             '<flow id="ca" type="careless" begin="2" end="60" period="5" from="cj" to="ja" departSpeed="max"/>')
    cfg = build_tiny_net(tmp_path, flows=flows)
    roads: dict[str, Road] = {}
    unread = _positions(cfg, read=lambda sim, vid: None)
    read = _positions(cfg, read=lambda sim, vid: roads.setdefault(vid, Road()).read(sim, vid))
    assert len(unread) == 1200 and sum(len(step) for step in unread) > 5000
    assert read == unread
