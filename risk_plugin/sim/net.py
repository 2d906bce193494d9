"""Reading a SUMO ``.net.xml`` into the plain :class:`render.scene.NetLayout` the renderer draws.

Kept out of ``render`` so that the renderer imports nothing of SUMO: this module is the only
user of sumolib's net reader. Errors name the file in one line.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from render.scene import LaneLayout, NetGeometry, NetLayout, SceneStyle, net_geometry
from risk_plugin.errors import UserError


def _is_sidewalk(lane) -> bool:  # sumolib Lane
    allowed = getattr(lane, "_allowed", None)
    return bool(allowed) and set(allowed) <= {"pedestrian", "wheelchair"}


def _has_opposite(edge) -> bool:  # sumolib Edge
    """Two-way road: an edge runs from this edge's end back to its start (its leftmost border is a centre line)."""
    if edge.getBidi() is not None:
        return False
    frm, to = edge.getFromNode(), edge.getToNode()
    return any(o.getToNode() is frm and o.getFunction() == "" for o in to.getOutgoing())


def _read_net(path: Path):  # -> sumolib Net
    if not path.is_file():
        raise UserError(f"SUMO net file not found: {path}")
    import sumolib

    try:
        net = sumolib.net.readNet(str(path), withInternal=True)
    except Exception as exc:  # sumolib raises SAX, Key and Value errors for broken files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UserError(f"cannot read SUMO net file {path}: {msg}") from None
    if not any(e.getFunction() == "" for e in net.getEdges(withInternal=True)):
        raise UserError(f"SUMO net file {path} contains no road edges (is it a .net.xml?)")
    return net


def read_net_layout(path: str | Path) -> NetLayout:
    """Every lane and junction outline of a SUMO net, in sumolib's order (the scene's draw order)."""
    path = Path(path)
    net = _read_net(path)
    lanes: list[LaneLayout] = []
    for edge in net.getEdges(withInternal=True):
        function = edge.getFunction()
        edge_lanes = edge.getLanes()
        two_way = function == "" and _has_opposite(edge)  # only road edges have road opposites
        for lane in edge_lanes:
            lanes.append(LaneLayout(
                shape=np.asarray(lane.getShape(), dtype=np.float64).reshape(-1, 2), width_m=float(lane.getWidth()),
                index=int(lane.getIndex()), n_lanes=len(edge_lanes), function=function,
                sidewalk=_is_sidewalk(lane), two_way=two_way))
    junctions = []
    for node in net.getNodes():
        shape = node.getShape()
        if shape and len(shape) >= 3:
            junctions.append(np.asarray(shape, dtype=np.float64).reshape(-1, 2)[:, :2])
    return NetLayout(path=str(path), lanes=tuple(lanes), junctions=tuple(junctions))


def load_net_geometry(path: str | Path, style: SceneStyle | None = None) -> NetGeometry:
    """Read a SUMO net and compute its static scene meshes (net coordinates)."""
    return net_geometry(read_net_layout(path), style)


def junction_types(net_file: str | Path) -> dict[str, str]:
    """{junction id: type} of a SUMO net (plain or gzipped), internal junctions left out."""
    import gzip
    import xml.etree.ElementTree as ET

    path = Path(net_file)
    opener = gzip.open if path.suffix == ".gz" else open
    out: dict[str, str] = {}
    try:
        with opener(path, "rb") as f:
            for _, el in ET.iterparse(f, events=("end",)):
                if el.tag == "junction" and el.get("type") != "internal":
                    out[str(el.get("id"))] = str(el.get("type"))
                el.clear()
    except (OSError, ET.ParseError, EOFError) as exc:
        raise UserError(f"cannot read the junctions of net {path}: {exc}") from None
    return out
