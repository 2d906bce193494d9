"""``risk-plugin cv``: resumable k-fold cross-validation of one configuration, with ``cv.json`` and ``cv.md``.

The folds are ``folds.run_folds``'s (finished folds in ``out`` are kept and skipped on a rerun with
the same settings); this adds the dataset facts, the mean ± std over folds, the hardware, ROC and
reliability figures of the pooled test predictions, and the Markdown report.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from risk_plugin.config import to_dict
from risk_plugin.files import check_output_dir
from risk_plugin.learn.fold_stats import summary_of
from risk_plugin.learn.folds import Log, fold_row, load_predictions, run_folds
from risk_plugin.learn.provenance import dataset_facts, hardware_info
from risk_plugin.learn.reports import cv_markdown
from risk_plugin.learn.results_io import write_json
from risk_plugin.learn.splits import fold_indices
from risk_plugin.learn.window_data import model_for, open_windows, verify_data


def run_cv(*, data_dir: str, cameras: Sequence[str], inputs: str, model: Any, train: Any, k: int, split: str,
           seed: int, n_samples: int, stride: int, horizon_s: float, max_windows: int | None, out: str | Path,
           command: str, progress: bool = False, figures: bool = True, log: Log | None = None) -> dict[str, Any]:
    """``risk-plugin cv``: resumable folds into ``out`` + ``cv.json``/``cv.md`` (+ ROC/reliability PNGs)."""
    t0 = time.perf_counter()
    out = check_output_dir(out, what="--out")
    ds = open_windows(data_dir, cameras, inputs, seq_len=model.seq_len, stride=stride, horizon_s=horizon_s,
                      max_windows=max_windows, seed=seed)
    mcfg = model_for(model, ds, cameras, inputs)
    facts = dataset_facts(ds, data_dir, stride=stride, horizon_s=horizon_s, max_windows=max_windows)
    fold_indices(ds, k=k, split=split, seed=seed)  # a bad k or split fails before the checksums are read
    verify_data(data_dir, progress=progress)
    run = run_folds(out, mcfg, ds, train, k=k, split=split, seed=seed, n_samples=n_samples, progress=progress,
                    label=f"cv/{split}", log=log,
                    extra_meta={"dataset_dir": facts["dir"], "state_columns": facts["state_columns"],
                                "action_columns": facts["action_columns"]})
    result: dict[str, Any] = {
        "split": split, "k": k, "seed": seed, "cameras": list(cameras), "inputs": inputs, "command": command,
        "folds": [fold_row(d) for d in run.docs], "summary": summary_of(run.docs), "dataset": facts,
        "model_config": to_dict(mcfg), "train_config": to_dict(train), "mc_samples_eval": n_samples,
        "hardware": hardware_info(), "folds_run": run.ran, "folds_skipped": run.skipped,
    }
    if figures:
        from risk_plugin.learn import figures as rf

        pr = load_predictions(out, run.docs)
        curves = {f"{k}-fold {split}": (pr["labels"], pr["p"])}
        result["figures"] = {"roc": str(rf.roc_figure(curves, out / "roc.png", title="ROC (pooled test folds)").name),
                             "reliability": str(rf.reliability_figure(curves, out / "reliability.png",
                                                                      title="Reliability (pooled test folds)").name)}
    result["wall_s"] = time.perf_counter() - t0
    write_json(out / "cv.json", result)
    (out / "cv.md").write_text(cv_markdown(result))
    return result
