"""Calibration of a model's collision probability to the traffic it serves: Platt scaling.

A model trained on a balanced corpus (collisions kept whole, calm driving sampled, classes
weighted) learns a score whose level says little about how often a collision follows: the
shipped traffic model's p of 0.5 was followed by a collision in about one window in ten of its
own validation data, and far more rarely in full traffic. :func:`fit_platt` maps the logit of
each MC pass's probability through ``scale * logit + bias``, fitted by maximum likelihood on risk
logs of whole runs, so that ``risk.p`` reads as the chance of a collision within the horizon in
traffic like those runs. The map is monotone: it changes no ranking (AUROC) of one pass, only
what the numbers mean.

A checkpoint carries it in ``model.json`` ``calibration`` (``scale``, ``bias`` and where it was
fitted); :func:`~risk_plugin.model.dpm.mc_predict` applies it to every pass, so ``p_mean``,
``p_std`` and the quantiles all come from calibrated passes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

N_BINS = 15  # the reliability bins of ECE (learn.evaluate's metrics and traffic-eval's)
P_CLIP = 1e-12  # logit(p) of a probability of exactly 0 or 1 is infinite: clip to this distance from them


@dataclass(frozen=True)
class Calibration:
    """``p -> sigmoid(scale * logit(p) + bias)``; (1, 0) is the identity."""

    scale: float = 1.0
    bias: float = 0.0

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and self.bias == 0.0

    def after(self, first: Calibration) -> Calibration:
        """This map applied after ``first`` (fitting on logs of an already calibrated model composes)."""
        return Calibration(scale=self.scale * first.scale, bias=self.scale * first.bias + self.bias)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """The map on probabilities (numpy, float64 out)."""
        z = logit(p)
        return 1.0 / (1.0 + np.exp(-(self.scale * z + self.bias)))


IDENTITY = Calibration()


def logit(p: np.ndarray) -> np.ndarray:
    q = np.clip(np.asarray(p, dtype=np.float64), P_CLIP, 1.0 - P_CLIP)
    return np.log(q) - np.log1p(-q)


def fit_platt(p: np.ndarray, y: np.ndarray, *, iterations: int = 100, tol: float = 1e-10) -> Calibration:
    """Maximum-likelihood ``scale``, ``bias`` of ``P(y=1) = sigmoid(scale * logit(p) + bias)``.

    Damped Newton on the two-parameter logistic log-likelihood (concave: one optimum), started
    at the identity. Refuses, in one line, inputs it cannot fit: no rows, one class only, lengths
    that differ or non-finite probabilities.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    y = np.asarray(y).reshape(-1).astype(np.float64)
    if len(p) != len(y):
        raise UserError(f"calibration: {len(p)} probabilities but {len(y)} labels")
    if len(p) == 0:
        raise UserError("calibration: no rows to fit on")
    if not np.isfinite(p).all():
        raise UserError("calibration: the probabilities contain NaN/inf")
    positives = int(y.sum())
    if positives == 0 or positives == len(y):
        raise UserError(f"calibration: needs rows of both outcomes (got {positives} positive of {len(y)}): "
                        f"fit on runs in which collisions happen and most vehicles do not collide")
    x = np.stack([logit(p), np.ones_like(p)], axis=1)

    def loglik(w: np.ndarray) -> float:
        z = x @ w
        return float(np.sum(y * z - np.logaddexp(0.0, z)))

    w = np.array([1.0, 0.0])
    ll = loglik(w)
    for _ in range(iterations):
        q = 0.5 * (1.0 + np.tanh(0.5 * (x @ w)))  # sigmoid without overflow
        grad = x.T @ (y - q)
        hess = (x * (q * (1.0 - q))[:, None]).T @ x + 1e-9 * np.eye(2)  # the ridge only guards a singular H
        step = np.linalg.solve(hess, grad)
        # damped Newton: a full step can overshoot far from the optimum (the likelihood is concave,
        # so halving the step until it does not fall always ends)
        for _ in range(60):
            new = loglik(w + step)
            if new >= ll - 1e-12 * abs(ll):
                break
            step = step / 2.0
        w, ll = w + step, new
        if float(np.max(np.abs(step))) < tol:
            break
    if not np.isfinite(w).all():
        raise UserError("calibration: the fit diverged (the classes are perfectly separated by p?)")
    if w[0] <= 0:
        raise UserError(f"calibration: on these rows the risk falls as collisions come (scale {w[0]:.3g}); "
                        f"a calibration would invert the model's ranking")
    return Calibration(scale=float(w[0]), bias=float(w[1]))


def from_meta(meta: dict[str, Any]) -> Calibration:
    """A ``model.json``'s ``calibration`` block (identity when absent); a bad one is one UserError."""
    block = meta.get("calibration")
    if block is None:
        return IDENTITY
    if not isinstance(block, dict):
        raise UserError(f"model.json: calibration must be an object, got {block!r}")
    values = {}
    for key in ("scale", "bias"):
        v = block.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise UserError(f"model.json: calibration.{key} must be a finite number, got {v!r}")
        values[key] = float(v)
    if values["scale"] <= 0:
        raise UserError(f"model.json: calibration.scale must be > 0 (a map that keeps the order of risks), "
                        f"got {values['scale']}")
    return Calibration(**values)


def expected_calibration_error(labels: np.ndarray, p: np.ndarray, n_bins: int = N_BINS) -> float:
    """Positive-class ECE with ``n_bins`` equal-width bins ``[k/n, (k+1)/n)`` (the last one includes
    1): ``sum_k n_k/N * |mean(y in k) - mean(p in k)|``."""
    rel = reliability_diagram(labels, p, n_bins)
    n = sum(b["count"] for b in rel)
    if n == 0:
        return math.nan
    return float(sum(b["count"] / n * abs(b["frac_pos"] - b["mean_p"]) for b in rel if b["count"]))


def reliability_diagram(labels: np.ndarray, p: np.ndarray, n_bins: int = N_BINS) -> list[dict[str, float]]:
    """Per bin: edges, count, mean predicted probability and observed positive fraction (NaN if empty)."""
    y = np.asarray(labels, dtype=np.float64).reshape(-1)
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    idx = np.minimum((p * n_bins).astype(int), n_bins - 1)
    out = []
    for k in range(n_bins):
        sel = idx == k
        cnt = int(sel.sum())
        out.append({"lo": k / n_bins, "hi": (k + 1) / n_bins, "count": cnt,
                    "mean_p": float(p[sel].mean()) if cnt else math.nan,
                    "frac_pos": float(y[sel].mean()) if cnt else math.nan})
    return out
