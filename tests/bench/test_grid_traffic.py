"""The big-traffic factory of the soak: SUMO's own tools, reproducible from a seed."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from risk_plugin.bench.grid_traffic import GridTrafficConfig, build_grid_traffic
from risk_plugin.errors import FieldError
from risk_plugin.sim.sumocfg import read_sumocfg


def test_grid_has_the_asked_junctions_and_one_trip_per_period(tmp_path):
    cfg = GridTrafficConfig(grid=3, edge_m=150.0, period_s=0.5, insert_until_s=20.0, min_trip_m=200.0, seed=4)
    sumocfg = build_grid_traffic(tmp_path / "a", cfg)
    info = read_sumocfg(sumocfg)
    net = ET.parse(info.net_file).getroot()
    assert len([j for j in net.iter("junction") if j.get("type") != "internal"]) == 9  # 3 × 3
    trips = ET.parse(sumocfg.with_name("grid.trips.xml")).getroot().findall("trip")
    assert len(trips) == 40  # one every 0.5 s over [0, 20)
    again = build_grid_traffic(tmp_path / "b", cfg)  # the header comment carries a date: compare trips
    assert [t.attrib for t in ET.parse(again.with_name("grid.trips.xml")).getroot().findall("trip")] == \
        [t.attrib for t in trips]


def test_impossible_grid_is_refused_naming_the_field():
    with pytest.raises(FieldError, match="GridTrafficConfig.grid"):
        GridTrafficConfig(grid=1)
    with pytest.raises(FieldError, match="period_s"):
        GridTrafficConfig(period_s=0)
