"""Statistics over folds: mean ± std of each metric, and a one-way ANOVA across configurations.

Fold summaries report mean and *population* std (ddof=0), which is what the paper's tables use
(its per-fold accuracies give 0.0790 with ddof=0). ``summary_of`` and ``anova_of`` read the fold
documents that ``folds.run_folds`` writes, where JSON has turned NaN into null.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

SUMMARY_KEYS = ("accuracy", "mcc", "auroc", "average_precision", "brier", "ece", "mtta_s", "tta_r80_s")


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


def anova(groups: Mapping[str, Sequence[float]]) -> dict[str, Any]:
    """One-way ANOVA (``scipy.stats.f_oneway``) of per-fold values across configurations.

    ``groups`` maps a configuration name to its per-fold values of one metric. Returns F, p and the
    degrees of freedom, as the paper reports (e.g. cameras: F=8.039, p=0.0003).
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


def summary_of(docs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """``summarize_folds`` of fold documents."""
    # fold JSON stores NaN (e.g. AUROC of a one-class fold) as null; summarize_folds skips NaN
    return summarize_folds([{k: math.nan if v is None else v for k, v in d["metrics"].items()} for d in docs])


def anova_of(per_group: Mapping[str, Sequence[Mapping[str, Any]]], metric: str) -> dict[str, Any]:
    """One-way ANOVA of a metric's per-fold values across configurations (None F/p when undefined)."""
    groups = {g: [float(d["metrics"][metric]) for d in docs if d["metrics"].get(metric) is not None]
              for g, docs in per_group.items()}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # constant groups: scipy warns and returns NaN
            out = anova(groups)
    except UserError as exc:
        return {"F": None, "p": None, "error": str(exc), "groups": list(groups)}
    out["metric"] = metric
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
