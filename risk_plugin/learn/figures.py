"""Figures of the experiment reports and of ``risk-plugin predict`` (matplotlib, Agg, no pyplot).

Why no pyplot: figures are built as ``matplotlib.figure.Figure`` objects on an explicit
``FigureCanvasAgg``, so nothing touches matplotlib's global backend or state (a user's notebook
or GUI session is left alone) and nothing is imported until a figure is drawn.

Figures:

* ``roc_figure`` / ``reliability_figure``: one curve per configuration, from the test predictions
  pooled over the folds;
* ``per_fold_figure``: per-fold values of a few metrics per configuration, with mean +- std (what
  the ANOVA compares);
* ``histogram_png``: one MC-dropout histogram with its fitted Gaussian (``predict``);
* ``histogram_grid``: columns of (camera frames, 200-pass histogram, 1000-pass histogram), the
  layout of the paper's Fig. 1 / "five images" figure; used for the episode time series and for
  the examples of the three uncertainty modes.

The fitted Gaussian is the maximum-likelihood one (mean, ddof=0 std), the same ``mu``/``sigma`` as
``RiskEstimate``.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.plots import COLORS, new_figure, save_figure


def gaussian_fit(probs: np.ndarray) -> tuple[float, float]:
    """Maximum-likelihood Gaussian of pass probabilities: (mean, ddof=0 std)."""
    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    return float(p.mean()), float(p.std())


def _bin_count(p: np.ndarray, most_coarse: int) -> int:
    """Bins over [0, 1]: at least ``most_coarse``, finer (Freedman-Diaconis, up to 1000) for a narrow peak.

    Why: with fixed wide bins a narrow peak becomes one bar far below its fitted Gaussian.
    """
    if len(p) < 4:
        return most_coarse
    q75, q25 = np.percentile(p, [75, 25])
    width = 2.0 * (q75 - q25) / len(p) ** (1 / 3)
    if not width > 0:
        return 1000
    return int(np.clip(round(1.0 / width), most_coarse, 1000))


def draw_mc_histogram(ax: Any, probs: np.ndarray, *, bins: int = 40, color: str = COLORS[0],
                      title: str | None = None, note: str | None = None) -> None:
    """Density histogram of pass probabilities on [0, 1] with the fitted Gaussian drawn over it."""
    from scipy.stats import norm

    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    mu, sigma = gaussian_fit(p)
    ax.hist(p, bins=_bin_count(p, bins), range=(0.0, 1.0), density=True, color=color, alpha=0.55, histtype="stepfilled",
            edgecolor="none")
    if sigma > 1e-6:
        x = np.linspace(0.0, 1.0, 2000)
        ax.plot(x, norm.pdf(x, mu, sigma), color="black", linewidth=1.2, zorder=4)
    else:  # all passes agree: the Gaussian is a spike
        ax.axvline(mu, color="black", linewidth=1.2, zorder=4)
    ax.set_ylim(0.0, ax.get_ylim()[1] * 1.3)  # head room for the text box
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("collision probability")
    ax.set_ylabel("density")
    label = f"n={len(p)}  $\\mu$={mu:.3f}  $\\sigma$={sigma:.3f}"
    if note:
        label += f"\n{note}"
    ax.text(0.02, 0.97, label, transform=ax.transAxes, va="top", ha="left", fontsize=7,
            bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1.5})
    if title:
        ax.set_title(title, fontsize=8)


def histogram_png(probs: np.ndarray, path: str | Path, *, title: str, note: str | None = None) -> Path:
    """One MC histogram with its Gaussian (the ``predict`` command's figure)."""
    fig = new_figure(5.0, 3.4)
    draw_mc_histogram(fig.add_subplot(1, 1, 1), probs, title=title, note=note, bins=50)
    return save_figure(fig, path)


def histogram_grid(columns: Sequence[Mapping[str, Any]], path: str | Path, *, title: str) -> Path:
    """Columns of [camera frames] + one MC histogram per pass count (e.g. 200 and 1000).

    Each column: ``title`` (str), ``image`` (uint8 HxWx3 or None), ``probs`` ({n_passes: array}),
    optional ``notes`` ({n_passes: str}) printed in the histogram panel.
    """
    counts = sorted({n for col in columns for n in col["probs"]})
    has_image = any(col.get("image") is not None for col in columns)
    rows = len(counts) + int(has_image)
    ncol = max(1, len(columns))
    fig = new_figure(2.6 * ncol + 0.4, 1.3 * int(has_image) + 2.2 * len(counts) + 0.5)
    grid = fig.add_gridspec(rows, ncol, height_ratios=([0.6] if has_image else []) + [1.0] * len(counts))
    for j, col in enumerate(columns):
        r0 = 0
        if has_image:
            ax = fig.add_subplot(grid[0, j])
            if col.get("image") is not None:
                ax.imshow(col["image"], interpolation="nearest")
            ax.set_axis_off()
            ax.set_title(col["title"], fontsize=8)
            r0 = 1
        for i, n in enumerate(counts):
            ax = fig.add_subplot(grid[r0 + i, j])
            probs = col["probs"].get(n)
            if probs is None:
                ax.set_axis_off()
                continue
            draw_mc_histogram(ax, probs, color=COLORS[i % len(COLORS)], note=(col.get("notes") or {}).get(n),
                              title=None if has_image or i else col["title"])
            if j:
                ax.set_ylabel("")
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)


def roc_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, title: str) -> Path:
    """ROC curve per configuration from (labels, p); configurations with one class only are skipped."""
    from sklearn.metrics import roc_auc_score, roc_curve

    fig = new_figure(4.6, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    for i, (name, (y, p)) in enumerate(curves.items()):
        y = (np.asarray(y) >= 0.5).astype(int)
        if len(np.unique(y)) < 2:
            continue
        fpr, tpr, _ = roc_curve(y, p)
        ax.plot(fpr, tpr, color=COLORS[i % len(COLORS)], linewidth=1.4,
                label=f"{name} (AUROC {roc_auc_score(y, p):.3f})")
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def reliability_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, title: str,
                       n_bins: int = 15) -> Path:
    """Reliability diagram (observed collision share vs mean predicted p per bin) + bin counts."""
    from risk_plugin.learn.evaluate import expected_calibration_error, reliability_diagram

    fig = new_figure(4.6, 5.0)
    grid = fig.add_gridspec(2, 1, height_ratios=[3, 1])
    ax, axc = fig.add_subplot(grid[0]), fig.add_subplot(grid[1])
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    for i, (name, (y, p)) in enumerate(curves.items()):
        bins = reliability_diagram(y, p, n_bins)
        pts = [(b["mean_p"], b["frac_pos"]) for b in bins if b["count"]]
        color = COLORS[i % len(COLORS)]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.plot(xs, ys, marker="o", markersize=3, color=color, linewidth=1.2,
                    label=f"{name} (ECE {expected_calibration_error(y, p, n_bins):.3f})")
        centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
        axc.step(centres, [max(b["count"], 0.8) for b in bins], where="mid", color=color, linewidth=1)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("mean predicted collision probability")
    ax.set_ylabel("observed collision share")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    axc.set_yscale("log")
    axc.set_xlim(0, 1)
    axc.set_xlabel("predicted probability bin")
    axc.set_ylabel("windows")
    return save_figure(fig, path)


def per_fold_figure(values: Mapping[str, Mapping[str, Sequence[float]]], path: str | Path, *, title: str,
                    metrics: Sequence[str] = ("accuracy", "mcc", "auroc", "ece")) -> Path:
    """Per-fold values (dots) and mean +- std (bar) per configuration, one panel per metric."""
    metrics = [m for m in metrics if any(values[g].get(m) for g in values)]
    fig = new_figure(2.5 * max(1, len(metrics)) + 0.4, 3.2)
    names = list(values)
    rng = np.random.default_rng(0)  # fixed jitter: the same figure for the same numbers
    for j, metric in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), j + 1)
        for i, name in enumerate(names):
            v = np.array([x for x in values[name].get(metric, ()) if x is not None and math.isfinite(x)])
            if not len(v):
                continue
            color = COLORS[i % len(COLORS)]
            ax.scatter(i + rng.uniform(-0.12, 0.12, len(v)), v, s=10, color=color, alpha=0.7)
            ax.errorbar(i + 0.25, v.mean(), yerr=v.std(), fmt="s", color="black", markersize=4, capsize=3)
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=30, ha="right", fontsize=7)
        ax.set_title(metric, fontsize=9)
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
