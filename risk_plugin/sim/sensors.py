"""Seeded noisy proprioception fused by Kalman filters: what the ego "knows" about itself.

The paper feeds the model the ego's position, speed and acceleration. A real vehicle measures
these with noise, so we simulate the sensors and fuse them instead of handing the model SUMO's
exact values (those are kept as ``truth`` for the dataset's ``state_true``).

Sensors (independent Gaussian noise, standard deviations in :class:`SensorConfig`):

- GNSS: footprint-centre position x, y (net coordinates, metres)
- compass / IMU yaw: heading (rad, counter-clockwise from +x)
- wheel odometry: speed along the heading (m/s)
- IMU accelerometer: longitudinal and lateral acceleration in the vehicle frame (m/s²)

Fusion, both with filterpy's standard Kalman filter (:class:`filterpy.kalman.KalmanFilter`'s
``predict`` / ``update``, the same numpy operations in the same order, so the same numbers, in
:class:`LinearKalman` without its bookkeeping: ``tests/sim/test_sensors.py`` checks them equal):

- heading filter, state ``[psi, psi_dot]`` (constant yaw rate, white yaw acceleration); compass
  readings are unwrapped to the estimate before each update so the angle never jumps by 2π;
- translation filter, state ``[x, y, vx, vy, ax, ay]`` (2-D constant acceleration, white jerk),
  measured directly (H = I): GNSS position, wheel speed projected on the filtered heading, and the
  IMU acceleration rotated into the world frame. The velocity noise covariance carries the
  heading uncertainty (``speed² · var(psi)`` across the heading), so it stays honest at speed.

A linear filter pair is used (not an EKF) because every measurement is linear once projected on
the heading estimate; that keeps the filter exactly filterpy's standard one.

Output rows follow :data:`STATE_COLUMNS`: position of the footprint centre, heading, speed and
*longitudinal* acceleration (SUMO's ``accel`` convention).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise

from render.poses import VehicleState
from risk_plugin.sim.config_checks import require_numbers

STATE_COLUMNS: tuple[str, ...] = ("x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    """Measurement noise (std devs) and the filters' process noise."""

    gnss_std_m: float = 0.5
    heading_std_rad: float = 0.02
    wheel_speed_std_mps: float = 0.2
    imu_accel_std_mps2: float = 0.3
    jerk_std_mps3: float = 5.0  # process noise: SUMO accel changes in steps, so allow brisk jerk
    yaw_accel_std_radps2: float = 1.0  # process noise of the heading filter

    def __post_init__(self) -> None:
        require_numbers(self, positive=("gnss_std_m", "heading_std_rad", "wheel_speed_std_mps",
                                        "imu_accel_std_mps2", "jerk_std_mps3", "yaw_accel_std_radps2"))


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def true_state(state: VehicleState) -> np.ndarray:
    """The exact row (:data:`STATE_COLUMNS`) for a SUMO vehicle state."""
    x, y = state.centre_xy
    return np.array([x, y, state.yaw_rad, state.speed_mps, state.accel_mps2], dtype=np.float64)


class LinearKalman:
    """filterpy's ``KalmanFilter.predict`` (no control input) and ``update`` (``y = z - Hx``; Joseph-form
    covariance), operation for operation, on a 1-D state. What it leaves out is bookkeeping: copies
    of every prior and posterior, a deep copy of each reading and the reshaping of ``z``, which at
    2- and 6-dimensional states cost more than the maths (a third of a frame's sensing)."""

    __slots__ = ("x", "P", "F", "Q", "H", "R", "_I")

    def __init__(self, dim_x: int) -> None:
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.H = np.eye(dim_x)
        self.R = np.eye(dim_x)
        self._I = np.eye(dim_x)

    def predict(self) -> None:
        self.x = np.dot(self.F, self.x)
        self.P = 1.0 * np.dot(np.dot(self.F, self.P), self.F.T) + self.Q  # filterpy's alpha² = 1

    def update(self, z: np.ndarray, R: np.ndarray | None = None) -> None:
        R = self.R if R is None else R
        H = self.H
        y = z - np.dot(H, self.x)
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        K = np.dot(PHT, np.linalg.inv(S))
        self.x = self.x + np.dot(K, y)
        I_KH = self._I - np.dot(K, H)
        self.P = np.dot(np.dot(I_KH, self.P), I_KH.T) + np.dot(np.dot(K, R), K.T)


class Sensors:
    """Noisy sensors + Kalman fusion for one vehicle; one instance per episode, seeded."""

    def __init__(self, config: SensorConfig | None = None, *, seed: int) -> None:
        self.config = config or SensorConfig()
        self._rng = np.random.default_rng(seed)
        self._kf: LinearKalman | None = None
        self._hf: LinearKalman | None = None
        self._last_yaw: float | None = None
        self.last_measurement: np.ndarray | None = None  # raw sensor row, STATE_COLUMNS order

    # --------------------------------------------------------------------- public
    def reset(self, state: VehicleState) -> np.ndarray:
        """Start the filters from one noisy reading of ``state``; returns that first estimate."""
        cfg = self.config
        z = self._measure(state, dt_s=None)
        psi, speed, a_lon, a_lat = z[2], z[3], z[4], z[5]

        hf = LinearKalman(2)
        hf.x = np.array([psi, 0.0])
        hf.H = np.array([[1.0, 0.0]])
        hf.R = np.array([[cfg.heading_std_rad**2]])
        hf.P = np.diag([cfg.heading_std_rad**2, 0.5**2])
        self._hf = hf

        kf = LinearKalman(6)
        vel, r_vel = self._velocity_measurement(speed, psi, cfg.heading_std_rad**2)
        acc = self._world_accel(a_lon, a_lat, psi)
        kf.x = np.concatenate([z[:2], vel, acc])
        kf.H = np.eye(6)
        kf.R = self._r_matrix(r_vel)
        kf.P = kf.R.copy()
        self._kf = kf
        self._last_yaw = state.yaw_rad
        return self.estimate()

    def read(self, state: VehicleState, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance ``dt_s``, measure ``state`` with noise, fuse; returns (estimate, truth) rows.

        The first call after construction resets from ``state`` instead of predicting.
        """
        if self._kf is None or self._hf is None:
            return self.reset(state), true_state(state)
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        cfg = self.config
        z = self._measure(state, dt_s=dt_s)
        psi_z, speed, a_lon, a_lat = z[2], z[3], z[4], z[5]

        hf = self._hf
        hf.F, hf.Q = _heading_model(dt_s, cfg.yaw_accel_std_radps2**2)
        hf.predict()
        hf.x[0] = _wrap(hf.x[0])
        hf.update(np.array([hf.x[0] + _wrap(psi_z - hf.x[0])]))  # unwrap the reading to the estimate
        hf.x[0] = _wrap(hf.x[0])
        psi = float(hf.x[0])

        kf = self._kf
        kf.F, kf.Q = _ca_model(dt_s, (cfg.jerk_std_mps3 * dt_s) ** 2)
        kf.predict()
        vel, r_vel = self._velocity_measurement(speed, psi, float(hf.P[0, 0]))
        kf.update(np.concatenate([z[:2], vel, self._world_accel(a_lon, a_lat, psi)]), R=self._r_matrix(r_vel))
        return self.estimate(), true_state(state)

    def estimate(self) -> np.ndarray:
        """Current fused row (:data:`STATE_COLUMNS`)."""
        if self._kf is None or self._hf is None:
            raise RuntimeError("Sensors.estimate() before reset()/read()")
        x, y, vx, vy, ax, ay = self._kf.x
        psi = float(self._hf.x[0])
        c, s = math.cos(psi), math.sin(psi)
        speed = vx * c + vy * s  # signed speed along the heading
        accel = ax * c + ay * s
        return np.array([x, y, psi, speed, accel], dtype=np.float64)

    # --------------------------------------------------------------------- internals
    def _measure(self, state: VehicleState, dt_s: float | None) -> np.ndarray:
        """Raw readings [x, y, psi, speed, a_lon, a_lat]; lateral accel from the true yaw rate."""
        cfg = self.config
        x, y = state.centre_xy
        yaw = state.yaw_rad
        yaw_rate = 0.0 if (dt_s is None or self._last_yaw is None) else _wrap(yaw - self._last_yaw) / dt_s
        self._last_yaw = yaw
        a_lat = state.speed_mps * yaw_rate
        n = self._rng.standard_normal(6)
        z = np.array([
            x + cfg.gnss_std_m * n[0],
            y + cfg.gnss_std_m * n[1],
            _wrap(yaw + cfg.heading_std_rad * n[2]),
            state.speed_mps + cfg.wheel_speed_std_mps * n[3],
            state.accel_mps2 + cfg.imu_accel_std_mps2 * n[4],
            a_lat + cfg.imu_accel_std_mps2 * n[5],
        ])
        self.last_measurement = z[:5].copy()
        return z

    def _velocity_measurement(self, speed: float, psi: float, var_psi: float) -> tuple[np.ndarray, np.ndarray]:
        """Wheel speed → world velocity and its 2×2 covariance (along: wheel noise; across: heading)."""
        u = np.array([math.cos(psi), math.sin(psi)])
        n = np.array([-u[1], u[0]])
        cov = self.config.wheel_speed_std_mps**2 * np.outer(u, u) + (speed**2 * var_psi + 1e-6) * np.outer(n, n)
        return speed * u, cov

    @staticmethod
    def _world_accel(a_lon: float, a_lat: float, psi: float) -> np.ndarray:
        c, s = math.cos(psi), math.sin(psi)
        return np.array([a_lon * c - a_lat * s, a_lon * s + a_lat * c])

    def _r_matrix(self, r_vel: np.ndarray) -> np.ndarray:
        cfg = self.config
        r = np.zeros((6, 6))
        r[0, 0] = r[1, 1] = cfg.gnss_std_m**2
        r[2:4, 2:4] = r_vel
        r[4, 4] = r[5, 5] = cfg.imu_accel_std_mps2**2
        return r


@functools.lru_cache(maxsize=64)
def _heading_model(dt_s: float, var: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the heading filter for one step; cached: frames are 20 Hz, so dt barely ever changes
    (the filter only reads them, and building Q costs more than the whole update)."""
    return _frozen(np.array([[1.0, dt_s], [0.0, 1.0]])), _frozen(Q_discrete_white_noise(dim=2, dt=dt_s, var=var))


@functools.lru_cache(maxsize=64)
def _ca_model(dt_s: float, var: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the constant-acceleration position filter for one step; cached like :func:`_heading_model`."""
    return _frozen(_ca_transition(dt_s)), _frozen(Q_discrete_white_noise(dim=3, dt=dt_s, var=var, block_size=2,
                                                                          order_by_dim=False))


def _frozen(a: np.ndarray) -> np.ndarray:
    """Read-only: a cached matrix shared by every filter must never be changed in place."""
    a.setflags(write=False)
    return a


def _ca_transition(dt: float) -> np.ndarray:
    """Constant-acceleration transition for state [x, y, vx, vy, ax, ay]."""
    f = np.eye(6)
    f[0, 2] = f[1, 3] = f[2, 4] = f[3, 5] = dt
    f[0, 4] = f[1, 5] = 0.5 * dt * dt
    return f
