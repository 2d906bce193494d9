"""Dataset generation: the deterministic plan, the layout, refusals, and resume after kill -9."""
from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import time

import psutil
import pytest

from risk_plugin.data.dataset import MANIFEST_COLUMNS, check_dataset, read_dataset_json, read_manifest
from risk_plugin.data.generate import GenerateConfig, generate, plan_balance, plan_episodes
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig
from risk_plugin.sim.scenarios import CROSSING, SCENARIOS, sample_params

SMALL = RecordConfig(image_size=32)


def _cfg(n: int, seed: int, **kw) -> GenerateConfig:
    return GenerateConfig(episodes=n, seed=seed, record=SMALL, **kw)


# -- the plan ---------------------------------------------------------------------------------
def test_plan_is_deterministic_balanced_and_picklable():
    specs = plan_episodes(40, seed=3, scenarios=SCENARIOS)
    assert specs == plan_episodes(40, seed=3, scenarios=SCENARIOS)
    assert specs != plan_episodes(40, seed=4, scenarios=SCENARIOS)
    assert pickle.loads(pickle.dumps(specs)) == specs
    assert [s.episode_id for s in specs[:5]] == ["from_right-000000", "from_left-000001", "headon_miss-000002",
                                                 "headon_collision-000003", "from_right-000004"]
    assert len({s.seed for s in specs}) == 40
    # a prefix of a longer plan is the shorter plan: growing a dataset keeps its episodes
    assert plan_episodes(10, seed=3) == specs[:10]
    near = 0
    for s in specs:
        assert s.delay_s >= 0
        if s.scenario in CROSSING:
            cd = sample_params(s.scenario, delay_s=0.0, seed=s.seed).conflict_delay_s
            if s.near_conflict:
                near += 1
                assert abs(s.delay_s - cd) <= 0.4 + 1e-4
            else:
                assert 0.9 - 1e-4 <= abs(s.delay_s - cd) <= 2.0 + 1e-4
        else:
            assert s.near_conflict is None and 0.0 <= s.delay_s <= 3.0
    assert 5 <= near <= 15  # of 20 crossing episodes, about half drawn near the conflict delay
    balance = plan_balance(specs)
    assert balance["episodes"] == 40
    assert balance["per_scenario"]["headon_collision"]["expected_collisions"] == 10
    assert balance["per_scenario"]["headon_miss"]["expected_collisions"] == 0
    assert 0.3 <= balance["expected_collided_share"] <= 0.7


def test_bad_configs_are_user_errors():
    with pytest.raises(UserError):
        GenerateConfig(episodes=0)
    with pytest.raises(UserError):
        GenerateConfig(seed=-1)
    with pytest.raises(UserError, match="unknown scenario"):
        GenerateConfig(scenarios=("sideways",))
    with pytest.raises(UserError, match="camera"):
        RecordConfig(cameras=("roof",))


# -- layout, refusals, in-process run ------------------------------------------------------------
def test_in_process_generation_layout_and_refusals(tmp_path):
    out = tmp_path / "data"
    cfg = _cfg(4, 11)
    summary = generate(cfg, out=out, workers=1, progress=False)
    assert summary["episodes"] == summary["new_episodes"] == 4
    info = read_dataset_json(out)
    assert info["config"]["seed"] == 11 and info["config"]["record"]["image_size"] == 32
    assert {"sumo", "pybullet", "torch", "risk_plugin"} <= set(info["versions"])
    assert info["versions"]["sumo"] and info["versions"]["pybullet"]
    assert info["camera_rig"]["cameras"] == ["left", "dash", "right"] and info["step_length_s"] == 0.05
    rows = read_manifest(out)
    assert [r["episode_id"] for r in rows] == sorted(r["episode_id"] for r in rows)
    assert set(rows[0]) == set(MANIFEST_COLUMNS)
    by_scenario = {r["scenario"]: r for r in rows}
    assert set(by_scenario) == set(SCENARIOS)
    assert by_scenario["headon_collision"]["collided"] and not by_scenario["headon_miss"]["collided"]
    for r in rows:
        assert (out / r["file"]).is_file() and r["file"] == f"episodes/{r['episode_id']}.h5"
        assert r["bytes"] == (out / r["file"]).stat().st_size and len(r["sha256"]) == 64
        assert json.loads(r["parameters"])["delay_s"] == r["delay_s"]
        assert r["source"] == "scenario" and r["n_frames"] > 0
    assert sorted(p.name for p in (out / "episodes").iterdir()) == sorted(f"{r['episode_id']}.h5" for r in rows)
    assert check_dataset(out).ok

    with pytest.raises(UserError, match="not empty.*--resume"):
        generate(cfg, out=out, workers=1, progress=False)
    with pytest.raises(UserError, match="different config.*seed"):
        generate(_cfg(4, 12), out=out, workers=1, progress=False, resume=True)
    again = generate(cfg, out=out, workers=1, progress=False, resume=True)  # nothing left to do
    assert again["new_episodes"] == 0 and read_manifest(out) == rows
    # a dataset written before the radar existed (no "radar" in its record) had none: it resumes,
    # and asking for a radar now is another config
    from dataclasses import replace

    from risk_plugin.sim.radar import RadarConfig

    ds_json = out / "dataset.json"
    old = json.loads(ds_json.read_text())
    del old["config"]["record"]["radar"], old["config"]["record"]["road"]  # nor the road
    ds_json.write_text(json.dumps(old))
    assert generate(cfg, out=out, workers=1, progress=False, resume=True)["new_episodes"] == 0
    with pytest.raises(UserError, match="different config .differs in record.radar.$"):
        generate(replace(cfg, record=replace(cfg.record, radar=RadarConfig())), out=out, workers=1, progress=False,
                 resume=True)
    with pytest.raises(UserError, match="different config .differs in record.road.$"):
        generate(replace(cfg, record=replace(cfg.record, road=True)), out=out, workers=1, progress=False, resume=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not a dataset"):
        generate(cfg, out=tmp_path / "other", workers=1, progress=False, resume=True)


def test_cli_generate_refusal_is_one_line(cli_cmd, cli_env, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    for args, needle in (
        (["--out", str(tmp_path / "full"), "--episodes", "2"], "not empty"),
        (["--out", str(tmp_path / "new"), "--equip-probability", "0.5"], "need(s) --sumocfg"),
        (["--out", str(tmp_path / "new"), "--sumocfg", str(tmp_path / "none.sumocfg"),
          "--equip-probability", "0.5"], "not found"),
        (["--out", str(tmp_path / "new"), "--cameras", "roof"], "unknown camera"),
        (["--out", str(tmp_path / "new"), "--workers", "0"], "--workers"),
    ):
        r = subprocess.run([*cli_cmd, "generate", *args], capture_output=True, text=True, env=cli_env, timeout=120)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], r.stderr


# -- MUST SHOW: kill -9 the whole process tree of a 2-worker run, then --resume -------------------
def _manifest_rows(out) -> int:
    try:
        return len(read_manifest(out))
    except Exception:  # not written yet
        return 0


def _kill_tree(proc: subprocess.Popen) -> list[int]:
    """SIGKILL the run's whole tree: its process group (new session) and any descendant left."""
    tree = [proc.pid]
    try:
        tree += [c.pid for c in psutil.Process(proc.pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        pass
    os.killpg(proc.pid, signal.SIGKILL)
    for pid in tree:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=30)
    deadline = time.time() + 30
    while time.time() < deadline and any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
                                         for p in tree):
        time.sleep(0.1)
    return tree


def test_kill_whole_tree_midway_then_resume_equals_uninterrupted(cli_cmd, cli_env, tmp_path):
    n, seed = 10, 21
    out = tmp_path / "killed"
    args = ["generate", "--out", str(out), "--episodes", str(n), "--seed", str(seed), "--image-size", "32",
            "--workers", "2", "--no-progress"]
    with open(tmp_path / "run1.log", "w") as log:
        proc = subprocess.Popen([*cli_cmd, *args], env=cli_env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        deadline = time.time() + 150
        while _manifest_rows(out) < 1:
            assert proc.poll() is None, (tmp_path / "run1.log").read_text()
            assert time.time() < deadline, "no episode finished in time"
            time.sleep(0.05)
        tree = _kill_tree(proc)
    assert len(tree) >= 3  # the driver plus Ray's processes (raylet, GCS, workers)
    survivors = [p for p in tree if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    assert not survivors
    done_at_kill = _manifest_rows(out)
    print(f"killed a tree of {len(tree)} processes with {done_at_kill} of {n} episodes in the manifest")
    assert 1 <= done_at_kill < n, f"kill landed after the run finished ({done_at_kill} rows)"

    # debris a resume must clear: a file it did not write (moved aside, never deleted), a stray temporary
    # of ours, and a damaged finished file
    (out / "episodes" / "stray-000999.h5").write_bytes(b"not an episode")
    (out / "episodes" / "from_left-000001.h5.tmp-424242").write_bytes(b"half")
    first = read_manifest(out)[0]
    damaged = out / first["file"]
    damaged.write_bytes(damaged.read_bytes()[: first["bytes"] // 2])

    r = subprocess.run([*cli_cmd, *args, "--resume", "--json"], capture_output=True, text=True, env=cli_env,
                       timeout=240)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == n and summary["kept_episodes"] == done_at_kill - 1
    assert summary["new_episodes"] == n - done_at_kill + 1

    chk = subprocess.run([*cli_cmd, "dataset", "check", str(out)], capture_output=True, text=True, env=cli_env,
                         timeout=120)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    assert f"{n} of {n} episodes ok, 0 bad" in chk.stdout

    ref = tmp_path / "uninterrupted"
    generate(GenerateConfig(episodes=n, seed=seed, record=SMALL), out=ref, workers=1, progress=False)
    resumed, reference = read_manifest(out), read_manifest(ref)
    assert len(resumed) == n
    assert resumed == reference  # every column, sha256 and bytes included
    episode_files = sorted(p.name for p in (out / "episodes").iterdir() if p.is_file())
    assert episode_files == sorted(p.name for p in (ref / "episodes").iterdir())
    assert [p.name for p in (out / "episodes" / ".unlisted").iterdir()] == ["stray-000999.h5"]
    assert (out / "episodes" / ".unlisted" / "stray-000999.h5").read_bytes() == b"not an episode"
