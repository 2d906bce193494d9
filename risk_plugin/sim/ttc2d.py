"""Two-dimensional time to collision from SUMO's states: a baseline SUMO's SSM device does not give.

SUMO's SSM TTC is defined only for the encounters its own models know (leader/follower, crossing
and merging along the lanes' conflict points). The 2-D TTC here needs no lanes: every vehicle keeps
its velocity (speed along its heading) and its heading, and the first time the two footprint boxes
meet is the collision time. For two boxes moving in straight lines the boxes overlap exactly when
their projections overlap on each of the four edge normals (separating-axis theorem); on each axis
the projections overlap during one interval of time, so the collision time is the start of the
intersection of the four intervals (continuous collision detection of convex polygons).

Critical when small: 0 while the boxes overlap, ``inf`` when they never meet within the horizon.
Definition: the 2-D TTC of Nadimi et al. and CommonRoad-CriMe's ``ttc`` under constant velocity,
here with oriented boxes in place of point masses or circles.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from render.poses import VehicleState
from risk_plugin.sim.geometry import _corners_many, state_box

RANGE_M = 60.0  # the SSM device's range: only vehicles this close (centres) are foes
HORIZON_S = 10.0  # a meeting later than this is no collision course


def _velocity(s: VehicleState) -> tuple[float, float]:
    return s.speed_mps * math.cos(s.yaw_rad), s.speed_mps * math.sin(s.yaw_rad)


def ttc_2d_many(ego: np.ndarray, ego_velocity: np.ndarray, boxes: np.ndarray, velocities: np.ndarray,
                *, horizon_s: float = HORIZON_S) -> np.ndarray:
    """The first time ``[M]`` (s) at which box ``ego`` [5] moving at ``ego_velocity`` [2] meets each of
    ``boxes`` [M, 5] moving at ``velocities`` [M, 2]; 0 when they overlap now, inf when not within
    ``horizon_s``."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    m = len(boxes)
    if m == 0:
        return np.zeros(0)
    ca = np.broadcast_to(_corners_many(np.asarray(ego, dtype=np.float64).reshape(1, 5)), (m, 4, 2))
    cb = _corners_many(boxes)
    yaws = np.stack([np.full(m, float(ego[2])), boxes[:, 2]], axis=1)  # [M, 2]
    c, s = np.cos(yaws), np.sin(yaws)
    axes = np.concatenate([np.stack([c, s], -1), np.stack([-s, c], -1)], axis=1)  # [M, 4, 2] unit normals
    pa = np.einsum("mpk,mak->map", ca, axes)
    pb = np.einsum("mpk,mak->map", cb, axes)
    a_lo, a_hi, b_lo, b_hi = pa.min(-1), pa.max(-1), pb.min(-1), pb.max(-1)
    rel = np.asarray(velocities, dtype=np.float64).reshape(-1, 2) - np.asarray(ego_velocity, dtype=np.float64)
    v = np.einsum("mk,mak->ma", rel, axes)  # how fast b's projection moves along each axis
    moving = np.abs(v) > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(moving, (a_lo - b_hi) / v, np.nan)
        t2 = np.where(moving, (a_hi - b_lo) / v, np.nan)
    overlapping_now = (b_lo <= a_hi) & (b_hi >= a_lo)
    enter = np.where(moving, np.minimum(t1, t2), np.where(overlapping_now, -np.inf, np.inf))
    leave = np.where(moving, np.maximum(t1, t2), np.where(overlapping_now, np.inf, -np.inf))
    start = np.maximum(enter.max(axis=1), 0.0)
    end = np.minimum(leave.min(axis=1), horizon_s)
    return np.where(start <= end, start, np.inf)


def ttc_2d(ego: VehicleState, others: Sequence[VehicleState], *, range_m: float = RANGE_M,
           horizon_s: float = HORIZON_S) -> tuple[float, str | None]:
    """(the smallest 2-D TTC of ``ego`` over the vehicles within ``range_m``, that vehicle); (inf, None)
    when none is on a collision course within ``horizon_s``."""
    ex, ey = ego.centre_xy
    near = [o for o in others if o.vehicle_id != ego.vehicle_id
            and math.hypot(o.centre_xy[0] - ex, o.centre_xy[1] - ey) <= range_m]
    if not near:
        return math.inf, None
    t = ttc_2d_many(np.asarray(state_box(ego)), np.asarray(_velocity(ego)),
                    np.array([state_box(o) for o in near]), np.array([_velocity(o) for o in near]),
                    horizon_s=horizon_s)
    i = int(np.argmin(t))
    return (float(t[i]), near[i].vehicle_id) if math.isfinite(t[i]) else (math.inf, None)
