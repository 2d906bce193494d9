"""Pure pose maths between SUMO and pybullet (docs/architecture.md §3 'Coordinates').

SUMO reports the front-bumper centre and an angle in degrees clockwise from north; pybullet is
z-up with yaw counter-clockwise from +x.  ``yaw = radians(90 - angle)`` and
``centre = front - (length/2)·(cos yaw, sin yaw)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one SUMO step, in SUMO network coordinates (metres, degrees)."""

    vehicle_id: str
    x_front_m: float
    y_front_m: float
    angle_deg: float  # clockwise from north, SUMO convention
    length_m: float
    width_m: float
    height_m: float
    speed_mps: float
    accel_mps2: float
    color: tuple[int, int, int, int]
    type_id: str = "DEFAULT_VEHTYPE"

    # Cached: a state is read by the pair search, the bridge and the sensors several times a frame,
    # and each read was two trigonometric calls (cached_property writes the instance's __dict__,
    # which a frozen dataclass allows; the fields, equality and hash are untouched).
    @cached_property
    def yaw_rad(self) -> float:
        return sumo_angle_to_yaw(self.angle_deg)

    @cached_property
    def centre_xy(self) -> tuple[float, float]:
        return _back_along(self.x_front_m, self.y_front_m, self.yaw_rad, 0.5 * self.length_m)


def sumo_angle_to_yaw(angle_deg: float) -> float:
    """SUMO heading (deg, clockwise from north) -> yaw (rad, counter-clockwise from +x), in (-pi, pi]."""
    raw = math.radians(90.0 - angle_deg)
    yaw = math.atan2(math.sin(raw), math.cos(raw))
    return math.pi if yaw <= -math.pi else yaw  # atan2 gives -pi for angle 270; keep the documented range


def yaw_to_sumo_angle(yaw_rad: float) -> float:
    """Inverse of :func:`sumo_angle_to_yaw`, in [0, 360)."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def front_to_centre(x_front: float, y_front: float, angle_deg: float, length_m: float) -> tuple[float, float]:
    """Front-bumper centre -> geometric centre of the vehicle footprint."""
    return _back_along(x_front, y_front, sumo_angle_to_yaw(angle_deg), 0.5 * length_m)


def _back_along(x: float, y: float, yaw_rad: float, distance_m: float) -> tuple[float, float]:
    return (x - distance_m * math.cos(yaw_rad), y - distance_m * math.sin(yaw_rad))


def centre_to_front(x_centre: float, y_centre: float, angle_deg: float, length_m: float) -> tuple[float, float]:
    """Geometric centre -> front-bumper centre (inverse of :func:`front_to_centre`)."""
    yaw = sumo_angle_to_yaw(angle_deg)
    return (x_centre + 0.5 * length_m * math.cos(yaw), y_centre + 0.5 * length_m * math.sin(yaw))
