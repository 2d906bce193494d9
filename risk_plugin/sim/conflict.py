"""Where the ego's path crosses another vehicle's at the junction ahead, and who gets there first.

The radar (:mod:`risk_plugin.sim.radar`) extrapolates straight lines; two cars on curved junction
lanes, or one waiting at a stop line, pass "closest" where no lane goes. SUMO's junction model, and
its TTC, work on the lanes themselves: where two connections cross (the conflict point), when each
vehicle reaches it, and which of the two must give way. An equipped vehicle with a map and V2X
(each foe's lane, position, speed and next turn, as cooperative-awareness messages carry them)
knows the same. This sensor works it out from the map: for the connection the ego takes through
the next junction on its route, every other connection of that junction whose path crosses or
merges into it (lane shapes, worked out once per junction), and every vehicle on such a
connection or on the lane leading into it that its route takes through it. It summarises them in
:data:`CONFLICT_COLUMNS` around the *most pressing* foe: the one whose time in the conflict area,
at both vehicles' current speeds, comes nearest to overlapping the ego's.

- ``conflict_gap_s``: the larger of (ego enters − foe leaves) and (foe enters − ego leaves), in
  seconds at current speeds: negative when both would be in the conflict area at once (clipped to
  ``± horizon_s``; ``horizon_s`` when there is no foe or neither arrives within the horizon);
- ``conflict_ego_time_s``, ``conflict_foe_time_s``: when each front reaches the conflict area
  at its current speed (at most ``horizon_s``; a vehicle at rest never does);
- ``conflict_ego_dist_m``, ``conflict_foe_dist_m``: their distances to it (at most ``range_m``);
- ``conflict_foe_speed_mps``: the foe's speed;
- ``conflict_ego_yields``, ``conflict_foe_yields``: the junction's right of way between the two
  connections (SUMO's ``lane.getFoes``: the incoming lanes that have priority over a connection);
  both 0 at an unregulated junction, where nobody gives way;
- ``conflict_count``: foes whose times overlap the ego's within ``overlap_within_s``.

SUMO's own ``vehicle.getJunctionFoes`` would answer this, but it crashes the process at unregulated
junctions (the centre of every ``netgenerate --spider`` net) and, after a foe connection that does
not intersect, skips the remaining ones (its loop's ``continue`` leaves the conflict index behind);
so the crossing points are computed here from the lane shapes.

Map facts are exact (no noise), like the road's. Reading asks SUMO only for lanes, positions,
speeds and routes, nothing that draws from a vehicle's random stream: ``tests/sim/test_conflict.py``
checks that a run read every frame is the run unread.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from risk_plugin.sim.config_checks import require_numbers

CONFLICT_COLUMNS: tuple[str, ...] = ("conflict_gap_s", "conflict_ego_time_s", "conflict_foe_time_s",
                                     "conflict_ego_dist_m", "conflict_foe_dist_m", "conflict_foe_speed_mps",
                                     "conflict_ego_yields", "conflict_foe_yields", "conflict_count")

_AT_REST_MPS = 0.1  # slower than this a vehicle is taken to wait: it reaches nothing within the horizon
_MERGE_M = 0.5  # two connections whose ends lie this close merge into one lane
_HALF_WIDTH_M = 1.0  # the conflict area: the crossing point ± half a car's width along each path


@dataclass(frozen=True, kw_only=True)
class ConflictConfig:
    """How far ahead of the junction the sensor starts to look (m), and how far in time (s)."""

    range_m: float = 100.0
    horizon_s: float = 10.0
    overlap_within_s: float = 1.0

    def __post_init__(self) -> None:
        require_numbers(self, positive=("range_m", "horizon_s", "overlap_within_s"))


@dataclass(frozen=True)
class Connection:
    """One way through a junction: from an incoming lane, over its internal lanes, into a lane."""

    from_lane: str
    to_lane: str
    via: tuple[str, ...]  # internal lanes in driving order
    via_start_m: tuple[float, ...]  # where each internal lane starts along the connection
    shape: np.ndarray  # [K, 2] polyline of the internal lanes
    length_m: float


@dataclass(frozen=True)
class Crossing:
    """Where connection ``other`` meets one connection: metres along each from its start."""

    other: Connection
    at_m: float
    other_at_m: float


def polyline_crossing(a: np.ndarray, b: np.ndarray) -> tuple[float, float] | None:
    """The first point along polyline ``a`` where it meets ``b``: (metres along a, metres along b).
    Two polylines that end at the same point (a merge) meet there; None when they do not meet."""
    a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
    cum_a = np.r_[0.0, np.cumsum(np.hypot(*np.diff(a, axis=0).T))]
    cum_b = np.r_[0.0, np.cumsum(np.hypot(*np.diff(b, axis=0).T))]
    if len(a) >= 2 and len(b) >= 2:
        p, r = a[:-1, None, :], (a[1:] - a[:-1])[:, None, :]  # [A-1, 1, 2]
        q, s = b[None, :-1, :], (b[1:] - b[:-1])[None, :, :]  # [1, B-1, 2]
        denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
        qp = q - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
            u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
        hit = (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
        if hit.any():
            i, j = np.nonzero(hit)
            at = cum_a[i] + t[i, j] * (cum_a[i + 1] - cum_a[i])
            k = int(np.argmin(at))
            return float(at[k]), float(cum_b[j[k]] + u[i[k], j[k]] * (cum_b[j[k] + 1] - cum_b[j[k]]))
    if len(a) and len(b) and np.hypot(*(a[-1] - b[-1])) <= _MERGE_M:
        return float(cum_a[-1]), float(cum_b[-1])
    return None


def conflict_row(ego_dist_m: float, ego_exit_m: float, ego_speed_mps: float,
                 foes: list[tuple[float, float, float, bool, bool]], config: ConflictConfig) -> np.ndarray:
    """:data:`CONFLICT_COLUMNS` of one ego from its distances to entering and leaving each conflict
    area and its speed, and per foe ``(foe distance to entering, to leaving, foe speed, ego yields,
    foe yields)``; ``ego_dist_m`` and ``ego_exit_m`` may be arrays, one entry per foe."""
    cfg = config
    h = cfg.horizon_s
    row = np.array([h, h, h, cfg.range_m, cfg.range_m, 0.0, 0.0, 0.0, 0.0])
    ego_d, ego_x = np.broadcast_to(ego_dist_m, (len(foes),)), np.broadcast_to(ego_exit_m, (len(foes),))
    best, count = None, 0
    for k, (foe_d, foe_x, v_foe, ego_yields, foe_yields) in enumerate(foes):
        te, tf = time_to_reach_s(ego_d[k], ego_speed_mps, h), time_to_reach_s(foe_d, v_foe, h)
        te_out, tf_out = time_to_reach_s(ego_x[k], ego_speed_mps, h), time_to_reach_s(foe_x, v_foe, h)
        gap = h if (te >= h and tf >= h) else min(max(max(te - tf_out, tf - te_out), -h), h)
        count += int(gap < cfg.overlap_within_s)
        key = (gap, max(te, tf))
        if best is None or key < best:
            best = key
            row[:8] = (gap, te, tf, min(max(ego_d[k], 0.0), cfg.range_m), min(max(foe_d, 0.0), cfg.range_m),
                       v_foe, float(ego_yields), float(foe_yields))
    row[8] = float(count)
    return row


def time_to_reach_s(dist_m: float, speed_mps: float, horizon_s: float = math.inf) -> float:
    """Seconds until a front ``dist_m`` away reaches it at constant ``speed_mps`` (0 once there; a vehicle at
    rest never does: ``horizon_s``), at most ``horizon_s``."""
    if dist_m <= 0.0:
        return 0.0
    return horizon_s if speed_mps < _AT_REST_MPS else min(dist_m / speed_mps, horizon_s)


class ConflictMap:
    """The junctions' connections and crossings, worked out once per junction from one running
    simulation's map, and the foes on them read live. One per simulation (the frame loop's)."""

    def __init__(self, sim: Any, config: ConflictConfig | None = None) -> None:
        self.sim = sim
        self.config = config or ConflictConfig()
        self._junctions: dict[str, dict[tuple[str, str], Connection]] = {}
        self._crossings: dict[tuple[str, str], list[Crossing]] = {}
        self._by_via: dict[str, Connection] = {}
        self._by_from: dict[str, tuple[Connection, ...]] = {}  # from-lane -> its connections, map order
        self._priority: dict[tuple[str, str], frozenset[str]] = {}
        self._tick: float | None = None
        self._on_lane: dict[str, tuple[str, ...]] = {}
        # per step (cleared when read sees a new time): each vehicle's next edge, lane position, speed
        # and length, asked once however many equipped vehicles see it as a foe
        self._next_edge: dict[str, str | None] = {}
        self._kinematics: dict[str, tuple[float, float, float]] = {}
        self._lane_length: dict[str, float] = {}  # the map's: never changes

    # -- the map (static) ------------------------------------------------------------------------
    def _junction(self, junction_id: str) -> dict[tuple[str, str], Connection]:
        found = self._junctions.get(junction_id)
        if found is not None:
            return found
        sim, conns = self.sim, {}
        for edge in sim.junction.getIncomingEdges(junction_id):
            if str(edge).startswith(":"):
                continue
            for i in range(int(sim.edge.getLaneNumber(edge))):
                lane = f"{edge}_{i}"
                for link in sim.lane.getLinks(lane):
                    to_lane, via = str(link[0]), str(link[4])
                    chain = []
                    while via.startswith(":") and via not in chain:  # an internal junction splits the way
                        chain.append(via)
                        nxt = sim.lane.getLinks(via)
                        via = str(nxt[0][0]) if nxt else ""
                    if not chain:
                        continue  # no internal lanes (a net built without them): no geometry to cross
                    shapes = [np.asarray(sim.lane.getShape(v), float).reshape(-1, 2) for v in chain]
                    starts = np.r_[0.0, np.cumsum([float(sim.lane.getLength(v)) for v in chain])]
                    c = Connection(from_lane=lane, to_lane=to_lane, via=tuple(chain),
                                   via_start_m=tuple(float(s) for s in starts[:-1]),
                                   shape=np.concatenate(shapes), length_m=float(starts[-1]))
                    conns[(lane, to_lane)] = c
                    for v in chain:
                        self._by_via[v] = c
        by_from: dict[str, list[Connection]] = {}
        for c in conns.values():
            by_from.setdefault(c.from_lane, []).append(c)
        self._by_from.update((lane, tuple(cs)) for lane, cs in by_from.items())
        self._junctions[junction_id] = conns
        return conns

    def _crossings_of(self, junction_id: str, c: Connection) -> list[Crossing]:
        key = (c.from_lane, c.to_lane)
        found = self._crossings.get(key)
        if found is None:
            found = []
            for other in self._junction(junction_id).values():
                if other.from_lane == c.from_lane:
                    continue  # the same approach: a leader or follower, the radar's business
                hit = polyline_crossing(c.shape, other.shape)
                if hit is not None:
                    found.append(Crossing(other=other, at_m=hit[0], other_at_m=hit[1]))
            self._crossings[key] = found
        return found

    def _has_priority_over(self, c: Connection) -> frozenset[str]:
        key = (c.from_lane, c.to_lane)
        found = self._priority.get(key)
        if found is None:
            found = self._priority[key] = frozenset(str(x) for x in self.sim.lane.getFoes(c.from_lane, c.to_lane))
        return found

    # -- the traffic (live) -----------------------------------------------------------------------
    def _vehicles_on(self, lane: str) -> tuple[str, ...]:
        """The vehicles on ``lane`` this step (cached until :meth:`read` sees a new time)."""
        got = self._on_lane.get(lane)
        if got is None:
            got = self._on_lane[lane] = tuple(str(v) for v in self.sim.lane.getLastStepVehicleIDs(lane))
        return got

    def _next_connection(self, vehicle_id: str) -> tuple[str, Connection, float] | None:
        """(junction, the connection the vehicle takes, how far its front has still to go to the
        connection's start: negative once on it), or None when none is ahead within range."""
        sim = self.sim
        v = sim.vehicle
        lane = str(v.getLaneID(vehicle_id))
        pos = float(v.getLanePosition(vehicle_id))
        if lane.startswith(":"):
            c = self._by_via.get(lane)
            if c is None:
                return None
            return str(sim.edge.getToJunction(c.from_lane.rsplit("_", 1)[0])), c, \
                -(c.via_start_m[c.via.index(lane)] + pos)
        left = self._length_of(lane) - pos
        if left > self.config.range_m:
            return None
        nxt = self._next_edge_of(vehicle_id)
        if nxt is None:
            return None
        edge = lane.rsplit("_", 1)[0]
        junction = str(sim.edge.getToJunction(edge))
        self._junction(junction)
        own = int(lane.rsplit("_", 1)[1])
        for i in [own] + [k for k in range(int(sim.edge.getLaneNumber(edge))) if k != own]:
            for c in self._by_from.get(f"{edge}_{i}", ()):
                if c.to_lane.rsplit("_", 1)[0] == nxt:
                    return junction, c, left  # from another lane of the edge: it changes lanes first
        return None

    def _next_edge_of(self, vehicle_id: str) -> str | None:
        """The edge after the vehicle's current one on its route (None at its last), asked once a step."""
        nxt = self._next_edge.get(vehicle_id, "")
        if nxt == "":  # not asked yet this step ("" is never an edge id)
            route, at = self.sim.vehicle.getRoute(vehicle_id), int(self.sim.vehicle.getRouteIndex(vehicle_id))
            nxt = self._next_edge[vehicle_id] = str(route[at + 1]) if 0 <= at < len(route) - 1 else None
        return nxt

    def _takes(self, vehicle_id: str, c: Connection) -> bool:
        nxt = self._next_edge_of(vehicle_id)
        return nxt is not None and nxt == c.to_lane.rsplit("_", 1)[0]

    def _position_speed_length(self, vehicle_id: str) -> tuple[float, float, float]:
        got = self._kinematics.get(vehicle_id)
        if got is None:
            v = self.sim.vehicle
            got = self._kinematics[vehicle_id] = (float(v.getLanePosition(vehicle_id)), float(v.getSpeed(vehicle_id)),
                                                  float(v.getLength(vehicle_id)))
        return got

    def _length_of(self, lane: str) -> float:
        got = self._lane_length.get(lane)
        if got is None:
            got = self._lane_length[lane] = float(self.sim.lane.getLength(lane))
        return got

    def foes_ahead(self, vehicle_id: str) -> tuple[np.ndarray, np.ndarray, float, list[tuple[float, float, float, bool, bool]]]:
        """The conflicts of ``vehicle_id`` at the next junction on its route (or the one it is in): its
        distances to entering and leaving each conflict area (m, one per foe), its speed (0 with no junction
        ahead), and per foe
        ``(distance to entering, to leaving, speed, ego yields, foe yields)``; foes already through, and
        conflicts the ego has passed, left out."""
        sim = self.sim
        t = float(sim.simulation.getTime())
        if t != self._tick:  # a new step: the vehicles on each lane (and their routes, speeds) are read afresh
            self._tick, self._on_lane, self._next_edge, self._kinematics = t, {}, {}, {}
        ahead = self._next_connection(vehicle_id)
        if ahead is None:  # nothing to cross: its speed is not asked (read runs for every tracked vehicle and frame)
            return np.zeros(0), np.zeros(0), 0.0, []
        junction, mine, to_start = ahead
        length = float(sim.vehicle.getLength(vehicle_id))
        prio_over_me = self._has_priority_over(mine)
        ego_d, ego_x, foes = [], [], []
        for x in self._crossings_of(junction, mine):
            other = x.other
            yields = other.from_lane in prio_over_me, mine.from_lane in self._has_priority_over(other)
            seen = set()
            for lane, start in ((other.from_lane, None), *zip(other.via, other.via_start_m, strict=True)):
                for f in self._vehicles_on(lane):
                    if f == vehicle_id or f in seen:
                        continue
                    seen.add(f)
                    pos, foe_speed, foe_length = self._position_speed_length(f)
                    if start is None:
                        if not self._takes(f, other):
                            continue
                        foe_d = self._length_of(lane) - pos + x.other_at_m
                    else:
                        foe_d = x.other_at_m - (start + pos)
                    foe_exit = foe_d + _HALF_WIDTH_M + foe_length  # its rear leaves
                    if foe_exit <= 0:
                        continue  # already through the conflict area
                    ego_d.append(to_start + x.at_m - _HALF_WIDTH_M)
                    ego_x.append(to_start + x.at_m + _HALF_WIDTH_M + length)
                    foes.append((foe_d - _HALF_WIDTH_M, foe_exit, foe_speed, *yields))
        keep = [k for k in range(len(foes)) if ego_x[k] > 0]  # the ego has not passed that point yet
        return np.array(ego_d)[keep], np.array(ego_x)[keep], float(sim.vehicle.getSpeed(vehicle_id)), [foes[k] for k in keep]

    def read(self, vehicle_id: str) -> np.ndarray:
        """One frame's :data:`CONFLICT_COLUMNS` for ``vehicle_id``."""
        ego_d, ego_x, speed, foes = self.foes_ahead(vehicle_id)
        return conflict_row(ego_d, ego_x, speed, foes, self.config)
