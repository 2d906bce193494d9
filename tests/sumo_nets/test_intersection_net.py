"""The committed net is exactly what netconvert builds from the plain-XML sources."""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import sumolib

from risk_plugin.sim.session import sumo_binary

NETS = Path(__file__).resolve().parents[2] / "sumo_nets"


def _body(path: Path) -> str:
    # netconvert stamps a comment header (date, config); compare everything after it.
    return re.sub(r"<!--.*?-->", "", path.read_text(), count=1, flags=re.S).strip()


def test_rebuild_matches_committed_net(tmp_path):
    for name in ("intersection.nod.xml", "intersection.edg.xml", "intersection.netccfg"):
        shutil.copy(NETS / name, tmp_path / name)
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-c", "intersection.netccfg"], cwd=tmp_path, check=True,
                   capture_output=True)
    assert _body(tmp_path / "intersection.net.xml") == _body(NETS / "intersection.net.xml")


def test_geometry_of_the_intersection():
    net = sumolib.net.readNet(str(NETS / "intersection.net.xml"))
    assert tuple(net.getLocationOffset()) == (150.0, 150.0)
    centre = tuple(net.getNode("C").getCoord())
    assert centre == (150.0, 150.0)
    for edge in net.getEdges():
        assert edge.getLaneNumber() == 1
        lane = edge.getLane(0)
        assert lane.getWidth() == 3.5
        assert 140.0 <= lane.getLength() <= 150.0  # 150 m arm minus half the junction
    # the eastbound approach runs on y = 150 - 3.5/2
    shape = net.getEdge("W2C").getLane(0).getShape()
    assert all(abs(y - 148.25) < 1e-6 for _, y in shape)
