"""Shared helpers for the render tests: the shipped net and hand-placed vehicles."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from render.poses import VehicleState, centre_to_front

NET = Path(__file__).resolve().parents[2] / "sumo_nets" / "intersection.net.xml"
RED = (255, 0, 0, 255)
BLUE = (0, 0, 255, 255)


def vehicle(vid: str, cx: float, cy: float, angle_deg: float, color=RED, dims=(4.0, 2.0, 1.5)) -> VehicleState:
    """A vehicle whose footprint centre is at (cx, cy) in net coordinates."""
    length, width, height = dims
    fx, fy = centre_to_front(cx, cy, angle_deg, length)
    return VehicleState(vid, fx, fy, angle_deg, length, width, height, 0.0, 0.0, color)


def red_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((r > 90) & (g < 40) & (b < 40)))


def blue_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((b > 90) & (r < 40) & (g < 40)))


@pytest.fixture(scope="session")
def make_vehicle():
    """Factory: ``make_vehicle(id, cx, cy, angle_deg, color=RED, dims=(4, 2, 1.5))``."""
    return vehicle


@pytest.fixture(scope="session")
def count_pixels():
    """``count_pixels(img, "red"|"blue")``: pixels of a pure car colour (shaded) in an image."""
    return lambda img, colour: {"red": red_pixels, "blue": blue_pixels}[colour](img)


@pytest.fixture(scope="session")
def net_path() -> Path:
    assert NET.is_file(), NET
    return NET
