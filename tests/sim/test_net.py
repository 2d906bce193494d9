"""The net reader (risk_plugin/sim/net.py): the junction types of a net, plain or gzipped."""
from __future__ import annotations

import gzip

import pytest

from risk_plugin.errors import UserError
from risk_plugin.sim.net import junction_types


def test_junction_types_of_a_net_plain_or_gzipped(tmp_path):
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path / "net")
    net = cfg.parent / "t.net.xml"
    types = junction_types(net)
    assert types["j"] == "priority" and set(types) == {"a", "b", "c", "j"}  # no internal junctions
    (tmp_path / "t.net.xml.gz").write_bytes(gzip.compress(net.read_bytes()))
    assert junction_types(tmp_path / "t.net.xml.gz") == types
    (tmp_path / "broken.net.xml").write_text("<net><junction id='x' type='priority'>")
    with pytest.raises(UserError, match="cannot read the junctions of net"):
        junction_types(tmp_path / "broken.net.xml")

