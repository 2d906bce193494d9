"""Datasets from any .sumocfg: seeded equipping, careless drivers that collide, 20 Hz frames whatever the cfg."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from risk_plugin.data.dataset import check_dataset, read_dataset_json, read_manifest
from risk_plugin.data.episode_io import content_sha256
from risk_plugin.data.record_traffic import (
    TrafficConfig,
    TrafficRun,
    is_careless,
    is_equipped,
    plan_runs,
)
from risk_plugin.data.windows import WindowDataset
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig
from risk_plugin.sim.session import sumo_binary
from risk_plugin.sim.sumocfg import read_sumocfg, step_plan

SMALL = RecordConfig(image_size=32)

NODES = """<nodes>
  <node id="C" x="0" y="0" type="priority"/>
  <node id="W" x="-80" y="0"/><node id="E" x="80" y="0"/>
  <node id="S" x="0" y="-80"/><node id="N" x="0" y="80"/>
</nodes>"""
EDGES = """<edges>
  <edge id="WC" from="W" to="C" numLanes="1" speed="13.9" priority="2"/>
  <edge id="CE" from="C" to="E" numLanes="1" speed="13.9" priority="2"/>
  <edge id="SC" from="S" to="C" numLanes="1" speed="13.9" priority="1"/>
  <edge id="CN" from="C" to="N" numLanes="1" speed="13.9" priority="1"/>
</edges>"""
ROUTES = """<routes>
  <vType id="car" length="4.5" width="1.8" height="1.5"/>
  <vType id="van" length="5.5" width="2.0" height="2.2"/>
  <flow id="we" type="car" from="WC" to="CE" begin="0" end="30" period="2.5" departSpeed="max"/>
  <flow id="sn" type="car" from="SC" to="CN" begin="1" end="30" period="3" departSpeed="max"/>
  <flow id="vn" type="van" from="WC" to="CE" begin="1.2" end="30" period="10" departSpeed="max"/>
</routes>"""


def _cfg(step_s: float) -> str:
    return (f'<configuration><input><net-file value="tiny.net.xml"/><route-files value="tiny.rou.xml"/></input>'
            f'<time><begin value="0"/><end value="60"/><step-length value="{step_s}"/></time></configuration>')


@pytest.fixture(scope="module")
def net_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("traffic")
    (d / "tiny.nod.xml").write_text(NODES)
    (d / "tiny.edg.xml").write_text(EDGES)
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-n", "tiny.nod.xml", "-e", "tiny.edg.xml", "-o", "tiny.net.xml",
                    "--no-turnarounds", "true"], cwd=d, check=True, capture_output=True)
    (d / "tiny.rou.xml").write_text(ROUTES)
    for name, step in (("tiny", 0.1), ("fine", 0.025), ("odd", 0.03)):
        (d / f"{name}.sumocfg").write_text(_cfg(step))
    return d


# -- seeded decisions ---------------------------------------------------------------------------
def test_equip_and_careless_decisions_are_seeded_per_vehicle():
    ids = [f"flow.{i}" for i in range(400)]
    cfg = TrafficConfig(sumocfg="x.sumocfg", equip_probability=0.5, careless_share=0.25)

    def equipped(seed):
        return {v for v in ids if is_equipped(v, "car", seed=seed, config=cfg)}

    assert equipped(3) == equipped(3)
    assert equipped(3) != equipped(4)
    assert 160 <= len(equipped(3)) <= 240
    # order-independent: a vehicle's decision does not depend on the others
    assert {v for v in reversed(ids) if is_equipped(v, "car", seed=3, config=cfg)} == equipped(3)
    careless = {v for v in ids if is_careless(v, seed=3, config=cfg)}
    assert 60 <= len(careless) <= 140 and careless != {v for v in ids if is_careless(v, seed=4, config=cfg)}
    listed = TrafficConfig(sumocfg="x.sumocfg", equip_ids=("a",), equip_vtype="van")
    assert is_equipped("a", "car", seed=0, config=listed) and is_equipped("z", "van", seed=0, config=listed)
    assert not is_equipped("z", "car", seed=0, config=listed)
    with pytest.raises(UserError, match="nothing is equipped"):
        TrafficConfig(sumocfg="x.sumocfg")
    with pytest.raises(UserError, match="within"):
        TrafficConfig(sumocfg="x.sumocfg", equip_probability=1.5)


def test_same_seed_same_equipped_vehicles_and_bytes(net_dir):
    cfg = TrafficConfig(sumocfg=str(net_dir / "tiny.sumocfg"), equip_probability=0.5, end_s=15.0, max_episodes=4)

    def run(seed):
        spec = plan_runs(cfg, seed=seed)[0]
        return sorted((r.meta["parameters"]["vehicle_id"], content_sha256(r.arrays()))
                      for r in TrafficRun(cfg, SMALL, spec))

    a, b, c = run(5), run(5), run(6)
    assert a and a == b  # same vehicles, byte-identical frames and sensors
    assert [v for v, _ in a] != [v for v, _ in c]


# -- careless drivers make collisions; labels ---------------------------------------------------------
def test_careless_run_records_labelled_episodes(net_dir, tmp_path, cli_cmd, cli_env):
    out = tmp_path / "data"
    r = subprocess.run([*cli_cmd, "generate", "--out", str(out), "--sumocfg", str(net_dir / "tiny.sumocfg"),
                        "--equip-probability", "0.5", "--careless-share", "1", "--end", "45", "--episodes", "8",
                        "--seed", "0", "--image-size", "32", "--no-progress", "--json"],
                       capture_output=True, text=True, env=cli_env, timeout=240)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    rows = read_manifest(out)
    assert summary["episodes"] == len(rows) >= 4
    labels = [row["collided"] for row in rows]
    assert any(labels) and not all(labels)
    info = read_dataset_json(out)
    assert info["step_length_s"] == 0.05 and info["traffic"]["step"]["mode"] == "override"
    assert info["traffic"]["step"]["cfg_step_s"] == 0.1 and info["config"]["traffic"]["careless_share"] == 1
    assert check_dataset(out).ok
    for row in rows:
        p = json.loads(row["parameters"])
        assert row["source"] == "sumocfg" and row["scenario"] == "tiny" and row["delay_s"] is None
        assert p["careless"] is True and p["run_episodes"] == len(rows)
        with h5py.File(out / row["file"]) as f:
            t, tte = f["time_s"][()], f["time_to_event_s"][()]
        np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-9)  # 20 Hz although the cfg says 0.1 s
        assert t[-1] <= row["event_time_s"] + 1.0 + 1e-6  # cut at the event plus the margin
        np.testing.assert_allclose(tte, row["event_time_s"] - t, atol=1e-5)
        if row["collided"]:
            assert p["collided_with"] and row["min_distance_m"] == 0.0
            hits = [h for h in (p["sumo_collision_time_s"], p["geometric_collision_time_s"]) if h is not None]
            assert row["event_time_s"] == pytest.approx(min(hits))
        else:
            assert row["min_distance_m"] > 0 and p["collided_with"] is None
    ds = WindowDataset(out)
    assert set(ds.labels.tolist()) == {0.0, 1.0}


def test_without_careless_drivers_nobody_collides(net_dir, tmp_path):
    from risk_plugin.data.generate import GenerateConfig, generate

    cfg = TrafficConfig(sumocfg=str(net_dir / "tiny.sumocfg"), equip_probability=0.5, end_s=45.0, max_episodes=8)
    generate(GenerateConfig(seed=0, scenarios=(), record=SMALL, traffic=cfg), out=tmp_path / "d", workers=1,
             progress=False, log=lambda _: None)
    rows = read_manifest(tmp_path / "d")
    assert rows and not any(r["collided"] for r in rows)


# -- step length: override, resample, refuse ------------------------------------------------------
def test_step_plans():
    assert step_plan(0.05, resample=False).mode == "native"
    p = step_plan(0.1, resample=False)
    assert (p.mode, p.session_step_s, p.substeps) == ("override", 0.05, 1)
    p = step_plan(0.025, resample=True)
    assert (p.mode, p.session_step_s, p.substeps) == ("resample", 0.025, 2)
    assert step_plan(0.01, resample=True).substeps == 5
    for bad in (0.03, 0.1, 1.0):
        with pytest.raises(UserError, match="cannot resample"):
            step_plan(bad, resample=True)


def test_resampled_run_records_20_hz(net_dir):
    cfg = TrafficConfig(sumocfg=str(net_dir / "fine.sumocfg"), equip_ids=("we.0", "vn.0"), end_s=20.0,
                        resample=True, max_episodes=2)
    recs = list(TrafficRun(cfg, SMALL, plan_runs(cfg, seed=1)[0]))
    assert {r.meta["parameters"]["vehicle_id"] for r in recs} == {"we.0", "vn.0"}
    for rec in recs:
        assert rec.meta["parameters"]["step_mode"] == "resample"
        assert rec.meta["parameters"]["sumo_step_length_s"] == 0.025
        np.testing.assert_allclose(np.diff(rec.time_s), 0.05, atol=1e-9)
        assert rec.step_length_s == 0.05


def test_sumocfg_refusals_are_one_line(net_dir, tmp_path, cli_cmd, cli_env):
    r = subprocess.run([*cli_cmd, "generate", "--out", str(tmp_path / "x"), "--sumocfg", str(net_dir / "odd.sumocfg"),
                        "--equip-probability", "0.5", "--resample"], capture_output=True, text=True, env=cli_env,
                       timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot resample a 0.03 s step" in lines[0]
    assert not (tmp_path / "x").exists()
    broken = tmp_path / "broken.sumocfg"
    broken.write_text('<configuration><input><net-file value="gone.net.xml"/></input></configuration>')
    with pytest.raises(UserError, match="gone.net.xml not found"):
        read_sumocfg(broken)
    assert read_sumocfg(net_dir / "tiny.sumocfg").step_length_s == 0.1


def test_traffic_resume_redoes_whole_runs(net_dir, tmp_path):
    """A run counts as finished only with all its episodes; a partial one is redone whole."""
    from risk_plugin.data.dataset import write_manifest
    from risk_plugin.data.generate import GenerateConfig, generate

    cfg = GenerateConfig(seed=2, scenarios=(), record=SMALL, traffic=TrafficConfig(
        sumocfg=str(net_dir / "tiny.sumocfg"), equip_probability=0.5, careless_share=1.0, end_s=25.0,
        max_episodes=3, runs=2))
    out = tmp_path / "d"
    quiet = lambda _msg: None  # noqa: E731
    generate(cfg, out=out, workers=1, progress=False, log=quiet)
    full = read_manifest(out)
    runs = {json.loads(r["parameters"])["run"] for r in full}
    assert runs == {0, 1} and [r["episode_id"] for r in full][0].startswith("tiny-r000-")
    # as if killed: run 0 complete, run 1 with only one of its episodes in the manifest
    run1 = [r for r in full if json.loads(r["parameters"])["run"] == 1]
    assert len(run1) >= 2
    write_manifest(out, [r for r in full if json.loads(r["parameters"])["run"] == 0] + run1[:1])
    summary = generate(cfg, out=out, workers=1, progress=False, resume=True, log=quiet)
    assert summary["kept_episodes"] == len(full) - len(run1) and summary["new_episodes"] == len(run1)
    assert read_manifest(out) == full and check_dataset(out).ok
