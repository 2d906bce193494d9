"""Static pybullet scene built once from any SUMO net: ground, road surface, lane markings.

Geometry is computed with numpy in SUMO network coordinates from a :class:`NetLayout` — lanes
and junction outlines as plain arrays, read from a ``.net.xml`` by ``risk_plugin.sim.net`` (render
itself reads no SUMO files and imports nothing of SUMO) — by :func:`net_geometry`, and
turned into pybullet bodies (:func:`build_scene`): one triangle mesh per colour and square tile, so
that the bridge can switch off (alpha 0, which TinyRenderer skips outright) every tile a camera
cannot see: TinyRenderer's cost grows with every triangle it is given, in view or not.
The origin shift for float precision is *not* applied here: the bridge translates the geometry
(:meth:`NetGeometry.translated`) with the same offset it applies to vehicles.

Colours are chosen so that vehicles stand out: green ground, dark grey asphalt, white markings.
Centre lines are drawn as a *double white* line rather than yellow because SUMO's default
vehicle colour is yellow and a yellow line would read as a car to a pixel-based model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.errors import RenderError

RGBA = tuple[float, float, float, float]

# Mesh names; build_scene creates one body per mesh and tile (or per chunk of a very large piece).
GROUND = "ground"
ROAD = "road"
SIDEWALK = "sidewalk"
MARKING = "marking"
CENTRE_LINE = "centre_line"

_MAX_VERTICES_PER_SHAPE = 60_000  # keep each pybullet mesh well inside its buffers


@dataclass(frozen=True, kw_only=True)
class SceneStyle:
    """Colours (RGBA 0..1), heights and marking sizes of the static scene."""

    ground_rgba: RGBA = (0.33, 0.55, 0.28, 1.0)
    road_rgba: RGBA = (0.27, 0.27, 0.29, 1.0)
    sidewalk_rgba: RGBA = (0.55, 0.55, 0.52, 1.0)
    marking_rgba: RGBA = (0.95, 0.95, 0.95, 1.0)
    centre_line_rgba: RGBA = (0.95, 0.95, 0.95, 1.0)
    road_z_m: float = 0.02  # above the ground to avoid z-fighting
    marking_z_m: float = 0.04
    marking_width_m: float = 0.15
    marking_inset_m: float = 0.12  # marking centre line this far inside the lane border
    dash_on_m: float = 3.0
    dash_off_m: float = 6.0
    ground_margin_m: float = 300.0  # ground extends this far beyond the net's bounding box
    ground_tile_m: float = 100.0

    def __post_init__(self) -> None:
        for name in ("ground_rgba", "road_rgba", "sidewalk_rgba", "marking_rgba", "centre_line_rgba"):
            rgba = getattr(self, name)
            if len(rgba) != 4 or not all(0.0 <= float(c) <= 1.0 for c in rgba):
                raise RenderError(f"SceneStyle.{name} must be 4 numbers in [0, 1], got {rgba!r}")
        if not 0.0 <= self.road_z_m < self.marking_z_m:
            raise RenderError("SceneStyle needs 0 <= road_z_m < marking_z_m")
        if self.marking_width_m <= 0 or self.dash_on_m <= 0 or self.dash_off_m < 0:
            raise RenderError("SceneStyle marking sizes must be positive")
        if self.ground_tile_m <= 0 or self.ground_margin_m < 0:
            raise RenderError("SceneStyle ground sizes must be positive")


@dataclass(frozen=True)
class Mesh:
    """One coloured triangle mesh: vertices (N, 3) metres, triangles (M, 3) counter-clockwise from above."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    rgba: RGBA

    def translated(self, dx: float, dy: float) -> Mesh:
        return Mesh(self.name, self.vertices + np.array([dx, dy, 0.0]), self.triangles, self.rgba)


@dataclass(frozen=True)
class NetGeometry:
    """Static scene of one net, in SUMO network coordinates unless :meth:`translated`."""

    path: str
    boundary: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the road network
    meshes: tuple[Mesh, ...] = field(default=())

    @property
    def centre_xy(self) -> tuple[float, float]:
        """Centre of the net's bounding box: the origin the bridge shifts to."""
        xmin, ymin, xmax, ymax = self.boundary
        return (0.5 * (xmin + xmax), 0.5 * (ymin + ymax))

    def translated(self, dx: float, dy: float) -> NetGeometry:
        xmin, ymin, xmax, ymax = self.boundary
        return NetGeometry(
            self.path, (xmin + dx, ymin + dy, xmax + dx, ymax + dy), tuple(m.translated(dx, dy) for m in self.meshes)
        )

    def mesh(self, name: str) -> Mesh | None:
        return next((m for m in self.meshes if m.name == name), None)

    @property
    def n_triangles(self) -> int:
        return int(sum(len(m.triangles) for m in self.meshes))


# ----------------------------------------------------------------------------------------- geometry
class _MeshBuilder:
    """Accumulates 2-D triangles at a fixed height and emits one :class:`Mesh`."""

    def __init__(self, name: str, z: float, rgba: RGBA) -> None:
        self.name, self.z, self.rgba = name, z, rgba
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._n = 0

    def add(self, xy: np.ndarray, tris: np.ndarray) -> None:
        if len(tris) == 0:
            return
        tris = _ccw(xy, tris)
        if len(tris) == 0:
            return
        self._verts.append(xy)
        self._tris.append(tris + self._n)
        self._n += len(xy)

    def build(self) -> Mesh | None:
        if not self._tris:
            return None
        xy = np.concatenate(self._verts)
        verts = np.column_stack([xy, np.full(len(xy), self.z)])
        return Mesh(self.name, verts, np.concatenate(self._tris).astype(np.int64), self.rgba)


def _ccw(xy: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Drop degenerate triangles and orient the rest counter-clockwise seen from +z (normals up)."""
    a, b, c = xy[tris[:, 0]], xy[tris[:, 1]], xy[tris[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(cross) > 1e-9
    tris = tris[keep].copy()
    flip = cross[keep] < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris


def _clean(points: np.ndarray) -> np.ndarray:
    """Remove consecutive duplicate points (zero-length segments have no direction)."""
    if len(points) < 2:
        return points
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6
    return points[keep]


def _miter_normals(points: np.ndarray, miter_limit: float = 3.0) -> np.ndarray:
    """Per-vertex left normals scaled so offset lines keep their width around bends."""
    seg = np.diff(points, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    seg_n = np.column_stack([-seg[:, 1], seg[:, 0]])
    normals = np.empty_like(points)
    normals[0], normals[-1] = seg_n[0], seg_n[-1]
    if len(points) > 2:
        m = seg_n[:-1] + seg_n[1:]
        norm = np.linalg.norm(m, axis=1, keepdims=True)
        m = np.where(norm > 1e-9, m / np.maximum(norm, 1e-12), seg_n[1:])
        cos_half = np.sum(m * seg_n[1:], axis=1, keepdims=True)
        normals[1:-1] = m / np.maximum(cos_half, 1.0 / miter_limit)
    return normals


def polyline_strip(points: np.ndarray, half_width: float, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Quad strip of ``2*half_width`` around a polyline shifted ``offset`` to its left.

    Returns (vertices (2n, 2), triangles (2(n-1), 3)); empty arrays for degenerate input.
    """
    pts = _clean(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if len(pts) < 2:
        return np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    nrm = _miter_normals(pts)
    left = pts + (offset + half_width) * nrm
    right = pts + (offset - half_width) * nrm
    n = len(pts)
    verts = np.concatenate([right, left])  # right_i = i, left_i = n + i
    i = np.arange(n - 1)
    tris = np.concatenate([np.column_stack([i, i + 1, n + i + 1]), np.column_stack([i, n + i + 1, n + i])])
    return verts, tris.astype(np.int64)


def dashes(points: np.ndarray, on_m: float, off_m: float) -> list[np.ndarray]:
    """Cut a polyline into dashes of ``on_m`` separated by gaps of ``off_m`` (by arc length)."""
    pts = _clean(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if len(pts) < 2:
        return []
    if off_m <= 0:
        return [pts]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    total = cum[-1]
    out: list[np.ndarray] = []
    start = 0.5 * off_m  # start with half a gap so dashes stay clear of junction edges
    while start < total:
        end = min(start + on_m, total)
        inner = pts[(cum > start) & (cum < end)]
        a = np.array([np.interp(start, cum, pts[:, 0]), np.interp(start, cum, pts[:, 1])])
        b = np.array([np.interp(end, cum, pts[:, 0]), np.interp(end, cum, pts[:, 1])])
        out.append(np.vstack([a, inner, b]))
        start = end + off_m
    return out


def triangulate_polygon(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple polygon (e.g. a junction shape) with earcut."""
    import mapbox_earcut

    pts = _clean(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if len(pts) >= 2 and np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    if len(pts) < 3:
        return np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    x, y = pts[:, 0], pts[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    if area < 1e-3:
        return np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    idx = mapbox_earcut.triangulate_float64(pts, np.array([len(pts)], dtype=np.uint32))
    return pts, np.asarray(idx, dtype=np.int64).reshape(-1, 3)


def _ground(boundary: tuple[float, float, float, float], style: SceneStyle) -> Mesh:
    """Ground as a grid of tiles: small triangles keep TinyRenderer's near-plane clipping well-behaved."""
    xmin, ymin, xmax, ymax = boundary
    m = style.ground_margin_m
    nx = max(1, math.ceil((xmax - xmin + 2 * m) / style.ground_tile_m))
    ny = max(1, math.ceil((ymax - ymin + 2 * m) / style.ground_tile_m))
    xs = np.linspace(xmin - m, xmax + m, nx + 1)
    ys = np.linspace(ymin - m, ymax + m, ny + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    v00 = (j * (nx + 1) + i).ravel()
    v10, v01, v11 = v00 + 1, v00 + nx + 1, v00 + nx + 2
    tris = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
    return Mesh(GROUND, np.column_stack([xy, np.zeros(len(xy))]), tris.astype(np.int64), style.ground_rgba)


@dataclass(frozen=True)
class LaneLayout:
    """One lane of a net: its centre line and what the scene draws around it."""

    shape: np.ndarray  # N×2 centre line, net coordinates
    width_m: float
    index: int  # 0 = rightmost lane of its edge
    n_lanes: int  # lanes of its edge
    function: str  # the edge's SUMO function: "" for a road, "internal", "walkingarea", ...
    sidewalk: bool  # only pedestrians may use it
    two_way: bool  # its edge has an opposite road edge: the left border is a centre line


@dataclass(frozen=True)
class NetLayout:
    """What the scene needs of a SUMO net: every lane (internal ones too) and junction outlines."""

    path: str
    lanes: tuple[LaneLayout, ...]
    junctions: tuple[np.ndarray, ...]  # polygons (M×2) of the junction shapes with >= 3 points


def net_geometry(layout: NetLayout, style: SceneStyle | None = None) -> NetGeometry:
    """The static scene meshes of a net (net coordinates); a RenderError when it has no lanes."""
    style = style or SceneStyle()
    road = _MeshBuilder(ROAD, style.road_z_m, style.road_rgba)
    sidewalk = _MeshBuilder(SIDEWALK, style.road_z_m, style.sidewalk_rgba)
    marking = _MeshBuilder(MARKING, style.marking_z_m, style.marking_rgba)
    centre = _MeshBuilder(CENTRE_LINE, style.marking_z_m, style.centre_line_rgba)
    hw = 0.5 * style.marking_width_m

    xs: list[float] = []
    ys: list[float] = []
    for lane in layout.lanes:
        shape = lane.shape
        if len(shape) < 2:
            continue
        xs.extend(shape[:, 0])
        ys.extend(shape[:, 1])
        half = 0.5 * lane.width_m
        target = sidewalk if (lane.function == "walkingarea" or lane.sidewalk) else road
        target.add(*polyline_strip(shape, half))
        if lane.function != "" or target is sidewalk:
            continue  # no markings inside junctions or on footpaths
        inner = half - style.marking_inset_m
        if lane.index == 0:  # right road edge: solid
            marking.add(*polyline_strip(shape, hw, -inner))
        else:  # divider between lanes of one direction: dashed, drawn by the right-hand lane's neighbour
            for dash in dashes(shape, style.dash_on_m, style.dash_off_m):
                marking.add(*polyline_strip(dash, hw, -half))
        if lane.index == lane.n_lanes - 1:  # left border: centre line of a two-way road, else an edge line
            (centre if lane.two_way else marking).add(*polyline_strip(shape, hw, inner))

    for pts in layout.junctions:
        xs.extend(pts[:, 0])
        ys.extend(pts[:, 1])
        road.add(*triangulate_polygon(pts))

    if not xs:
        raise RenderError(f"SUMO net file {layout.path} has no lane geometry")
    boundary = (float(min(xs)), float(min(ys)), float(max(xs)), float(max(ys)))
    meshes = [_ground(boundary, style)] + [b.build() for b in (road, sidewalk, marking, centre)]
    return NetGeometry(layout.path, boundary, tuple(m for m in meshes if m is not None))


# ------------------------------------------------------------------------------------------ pybullet
@dataclass(frozen=True)
class SceneBody:
    """One static scene body and the circle (local frame) that holds all its triangles, for culling."""

    body: int
    mesh: str
    rgba: RGBA
    centre_xy: tuple[float, float]
    radius_m: float


def build_scene(geometry: NetGeometry, *, client: int, tile_m: float | None = None) -> list[SceneBody]:
    """Create the static, collision-free pybullet bodies of the scene; returns them with their bounds.

    ``tile_m``: each mesh is cut into square tiles of this side (a triangle goes to the tile of its
    centroid), one body per tile, so the bridge can stop drawing the tiles a camera cannot see;
    ``None``: one body per mesh. A very large piece is chunked further.
    Meshes go through a temporary Wavefront OBJ file rather than ``vertices=``: pybullet's EGL
    renderer only loads meshes from files, and one path for both renderers keeps them alike.
    The files are deleted as soon as pybullet has read them.
    """
    import tempfile

    from render._pybullet import load

    p = load()

    if tile_m is not None and not tile_m > 0:
        raise RenderError(f"scene tile size must be > 0 m, got {tile_m}")
    bodies: list[SceneBody] = []
    with tempfile.TemporaryDirectory(prefix="risk_plugin_scene_") as tmp:
        for m_idx, mesh in enumerate(geometry.meshes):
            pieces = [c for t in _tiles(mesh.vertices, mesh.triangles, tile_m) for c in _chunks(*t)]
            for c_idx, (verts, tris) in enumerate(pieces):
                obj = Path(tmp) / f"{m_idx}_{mesh.name}_{c_idx}.obj"
                _write_obj(obj, verts, tris)
                shape = p.createVisualShape(
                    p.GEOM_MESH, fileName=str(obj), rgbaColor=list(mesh.rgba), specularColor=[0.0, 0.0, 0.0],
                    physicsClientId=client,
                )
                if shape < 0:
                    raise RenderError(f"pybullet could not create the {mesh.name} mesh of {geometry.path}")
                lo, hi = verts[:, :2].min(axis=0), verts[:, :2].max(axis=0)
                centre = 0.5 * (lo + hi)
                radius = float(np.max(np.linalg.norm(verts[:, :2] - centre, axis=1)))
                bodies.append(SceneBody(p.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, physicsClientId=client),
                                        mesh.name, mesh.rgba, (float(centre[0]), float(centre[1])), radius))
    return bodies


def _tiles(verts: np.ndarray, tris: np.ndarray, tile_m: float | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a mesh by the square tile (side ``tile_m``) of each triangle's centroid (re-indexed)."""
    if tile_m is None or len(tris) == 0:
        return [(verts, tris)]
    centroid = verts[tris].mean(axis=1)[:, :2]
    cell = np.floor(centroid / tile_m).astype(np.int64)
    _, which = np.unique(cell, axis=0, return_inverse=True)
    which = which.ravel()
    return [_submesh(verts, tris[which == k]) for k in range(int(which.max()) + 1)]


def _submesh(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices these triangles use, and the triangles re-indexed into them."""
    used, inverse = np.unique(tris.ravel(), return_inverse=True)
    return verts[used], inverse.reshape(-1, 3)


def _write_obj(path: Path, verts: np.ndarray, tris: np.ndarray) -> None:
    """Minimal OBJ: vertices (0.1 mm), one upward normal, 1-based triangle faces."""
    lines = ["v {:.4f} {:.4f} {:.4f}".format(*v) for v in verts]
    lines.append("vn 0 0 1")
    lines.extend("f {}//1 {}//1 {}//1".format(*(t + 1)) for t in tris)
    path.write_text("\n".join(lines) + "\n")


def _chunks(verts: np.ndarray, tris: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a mesh into pieces of at most ``_MAX_VERTICES_PER_SHAPE`` vertices (re-indexed)."""
    if len(verts) <= _MAX_VERTICES_PER_SHAPE:
        return [(verts, tris)]
    per = _MAX_VERTICES_PER_SHAPE // 3
    return [_submesh(verts, tris[start : start + per]) for start in range(0, len(tris), per)]
