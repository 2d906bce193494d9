"""One check for the sensors' small config dataclasses: a field that must be a finite number."""

from __future__ import annotations

import math
from collections.abc import Iterable


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def require_numbers(config: object, *, positive: Iterable[str] = (), non_negative: Iterable[str] = ()) -> None:
    """Raise ``ValueError`` naming the first field of ``config`` that is not a finite number > 0
    (``positive``) or >= 0 (``non_negative``); the dataclasses call it from ``__post_init__``."""
    kind = type(config).__name__
    for name in positive:
        value = getattr(config, name)
        if not (_is_number(value) and value > 0):
            raise ValueError(f"{kind}.{name} must be a positive number, got {value!r}")
    for name in non_negative:
        value = getattr(config, name)
        if not (_is_number(value) and value >= 0):
            raise ValueError(f"{kind}.{name} must be a number >= 0, got {value!r}")
