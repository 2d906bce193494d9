"""--no-brake-in-junction: a vehicle already inside a junction drives on instead of starting a brake."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import RiskPlugin, _Track, may_start_brake


class _Vehicles:
    """The TraCI calls _react makes, recorded."""

    def __init__(self, lane: str) -> None:
        self.lane, self.calls = lane, []

    def getLaneID(self, vid):  # noqa: N802 (TraCI's name)
        return self.lane

    def slowDown(self, vid, speed, duration):  # noqa: N802
        self.calls.append(("slowDown", speed, duration))

    def setSpeed(self, vid, speed):  # noqa: N802
        self.calls.append(("setSpeed", speed))


def _plugin(cfg: PluginConfig, lane: str) -> RiskPlugin:
    plugin = RiskPlugin.__new__(RiskPlugin)  # only the reaction's state, no simulator
    plugin.cfg, plugin.tracks, plugin.brake_starts = cfg, {"v": _Track()}, {}
    plugin.sim = SimpleNamespace(vehicle=_Vehicles(lane))
    return plugin


def test_may_start_brake_by_hand():
    on, off = PluginConfig(), PluginConfig(brake_in_junction=False)
    assert may_start_brake(on, ":J3_2_0") and may_start_brake(on, "E1_0")
    assert not may_start_brake(off, ":J3_2_0")  # SUMO's internal lanes are the junction's inside
    assert may_start_brake(off, "E1_0") and may_start_brake(off, "")


def test_a_vehicle_inside_a_junction_drives_on_and_a_brake_begun_before_holds():
    off = PluginConfig(react="brake", brake_in_junction=False)
    inside = _plugin(off, ":J3_2_0")
    RiskPlugin._react(inside, "v", True, True, 10.0, 5.0)
    assert inside.sim.vehicle.calls == [] and inside.brakes == {} and not inside.tracks["v"].holding
    # the same warning on the approach brakes (6 m/s² from 10 m/s: to a stop over 10/6 s)
    approach = _plugin(off, "E1_0")
    RiskPlugin._react(approach, "v", True, True, 10.0, 5.0)
    assert approach.sim.vehicle.calls == [("slowDown", 0.0, pytest.approx(10.0 / 6.0))] and approach.brakes == {"v": 5.0}
    # it then rolls into the junction still braking: the brake holds there
    approach.sim.vehicle.lane = ":J3_2_0"
    RiskPlugin._react(approach, "v", True, True, 4.0, 5.5)
    assert approach.sim.vehicle.calls[-1] == ("slowDown", 0.0, pytest.approx(4.0 / 6.0))
    # the default brakes wherever the vehicle is
    default = _plugin(PluginConfig(react="brake"), ":J3_2_0")
    RiskPlugin._react(default, "v", True, True, 10.0, 5.0)
    assert default.brakes == {"v": 5.0}


def test_brake_in_junction_must_be_a_bool():
    with pytest.raises(FieldError, match="brake_in_junction"):
        PluginConfig(brake_in_junction="no")
    # left out of a saved config at its default, so older configs read back the same
    assert "brake_in_junction" in PluginConfig.ADDED_AT_DEFAULT
