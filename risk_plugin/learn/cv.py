"""k-fold cross-validation of the DPM and one-way ANOVA across configurations.

Two splits:

* ``"episodes"`` (default): ``StratifiedGroupKFold`` by episode, so the overlapping windows of one
  episode never sit on both sides of a fold; stratified so every fold sees both classes.
* ``"random-windows"``: ``KFold`` over shuffled windows — the paper's split, which leaks
  near-identical neighbouring windows from training into test. Kept so both numbers can be shown
  side by side.

The early-stopping validation set is carved out of each fold's training part with the same
policy (episodes or random windows). Fold summaries report mean and *population* std (ddof=0),
which is what the paper's tables use (its per-fold accuracies give 0.0790 with ddof=0).
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from torch.utils.data import Dataset, Subset

from risk_plugin.errors import UserError
from risk_plugin.learn.train import TrainConfig, scan_dataset, split_by_episode, train
from risk_plugin.model.dpm import ModelConfig

SPLITS = ("episodes", "random-windows")
SUMMARY_KEYS = ("accuracy", "mcc", "auroc", "average_precision", "brier", "ece", "mtta_s", "tta_r80_s")


def _ids_and_labels(dataset: Dataset) -> tuple[list[str], np.ndarray]:
    ids = getattr(dataset, "episode_ids", None)
    labels = getattr(dataset, "labels", None)
    if ids is None or labels is None:  # any dataset works; a WindowDataset saves the pass
        scan = scan_dataset(dataset, where="cross-validation data")
        return scan.episode_ids, scan.labels
    ids, labels = [str(e) for e in ids], np.asarray(labels, dtype=np.float64).reshape(-1)
    if len(ids) != len(labels) or len(ids) != len(dataset):  # type: ignore[arg-type]
        raise UserError(f"dataset has {len(dataset)} windows but {len(ids)} episode ids and "  # type: ignore[arg-type]
                        f"{len(labels)} labels")
    return ids, labels


def fold_indices(dataset: Dataset, *, k: int = 10, split: str = "episodes",
                 seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` (train, test) window-index pairs under ``split`` (see the module docstring)."""
    from sklearn.model_selection import KFold, StratifiedGroupKFold

    if split not in SPLITS:
        raise UserError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if k < 2:
        raise UserError(f"k must be >= 2, got {k}")
    ids, labels = _ids_and_labels(dataset)
    idx = np.arange(len(ids))
    if split == "random-windows":
        if len(ids) < k:
            raise UserError(f"{k}-fold CV needs at least {k} windows, got {len(ids)}")
        return [(tr, te) for tr, te in KFold(n_splits=k, shuffle=True, random_state=seed).split(idx)]
    n_eps = len(set(ids))
    if n_eps < k:
        raise UserError(f"{k}-fold CV by episode needs at least {k} episodes, got {n_eps}")
    y = (labels >= 0.5).astype(int)
    splitter = StratifiedGroupKFold(n_splits=k, shuffle=True, random_state=seed)
    return [(tr, te) for tr, te in splitter.split(idx, y, groups=ids)]


@dataclass
class CVResult:
    """Per-fold metrics and their mean/std; ``to_dict`` is what ``risk-plugin cv --json`` prints."""

    split: str
    k: int
    seed: int
    folds: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, dict[str, float]] = field(default_factory=dict)

    def values(self, metric: str) -> list[float]:
        """Per-fold values of one metric (input to ``anova``)."""
        return [float(f["metrics"][metric]) for f in self.folds]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def summarize_folds(fold_metrics: Sequence[Mapping[str, Any]],
                    keys: Sequence[str] = SUMMARY_KEYS) -> dict[str, dict[str, float]]:
    """Mean and population std (ddof=0, as the paper) of each metric over folds, NaN folds skipped."""
    out = {}
    for key in keys:
        vals = np.array([float(m[key]) for m in fold_metrics if key in m], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[key] = {"mean": float(vals.mean()) if len(vals) else float("nan"),
                    "std": float(vals.std()) if len(vals) else float("nan"), "folds": int(len(vals))}
    return out


def val_split(ids: list[str], train_idx: np.ndarray, fraction: float, split: str,
               seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(fit, validation) of a fold's training windows ``train_idx``, for early stopping: ``fraction``
    of its episodes (grouped split) or of its windows (random-window split)."""
    if fraction <= 0:
        return train_idx, train_idx[:0]
    if split == "episodes":
        tr, va = split_by_episode([ids[i] for i in train_idx], fraction, seed=seed)
    else:
        perm = np.random.default_rng(seed).permutation(len(train_idx))
        n_val = max(1, round(fraction * len(train_idx)))
        va, tr = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    return train_idx[tr], train_idx[va]


def cross_validate(model_config: ModelConfig, dataset: Dataset, train_cfg: TrainConfig | None = None, *,
                   k: int = 10, split: str = "episodes", seed: int, n_samples: int = 0,
                   threshold: float = 0.5, progress: bool = True,
                   on_fold: Callable[[dict[str, Any]], None] | None = None) -> CVResult:
    """Train and test one model per fold (fold f trains with seed ``seed + f``)."""
    from risk_plugin.learn.evaluate import evaluate

    train_cfg = train_cfg or TrainConfig()
    folds = fold_indices(dataset, k=k, split=split, seed=seed)
    ids, _ = _ids_and_labels(dataset)
    result = CVResult(split=split, k=k, seed=seed)
    for f, (train_idx, test_idx) in enumerate(folds):
        tr, va = val_split(ids, train_idx, train_cfg.val_fraction, split, seed + f)
        val_ds = Subset(dataset, va.tolist()) if len(va) else None
        fold_cfg = train_cfg if val_ds is not None else replace(train_cfg, val_fraction=0.0)
        model, hist = train(model_config, Subset(dataset, tr.tolist()), val_ds, fold_cfg, seed=seed + f,
                            progress=progress)
        metrics = evaluate(model, Subset(dataset, test_idx.tolist()), n_samples=n_samples, seed=seed + f,
                           threshold=threshold, bf16=train_cfg.bf16, num_workers=train_cfg.num_workers)
        fold = {"fold": f, "n_train": len(tr), "n_val": len(va), "n_test": len(test_idx),
                "test_episodes": len({ids[i] for i in test_idx}), "best_epoch": hist.best_epoch,
                "metrics": {key: v for key, v in metrics.items() if key != "reliability"}}
        result.folds.append(fold)
        if on_fold is not None:
            on_fold(fold)
    result.summary = summarize_folds([fold["metrics"] for fold in result.folds])
    return result


def anova(groups: Mapping[str, Sequence[float]]) -> dict[str, Any]:
    """One-way ANOVA (``scipy.stats.f_oneway``) of per-fold values across configurations.

    ``groups`` maps a configuration name to its per-fold values (e.g. ``CVResult.values("accuracy")``).
    Returns F, p and the degrees of freedom, as the paper reports (e.g. cameras: F=8.039, p=0.0003).
    """
    from scipy.stats import f_oneway

    if len(groups) < 2:
        raise UserError(f"ANOVA needs at least 2 configurations, got {len(groups)}")
    vals = {name: np.asarray(v, dtype=np.float64) for name, v in groups.items()}
    for name, v in vals.items():
        if len(v) < 2:
            raise UserError(f"ANOVA needs at least 2 values per configuration; {name} has {len(v)}")
    res = f_oneway(*vals.values())
    n = sum(len(v) for v in vals.values())
    return {"F": float(res.statistic), "p": float(res.pvalue), "df_between": len(vals) - 1,
            "df_within": n - len(vals), "groups": list(vals)}
