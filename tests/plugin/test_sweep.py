"""Closed-loop sweeps (built-in scenarios and the user's own sumocfgs): the tables add up by hand, a
rerun (after a kill too) does only what is missing and never writes a run twice, bad input is refused."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.report import read_sweep, results_markdown, results_table
from risk_plugin.judge.sweep_tables import summary_table
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.sweep import (
    SweepConfig,
    TrafficSweepConfig,
    _folder_lock,
    sweep,
    traffic_key,
)
from tests.helpers import COLLIDING_FLOWS, build_tiny_net, one_line_error, run_cli

ROOT = Path(__file__).resolve().parents[2]


def test_sweep_resumes_and_counts(tmp_path, tiny_model_dir):
    cfg = SweepConfig(scenarios=("headon_collision",), delays_s=(0.5,), seeds=(0,), model=str(tiny_model_dir),
                      plugin=PluginConfig(samples=4), variants=("none", "dpm"))
    out = tmp_path / "sweep"
    rows = sweep(cfg, out=out, workers=1, progress=False)
    assert len(rows) == 2
    assert all(r["collided"] for r in rows if r["variant"] == "none")  # head-on collisions always happen
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # a run cut by a kill leaves a partial last line: it is ignored and redone
    (out / "runs.jsonl").write_text(lines[0] + '\n{"scenario": "headon_col')
    again = sweep(cfg, out=out, workers=1, progress=False)
    assert again[0] == rows[0]  # kept as it was, not rerun
    fixed = (out / "runs.jsonl").read_text().splitlines()
    assert len(fixed) == 2 and fixed[0] == lines[0]  # the cut line was dropped and only that run redone

    def outcome(r):
        return {k: v for k, v in r.items() if k != "realtime_factor"}

    assert [outcome(r) for r in again] == [outcome(r) for r in rows]
    table = summary_table(again)
    line = next(t for t in table if t["scenario"] == "headon_collision")
    assert line["runs"] == 1 and line["collisions_none"] == 1
    assert line["false_brakes_dpm"] == 0  # every 'none' run collided, so no brake can be false
    with pytest.raises(UserError, match="another configuration"):
        sweep(SweepConfig(scenarios=("headon_miss",), model=str(tiny_model_dir)), out=out, workers=1, progress=False)


# -- sweeps over the user's own sumocfgs ------------------------------------------------------


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def tiny_traffic(tmp_path):
    return build_tiny_net(tmp_path / "net", flows=COLLIDING_FLOWS)


def traffic_config(sumocfg, model, **changes):
    """Flag threshold 0 and brake quantile 0: every evaluated vehicle is flagged and, in a dpm run,
    braked at its first evaluation, whatever the untrained model's weights."""
    kw = dict(sumocfgs=(str(sumocfg),), seeds=(0, 1), equip_probabilities=(1.0,), flag_thresholds=(0.0,),
              variants=("none", "dpm"), end_s=5.0, model=str(model),
              plugin=PluginConfig(samples=2, react_quantile_threshold=0.0))
    return TrafficSweepConfig(**{**kw, **changes})


def without_rtf(table):
    return [{k: v for k, v in line.items() if k != "rtf"} for line in table]


def test_traffic_sweep_table_worked_out_by_hand(tmp_path, tiny_model_dir, tiny_traffic):
    out = tmp_path / "sweep"
    rows = sweep(traffic_config(tiny_traffic, tiny_model_dir), out=out, workers=1, progress=False)
    assert [(r["seed"], r["variant"], r["flag_threshold"]) for r in rows] == [
        (0, "none", None), (0, "dpm", 0.0), (1, "none", None), (1, "dpm", 0.0)]
    none = [r for r in rows if r["variant"] == "none"]
    dpm = [r for r in rows if r["variant"] == "dpm"]
    for r in none:  # no reaction: m hits p
        assert set(r["collisions"]) == {"m", "p"} and r["brakes"] == {} and r["equipped"] == 3
        assert r["collisions"]["m"] == pytest.approx(4.3)
        # who hit whom, as the row keeps it for the closed loop's made collisions (report.collider_outcomes)
        firsts = {c["vehicle_id"]: c for c in sorted(r["contacts"], key=lambda c: c["time_s"], reverse=True)}
        assert set(firsts) == {"m", "p"} and firsts["m"]["other_id"] == "p" and firsts["p"]["other_id"] == "m"
        assert firsts["m"]["time_s"] == pytest.approx(4.3) and r["brake_starts"] == {}
    for r in dpm:  # everybody brakes at the first evaluation (0.25 s: five frames): nobody collides
        assert r["collisions"] == {} and set(r["brakes"]) == {"m", "p", "q"}
        # each braked once, and held to the end
        assert r["brake_starts"] == {v: [t] for v, t in r["brakes"].items()} and r["contacts"] == []
    assert all((out / r["log"]).is_file() for r in rows)  # logs named relative to the folder

    table = results_table(rows)
    assert [(t["variant"], t["flag_threshold"], t["runs"]) for t in table] == [("none", 0.0, 2), ("dpm", 0.0, 2)]
    tn, td = table
    assert (tn["collisions"], tn["collisions_avoided"], tn["brakes"], tn["false_brakes"]) == (4, None, 0, None)
    # avoided = none - dpm per seed: (2 - 0) + (2 - 0); false brakes: q, braked in both seeds, collides in neither
    assert (td["collisions"], td["collisions_avoided"], td["brakes"], td["false_brakes"]) == (0, 4, 6, 2)
    assert tn["equipped"] == td["equipped"] == 6
    # threshold 0: the colliders are warned from their first evaluation, 4.3 - 0.25 s before
    assert tn["warned_dpm"] == 4 == sum(r["scores"]["dpm"]["warned_collisions"] for r in none)
    assert tn["lead_dpm_s"] == pytest.approx(4.05, abs=1e-3)
    assert td["warned_dpm"] == 0 and td["lead_dpm_s"] is None  # nothing left to warn of
    # false flags: one rising flag per vehicle; q's is false in a none run, all three in a dpm run
    for line, group, false in ((tn, none, 2), (td, dpm, 6)):
        n_rows = sum(r["scores"]["dpm"]["rows"] for r in group)
        assert line["false_flags_per_h_dpm"] == pytest.approx(false / (n_rows * 0.05 / 3600), abs=0.01)
        ap = [r["scores"]["dpm"]["average_precision"] for r in group if r["scores"]["dpm"]["average_precision"]]
        assert line["ap_dpm"] == (pytest.approx(sum(ap) / len(ap), abs=1e-4) if ap else None)
        assert line["rtf"] == pytest.approx(sum(r["simulated_s"] for r in group) / sum(r["wall_s"] for r in group),
                                            abs=1e-3)
        ttc = [r["scores"]["ttc"] for r in group]
        assert line["warned_ttc"] == sum(s["warned_collisions"] for s in ttc)
    assert td["ap_dpm"] is None  # no collision in a dpm run: AP undefined
    md = results_markdown(table).splitlines()
    assert len(md) == 4 and md[2].split(" | ")[4:6] == ["none", "2"] and " | 6 | 4 | – | 0 | – | 4 | " in md[2]


def test_traffic_sweep_resumes_only_what_is_missing(tmp_path, tiny_model_dir, tiny_traffic, monkeypatch):
    cfg = traffic_config(tiny_traffic, tiny_model_dir)
    out = tmp_path / "sweep"
    rows = sweep(cfg, out=out, workers=1, progress=False)
    table = results_table(rows)
    runs = out / "runs.jsonl"
    lines = runs.read_text().splitlines()
    assert len(lines) == 4
    # as a kill leaves it: the last run never written, the second cut in half mid-write
    runs.write_text("\n".join([lines[0], lines[1][: len(lines[1]) // 2], lines[2]]) + "\n")

    import risk_plugin.plugin.run as run_mod

    calls = []
    real = run_mod.run
    monkeypatch.setattr(run_mod, "run", lambda config, **kw: calls.append(config.seed) or real(config, **kw))
    again = sweep(cfg, out=out, workers=1, progress=False)
    assert len(calls) == 2  # only the two missing runs
    fixed = runs.read_text().splitlines()
    keys = [traffic_key(json.loads(line)) for line in fixed]
    assert len(keys) == len(set(keys)) == 4 and fixed[0] == lines[0] and fixed[1] == lines[2]
    assert again[0] == rows[0] and again[2] == rows[2]  # kept as they were
    assert without_rtf(results_table(again)) == without_rtf(table)
    calls.clear()
    assert sweep(cfg, out=out, workers=1, progress=False) == again and calls == []  # nothing left to do
    with _folder_lock(out), pytest.raises(UserError, match="another sweep is writing"):
        sweep(cfg, out=out, workers=1, progress=False)
    with pytest.raises(UserError, match="another configuration"):
        sweep(traffic_config(tiny_traffic, tiny_model_dir, seeds=(0,)), out=out, workers=1, progress=False)


def _session_pids(sid):
    import psutil

    out = []
    for pid in psutil.pids():
        try:
            if os.getsid(pid) == sid:
                out.append(pid)
        except OSError:
            pass
    return out


def _reap(sid, wait_s=30.0):
    """Wait for what the killed sweep started (Ray's workers notice their raylet is gone and
    leave); whatever is still there after ``wait_s`` is killed by its pid."""
    deadline = time.monotonic() + wait_s
    while _session_pids(sid) and time.monotonic() < deadline:
        time.sleep(0.5)
    for pid in _session_pids(sid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_killed_ray_sweep_reruns_to_the_in_process_table(tmp_path, tiny_model_dir, tiny_traffic, cli_env):
    """A 2-worker Ray sweep, its whole process group killed with SIGKILL after two runs, then rerun:
    the same rows as one uninterrupted in-process sweep, none twice."""
    out = tmp_path / "ray"
    argv = [sys.executable, "-m", "risk_plugin.cli.main", "sweep", "--out", str(out), "--sumocfg", str(tiny_traffic),
            "--seeds", "0,1", "--variants", "none,dpm,ttc", "--flag-threshold", "0,1", "--equip-probability", "1",
            "--end", "5", "--react-quantile", "0", "--samples", "2", "--model", str(tiny_model_dir),
            "--workers", "2", "--no-progress"]
    runs = out / "runs.jsonl"
    proc = subprocess.Popen(argv, cwd=ROOT, env=cli_env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < 240:
            if runs.is_file() and len(runs.read_text().splitlines()) >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.stderr.read()  # still running: killed mid-way
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        _reap(proc.pid)
    kept = []
    for line in runs.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            json.loads(line)
            kept.append(line)
    grid = 2 * (1 + 2 + 1)  # per seed: none, dpm at 0 and at 1, ttc
    assert 2 <= len(kept) < grid
    rerun = subprocess.Popen(argv, cwd=ROOT, env=cli_env, start_new_session=True, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        _, err = rerun.communicate(timeout=400)
    finally:
        _reap(rerun.pid)
    assert rerun.returncode == 0, err
    lines = runs.read_text().splitlines()
    keys = [traffic_key(json.loads(line)) for line in lines]
    assert len(keys) == len(set(keys)) == grid and lines[: len(kept)] == kept  # only the missing ones were run

    ref = sweep(traffic_config(tiny_traffic, tiny_model_dir, variants=("none", "dpm", "ttc"), flag_thresholds=(0.0, 1.0)),
                out=tmp_path / "in_process", workers=1, progress=False)
    _, rows = read_sweep(out)
    assert without_rtf(results_table(rows)) == without_rtf(results_table(ref))
    strip = ("wall_s", "realtime_factor", "scores", "dpm_by_threshold")  # timings; scores compared in the table
    assert [{k: v for k, v in r.items() if k not in strip} for r in rows] == [
        {k: v for k, v in r.items() if k not in strip} for r in ref]


# -- refusals -----------------------------------------------------------------------------------
def test_traffic_sweep_refusals(tmp_path, tiny_model_dir, tiny_traffic):
    bad_xml = tmp_path / "bad.sumocfg"
    bad_xml.write_text("<configuration><input>")
    routes = tmp_path / "routes.sumocfg"
    routes.write_text("<routes/>")
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    base = ["sweep", "--out", str(tmp_path / "o"), "--model", str(tiny_model_dir)]
    cfg = ["--sumocfg", str(tiny_traffic)]
    cases = [
        (["--sumocfg", str(tmp_path / "missing.sumocfg")], "sumocfg not found"),
        (["--sumocfg", str(bad_xml)], "is malformed XML"),
        (["--sumocfg", str(routes)], "is not a SUMO configuration file"),
        (["--sumocfg", str(tiny_traffic), str(tiny_traffic)], "--sumocfg names"),
        ([*cfg, "--seeds", ""], "--seeds: '' is an empty range"),
        ([*cfg, "--seeds", "0,0"], "--seeds names 0 twice"),
        ([*cfg, "--scale", ""], "--scale must name at least one demand scale"),
        ([*cfg, "--scale", "0"], "--scale must be finite numbers > 0, got 0.0"),
        ([*cfg, "--equip-probability", ""], "--equip-probability must name at least one"),
        ([*cfg, "--equip-probability", "0,1.5"], "--equip-probability must be in (0, 1], got 0.0"),
        ([*cfg, "--flag-threshold", ""], "--flag-threshold must name at least one flag threshold"),
        ([*cfg, "--flag-threshold", "0.5,2"], "--flag-threshold must be in [0, 1], got 2.0"),
        ([*cfg, "--variants", ""], "--variants must name at least one"),
        ([*cfg, "--variants", "none,slam"], "--variants has unknown sweep variant(s) ['slam']"),
        ([*cfg, "--variants", "ttc", "--no-ttc"], "--variants names ttc"),
        ([*cfg, "--end", "0"], "--end must be > 0 s"),
        ([*cfg, "--scenarios", "from_right"], "give one or the other"),
        ([*cfg, "--delays", "0.5"], "give one or the other"),
        (["--scale", "2"], "--scale needs --sumocfg"),
        (["--end", "5"], "--end needs --sumocfg"),
        (["--flag-threshold", "0.3,0.5"], "--flag-threshold takes one value for the built-in scenarios"),
        (["--delays", ""], "--delays must name at least one delay"),
    ]
    for extra, line in cases:
        rc, _, err = run_cli([*base, *extra])
        got = one_line_error(rc, err)
        assert line in got and "Config." not in got, (extra, got)
    for out, line in ((a_file, "exists and is not a directory"), (a_file / "sub", "which is a file")):
        rc, _, err = run_cli(["sweep", "--out", str(out), *cfg, "--model", str(tiny_model_dir)])
        assert line in one_line_error(rc, err)
    assert not (tmp_path / "o").exists()  # nothing was written for a refused sweep


def test_traffic_sweep_cli_prints_the_table_and_writes_figures(tmp_path, tiny_model_dir, tiny_traffic):
    out = tmp_path / "o"
    rc, stdout, err = run_cli(["sweep", "--out", str(out), "--sumocfg", str(tiny_traffic), "--seeds", "0",
                               "--variants", "none,dpm", "--flag-threshold", "0", "--equip-probability", "1",
                               "--end", "5", "--react-quantile", "0", "--samples", "2", "--model", str(tiny_model_dir),
                               "--no-progress", "--json"])
    assert rc == 0, err
    summary = json.loads(stdout)
    _, rows = read_sweep(out)
    assert summary["runs"] == 2 and summary["summary"] == results_table(rows)
    assert sorted(Path(f).name for f in summary["figures"]) == ["collisions_by_variant.png", "tradeoff.png"]
    assert all(Path(f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in summary["figures"])
    from risk_plugin.judge.report import sweep_report

    md = (out / "summary.md").read_text()
    assert md == sweep_report(out, figures=False)["markdown"] + "\n"
    # the results table, then the closed loop by truth and the decision of the runs without reaction
    assert md.startswith(results_markdown(results_table(rows)) + "\n\nThe closed loop by truth")
    assert "| dpm | 0 | any | 1 |" in md and "Runs without reaction, pooled. Warnings against" in md
    # the brake rules its run without reaction supports, and bad input to it
    rc, stdout, err = run_cli(["brake-rule", str(out), "--json"])
    assert rc == 0, err
    rule = json.loads(stdout)
    assert rule["runs"] == 1 and rule["truth"] == "rule" and len(rule["candidates"]) == 2 * 15 + 1 + 8  # and the flag, alone or with TTC
    assert rule["reference"]["rule"] == "ttc flag"
    rc, _, err = run_cli(["brake-rule", str(out), "--truth", "nope"])
    assert rc == 2 and "unknown --truth 'nope'" in one_line_error(rc, err)
    rc, _, err = run_cli(["brake-rule", str(tmp_path / "nowhere")])
    assert rc == 2 and one_line_error(rc, err)


def test_equip_vclass_is_a_sweep_field_named_by_its_flag_and_absent_from_old_sweep_json(tmp_path):
    from risk_plugin.config import to_dict

    cfg = build_tiny_net(tmp_path / "net")
    # the default (passenger cars) leaves sweep.json as sweeps wrote it before the field existed
    assert "equip_vclasses" not in to_dict(TrafficSweepConfig(sumocfgs=(str(cfg),)))
    assert TrafficSweepConfig(sumocfgs=(str(cfg),), equip_vclasses=["bus", "passenger"]).equip_vclasses == ("bus", "passenger")
    assert to_dict(TrafficSweepConfig(sumocfgs=(str(cfg),), equip_vclasses=None))["equip_vclasses"] is None
    rc, _, err = run_cli(["sweep", "--out", str(tmp_path / "sw"), "--sumocfg", str(cfg), "--equip-vclass", "spaceship"])
    line = one_line_error(rc, err)
    assert "--equip-vclass" in line and "'spaceship'" in line
    assert not (tmp_path / "sw").exists()  # refused before anything was written
    rc, _, err = run_cli(["sweep", "--out", str(tmp_path / "sw2"), "--equip-vclass", "bus"])
    assert "--equip-vclass needs --sumocfg" in one_line_error(rc, err)


def test_a_sweep_equips_only_the_classes_asked_for(tmp_path):
    """The tiny net's flows are passenger cars: equipping buses only equips nobody; all equips them."""
    cfg = build_tiny_net(tmp_path / "net")
    common = dict(sumocfgs=(str(cfg),), variants=("none",), end_s=12.0, equip_probabilities=(1.0,),
                  plugin=PluginConfig(samples=2, every=10))
    rows = {}
    for name, classes in (("bus", ("bus",)), ("all", None)):
        out = tmp_path / name
        sweep(TrafficSweepConfig(**common, equip_vclasses=classes), out=out, workers=1)
        rows[name] = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert rows["bus"][0]["equipped"] == 0
    assert rows["all"][0]["equipped"] >= 3  # three flows depart within the first 12 s
