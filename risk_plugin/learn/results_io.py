"""JSON result files of folds, studies and cv runs: atomic writes, one-line errors on a broken read.

Why atomic: a resumable run treats a fold's JSON as the mark that the fold is complete, so a file
must never be seen half-written (:mod:`risk_plugin.files`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from risk_plugin.errors import UserError
from risk_plugin.files import atomic_write_text


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` (made JSON-ready: NaN -> null, numpy -> Python) to ``path`` atomically."""
    from risk_plugin.learn.evaluate import jsonable

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(jsonable(obj), indent=1, allow_nan=False) + "\n")


def read_json(path: Path) -> Any:
    """The JSON in ``path``; a UserError telling the user to delete it when it cannot be read."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{path} is unreadable ({exc}); delete it to redo that fold") from None
