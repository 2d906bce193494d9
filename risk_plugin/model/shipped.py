"""Where the shipped model lives (package data), for every command's ``--model`` default."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from risk_plugin.errors import UserError


def shipped_model_dir() -> Path:
    path = Path(str(resources.files("risk_plugin.model") / "shipped_model"))
    if not (path / "model.json").is_file():
        raise UserError(f"the shipped model is missing from {path}; pass --model DIR")
    return path


def resolve_model_dir(model: str | None) -> Path:
    """``--model PATH`` or, when not given, the shipped model."""
    if model is None:
        return shipped_model_dir()
    path = Path(model)
    if not path.is_dir():
        raise UserError(f"model directory not found: {path} (expected model.safetensors + model.json)")
    return path
