"""`risk-plugin train / cv / predict` on a tiny generated dataset: files, JSON, grouped folds, one-line errors."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.data.dataset import read_manifest
from tests.helpers import TINY_MODEL_TOML as TINY
from tests.helpers import one_line_error, run_cli

PREDICT_KEYS = {"p_mean", "p_std", "p_q05", "p_q95", "mode", "mu", "sigma", "n_samples", "time_s", "label"}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.sim.frames import RecordConfig

    out = tmp_path_factory.mktemp("cli_model") / "data"
    generate(GenerateConfig(episodes=8, seed=3, record=RecordConfig(cameras=("left",), image_size=32)), out=out,
             workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def trained(data, tiny, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("model") / "m"
    rc, stdout, err = run_cli(["train", "--data", str(data), "--out", str(out), "--cameras", "left", "--stride", "8",
                           "--config", str(tiny), "--val-fraction", "0.25", "--mc-samples", "10", "--json",
                           "--no-progress"])
    assert rc == 0, err
    return out, json.loads(stdout)


def test_train_writes_checkpoint_and_model_card(trained, data):
    out, summary = trained
    for name in ("model.safetensors", "model.json", "MODEL_CARD.md"):
        assert (out / name).is_file()
    meta = json.loads((out / "model.json").read_text())
    assert meta["cameras"] == ["left"] and meta["image_size"] == 32 and meta["project_version"]
    assert meta["model_config"]["filters"] == 4 and meta["train_config"]["epochs"] == 1
    assert meta["training_data_fingerprint"] and meta["dataset_fingerprint"]
    assert meta["dataset_dir"] == str(data)  # as given, like the command
    assert meta["command"].startswith("risk-plugin train --data")
    assert "risk-plugin generate" in meta["data_command"] and "--episodes 8" in meta["data_command"]
    # the paper's scenarios are two passenger cars: what the plugin equips by default with this model
    assert meta["trained_vclasses"] == meta["dataset"]["vclasses"] == ["passenger"]
    assert "Road users: its windows are those of passenger" in (out / "MODEL_CARD.md").read_text()
    val = meta["metrics"]["validation"]
    # the validation split is by episode and holds both classes (stratified)
    assert summary["val_episodes"] == 2 and summary["train_episodes"] == 6
    assert 0 < val["positives"] < val["n"] == summary["val_windows"]
    assert summary["train_windows"] + summary["val_windows"] == summary["windows"]
    assert set(summary["metrics"]) >= {"accuracy", "mcc", "auroc", "ece", "mtta_s"}
    card = (out / "MODEL_CARD.md").read_text()
    assert "risk-plugin generate" in card and "risk-plugin train" in card and "## Limits" in card


def test_predict_prints_summary_and_writes_histogram(trained, data, tmp_path):
    model, _ = trained
    row = next(r for r in read_manifest(data) if r["scenario"] == "from_right")
    t = round(row["event_time_s"] - 1.0, 2)
    rc, stdout, err = run_cli(["predict", "--episode", str(data / row["file"]), "--time", str(t), "--samples", "200",
                           "--model", str(model), "--json", "--out", str(tmp_path / "pred")])
    assert rc == 0, err
    s = json.loads(stdout)
    assert PREDICT_KEYS <= set(s)
    assert s["n_samples"] == 200 and s["time_s"] == pytest.approx(t, abs=0.026)
    assert s["label"] == int(row["collided"]) and s["time_to_event_s"] == pytest.approx(1.0, abs=0.026)
    assert s["p_q05"] <= s["p_mean"] <= s["p_q95"] and s["mode"] in ("certain", "uncertain", "conflicting")
    png = Path(s["histogram"])
    assert png.parent == tmp_path / "pred" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_predict_refuses_bad_time_and_incompatible_models(trained, data, tmp_path):
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import DPM, ModelConfig

    model, _ = trained
    row = read_manifest(data)[0]
    ep = str(data / row["file"])
    base = ["predict", "--episode", ep, "--samples", "10", "--model", str(model)]
    assert "a window needs 5" in one_line_error(*run_cli(base + ["--time", "0.1"])[::2])
    assert "outside episode" in one_line_error(*run_cli(base + ["--time", "1e6"])[::2])
    meta = json.loads((model / "model.json").read_text())
    for name, change, words in (("right", {"cameras": ("right",)}, "cameras"), ("big", {"image_size": 64}, "64x64")):
        cfg = ModelConfig(**{**meta["model_config"], "cameras": tuple(meta["model_config"]["cameras"]), **change})
        checkpoint.save(tmp_path / name, DPM(cfg))
        msg = one_line_error(*run_cli(["predict", "--episode", ep, "--time", "5", "--model", str(tmp_path / name)])[::2])
        assert words in msg
    bad = tmp_path / "corrupt"
    shutil.copytree(model, bad)
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    assert "corrupt" in one_line_error(*run_cli(["predict", "--episode", ep, "--time", "5", "--model", str(bad)])[::2])
    missing = one_line_error(*run_cli(["predict", "--episode", str(tmp_path / "nope.h5"), "--time", "5",
                                   "--model", str(model)])[::2])
    assert "not found" in missing


def test_cv_two_grouped_folds_and_resume(data, tiny, tmp_path):
    out = tmp_path / "cv"
    argv = ["cv", "--data", str(data), "--cameras", "left", "--k", "2", "--stride", "8", "--config", str(tiny),
            "--mc-samples", "5", "--out", str(out), "--json", "--no-progress"]
    rc, stdout, err = run_cli(argv)
    assert rc == 0, err
    s = json.loads(stdout)
    assert len(s["folds"]) == 2 and s["folds_run"] == 2 and s["summary"]["accuracy"]["folds"] == 2
    assert (out / "cv.md").is_file() and json.loads((out / "cv.json").read_text())["k"] == 2
    md = (out / "cv.md").read_text()
    assert "| model | 0 |" in md and "| model | 1 |" in md and "±" in md
    all_eps = {r["episode_id"] for r in read_manifest(data)}
    tested = set()
    for f in range(2):
        doc = json.loads((out / f"fold_{f:02d}.json").read_text())
        train_eps, test_eps = set(doc["train_episode_ids"]), set(doc["test_episode_ids"])
        assert not train_eps & test_eps and train_eps | test_eps == all_eps  # grouped: no shared episode
        tested |= test_eps
        with np.load(out / doc["predictions"]) as z:
            assert set(z["episode_ids"].tolist()) == test_eps and len(z["p"]) == doc["n_test"]
    assert tested == all_eps
    rc, stdout, _ = run_cli(argv)  # resume: nothing left to train
    assert rc == 0 and json.loads(stdout)["folds_skipped"] == 2 and json.loads(stdout)["folds_run"] == 0


def test_bad_input_is_one_line_exit_2(data, tiny, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(data / "dataset.json", empty / "dataset.json")  # a dataset with no finished episode
    bad_cfg = tmp_path / "bad.toml"
    bad_cfg.write_text("[model]\nfilterz = 3\n")
    common = ["--stride", "8", "--config", str(tiny), "--no-progress"]
    cases = [
        (["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")], "not found"),
        (["train", "--data", str(empty), "--out", str(tmp_path / "o"), "--cameras", "left"], "no finished episodes"),
        (["train", "--data", str(data), "--out", str(tmp_path / "o"), "--cameras", "front"], "front"),
        (["train", "--data", str(data), "--out", str(tmp_path / "o"), "--cameras", "right"], "right"),
        (["train", "--data", str(data), "--out", str(tmp_path / "o"), "--inputs", "state"], "inputs"),
        (["cv", "--data", str(data), "--out", str(tmp_path / "o"), "--cameras", "left", "--k", "20"], "20-fold"),
        (["cv", "--data", str(data), "--out", str(tmp_path / "o"), "--k", "1"], "--k"),
    ]
    for argv, words in cases:
        assert words in one_line_error(*run_cli(argv + common)[::2]), argv
    msg = one_line_error(*run_cli(["train", "--data", str(data), "--out", str(tmp_path / "o"), "--cameras", "left",
                               "--config", str(bad_cfg)])[::2])
    assert "filterz" in msg
    assert not (tmp_path / "o").exists()  # nothing trained or written


def test_cli_import_stays_light():
    code = "import sys, risk_plugin.cli.main; sys.exit(int(any(m in sys.modules for m in ('torch', 'matplotlib'))))"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_train_online_labels_from_init_weights(trained, data, tiny, tmp_path):
    """--labels online --init: starts from the given weights (0 epochs would keep them), records the
    parent, and reports the held-out episodes under both label rules."""
    parent, _ = trained
    out = tmp_path / "child"
    rc, stdout, err = run_cli(["train", "--data", str(data), "--out", str(out), "--cameras", "left", "--stride", "8",
                           "--config", str(tiny), "--val-fraction", "0.25", "--mc-samples", "4", "--json",
                           "--labels", "online", "--init", str(parent), "--lr", "1e-9"])
    assert rc == 0, err
    summary = json.loads(stdout)  # progress bars and per-epoch lines go to stderr, never into the JSON
    assert "train_loss" in err
    meta = json.loads((out / "model.json").read_text())
    assert summary["label_rule"] == "online" and meta["dataset"]["label_rule"] == "online"
    assert meta["init_from"]["dir"] == str(parent.resolve())
    assert meta["init_from"]["command"] == json.loads((parent / "model.json").read_text())["command"]
    # the same normalisation and (with lr 1e-9) practically the same weights as the parent
    from safetensors.numpy import load_file

    a, b = load_file(str(parent / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert set(a) == set(b) and all(np.allclose(a[k], b[k], atol=1e-6) for k in a)
    paper = meta["metrics"]["validation_paper_windows"]
    assert paper["n"] < meta["metrics"]["validation"]["n"]  # the online rule has more windows per episode
    card = (out / "MODEL_CARD.md").read_text()
    assert "online" in card and "Started from the weights" in card
    # a model of another config cannot be the start
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("filters = 4", "filters = 6"))
    msg = one_line_error(*run_cli(["train", "--data", str(data), "--out", str(tmp_path / "o"), "--cameras", "left",
                               "--config", str(bad), "--init", str(parent), "--no-progress"])[::2])
    assert "--init" in msg and "filters" in msg and not (tmp_path / "o").exists()


def test_a_model_trained_on_radar_road_and_conflict_data_is_served_with_them(tiny, tmp_path):
    """`generate --radar --road --conflict` → `train --state-columns` naming radar, road and conflict
    columns → the model.json names the three and its data command asks for them, and the plugin
    serves the model on a scenario. A model trained on fewer of the columns starts a wider one
    (`--init`): its columns keep their weights, the new ones start at zero."""
    from risk_plugin.data.dataset import read_dataset_json
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.frames import state_columns
    from risk_plugin.sim.radar import RadarConfig

    data, out = tmp_path / "data", tmp_path / "m"
    rc, _, err = run_cli(["generate", "--out", str(data), "--episodes", "4", "--seed", "2", "--cameras", "left",
                          "--image-size", "32", "--radar", "--road", "--conflict", "--workers", "1", "--no-progress"])
    assert rc == 0, err
    cols = list(state_columns(("left",), radar=True, road=True, conflict=True))
    assert read_dataset_json(data)["state_columns"] == cols
    rc, _, err = run_cli(["train", "--data", str(data), "--out", str(out), "--cameras", "left", "--stride", "8",
                          "--config", str(tiny), "--val-fraction", "0.25", "--mc-samples", "4",
                          "--state-columns", "speed_mps,radar_range_m,cpa_time_s,link_major,junction_dist_m,"
                          "conflict_gap_s,conflict_ego_yields", "--no-progress"])
    assert rc == 0, err
    meta = json.loads((out / "model.json").read_text())
    assert meta["radar"] == json.loads(json.dumps(RadarConfig().__dict__))
    assert meta["road"] is True and meta["conflict"] is True
    assert {"--radar", "--road", "--conflict"} <= set(meta["data_command"].split())
    used = ("speed_mps", "radar_range_m", "cpa_time_s", "link_major", "junction_dist_m", "conflict_gap_s",
            "conflict_ego_yields")
    assert meta["model_config"]["state_used"] == [cols.index(c) for c in used]
    # the scenario's ego drives the priority road toward the junction: the road's columns say so
    from risk_plugin.data.episode_io import read_episode

    ep = read_episode(next((data / "episodes").glob("from_right-*.h5")))
    entered = int(np.argmax(ep.state[:, cols.index("in_junction")] == 1.0))
    assert entered > 0 and ep.state[0, cols.index("link_major")] == 1.0
    assert (np.diff(ep.state[:entered, cols.index("junction_dist_m")]) <= 1e-6).all()  # it only comes closer
    log = tmp_path / "risk.parquet"
    result = run(RunConfig(scenario="from_right", model=str(out), log=str(log), plugin=PluginConfig(samples=2)))
    rows = [r for r in read_log(log).to_pylist() if r["method"] == "dpm"]
    assert result.evaluations > 0 and rows and all(0.0 <= r["p_mean"] <= 1.0 for r in rows)
    # widening: a parent that reads two columns starts a child that reads those and two conflict columns
    parent, child = tmp_path / "narrow", tmp_path / "wide"
    common = ["--data", str(data), "--cameras", "left", "--stride", "8", "--config", str(tiny), "--val-fraction",
              "0.25", "--mc-samples", "4", "--no-progress"]
    assert run_cli(["train", *common, "--out", str(parent), "--state-columns", "speed_mps,radar_range_m"])[0] == 0
    rc, _, err = run_cli(["train", *common, "--out", str(child), "--init", str(parent), "--lr", "1e-9",
                          "--state-columns", "speed_mps,conflict_gap_s,radar_range_m,conflict_ego_yields"])
    assert rc == 0, err
    from safetensors.numpy import load_file

    a, b = load_file(str(parent / "model.safetensors")), load_file(str(child / "model.safetensors"))
    wa, wb = a["state_branch.ih.weight"], b["state_branch.ih.weight"]  # [4 hidden, state used + action]
    actions = wa.shape[1] - 2
    assert wb.shape[1] == 4 + actions
    assert np.allclose(wb[:, [0, 2]], wa[:, :2], atol=1e-6) and np.abs(wb[:, [1, 3]]).max() < 1e-6
    assert np.allclose(wb[:, 4:], wa[:, 2:], atol=1e-6)  # the action columns follow the state's
    i = [cols.index(c) for c in ("conflict_gap_s", "conflict_ego_yields")]
    assert np.isfinite(b["state_mean"]).all() and np.isfinite(b["state_std"]).all()
    assert not np.allclose(b["state_std"][i], 1.0)  # computed from the data, not left at the default
    old = [k for k in range(len(cols)) if k not in i]
    assert np.allclose(b["state_mean"][old], a["state_mean"][old]) and np.allclose(b["state_std"][old], a["state_std"][old])
    wide_meta = json.loads((child / "model.json").read_text())
    assert wide_meta["init_from"]["new_state_columns"] == ["conflict_gap_s", "conflict_ego_yields"]
