"""The plugin's plumbing with real SUMO + real pybullet and a tiny untrained model.

(The behaviour of the *shipped* model — the flag rises before a collision, stays low on a miss —
is tested in test_shipped_model.py.)
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.plugin import EquipPolicy, PluginConfig, frame_every_steps, risk_color
from risk_plugin.risklog import read_log
from risk_plugin.run import RunConfig, run

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from conftest import build_tiny_net  # noqa: E402

FAST = PluginConfig(samples=8, ttc_baseline=True)


def _rows(path):
    return read_log(path).to_pylist()


def test_equip_by_probability_is_seeded_and_order_free():
    ids = [f"veh{i}" for i in range(2000)]
    a = {v for v in ids if EquipPolicy(probability=0.3, seed=1).equips(v, "car")}
    b = {v for v in reversed(ids) if EquipPolicy(probability=0.3, seed=1).equips(v, "car")}
    c = {v for v in ids if EquipPolicy(probability=0.3, seed=2).equips(v, "car")}
    assert a == b and a != c
    assert 0.26 < len(a) / len(ids) < 0.34
    assert EquipPolicy(ids=("x",)).equips("x", "car") and EquipPolicy(vtype="bus").equips("y", "bus")
    with pytest.raises(UserError):
        EquipPolicy(probability=1.5)


def test_frame_period_and_colours():
    assert frame_every_steps(0.05) == 1 and frame_every_steps(0.01) == 5 and frame_every_steps(0.025) == 2
    for bad in (0.1, 0.03, 1.0):
        with pytest.raises(UserError, match="does not divide"):
            frame_every_steps(bad)
    assert risk_color(0.0) == (0, 255, 0, 255) and risk_color(1.0) == (255, 0, 0, 255)
    assert risk_color(0.5) == (255, 255, 0, 255)


def test_plugin_on_a_net_it_has_never_seen(tmp_path, tiny_model_dir):
    cfg = build_tiny_net(tmp_path / "net", step_length_s=0.05)
    log = tmp_path / "risk.parquet"
    res = run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=25.0, log=str(log), plugin=FAST,
                        equip=EquipPolicy(probability=0.5, seed=3)))
    rows = _rows(log)
    dpm = [r for r in rows if r["method"] == "dpm"]
    ttc = [r for r in rows if r["method"] == "ttc"]
    assert res.evaluations > 50 and len(dpm) == len(ttc) > 50
    assert len({r["vehicle_id"] for r in dpm}) >= 3
    assert all(0.0 <= r["p_mean"] <= 1.0 and r["mode"] in ("certain", "uncertain", "conflicting") for r in dpm)
    assert all(r["n_samples"] == 8 for r in dpm)
    # every vehicle is predicted at 20 Hz: consecutive rows of one vehicle are 0.05 s apart
    for vid in {r["vehicle_id"] for r in dpm}:
        t = np.array(sorted(r["time_s"] for r in dpm if r["vehicle_id"] == vid))
        assert np.allclose(np.diff(t), 0.05)
    assert res.simulated_s == pytest.approx(25.0)


def test_vehicle_leaving_mid_window_does_not_break_the_batch(tmp_path, tiny_model_dir):
    # 'short' leaves the net after ~4 s while 'long' drives on; both are equipped.
    flows = ('<route id="r1" edges="aj jb"/><route id="r2" edges="bj ja"/>'
             '<vehicle id="long" route="r1" depart="0" departSpeed="max"/>'
             '<vehicle id="short" route="r2" depart="0" departPos="80" departSpeed="max"/>')
    cfg = build_tiny_net(tmp_path / "net", flows=flows)
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), log=str(log), plugin=FAST,
                  equip=EquipPolicy(ids=("long", "short"))))
    dpm = [r for r in _rows(log) if r["method"] == "dpm"]
    t_short = max(r["time_s"] for r in dpm if r["vehicle_id"] == "short")
    t_long = [r["time_s"] for r in dpm if r["vehicle_id"] == "long"]
    assert max(t_long) > t_short + 2.0  # predictions go on for the remaining vehicle
    assert len([t for t in t_long if t <= t_short]) > 10  # and both were batched before


def test_step_length_other_than_20_hz(tmp_path, tiny_model_dir):
    cfg = build_tiny_net(tmp_path / "net", step_length_s=0.025)
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=8.0, log=str(log), step_length_s=None,
                  plugin=FAST, equip=EquipPolicy(ids=("ab.0",))))
    t = np.array(sorted(r["time_s"] for r in _rows(log) if r["method"] == "dpm"))
    assert len(t) > 50 and np.allclose(np.diff(t), 0.05)  # frames at 20 Hz from 40 Hz SUMO
    coarse = build_tiny_net(tmp_path / "coarse", step_length_s=0.1)
    with pytest.raises(UserError, match="does not divide"):
        run(RunConfig(sumocfg=str(coarse), model=str(tiny_model_dir), end_s=2.0, step_length_s=None,
                      plugin=FAST, equip=EquipPolicy(ids=("ab.0",))))


def test_failure_mid_run_keeps_the_log(tmp_path, tiny_model_dir, monkeypatch):
    import risk_plugin.model as model_mod

    calls = {"n": 0}
    real = model_mod.mc_predict

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] > 30:
            raise RuntimeError("simulated model failure")
        return real(*a, **k)

    monkeypatch.setattr(model_mod, "mc_predict", flaky)
    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.csv"
    with pytest.raises(UserError, match="run failed at t=.*risk log so far"):
        run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=30.0, log=str(log), plugin=FAST,
                      equip=EquipPolicy(probability=1.0, seed=0)))
    rows = [r for r in _rows(log) if r["method"] == "dpm"]
    assert len(rows) >= 30
    import libsumo

    assert not libsumo.isLoaded()  # SUMO was closed


def _cli(*args, env):
    return subprocess.run([sys.executable, "-m", "risk_plugin.cli", *args], capture_output=True, text=True,
                          env=env, timeout=120)


def test_bad_input_before_the_simulation_starts(tmp_path, tiny_model_dir, cli_env):
    cfg = build_tiny_net(tmp_path / "net")
    bad_cfg = tmp_path / "bad.sumocfg"
    bad_cfg.write_text('<configuration><input><net-file value="t.net.xml"/><route-files value="nope.rou.xml"/>'
                       '</input></configuration>')
    (tmp_path / "t.net.xml").write_bytes((tmp_path / "net" / "t.net.xml").read_bytes())
    corrupt = tmp_path / "corrupt_model"
    corrupt.mkdir()
    (corrupt / "model.json").write_text((tiny_model_dir / "model.json").read_text())
    (corrupt / "model.safetensors").write_bytes(b"not a tensor file")
    cases = [
        (["run", str(cfg), "--model", str(tmp_path / "missing"), "--equip-probability", "1"], "model directory"),
        (["run", str(cfg), "--model", str(corrupt), "--equip-probability", "1"], "safetensors"),
        (["run", str(cfg), "--model", str(tiny_model_dir), "--cameras", "left,dash,right",
          "--equip-probability", "1"], "cameras"),
        (["run", str(bad_cfg), "--model", str(tiny_model_dir), "--equip-probability", "1"], "SUMO refused"),
        (["run", str(cfg), "--model", str(tiny_model_dir)], "nothing to equip"),
    ]
    for args, needle in cases:
        r = _cli(*args, env=cli_env)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (args, r.stderr)
        assert len(lines) == 1 and needle in lines[0], (args, r.stderr)
