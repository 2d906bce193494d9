"""Oriented-bounding-box geometry for collision labels. Pure functions, checked by hand in tests.

A box is (centre_x, centre_y, yaw_rad, length_m, width_m): length along the heading.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from render.poses import VehicleState

Box = tuple[float, float, float, float, float]


def box_corners(box: Box) -> np.ndarray:
    """The 4 corners (counter-clockwise, starting front-left) as a 4×2 array."""
    cx, cy, yaw, length, width = box
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([cx, cy])


def _axes(corners: np.ndarray) -> np.ndarray:
    edges = np.roll(corners, -1, axis=0) - corners
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def boxes_overlap(a: Box, b: Box, *, tol_m: float = 1e-9) -> bool:
    """Separating-axis test. Touching boxes (shared edge or corner) count as overlapping."""
    ca, cb = box_corners(a), box_corners(b)
    for axis in np.concatenate([_axes(ca)[:2], _axes(cb)[:2]]):
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() - tol_m or pb.max() < pa.min() - tol_m:
            return False
    return True


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-18), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def box_distance(a: Box, b: Box) -> float:
    """Minimum Euclidean distance between two boxes' footprints; 0 when they overlap."""
    if boxes_overlap(a, b):
        return 0.0
    ca, cb = box_corners(a), box_corners(b)
    best = math.inf
    for poly_p, poly_q in ((ca, cb), (cb, ca)):
        for p in poly_p:
            for i in range(4):
                best = min(best, _point_segment_distance(p, poly_q[i], poly_q[(i + 1) % 4]))
    return best


def label_episode(
    times_s: Sequence[float], distances_m: Sequence[float], overlaps: Sequence[bool]
) -> tuple[bool, float, float, np.ndarray]:
    """Episode label from per-step ego-to-nearest-vehicle geometry.

    Returns ``(collided, event_time_s, min_distance_m, time_to_event_s)``: the event is the first
    overlap, else the time of closest approach (the first step at the minimum distance);
    ``time_to_event_s[t] = event_time_s - times_s[t]`` (negative after the event).
    """
    t = np.asarray(times_s, dtype=np.float64)
    d = np.asarray(distances_m, dtype=np.float64)
    o = np.asarray(overlaps, dtype=bool)
    if t.size == 0:
        raise ValueError("cannot label an episode with no steps")
    if not (t.shape == d.shape == o.shape):
        raise ValueError("times, distances and overlaps must have the same length")
    collided = bool(o.any())
    idx = int(np.argmax(o)) if collided else int(np.argmin(d))
    event_time = float(t[idx])
    return collided, event_time, float(d.min()), event_time - t


def state_box(state: VehicleState) -> Box:
    """The footprint box of a SUMO vehicle state (centre, heading, length, width)."""
    cx, cy = state.centre_xy
    return (cx, cy, state.yaw_rad, state.length_m, state.width_m)


def _radius(state: VehicleState) -> float:
    return 0.5 * math.hypot(state.length_m, state.width_m)


class NearestSearch:
    """The one pair search: each vehicle's exact box distance to its nearest other vehicle.

    Built once per step over every vehicle. Candidates are visited by a lower bound (centre
    distance minus both bounding radii), so only the few nearby vehicles get the exact
    separating-axis computation; the result equals the minimum of :func:`box_distance` over all
    of them (0 when overlapping).
    """

    def __init__(self, states: Sequence[VehicleState]) -> None:
        self.states = list(states)
        self._index = {s.vehicle_id: i for i, s in enumerate(self.states)}
        self._centres = np.array([s.centre_xy for s in self.states], dtype=np.float64).reshape(-1, 2)
        self._radii = np.array([_radius(s) for s in self.states], dtype=np.float64)
        self._boxes: dict[int, Box] = {}

    def _box(self, i: int) -> Box:
        box = self._boxes.get(i)
        if box is None:
            box = self._boxes[i] = state_box(self.states[i])
        return box

    def nearest(self, vehicle_id: str) -> tuple[float, str | None]:
        """(distance in m, id) of the nearest other vehicle; (inf, None) when it is alone."""
        me = self._index[vehicle_id]
        if len(self.states) < 2:
            return math.inf, None
        lower = np.hypot(*(self._centres - self._centres[me]).T) - self._radii - self._radii[me]
        lower[me] = math.inf
        best, who = math.inf, None
        for i in np.argsort(lower, kind="stable"):
            if lower[i] > best or i == me:
                break
            d = box_distance(self._box(me), self._box(int(i)))
            if d < best:
                best, who = d, self.states[i].vehicle_id
        return best, who

    def pairs_within(self, within_m: float) -> list[tuple[str, str, float]]:
        """Every pair of vehicles whose exact box distance is below ``within_m``: ``(id, id, distance)``.

        All pairs' lower bounds at once (one n×n array), the exact distance only for the few pairs
        whose bound is below ``within_m``: what the events pre-pass needs of every vehicle (collisions
        and near misses) at a fraction of ``nearest`` per vehicle.
        """
        n = len(self.states)
        if n < 2:
            return []
        diff = self._centres[:, None, :] - self._centres[None, :, :]
        lower = np.hypot(diff[..., 0], diff[..., 1]) - self._radii[:, None] - self._radii[None, :]
        ii, jj = np.nonzero(np.triu(lower < within_m, k=1))
        out = []
        for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
            d = box_distance(self._box(i), self._box(j))
            if d < within_m:
                out.append((self.states[i].vehicle_id, self.states[j].vehicle_id, d))
        return out

