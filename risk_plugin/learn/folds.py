"""The resumable fold engine: k-fold CV of one configuration with every finished fold kept on disk.

Why resumable per fold: on 2 CPU cores a study runs for hours. Every finished fold leaves
``fold_XX.json`` (metrics, timings, episode ids, the run's *signature*), ``fold_XX.npz`` (test
predictions) and ``fold_XX/`` (its checkpoint) in the configuration's directory; the JSON is
written last and atomically, so it marks a complete fold. A rerun skips those folds and refuses
a directory whose signature (model/train config, k, split, seed, MC passes, data fingerprint)
differs, so results of different settings are never mixed.

Fold f trains with seed ``seed + f`` on its training part less an early-stopping set
(``splits.fold_validation_split``) and is tested on its test part.
"""
from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.learn.provenance import check_signature, run_signature
from risk_plugin.learn.results_io import read_json, write_json

Log = Callable[[str], None]


def log_to_stderr(msg: str) -> None:
    """The default progress log of runs (stdout may carry a ``--json`` summary)."""
    print(msg, file=sys.stderr, flush=True)


@dataclass
class FoldRun:
    """The fold documents of one configuration and how many were computed now vs read from disk."""

    docs: list[dict[str, Any]] = field(default_factory=list)
    ran: int = 0
    skipped: int = 0


def fold_name(f: int) -> str:
    """The name of fold ``f``'s files: ``fold_XX.json``, ``fold_XX.npz``, ``fold_XX/``."""
    return f"fold_{f:02d}"


def run_folds(out_dir: str | Path, model_cfg: Any, ds: Any, train_cfg: Any, *, k: int, split: str, seed: int,
              n_samples: int, progress: bool = False, label: str = "", log: Log | None = None,
              extra_meta: Mapping[str, Any] | None = None) -> FoldRun:
    """k-fold CV of one configuration, resumable: finished folds (``fold_XX.json``) are read, not rerun."""
    from torch.utils.data import Subset

    from risk_plugin.config import to_dict
    from risk_plugin.learn.evaluate import compute_metrics, jsonable, predict
    from risk_plugin.learn.splits import fold_indices, fold_validation_split
    from risk_plugin.learn.train import train
    from risk_plugin.model import checkpoint

    log = log or log_to_stderr
    out_dir = Path(out_dir)
    folds = fold_indices(ds, k=k, split=split, seed=seed)  # bad k/split fail before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    sig = run_signature(model_cfg, train_cfg, ds, k=k, split=split, seed=seed, n_samples=n_samples)
    ids = [str(e) for e in ds.episode_ids]
    run = FoldRun()
    for f, (train_idx, test_idx) in enumerate(folds):
        name = fold_name(f)
        path = out_dir / f"{name}.json"
        if path.is_file():
            doc = read_json(path)
            check_signature(path, doc.get("signature"), sig)
            run.docs.append(doc)
            run.skipped += 1
            log(f"[{label}] fold {f + 1}/{k}: done before, skipped")
            continue
        t0 = time.perf_counter()
        tr, va = fold_validation_split(ids, train_idx, train_cfg.val_fraction, split, seed + f)
        val_ds = Subset(ds, va.tolist()) if len(va) else None
        fold_cfg = train_cfg if val_ds is not None else replace(train_cfg, val_fraction=0.0)
        model, hist = train(model_cfg, Subset(ds, tr.tolist()), val_ds, fold_cfg, seed=seed + f, progress=progress)
        t1 = time.perf_counter()
        pred = predict(model, Subset(ds, test_idx.tolist()), n_samples=n_samples, seed=seed + f,
                       bf16=train_cfg.bf16, num_workers=train_cfg.num_workers)
        metrics = compute_metrics(pred.labels, pred.p, time_to_event_s=pred.time_to_event_s,
                                  episode_ids=pred.episode_ids)
        metrics["n_samples"] = n_samples
        metrics["mean_p_std"] = float(pred.p_std.mean())
        t2 = time.perf_counter()
        epoch_s = [row["seconds"] for row in hist.epochs]
        checkpoint.save(out_dir / name, model, meta=jsonable({
            "training_data_fingerprint": hist.fingerprint, "dataset_fingerprint": str(ds.fingerprint),
            "train_config": to_dict(train_cfg), "fold": f, "k": k, "split": split, "seed": seed + f,
            "metrics": {"test": metrics}, **(extra_meta or {})}))
        np.savez_compressed(out_dir / f"{name}.npz", index=np.asarray(test_idx, dtype=np.int64), p=pred.p,
                            p_std=pred.p_std, labels=pred.labels, time_to_event_s=pred.time_to_event_s,
                            episode_ids=np.asarray(pred.episode_ids, dtype=str))
        doc = {
            "fold": f, "k": k, "split": split, "label": label, "signature": sig,
            "n_train": len(tr), "n_val": len(va), "n_test": len(test_idx),
            "train_episodes": len({ids[i] for i in tr}), "test_episodes": len({ids[i] for i in test_idx}),
            "train_episode_ids": sorted({ids[i] for i in train_idx}),
            "test_episode_ids": sorted({ids[i] for i in test_idx}),
            "best_epoch": hist.best_epoch, "epochs_run": len(hist.epochs), "stopped_early": hist.stopped_early,
            "train_seconds": t1 - t0, "eval_seconds": t2 - t1,
            "seconds_per_epoch": float(np.mean(epoch_s)) if epoch_s else None,
            "train_windows_per_second": (len(tr) / float(np.mean(epoch_s))) if epoch_s else None,
            "history": hist.epochs, "metrics": metrics, "checkpoint": name, "predictions": f"{name}.npz",
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        write_json(path, doc)  # last: its presence marks the fold complete
        run.docs.append(json.loads(path.read_text()))
        run.ran += 1
        log(f"[{label}] fold {f + 1}/{k}: accuracy {metrics['accuracy']:.4f} MCC {metrics['mcc']:.4f} "
            f"({t1 - t0:.0f} s training, {len(hist.epochs)} epochs, {t2 - t1:.0f} s evaluation)")
    return run


def load_predictions(out_dir: str | Path, docs: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """The test predictions of all folds of one configuration, concatenated (plus a ``fold`` column)."""
    parts: dict[str, list[np.ndarray]] = {}
    for doc in docs:
        with np.load(Path(out_dir) / doc["predictions"], allow_pickle=False) as z:
            for key in z.files:
                parts.setdefault(key, []).append(z[key])
            parts.setdefault("fold", []).append(np.full(len(z["p"]), doc["fold"]))
    return {key: np.concatenate(v) for key, v in parts.items()}


def fold_row(doc: Mapping[str, Any]) -> dict[str, Any]:
    """What ``results.json``/``cv.json`` keep of a fold document: counts, epochs, timings and metrics."""
    keep = ("fold", "n_train", "n_val", "n_test", "test_episodes", "best_epoch", "epochs_run", "train_seconds",
            "eval_seconds", "seconds_per_epoch", "train_windows_per_second")
    return {**{k: doc.get(k) for k in keep}, "metrics": doc["metrics"]}
