"""The plugin's brake in real SUMO: what deceleration a vehicle gets, with and without --brake-hard.

SUMO's default speed mode (31) caps every slow-down at the vehicle type's ``decel`` (4.5 m/s² for the
default passenger type), so the brake's 6 m/s² is 4.5 unless ``brake_hard`` lifts the cap; then it is
6 m/s², and the vehicle's own speed mode is back once the brake is released."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import RiskPlugin, _Track
from risk_plugin.sim.session import SessionConfig, SumoSession

STEP_S = 0.05


def _braked_decels(tmp_path, cfg: PluginConfig) -> tuple[list[float], int, int]:
    """Drive the tiny net's first vehicle to > 12 m/s, brake it with the plugin's reaction, and return
    the deceleration of each of the next 10 steps (m/s²), its speed mode while braking and after release."""
    from tests.helpers import build_tiny_net

    sumocfg = build_tiny_net(tmp_path / "net", step_length_s=STEP_S)
    with SumoSession(SessionConfig(sumocfg=str(sumocfg), step_length_s=STEP_S, seed=0)) as s:
        sim = s.sim
        plugin = SimpleNamespace(cfg=cfg, tracks={}, brake_starts={}, sim=sim)
        vid = None
        for _ in range(2000):
            s.step()
            ids = sim.vehicle.getIDList()
            vid = vid or (ids[0] if ids else None)
            if vid is not None and sim.vehicle.getSpeed(vid) > 12.0:
                break
        assert vid is not None and sim.vehicle.getSpeed(vid) > 12.0 and sim.vehicle.getDecel(vid) == pytest.approx(4.5)
        plugin.tracks[vid] = _Track()
        prev = sim.vehicle.getSpeed(vid)
        RiskPlugin._react(plugin, vid, True, True, prev, s.time_s)
        braking_mode = sim.vehicle.getSpeedMode(vid)
        decels = []
        for _ in range(10):
            s.step()
            v = sim.vehicle.getSpeed(vid)
            decels.append((prev - v) / STEP_S)
            prev = v
        # the warning clears: after brake_release_s (0 here) the brake ends and the vehicle is SUMO's again
        RiskPlugin._react(plugin, vid, False, False, prev, s.time_s)
        return decels, braking_mode, sim.vehicle.getSpeedMode(vid)


def test_sumo_caps_the_brake_at_the_type_decel_unless_brake_hard(tmp_path):
    capped, mode, after = _braked_decels(tmp_path / "capped", PluginConfig(react="brake", brake_release_s=0.0))
    assert capped == pytest.approx([4.5] * 10, abs=1e-6)  # asked 6 m/s², got the type's 4.5
    assert mode == after == 31
    hard, mode, after = _braked_decels(tmp_path / "hard", PluginConfig(react="brake", brake_release_s=0.0, brake_hard=True))
    assert hard == pytest.approx([6.0] * 10, abs=1e-3)  # (slowDown spreads v / 6 s over whole steps)
    assert mode == 31 & ~4 and after == 31  # the cap is lifted only while the brake lasts
    # and never beyond the vehicle's emergency decel (9 m/s² for the default type)
    harder, _, _ = _braked_decels(tmp_path / "harder", PluginConfig(react="brake", brake_release_s=0.0, brake_hard=True,
                                                                    brake_decel_mps2=20.0))
    assert max(harder[:3]) == pytest.approx(9.0, abs=1e-3)


def test_brake_hard_must_be_a_bool_and_is_left_out_at_its_default():
    with pytest.raises(FieldError, match="brake_hard"):
        PluginConfig(brake_hard="yes")
    assert "brake_hard" in PluginConfig.ADDED_AT_DEFAULT
