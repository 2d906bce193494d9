"""Inputs withheld from a trained model at serve time, each replaced by its training average.

What each input adds (issue 31 part 5) is measured by *mean ablation*: the model is not
retrained; at every prediction one group of its inputs is replaced by what it is on average, so
the model sees no information from it and nothing out of its range either (a black image or a
zero column would be an input it never saw, and its answer to that would be measured instead).

* ``cameras`` (or one camera's name, e.g. ``dash``): the ConvLSTM's output for those cameras is
  replaced by its mean over the windows of the model's familiarity fit
  (:mod:`risk_plugin.model.familiarity`, ``--per-camera``), the camera branch's average answer;
* ``ego`` (speed, acceleration and the action), ``radar``, ``road``, ``conflict``: those state
  columns are replaced by the training data's means (the model's own normalisation buffers), so
  their standardised value is 0.

Why at the branch output for the cameras and at the input for the sensors: the image branch has
no training mean image stored, while the familiarity fit holds the mean of the branch's output; the
sensors' columns enter one shared LSTM, so only their inputs can be withheld one group at a time.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from risk_plugin.errors import UserError
from risk_plugin.sim.conflict import CONFLICT_COLUMNS
from risk_plugin.sim.radar import RADAR_COLUMNS
from risk_plugin.sim.road import ROAD_COLUMNS

STATE_GROUPS: dict[str, tuple[str, ...]] = {
    "ego": ("speed_mps", "accel_mps2"),
    "radar": RADAR_COLUMNS,
    "road": ROAD_COLUMNS,
    "conflict": CONFLICT_COLUMNS,
}
ABLATIONS = ("cameras", *STATE_GROUPS)


def check_ablation(names: Sequence[str], meta: dict[str, Any]) -> tuple[str, ...]:
    """``names`` if each is an input group this model reads (its ``model.json``), else one line naming
    the problem: an unknown name, or a group the model does not read."""
    cameras = tuple(meta.get("cameras") or ())
    columns = set(meta.get("state_columns") or ())
    for name in names:
        if name == "cameras" or name in cameras:
            continue
        if name not in STATE_GROUPS:
            raise UserError(f"unknown --ablate {name!r}: one of {', '.join(ABLATIONS)} or a camera of the model "
                            f"({', '.join(cameras) or 'none'})")
        if not columns & set(STATE_GROUPS[name]):
            raise UserError(f"--ablate {name}: the model reads no {name} columns")
    return tuple(names)


@dataclass(frozen=True)
class Ablation:
    """What :func:`build_ablation` resolved for one model: the camera branch's fill and the state and
    action columns set to their means (indices into the model's own rows)."""

    names: tuple[str, ...] = ()
    conv_fill: Any = None  # torch [D_conv] (NaN where the branch output is kept), or None
    state_index: np.ndarray | None = None
    state_values: np.ndarray | None = None
    action_values: np.ndarray | None = None

    @property
    def active(self) -> bool:
        return bool(self.names)

    def apply_inputs(self, state: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state [B, T, S] and action [B, T, A] rows with the withheld columns at their means (copies)."""
        if self.state_index is not None:
            state = state.copy()
            state[..., self.state_index] = self.state_values
        if self.action_values is not None:
            action = np.broadcast_to(self.action_values, action.shape).astype(action.dtype, copy=True)
        return state, action


def build_ablation(names: Sequence[str], model: Any, meta: dict[str, Any]) -> Ablation:
    """The :class:`Ablation` of ``names`` for ``model`` (a DPM, with its familiarity fit if any)."""
    names = check_ablation(names, meta)
    if not names:
        return Ablation()
    import torch

    from risk_plugin.model.familiarity import camera_columns

    cameras = tuple(model.config.cameras)
    withheld = cameras if "cameras" in names else tuple(c for c in cameras if c in names)
    conv_fill = None
    if withheld:
        fam = getattr(model, "familiarity", None)
        fits = {c: fam.fits.get(f"fused@{c}") for c in withheld} if fam is not None else {}
        missing = [c for c in withheld if fits.get(c) is None]
        if missing:
            raise UserError(f"--ablate {'cameras' if 'cameras' in names else missing[0]} needs the model's familiarity "
                            f"fit per camera (the mean of each camera's branch output; risk-plugin familiarity "
                            f"--per-camera fits one): it has none for {', '.join(missing)}")
        cols = camera_columns(model.config)
        width = int(sum(len(v) for v in cols.values()))
        fill = np.full(width, np.nan, dtype=np.float32)
        for c in withheld:
            fit = fits[c]
            index = cols[c] if fit.index is None else fit.index
            fill[index] = fit.mean
        conv_fill = torch.from_numpy(fill)
    state_index = state_values = action_values = None
    columns = list(meta.get("state_columns") or ())
    groups = [g for g in names if g in STATE_GROUPS]
    if groups:
        wanted = {c for g in groups for c in STATE_GROUPS[g]}
        state_index = np.array([i for i, c in enumerate(columns) if c in wanted], dtype=np.int64)
        state_values = model.state_mean.detach().cpu().numpy()[state_index].astype(np.float32)
    if "ego" in names and model.config.uses_action:
        action_values = model.action_mean.detach().cpu().numpy().astype(np.float32)
    return Ablation(names=names, conv_fill=conv_fill, state_index=state_index, state_values=state_values,
                    action_values=action_values)
