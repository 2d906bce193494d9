"""Oriented-bounding-box geometry for collision labels. Pure functions, checked by hand in tests.

A box is (centre_x, centre_y, yaw_rad, length_m, width_m): length along the heading.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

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
