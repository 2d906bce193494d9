"""How numbers are written into the Markdown reports and model cards (one place, so every table agrees).

A missing or undefined value (None, NaN: e.g. the AUROC of a one-class fold) is written ``n/a``.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def fmt_number(x: Any, nd: int = 3) -> str:
    """``x`` with ``nd`` decimals when a float, as is otherwise; ``n/a`` for None, NaN and inf."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def fmt_mean_std(s: Mapping[str, Any] | None, nd: int = 3) -> str:
    """``mean ± std`` of a fold summary entry; ``n/a`` when it has no finite mean."""
    if not s or s.get("mean") is None or not math.isfinite(s["mean"]):
        return "n/a"
    return f"{s['mean']:.{nd}f} ± {s['std']:.{nd}f}"


def fmt_p_value(p: Any) -> str:
    """A p-value: scientific below 0.001, four decimals above; ``n/a`` for None."""
    if p is None:
        return "n/a"
    return f"{p:.2e}" if p < 1e-3 else f"{p:.4f}"
