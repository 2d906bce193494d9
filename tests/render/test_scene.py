"""Static scene geometry from SUMO nets, bad-net errors, and what an empty world looks like."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from render.bridge import Bridge, BridgeConfig
from render.camera import CameraConfig
from render.scene import (
    CENTRE_LINE,
    GROUND,
    MARKING,
    ROAD,
    SceneStyle,
    dashes,
    polyline_strip,
    triangulate_polygon,
)
from risk_plugin.errors import UserError
from risk_plugin.sim.net import load_net_geometry, read_net_layout

# A one-way, two-lane, 100 m road (no opposite direction) written by hand, as netconvert would.
ONE_WAY_NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,100.00,0.00" origBoundary="0.00,0.00,100.00,0.00" projParameter="!"/>
    <edge id="a" from="A" to="B" priority="-1">
        <lane id="a_0" index="0" speed="13.89" length="100.00" width="3.20" shape="0.00,-4.80 100.00,-4.80"/>
        <lane id="a_1" index="1" speed="13.89" length="100.00" width="3.20" shape="0.00,-1.60 100.00,-1.60"/>
    </edge>
    <junction id="A" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-6.40"/>
    <junction id="B" type="dead_end" x="100.00" y="0.00" incLanes="a_0 a_1" intLanes="" shape="100.00,-6.40 100.00,0.00"/>
</net>
"""


def test_polyline_strip_straight_hand_numbers() -> None:
    verts, tris = polyline_strip(np.array([[0.0, 0.0], [10.0, 0.0]]), 1.0)
    # right side first, then left side
    assert verts == pytest.approx(np.array([[0, -1], [10, -1], [0, 1], [10, 1]], dtype=float))
    assert tris.shape == (2, 3)


def test_polyline_strip_offset_and_miter() -> None:
    verts, _ = polyline_strip(np.array([[0.0, 0.0], [10.0, 0.0]]), 0.5, offset=2.0)
    assert verts[:, 1] == pytest.approx([1.5, 1.5, 2.5, 2.5])
    # 90° left bend at (10, 0): the miter keeps the width, corners at (11, -1) and (9, 1).
    verts, tris = polyline_strip(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 1.0)
    assert verts[1] == pytest.approx([11.0, -1.0])
    assert verts[4] == pytest.approx([9.0, 1.0])
    assert tris.shape == (4, 3)


def test_dashes_hand_numbers() -> None:
    d = dashes(np.array([[0.0, 0.0], [30.0, 0.0]]), 3.0, 6.0)
    # start after half a gap: [3, 6], [12, 15], [21, 24]
    assert [(seg[0, 0], seg[-1, 0]) for seg in d] == [pytest.approx((3, 6)), pytest.approx((12, 15)), pytest.approx((21, 24))]


def test_triangulate_square_and_degenerate() -> None:
    pts, tris = triangulate_polygon(np.array([[0, 0], [2, 0], [2, 2], [0, 2], [0, 0]], dtype=float))
    assert len(pts) == 4 and tris.shape == (2, 3)
    _, tris = triangulate_polygon(np.array([[0, 0], [0, 3], [0, 0]], dtype=float))  # SUMO dead-end shape
    assert len(tris) == 0


def _area(mesh) -> float:
    v, t = mesh.vertices[:, :2], mesh.triangles
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert np.all(cross > 0), "triangles must be counter-clockwise from above"
    return float(0.5 * cross.sum())


def test_intersection_geometry(net_path: Path) -> None:
    g = load_net_geometry(net_path)
    assert g.boundary == pytest.approx((0.0, 0.0, 300.0, 300.0))
    assert g.centre_xy == pytest.approx((150.0, 150.0))
    names = {m.name for m in g.meshes}
    assert {GROUND, ROAD, MARKING, CENTRE_LINE} <= names
    # 8 arms of 142.5 m × 3.5 m, plus the junction and internal lanes on top: at least 3990 m².
    assert _area(g.mesh(ROAD)) > 8 * 142.5 * 3.5
    style = SceneStyle()
    assert np.all(g.mesh(ROAD).vertices[:, 2] == style.road_z_m)
    assert np.all(g.mesh(MARKING).vertices[:, 2] == style.marking_z_m)
    # the double centre line: one 142.5 m line per approach edge, 0.15 m wide
    assert _area(g.mesh(CENTRE_LINE)) == pytest.approx(8 * 142.5 * 0.15, rel=1e-6)
    shifted = g.translated(-150.0, -150.0)
    assert shifted.boundary == pytest.approx((-150.0, -150.0, 150.0, 150.0))
    assert shifted.mesh(ROAD).vertices[:, :2].mean(axis=0) == pytest.approx(
        g.mesh(ROAD).vertices[:, :2].mean(axis=0) - 150.0)


def test_any_net_one_way_two_lanes(tmp_path: Path, make_vehicle) -> None:
    path = tmp_path / "oneway.net.xml"
    path.write_text(ONE_WAY_NET)
    g = load_net_geometry(path)
    assert g.mesh(CENTRE_LINE) is None  # one-way: no centre line
    assert _area(g.mesh(ROAD)) == pytest.approx(100.0 * 6.4)
    # two solid 100 m edge lines plus the divider's dashes: 3 m long at 3, 12, ..., 93 m (11 of them)
    assert len(dashes(np.array([[0.0, 0.0], [100.0, 0.0]]), 3.0, 6.0)) == 11
    assert _area(g.mesh(MARKING)) == pytest.approx(0.15 * (200.0 + 11 * 3.0), rel=1e-6)
    with Bridge(read_net_layout(path), BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))) as br:
        assert br.origin_xy == pytest.approx((50.0, -3.2))
        br.sync([make_vehicle("ego", 20.0, -4.8, 90.0)], ["ego"])
        img = br.render("ego")["dash"]
        assert img.shape == (32, 32, 3) and img.dtype == np.uint8


def test_missing_net_names_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.net.xml"
    with pytest.raises(UserError, match="not found") as err:
        load_net_geometry(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(UserError):
        Bridge(read_net_layout(path))


@pytest.mark.parametrize(
    "text", ["", "<net><edge id='a'", "not xml at all", "<routes><vType id='car'/></routes>"],
    ids=["empty", "truncated", "garbage", "routes-file"],
)
def test_malformed_net_names_file(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.net.xml"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        load_net_geometry(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg


def _palette_pixel(px: np.ndarray, palette: list[np.ndarray]) -> bool:
    """True if the pixel is a shaded version (0.8..1.05 brightness) of a palette colour, or the white sky."""
    if np.all(px == 255):
        return True
    for colour in palette:
        k = float(px @ colour) / float(colour @ colour)
        if 0.8 <= k <= 1.05 and np.abs(px - k * colour).max() < 6.0:
            return True
    return False


def test_empty_world_shows_only_road_and_ground(net_path: Path, make_vehicle, count_pixels) -> None:
    style = SceneStyle()
    palette = [np.array(c[:3]) * 255.0 for c in
               (style.ground_rgba, style.road_rgba, style.marking_rgba, style.centre_line_rgba, style.sidewalk_rgba)]
    with Bridge(read_net_layout(net_path), BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))) as br:
        ego = make_vehicle("ego", 130.0, 148.25, 90.0)  # red, but hidden in its own cameras
        br.sync([ego], ["ego"])
        images = br.render("ego")
    for name, img in images.items():
        pixels = img.reshape(-1, 3).astype(float)
        unique = np.unique(pixels, axis=0)
        assert all(_palette_pixel(px, palette) for px in unique), (name, unique)
        assert count_pixels(img, "red") == 0 and count_pixels(img, "blue") == 0
    dash = images["dash"].reshape(-1, 3).astype(float)
    road = np.array(style.road_rgba[:3]) * 255.0
    ground = np.array(style.ground_rgba[:3]) * 255.0
    assert any(_palette_pixel(px, [road]) for px in dash)
    assert any(_palette_pixel(px, [ground]) for px in np.unique(images["right"].reshape(-1, 3).astype(float), axis=0))
