"""The radar of the other vehicles: closest approach, closing speed and the ego frame worked out by
hand, its noise seeded and apart from the Kalman sensors' draws."""
from __future__ import annotations

import math

import numpy as np
import pytest

from render.poses import VehicleState, centre_to_front
from risk_plugin.sim.radar import RADAR_COLUMNS, Radar, RadarConfig, kinematics

EXACT = RadarConfig(position_std_m=0.0, velocity_std_mps=0.0)


def _car(vid: str, cx: float, cy: float, angle_deg: float, speed: float, length: float = 4.0, width: float = 2.0):
    fx, fy = centre_to_front(cx, cy, angle_deg, length)
    return VehicleState(vid, fx, fy, angle_deg, length, width, 1.5, speed, 0.0, (255, 0, 0, 255))


def _row(ego: VehicleState, *others: VehicleState, config: RadarConfig = EXACT, box_m: float = 1.0) -> dict:
    """The exact row of ``ego`` (index 0); the first other vehicle plays the box-nearest one."""
    centres, vel, yaws = kinematics([ego, *others])
    _, exact = Radar(config, seed=0).read(0, centres, vel, yaws, 1 if others else None, box_m)
    return dict(zip(RADAR_COLUMNS, exact.tolist(), strict=True))


def test_head_on_closes_at_the_sum_of_speeds_and_meets_in_the_middle():
    """Ego eastbound (SUMO angle 90°) at 10 m/s, a car 50 m ahead westbound at 10 m/s: the gap
    closes at 20 m/s, they meet head-on (miss 0) in 50 / 20 = 2.5 s; the car is dead ahead."""
    r = _row(_car("ego", 0, 0, 90, 10), _car("o", 50, 0, 270, 10), box_m=46.0)
    assert r["radar_range_m"] == pytest.approx(46.0)
    assert r["radar_closing_mps"] == pytest.approx(20.0)
    assert r["cpa_time_s"] == pytest.approx(2.5)
    assert r["cpa_miss_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["cpa_rel_speed_mps"] == pytest.approx(20.0)
    assert (r["cpa_x_m"], r["cpa_y_m"]) == (pytest.approx(50.0), pytest.approx(0.0, abs=1e-9))
    assert r["radar_count"] == 0.0  # 50 m is beyond the 30-m count


def test_crossing_car_on_a_collision_course():
    """Ego eastbound at 10 m/s; a northbound car (angle 0°) at 10 m/s, 20 m ahead and 20 m to the
    right: relative position (20, -20), relative velocity (-10, 10) → t = 400 / 200 = 2 s, miss 0;
    the centre distance 28.28 m shrinks at (200 + 200) / 28.28 = 14.14 m/s."""
    r = _row(_car("ego", 0, 0, 90, 10), _car("o", 20, -20, 0, 10))
    assert r["cpa_time_s"] == pytest.approx(2.0)
    assert r["cpa_miss_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["radar_closing_mps"] == pytest.approx(400 / math.hypot(20, 20))
    assert r["cpa_rel_speed_mps"] == pytest.approx(math.hypot(10, 10))
    assert (r["cpa_x_m"], r["cpa_y_m"]) == (pytest.approx(20.0), pytest.approx(-20.0))  # ahead, on the right
    assert r["radar_count"] == 1.0  # 28.3 m: within 30


def test_passing_a_parked_car_and_one_behind_that_falls_back():
    """A parked car 28 m ahead, 3 m to the left: passed in 2.8 s at 3 m. A car 20 m behind at 5 m/s
    falls back (the gap opens at 5 m/s): its closest approach is now (t = 0, 20 m). The parked car
    is the closest approach; the one behind, made the nearest, opens at -5 m/s."""
    ego = _car("ego", 0, 0, 90, 10)
    behind, parked = _car("b", -20, 0, 90, 5), _car("p", 28, 3, 90, 0)
    r = _row(ego, behind, parked)
    assert r["radar_closing_mps"] == pytest.approx(-5.0)
    assert r["cpa_time_s"] == pytest.approx(2.8)
    assert r["cpa_miss_m"] == pytest.approx(3.0)
    assert (r["cpa_x_m"], r["cpa_y_m"]) == (pytest.approx(28.0), pytest.approx(3.0))
    assert r["radar_count"] == 2.0  # both within 30 m (28.2 and 20)
    alone = _row(ego, behind)  # the receding car alone: closest approach is now
    assert (alone["cpa_time_s"], alone["cpa_miss_m"]) == (0.0, pytest.approx(20.0))


def test_look_ahead_is_capped_at_the_horizon():
    """A parked car 59 m dead ahead, ego at 10 m/s: met in 5.9 s, but with a 2-s horizon the
    closest approach looked at is 2 s ahead, 59 - 20 = 39 m away."""
    ego, parked = _car("ego", 0, 0, 90, 10), _car("p", 59, 0, 90, 0)
    assert _row(ego, parked)["cpa_time_s"] == pytest.approx(5.9)
    r = _row(ego, parked, config=RadarConfig(horizon_s=2.0, position_std_m=0.0, velocity_std_mps=0.0))
    assert (r["cpa_time_s"], r["cpa_miss_m"]) == (pytest.approx(2.0), pytest.approx(39.0))


def test_ego_frame_follows_the_heading():
    """Ego northbound (SUMO angle 0°, yaw +90°): a car 30 m north is dead ahead (x = 30, y = 0);
    one 5 m west is on its left (x = 0, y = +5)."""
    ego = _car("ego", 0, 0, 0, 10)
    r = _row(ego, _car("o", 0, 30, 180, 10))
    assert (r["cpa_x_m"], r["cpa_y_m"]) == (pytest.approx(30.0), pytest.approx(0.0, abs=1e-9))
    r = _row(ego, _car("o", -5, 0, 0, 10))
    assert (r["cpa_x_m"], r["cpa_y_m"]) == (pytest.approx(0.0, abs=1e-9), pytest.approx(5.0))


def test_nothing_in_range_reads_as_far_and_never_closer():
    cfg = EXACT
    want = [cfg.range_m, 0.0, cfg.horizon_s, cfg.range_m, 0.0, cfg.range_m, 0.0, 0.0]
    assert _row(_car("ego", 0, 0, 90, 10)) == dict(zip(RADAR_COLUMNS, want, strict=True))  # alone
    far = _row(_car("ego", 0, 0, 90, 10), _car("o", 200, 0, 270, 30), box_m=196.0)  # beyond 60 m
    assert far == dict(zip(RADAR_COLUMNS, want, strict=True))
    assert all(math.isfinite(v) for v in far.values())


def test_noise_is_seeded_and_only_on_the_measured_row():
    ego, other = _car("ego", 0, 0, 90, 10), _car("o", 20, -20, 0, 10)
    centres, vel, yaws = kinematics([ego, other])

    def reads(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
        radar = Radar(RadarConfig(), seed=seed)
        return [radar.read(0, centres, vel, yaws, 1, 27.0) for _ in range(50)]

    a, b, c = reads(3), reads(3), reads(4)
    assert all(np.array_equal(x[0], y[0]) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x[0], y[0]) for x, y in zip(a, c, strict=True))
    exact = a[0][1]
    assert all(np.array_equal(t, exact) for _, t in a)  # the exact row does not move
    noisy = np.stack([m for m, _ in a])
    assert np.allclose(noisy.mean(axis=0)[:2], exact[:2], atol=0.3)  # unbiased, about the configured spread
    assert 0.1 < noisy[:, 0].std() < 0.6  # range: 0.3 m
    assert np.array_equal(noisy[:, 7], np.full(50, exact[7]))


@pytest.mark.parametrize("field, value", [("range_m", 0.0), ("horizon_s", -1.0), ("count_within_m", math.nan),
                                          ("position_std_m", -0.1), ("velocity_std_mps", math.inf)])
def test_impossible_radar_is_refused(field, value):
    with pytest.raises(ValueError, match=f"RadarConfig.{field}"):
        RadarConfig(**{field: value})
