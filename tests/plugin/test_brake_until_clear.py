"""--brake-until-clear: a braked vehicle waits for the crossing traffic before it drives on.

Gap acceptance worked out by hand (``conflict_clear``), then the reaction in real SUMO on the tiny
T-junction: the careless driver ``m`` (it ignores every foe) is braked for 1.5 s, to a near stop short of
its conflict with ``p``, who comes along the priority road. Released on time it would move off while ``p``
is still coming; with ``brake_until_clear_s`` it waits until ``p`` is as good as through (SUMO's own
getJunctionFoes, which works at a priority junction, is the independent witness), then drives on. And at an
unregulated junction, where getJunctionFoes would crash the process, from the conflict sensor's crossings."""
from __future__ import annotations

import math
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import CLEAR_HOLD_MAX_S, PluginConfig
from risk_plugin.plugin.listener import RiskPlugin, _Track, conflict_clear, time_to_travel_s
from risk_plugin.sim.session import SessionConfig, SumoSession

STEP_S = 0.05


def test_time_to_travel_from_rest_and_from_speed():
    assert time_to_travel_s(8.0, 0.0, 4.0) == pytest.approx(2.0)  # 8 = 4 t² / 2
    assert time_to_travel_s(30.0, 10.0, 2.0) == pytest.approx((math.sqrt(100 + 120) - 10) / 2)  # 30 = 10 t + t²
    assert time_to_travel_s(-3.0, 0.0, 2.0) == 0.0


def _clear(foe, ego_dist, ego_exit, margin=1.0, speed=0.0, accel=2.0):
    return conflict_clear([foe], ego_dist_m=[ego_dist], ego_exit_m=[ego_exit], ego_speed_mps=speed,
                          ego_accel_mps2=accel, margin_s=margin)


def test_conflict_clear_by_hand():
    # ego at rest 1 m before a conflict 9 m long (exit at 16 m): in after 1 s, out after 4 s (16 = t²)
    # a foe 50 m off at 10 m/s is in from 5 s: clear with a 0.5-s margin, not with 1.5 s
    assert _clear((50.0, 55.0, 10.0), 1.0, 16.0, margin=0.5)
    assert not _clear((50.0, 55.0, 10.0), 1.0, 16.0, margin=1.5)
    # a foe already past the conflict, or the ego past it: clear
    assert _clear((-6.0, -1.0, 10.0), 1.0, 16.0)
    assert _clear((20.0, 25.0, 10.0), -20.0, -10.0)
    # a foe inside the conflict and moving: blocks until it is out (here in 0.3 s < ego in at 1 s - margin? no: 0.3 > 0)
    assert not _clear((-2.0, 3.0, 10.0), 1.0, 16.0)
    # ... unless it leaves before the ego arrives by more than the margin (out at 0.3 s, ego in at 4 s)
    assert _clear((-2.0, 3.0, 10.0), 16.0, 25.0, margin=1.0)
    # a foe at rest outside never enters; at rest inside never leaves
    assert _clear((5.0, 10.0, 0.0), 1.0, 16.0)
    assert not _clear((-1.0, 4.0, 0.0), 1.0, 16.0)
    # a foe that has gone by long before the ego gets there: clear (in 1 s, out 1.5 s; ego in after 4 s)
    assert _clear((10.0, 15.0, 10.0), 16.0, 25.0, margin=1.0)


def test_brake_until_clear_must_be_a_margin_and_is_left_out_at_its_default():
    for bad in (-1.0, math.nan, math.inf, True, "1"):
        with pytest.raises(FieldError, match="brake_until_clear_s"):
            PluginConfig(brake_until_clear_s=bad)
    assert "brake_until_clear_s" in PluginConfig.ADDED_AT_DEFAULT
    assert PluginConfig(brake_until_clear_s=0).brake_until_clear_s == 0


def _reacting(cfg: PluginConfig, sim, vid: str) -> SimpleNamespace:
    """What RiskPlugin._react needs of the plugin, for one tracked vehicle (no model, no frame loop)."""
    plugin = SimpleNamespace(cfg=cfg, tracks={vid: _Track()}, brake_starts={}, sim=sim, _clear_map=None,
                             frames=SimpleNamespace(conflicts=None))
    plugin._may_drive_on = types.MethodType(RiskPlugin._may_drive_on, plugin)
    return plugin


def _release(tmp_path, cfg: PluginConfig) -> tuple[float | None, float | None, float, float]:
    """Brake ``m`` from 2 s to 3.5 s (predictions every 0.5 s); returns when the brake was released, when ``p``
    left its conflict with ``m`` (SUMO's junction foes of ``m``), how far ``m`` was from that conflict then
    (m, < 0: inside it), and ``m``'s speed at 8 s."""
    from tests.helpers import build_tiny_net

    flows = ('<vType id="careless" jmIgnoreFoeProb="1" jmIgnoreFoeSpeed="100" jmIgnoreJunctionFoeProb="1" '
             'speedDev="0" impatience="1"/><vType id="car" speedDev="0"/>'
             '<vehicle id="p" type="car" depart="0" departPos="30" departSpeed="max"><route edges="aj jb"/></vehicle>'
             '<vehicle id="m" type="careless" depart="0" departPos="60" departSpeed="max"><route edges="cj jb"/></vehicle>')
    sumocfg = build_tiny_net(tmp_path, step_length_s=STEP_S, flows=flows)
    released = p_out = None
    m_short_m = math.nan
    with SumoSession(SessionConfig(sumocfg=str(sumocfg), step_length_s=STEP_S, seed=0)) as s:
        sim = s.sim
        plugin = _reacting(cfg, sim, "m")
        for k in range(1, 161):
            s.step()
            t = s.time_s
            foes = {f[0]: f for f in sim.vehicle.getJunctionFoes("m", 100.0)}
            if p_out is None and "p" in foes and foes["p"][4] <= 0:
                p_out, m_short_m = t, foes["p"][1]
            if k % 10 == 0:
                warned = 2.0 - 1e-9 <= t < 3.5 - 1e-9
                was = plugin.tracks["m"].holding
                RiskPlugin._react(plugin, "m", warned, warned, sim.vehicle.getSpeed("m"), t)
                if was and not plugin.tracks["m"].holding:
                    released = t
        return released, p_out, m_short_m, sim.vehicle.getSpeed("m")


def test_a_braked_vehicle_waits_for_the_crossing_car_in_real_sumo(tmp_path):
    on_time, p_out, short_m, _ = _release(tmp_path / "a", PluginConfig(react="brake", brake_release_s=0.0))
    assert on_time == pytest.approx(3.5)  # the warning cleared at 3.5 s: released at once
    assert p_out is not None and p_out > on_time  # ... while p was still coming
    waited, p_out_b, short_b, speed = _release(tmp_path / "b", PluginConfig(react="brake", brake_release_s=0.0,
                                                                               brake_until_clear_s=1.0))
    assert p_out_b == pytest.approx(p_out, abs=STEP_S)  # p drives the same either way
    # at 3.5 s p is 4.5 m from the conflict at 13.8 m/s (out in 0.55 s) and m 3.7 m short of it at 2.9 m/s
    # (in after 0.9 s): not clear with a 1-s margin. At 4 s p is 0.7 m from its exit (out in 0.05 s), m in
    # after 1.25 s: clear, released
    assert waited == pytest.approx(4.0)
    assert short_b > short_m > 0  # m was further back when p left the conflict, then drove on
    assert speed > 1.0


class _Vehicles:
    """A fake SUMO vehicle domain: what _react asks of a held vehicle at rest."""

    def __init__(self) -> None:
        self.speeds: list[tuple[str, float]] = []

    def getAccel(self, vid):  # noqa: N802 (TraCI's names)
        return 2.6

    def getLaneID(self, vid):  # noqa: N802
        return "e_0"

    def setSpeed(self, vid, speed):  # noqa: N802
        self.speeds.append((vid, speed))

    def slowDown(self, vid, speed, duration):  # noqa: N802
        pass


def test_a_foe_that_never_leaves_holds_the_vehicle_at_most_clear_hold_max_s():
    # the conflict sensor sees a foe standing inside the conflict area 4 m ahead, for ever
    blocked = SimpleNamespace(foes_ahead=lambda vid: (np.array([4.0]), np.array([9.0]), 0.0, [(-1.0, 3.0, 0.0, False, False)]))
    vehicle = _Vehicles()
    plugin = SimpleNamespace(cfg=PluginConfig(react="brake", brake_release_s=2.0, brake_until_clear_s=0.5),
                             tracks={"v": _Track(holding=True)}, brake_starts={"v": [0.0]},
                             sim=SimpleNamespace(vehicle=vehicle), _clear_map=blocked)
    plugin._may_drive_on = types.MethodType(RiskPlugin._may_drive_on, plugin)
    released = None
    for k in range(1, 100):
        t = 0.5 * k
        RiskPlugin._react(plugin, "v", False, False, 0.0, t)  # the warning is clear from 0.5 s on
        if not plugin.tracks["v"].holding:
            released = t
            break
    assert released == pytest.approx(0.5 + CLEAR_HOLD_MAX_S)
    assert vehicle.speeds[-1] == ("v", -1.0)  # handed back to SUMO's driver


def test_the_cli_names_the_longest_hold():
    from tests.helpers import run_cli

    rc, out, _ = run_cli(["run", "--help"])
    assert rc == 0 and "--brake-until-clear" in out and f"at most {CLEAR_HOLD_MAX_S:g} s more" in " ".join(out.split())


def test_it_waits_at_an_unregulated_junction_too_in_real_sumo(tmp_path):
    """Where SUMO's own getJunctionFoes crashes the process (an unregulated junction, the centre of every
    spider net), the conflict sensor's crossing points still say who is coming. v (40 m down a 100-m road)
    is braked from 1 s to 3 s and comes to rest some 26 m short of the crossing; w comes straight across
    from 100 m out at 13.9 m/s."""
    import subprocess

    from risk_plugin.sim.session import sumo_binary

    (tmp_path / "u.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="j" x="100" y="0" type="unregulated"/>'
                                        '<node id="b" x="200" y="0"/><node id="c" x="100" y="-100"/>'
                                        '<node id="n" x="100" y="100"/></nodes>')
    (tmp_path / "u.edg.xml").write_text('<edges><edge id="aj" from="a" to="j" speed="13.9"/><edge id="jb" from="j" to="b" speed="13.9"/>'
                                        '<edge id="cj" from="c" to="j" speed="13.9"/><edge id="jn" from="j" to="n" speed="13.9"/></edges>')
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-n", "u.nod.xml", "-e", "u.edg.xml", "-o", "u.net.xml"], cwd=tmp_path, check=True,
                   capture_output=True)
    (tmp_path / "u.rou.xml").write_text(
        '<routes><vType id="car" speedDev="0"/>'
        '<vehicle id="v" type="car" depart="0" departPos="40" departSpeed="max"><route edges="aj jb"/></vehicle>'
        '<vehicle id="w" type="car" depart="0" departPos="0" departSpeed="max"><route edges="cj jn"/></vehicle></routes>')
    (tmp_path / "u.sumocfg").write_text('<configuration><input><net-file value="u.net.xml"/><route-files value="u.rou.xml"/>'
                                        '</input></configuration>')

    def release(cfg: PluginConfig) -> float | None:
        with SumoSession(SessionConfig(sumocfg=str(tmp_path / "u.sumocfg"), step_length_s=STEP_S, seed=0)) as s:
            sim = s.sim
            plugin = _reacting(cfg, sim, "v")
            for k in range(1, 161):
                s.step()
                if k % 10 == 0:
                    t = s.time_s
                    warned = 1.0 - 1e-9 <= t < 3.0 - 1e-9
                    was = plugin.tracks["v"].holding
                    RiskPlugin._react(plugin, "v", warned, warned, sim.vehicle.getSpeed("v"), t)
                    if was and not plugin.tracks["v"].holding:
                        assert not sim.simulation.getCollidingVehiclesIDList()
                        return t
        return None

    assert release(PluginConfig(react="brake", brake_release_s=0.0)) == pytest.approx(3.0)
    # at 4 s v is 26.4 m short at 0.7 m/s (in after 4.2 s, at 2.6 m/s²), w's front 42.6 m and its rear 49.6 m
    # from the conflict area at 13.8 m/s (out after 3.6 s > 4.2 - 1): held. At 4.5 s w is out after 3.1 s and v
    # in after about 4.4 s: clear by more than the 1-s margin, released
    assert release(PluginConfig(react="brake", brake_release_s=0.0, brake_until_clear_s=1.0)) == pytest.approx(4.5)
