"""The 2-D time to collision of oriented boxes under constant velocity, against times worked out by hand.

Cars are 4.5 x 1.8 m: half a length is 2.25 m, half a width 0.9 m.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from render.poses import VehicleState, centre_to_front
from risk_plugin.sim.ttc2d import ttc_2d, ttc_2d_many

L, W = 4.5, 1.8
EAST, NORTH, WEST = 90.0, 0.0, 270.0


def one(ego, ego_v, other, other_v, **kw) -> float:
    return float(ttc_2d_many(np.array(ego, dtype=float), np.array(ego_v, dtype=float),
                             np.array([other], dtype=float), np.array([other_v], dtype=float), **kw)[0])


def car(vid: str, x: float, y: float, angle_deg: float, speed: float) -> VehicleState:
    """A car whose footprint centre is at (x, y)."""
    fx, fy = centre_to_front(x, y, angle_deg, L)
    return VehicleState(vid, fx, fy, angle_deg, L, W, 1.5, speed, 0.0, (255, 255, 255, 255))


def test_head_on():
    # centres 50 m apart: fronts 50 - 4.5 = 45.5 m apart, closing at 10 + 15 = 25 m/s -> 1.82 s
    t = one((0, 0, 0, L, W), (10, 0), (50, 0, math.pi, L, W), (-15, 0))
    assert t == pytest.approx(45.5 / 25.0)


def test_follower_closing_on_its_leader():
    # centres 20 m apart: bumper gap 20 - 4.5 = 15.5 m, closing at 15 - 10 = 5 m/s -> 3.1 s
    assert one((0, 0, 0, L, W), (15, 0), (20, 0, 0, L, W), (10, 0)) == pytest.approx(3.1)
    # the same seen from the leader: the follower comes from behind
    assert one((20, 0, 0, L, W), (10, 0), (0, 0, 0, L, W), (15, 0)) == pytest.approx(3.1)


def test_diverging_and_parallel_never_meet():
    assert one((0, 0, 0, L, W), (10, 0), (20, 0, 0, L, W), (15, 0)) == math.inf    # the leader pulls away
    assert one((0, 0, 0, L, W), (10, 0), (-20, 0, math.pi, L, W), (-10, 0)) == math.inf  # back to back
    # side by side, centres 3.5 m apart across (a 1.7 m gap), at different speeds: never across
    assert one((0, 0, 0, L, W), (10, 0), (-10, 3.5, 0, L, W), (20, 0)) == math.inf
    # the same lane but 2 m to the side: y-extents [-0.9, 0.9] and [1.1, 2.9] never overlap
    assert one((0, 0, 0, L, W), (15, 0), (20, 2.0, 0, L, W), (10, 0)) == math.inf


def test_overlapping_now_is_zero_even_when_diverging():
    # centres 3 m apart: 4.5 m long boxes overlap by 1.5 m
    assert one((0, 0, 0, L, W), (15, 0), (3, 0, 0, L, W), (10, 0)) == 0.0
    assert one((0, 0, 0, L, W), (10, 0), (3, 0, 0, L, W), (15, 0)) == 0.0
    # touching (shared edge x = 2.25) and closing: 0 as well
    assert one((0, 0, 0, L, W), (15, 0), (4.5, 0, 0, L, W), (10, 0)) == 0.0


def test_stationary_car_parked_across_the_lane():
    # turned 90°, its x-extent is its width: [29.1, 30.9]; the ego's front (2.25) reaches 29.1 after
    # (29.1 - 2.25) / 10 = 2.685 s; their y-extents ([-0.9, 0.9] in [-2.25, 2.25]) overlap all along
    assert one((0, 0, 0, L, W), (10, 0), (30, 0, math.pi / 2, L, W), (0, 0)) == pytest.approx(2.685)


def test_perpendicular_crossing_that_meets():
    # ego heads east from (-30, 0) at 10: it is over the crossing car's x-extent [-0.9, 0.9] from
    # (30 - 2.25 - 0.9) / 10 = 2.685 s to (30 + 2.25 + 0.9) / 10 = 3.315 s.
    # the other heads north from (0, -25) at 8: over the ego's y-extent [-0.9, 0.9] from
    # (25 - 2.25 - 0.9) / 8 = 2.73125 s to (25 + 2.25 + 0.9) / 8 = 3.51875 s.
    # both hold from the later entry: 2.73125 s.
    t = one((-30, 0, 0, L, W), (10, 0), (0, -25, math.pi / 2, L, W), (0, 8))
    assert t == pytest.approx(2.73125)


def test_perpendicular_crossing_that_misses():
    # the other starts at (0, -60): it reaches the ego's lane only at (60 - 2.25 - 0.9) / 10 = 5.685 s,
    # long after the ego has left its path (3.315 s): no collision
    assert one((-30, 0, 0, L, W), (10, 0), (0, -60, math.pi / 2, L, W), (0, 10)) == math.inf
    # and the other way round: it passes (leaves the ego's y-extent at (5 + 2.25 + 0.9) / 10 = 0.815 s)
    # before the ego arrives (2.685 s)
    assert one((-30, 0, 0, L, W), (10, 0), (0, -5, math.pi / 2, L, W), (0, 10)) == math.inf


def test_oblique_car_is_met_on_its_own_axes():
    # a car turned 45° standing 20 m ahead on the ego's line (c = s = 1/sqrt 2). Its corner nearest the
    # ego, centre - 2.25 (c, s) + 0.9 (-s, c) = (20 - 3.15 c, -1.35 c) = (17.773, -0.955), lies
    # 0.055 m outside the ego's width (y = -0.9): the ego's front-right corner meets that car's side
    # edge (direction (1, 1) from the corner) at x = 17.773 + 0.055 = 17.827, after
    # (17.827 - 2.25) / 10 = 1.558 s, not when the front reaches the corner's x (1.552 s).
    c = math.cos(math.pi / 4)
    x_contact = 20 - 3.15 * c + (1.35 * c - 0.9)
    t = one((0, 0, 0, L, W), (10, 0), (20, 0, math.pi / 4, L, W), (0, 0))
    assert t == pytest.approx((x_contact - 2.25) / 10)
    assert t > (20 - 3.15 * c - 2.25) / 10


def test_horizon():
    # 200 m behind at 5 m/s closing: (200 - 4.5) / 5 = 39.1 s, beyond the 10 s horizon
    args = ((0, 0, 0, L, W), (15, 0), (200, 0, 0, L, W), (10, 0))
    assert one(*args) == math.inf
    assert one(*args, horizon_s=60.0) == pytest.approx(39.1)
    # a meeting at 3.1 s is inside a 3.2 s horizon, outside a 3.0 s one
    near = ((0, 0, 0, L, W), (15, 0), (20, 0, 0, L, W), (10, 0))
    assert one(*near, horizon_s=3.2) == pytest.approx(3.1)
    assert one(*near, horizon_s=3.0) == math.inf


def test_many_boxes_at_once_give_each_its_own_time():
    ego, v = np.array([0, 0, 0, L, W], float), np.array([15, 0], float)
    boxes = np.array([[20, 0, 0, L, W], [50, 0, math.pi, L, W], [20, 0, 0, L, W], [3, 0, 0, L, W]], float)
    vel = np.array([[10, 0], [-10, 0], [20, 0], [10, 0]], float)
    # 15.5 / 5; 45.5 / 25; pulling away; overlapping now
    np.testing.assert_allclose(ttc_2d_many(ego, v, boxes, vel), [3.1, 45.5 / 25, math.inf, 0.0])
    assert ttc_2d_many(ego, v, np.zeros((0, 5)), np.zeros((0, 2))).shape == (0,)


def test_ttc_2d_over_states_takes_the_nearest_in_time_within_range():
    ego = car("ego", 0.0, 0.0, EAST, 15.0)
    leader = car("leader", 20.0, 0.0, EAST, 10.0)       # 15.5 m gap at 5 m/s: 3.1 s
    beside = car("beside", 5.0, 3.5, EAST, 15.0)        # nearest in distance, never meets
    far = car("far", 70.0, 0.0, WEST, 30.0)             # (70 - 4.5) / 45 = 1.456 s, but 70 m away
    t, who = ttc_2d(ego, [ego, leader, beside, far])
    assert (t, who) == (pytest.approx(3.1), "leader")
    t, who = ttc_2d(ego, [ego, leader, beside, far], range_m=80.0)
    assert (t, who) == (pytest.approx(65.5 / 45.0), "far")


def test_ttc_2d_with_no_foe():
    ego = car("ego", 0.0, 0.0, EAST, 15.0)
    assert ttc_2d(ego, []) == (math.inf, None)
    assert ttc_2d(ego, [ego]) == (math.inf, None)
    others = [car("beside", 5.0, 3.5, EAST, 15.0), car("gone", 30.0, 0.0, EAST, 25.0)]
    assert ttc_2d(ego, others) == (math.inf, None)
    # a foe on a collision course but beyond the horizon is none
    assert ttc_2d(ego, [car("slow", 55.0, 0.0, EAST, 10.0)]) == (math.inf, None)  # 50.5 / 5 = 10.1 s
