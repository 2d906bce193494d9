"""Frozen-dataclass configs built from mappings (unknown keys are an error) and serialised back to JSON-ready dicts."""
from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, TypeVar

from risk_plugin.errors import UserError

T = TypeVar("T")


def from_mapping(cls: type[T], data: dict[str, Any], *, where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys are an error (typos never pass silently)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UserError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints.get(name)
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_mapping(hint, value, where=f"{where}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{where}: {exc}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """JSON-ready dict of a (nested) dataclass; tuples become lists. A dataclass may name fields added
    after its configs were first saved in a class attribute ``ADDED_AT_DEFAULT``: such a field is left
    out while it holds its default, so a saved config and the files it names keep their bytes."""
    return json.loads(json.dumps(_plain(obj), default=str))


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        added = getattr(type(obj), "ADDED_AT_DEFAULT", ())
        out = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if f.name in added and value == (f.default if f.default is not dataclasses.MISSING else f.default_factory()):  # type: ignore[misc]
                continue
            out[f.name] = _plain(value)
        return out
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


def is_positive_seconds(value: Any) -> bool:
    """Whether ``value`` is a finite number of seconds > 0 (a bool is not a number here)."""
    import math

    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value) and value > 0


def differing_keys(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The top-level keys whose values differ between two config dicts (either side may lack one), sorted."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def differing_fields(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """:func:`differing_keys`, one level down where both sides are sections: ``record.radar``, not ``record``."""
    out: list[str] = []
    for k in differing_keys(a, b):
        x, y = a.get(k), b.get(k)
        out += [f"{k}.{sub}" for sub in differing_keys(x, y)] if isinstance(x, dict) and isinstance(y, dict) else [k]
    return out
