"""The models that ship with the package (package data), for every command's ``--model``.

``--model`` takes a directory or the name of a shipped model:

* ``traffic`` (the default): trained on generated traffic over many nets plus the paper's four
  scenarios, reading the conflict sensor (``shipped_model/``; its card says how its data was made
  and how it scores by net);
* ``traffic48``: the traffic model it was trained from, and the default before it (48 nets, no
  conflicts; ``traffic48_model/``): ``make traffic-train RECIPE=conflict`` starts from its weights;
* ``mixed``: the shipped weights trained on a corpus with every road user (buses, trucks,
  motorcycles, bicycles) and two careless styles, with the loss weighted to the warning's lead, and
  braking on its own calibrated flag (``mixed_model/``; docs/traffic.md §3 "A corpus with every road
  user, and a loss on the lead" judges it on fresh nets and in the closed loop): not the default, as
  ``traffic`` braking on its warning head avoided more collisions in the closed loop;
* ``paper``: the paper-faithful model, trained on the four two-car scenarios only
  (``paper_model/``; ``docs/results.md`` reproduces the paper with it).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from risk_plugin.errors import UserError

SHIPPED = {"traffic": "shipped_model", "traffic48": "traffic48_model", "mixed": "mixed_model",
           "paper": "paper_model"}
DEFAULT_MODEL = "traffic"


def shipped_model_dir(name: str = DEFAULT_MODEL) -> Path:
    if name not in SHIPPED:
        raise UserError(f"unknown shipped model {name!r}; choose from {', '.join(SHIPPED)} or pass a directory")
    path = Path(str(resources.files("risk_plugin.model") / SHIPPED[name]))
    if not (path / "model.json").is_file():
        raise UserError(f"the shipped model {name!r} is missing from {path}; pass --model DIR")
    return path


def resolve_model_dir(model: str | None) -> Path:
    """``--model PATH``, a shipped model's name (a directory of that name wins), or the default."""
    if model is None:
        return shipped_model_dir()
    path = Path(model)
    if not path.is_dir() and model in SHIPPED:
        return shipped_model_dir(model)
    if not path.is_dir():
        raise UserError(f"model directory not found: {path} (expected model.safetensors + model.json, or a "
                        f"shipped model's name: {', '.join(SHIPPED)})")
    return path
