"""The bridge end to end with real pybullet: who sees what, determinism, pool bounds, clients."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from render.bridge import Bridge, BridgeConfig
from render.camera import CameraConfig
from render.errors import RenderError
from render.pool import PoolConfig
from risk_plugin.sim.net import read_net_layout

SMALL = BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))
BLUE = (0, 0, 255, 255)


@pytest.fixture(scope="module")
def bridge(net_path: Path):
    with Bridge(read_net_layout(net_path), SMALL) as br:
        yield br


@pytest.fixture()
def ego(make_vehicle):
    # Eastbound on W2C (lane centre y = 148.25), 20 m before the junction centre.
    return make_vehicle("ego", 130.0, 148.25, 90.0, color=(255, 255, 0, 255))


def test_car_front_right_seen_by_right_not_left(bridge: Bridge, ego, make_vehicle, count_pixels) -> None:
    # Northbound on S2C, 21.75 m ahead and 13.25 m to the right: bearing -31°.
    foe = make_vehicle("foe", 151.75, 135.0, 0.0)
    bridge.sync([ego, foe], ["ego"])
    img = bridge.render("ego")
    assert count_pixels(img["right"], "red") + count_pixels(img["dash"], "red") >= 3
    assert count_pixels(img["right"], "red") >= 3
    assert count_pixels(img["left"], "red") == 0


def test_car_front_left_seen_by_left_not_right(bridge: Bridge, ego, make_vehicle, count_pixels) -> None:
    # Southbound on N2C, 18.25 m ahead and 16.75 m to the left: bearing +42.5°.
    foe = make_vehicle("foe", 148.25, 165.0, 180.0, color=BLUE)
    bridge.sync([ego, foe], ["ego"])
    img = bridge.render("ego")
    assert count_pixels(img["left"], "blue") >= 3
    assert count_pixels(img["right"], "blue") == 0


def test_car_straight_ahead_in_dash(bridge: Bridge, ego, make_vehicle, count_pixels) -> None:
    bridge.sync([ego, make_vehicle("lead", 145.0, 148.25, 90.0)], ["ego"])
    img = bridge.render("ego")
    assert count_pixels(img["dash"], "red") >= 10
    assert count_pixels(img["left"], "red") == 0 and count_pixels(img["right"], "red") == 0


def test_ego_hidden_in_own_cameras_but_seen_by_others(bridge: Bridge, make_vehicle, count_pixels) -> None:
    red_ego = make_vehicle("a", 130.0, 148.25, 90.0)  # red
    follower = make_vehicle("b", 118.0, 148.25, 90.0, color=BLUE)
    bridge.sync([red_ego, follower], ["a", "b"])
    own = bridge.render("a")
    assert all(count_pixels(im, "red") == 0 for im in own.values())
    assert count_pixels(own["dash"], "blue") == 0  # b is behind a
    seen_by_b = bridge.render("b")
    assert count_pixels(seen_by_b["dash"], "red") >= 10  # a was restored after its own render
    assert count_pixels(seen_by_b["dash"], "blue") == 0


def test_output_format(bridge: Bridge, ego) -> None:
    bridge.sync([ego], ["ego"])
    img = bridge.render("ego")
    assert list(img) == ["left", "dash", "right"]
    for im in img.values():
        assert im.shape == (32, 32, 3) and im.dtype == np.uint8 and im.flags["C_CONTIGUOUS"]
    mounts = bridge.camera_mounts("ego")
    assert mounts["dash"].x_m == pytest.approx(0.6) and mounts["left"].y_m == pytest.approx(1.1)


def test_same_scene_gives_identical_bytes(net_path: Path, bridge: Bridge, ego, make_vehicle) -> None:
    states = [ego, make_vehicle("foe", 151.75, 135.0, 0.0), make_vehicle("x", 160.0, 151.75, 270.0, color=BLUE)]
    bridge.sync(states, ["ego"])
    first = bridge.render("ego")
    again = bridge.render("ego")
    with Bridge(read_net_layout(net_path), SMALL) as other:
        other.sync(list(reversed(states)), ["ego"])
        fresh = other.render("ego")
    for name in first:
        assert first[name].tobytes() == again[name].tobytes() == fresh[name].tobytes()


def test_range_filter(net_path: Path, ego, make_vehicle) -> None:
    cfg = BridgeConfig(camera=SMALL.camera, range_m=50.0)
    with Bridge(read_net_layout(net_path), cfg) as br:
        near = make_vehicle("near", 170.0, 151.75, 270.0)  # 40 m from the ego
        far = make_vehicle("far", 200.0, 151.75, 270.0)  # 70 m
        assert br.sync([ego, near, far], ["ego"]) == {"ego", "near"}
        assert br.sync([ego, near, far], []) == set()  # nobody equipped: nothing mirrored
        assert br.sync([near, far], ["ego"]) == set()  # equipped id not in the states is ignored
        with pytest.raises(RenderError, match="not mirrored"):
            br.render("ego")


def test_full_pool_drops_farthest(net_path: Path, ego, make_vehicle) -> None:
    cfg = BridgeConfig(camera=SMALL.camera, pool=PoolConfig(max_bodies=3))
    with Bridge(read_net_layout(net_path), cfg) as br:
        others = [make_vehicle(f"v{d}", 130.0 - d, 148.25, 90.0) for d in (40, 10, 30, 20)]
        assert br.sync([ego, *others], ["ego"]) == {"ego", "v10", "v20"}
        assert br.dropped == 2


def test_a_newly_equipped_vehicle_is_drawn_when_the_pool_is_full(net_path: Path, ego, make_vehicle) -> None:
    """A full pool of vehicles near one equipped car must not keep a second equipped car (that
    joins later, far away) from its body: the farthest mirrored vehicles give theirs up."""
    cfg = BridgeConfig(camera=SMALL.camera, pool=PoolConfig(max_bodies=3))
    with Bridge(read_net_layout(net_path), cfg) as br:
        near = [make_vehicle(f"v{d}", 130.0 - d, 148.25, 90.0) for d in (10, 20, 30)]
        assert br.sync([ego, *near], ["ego"]) == {"ego", "v10", "v20"}
        other = make_vehicle("b", 150.0, 100.0, 0.0, dims=(7.1, 2.4, 2.4))  # another size class too
        mirrored = br.sync([ego, *near, other], ["ego", "b"])
        assert {"ego", "b"} <= mirrored and len(mirrored) <= 3 + 1
        assert set(br.render("b")) == {"left", "dash", "right"}
        assert br.pool.n_bodies <= 3 + 1  # past the cap only for an equipped vehicle


def test_body_count_bounded_under_churn(net_path: Path, ego, make_vehicle) -> None:
    sizes = [(4.5, 1.8, 1.5), (7.1, 2.4, 2.4), (2.2, 0.9, 1.5)]
    with Bridge(read_net_layout(net_path), SMALL) as br:
        counts = []
        for step in range(400):  # ids enter and leave; some steps nobody but the ego is around
            ids = [i for i in range(step, step + 8) if (i * 7 + step) % 5 != 0]
            states = [ego] + [make_vehicle(f"v{i}", 100.0 + 5 * (i % 8), 151.75, 270.0, dims=sizes[i % 3]) for i in ids]
            br.sync(states, ["ego"])
            if step % 50 == 0:
                br.render("ego")
            counts.append(br.n_bodies)
        assert max(counts) == counts[-1] == counts[100]
        assert br.n_bodies == len(br.scene_bodies) + br.pool.n_bodies
        assert br.pool.n_bodies <= 1 + 3 * 8


def test_several_bridges_are_independent(net_path: Path, ego, make_vehicle, count_pixels) -> None:
    a = Bridge(read_net_layout(net_path), SMALL)
    b = Bridge(read_net_layout(net_path), SMALL)
    try:
        assert a.client_id != b.client_id
        a.sync([ego, make_vehicle("lead", 145.0, 148.25, 90.0)], ["ego"])
        b.sync([ego], ["ego"])
        assert count_pixels(a.render("ego")["dash"], "red") >= 10
        assert count_pixels(b.render("ego")["dash"], "red") == 0
        a.close()
        a.close()  # idempotent
        with pytest.raises(RenderError, match="closed"):
            a.render("ego")
        assert b.render("ego")["dash"].shape == (32, 32, 3)
    finally:
        a.close()
        b.close()


def test_tick_renders_every_equipped(bridge: Bridge, ego, make_vehicle) -> None:
    other = make_vehicle("b", 118.0, 148.25, 90.0, color=BLUE)
    frames = bridge.tick([ego, other], ["ego", "b", "not-there"])
    assert set(frames) == {"ego", "b"} and set(frames["b"]) == {"left", "dash", "right"}


def test_egl_renders_or_fails_clearly(net_path: Path) -> None:
    """renderer='egl' either draws the scene (road and ground too, not only cars) or raises a
    RenderError naming the fallback; run apart so an EGL driver crash cannot take pytest down."""
    script = textwrap.dedent(f"""
        import numpy as np
        from render.bridge import Bridge, BridgeConfig
        from render.camera import CameraConfig
        from render.errors import RenderError
        from render.poses import VehicleState
        from risk_plugin.sim.net import read_net_layout
        try:
            cfg = BridgeConfig(camera=CameraConfig(width_px=16, height_px=16, renderer="egl"))
            with Bridge(read_net_layout({str(net_path)!r}), cfg) as br:
                br.sync([VehicleState("e", 132.0, 148.25, 90.0, 4.0, 2.0, 1.5, 0.0, 0.0, (255, 0, 0, 255))], ["e"])
                img = br.render("e")["right"].astype(int)
                green = int(np.sum((img[..., 1] > img[..., 0] + 20) & (img[..., 1] > img[..., 2] + 20)))
                print("RESULT OK", img.shape, green > 0)
        except RenderError as exc:
            print("RESULT ERROR", exc)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT"))
    assert line == "RESULT OK (16, 16, 3) True" or ("egl" in line.lower() and "tiny" in line), line
