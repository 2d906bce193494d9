"""The conflict sensor: crossing points of polylines and the most pressing foe worked out by hand,
then distances, times and right of way read from real SUMO runs of an orthogonal crossing."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.sim.conflict import (
    CONFLICT_COLUMNS,
    ConflictConfig,
    ConflictMap,
    conflict_row,
    polyline_crossing,
)
from risk_plugin.sim.session import SessionConfig, SumoSession


def test_polyline_crossings_by_hand():
    # straight across: 5 m along each
    assert polyline_crossing([(0, 0), (10, 0)], [(5, -5), (5, 5)]) == pytest.approx((5.0, 5.0))
    # a path that bends left meets a straight one 4 + 2 m along, 4 m along the other
    assert polyline_crossing([(0, 0), (4, 0), (4, 4)], [(0, 2), (8, 2)]) == pytest.approx((6.0, 4.0))
    # crossing twice: the first point along the first path counts
    assert polyline_crossing([(0, 0), (10, 0)], [(8, -1), (8, 1), (2, 1), (2, -1)])[0] == pytest.approx(2.0)
    # two paths that end 0.2 m apart merge there: at both ends
    assert polyline_crossing([(0, 0), (10, 0)], [(10, -5), (10.2, 0)]) == pytest.approx((10.0, np.hypot(0.2, 5)))
    assert polyline_crossing([(0, 0), (10, 0)], [(0, 3), (10, 3)]) is None  # side by side
    assert polyline_crossing([(0, 0), (10, 0)], [(11, -5), (11, 5)]) is None  # would cross beyond the end


def test_the_most_pressing_foe_by_hand():
    """Ego 20 m from entering and 25 m from leaving at 10 m/s: in the area from 2 s to 2.5 s. Foe A,
    30 and 35 m at 10 m/s: from 3 s to 3.5 s, a gap of 3 - 2.5 = 0.5 s. Foe B waits (at rest): it
    never comes within the 10-s horizon, gap 10 - 2.5 = 7.5 s. Foe C, 5 and 12 m at 5 m/s: in the
    area from 1 s to 2.4 s, overlapping the ego's by 0.4 s: gap max(2 - 2.4, 1 - 2.5) = -0.4 s, the
    most pressing; two of the three overlap within 1 s."""
    cfg = ConflictConfig()
    foes = [(30.0, 35.0, 10.0, False, True), (8.0, 13.0, 0.0, True, False), (5.0, 12.0, 5.0, True, False)]
    row = dict(zip(CONFLICT_COLUMNS, conflict_row(20.0, 25.0, 10.0, foes, cfg).tolist(), strict=True))
    assert row == pytest.approx({"conflict_gap_s": -0.4, "conflict_ego_time_s": 2.0, "conflict_foe_time_s": 1.0,
                                 "conflict_ego_dist_m": 20.0, "conflict_foe_dist_m": 5.0,
                                 "conflict_foe_speed_mps": 5.0, "conflict_ego_yields": 1.0,
                                 "conflict_foe_yields": 0.0, "conflict_count": 2.0})
    # per-foe ego distances (one conflict point per foe), and foe A alone
    row = conflict_row(np.array([20.0]), np.array([25.0]), 10.0, foes[:1], cfg)
    assert row.tolist() == pytest.approx([0.5, 2.0, 3.0, 20.0, 30.0, 10.0, 0.0, 1.0, 1.0])
    # nobody, and a foe neither reaches within the horizon: nothing to time
    nothing = [10.0, 10.0, 10.0, 100.0, 100.0, 0.0, 0.0, 0.0, 0.0]
    assert conflict_row(0.0, 0.0, 0.0, [], cfg).tolist() == nothing
    assert conflict_row(200.0, 205.0, 10.0, [(300.0, 305.0, 10.0, False, False)], cfg)[0] == 10.0


def _cross(tmp_path: Path, *, centre: str, routes: str) -> Path:
    """A four-arm orthogonal crossing, arms 100 m, one lane each way at 13.9 m/s; the west-east road
    has priority over the south-north one where the centre is a priority junction."""
    from risk_plugin.sim.session import sumo_binary

    (tmp_path / "x.nod.xml").write_text(
        f'<nodes><node id="c" x="0" y="0" type="{centre}"/><node id="w" x="-100" y="0"/><node id="e" x="100" y="0"/>'
        '<node id="s" x="0" y="-100"/><node id="n" x="0" y="100"/></nodes>')
    edges = "".join(f'<edge id="{a}{b}" from="{a}" to="{b}" priority="{p}" speed="13.9"/>'
                    f'<edge id="{b}{a}" from="{b}" to="{a}" priority="{p}" speed="13.9"/>'
                    for a, b, p in (("w", "c", 2), ("c", "e", 2), ("s", "c", 1), ("c", "n", 1)))
    (tmp_path / "x.edg.xml").write_text(f"<edges>{edges}</edges>")
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-n", "x.nod.xml", "-e", "x.edg.xml", "-o", "x.net.xml", "--no-turnarounds"],
                   cwd=tmp_path, check=True, capture_output=True)
    (tmp_path / "x.rou.xml").write_text(f'<routes><vType id="car" speedDev="0"/>{routes}</routes>')
    (tmp_path / "x.sumocfg").write_text(
        '<configuration><input><net-file value="x.net.xml"/><route-files value="x.rou.xml"/></input>'
        '<time><step-length value="0.05"/></time></configuration>')
    return tmp_path / "x.sumocfg"


# ego e drives west -> east on the priority road, foe f south -> north from the side road
_EGO_AND_FOE = ('<vehicle id="e" type="car" depart="0" departPos="20" departSpeed="max"><route edges="wc ce"/></vehicle>'
                '<vehicle id="f" type="car" depart="0" departPos="10" departSpeed="max"><route edges="sc cn"/></vehicle>')


def _read_run(cfg: Path, ego: str, end_s: float) -> list[tuple[dict, tuple, tuple, float, float]]:
    """Per step with both vehicles present: the ego's row, and both positions relative to the centre
    (netconvert moves the net's origin), speeds."""
    rows = []
    with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=0)) as s:
        conflicts = ConflictMap(s.sim)
        cx, cy = s.sim.junction.getPosition("c")
        while s.time_s < end_s - 1e-9:
            s.step()
            here = s.sim.vehicle.getIDList()
            if ego in here and "f" in here:
                row = dict(zip(CONFLICT_COLUMNS, conflicts.read(ego).tolist(), strict=True))
                (xe, ye), (xf, yf) = s.sim.vehicle.getPosition("e"), s.sim.vehicle.getPosition("f")
                rows.append((row, (xe - cx, ye - cy), (xf - cx, yf - cy),
                             s.sim.vehicle.getSpeed("e"), s.sim.vehicle.getSpeed("f")))
    return rows


@pytest.mark.parametrize(("centre", "ego_yields", "foe_yields"), [("priority", 0.0, 1.0), ("unregulated", 0.0, 0.0)])
def test_a_real_crossing_distances_times_and_right_of_way(tmp_path, centre, ego_yields, foe_yields):
    """Right-hand traffic, 3.2-m lanes: the eastbound lane runs along y = -1.6, the northbound one
    along x = +1.6, so the two straight paths cross at (1.6, -1.6). The ego's front at x_e enters
    the conflict area (1 m before the point) after 1.6 - x_e - 1 m, the foe's at y_f after
    -1.6 - y_f - 1 m (SUMO's position is the front bumper); each time is that distance over the
    speed. On the priority road the ego has right of way and the side road's foe must yield; at an
    unregulated junction nobody gives way."""
    cfg = _cross(tmp_path, centre=centre, routes=_EGO_AND_FOE)
    rows = _read_run(cfg, "e", end_s=8.0)
    approach = [r for r in rows if r[1][0] < -5.0 and r[2][1] < -5.0 and r[0]["conflict_foe_dist_m"] < 100.0]
    assert len(approach) > 40
    for row, (xe, _), (_, yf), ve, vf in approach:
        assert row["conflict_ego_dist_m"] == pytest.approx(1.6 - xe - 1.0, abs=0.02)
        assert row["conflict_foe_dist_m"] == pytest.approx(-1.6 - yf - 1.0, abs=0.02)
        assert row["conflict_ego_time_s"] == pytest.approx(min((1.6 - xe - 1.0) / ve, 10.0), abs=0.01)
        if vf > 0.1:
            assert row["conflict_foe_time_s"] == pytest.approx(min((-1.6 - yf - 1.0) / vf, 10.0), abs=0.01)
        assert (row["conflict_ego_yields"], row["conflict_foe_yields"]) == (ego_yields, foe_yields)
        assert row["conflict_count"] == float(row["conflict_gap_s"] < 1.0)
    # once the ego's rear has left the crossing, the foe is no longer its conflict
    gone = [r for r in rows if r[1][0] > 1.6 + 1.0 + 5.0 + 1.0]
    assert gone and all(r[0]["conflict_foe_dist_m"] == 100.0 for r in gone)


def test_reading_conflicts_leaves_the_traffic_as_it_was(tmp_path):
    """Careless drivers (jmIgnoreFoeProb 0.5) draw from their random stream when a link is asked
    whether it is open for them; the conflict sensor asks for lanes, positions, speeds and routes
    only: a run read by it every step for every vehicle is the unread run, position for position."""
    from tests.helpers import build_tiny_net

    flows = ('<vType id="careless" jmIgnoreFoeProb="0.5" jmIgnoreFoeSpeed="100" impatience="1" sigma="0.9"/>'
             '<flow id="ab" begin="0" end="60" period="3" from="aj" to="jb" departSpeed="max"/>'
             '<flow id="cb" type="careless" begin="1" end="60" period="4" from="cj" to="jb" departSpeed="max"/>'
             '<flow id="ca" type="careless" begin="2" end="60" period="5" from="cj" to="ja" departSpeed="max"/>')
    cfg = build_tiny_net(tmp_path, flows=flows)

    def positions(read: bool) -> tuple[list, int]:
        out, pressing = [], 0
        with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=3)) as s:
            conflicts = ConflictMap(s.sim)
            while s.time_s < 60.0 - 1e-9:
                s.step()
                ids = s.sim.vehicle.getIDList()
                if read:
                    pressing += sum(conflicts.read(v)[0] < 1.0 for v in ids)
                out.append(tuple((v, s.sim.vehicle.getPosition(v)) for v in ids))
        return out, pressing

    unread, _ = positions(False)
    read, pressing = positions(True)
    assert pressing > 100  # the sensor did find conflicts on this run
    assert read == unread
