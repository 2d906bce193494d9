"""Noisy sensors + Kalman fusion: the estimate beats the raw sensors, seeds reproduce, angles wrap."""
from __future__ import annotations

import math

import numpy as np
import pytest

from render.poses import VehicleState, centre_to_front, yaw_to_sumo_angle
from risk_plugin.sim.sensors import STATE_COLUMNS, SensorConfig, Sensors, true_state

DT = 0.05


def drive(*, yaw0: float = 0.0, seconds: float = 30.0) -> list[VehicleState]:
    """SUMO-like episode at 20 Hz: accelerate 2.6 m/s² to 13.89 m/s, turn for 5 s at 0.3 rad/s, cruise,
    brake at 4.5 m/s² to a stop; acceleration changes in steps, as SUMO's does."""
    x, y, yaw, v = 100.0, 148.25, yaw0, 0.0
    out = []
    for k in range(int(seconds / DT)):
        t = k * DT
        if t < 20.0:
            a = 2.6 if v < 13.89 else 0.0
        else:
            a = -4.5 if v > 0.0 else 0.0
        v = max(0.0, v + a * DT)
        yaw += (0.3 if 10.0 <= t < 15.0 else 0.0) * DT
        x += v * math.cos(yaw) * DT
        y += v * math.sin(yaw) * DT
        angle = yaw_to_sumo_angle(yaw)
        fx, fy = centre_to_front(x, y, angle, 4.0)
        out.append(VehicleState("ego", fx, fy, angle, 4.0, 2.0, 1.5, v, a, (255, 0, 0, 255)))
    return out


def run(states: list[VehicleState], seed: int, config: SensorConfig | None = None):
    sensors = Sensors(config, seed=seed)
    est, truth, raw = [], [], []
    for s in states:
        e, t = sensors.read(s, DT)
        est.append(e)
        truth.append(t)
        raw.append(sensors.last_measurement)
    return np.array(est), np.array(truth), np.array(raw)


def rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    err = a - b
    err[:, 2] = np.arctan2(np.sin(err[:, 2]), np.cos(err[:, 2]))  # heading error on the circle
    return np.sqrt(np.mean(err**2, axis=0))


def test_columns_and_truth() -> None:
    assert STATE_COLUMNS == ("x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
    s = VehicleState("v", 10.0, 0.0, 90.0, 4.0, 2.0, 1.5, 5.0, 1.0, (0, 0, 0, 255))
    assert true_state(s) == pytest.approx([8.0, 0.0, 0.0, 5.0, 1.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_estimate_beats_raw_sensors(seed: int) -> None:
    cfg = SensorConfig()
    est, truth, raw = run(drive(), seed, cfg)
    e, r = rmse(est[20:], truth[20:]), rmse(raw[20:], truth[20:])  # after a 1 s settling time
    # raw sensors are as noisy as configured
    assert r[0] == pytest.approx(cfg.gnss_std_m, rel=0.15) and r[3] == pytest.approx(cfg.wheel_speed_std_mps, rel=0.15)
    # fused estimate: every column beats its raw sensor, position and speed by more than 2x
    assert np.all(e < r), (e, r)
    assert e[0] < 0.5 * cfg.gnss_std_m and e[1] < 0.5 * cfg.gnss_std_m
    assert e[3] < 0.5 * cfg.wheel_speed_std_mps
    assert e[2] < 0.8 * cfg.heading_std_rad
    assert e[4] < 0.9 * cfg.imu_accel_std_mps2


def test_heading_wraps_at_pi() -> None:
    # Westbound: the true heading is ±pi, so noisy compass readings straddle the wrap every step.
    est, truth, _ = run(drive(yaw0=math.pi, seconds=12.0), seed=3)
    e = rmse(est[20:], truth[20:])
    assert e[2] < SensorConfig().heading_std_rad
    assert np.all(np.abs(est[:, 2]) <= math.pi + 1e-9)
    assert e[0] < 0.5 and e[3] < 0.2


def test_same_seed_same_numbers_other_seed_differs() -> None:
    states = drive(seconds=3.0)
    a, _, _ = run(states, seed=7)
    b, _, _ = run(states, seed=7)
    c, _, _ = run(states, seed=8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_first_read_resets_and_bad_dt() -> None:
    states = drive(seconds=1.0)
    sensors = Sensors(seed=0)
    est, truth = sensors.read(states[0], DT)
    assert est.shape == truth.shape == (5,)
    assert est[:2] == pytest.approx(truth[:2], abs=4 * SensorConfig().gnss_std_m)
    with pytest.raises(ValueError, match="dt_s"):
        sensors.read(states[1], 0.0)


@pytest.mark.parametrize("field", ["gnss_std_m", "heading_std_rad", "wheel_speed_std_mps", "imu_accel_std_mps2"])
def test_bad_config(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SensorConfig(**{field: 0.0})


@pytest.mark.parametrize("dim", [2, 6])
def test_the_filter_is_filterpys_to_the_bit(dim):
    """LinearKalman's predict/update give filterpy's KalmanFilter's numbers exactly (the same
    operations), over a random walk of transitions, noises and readings, with and without a per-call R."""
    from filterpy.kalman import KalmanFilter

    from risk_plugin.sim.sensors import LinearKalman

    rng = np.random.default_rng(dim)
    ours, theirs = LinearKalman(dim), KalmanFilter(dim_x=dim, dim_z=dim)
    a = rng.normal(size=(dim, dim))
    for f in (ours, theirs):
        f.x = rng.normal(size=dim) if f is ours else ours.x.copy()
        f.P = a @ a.T + np.eye(dim)
        f.H = np.eye(dim)
        f.R = np.diag(rng.uniform(0.1, 1.0, dim)) if f is ours else ours.R.copy()
    for step in range(50):
        F = np.eye(dim) + 0.05 * rng.normal(size=(dim, dim))
        q = rng.normal(size=(dim, dim))
        ours.F = theirs.F = F
        ours.Q = theirs.Q = 0.01 * q @ q.T
        ours.predict()
        theirs.predict()
        z = rng.normal(size=dim)
        r = np.diag(rng.uniform(0.1, 1.0, dim)) if step % 2 else None
        ours.update(z, R=r)
        theirs.update(z.copy(), R=r)
        assert np.array_equal(ours.x, theirs.x) and np.array_equal(ours.P, theirs.P)
