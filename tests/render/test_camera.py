"""Camera mounts from vehicle dimensions, against hand numbers for a 4 × 2 × 1.5 m car."""
from __future__ import annotations

import math

import numpy as np
import pytest

from render.camera import (
    CAMERA_NAMES,
    CameraConfig,
    camera_mounts,
    camera_world_pose,
    mount_columns,
    mount_vector,
)
from render.errors import RenderError


def test_mounts_for_4x2x1p5_car() -> None:
    m = camera_mounts(4.0, 2.0, 1.5)
    assert list(m) == ["left", "dash", "right"]
    # x = 4/2 - 0.35*4 = 0.6; mirrors 0.1 m beyond the 1 m half width; heights 0.6*1.5 and 0.8*1.5.
    assert (m["left"].x_m, m["left"].y_m, m["left"].z_m) == pytest.approx((0.6, 1.1, 0.9))
    assert (m["dash"].x_m, m["dash"].y_m, m["dash"].z_m) == pytest.approx((0.6, 0.0, 1.2))
    assert (m["right"].x_m, m["right"].y_m, m["right"].z_m) == pytest.approx((0.6, -1.1, 0.9))
    assert m["left"].yaw_rad == pytest.approx(math.pi / 4)
    assert m["dash"].yaw_rad == pytest.approx(0.0)
    assert m["right"].yaw_rad == pytest.approx(-math.pi / 4)


def test_mount_vector_matches_columns() -> None:
    m = camera_mounts(4.0, 2.0, 1.5)
    vec = mount_vector(m)
    cols = mount_columns(CAMERA_NAMES)
    assert vec.shape == (len(cols),) == (15,)
    assert cols[:5] == ["left_x_m", "left_y_m", "left_z_m", "left_yaw_rad", "left_pitch_rad"]
    assert vec[cols.index("right_y_m")] == pytest.approx(-1.1)
    assert vec[cols.index("dash_z_m")] == pytest.approx(1.2)


def test_camera_subset_and_order() -> None:
    m = camera_mounts(4.0, 2.0, 1.5, CameraConfig(cameras=("right", "dash")))
    assert list(m) == ["right", "dash"]


def test_world_pose_rotates_with_vehicle() -> None:
    # Vehicle heading north (yaw +90°) at (10, 20): the left mirror sits at -x, the right at +x.
    m = camera_mounts(4.0, 2.0, 1.5, CameraConfig(pitch_deg=0.0))
    eye, direction = camera_world_pose(m["left"], 10.0, 20.0, math.pi / 2)
    assert eye == pytest.approx(np.array([10.0 - 1.1, 20.0 + 0.6, 0.9]))
    # yaw 90° + 45° = 135°: looking north-west
    assert direction == pytest.approx(np.array([-math.sqrt(0.5), math.sqrt(0.5), 0.0]))
    eye, _ = camera_world_pose(m["right"], 10.0, 20.0, math.pi / 2, ground_z=0.5)
    assert eye == pytest.approx(np.array([10.0 + 1.1, 20.0 + 0.6, 1.4]))


@pytest.mark.parametrize(
    "kwargs",
    [{"cameras": ("rear",)}, {"cameras": ()}, {"width_px": 0}, {"fov_deg": 0.0}, {"near_m": 5.0, "far_m": 1.0},
     {"renderer": "opengl"}],
)
def test_bad_camera_config(kwargs: dict) -> None:
    with pytest.raises(RenderError):
        CameraConfig(**kwargs)
