"""`risk-plugin experiment`: a 2-camera study writes its report, resumes per fold, refuses mixed settings."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from scipy.stats import f_oneway

from risk_plugin.learn.fold_stats import anova_of
from risk_plugin.learn.reports import experiment_markdown
from risk_plugin.learn.studies import study_groups
from tests.helpers import TINY_MODEL_TOML as TINY
from tests.helpers import run_cli


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.sim.frames import RecordConfig

    out = tmp_path_factory.mktemp("exp") / "data"
    generate(GenerateConfig(episodes=8, seed=5, record=RecordConfig(cameras=("left", "dash"), image_size=32)),
             out=out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def study(data, tmp_path_factory) -> tuple[list[str], Path, dict]:
    root = tmp_path_factory.mktemp("study")
    (root / "tiny.toml").write_text(TINY)
    out = root / "out"
    argv = ["experiment", "cameras", "--data", str(data), "--cameras", "left,dash", "--k", "2", "--stride", "8",
            "--config", str(root / "tiny.toml"), "--mc-samples", "5", "--hist-samples", "20,50",
            "--mode-search-windows", "24", "--out", str(out), "--json", "--no-progress"]
    rc, stdout, err = run_cli(argv)
    assert rc == 0, err
    return argv, out, json.loads(stdout)


def test_camera_study_report(study, data):
    _, out, summary = study
    assert summary["folds_run"] == 6 and summary["folds_skipped"] == 0
    assert set(summary["splits"]["episodes"]["groups"]) == {"left", "dash", "left+dash"}
    report = (out / "report.md").read_text()
    assert "Command: `risk-plugin experiment cameras --data" in report
    assert "os.cpu_count() = " in report and "torch threads" in report and "Wall time:" in report
    assert "8 episodes" in report
    assert re.search(r"^- ANOVA \(one-way, per-fold accuracy\): ", report, re.M)
    assert "paper: F = 8.039, p = 0.0003" in report
    assert "| left | 0.7471 ± 0.075 |" not in report  # paper numbers sit in their own columns
    assert re.search(r"^\| left \| .* \| 0\.7471 ± 0\.075 \| 0\.5035 ± 0\.140 \|$", report, re.M)
    for group in ("left", "dash", "left+dash"):
        for fold in (0, 1):
            assert f"| {group} | {fold} |" in report  # the per-fold table
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert {Path(f).name for f in figures} >= {"roc_episodes.png", "reliability_episodes.png",
                                               "histograms_from_right.png", "histograms_headon_miss.png",
                                               "uncertainty_modes.png"}
    assert all((out / f).is_file() for f in figures)
    results = json.loads((out / "results.json").read_text())
    assert [h["scenario"] for h in results["histograms"]] == ["from_right", "headon_miss"]
    for h in results["histograms"]:  # the episode shown was in the test part of the fold whose model drew it
        doc = json.loads((out / "episodes" / "left+dash" / f"fold_{h['fold']:02d}.json").read_text())
        assert h["episode_id"] in doc["test_episode_ids"] and len(h["times"]) == 5
        assert set(h["times"][0]["estimates"]) == {"20", "50"}
    assert [m["mode"] for m in results["uncertainty_modes"]] == ["certain", "uncertain", "conflicting"]


def test_resume_skips_finished_folds(study, tmp_path):
    argv, done_out, _ = study
    out = tmp_path / "copy"
    shutil.copytree(done_out, out)  # the module's study stays as it was for the other tests
    rerun = [str(out) if a == str(done_out) else a for a in argv] + ["--no-figures"]
    rc, stdout, err = run_cli(rerun)
    assert rc == 0, err
    assert json.loads(stdout)["folds_run"] == 0 and json.loads(stdout)["folds_skipped"] == 6
    done = out / "episodes" / "dash" / "fold_01.json"
    before = json.loads(done.read_text())["metrics"]
    done.unlink()
    rc, stdout, err = run_cli(rerun)
    assert rc == 0, err
    s = json.loads(stdout)
    assert s["folds_run"] == 1 and s["folds_skipped"] == 5
    after = json.loads(done.read_text())["metrics"]
    assert after["accuracy"] == before["accuracy"] and after["auroc"] == pytest.approx(before["auroc"])  # seeded
    other = [a if a != "5" else "7" for a in rerun]  # --mc-samples 7: another run, not to be mixed in
    rc, _, err = run_cli(other)
    assert rc == 2 and "other settings" in err and "n_samples" in err and len(err.strip().splitlines()) == 1


def test_study_groups_and_bad_studies(data, tmp_path):
    cams = study_groups("cameras", ("left", "dash", "right"), "images")
    assert [g.name for g in cams] == ["left", "dash", "right", "left+dash+right"]
    assert cams[-1].cameras == ("left", "dash", "right") and cams[-1].paper_key == "all"
    ins = study_groups("inputs", ("left", "dash", "right"), "images")
    assert [g.inputs for g in ins] == ["images", "images+state", "images+state+action"]
    base = ["--data", str(data), "--out", str(tmp_path / "o"), "--no-progress"]
    for argv, words in ((["experiment", "cameras", "--cameras", "left"], "at least 2"),
                        (["experiment", "cameras", "--cameras", "left,right"], "right"),
                        (["experiment", "inputs", "--inputs", "images"], "varies"),
                        (["experiment", "cameras", "--cameras", "left,dash", "--k", "9"], "9-fold")):
        rc, _, err = run_cli(argv + base)
        assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_anova_of_fold_docs_by_hand():
    docs = {g: [{"metrics": {"accuracy": v}} for v in vals]
            for g, vals in {"a": [1.0, 2.0, 3.0], "b": [4.0, 5.0, 6.0], "c": [7.0, 8.0, 9.0]}.items()}
    a = anova_of(docs, "accuracy")
    assert a["F"] == pytest.approx(27.0) and a["p"] == pytest.approx(f_oneway([1, 2, 3], [4, 5, 6], [7, 8, 9]).pvalue)
    const = anova_of({g: [{"metrics": {"accuracy": 0.5}}] * 2 for g in "ab"}, "accuracy")
    assert const["F"] is None  # undefined, not NaN in JSON


def test_markdown_without_figures_still_has_tables(study):
    _, out, _ = study
    results = json.loads((out / "results.json").read_text())
    results["histograms"], results["uncertainty_modes"] = [], []
    md = experiment_markdown(results)
    assert "## Split: episodes" in md and "### Per fold" in md and "MC-dropout histograms" not in md
