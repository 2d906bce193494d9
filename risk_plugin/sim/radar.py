"""A radar-like sensor of the other vehicles: range, closing speed and the closest approach ahead.

The paper's model sees the other vehicles only in its cameras; at 32×32 pixels a car 30 m away is
two pixels, and the net never learns how fast it moves. What SUMO's TTC uses — how fast the gap
closes — is what an ADAS radar measures directly (range, bearing, range rate of each target). This
sensor gives the model a short summary of it per 20 Hz frame, in :data:`RADAR_COLUMNS`:

- ``radar_range_m``: box distance to the nearest other vehicle (0 when touching);
- ``radar_closing_mps``: how fast the centre distance to that vehicle shrinks (negative: opening);
- ``cpa_time_s``, ``cpa_miss_m``: of all vehicles within range, the one that will pass closest if
  both keep their velocity (constant-velocity closest point of approach, looked ahead at most
  ``horizon_s``): in how long, and by how much (centre to centre);
- ``cpa_rel_speed_mps``, ``cpa_x_m``, ``cpa_y_m``: that vehicle's speed relative to the ego and
  where it is now in the ego's frame (x ahead, y to the left);
- ``radar_count``: vehicles within ``count_within_m``.

Nothing in range reads as a target far ahead that never comes closer (range and miss ``range_m``,
time ``horizon_s``, speeds 0), so every value stays finite. Each target's relative position and
velocity carry seeded Gaussian noise (``position_std_m``, ``velocity_std_mps``); the exact values
are kept for the dataset's ``state_true``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from render.poses import VehicleState
from risk_plugin.sim.config_checks import require_numbers

RADAR_COLUMNS: tuple[str, ...] = ("radar_range_m", "radar_closing_mps", "cpa_time_s", "cpa_miss_m",
                                  "cpa_rel_speed_mps", "cpa_x_m", "cpa_y_m", "radar_count")


@dataclass(frozen=True, kw_only=True)
class RadarConfig:
    """Reach, look-ahead and noise of the radar."""

    range_m: float = 60.0
    horizon_s: float = 6.0
    count_within_m: float = 30.0
    position_std_m: float = 0.3
    velocity_std_mps: float = 0.3

    def __post_init__(self) -> None:
        require_numbers(self, positive=("range_m", "horizon_s", "count_within_m"),
                        non_negative=("position_std_m", "velocity_std_mps"))


def kinematics(states: Sequence[VehicleState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centres [N, 2], velocities [N, 2], yaws [N]) of SUMO states (speed is along the heading)."""
    centres = np.array([s.centre_xy for s in states], dtype=np.float64).reshape(-1, 2)
    yaws = np.array([s.yaw_rad for s in states], dtype=np.float64)
    speeds = np.array([s.speed_mps for s in states], dtype=np.float64)
    return centres, speeds[:, None] * np.stack([np.cos(yaws), np.sin(yaws)], axis=1), yaws


def radar_row(rel_pos: np.ndarray, rel_vel: np.ndarray, ego_yaw: float, nearest: int | None,
              nearest_box_m: float, config: RadarConfig) -> np.ndarray:
    """One frame's :data:`RADAR_COLUMNS` from the other vehicles' positions and velocities relative
    to the ego ([N, 2] each, world frame), the row of the box-nearest one and its box distance."""
    cfg = config
    dist = np.hypot(rel_pos[:, 0], rel_pos[:, 1])
    in_range = dist <= cfg.range_m
    row = np.array([cfg.range_m, 0.0, cfg.horizon_s, cfg.range_m, 0.0, cfg.range_m, 0.0, 0.0])
    if nearest is not None and dist[nearest] <= cfg.range_m:
        row[0] = min(max(nearest_box_m, 0.0), cfg.range_m)
        d = dist[nearest]
        row[1] = -float(rel_pos[nearest] @ rel_vel[nearest]) / d if d > 1e-9 else 0.0
    if in_range.any():
        p, v = rel_pos[in_range], rel_vel[in_range]
        vv = np.einsum("ij,ij->i", v, v)
        t = np.clip(-np.einsum("ij,ij->i", p, v) / np.maximum(vv, 1e-12), 0.0, cfg.horizon_s)
        miss = np.hypot(*(p + v * t[:, None]).T)
        k = int(np.argmin(miss))
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        row[2:7] = (t[k], min(miss[k], cfg.range_m), math.sqrt(vv[k]),
                    c * p[k, 0] + s * p[k, 1], -s * p[k, 0] + c * p[k, 1])
    row[7] = float((dist <= cfg.count_within_m).sum())
    return row


class Radar:
    """The radar of one equipped vehicle: seeded noise, one instance per vehicle."""

    def __init__(self, config: RadarConfig, *, seed: int) -> None:
        self.config = config
        # its own stream: the Kalman sensors' draws stay what they were without a radar
        self._rng = np.random.default_rng([seed, 0x5ADA])

    def read(self, me: int, centres: np.ndarray, velocities: np.ndarray, yaws: np.ndarray,
             nearest: int | None, nearest_box_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(noisy row, exact row) for vehicle ``me`` of the snapshot arrays (:func:`kinematics`)."""
        others = np.arange(len(centres)) != me
        rel_pos = centres[others] - centres[me]
        rel_vel = velocities[others] - velocities[me]
        near = None if nearest is None else nearest - int(nearest > me)
        truth = radar_row(rel_pos, rel_vel, float(yaws[me]), near, nearest_box_m, self.config)
        cfg = self.config
        noisy_pos = rel_pos + self._rng.normal(0.0, cfg.position_std_m, rel_pos.shape) if cfg.position_std_m else rel_pos
        noisy_vel = rel_vel + self._rng.normal(0.0, cfg.velocity_std_mps, rel_vel.shape) \
            if cfg.velocity_std_mps else rel_vel
        box = nearest_box_m + (float(self._rng.normal(0.0, cfg.position_std_m)) if cfg.position_std_m else 0.0)
        return radar_row(noisy_pos, noisy_vel, float(yaws[me]), near, box, cfg), truth
