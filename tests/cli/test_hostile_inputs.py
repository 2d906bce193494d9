"""Hostile and careless input to the CLI: each is one line on stderr, exit 2, and nothing already
written is lost or corrupted (docs/architecture.md §3, CLI).

Real SUMO, real files, tiny data (32x32 images, one camera, a few episodes); the only stand-in is a
full disk, simulated by an episode (or manifest) writer that raises ENOSPC.
"""
from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from risk_plugin.data.dataset import check_dataset, read_manifest, write_manifest
from tests.helpers import TINY_MODEL_TOML, build_tiny_net, one_line_error, run_cli

DASH = ["--cameras", "dash", "--image-size", "32"]
NOT_WRITABLE = "/proc/risk-plugin-test/out"  # root ignores mode bits; nothing can be created under /proc


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """Four scenario episodes, dash camera, 32x32 (the conftest tiny model reads them)."""
    out = tmp_path_factory.mktemp("hostile") / "data"
    rc, _, err = run_cli(["generate", "--out", str(out), "--episodes", "4", "--seed", "5", *DASH, "--no-progress"])
    assert rc == 0, err
    return out


@pytest.fixture
def copy(data, tmp_path) -> Path:
    dst = tmp_path / "data"
    shutil.copytree(data, dst)
    return dst


@pytest.fixture(scope="module")
def tiny_toml(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(TINY_MODEL_TOML)
    return path


def _error_line(rc: int, err: str) -> str:
    """The contract for a failure after the run started: exit 2, no traceback, exactly one error line
    (progress lines such as generate's "plan: ..." may precede it), and it is the last line."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and "Traceback" not in err, err
    errors = [ln for ln in lines if ln.startswith("risk-plugin")]
    assert len(errors) == 1 and lines[-1] == errors[0], err
    return errors[0]


def _rewrite_state(path: Path, frame: int, column: int, value: float) -> None:
    """Overwrite one float32 of ``state`` in place, at the raw bytes: the file keeps its size, so only
    the content checksum can tell."""
    with h5py.File(path, "r") as f:
        ds = f["state"]
        offset, width = ds.id.get_offset(), ds.shape[1]
    assert offset is not None  # a contiguous dataset
    with open(path, "r+b") as fh:
        fh.seek(offset + 4 * (frame * width + column))
        fh.write(np.float32(value).tobytes())


# -- 1. <sumoConfiguration> is a SUMO configuration ------------------------------------------------
def test_sumo_configuration_root_is_read_and_runs(tmp_path, tiny_model_dir):
    from risk_plugin.sim.sumocfg import read_sumocfg

    cfg = build_tiny_net(tmp_path / "net")
    text = cfg.read_text()
    cfg.write_text(text.replace("<configuration>", "<sumoConfiguration>").replace("</configuration>",
                                                                                   "</sumoConfiguration>"))
    assert "<sumoConfiguration>" in cfg.read_text()
    info = read_sumocfg(cfg)
    assert info.net_file.name == "t.net.xml"

    out = tmp_path / "traffic"
    rc, stdout, err = run_cli(["generate", "--out", str(out), "--sumocfg", str(cfg), "--equip-probability", "1",
                               "--episodes", "1", "--end", "20", *DASH, "--no-progress", "--json"])
    assert rc == 0, err
    assert json.loads(stdout)["episodes"] == 1 and check_dataset(out).ok

    rc, stdout, err = run_cli(["run", str(cfg), "--model", str(tiny_model_dir), "--equip-probability", "1",
                               "--end", "3", "--samples", "2", "--no-ttc", "--json"])
    assert rc == 0, err
    assert json.loads(stdout)["simulated_s"] > 0

    other = tmp_path / "routes.sumocfg"
    other.write_text("<routes/>")
    msg = one_line_error(*run_cli(["generate", "--out", str(tmp_path / "x"), "--sumocfg", str(other),
                                   "--equip-probability", "1"])[::2])
    assert "not a SUMO configuration file" in msg and "<sumoConfiguration>" in msg


# -- 2. outputs that cannot be written, refused before the work -----------------------------------
@pytest.mark.parametrize("kind", ["read-only", "under a file", "a file"])
def test_unwritable_outputs_are_refused_before_any_work(kind, data, tmp_path, tiny_model_dir):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    out = {"read-only": NOT_WRITABLE, "under a file": str(a_file / "sub"), "a file": str(a_file)}[kind]
    missing = str(tmp_path / "no-such-data")
    episode = str(data / read_manifest(data)[0]["file"])
    for argv in (
        # the data does not exist either: the --out refusal comes first, before anything is read
        ["train", "--data", missing, "--out", out, "--cameras", "dash"],
        ["predict", "--episode", str(tmp_path / "no-such.h5"), "--time", "1", "--out", out],
        ["generate", "--out", out, "--episodes", "1", *DASH],
        # real inputs: still refused, in one line, before training / the MC passes
        ["train", "--data", str(data), "--out", out, "--cameras", "dash"],
        ["predict", "--episode", episode, "--time", "1", "--model", str(tiny_model_dir), "--out", out],
    ):
        msg = one_line_error(*run_cli(argv)[::2])
        assert "--out" in msg, (argv, msg)
    assert a_file.read_text() == "mine"


def test_train_refuses_an_existing_model_unless_force(data, tiny_toml, tmp_path):
    out = tmp_path / "model"
    argv = ["train", "--data", str(data), "--out", str(out), "--cameras", "dash", "--stride", "8",
            "--config", str(tiny_toml), "--val-fraction", "0", "--mc-samples", "2", "--no-progress", "--json"]
    rc, _, err = run_cli(argv)
    assert rc == 0, err
    before = (out / "model.json").read_bytes()
    msg = one_line_error(*run_cli(argv)[::2])
    assert "already holds a model" in msg and "--force" in msg
    assert (out / "model.json").read_bytes() == before  # untouched
    rc, _, err = run_cli([*argv, "--force", "--seed", "1"])
    assert rc == 0, err
    assert json.loads((out / "model.json").read_text())["seed"] == 1


# -- 3. a full disk ends generation in one line; what was kept stays valid ------------------------
def test_disk_full_during_generate_is_one_line_and_keeps_the_finished_episodes(tmp_path, monkeypatch):
    from risk_plugin.data import episode_io

    real = episode_io.write_episode
    calls = []

    def full_after_first(path, record, **kw):
        calls.append(Path(path).name)
        if len(calls) > 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, record, **kw)

    monkeypatch.setattr(episode_io, "write_episode", full_after_first)
    out = tmp_path / "data"
    argv = ["generate", "--out", str(out), "--episodes", "3", "--seed", "2", *DASH, "--no-progress"]
    msg = _error_line(*run_cli(argv)[::2])
    assert f"writing {out / 'episodes' / calls[1]} failed" in msg and "No space left on device" in msg
    assert "1 finished episode(s) kept" in msg and "--resume" in msg
    rows = read_manifest(out)
    assert [r["file"] for r in rows] == [f"episodes/{calls[0]}"]
    assert sorted(p.name for p in (out / "episodes").iterdir()) == [calls[0]]  # no temporary left
    report = check_dataset(out)
    assert report.ok and report.n_ok == 1
    rc, _, err = run_cli(["dataset", "check", str(out)])
    assert rc == 0, err

    monkeypatch.setattr(episode_io, "write_episode", real)  # space again: --resume completes the run
    rc, _, err = run_cli([*argv, "--resume"])
    assert rc == 0, err
    assert len(read_manifest(out)) == 3 and check_dataset(out).ok


def test_disk_full_on_the_manifest_keeps_the_last_manifest_valid(tmp_path, monkeypatch):
    from risk_plugin.data import generate as gen

    real, calls = gen.write_manifest, []

    def full_on_third(data_dir, rows):
        calls.append(1)
        if len(calls) >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(data_dir, rows)

    monkeypatch.setattr(gen, "write_manifest", full_on_third)
    out = tmp_path / "data"
    # flush_interval 0: the manifest is rewritten after every episode (calls: start, episode 1, episode 2)
    with pytest.raises(gen.WriteFailed, match=r"manifest\.parquet failed: No space left on device"):
        gen.generate(gen.GenerateConfig(episodes=3, seed=2, record=gen.RecordConfig(cameras=("dash",),
                                                                                   image_size=32)),
                     out=out, workers=1, progress=False, flush_interval_s=0.0, log=lambda m: None)
    rows = read_manifest(out)
    assert len(rows) == 1  # what the last manifest written lists
    assert sorted(p.name for p in (out / "episodes").iterdir()) == [Path(rows[0]["file"]).name]
    assert check_dataset(out).ok


# -- 4. train / cv / experiment verify the content checksums ---------------------------------------
def test_train_cv_experiment_refuse_an_episode_whose_checksum_differs(copy, tiny_toml, tmp_path):
    row = read_manifest(copy)[1]
    path = copy / row["file"]
    _rewrite_state(path, frame=3, column=0, value=12345.0)
    assert path.stat().st_size == row["bytes"]  # same size: only the checksum can tell
    common = ["--data", str(copy), "--cameras", "dash", "--stride", "8", "--config", str(tiny_toml),
              "--no-progress"]
    for argv in (["train", *common, "--out", str(tmp_path / "m")],
                 ["cv", *common, "--k", "2", "--out", str(tmp_path / "cv")],
                 ["experiment", "inputs", *common, "--k", "2", "--out", str(tmp_path / "study"), "--no-figures"]):
        msg = one_line_error(*run_cli(argv)[::2])
        assert row["episode_id"] in msg and "manifest checksum" in msg and "dataset check" in msg, msg
    # with its progress bar on (the default), the bar is wiped before the error: on a terminal, where a
    # carriage return goes back over the line, the error is the one line the user sees
    rc, _, err = run_cli(["train", *[a for a in common if a != "--no-progress"], "--out", str(tmp_path / "m")])
    seen = [seg.split("\r")[-1] for seg in err.split("\n")]
    seen = [line for line in seen if line.strip()]
    assert rc == 2 and len(seen) == 1 and seen[0].startswith("risk-plugin: error: ") and "manifest checksum" in seen[0], err
    assert not (tmp_path / "m").exists() and not (tmp_path / "cv" / "fold_00.json").exists()
    assert not (tmp_path / "study" / "study.json").exists()


# -- 5. --resume never deletes a file it did not write --------------------------------------------
def test_resume_moves_aside_what_it_did_not_write(tmp_path):
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.sim.frames import RecordConfig

    record = RecordConfig(cameras=("dash",), image_size=32)
    foreign = tmp_path / "foreign"  # another dataset (other seed): its episodes are complete, valid files
    generate(GenerateConfig(episodes=3, seed=9, record=record), out=foreign, workers=1, progress=False,
             log=lambda m: None)
    out = tmp_path / "data"
    argv = ["generate", "--out", str(out), "--episodes", "3", "--seed", "2", *DASH, "--no-progress"]
    rc, _, err = run_cli(argv)
    assert rc == 0, err
    rows = read_manifest(out)
    ep = out / "episodes"
    # as a killed run leaves it: the last episode finished but is not yet in the manifest
    write_manifest(out, rows[:2])
    own_unlisted = ep / Path(rows[2]["file"]).name
    # not ours: a complete episode of another dataset under a name this plan would write, and a user file
    theirs = ep / own_unlisted.name
    own_unlisted.unlink()
    shutil.copy(foreign / "episodes" / theirs.name, theirs)
    their_bytes = theirs.read_bytes()
    shutil.copy(foreign / "episodes" / theirs.name, ep / "mine.h5")
    (ep / "notes.txt").write_text("my notes")
    (ep / f"{rows[0]['episode_id']}.h5.tmp-4242").write_bytes(b"half")  # our own leftover temporary

    rc, _, err = run_cli([*argv, "--resume"])
    assert rc == 0, err
    assert "moved aside, not deleted" in err and ".unlisted" in err
    aside = ep / ".unlisted"
    assert sorted(p.name for p in aside.iterdir()) == sorted(["mine.h5", "notes.txt", theirs.name])
    assert (aside / theirs.name).read_bytes() == their_bytes and (aside / "notes.txt").read_text() == "my notes"
    assert (aside / "mine.h5").read_bytes() == their_bytes
    assert read_manifest(out) == rows  # the redone episode is this plan's again
    assert sorted(p.name for p in ep.iterdir() if p.is_file()) == sorted(Path(r["file"]).name for r in rows)
    assert check_dataset(out).ok  # the moved-aside folder is not part of the dataset

    # an unlisted episode this very plan wrote (finished after the last manifest of a killed run) is redone
    write_manifest(out, rows[:2])
    rc, _, err = run_cli([*argv, "--resume"])
    assert rc == 0, err
    assert "moved aside" not in err and read_manifest(out) == rows
    assert sorted(p.name for p in aside.iterdir()) == sorted(["mine.h5", "notes.txt", theirs.name])


# -- 6. NaN in an episode's state -----------------------------------------------------------------
def test_predict_on_nan_state_names_episode_array_and_frame(copy, tiny_model_dir):
    row = read_manifest(copy)[0]
    path = copy / row["file"]
    _rewrite_state(path, frame=30, column=3, value=float("nan"))
    with h5py.File(path, "r") as f:
        t = float(f["time_s"][32])
        speed_col = json.loads(f["state"].attrs["columns"])[3]
    msg = one_line_error(*run_cli(["predict", "--episode", str(path), "--time", f"{t:.3f}", "--samples", "4",
                                   "--model", str(tiny_model_dir)])[::2])
    assert row["episode_id"] in msg and "state" in msg and "frame 30" in msg and "nan" in msg
    assert speed_col in msg


# -- 7. settings that mean nothing ----------------------------------------------------------------
def test_meaningless_settings_are_refused_with_the_reason(data, tiny_model_dir):
    from risk_plugin.plugin.config import MAX_SAMPLES, PluginConfig

    run = ["run", "--scenario", "from_right", "--model", str(tiny_model_dir)]
    msg = one_line_error(*run_cli([*run, "--ttc-threshold", "-1"])[::2])
    assert msg.startswith("risk-plugin: error: --ttc-threshold must be") and "> 0" in msg
    assert "--ttc-threshold" in one_line_error(*run_cli([*run, "--ttc-threshold", "0"])[::2])
    msg = one_line_error(*run_cli([*run, "--samples", "100000"])[::2])
    assert f"--samples must be <= {MAX_SAMPLES}" in msg and "GB per vehicle" in msg
    msg = one_line_error(*run_cli(["sweep", "--out", "o", "--seeds", "5-1"])[::2])
    assert "--seeds" in msg and "empty range" in msg
    assert "empty range" in one_line_error(*run_cli(["sweep", "--out", "o", "--seeds", ","])[::2])

    # 0 passes means the deterministic net, in run (PluginConfig) and predict alike
    assert PluginConfig(samples=0).samples == 0
    episode = data / read_manifest(data)[0]["file"]
    predict = ["predict", "--episode", str(episode), "--time", "2", "--model", str(tiny_model_dir)]
    rc, stdout, err = run_cli([*predict, "--samples", "0"])
    assert rc == 0, err
    assert "deterministic net" in stdout
    rc, stdout, err = run_cli([*predict, "--samples", "0", "--json"])
    assert rc == 0 and json.loads(stdout)["n_samples"] == 0 and json.loads(stdout)["p_std"] == 0
    # more passes than this machine's memory holds: refused before any pass, with the figure
    msg = one_line_error(*run_cli([*predict, "--samples", "1000000000000"])[::2])
    assert "--samples 1000000000000 needs ~" in msg and "GB" in msg and "memory available" in msg


def test_memory_estimate_of_the_shipped_model():
    from risk_plugin.errors import UserError
    from risk_plugin.learn.episode_predict import check_samples_fit
    from risk_plugin.model.dpm import ModelConfig, mc_memory_bytes

    cfg = ModelConfig(state_dim=20)  # the shipped model's shape (3 cameras, 64x64, 8x8 grid)
    per_pass = mc_memory_bytes(cfg, 10_000) / 10_000
    assert 150e3 < per_pass < 200e3  # measured ~176 KB per pass and vehicle (peak RSS)
    assert mc_memory_bytes(cfg, 50_000, max_rows=8192) < mc_memory_bytes(cfg, 50_000) / 3  # chunking bounds it
    check_samples_fit(cfg, 1000, available=2 * 10**9)
    with pytest.raises(UserError, match=r"--samples 100000 needs ~.* GB .*use --samples \d+ or fewer"):
        check_samples_fit(cfg, 100_000, available=2 * 10**9)


# -- 8. messages ----------------------------------------------------------------------------------
def test_corrupt_manifest_is_one_printable_line_naming_the_file(copy, tiny_toml):
    good = (copy / "manifest.parquet").read_bytes()
    seen = 0
    for pos in range(4, len(good) - 8, max(1, len(good) // 60)):
        bad = bytearray(good)
        bad[pos:pos + 3] = b"\x0e\n\x1b"
        (copy / "manifest.parquet").write_bytes(bytes(bad))
        for argv in (["dataset", "check", str(copy)], ["dataset", "stats", str(copy)]):
            rc, _, err = run_cli(argv)
            if rc != 2:
                continue  # a byte the reader does not need (or, for check, a row it then finds bad)
            seen += 1
            msg = one_line_error(rc, err)
            assert "manifest.parquet" in msg and msg.isprintable(), repr(msg)
    assert seen > 5
    from risk_plugin.data.episode_io import one_line

    assert one_line("Couldn't deserialize thrift: don't know what type: \x0e\nDeserializing page header failed.\n") \
        == "Couldn't deserialize thrift: don't know what type: \\x0e; Deserializing page header failed."


def test_step_length_hint_names_the_flag_run_has():
    from risk_plugin.errors import UserError
    from risk_plugin.sim.frames import frame_every_steps

    with pytest.raises(UserError) as info:
        frame_every_steps(0.03)
    assert "--keep-step-length" in str(info.value) and "--step-length 0.05" not in str(info.value)


def test_dataset_stats_hints_at_missing_and_resized_files(copy):
    rc, out, err = run_cli(["dataset", "stats", str(copy)])
    assert rc == 0, err
    assert "hint" not in out
    rows = read_manifest(copy)
    (copy / rows[0]["file"]).unlink()
    with open(copy / rows[1]["file"], "ab") as fh:
        fh.write(b"x")
    rc, out, err = run_cli(["dataset", "stats", str(copy)])
    assert rc == 0, err
    hint = [ln for ln in out.splitlines() if ln.startswith("hint:")]
    assert len(hint) == 1 and "1 episode file(s) missing" in hint[0] and "size differs" in hint[0]
    assert f"risk-plugin dataset check {copy}" in hint[0]
    rc, out, _ = run_cli(["dataset", "stats", str(copy), "--json"])
    s = json.loads(out)
    assert s["file_problems"] == {"missing": 1, "size_differs": 1, "unlisted": 0} and s["hint"]
    assert s["episodes"] == len(rows)  # the counts stay the manifest's


# -- 9. --help shows every default -----------------------------------------------------------------
def test_help_shows_the_defaults_that_apply():
    for cmd in (["generate"], ["dataset"], ["dataset", "check"], ["dataset", "stats"], ["train"], ["cv"],
                ["experiment"], ["predict"]):
        rc, out, _ = run_cli([*cmd, "--help"])
        assert rc == 0 and "usage:" in out
    _, out, _ = run_cli(["train", "--help"])
    text = " ".join(out.split())
    assert "--force replace a model already in --out" in text
    assert "(default: left,dash,right, or the --config file's model.cameras)" in text
    assert "(default: images+state+action, or the --config file's model.inputs)" in text
    _, out, _ = run_cli(["experiment", "--help"])
    assert "(grouped, default)" not in " ".join(out.split())  # the default is said once, as everywhere
    _, out, _ = run_cli(["predict", "--help"])
    text = " ".join(out.split())
    assert "(0: the deterministic net" in text and "(default: 1000)" in text
