"""Culling: the ground wedge of a camera worked out by hand, and culled renders equal to unculled ones."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from render.bridge import Bridge, BridgeConfig, camera_wedge, visible_circles
from render.camera import CameraConfig
from risk_plugin.sim.net import read_net_layout

WEDGE = {"eye_xy": (0.0, 0.0), "yaw_rad": 0.0, "half_angle_rad": math.radians(30.0), "reach_m": 100.0}


@pytest.mark.parametrize(("centre", "radius", "seen"), [
    ((50.0, 0.0), 1.0, True),    # straight ahead
    ((0.0, 50.0), 1.0, False),   # 90° off
    ((50.0, 28.0), 0.0, True),   # bearing atan(28/50) = 29.25° < 30°
    ((50.0, 31.0), 0.0, False),  # bearing 31.80°
    ((50.0, 31.0), 2.0, True),   # + asin(2 / 58.83) = 1.95° of span: 31.80° <= 31.95°
    ((150.0, 0.0), 40.0, False),  # near edge 110 m > 100 m reach
    ((150.0, 0.0), 51.0, True),  # near edge 99 m
    ((-10.0, 0.0), 11.0, True),  # behind, but the eye is inside the circle
    ((-50.0, 0.0), 5.0, False),  # behind
])
def test_visible_circles_by_hand(centre: tuple[float, float], radius: float, seen: bool) -> None:
    assert visible_circles(np.array([centre]), np.array([radius]), **WEDGE).tolist() == [seen]


def test_wedge_turns_with_the_camera() -> None:
    left = {**WEDGE, "yaw_rad": math.radians(45.0)}
    got = visible_circles(np.array([(30.0, 30.0), (30.0, -30.0)]), np.zeros(2), **left)
    assert got.tolist() == [True, False]
    assert visible_circles(np.array([(-50.0, 0.0)]), np.zeros(1), **{**WEDGE, "half_angle_rad": math.pi / 2}).all()


def test_default_camera_wedge_by_hand() -> None:
    # tan 30° = 0.57735; cos 2° - 0.57735 sin 2° = 0.97924; atan2(0.57735, 0.97924) = 30.53°, + 1° margin;
    # far plane corners 150 * sqrt(1 + 1/3 + 1/3) = 193.65 m, + 1 m
    half, reach = camera_wedge(CameraConfig())
    assert math.degrees(half) == pytest.approx(31.53, abs=0.01)
    assert reach == pytest.approx(194.65, abs=0.01)
    assert camera_wedge(CameraConfig(pitch_deg=-80.0))[0] == math.pi  # looking down: no angular bound


def test_culled_render_is_pixel_identical(net_path: Path, make_vehicle) -> None:
    """Cars all around several egos (ahead, beside, behind, far away): every camera's image with
    culling equals the image without it, and culling did switch things off."""
    rng = np.random.default_rng(0)
    cars = [make_vehicle("e0", 130.0, 148.25, 90.0), make_vehicle("e1", 151.75, 120.0, 0.0),
            make_vehicle("e2", 148.25, 175.0, 180.0)]
    for i in range(40):
        cars.append(make_vehicle(f"c{i}", float(rng.uniform(0, 300)), float(rng.uniform(0, 300)),
                                 float(rng.uniform(0, 360)), color=(int(rng.integers(256)), 0, 0, 255)))
    egos = ["e0", "e1", "e2"]
    images, culled = {}, {}
    for cull in (False, True):
        cfg = BridgeConfig(camera=CameraConfig(width_px=32, height_px=32), range_m=1e4, cull=cull)
        with Bridge(read_net_layout(net_path), cfg) as br:
            br.sync(cars, egos)
            images[cull] = [br.render(e) for e in egos for _ in range(2)]  # twice: switching back and forth
            culled[cull] = br.culled
    for a, b in zip(images[True], images[False], strict=True):
        for cam in a:
            np.testing.assert_array_equal(a[cam], b[cam])
    assert culled[False] == 0 and culled[True] > 0


def test_bad_tile_size() -> None:
    from render.errors import RenderError

    with pytest.raises(RenderError, match="scene_tile_m"):
        BridgeConfig(scene_tile_m=0.0)


def test_rig_wedge_by_hand(net_path: Path, make_vehicle) -> None:
    """4 × 2 × 1.5 m car heading east at the origin: eyes at (0.6, ±1.1) and (0.6, 0), so r = 1.2530 m;
    half-angle 45° + 31.53° = 76.53°, tan = 4.1715; apex b = 1.2530 + 1.2530 / 4.1715 = 1.5534 m behind
    the centre; reach 194.65 + 1.2530 + 1.5534 = 197.46 m."""
    with Bridge(read_net_layout(net_path), BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))) as br:
        car = make_vehicle("e", 100.0, 50.0, 90.0)
        w = br._rig_wedge(car, (0.0, 0.0))
    assert w["eye_xy"] == (pytest.approx(-1.5534, abs=1e-3), pytest.approx(0.0, abs=1e-9))
    assert w["yaw_rad"] == pytest.approx(0.0)
    assert math.degrees(w["half_angle_rad"]) == pytest.approx(76.53, abs=0.01)
    assert w["reach_m"] == pytest.approx(197.46, abs=0.01)


def test_culled_car_moves_only_when_drawn(net_path: Path, make_vehicle, count_pixels) -> None:
    """A car behind the ego is culled and its body is left where it was; once it drives into view
    (in a new colour) the image equals that of a bridge that only ever saw it there."""
    import pybullet as p

    ego = make_vehicle("e", 130.0, 148.25, 90.0)  # heading east
    behind = make_vehicle("c", 100.0, 148.25, 90.0)
    ahead = make_vehicle("c", 140.0, 148.25, 90.0, color=(0, 0, 255, 255))
    cfg = BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))
    with Bridge(read_net_layout(net_path), cfg) as br:
        br.sync([ego, make_vehicle("c", 160.0, 148.25, 90.0)], ["e"])
        br.render("e")  # drawn ahead once: its body is at x = 160 - origin
        body = br.pool.body_of("c")
        drawn_at = p.getBasePositionAndOrientation(body, physicsClientId=br.client_id)[0]
        br.sync([ego, behind], ["e"])
        br.render("e")
        assert p.getBasePositionAndOrientation(body, physicsClientId=br.client_id)[0] == pytest.approx(drawn_at)
        assert not br.pool.is_shown(body)
        br.sync([ego, ahead], ["e"])
        moved = br.render("e")
        x, y = br.to_local(140.0, 148.25)
        assert p.getBasePositionAndOrientation(body, physicsClientId=br.client_id)[0][:2] == pytest.approx((x, y))
    with Bridge(read_net_layout(net_path), cfg) as fresh:
        fresh.sync([ego, ahead], ["e"])
        expected = fresh.render("e")
    for cam in expected:
        np.testing.assert_array_equal(moved[cam], expected[cam])
    assert sum(count_pixels(img, "blue") for img in moved.values()) > 10  # the car is in the picture
