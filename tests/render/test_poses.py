"""SUMO ↔ pybullet pose conversions against numbers worked out by hand."""
from __future__ import annotations

import math

import pytest

from render.poses import VehicleState, centre_to_front, front_to_centre, sumo_angle_to_yaw, yaw_to_sumo_angle


@pytest.mark.parametrize(
    ("angle_deg", "yaw"),
    [(0.0, math.pi / 2), (90.0, 0.0), (180.0, -math.pi / 2), (270.0, math.pi), (45.0, math.pi / 4), (360.0, math.pi / 2)],
)
def test_sumo_angle_to_yaw_hand_values(angle_deg: float, yaw: float) -> None:
    assert sumo_angle_to_yaw(angle_deg) == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize("angle_deg", [0.0, 12.5, 90.0, 179.0, 181.0, 270.0, 359.5])
def test_angle_round_trip(angle_deg: float) -> None:
    assert yaw_to_sumo_angle(sumo_angle_to_yaw(angle_deg)) == pytest.approx(angle_deg, abs=1e-9)


def test_front_to_centre_hand_values() -> None:
    # Heading east (angle 90): the centre is half a length behind the front, along -x.
    assert front_to_centre(10.0, 0.0, 90.0, 4.0) == pytest.approx((8.0, 0.0))
    # Heading north (angle 0): behind means -y.
    assert front_to_centre(0.0, 10.0, 0.0, 4.0) == pytest.approx((0.0, 8.0))
    # Heading south-west (angle 225): yaw -135°, centre is +√2 in x and y from the front.
    assert front_to_centre(0.0, 0.0, 225.0, 4.0) == pytest.approx((math.sqrt(2), math.sqrt(2)))


@pytest.mark.parametrize("angle_deg", [0.0, 33.0, 90.0, 200.0, 300.0])
def test_front_centre_round_trip(angle_deg: float) -> None:
    cx, cy = front_to_centre(3.0, -7.0, angle_deg, 4.6)
    assert centre_to_front(cx, cy, angle_deg, 4.6) == pytest.approx((3.0, -7.0))
    assert math.hypot(cx - 3.0, cy + 7.0) == pytest.approx(2.3)


def test_vehicle_state_properties() -> None:
    s = VehicleState("v", 10.0, 0.0, 90.0, 4.0, 2.0, 1.5, 5.0, 0.0, (255, 0, 0, 255))
    assert s.yaw_rad == pytest.approx(0.0)
    assert s.centre_xy == pytest.approx((8.0, 0.0))
