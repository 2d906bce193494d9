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
    return _corners_many(np.asarray(box, dtype=np.float64).reshape(1, 5))[0]


def boxes_overlap(a: Box, b: Box, *, tol_m: float = 1e-9) -> bool:
    """Separating-axis test. Touching boxes (shared edge or corner) count as overlapping."""
    return not bool(_separated(box_corners(a)[None], box_corners(b)[None], tol_m)[0])


def _corners_many(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[M, 4, 2]`` of boxes ``[M, 5]``: counter-clockwise, starting front-left."""
    cx, cy, yaw, length, width = (boxes[:, i] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    lx = np.stack([hl, -hl, -hl, hl], axis=1)
    ly = np.stack([hw, hw, -hw, -hw], axis=1)
    return np.stack([lx * c[:, None] - ly * s[:, None] + cx[:, None],
                     lx * s[:, None] + ly * c[:, None] + cy[:, None]], axis=2)


def _points_to_edges(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Smallest distance ``[M]`` from any of ``points`` [M, 4, 2] to any edge of ``poly`` [M, 4, 2]."""
    a = poly[:, None, :, :]  # [M, 1, 4(edges), 2]
    ab = np.roll(poly, -1, axis=1)[:, None, :, :] - a
    ap = points[:, :, None, :] - a  # [M, 4(points), 4(edges), 2]
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0.0, 1.0)
    d = ap - t[..., None] * ab
    if len(points) == 0:
        return np.zeros(0)
    return np.sqrt((d * d).sum(-1)).reshape(len(points), -1).min(axis=1)


def pair_distances(a: np.ndarray, b: np.ndarray, *, tol_m: float = 1e-9) -> np.ndarray:
    """Minimum footprint distances ``[M]`` between boxes ``a[i]`` and ``b[i]`` (each ``[M, 5]``); 0 where
    they overlap (separating-axis test; touching counts as overlapping). One numpy pass for all M."""
    ca = _corners_many(np.asarray(a, dtype=np.float64).reshape(-1, 5))
    cb = _corners_many(np.asarray(b, dtype=np.float64).reshape(-1, 5))
    d = np.minimum(_points_to_edges(ca, cb), _points_to_edges(cb, ca))
    return np.where(_separated(ca, cb, tol_m), d, 0.0)


def _separated(ca: np.ndarray, cb: np.ndarray, tol_m: float) -> np.ndarray:
    """Whether a separating axis exists between corner sets ``ca[i]`` and ``cb[i]`` (``[M, 4, 2]``)."""
    def edge_dirs(k: np.ndarray) -> np.ndarray:  # the two edge directions of each box
        return np.roll(k, -1, axis=1)[:, :2] - k[:, :2]

    e = np.concatenate([edge_dirs(ca), edge_dirs(cb)], axis=1)  # [M, 4, 2]
    axes = np.stack([-e[..., 1], e[..., 0]], axis=-1)  # their normals, not normalised: tol scales instead
    pa = np.einsum("mpk,mak->map", ca, axes)  # [M, 4 axes, 4 points]
    pb = np.einsum("mpk,mak->map", cb, axes)
    tol = tol_m * np.linalg.norm(axes, axis=-1)
    return ((pa.max(-1) < pb.min(-1) - tol) | (pb.max(-1) < pa.min(-1) - tol)).any(axis=1)


def box_distances(a: Box, boxes: np.ndarray) -> np.ndarray:
    """Minimum footprint distances ``[M]`` between box ``a`` and each of ``boxes`` [M, 5]; 0 where they overlap."""
    bs = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    return pair_distances(np.broadcast_to(np.asarray(a, dtype=np.float64), bs.shape), bs)


def box_distance(a: Box, b: Box) -> float:
    """Minimum Euclidean distance between two boxes' footprints; 0 when they overlap."""
    return float(box_distances(a, np.array([b], dtype=np.float64))[0])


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


_FIRST_CANDIDATES = 8  # exact distances computed in the first batch of a nearest search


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
        self._boxes_np: np.ndarray | None = None

    def nearest(self, vehicle_id: str) -> tuple[float, str | None]:
        """(distance in m, id) of the nearest other vehicle; (inf, None) when it is alone."""
        me = self._index[vehicle_id]
        n = len(self.states)
        if n < 2:
            return math.inf, None
        lower = np.hypot(*(self._centres - self._centres[me]).T) - self._radii - self._radii[me]
        lower[me] = math.inf
        # exact distances for the few smallest lower bounds at once, then for any other candidate whose
        # bound is still below the best found: the minimum over all, in lower-bound order (ties: first)
        k = min(_FIRST_CANDIDATES, n - 1)
        first = np.argpartition(lower, k - 1)[:k] if k < n else np.arange(n)
        best, who = math.inf, None
        seen = np.zeros(n, dtype=bool)
        seen[me] = True
        todo = first
        while len(todo):
            todo = todo[np.argsort(lower[todo], kind="stable")]
            seen[todo] = True
            d = box_distances(self._box_array()[me], self._box_array()[todo])
            i = int(np.argmin(d))
            if d[i] < best:
                best, who = float(d[i]), self.states[int(todo[i])].vehicle_id
            todo = np.flatnonzero((lower < best) & ~seen)
        return best, who

    def nearest_many(self, vehicle_ids: Sequence[str]) -> dict[str, tuple[float, str | None]]:
        """:meth:`nearest` of several vehicles at once (the same answers): the first batch of
        candidates of all of them in one numpy pass; a vehicle with a candidate left whose lower
        bound is still below its best takes :meth:`nearest`'s path."""
        n = len(self.states)
        if n < 2 or not vehicle_ids:
            return {v: self.nearest(v) for v in vehicle_ids}
        me = np.array([self._index[v] for v in vehicle_ids], dtype=np.int64)
        diff = self._centres[me][:, None, :] - self._centres[None, :, :]
        lower = np.hypot(diff[..., 0], diff[..., 1]) - self._radii[None, :] - self._radii[me][:, None]
        lower[np.arange(len(me)), me] = math.inf
        k = min(_FIRST_CANDIDATES, n - 1)
        first = np.argpartition(lower, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (len(me), 1))
        first = np.take_along_axis(first, np.argsort(np.take_along_axis(lower, first, 1), axis=1, kind="stable"), 1)
        boxes = self._box_array()
        d = pair_distances(np.repeat(boxes[me], first.shape[1], axis=0), boxes[first.ravel()]).reshape(first.shape)
        d[first == me[:, None]] = math.inf  # only when k covers everyone, the vehicle itself
        pick = np.argmin(d, axis=1)
        best = d[np.arange(len(me)), pick]
        lower_left = lower.copy()
        np.put_along_axis(lower_left, first, math.inf, axis=1)
        out: dict[str, tuple[float, str | None]] = {}
        for row, vid in enumerate(vehicle_ids):
            if best[row] == math.inf or (lower_left[row] < best[row]).any():
                out[vid] = self.nearest(vid)
            else:
                out[vid] = (float(best[row]), self.states[int(first[row, pick[row]])].vehicle_id)
        return out

    def _box_array(self) -> np.ndarray:
        if self._boxes_np is None:
            self._boxes_np = np.array([state_box(s) for s in self.states], dtype=np.float64).reshape(-1, 5)
        return self._boxes_np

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
        boxes = self._box_array()
        d = pair_distances(boxes[ii], boxes[jj])
        return [(self.states[i].vehicle_id, self.states[j].vehicle_id, float(dd))
                for i, j, dd in zip(ii.tolist(), jj.tolist(), d.tolist(), strict=True) if dd < within_m]



def overlap_depth(a: Box, b: Box) -> float:
    """How deep two boxes overlap: the smallest overlap of their projections over the four edge
    normals (the translation that would separate them, separating-axis theorem); 0 when apart."""
    ca, cb = box_corners(a), box_corners(b)
    depth = math.inf
    for yaw in (a[2], b[2]):
        for axis in ((math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))):
            pa, pb = ca @ axis, cb @ axis
            # the shorter way out along this axis (also when one projection lies inside the other)
            depth = min(depth, pa.max() - pb.min(), pb.max() - pa.min())
    return max(float(depth), 0.0)
