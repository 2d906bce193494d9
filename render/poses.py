"""Pure pose maths between SUMO and pybullet (docs/architecture.md §3 'Coordinates').

SUMO reports the front-bumper centre and an angle in degrees clockwise from north; pybullet is
z-up with yaw counter-clockwise from +x.  ``yaw = radians(90 - angle)`` and
``centre = front - (length/2)·(cos yaw, sin yaw)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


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

    @property
    def yaw_rad(self) -> float:
        return sumo_angle_to_yaw(self.angle_deg)

    @property
    def centre_xy(self) -> tuple[float, float]:
        return front_to_centre(self.x_front_m, self.y_front_m, self.angle_deg, self.length_m)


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
    yaw = sumo_angle_to_yaw(angle_deg)
    return (x_front - 0.5 * length_m * math.cos(yaw), y_front - 0.5 * length_m * math.sin(yaw))


def centre_to_front(x_centre: float, y_centre: float, angle_deg: float, length_m: float) -> tuple[float, float]:
    """Geometric centre -> front-bumper centre (inverse of :func:`front_to_centre`)."""
    yaw = sumo_angle_to_yaw(angle_deg)
    return (x_centre + 0.5 * length_m * math.cos(yaw), y_centre + 0.5 * length_m * math.sin(yaw))
