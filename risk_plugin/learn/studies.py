"""The paper's camera and input studies: their configurations and the run that compares them.

``risk-plugin experiment cameras`` compares one model per camera (left, dash, right) with one on
all of them; ``experiment inputs`` compares images / images+state / images+state+action on all
cameras (the paper's camera study feeds images only, so that is the default there).
Each configuration gets k-fold CV (``folds.run_folds``, resumable) under the grouped split (by
episode, the default) and/or the paper's leaky random-window split, a one-way ANOVA across
configurations of the per-fold accuracy and MCC, and ``report.md`` with the tables beside the
paper's numbers and figures (ROC, reliability, per-fold values, MC-dropout histograms of 200 and
1000 passes with fitted Gaussians at several times of a ``from_right`` and a ``headon_miss``
episode, one example per uncertainty mode). Fold results live under ``OUT/<split>/<configuration>/``.

Histograms and mode examples use a fold model on episodes/windows of *its own test part* (the
grouped split when it was run), so the figures show held-out data.
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.config import to_dict
from risk_plugin.errors import UserError
from risk_plugin.files import check_output_dir
from risk_plugin.learn.fold_stats import anova_of, summary_of
from risk_plugin.learn.folds import FoldRun, Log, fold_row, load_predictions, log_to_stderr, run_folds
from risk_plugin.learn.mc_examples import HIST_SAMPLES, HIST_TTE_S, episode_series, find_mode_examples
from risk_plugin.learn.provenance import dataset_facts, hardware_info
from risk_plugin.learn.reports import experiment_markdown
from risk_plugin.learn.results_io import read_json, write_json
from risk_plugin.learn.splits import fold_indices
from risk_plugin.learn.window_data import model_for, open_windows, verify_data

STUDIES = ("cameras", "inputs")
HIST_SCENARIOS = ("from_right", "headon_miss")


@dataclass(frozen=True)
class Group:
    """One configuration of a study: its name (also its directory), cameras and inputs."""

    name: str
    cameras: tuple[str, ...]
    inputs: str
    paper_key: str


def study_groups(study: str, cameras: Sequence[str], inputs: str) -> list[Group]:
    """cameras: each camera alone + all together (when more than one); inputs: the three input sets."""
    from risk_plugin.model.dpm import INPUTS

    cameras = tuple(cameras)
    if study == "cameras":
        groups = [Group(c, (c,), inputs, c) for c in cameras]
        if len(cameras) > 1:
            groups.append(Group("+".join(cameras), cameras, inputs, "all" if len(cameras) == 3 else ""))
        return groups
    if study == "inputs":
        return [Group(i, cameras, i, i) for i in INPUTS]
    raise UserError(f"unknown study {study!r}; use one of {', '.join(STUDIES)}")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything ``run_experiment`` needs; ``model``/``train`` are the base ModelConfig/TrainConfig."""

    study: str
    data_dir: str
    cameras: tuple[str, ...]
    inputs: str
    model: Any
    train: Any
    splits: tuple[str, ...] = ("episodes",)
    k: int = 10
    seed: int = 0
    n_samples: int = 100
    stride: int = 1
    horizon_s: float = 5.0
    max_windows: int | None = None
    hist_samples: tuple[int, ...] = HIST_SAMPLES
    hist_tte_s: tuple[float, ...] = HIST_TTE_S
    mode_search_windows: int = 1000
    figures: bool = True


def _hist_group(study: str, groups: Sequence[Group]) -> Group:
    """The configuration whose fold models draw the histograms: the one with all cameras / all inputs."""
    if study == "cameras":
        return max(groups, key=lambda g: len(g.cameras))
    return next(g for g in groups if g.inputs == "images+state+action")


def _pooled_curves(out: Path, split: str, groups: Sequence[Group], runs: Mapping[str, FoldRun]) -> dict[str, Any]:
    return {g.name: load_predictions(out / split / g.name, runs[g.name].docs) for g in groups}


def _per_scenario_accuracy(pooled: Mapping[str, Mapping[str, np.ndarray]],
                           scenario_of: Mapping[str, str]) -> dict[str, dict[str, float]]:
    """Accuracy of each configuration's pooled test windows, per scenario of their episode."""
    out: dict[str, dict[str, float]] = {}
    for g, pr in pooled.items():
        scen = np.array([scenario_of.get(str(e), "?") for e in pr["episode_ids"]])
        correct = (pr["p"] >= 0.5) == (pr["labels"] >= 0.5)
        out[g] = {s: float(correct[scen == s].mean()) for s in sorted(set(scen.tolist()))}
    return out


def run_experiment(cfg: ExperimentConfig, out: str | Path, *, command: str, progress: bool = False,
                   log: Log | None = None) -> dict[str, Any]:
    """Run (or resume) a study into ``out``; writes ``results.json`` and ``report.md``; returns a summary."""
    from risk_plugin.data.dataset import read_manifest
    from risk_plugin.data.episode_io import EpisodeFileError, read_episode
    from risk_plugin.model import checkpoint

    log = log or log_to_stderr
    t_start = time.perf_counter()
    started = datetime.now(UTC).isoformat(timespec="seconds")
    out = check_output_dir(out, what="--out")
    groups = study_groups(cfg.study, cfg.cameras, cfg.inputs)
    # everything that can fail on bad input fails here, before hours of training
    datasets = {g.name: open_windows(cfg.data_dir, g.cameras, g.inputs, seq_len=cfg.model.seq_len,
                                     stride=cfg.stride, horizon_s=cfg.horizon_s, max_windows=cfg.max_windows,
                                     seed=cfg.seed) for g in groups}
    models = {g.name: model_for(cfg.model, datasets[g.name], g.cameras, g.inputs) for g in groups}
    first = datasets[groups[0].name]
    for split in cfg.splits:
        fold_indices(first, k=cfg.k, split=split, seed=cfg.seed)
    facts = dataset_facts(first, cfg.data_dir, stride=cfg.stride, horizon_s=cfg.horizon_s,
                          max_windows=cfg.max_windows)
    facts.pop("fingerprint")  # differs per configuration (cameras/inputs are part of it)
    marker = out / "study.json"
    if marker.is_file() and read_json(marker).get("study") != cfg.study:
        raise UserError(f"{out} holds the {read_json(marker).get('study')} study; use another --out")
    verify_data(cfg.data_dir, progress=progress)  # once for all configurations: they share the files
    out.mkdir(parents=True, exist_ok=True)
    write_json(marker, {"study": cfg.study, "groups": [g.name for g in groups]})

    runs: dict[str, dict[str, FoldRun]] = {}
    for split in cfg.splits:
        runs[split] = {}
        for g in groups:
            ds = datasets[g.name]
            runs[split][g.name] = run_folds(
                out / split / g.name, models[g.name], ds, cfg.train, k=cfg.k, split=split, seed=cfg.seed,
                n_samples=cfg.n_samples, progress=progress, label=f"{cfg.study}/{split}/{g.name}", log=log,
                extra_meta={"dataset_dir": facts["dir"], "state_columns": facts["state_columns"],
                            "action_columns": facts["action_columns"], "study": cfg.study, "group": g.name})
    rows = read_manifest(cfg.data_dir)
    scenario_of = {r["episode_id"]: str(r["scenario"] or r["source"]) for r in rows}
    file_of = {r["episode_id"]: Path(cfg.data_dir) / r["file"] for r in rows}

    results: dict[str, Any] = {"splits": {}}
    fig_dir = out / "figures"
    for split in cfg.splits:
        per_group = {g: r.docs for g, r in runs[split].items()}
        pooled = _pooled_curves(out, split, groups, runs[split])
        entry: dict[str, Any] = {
            "groups": {g.name: {"cameras": list(g.cameras), "inputs": g.inputs, "summary": summary_of(per_group[g.name]),
                                "folds": [fold_row(d) for d in per_group[g.name]]} for g in groups},
            "anova": {m: anova_of(per_group, m) for m in ("accuracy", "mcc")},
            "per_scenario_accuracy": _per_scenario_accuracy(pooled, scenario_of),
            "figures": {},
        }
        if cfg.figures:
            from risk_plugin.learn import figures as rf

            curves = {g: (pr["labels"], pr["p"]) for g, pr in pooled.items()}
            entry["figures"] = {
                "roc": str(rf.roc_figure(curves, fig_dir / f"roc_{split}.png",
                                         title=f"ROC, {cfg.study} study, split {split} (pooled test folds)")
                           .relative_to(out)),
                "reliability": str(rf.reliability_figure(curves, fig_dir / f"reliability_{split}.png",
                                                         title=f"Reliability, split {split}").relative_to(out)),
                "per_fold": str(rf.per_fold_figure(
                    {g: {m: [d["metrics"].get(m) for d in docs] for m in ("accuracy", "mcc", "auroc", "ece")}
                     for g, docs in per_group.items()}, fig_dir / f"per_fold_{split}.png",
                    title=f"per-fold test metrics, split {split}").relative_to(out)),
            }
        results["splits"][split] = entry

    # MC histograms and uncertainty modes: held-out data of the all-camera (full-input) configuration
    hg = _hist_group(cfg.study, groups)
    hsplit = "episodes" if "episodes" in cfg.splits else cfg.splits[0]
    hdocs = runs[hsplit][hg.name].docs
    hdir = out / hsplit / hg.name
    histograms: list[dict[str, Any]] = []
    modes: list[dict[str, Any]] = []
    if cfg.figures:
        from risk_plugin.learn import figures as rf

        for scenario in HIST_SCENARIOS:
            pick = next(((d, e) for d in hdocs for e in d["test_episode_ids"] if scenario_of.get(e) == scenario), None)
            if pick is None:
                histograms.append({"scenario": scenario, "missing": f"no {scenario} episode in the data"})
                continue
            doc, eid = pick
            model, meta = checkpoint.load(hdir / doc["checkpoint"])
            try:
                record = read_episode(file_of[eid])
            except EpisodeFileError as exc:
                raise UserError(str(exc)) from None
            cols = episode_series(model, meta, record, tte_s=cfg.hist_tte_s, counts=cfg.hist_samples,
                                  seed=cfg.seed + 1000, bf16=cfg.train.bf16)
            path = rf.histogram_grid(cols, fig_dir / f"histograms_{scenario}.png",
                                     title=f"{scenario} episode {eid} ({'collision' if record.collided else 'no collision'}), "
                                           f"model {hg.name} fold {doc['fold']} (held out), MC passes "
                                           f"{' and '.join(map(str, cfg.hist_samples))}")
            histograms.append({"scenario": scenario, "episode_id": eid, "collided": bool(record.collided),
                               "fold": doc["fold"], "figure": str(path.relative_to(out)),
                               "times": [{k: c[k] for k in ("time_s", "time_to_event_s", "estimates")} for c in cols]})
        doc0 = hdocs[0]
        with np.load(hdir / doc0["predictions"], allow_pickle=False) as z:
            test_idx = z["index"]
        model, meta = checkpoint.load(hdir / doc0["checkpoint"])
        modes = find_mode_examples(model, datasets[hg.name], test_idx, n_search=min(cfg.hist_samples),
                                   counts=cfg.hist_samples, max_windows=cfg.mode_search_windows,
                                   seed=cfg.seed + 2000, bf16=cfg.train.bf16)
        path = rf.histogram_grid(modes, fig_dir / "uncertainty_modes.png",
                                 title=f"the three kinds of output, model {hg.name} fold {doc0['fold']} "
                                       f"(held-out windows, split {hsplit})")
        modes = [{k: v for k, v in m.items() if k not in ("image", "probs", "notes", "title")} | {"fold": doc0["fold"]}
                 for m in modes]
        results["uncertainty_modes_figure"] = str(path.relative_to(out))
    results["histograms"] = histograms
    results["uncertainty_modes"] = modes

    ran = sum(r.ran for s in runs.values() for r in s.values())
    skipped = sum(r.skipped for s in runs.values() for r in s.values())
    wall = time.perf_counter() - t_start
    log_path = out / "invocations.json"
    invocations = read_json(log_path) if log_path.is_file() else []
    invocations.append({"started": started, "command": command, "wall_s": round(wall, 1), "folds_run": ran,
                        "folds_skipped": skipped})
    write_json(log_path, invocations)
    compute_s = sum(d["train_seconds"] + d["eval_seconds"] for s in runs.values() for r in s.values() for d in r.docs)
    results.update({
        "study": cfg.study, "command": command, "dataset": facts, "hardware": hardware_info(),
        "settings": {"k": cfg.k, "splits": list(cfg.splits), "seed": cfg.seed, "mc_samples_eval": cfg.n_samples,
                     "stride": cfg.stride, "horizon_s": cfg.horizon_s, "max_windows": cfg.max_windows,
                     "hist_samples": list(cfg.hist_samples), "hist_tte_s": list(cfg.hist_tte_s),
                     "model_config": to_dict(cfg.model), "train_config": to_dict(cfg.train),
                     "groups": [{"name": g.name, "cameras": list(g.cameras), "inputs": g.inputs, "paper_key": g.paper_key}
                                for g in groups]},
        "wall_s": wall, "wall_s_all_invocations": sum(i["wall_s"] for i in invocations[:-1]) + wall,
        "invocations": len(invocations), "fold_compute_s": compute_s, "folds_run": ran, "folds_skipped": skipped,
        "histogram_model": {"group": hg.name, "split": hsplit},
    })
    write_json(out / "results.json", results)
    (out / "report.md").write_text(experiment_markdown(results))
    return results
