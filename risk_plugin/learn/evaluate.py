"""Metrics of a trained DPM on a window dataset: classification, calibration, time-to-accident.

Definitions (all on the window level unless said otherwise; ``p`` is the collision probability,
the MC mean when ``n_samples >= 1``, the deterministic net's output when ``n_samples = 0``):

* accuracy, MCC, AUROC, average precision, Brier score: scikit-learn, prediction ``p >= threshold``.
  AUROC/AP are NaN when the windows hold only one class.
* ECE: expected calibration error of the *positive-class* probability over 15 equal-width bins
  ``[k/15, (k+1)/15)`` (the last bin includes 1): ``sum_k n_k/N * |mean(y in k) - mean(p in k)|``.
  (Not the top-label confidence variant: for a risk score the calibration of ``p`` itself matters.)
* TTA, per collision episode (the standard "anticipation" definition): order its windows by
  ``time_to_event_s``; the episode is *detected* if its window closest to the event is positive,
  and its TTA is the largest ``time_to_event_s`` from which the prediction *stays* at or above the
  threshold until the event. ``mtta_s`` is the mean TTA over detected collision episodes;
  ``episode_recall`` is the detected fraction.
* TTA at 80 % recall: the highest threshold at which >= 80 % of collision episodes are detected,
  and the mTTA at that threshold (``tta_r80_s``, ``tta_r80_threshold``).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from risk_plugin.model.calibration import N_BINS, expected_calibration_error, reliability_diagram

__all__ = ["N_BINS", "expected_calibration_error", "reliability_diagram"]  # they live with the calibration


@dataclass
class Predictions:
    """Per-window outputs: mean probability, pass std (0 without MC), and the window's ground truth."""

    p: np.ndarray
    p_std: np.ndarray
    labels: np.ndarray
    time_to_event_s: np.ndarray
    episode_ids: list[str]


def predict(model: Any, ds: Dataset, *, n_samples: int = 0, seed: int, batch_size: int = 64,
            bf16: bool = False, num_workers: int = 0, progress: bool = False) -> Predictions:
    """Run ``mc_predict`` over a dataset (one batched MC call per batch, seeds ``seed + batch index``)."""
    from tqdm.auto import tqdm

    from risk_plugin.learn.train import check_finite, make_loader
    from risk_plugin.model.dpm import mc_predict

    ps, stds, ys, ttes, ids = [], [], [], [], []
    loader = make_loader(ds, batch_size, num_workers=num_workers)
    model.eval()
    for i, batch in enumerate(tqdm(loader, desc="predict", disable=not progress, leave=False)):
        check_finite(batch, "evaluation data")
        probs = mc_predict(model, batch, n_samples, seed=seed + i, bf16=bf16)  # [n, B]
        ps.append(probs.mean(dim=0).numpy())
        stds.append(probs.std(dim=0, unbiased=probs.shape[0] > 1).numpy() if probs.shape[0] > 1
                    else np.zeros(probs.shape[1], dtype=np.float32))
        ys.append(batch["label"].double().numpy().reshape(-1))
        ttes.append(batch["time_to_event_s"].double().numpy().reshape(-1))
        ids.extend(str(e) for e in batch["episode_id"])
    return Predictions(np.concatenate(ps).astype(np.float64), np.concatenate(stds).astype(np.float64),
                       np.concatenate(ys), np.concatenate(ttes), ids)


def _collision_episodes(labels: np.ndarray, p: np.ndarray, tte: np.ndarray,
                        episode_ids: Sequence[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(tte ascending, suffix-min of p from the event backwards) per collision episode."""
    groups: dict[str, list[int]] = {}
    for i, e in enumerate(episode_ids):
        groups.setdefault(str(e), []).append(i)
    out = []
    for idx in groups.values():
        ix = np.asarray(idx)
        if labels[ix].max() < 0.5:
            continue
        order = np.argsort(tte[ix], kind="stable")
        out.append((tte[ix][order], np.minimum.accumulate(p[ix][order])))
    return out


def _mtta(episodes: list[tuple[np.ndarray, np.ndarray]], threshold: float) -> tuple[float, float]:
    """(mean TTA over detected episodes, detected fraction) at ``threshold``."""
    ttas = []
    for t_sorted, run_min in episodes:
        if run_min[0] >= threshold:
            ttas.append(float(t_sorted[np.flatnonzero(run_min >= threshold)[-1]]))
    if not episodes:
        return math.nan, math.nan
    return (float(np.mean(ttas)) if ttas else math.nan), len(ttas) / len(episodes)


def time_to_accident(labels: np.ndarray, p: np.ndarray, time_to_event_s: np.ndarray,
                     episode_ids: Sequence[str], *, threshold: float = 0.5,
                     recall: float = 0.8) -> dict[str, float]:
    """mTTA at ``threshold`` and TTA at ``recall`` episode recall (definitions in the module docstring)."""
    y = np.asarray(labels, dtype=np.float64)
    pp = np.asarray(p, dtype=np.float64)
    tte = np.asarray(time_to_event_s, dtype=np.float64)
    eps = _collision_episodes(y, pp, tte, episode_ids)
    mtta, ep_recall = _mtta(eps, threshold)
    out = {"mtta_s": mtta, "episode_recall": ep_recall, "collision_episodes": float(len(eps)),
           "tta_r80_s": math.nan, "tta_r80_threshold": math.nan}
    if eps:
        last = np.sort([run_min[0] for _, run_min in eps])[::-1]  # detection score of each episode
        k = max(1, math.ceil(recall * len(eps) - 1e-9))
        thr = float(last[k - 1])
        out["tta_r80_s"], _ = _mtta(eps, thr)
        out["tta_r80_threshold"] = thr
    return out


def compute_metrics(labels: np.ndarray, p: np.ndarray, *, time_to_event_s: np.ndarray | None = None,
                    episode_ids: Sequence[str] | None = None, threshold: float = 0.5,
                    n_bins: int = N_BINS) -> dict[str, Any]:
    """All metrics from arrays (window level; TTA needs ``time_to_event_s`` and ``episode_ids``)."""
    from sklearn.metrics import (
        accuracy_score,
        average_precision_score,
        brier_score_loss,
        confusion_matrix,
        matthews_corrcoef,
        roc_auc_score,
    )

    y = np.asarray(labels, dtype=np.float64).reshape(-1)
    pp = np.asarray(p, dtype=np.float64).reshape(-1)
    if len(y) != len(pp) or len(y) == 0:
        raise ValueError(f"labels ({len(y)}) and probabilities ({len(pp)}) must be non-empty and the same length")
    yi = (y >= 0.5).astype(int)
    pred = (pp >= threshold).astype(int)
    both = len(np.unique(yi)) == 2
    tn, fp, fn, tp = confusion_matrix(yi, pred, labels=[0, 1]).ravel()
    out: dict[str, Any] = {
        "n": int(len(y)),
        "positives": int(yi.sum()),
        "threshold": float(threshold),
        "accuracy": float(accuracy_score(yi, pred)),
        "mcc": float(matthews_corrcoef(yi, pred)),
        "auroc": float(roc_auc_score(yi, pp)) if both else math.nan,
        "average_precision": float(average_precision_score(yi, pp)) if yi.any() else math.nan,
        "brier": float(brier_score_loss(yi, pp, pos_label=1)),
        "ece": expected_calibration_error(yi, pp, n_bins),
        "tp": int(tp), "fp": int(fp), "tn": int(tn), "fn": int(fn),
    }
    if time_to_event_s is not None and episode_ids is not None:
        out.update(time_to_accident(y, pp, np.asarray(time_to_event_s), episode_ids, threshold=threshold))
    return out


def evaluate(model: Any, ds: Dataset, *, n_samples: int = 0, seed: int, threshold: float = 0.5,
             batch_size: int = 64, bf16: bool = False, num_workers: int = 0,
             progress: bool = False) -> dict[str, Any]:
    """Metrics of ``model`` on ``ds`` plus ``reliability`` (diagram data) and ``mean_p_std`` (MC spread)."""
    pred = predict(model, ds, n_samples=n_samples, seed=seed, batch_size=batch_size, bf16=bf16,
                   num_workers=num_workers, progress=progress)
    out = compute_metrics(pred.labels, pred.p, time_to_event_s=pred.time_to_event_s,
                          episode_ids=pred.episode_ids, threshold=threshold)
    out["n_samples"] = n_samples
    out["mean_p_std"] = float(pred.p_std.mean())
    out["reliability"] = reliability_diagram(pred.labels, pred.p)
    return out


def jsonable(obj: Any) -> Any:
    """NaN/inf -> None and numpy scalars -> Python, recursively, so ``json.dumps`` emits valid JSON."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, torch.Tensor) and obj.numel() == 1:
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
