"""``dataset check`` / ``dataset stats`` and the loader on damaged files: every bad file is named."""
from __future__ import annotations

import json
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from risk_plugin.data.dataset import check_dataset, dataset_stats, read_manifest, write_manifest
from risk_plugin.data.episode_io import EpisodeFileError
from risk_plugin.data.generate import GenerateConfig, generate
from risk_plugin.data.windows import WindowDataset
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "data"
    generate(GenerateConfig(episodes=4, seed=5, record=RecordConfig(image_size=32)), out=out, workers=1,
             progress=False)
    return out


@pytest.fixture
def copy(dataset, tmp_path):
    dst = tmp_path / "data"
    shutil.copytree(dataset, dst)
    return dst


def _check(cli_cmd, cli_env, data, *extra):
    return subprocess.run([*cli_cmd, "dataset", "check", str(data), *extra], capture_output=True, text=True,
                          env=cli_env, timeout=120)


def _corrupt_image_chunk(path, frame, camera="dash"):
    """Overwrite the compressed bytes of one image chunk in place (same file size)."""
    with h5py.File(path, "r") as f:
        info = f[f"images/{camera}"].id.get_chunk_info(frame)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + 2)
        fh.write(bytes(range(7, 7 + min(64, info.size - 4))))


def test_check_passes_on_a_fresh_dataset(dataset, cli_cmd, cli_env):
    r = _check(cli_cmd, cli_env, dataset)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 of 4 episodes ok, 0 bad file(s)" in r.stdout


def test_truncated_and_corrupted_files_are_named(copy, cli_cmd, cli_env):
    rows = read_manifest(copy)
    truncated, corrupted = copy / rows[0]["file"], copy / rows[1]["file"]
    truncated.write_bytes(truncated.read_bytes()[: rows[0]["bytes"] // 2])
    _corrupt_image_chunk(corrupted, frame=rows[1]["n_frames"] - 40)  # ~1 s before the event
    assert corrupted.stat().st_size == rows[1]["bytes"]

    r = _check(cli_cmd, cli_env, copy)
    assert r.returncode == 1
    bad = [ln for ln in r.stdout.splitlines() if ln.startswith("BAD ")]
    assert len(bad) == 2, r.stdout
    assert bad[0].startswith(f"BAD {rows[0]['file']}: ") and bad[1].startswith(f"BAD {rows[1]['file']}: ")
    assert "2 of 4 episodes ok, 2 bad file(s)" in r.stdout
    rj = _check(cli_cmd, cli_env, copy, "--json")
    report = json.loads(rj.stdout.strip().splitlines()[-1])
    assert rj.returncode == 1 and report["ok"] is False
    assert {b["file"] for b in report["bad"]} == {rows[0]["file"], rows[1]["file"]}

    # the loader: the truncated file is refused while indexing, the corrupt chunk when it is read
    with pytest.raises(EpisodeFileError, match=str(truncated)):
        WindowDataset(copy)
    ds = WindowDataset(copy, episode_ids=[rows[1]["episode_id"]])
    with pytest.raises(EpisodeFileError, match=str(corrupted)):
        for i in range(len(ds)):
            ds[i]
    with pytest.raises(EpisodeFileError, match=str(corrupted)):
        WindowDataset(copy, episode_ids=[rows[1]["episode_id"]], verify=True)


def test_checksum_missing_unlisted_and_temporary_files(copy, cli_cmd, cli_env):
    rows = read_manifest(copy)
    # same shapes, other content: only the checksum can tell
    with h5py.File(copy / rows[2]["file"], "r+") as f:
        f["state"][0, 0] = np.float32(f["state"][0, 0] + 1.0)
    (copy / rows[3]["file"]).unlink()
    (copy / "episodes" / "extra-000001.h5").write_bytes(b"x")
    (copy / "episodes" / "from_left-000001.h5.tmp-77").write_bytes(b"x")
    report = check_dataset(copy)
    reasons = dict(report.bad)
    assert not report.ok and report.n_ok == 2
    assert "checksum mismatch" in reasons[rows[2]["file"]]
    assert "missing" in reasons[rows[3]["file"]]
    assert reasons["episodes/extra-000001.h5"] == "not in the manifest"
    assert "temporary" in reasons["episodes/from_left-000001.h5.tmp-77"]
    with pytest.raises(EpisodeFileError, match="not found"):
        WindowDataset(copy, episode_ids=[rows[3]["episode_id"]])
    r = _check(cli_cmd, cli_env, copy)
    assert r.returncode == 1 and r.stdout.count("BAD ") == 4


def test_manifest_round_trip_is_sorted_and_atomic(copy):
    rows = read_manifest(copy)
    write_manifest(copy, list(reversed(rows)))
    assert read_manifest(copy) == rows
    assert not list(copy.glob("*.tmp-*"))
    with pytest.raises(ValueError, match="duplicate"):
        write_manifest(copy, rows + rows[:1])


def test_stats_counts_balance_and_sizes(dataset, cli_cmd, cli_env):
    rows = read_manifest(dataset)
    s = dataset_stats(dataset)
    assert s["episodes"] == 4 and s["frames"] == sum(r["n_frames"] for r in rows)
    assert s["bytes"] == sum(r["bytes"] for r in rows)
    assert s["collided"] == sum(r["collided"] for r in rows)
    assert s["raw_bytes_per_frame"] == 3 * 32 * 32 * 3
    assert s["bytes_per_frame"] == pytest.approx(s["bytes"] / s["frames"], abs=0.1)
    assert s["compression_ratio"] > 1
    assert set(s["per_scenario"]) == {"from_right", "from_left", "headon_miss", "headon_collision"}
    assert s["per_scenario"]["headon_collision"]["collided_share"] == 1.0
    r = subprocess.run([*cli_cmd, "dataset", "stats", str(dataset), "--json"], capture_output=True, text=True,
                       env=cli_env, timeout=60)
    assert r.returncode == 0 and json.loads(r.stdout) == json.loads(json.dumps(s))
    t = subprocess.run([*cli_cmd, "dataset", "stats", str(dataset)], capture_output=True, text=True, env=cli_env,
                       timeout=60)
    assert t.returncode == 0 and "headon_collision" in t.stdout and "bytes/frame" in t.stdout


def test_not_a_dataset(tmp_path, cli_cmd, cli_env):
    with pytest.raises(UserError, match="not a dataset"):
        check_dataset(tmp_path)
    r = _check(cli_cmd, cli_env, tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
