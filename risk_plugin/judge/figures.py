"""Figures of ``risk-plugin report`` and of a traffic sweep (matplotlib, Agg, no pyplot).

Like ``risk_plugin.learn.figures``: each figure is a ``matplotlib.figure.Figure`` on its own
``FigureCanvasAgg``, so nothing touches matplotlib's global backend or pyplot's state (a user's
notebook or GUI session is left alone), and matplotlib is imported only when a figure is drawn.

* :func:`tradeoff_figure`: the warning trade-off of the DPM and of SUMO's TTC: the share of
  collisions warned in time against false flags per equipped-vehicle hour, one point per threshold;
* :func:`collisions_figure`: collisions by reaction variant, grouped bars.

Both take plain data (dicts and lists, computed in :mod:`risk_plugin.judge.report`).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from risk_plugin.plots import COLORS, new_figure, save_figure

METHOD_COLORS = {"dpm": COLORS[0], "ttc": COLORS[1]}
VARIANT_COLORS = {"none": COLORS[7], "dpm": COLORS[0], "ttc": COLORS[1]}


def _finite(x: Any) -> bool:
    return x is not None and math.isfinite(x)


def tradeoff_figure(curves: Mapping[str, Mapping[str, Any]], path: str | Path, *, title: str) -> Path:
    """``curves``: method -> {"label", "unit", "points": [{"threshold", "share_warned",
    "false_flags_per_h", "marked"}], "as_logged": point or None}. A point whose share is None (no
    collision to warn of) is drawn at 0 with an open marker; ``marked`` points (the swept or the
    configured thresholds) are drawn large and labelled."""
    fig = new_figure(6.4, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    no_collisions = False
    for method, curve in curves.items():
        colour = METHOD_COLORS.get(method, COLORS[3])
        pts = [p for p in curve["points"] if _finite(p.get("false_flags_per_h"))]
        if not pts:
            continue
        xs = [p["false_flags_per_h"] for p in pts]
        ys = [p["share_warned"] if _finite(p.get("share_warned")) else 0.0 for p in pts]
        no_collisions |= any(not _finite(p.get("share_warned")) for p in pts)
        ax.plot(xs, ys, "-", color=colour, lw=1.2, alpha=0.8, label=curve["label"])
        ax.scatter(xs, ys, s=12, color=colour, zorder=3)
        unit = curve.get("unit", "")
        for p, x, y in zip(pts, xs, ys, strict=True):
            if p.get("marked"):
                ax.scatter([x], [y], s=60, facecolor="white", edgecolor=colour, lw=1.6, zorder=4)
                ax.annotate(f"{p['threshold']:g}{unit}", (x, y), textcoords="offset points", xytext=(5, 5),
                            fontsize=7, color=colour)
        logged = curve.get("as_logged")
        if logged is not None and _finite(logged.get("false_flags_per_h")):
            y = logged["share_warned"] if _finite(logged.get("share_warned")) else 0.0
            ax.scatter([logged["false_flags_per_h"]], [y], marker="*", s=120, color=colour, edgecolor="black",
                       lw=0.6, zorder=5, label=f"{method} as logged")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlim(left=0)
    ax.set_ylim(-0.03, 1.05)
    ax.set_xlabel("false flags per equipped-vehicle hour")
    ax.set_ylabel("share of collisions warned (within the horizon)")
    ax.grid(True, lw=0.4, alpha=0.5)
    if no_collisions:
        ax.text(0.5, 0.5, "no collision of an equipped vehicle:\nno warning could be in time",
                transform=ax.transAxes, ha="center", va="center", fontsize=8, color="grey")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def collisions_figure(groups: Sequence[tuple[str, Sequence[tuple[str, str, float]]]], path: str | Path, *,
                      title: str, ylabel: str = "collisions (equipped vehicles)") -> Path:
    """``groups``: (group label, [(bar label, variant, value)]) -> grouped bars, coloured by variant
    and labelled with their value."""
    widest = max((len(bars) for _, bars in groups), default=1)
    fig = new_figure(max(4.8, 0.55 * widest * len(groups) + 2.0), 4.0)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(widest, 1)
    seen: set[str] = set()
    for g, (_, bars) in enumerate(groups):
        for b, (label, variant, value) in enumerate(bars):
            x = g - 0.4 + width * (b + 0.5)
            shade = VARIANT_COLORS.get(variant, COLORS[4])
            ax.bar([x], [value], width=width * 0.92, color=shade, alpha=0.85,
                   label=variant if variant not in seen else None)
            seen.add(variant)
            ax.annotate(f"{value:g}", (x, value), textcoords="offset points", xytext=(0, 2), ha="center",
                        fontsize=7)
            ax.annotate(label, (x, 0), textcoords="offset points", xytext=(0, -10), ha="center", fontsize=6,
                        rotation=0)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([name for name, _ in groups], fontsize=7)
    ax.tick_params(axis="x", pad=14)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, max([1.0] + [v for _, bars in groups for _, _, v in bars]) * 1.15)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)
