"""--brake-or-ttc: braking on the DPM also brakes on SUMO's TTC at or below S (the decision tables'
dpm_or_ttc, served): the rule by hand, its refusals, and in SUMO on a crossing the DPM never flags."""
from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import brake_signals
from tests.helpers import COLLIDING_FLOWS, build_tiny_net, one_line_error, run_cli


def test_the_brake_comes_from_either_and_holds_while_either_warns():
    calm = SimpleNamespace(p_mean=0.0, p_q05=0.0)
    alone = PluginConfig(react="brake", react_on="flag")
    either = PluginConfig(react="brake", react_on="flag", brake_or_ttc_s=2.0)
    # the DPM does not flag: alone nothing; with the rule a TTC of 2 s (at the bound) brakes and holds
    assert brake_signals(alone, calm, flagged=False, ttc_flag=False, unfamiliar=False, ttc_s=2.0) == (False, False)
    assert brake_signals(either, calm, flagged=False, ttc_flag=False, unfamiliar=False, ttc_s=2.0) == (True, True)
    # above the bound, or no encounter (inf, NaN): the DPM alone decides
    for ttc_s in (2.01, math.inf, math.nan):
        assert brake_signals(either, calm, flagged=False, ttc_flag=False, unfamiliar=False, ttc_s=ttc_s) == (False, False)
        assert brake_signals(either, calm, flagged=True, ttc_flag=False, unfamiliar=False, ttc_s=ttc_s) == (True, True)
    # braking on TTC alone ignores it (TTC's own warning decides)
    ttc = PluginConfig(react="brake", react_source="ttc", brake_or_ttc_s=2.0)
    assert brake_signals(ttc, calm, flagged=False, ttc_flag=False, unfamiliar=False, ttc_s=1.0) == (False, False)
    # with --fallback ttc on an unfamiliar window, TTC decides: its warning or the bound
    fb = PluginConfig(react="brake", react_on="flag", fallback="ttc", brake_or_ttc_s=2.0)
    assert brake_signals(fb, calm, flagged=True, ttc_flag=False, unfamiliar=True, ttc_s=1.9) == (True, True)
    assert brake_signals(fb, calm, flagged=True, ttc_flag=False, unfamiliar=True, ttc_s=3.0) == (False, False)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan, True])
def test_an_impossible_bound_is_refused(bad):
    with pytest.raises(FieldError, match="brake_or_ttc_s must be a finite number of seconds > 0"):
        PluginConfig(brake_or_ttc_s=bad)


def test_it_needs_the_ttc_baseline(tmp_path):
    with pytest.raises(FieldError, match="brake_or_ttc_s needs the TTC baseline"):
        PluginConfig(brake_or_ttc_s=2.0, ttc_baseline=False)
    sumocfg = build_tiny_net(tmp_path / "net", flows=COLLIDING_FLOWS)
    rc, _, err = run_cli(["run", str(sumocfg), "--brake-or-ttc", "0", "--end", "1"])
    assert "--brake-or-ttc must be a finite number of seconds > 0, got 0.0" in one_line_error(rc, err)
    rc, _, err = run_cli(["run", str(sumocfg), "--brake-or-ttc", "2", "--no-ttc", "--end", "1"])
    assert "--brake-or-ttc needs the TTC baseline" in one_line_error(rc, err)


def test_a_crossing_the_dpm_never_flags_is_braked_for_on_ttc(tmp_path, tiny_model_dir, one_torch_thread):
    """m ignores p's right of way and hits it at 4.3 s. The untrained DPM's flag threshold is 1, so it
    never flags: braking on it alone, m and p collide; with --brake-or-ttc, SUMO's TTC of the coming
    crossing brakes them, and the DPM's own rows are unchanged."""
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy

    sumocfg = build_tiny_net(tmp_path / "net", flows=COLLIDING_FLOWS)

    def once(name, **changes):
        plugin = PluginConfig(samples=2, flag_threshold=1.0, react="brake", react_on="flag", color_by_risk=False,
                              **changes)
        return run(RunConfig(sumocfg=str(sumocfg), model=str(tiny_model_dir), end_s=8.0, plugin=plugin,
                             log=str(tmp_path / f"{name}.parquet"), equip=EquipPolicy(probability=1.0, seed=0)))

    alone, either = once("alone"), once("either", brake_or_ttc_s=4.0)
    assert alone.extra["brakes"] == {} and {"m", "p"} <= set(alone.collisions)
    assert either.extra["brakes"] and not ({"m", "p"} <= set(either.collisions))
    for res in (alone, either):  # the DPM never flagged in either run
        rows = read_log(res.log_path)
        dpm = rows.filter(pc.equal(rows.column("method"), "dpm"))
        assert dpm.num_rows > 0 and not any(dpm.column("flagged").to_pylist())
