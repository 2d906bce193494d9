"""Summaries of MC-dropout pass probabilities: mean, spread, Gaussian fit and the paper's three modes.

The paper (Sec. "Prediction using Multiple Cameras", Discussion) reads the histogram of stochastic
forward passes as one of three kinds of output:

* ``certain``     — one narrow peak;
* ``uncertain``   — one wide peak;
* ``conflicting`` — bimodal, probability mass on both sides.

Rule (``ModeRule``, all thresholds configurable), checked in this order:

1. **conflicting** if a two-component 1-D Gaussian mixture describes the passes clearly better than
   one Gaussian *and* its components are far apart and both substantial:
   ``BIC_2 + bic_margin < BIC_1``, Ashman's ``D = sqrt(2)|mu1-mu2| / sqrt(s1^2+s2^2) >= min_ashman_d``
   (D > 2 is the usual "clean separation"; we require a bit more because a skewed or flat single
   peak can reach ~2.5-3), ``|mu1-mu2| >= min_gap`` (in probability units) and
   ``min(w1, w2) >= min_weight``;
2. **uncertain** if the pass standard deviation is ``>= uncertain_std``;
3. **certain** otherwise.

Speed: this runs for every equipped vehicle at every evaluated SUMO step, so the mixture is fitted
with a few vectorised EM iterations over all vehicles at once (numpy, no per-vehicle Python loop,
no scikit-learn estimator objects), started from the exact 1-D 2-means split (sort + prefix sums).
A few hundred vehicles x 1000 passes take milliseconds. The plugin asks only for the modes
(``fit_all=False``): the mixture is then fitted only where the rule could say "conflicting", which
an exact bound decides beforehand (see :func:`could_conflict`).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.special import expit

MODES = ("certain", "uncertain", "conflicting")


@dataclass(frozen=True)
class ModeRule:
    """Thresholds of the certain/uncertain/conflicting rule (see the module docstring)."""

    uncertain_std: float = 0.1
    min_gap: float = 0.2
    min_weight: float = 0.1
    min_ashman_d: float = 2.0
    max_valley: float = 0.5
    bic_margin: float = 10.0
    em_iterations: int = 25
    var_floor: float = 1e-6

    def __post_init__(self) -> None:
        if self.uncertain_std <= 0 or self.min_gap < 0 or not 0 <= self.min_weight < 0.5:
            raise ValueError("uncertain_std must be > 0, min_gap >= 0 and min_weight in [0, 0.5)")
        if self.em_iterations < 0 or self.var_floor <= 0:
            raise ValueError("em_iterations must be >= 0 and var_floor > 0")


@dataclass(frozen=True)
class RiskEstimate:
    """Summary of one vehicle's MC pass probabilities.

    ``p_std`` is the sample standard deviation (ddof=1); ``mu``/``sigma`` are the maximum-likelihood
    Gaussian fit of the paper's histograms (``scipy.stats.norm.fit``: mean and ddof=0 std).
    ``mixture`` is ``(w1, mu1, s1, w2, mu2, s2)`` of the two-component fit with ``mu1 <= mu2``.
    """

    p_mean: float
    p_std: float
    p_q05: float
    p_q95: float
    mu: float
    sigma: float
    mode: str
    n_samples: int
    ashman_d: float = 0.0
    mixture: tuple[float, float, float, float, float, float] = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_samples(cls, probs: np.ndarray, rule: ModeRule | None = None) -> RiskEstimate:
        """Summary of one vehicle's pass probabilities (1-D array)."""
        probs = np.asarray(probs, dtype=np.float64)
        if probs.ndim != 1:
            raise ValueError(f"expected a 1-D array of pass probabilities, got shape {probs.shape}")
        return summarize(probs[:, None], rule)[0]


def _two_means_split(sorted_x: np.ndarray) -> np.ndarray:
    """Index k (1..n-1) of the best split x[:k] | x[k:] of sorted rows: exact 1-D 2-means."""
    n = sorted_x.shape[1]
    csum = np.cumsum(sorted_x, axis=1)
    csq = np.cumsum(sorted_x ** 2, axis=1)
    k = np.arange(1, n)
    left_sum, left_sq = csum[:, :-1], csq[:, :-1]
    right_sum, right_sq = csum[:, -1:] - left_sum, csq[:, -1:] - left_sq
    sse = (left_sq - left_sum ** 2 / k) + (right_sq - right_sum ** 2 / (n - k))
    return np.argmin(sse, axis=1) + 1


def _gauss_logpdf(x: np.ndarray, mu: np.ndarray, var: np.ndarray) -> np.ndarray:
    return -0.5 * (np.log(2 * np.pi * var) + (x - mu) ** 2 / var)


_ROWWISE_MAX = 8  # up to this many rows, one row at a time is faster (numpy's per-call cost dominates)
_LOG_2PI = math.log(2.0 * math.pi)


def _fit_two_gaussians(x: np.ndarray, rule: ModeRule) -> tuple[np.ndarray, ...]:
    """EM for a 2-component 1-D mixture on each row of ``x`` [V, n] (rows sorted).

    Started from the exact 2-means split; returns weights, means, variances (each [V, 2],
    component 0 the lower mean) and the total log-likelihood [V].

    Each step needs only the responsibility-weighted moments ``sum r x^k`` (k = 0, 1, 2) of each
    component, and a component's ``log(w N(x | mu, var))`` is a quadratic in x: so one step is two
    small products with ``X = [1, x, x^2]``. Up to ``_ROWWISE_MAX`` rows (the plugin's usual case:
    a few vehicles a frame) each row runs with scalar bookkeeping; more rows run vectorised. Both
    are the same arithmetic and agree to rounding.
    """
    if len(x) <= _ROWWISE_MAX:
        rows = [_fit_row(row, rule) for row in x]
        w, mu, var, loglik = (np.array([r[i] for r in rows], dtype=np.float64) for i in range(4))
        w, mu, var = (a.reshape(len(x), 2) for a in (w, mu, var))
    else:
        w, mu, var, loglik = _fit_rows(x, rule)
    order = np.argsort(mu, axis=1)  # EM can swap the components' positions
    take = np.take_along_axis
    return take(w, order, 1), take(mu, order, 1), take(var, order, 1), loglik.reshape(len(x))


def _fit_rows(x: np.ndarray, rule: ModeRule) -> tuple[np.ndarray, ...]:
    v, n = x.shape
    split = _two_means_split(x)
    r1 = (np.arange(n)[None, :] >= split[:, None]).astype(np.float64)[:, :, None]  # [V, n, 1] upper part
    big_x = np.stack([np.ones_like(x), x, x * x], axis=1)  # [V, 3, n]
    total = big_x.sum(axis=2)  # [V, 3]
    for it in range(rule.em_iterations + 1):
        m1 = (big_x @ r1)[:, :, 0]  # M-step: moments of component 1, [V, 3]
        m = np.stack([total - m1, m1], axis=1)  # [V, 2 components, 3]
        n1 = np.clip(m1[:, 0], 1e-9, n - 1e-9)
        nk = np.stack([n - n1, n1], axis=1)
        mu = m[..., 1] / nk
        var = np.maximum(m[..., 2] / nk - mu * mu, rule.var_floor)
        iv = 1.0 / var
        coef = np.stack([np.log(nk / n) - 0.5 * (_LOG_2PI + np.log(var) + mu * mu * iv), mu * iv, -0.5 * iv], axis=2)
        if it < rule.em_iterations:  # E-step: r1 = sigmoid(log w1 N1 - log w0 N0)
            r1 = expit((coef[:, 1:2] - coef[:, 0:1]) @ big_x).transpose(0, 2, 1)
    log_wn = coef @ big_x  # [V, 2, n]
    return nk / n, mu, var, np.logaddexp(log_wn[:, 0], log_wn[:, 1]).sum(axis=1)


def _fit_row(x: np.ndarray, rule: ModeRule) -> tuple[list[float], list[float], list[float], float]:
    """:func:`_fit_rows` of one sorted row [n], with the per-component bookkeeping in Python floats."""
    n = x.shape[0]
    split = int(_two_means_split(x[None])[0])
    big_x = np.stack([np.ones(n), x, x * x])  # [3, n]
    t0, t1, t2 = big_x.sum(axis=1).tolist()
    r1 = (np.arange(n) >= split).astype(np.float64)
    floor = rule.var_floor
    for it in range(rule.em_iterations + 1):
        a0, a1, a2 = (big_x @ r1).tolist()
        n1 = min(max(a0, 1e-9), n - 1e-9)
        n0 = n - n1
        mu1, mu0 = a1 / n1, (t1 - a1) / n0
        v1, v0 = max(a2 / n1 - mu1 * mu1, floor), max((t2 - a2) / n0 - mu0 * mu0, floor)
        c1 = (math.log(n1 / n) - 0.5 * (_LOG_2PI + math.log(v1) + mu1 * mu1 / v1), mu1 / v1, -0.5 / v1)
        c0 = (math.log(n0 / n) - 0.5 * (_LOG_2PI + math.log(v0) + mu0 * mu0 / v0), mu0 / v0, -0.5 / v0)
        if it < rule.em_iterations:
            r1 = expit(np.array([c1[0] - c0[0], c1[1] - c0[1], c1[2] - c0[2]]) @ big_x)
    log_wn = np.array([c0, c1]) @ big_x
    return [n0 / n, n1 / n], [mu0, mu1], [v0, v1], float(np.logaddexp(log_wn[0], log_wn[1]).sum())


def _valley_ratio(x: np.ndarray, mu1: np.ndarray, mu2: np.ndarray) -> np.ndarray:
    """Empirical density in the middle third between the two means over the mean density at them.

    Near 1 for a flat or single wide peak (which a mixture can still split with a large D), near 0
    for two separated peaks: the histogram check that keeps "flat" out of "conflicting".
    """
    third = (mu2 - mu1)[:, None] / 3.0
    lo, hi = mu1[:, None], mu2[:, None]
    mid = ((x > lo + third) & (x < hi - third)).sum(axis=1)
    near = (np.abs(x - lo) < third / 2).sum(axis=1) + (np.abs(x - hi) < third / 2).sum(axis=1)
    return mid / np.maximum(near / 2.0, 1.0)


def could_conflict(sigma: np.ndarray, spread: np.ndarray, rule: ModeRule) -> np.ndarray:
    """Whether the two-Gaussian fit of a column could meet the "conflicting" rule at all.

    Exact necessary conditions, from the fit's own M-step (``n1 = sum r``, ``mu1`` the r-weighted
    mean, ``mu0`` the (1-r)-weighted one): the means are weighted averages of the passes, so
    ``gap <= max - min``; and the total sum of squares splits as ``n sigma^2 = sum r (x-mu1)^2 +
    sum (1-r)(x-mu0)^2 + n w0 w1 gap^2``, so ``gap <= sigma / sqrt(w0 w1)``. With ``gap >= min_gap``
    and ``min(w) >= min_weight`` (so ``w0 w1 >= m (1-m)``) a conflicting column needs
    ``max - min >= min_gap`` and ``sigma >= min_gap sqrt(m (1-m))``. ``sigma`` is the ddof=0 std;
    a relative slack of 1e-9 keeps rounding on the safe side.
    """
    m = rule.min_weight
    slack = 1.0 - 1e-9
    return (spread >= rule.min_gap * slack) & (sigma >= rule.min_gap * np.sqrt(m * (1.0 - m)) * slack)


def summarize_arrays(probs: np.ndarray, rule: ModeRule | None = None, *, fit_all: bool = True) -> dict[str, np.ndarray]:
    """Column-wise summaries of ``probs`` [n_samples, V] (the layout ``mc_predict`` returns).

    Returns arrays of length V: p_mean, p_std, p_q05, p_q95, mu, sigma, ashman_d, mode (str), and
    mixture [V, 6]. One call for all vehicles of a step.

    ``fit_all=False`` fits the mixture only on columns that :func:`could_conflict`; the others get
    ``ashman_d`` 0 and the one-Gaussian ``mixture`` (1, mean, sigma, 0, 0, 0). Every mode, mean,
    spread and quantile is the same as with ``fit_all=True``; it is what the plugin uses, since it
    logs the mode but not the mixture.
    """
    rule = rule or ModeRule()
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 1:
        raise ValueError(f"expected pass probabilities [n_samples, V], got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("pass probabilities contain NaN/inf")
    n, v = p.shape
    mean = p.mean(axis=0)
    sigma = p.std(axis=0)
    std = p.std(axis=0, ddof=1) if n > 1 else np.zeros(v)
    q05, q95 = np.quantile(p, [0.05, 0.95], axis=0)
    modes = np.where(std >= rule.uncertain_std, "uncertain", "certain").astype(object)
    d = np.zeros(v)
    mixture = np.zeros((v, 6))
    mixture[:, 0], mixture[:, 1], mixture[:, 2] = 1.0, mean, sigma
    fit = np.ones(v, dtype=bool) if fit_all else could_conflict(sigma, np.ptp(p, axis=0), rule)
    if n >= 4 and fit.any():
        x = np.sort(p[:, fit].T, axis=1)  # [V', n]; sorted rows for the 2-means start
        w, mu, var, ll2 = _fit_two_gaussians(x, rule)
        var1 = np.maximum(sigma[fit] ** 2, rule.var_floor)
        ll1 = _gauss_logpdf(x, mean[fit][:, None], var1[:, None]).sum(axis=1)
        bic1 = 2 * np.log(n) - 2 * ll1
        bic2 = 5 * np.log(n) - 2 * ll2
        gap = mu[:, 1] - mu[:, 0]
        d[fit] = np.sqrt(2.0) * gap / np.sqrt(var[:, 0] + var[:, 1])
        valley = _valley_ratio(x, mu[:, 0], mu[:, 1])
        conflicting = ((bic2 + rule.bic_margin < bic1) & (d[fit] >= rule.min_ashman_d) & (gap >= rule.min_gap)
                       & (w.min(axis=1) >= rule.min_weight) & (valley <= rule.max_valley))
        modes[np.flatnonzero(fit)[conflicting]] = "conflicting"
        mixture[fit] = np.stack([w[:, 0], mu[:, 0], np.sqrt(var[:, 0]), w[:, 1], mu[:, 1], np.sqrt(var[:, 1])],
                                axis=1)
    return {"p_mean": mean, "p_std": std, "p_q05": q05, "p_q95": q95, "mu": mean, "sigma": sigma,
            "ashman_d": d, "mode": modes, "mixture": mixture}


def summarize(probs: np.ndarray, rule: ModeRule | None = None, *, fit_all: bool = True) -> list[RiskEstimate]:
    """One ``RiskEstimate`` per column of ``probs`` [n_samples, V] (``fit_all``: see :func:`summarize_arrays`)."""
    a = summarize_arrays(probs, rule, fit_all=fit_all)
    n = int(np.asarray(probs).shape[0])
    return [RiskEstimate(p_mean=float(a["p_mean"][i]), p_std=float(a["p_std"][i]), p_q05=float(a["p_q05"][i]),
                         p_q95=float(a["p_q95"][i]), mu=float(a["mu"][i]), sigma=float(a["sigma"][i]),
                         mode=str(a["mode"][i]), n_samples=n, ashman_d=float(a["ashman_d"][i]),
                         mixture=tuple(float(m) for m in a["mixture"][i]))  # type: ignore[arg-type]
            for i in range(len(a["p_mean"]))]
