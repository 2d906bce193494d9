"""Figures without pyplot: an Agg-backed ``Figure`` and a save that makes its folder, shared by
the study reports (``learn/figures.py``) and the sweep reports (``judge/figures.py``).

No pyplot state: every figure is its own object, so nothing leaks between figures or into a
user's own matplotlib session. matplotlib is imported only when a figure is made.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf", "#7f7f7f")


def new_figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
