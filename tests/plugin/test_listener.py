"""The plugin's plumbing with real SUMO + real pybullet and a tiny untrained model.

(The behaviour of the *shipped* model — the flag rises before a collision, stays low on a miss —
is tested in test_shipped_model.py.)
"""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.errors import FieldError, UserError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import risk_color
from risk_plugin.plugin.risklog import read_log
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.sim.equip import EquipPolicy
from risk_plugin.sim.frames import frame_every_steps
from tests.helpers import build_tiny_net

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


def test_a_render_worker_serves_what_the_run_draws_itself_and_each_vehicle_keeps_its_phase(tmp_path, tiny_model_dir):
    """Drawn in a second process (the default) or in the run's own, every row is the same; with
    --every 10 each vehicle is predicted every 0.5 s on frames its id sets (crc32 % 10), so the
    vehicles' predictions spread over the frames."""
    import zlib
    from dataclasses import replace

    cfg = build_tiny_net(tmp_path / "net", step_length_s=0.05)
    logs = {}
    for worker in (True, False):
        for every in (1, 10):
            log = tmp_path / f"{worker}-{every}.parquet"
            run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=20.0, log=str(log), render_worker=worker,
                          plugin=replace(FAST, every=every), equip=EquipPolicy(probability=0.5, seed=3)))
            logs[worker, every] = [{k: "nan" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()
                                    if k != "latency_ms"} for r in _rows(log)]
    seen = []

    def hook(t, states, rendered, verdicts):  # counts who was drawn, needs no pictures: the run need not wait
        seen.append(rendered)

    hook.needs_images = False
    log = tmp_path / "hooked.parquet"
    run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=20.0, log=str(log), render_worker=True,
                  plugin=replace(FAST, every=10), equip=EquipPolicy(probability=0.5, seed=3)), on_frame=hook)
    hooked = [{k: "nan" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items() if k != "latency_ms"}
              for r in _rows(log)]
    assert hooked == logs[True, 10]
    drawn = [r for r in seen if r]
    assert drawn and all(v is None for r in drawn for v in r.values())  # drawn, still with the worker
    for every in (1, 10):
        assert logs[True, every] == logs[False, every] and len(logs[True, every]) > 20
    dpm = [r for r in logs[True, 10] if r["method"] == "dpm"]
    phases = {}
    for vid in {r["vehicle_id"] for r in dpm}:
        frames = np.array(sorted(round(r["time_s"] / 0.05) for r in dpm if r["vehicle_id"] == vid))
        assert np.all(np.diff(frames) == 10)
        phases[vid] = int(frames[0] % 10)
        # the plugin counts frames from its first (t = 0.05 s is frame 0 here): due when (f + phase) % 10 == 9
        assert (frames[0] - 1 + zlib.crc32(vid.encode()) % 10) % 10 == 9
    assert len(set(phases.values())) >= 2  # not all on one frame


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


class _CountingSim:
    """A real libsumo handle whose ``simulation``/``vehicle`` calls are counted by name."""

    def __init__(self, sim):
        self._sim, self.calls = sim, {}

    def __getattr__(self, domain):
        real = getattr(self._sim, domain)
        calls = self.calls

        class Domain:
            def __getattr__(self, name):
                fn = getattr(real, name)

                def counted(*a, **k):
                    calls[f"{domain}.{name}"] = calls.get(f"{domain}.{name}", 0) + 1
                    return fn(*a, **k)
                return counted
        return Domain()


def test_idle_plugin_asks_sumo_as_little_as_possible(tmp_path, tiny_model_dir):
    """Nobody equippable: no TraCI call at all. Nobody equipped yet: only who departed (and their
    types). A vehicle of the wanted type that departs later is still equipped."""
    from risk_plugin.model import checkpoint
    from risk_plugin.plugin.listener import RiskPlugin
    from risk_plugin.plugin.risklog import RiskLog
    from risk_plugin.sim.frames import RecordConfig, open_bridge
    from risk_plugin.sim.session import SessionConfig, SumoSession

    flows = ('<vType id="car"/><vType id="bus" length="10"/><route id="r1" edges="aj jb"/>'
             '<flow id="cars" type="car" route="r1" begin="0" end="60" period="2" departSpeed="max"/>'
             '<vehicle id="bus0" type="bus" route="r1" depart="6" departSpeed="max"/>')
    cfg = build_tiny_net(tmp_path / "net", flows=flows)

    model, meta = checkpoint.load(tiny_model_dir)
    seen = {}
    for name, equip in (("nobody", EquipPolicy()), ("bus", EquipPolicy(vtype="bus"))):
        with SumoSession(SessionConfig(sumocfg=str(cfg), step_length_s=0.05, seed=0)) as s, \
                open_bridge(cfg.with_name("t.net.xml"), RecordConfig(cameras=("dash",), image_size=32)) as bridge:
            log = RiskLog(tmp_path / f"{name}.csv")
            sim = _CountingSim(s.sim)
            plugin = RiskPlugin(sim, model=model, model_meta=meta, bridge=bridge, equip=equip,
                                config=PluginConfig(samples=4, ttc_baseline=False),
                                log=log, step_length_s=0.05)
            before_bus = None
            for i in range(200):  # 10 s; the bus departs at 6 s
                s.step()
                plugin.step()
                if i == 100:
                    before_bus = dict(sim.calls)
            seen[name] = (before_bus, dict(sim.calls), set(plugin.tracks))
            log.close(plugin.collisions)
    assert seen["nobody"][1] == {} and seen["nobody"][2] == set()
    before, _, tracks = seen["bus"]
    assert set(before) == {"simulation.getDepartedIDList", "vehicle.getIDList", "vehicle.getTypeID"}
    assert before["simulation.getDepartedIDList"] == 101 and before["vehicle.getIDList"] == 1
    assert tracks == {"bus0"}


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (apt-get install xvfb) for sumo-gui")
def test_gui_run_through_traci_matches_libsumo(tmp_path, tiny_model_dir, cli_env):
    """`run --gui` really drives sumo-gui (on a virtual display) over traci, and the risk it logs
    is the risk the in-process libsumo run logs for the same scenario and seed."""
    common = ["run", "--scenario", "from_right", "--delay", "0.5", "--seed", "2", "--model", str(tiny_model_dir),
              "--samples", "4", "--json"]
    gui_log, lib_log = tmp_path / "gui.csv", tmp_path / "lib.csv"
    gui = subprocess.run(["xvfb-run", "-a", sys.executable, "-m", "risk_plugin.cli.main", *common, "--gui",
                          "--log", str(gui_log)], capture_output=True, text=True, env=cli_env, timeout=300)
    assert gui.returncode == 0, gui.stderr
    lib = _cli(*common, "--log", str(lib_log), env=cli_env)
    assert lib.returncode == 0, lib.stderr
    a, b = _rows(gui_log), _rows(lib_log)
    assert len(a) == len(b) > 50
    key = lambda r: (r["time_s"], r["vehicle_id"], r["method"])  # noqa: E731
    for ra, rb in zip(sorted(a, key=key), sorted(b, key=key), strict=True):
        assert key(ra) == key(rb) and ra["p_mean"] == pytest.approx(rb["p_mean"], abs=1e-4)
    assert json.loads(gui.stdout)["evaluations"] == json.loads(lib.stdout)["evaluations"]
    assert subprocess.run(["pgrep", "-f", "sumo-gui"], capture_output=True).returncode != 0  # sumo-gui quit


def test_failure_mid_run_keeps_the_log(tmp_path, tiny_model_dir, monkeypatch):
    import risk_plugin.model.dpm as model_mod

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
    return subprocess.run([sys.executable, "-m", "risk_plugin.cli.main", *args], capture_output=True, text=True,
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


def test_brake_reaction_holds_while_flagged_and_releases_after():
    """Hand-worked sequence at 20 Hz: a confident flag brakes; a p_q05 that dips while the vehicle
    is still flagged keeps the brake on (speed held at 0 once stopped); a cleared flag releases it
    only after it has stayed clear for brake_release_s (0.1 s = 2 frames here)."""
    from risk_plugin.plugin.listener import RiskPlugin, _Track

    calls = []

    class Vehicle:
        def slowDown(self, vid, speed, duration):
            calls.append(("slowDown", round(speed, 3), round(duration, 3)))

        def setSpeed(self, vid, speed):
            calls.append(("setSpeed", speed))

    plugin = RiskPlugin.__new__(RiskPlugin)  # only the reaction's state, no simulator
    plugin.sim = type("Sim", (), {"vehicle": Vehicle()})()
    plugin.cfg = PluginConfig(brake_decel_mps2=6.0, brake_release_s=0.1)
    plugin.tracks = {"ego": _Track()}
    plugin.brake_starts = {}
    steps = [  # (trigger: p_q05 >= 0.5, hold: p_mean >= 0.5, speed m/s), frame i at t = 0.05 i
        (False, True, 12.0),   # flagged but not confident: nothing yet
        (True, True, 12.0),    # confident: brake from 12 m/s at 6 m/s² -> over 2 s
        (False, True, 6.0),    # q05 dips, still flagged: keep braking (from 6 m/s: 1 s)
        (False, True, 0.0),    # stopped, still flagged: stay stopped
        (False, False, 0.0),   # flag clears at t = 0.20: still held
        (False, False, 0.0),   # clear for 0.05 s: still held
        (False, False, 0.0),   # clear for 0.10 s: hand back to SUMO
        (False, True, 0.0),    # flagged again without confidence: no new brake
    ]
    for i, (trigger, hold, speed) in enumerate(steps):
        plugin._react("ego", trigger, hold, speed, now=0.05 * i)
    assert calls == [("slowDown", 0.0, 2.0), ("slowDown", 0.0, 1.0), ("setSpeed", 0.0), ("setSpeed", 0.0),
                     ("setSpeed", 0.0), ("setSpeed", -1.0)]
    assert plugin.brakes == {"ego": 0.05} and not plugin.tracks["ego"].holding
    assert plugin.brake_starts == {"ego": [0.05]}  # the held frames renewed the brake; they did not start one
    # released, it drives on and is braked again for a later conflict: a second start, the first brake stays
    plugin._react("ego", True, True, 9.0, now=3.0)
    plugin._react("ego", False, True, 3.0, now=3.5)
    assert calls[-2:] == [("slowDown", 0.0, 1.5), ("slowDown", 0.0, 0.5)]
    assert plugin.brakes == {"ego": 0.05} and plugin.brake_starts == {"ego": [0.05, 3.0]}
    with pytest.raises(UserError, match="release"):
        PluginConfig(brake_release_s=-1.0)


def test_one_mask_bank_per_run_unless_fresh_masks(tmp_path, tiny_model_dir, monkeypatch):
    """--mask-bank: the run draws its MC-dropout masks once (n passes x 1 row, shared by every vehicle and
    frame); --fresh-masks draws them for every prediction; the default is fresh for a Gal-scope model (the
    tiny one here). Both give an MC spread (p_std > 0)."""
    from risk_plugin.model.dpm import DPM

    cfg = build_tiny_net(tmp_path / "net", step_length_s=0.05)
    draws: list[tuple[int, int]] = []
    original = DPM.sample_masks

    def counting(self, n_samples, batch_size, **kwargs):
        draws.append((n_samples, batch_size))
        return original(self, n_samples, batch_size, **kwargs)

    monkeypatch.setattr(DPM, "sample_masks", counting)
    stds = {}
    for fresh in (False, True, None):
        draws.clear()
        log = tmp_path / f"risk-{fresh}.parquet"
        res = run(RunConfig(sumocfg=str(cfg), model=str(tiny_model_dir), end_s=12.0, log=str(log),
                            plugin=PluginConfig(samples=8, ttc_baseline=False, fresh_masks=fresh),
                            equip=EquipPolicy(probability=0.5, seed=3)))
        assert res.evaluations > 20
        if fresh is not False:
            assert len(draws) == res.evaluations and all(n == 8 for n, _ in draws)
        else:
            assert draws == [(8, 1)]
        stds[fresh] = max(r["p_std"] for r in _rows(log) if r["method"] == "dpm")
    assert stds[False] > 0 and stds[True] > 0 and stds[None] == stds[True]


def test_a_head_scope_model_uses_the_mask_bank_by_default(tmp_path, tiny_model_dir, monkeypatch):
    from risk_plugin.model.dpm import DPM

    head_dir = tmp_path / "head"
    shutil.copytree(tiny_model_dir, head_dir)
    meta = json.loads((head_dir / "model.json").read_text())
    meta["model_config"]["mc_scope"] = "head"  # the same weights, served with head-scope MC
    (head_dir / "model.json").write_text(json.dumps(meta))
    draws: list[tuple[int, int]] = []
    original = DPM.sample_masks
    monkeypatch.setattr(DPM, "sample_masks", lambda self, n, b, **kw: draws.append((n, b)) or original(self, n, b, **kw))
    res = run(RunConfig(sumocfg=str(build_tiny_net(tmp_path / "net", step_length_s=0.05)), model=str(head_dir),
                        end_s=8.0, plugin=PluginConfig(samples=8, ttc_baseline=False),
                        equip=EquipPolicy(probability=0.5, seed=3)))
    assert res.evaluations > 10 and draws == [(8, 1)]


def test_smoothed_risk_by_hand():
    from risk_plugin.plugin.config import smoothed_risk

    tau = 0.5 / math.log(2.0)  # a prediction 0.5 s later weighs 1 - exp(-ln 2) = 0.5
    assert smoothed_risk((0.2, 1.0), 0.8, 1.5, tau) == pytest.approx(0.5)
    assert smoothed_risk((0.2, 1.0), 0.8, 2.0, tau) == pytest.approx(0.75 * 0.8 + 0.25 * 0.2)  # 1 s: 1 - 1/4
    assert smoothed_risk(None, 0.8, 1.5, tau) == 0.8  # the first prediction is its own average
    assert smoothed_risk((0.2, 1.0), 0.8, 1.5, 0.0) == 0.8  # off
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(UserError, match="flag_time_constant_s"):
            PluginConfig(flag_time_constant_s=bad)


def test_flag_on_the_smoothed_risk(tmp_path, tiny_model_dir):
    """With a time constant, every logged flag is the exponential average of that vehicle's logged
    p_mean against the threshold; p_mean itself stays the prediction's own."""
    from risk_plugin.plugin.config import smoothed_risk

    cfg = build_tiny_net(tmp_path / "net", step_length_s=0.05)

    def logged(tau: float | None, threshold: float, model_dir: Path = tiny_model_dir) -> list:
        log = tmp_path / f"risk-{tau}-{model_dir.name}.parquet"
        run(RunConfig(sumocfg=str(cfg), model=str(model_dir), end_s=15.0, log=str(log),
                      plugin=PluginConfig(samples=8, ttc_baseline=False, flag_time_constant_s=tau,
                                          flag_threshold=threshold),
                      equip=EquipPolicy(probability=0.5, seed=3)))
        return sorted(((r["vehicle_id"], r["time_s"]), r) for r in _rows(log))

    raw = logged(0.0, 0.5)
    thr = float(np.median([r["p_mean"] for _, r in raw]))  # the untrained net's p sits wherever it sits
    smooth = logged(0.3, thr)
    assert [k for k, _ in raw] == [k for k, _ in smooth] and len(raw) > 50
    checked, prev = 0, {}
    for (vid, t), r in smooth:
        s = smoothed_risk(prev.get(vid), r["p_mean"], t, 0.3)
        prev[vid] = (s, t)
        if abs(s - thr) > 1e-4:  # the log keeps p_mean in float32
            assert r["flagged"] == (s >= thr), (vid, t, s)
            checked += 1
    assert checked > 50
    assert [r["p_mean"] for _, r in raw] == pytest.approx([r["p_mean"] for _, r in smooth])
    flags = [r["flagged"] for _, r in smooth]
    assert 0 < sum(flags) < len(flags)
    assert flags != [r["p_mean"] >= thr for _, r in raw]  # and the average did change some
    # a model whose model.json asks for that time constant gets it when the run does not say (None)
    asking = tmp_path / "asking-model"
    shutil.copytree(tiny_model_dir, asking)
    meta = json.loads((asking / "model.json").read_text())
    (asking / "model.json").write_text(json.dumps({**meta, "serving": {"flag_time_constant_s": 0.3}}))
    assert [r["flagged"] for _, r in logged(None, thr, asking)] == flags
    off = [r["flagged"] for _, r in logged(0.0, thr, asking)]  # told 0: each prediction alone
    assert off == [r["flagged"] for _, r in logged(0.0, thr)] and off != flags


def test_a_model_with_a_bad_serving_block_is_refused_before_sumo_starts(tmp_path, tiny_model_dir):
    bad = tmp_path / "bad-model"
    shutil.copytree(tiny_model_dir, bad)
    meta = json.loads((bad / "model.json").read_text())
    (bad / "model.json").write_text(json.dumps({**meta, "serving": {"flag_time_constant_s": -3}}))
    log = tmp_path / "risk.parquet"
    with pytest.raises(UserError, match="serving.flag_time_constant_s must be a finite number of seconds >= 0, got -3"):
        run(RunConfig(scenario="from_right", model=str(bad), log=str(log), plugin=PluginConfig(samples=2)))
    assert not log.exists()


def test_a_model_names_the_interval_it_is_served_at_and_the_cli_defaults_to_it():
    from risk_plugin.plugin.config import model_every, resolve_for_model, served_every

    assert model_every({"serving": {"every": 10}}) == 10
    assert model_every({}) == model_every({"serving": {}}) == 1  # a model that names none: every frame
    for bad in (0, -2, 1.5, "10", True):
        with pytest.raises(UserError, match=r"serving.every must be an integer >= 1 \(frames\), got"):
            model_every({"serving": {"every": bad}})
        with pytest.raises(UserError, match="serving.every must be an integer"):
            resolve_for_model(PluginConfig(), {"serving": {"every": bad}})
    # the shipped traffic model was judged (and its warning head fitted) at one prediction every 0.5 s;
    # the paper model at every frame, as the demo runs it
    assert served_every(None) == served_every("traffic") == 10 and served_every("paper") == 1
    from risk_plugin.cli.main import _plugin_config, build_parser

    parser = build_parser()
    for argv, every in ((["run", "x.sumocfg"], 10), (["run", "x.sumocfg", "--model", "paper"], 1),
                        (["run", "x.sumocfg", "--every", "3"], 3), (["sweep", "--out", "o", "--sumocfg", "x.sumocfg"], 10)):
        assert _plugin_config(parser.parse_args(argv)).every == every, argv


def test_the_model_chooses_the_flag_time_constant_unless_told():
    from risk_plugin.plugin.config import resolve_for_model

    asks = {"serving": {"flag_time_constant_s": 0.72}}
    assert resolve_for_model(PluginConfig(), asks).flag_time_constant_s == 0.72
    assert resolve_for_model(PluginConfig(), {}).flag_time_constant_s == 0.0  # a model that names none
    assert resolve_for_model(PluginConfig(flag_time_constant_s=0.0), asks).flag_time_constant_s == 0.0
    assert resolve_for_model(PluginConfig(flag_time_constant_s=2.0), asks).flag_time_constant_s == 2.0
    for bad in (-1, "fast", float("nan"), True):
        with pytest.raises(UserError, match="serving.flag_time_constant_s must be a finite number"):
            resolve_for_model(PluginConfig(), {"serving": {"flag_time_constant_s": bad}})
    with pytest.raises(UserError, match="serving must be an object"):
        resolve_for_model(PluginConfig(), {"serving": [0.7]})


def test_the_model_chooses_the_flag_threshold_unless_told():
    from risk_plugin.plugin.config import DEFAULT_FLAG_THRESHOLD, resolve_for_model

    asks = {"serving": {"flag_threshold": 0.042}}  # a calibrated model's own operating point
    assert PluginConfig().flag_threshold is None
    assert resolve_for_model(PluginConfig(), asks).flag_threshold == 0.042
    assert resolve_for_model(PluginConfig(), {}).flag_threshold == DEFAULT_FLAG_THRESHOLD == 0.5
    assert resolve_for_model(PluginConfig(flag_threshold=0.3), asks).flag_threshold == 0.3
    for bad in (-0.1, 1.5, "low", True, None):
        with pytest.raises(UserError, match="serving.flag_threshold must be a number in \\[0, 1\\]"):
            resolve_for_model(PluginConfig(), {"serving": {"flag_threshold": bad}})
    with pytest.raises(FieldError, match="flag_threshold"):
        PluginConfig(flag_threshold=1.2)
    # the brake's quantile threshold the same way
    assert resolve_for_model(PluginConfig(), {"serving": {"react_quantile_threshold": 0.042}}).react_quantile_threshold \
        == 0.042
    assert resolve_for_model(PluginConfig(), {}).react_quantile_threshold == 0.5
    assert resolve_for_model(PluginConfig(react_quantile_threshold=0.9), asks).react_quantile_threshold == 0.9
    with pytest.raises(UserError, match="serving.react_quantile_threshold must be a number"):
        resolve_for_model(PluginConfig(), {"serving": {"react_quantile_threshold": 2}})


def test_the_model_names_the_radar_and_the_state_columns_it_reads():
    """A model is served the radar its data was recorded with, and its state columns by name: the
    paper's layout as is, any other order by index, a column the plugin does not sense refused."""
    from risk_plugin.plugin.config import model_radar, served_state_index
    from risk_plugin.sim.frames import state_columns
    from risk_plugin.sim.radar import RadarConfig

    paper = list(state_columns(("dash",)))
    assert model_radar({"state_columns": paper}) is None and model_radar({}) is None
    assert served_state_index({"state_columns": paper}, ("dash",)) is None
    assert served_state_index({}, ("dash",)) is None  # a model that does not say: the served row as is
    radar = list(state_columns(("dash",), radar=True))
    assert model_radar({"state_columns": radar}) == RadarConfig()  # radar columns but no block: the default
    assert model_radar({"state_columns": radar, "radar": {"range_m": 40.0}}) == RadarConfig(range_m=40.0)
    assert served_state_index({"state_columns": radar}, ("dash",)) is None
    shuffled = radar[::-1]
    assert served_state_index({"state_columns": shuffled}, ("dash",)) == list(range(len(radar)))[::-1]
    with pytest.raises(UserError, match="reads state column.s. lidar_m that the plugin does not sense"):
        served_state_index({"state_columns": [*paper, "lidar_m"]}, ("dash",))
    with pytest.raises(UserError, match="model.json radar: unknown key.s. range; allowed"):
        model_radar({"radar": {"range": 40.0}})  # a typo is not a default
    with pytest.raises(UserError, match="RadarConfig.range_m must be a positive number"):
        model_radar({"radar": {"range_m": -1}})
    with pytest.raises(UserError, match="radar must be an object"):
        model_radar({"radar": 60})


def test_the_model_says_whether_it_reads_the_road():
    """The road's columns are served to a model that says ``"road": true`` or reads one of them,
    after the radar's; anything but true/false is refused in one line."""
    from risk_plugin.plugin.config import model_road, served_state_index
    from risk_plugin.sim.frames import state_columns
    from risk_plugin.sim.road import ROAD_COLUMNS

    assert model_road({}) is False and model_road({"state_columns": list(state_columns(("dash",), radar=True))}) is False
    both = list(state_columns(("dash",), radar=True, road=True))
    assert both[-len(ROAD_COLUMNS):] == list(ROAD_COLUMNS)
    assert model_road({"state_columns": both}) is True and model_road({"road": True}) is True
    assert served_state_index({"state_columns": both, "road": True}, ("dash",)) is None
    # a model that reads speed, one radar and one road column: their places in the served row
    picked = ["speed_mps", "cpa_time_s", "link_yield"]
    assert served_state_index({"state_columns": picked}, ("dash",)) == [both.index(c) for c in picked]
    with pytest.raises(UserError, match="model.json: road must be true or false, got 'yes'"):
        model_road({"road": "yes"})


def test_the_model_says_whether_it_reads_the_conflicts():
    """The conflicts' columns are served after the road's to a model that says ``"conflict": true``
    or reads one of them; anything but true/false is refused in one line."""
    from risk_plugin.plugin.config import model_conflict, served_state_index
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS
    from risk_plugin.sim.frames import state_columns

    road = list(state_columns(("dash",), radar=True, road=True))
    assert model_conflict({}) is False and model_conflict({"state_columns": road}) is False
    every = list(state_columns(("dash",), radar=True, road=True, conflict=True))
    assert every == [*road, *CONFLICT_COLUMNS]
    assert model_conflict({"state_columns": every}) is True and model_conflict({"conflict": True}) is True
    assert served_state_index({"state_columns": every, "road": True, "conflict": True}, ("dash",)) is None
    picked = ["speed_mps", "cpa_time_s", "link_yield", "conflict_gap_s"]  # one of each sensor's
    assert served_state_index({"state_columns": picked}, ("dash",)) == [every.index(c) for c in picked]
    with pytest.raises(UserError, match="model.json: conflict must be true or false, got 1"):
        model_conflict({"conflict": 1})


def test_a_model_reading_a_column_nobody_senses_is_refused_before_sumo_starts(tmp_path, tiny_model_dir):
    from risk_plugin.sim.frames import state_columns

    bad = tmp_path / "bad-model"
    shutil.copytree(tiny_model_dir, bad)
    meta = json.loads((bad / "model.json").read_text())
    cols = [*state_columns(("dash",))[:-1], "lidar_m"]  # as many columns as the model reads, one unknown
    (bad / "model.json").write_text(json.dumps({**meta, "state_columns": cols}))
    log = tmp_path / "risk.parquet"
    with pytest.raises(UserError, match="lidar_m that the plugin does not sense"):
        run(RunConfig(scenario="from_right", model=str(bad), log=str(log), plugin=PluginConfig(samples=2)))
    assert not log.exists()
