"""The warning head: when to warn, learned for the event, from the DPM's risk and SUMO's own readings.

The DPM ranks windows well seconds ahead (docs/traffic.md §5), but its risk rises late on many
crossings, while SUMO's SSM device sees the conflicts its own junction model knows early and keeps
its minimum TTC of an encounter, so its flag lasts: few onsets. Neither alone is the warning a user
wants. The warning head is a small net over, per prediction of a vehicle:

* the DPM's risk: logit of ``p_mean``, ``p_q05``, ``p_q95`` and ``10 * p_std``;
* SUMO's readings of the same vehicle (:mod:`risk_plugin.plugin.baselines`): for each of TTC, DRAC,
  PET and the 2-D TTC, whether it reads an encounter and how critical it is (``1 / (1 + t)`` for a
  time, ``min(d, 20) / 5`` for a deceleration);

* optionally (block ``sensors`` and ``sensor_columns``) the DPM's own sensor readings of the
  prediction frame: the conflicts (who reaches the crossing ahead when), the radar, the road, each
  column signed so that larger is more pressing (``risk_plugin.sim.frames.pressing``; the model layer
  knows no simulator, so its callers sign them). The DPM reads them too, but over
  five frames (0.2 s) and through a net trained per frame; the head sees how they move over seconds;

each with its change since the vehicle's previous prediction and its maximum over the last
:data:`HISTORY` predictions (a warning is an event in time: what rises matters). It is trained
(``risk-plugin warning-fit``) on risk logs of runs without reaction, with a loss on the *event*:
a row counts as a positive when a collision of the truth follows within ``[lead_s, horizon_s]``
(a warning later than ``lead_s`` is too late to act on, so those rows are left out of the loss),
the positives weighted to balance the classes. Served (:mod:`risk_plugin.plugin.listener`), the
score goes into SUMO as ``risk.warn`` and the log's ``warning`` column, and ``risk.flag`` becomes
``warning >= threshold`` (the threshold the fit chose on its runs for a false-onset budget).

One function (:func:`row_features`) turns a vehicle's history into a row, offline and served alike.
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

FILE = "warning.safetensors"
MEASURES = (("ttc", "low"), ("drac", "high"), ("pet", "low"), ("ttc2d", "low"))  # SUMO's readings, critical way
HISTORY = 4  # predictions the running maximum looks back over (the current included): 1.5 s at one per 0.5 s
BASE_WIDTH = 4 + 2 * len(MEASURES)
WIDTH = 3 * BASE_WIDTH  # a head without sensor inputs (head_width)
_P_FLOOR = 1e-6


def head_width(n_sensor_columns: int = 0) -> int:
    """The features of a head reading ``n_sensor_columns`` sensor columns besides the risk and SUMO's readings."""
    return 3 * (BASE_WIDTH + int(n_sensor_columns))


def _logit(p: float) -> float:
    p = min(max(float(p), _P_FLOOR), 1.0 - _P_FLOOR)
    return math.log(p / (1.0 - p))


def base_row(p_mean: float, p_q05: float, p_q95: float, p_std: float, measures: Sequence[float],
             sensed: Sequence[float] = ()) -> np.ndarray:
    """One prediction's base features (:data:`BASE_WIDTH` + one per sensor column): the DPM's risk,
    SUMO's readings (``measures`` in :data:`MEASURES` order; NaN or inf: no encounter) and the sensor
    readings ``sensed``, already signed (``risk_plugin.sim.frames.pressing``; NaN is refused)."""
    row = [_logit(p_mean), _logit(p_q05), _logit(p_q95), 10.0 * float(p_std)]
    for (_, critical), v in zip(MEASURES, measures, strict=True):
        v = float(v)
        if not math.isfinite(v):
            row += [0.0, 0.0]
        elif critical == "high":
            row += [1.0, min(max(v, 0.0), 20.0) / 5.0]
        else:
            row += [1.0, 1.0 / (1.0 + min(max(v, 0.0), 30.0))]
    for v in sensed:
        v = float(v)
        if not math.isfinite(v):
            raise UserError(f"a sensor reading of the warning head is {v}")
        row.append(v)
    return np.asarray(row, dtype=np.float32)


def row_features(history: Sequence[np.ndarray], base: np.ndarray) -> np.ndarray:
    """The head's input for the current prediction (:data:`WIDTH`): ``base``, its change since the
    vehicle's previous prediction (the last of ``history``; 0 without one) and its maximum over the
    current and up to ``HISTORY - 1`` previous predictions."""
    prev = history[-1] if len(history) else base
    window = [*history[-(HISTORY - 1):], base] if HISTORY > 1 else [base]
    return np.concatenate([base, base - prev, np.max(np.stack(window), axis=0)]).astype(np.float32)


def features_in_time(vehicle_ids: Sequence[Any], times: np.ndarray, base: np.ndarray) -> np.ndarray:
    """:func:`row_features` of every row (rows of many vehicles, any order), each from its vehicle's
    earlier rows by time: what the plugin computes as it goes."""
    vids = np.asarray(vehicle_ids, dtype=object)
    order = np.lexsort((np.asarray(times, dtype=np.float64), vids.astype(str)))
    out = np.empty((len(order), 3 * base.shape[1]), dtype=np.float32)
    history: list[np.ndarray] = []
    last = None
    for i in order:
        if vids[i] != last:
            history, last = [], vids[i]
        out[i] = row_features(history, base[i])
        history = [*history[-(HISTORY - 2):], base[i]] if HISTORY > 1 else []
    return out


@dataclass
class WarningHead:
    """Standardisation, one hidden layer, one logit; numpy weights (CPU, a few hundred multiply-adds)."""

    mean: np.ndarray  # [WIDTH]
    std: np.ndarray  # [WIDTH]
    w1: np.ndarray  # [H, WIDTH]
    b1: np.ndarray  # [H]
    w2: np.ndarray  # [H]
    b2: float
    threshold: float  # risk.flag = score >= threshold
    block: dict[str, Any]  # the model.json "warning" block (how it was fitted, on what)

    @property
    def sensors(self) -> tuple[str, ...]:
        """The sensor groups it reads besides the risk and SUMO's readings (block ``sensors``; none
        in a head fitted before it could read them)."""
        return tuple(self.block.get("sensors") or ())

    @property
    def columns(self) -> tuple[str, ...]:
        """Their state columns, in the order of its features (block ``sensor_columns``)."""
        return tuple(self.block.get("sensor_columns") or ())

    def score(self, x: np.ndarray) -> np.ndarray:
        """The warning score in (0, 1) of each row of ``x`` [N, WIDTH]."""
        z = (np.asarray(x, dtype=np.float64) - self.mean) / self.std
        h = np.maximum(z @ self.w1.T + self.b1, 0.0)
        logit = h @ self.w2 + self.b2
        return 1.0 / (1.0 + np.exp(-np.clip(logit, -60.0, 60.0)))


def train_head(x: np.ndarray, y: np.ndarray, weight: np.ndarray, *, hidden: int = 32, epochs: int = 8,
               seed: int = 0, lr: float = 1e-3, weight_decay: float = 1e-3) -> dict[str, np.ndarray]:
    """The head's weights fitted by weighted binary cross-entropy (positives balanced against the
    rest), Adam, batches of 256, dropout 0.2 on the hidden layer while training; deterministic for
    a ``seed``."""
    import torch

    if len(x) != len(y) or len(x) != len(weight) or not len(x):
        raise ValueError("x, y and weight must be non-empty and of one length")
    if not np.isfinite(x).all():
        raise UserError("the warning head's features hold NaN/inf")
    pos = float((y * weight).sum() / max(weight.sum(), 1e-12))
    if not 0.0 < pos < 1.0:
        raise UserError("the warning head needs rows on both sides: no collision of the truth in time on these runs")
    mean = x.mean(axis=0)
    std = x.std(axis=0) + 1e-4
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(), torch.nn.Dropout(0.2),
                              torch.nn.Linear(hidden, 1))
    xt = torch.from_numpy(((x - mean) / std).astype(np.float32))
    yt = torch.from_numpy(y.astype(np.float32))
    wt = torch.from_numpy(weight.astype(np.float32)) * torch.where(yt > 0, torch.tensor((1 - pos) / pos), torch.tensor(1.0))
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    net.train()
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(perm), 256):
            b = perm[i:i + 256]
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt[b]).squeeze(1), yt[b], weight=wt[b])
            loss.backward()
            opt.step()
    fc1, fc2 = net[0], net[3]
    return {"mean": mean.astype(np.float64), "std": std.astype(np.float64),
            "w1": fc1.weight.detach().double().numpy(), "b1": fc1.bias.detach().double().numpy(),
            "w2": fc2.weight.detach().double().numpy()[0], "b2": np.array([float(fc2.bias.detach()[0])])}


def event_targets(time_to_collision_s: np.ndarray, *, lead_s: float, horizon_s: float,
                  early_weight: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(label, weight) per row: positive when the collision follows within ``[lead_s, horizon_s]``
    (weight ``early_weight``), left out (weight 0) when it follows sooner than ``lead_s``, negative
    (weight 1) otherwise (no collision, or one further ahead)."""
    t = np.nan_to_num(np.asarray(time_to_collision_s, dtype=np.float64), nan=np.inf)
    y = ((t >= lead_s) & (t <= horizon_s)).astype(np.float32)
    w = np.where(t < lead_s, 0.0, np.where(y > 0, early_weight, 1.0)).astype(np.float32)
    return y, w


def save_warning(directory: str | Path, head: WarningHead) -> dict[str, Any]:
    """Write ``warning.safetensors`` into ``directory``; returns the model.json block (with its sha256)."""
    import torch
    from safetensors.torch import save as st_save

    from risk_plugin.files import atomic_write_bytes

    tensors = {k: torch.from_numpy(np.asarray(getattr(head, k), dtype=np.float64)) for k in ("mean", "std", "w1", "b1", "w2")}
    tensors["b2"] = torch.tensor([head.b2], dtype=torch.float64)
    data = st_save(tensors, metadata={"format": "risk-plugin-warning"})
    atomic_write_bytes(Path(directory) / FILE, data)
    return {**head.block, "file": FILE, "threshold": head.threshold, "width": head_width(len(head.columns)),
            "sensors": list(head.sensors), "sensor_columns": list(head.columns), "hidden": int(head.w1.shape[0]),
            "sha256": hashlib.sha256(data).hexdigest()}


def load_warning(directory: str | Path, block: Any) -> WarningHead:
    """The head a model.json ``warning`` block names; a missing, corrupt or mismatched file is one UserError."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    if not isinstance(block, dict) or block.get("file") != FILE:
        raise UserError(f"model.json: warning must be an object naming file {FILE!r}, got {block!r}")
    threshold = block.get("threshold")
    if isinstance(threshold, bool) or not isinstance(threshold, int | float) or not 0.0 <= threshold <= 1.0:
        raise UserError(f"model.json: warning.threshold must be a number in [0, 1], got {threshold!r}")
    for key in ("sensors", "sensor_columns"):
        names = block.get(key) or []
        if not isinstance(names, list) or not all(isinstance(g, str) for g in names):
            raise UserError(f"model.json: warning.{key} must be a list of names, got {names!r}")
    if bool(block.get("sensors")) != bool(block.get("sensor_columns")):
        raise UserError("model.json: warning.sensors and warning.sensor_columns must both name the sensors or neither")
    width = head_width(len(block.get("sensor_columns") or []))
    from risk_plugin.files import read_sidecar

    path = Path(directory) / FILE
    data = read_sidecar(directory, FILE, block, "a warning head")
    try:
        t = {k: v.double().numpy() for k, v in st_load(data).items()}
        if t["b2"].shape != (1,):
            raise ValueError(f"b2 must hold one value, has shape {list(t['b2'].shape)}")
        head = WarningHead(t["mean"], t["std"], t["w1"], t["b1"], t["w2"], float(t["b2"][0]), float(threshold), dict(block))
    except (SafetensorError, OSError, ValueError, RuntimeError, KeyError, IndexError, TypeError) as exc:
        raise UserError(f"checkpoint {path} is corrupt or not a warning head: {exc}") from None
    h = head.w1.shape[0] if head.w1.ndim == 2 else -1
    if head.w1.shape != (h, width) or head.mean.shape != (width,) or head.std.shape != (width,) \
            or head.b1.shape != (h,) or head.w2.shape != (h,):
        raise UserError(f"checkpoint {path}: the warning head is not {width} features wide (another version?)")
    if not all(np.isfinite(a).all() for a in (head.mean, head.std, head.w1, head.b1, head.w2)) \
            or not math.isfinite(head.b2) or (head.std <= 0).any():
        raise UserError(f"checkpoint {path}: the warning head holds NaN/inf or a std <= 0")
    return head


def check_calibration(head: WarningHead, calibration: Any, directory: str | Path) -> None:
    """The head reads the calibrated risk: one fitted under another calibration is refused in one line."""
    fitted = head.block.get("calibration")
    if fitted is None:
        return
    if not (math.isclose(fitted.get("scale", 1.0), calibration.scale, rel_tol=1e-9, abs_tol=1e-12)
            and math.isclose(fitted.get("bias", 0.0), calibration.bias, rel_tol=1e-9, abs_tol=1e-12)):
        raise UserError(f"checkpoint {directory}: the warning head was fitted on the risk of another calibration "
                        f"(recalibrated since?): refit it with risk-plugin warning-fit")
