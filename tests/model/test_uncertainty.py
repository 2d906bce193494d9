"""RiskEstimate: summaries and the certain / uncertain / conflicting rule on hand-made pass samples."""
from __future__ import annotations

import numpy as np
import pytest

from risk_plugin.model.uncertainty import ModeRule, RiskEstimate, could_conflict, summarize, summarize_arrays


def _rng() -> np.random.Generator:
    return np.random.default_rng(0)


def test_narrow_peak_is_certain() -> None:
    p = np.clip(_rng().normal(0.8, 0.02, 200), 0, 1)
    est = RiskEstimate.from_samples(p)
    assert est.mode == "certain"
    assert est.n_samples == 200
    assert est.p_mean == pytest.approx(p.mean())
    assert est.p_std == pytest.approx(p.std(ddof=1))
    assert est.sigma == pytest.approx(p.std())
    assert est.p_q05 == pytest.approx(np.quantile(p, 0.05)) and est.p_q95 == pytest.approx(np.quantile(p, 0.95))


def test_wide_single_peak_and_flat_are_uncertain() -> None:
    rng = _rng()
    for p in (rng.beta(3, 3, 200), rng.uniform(0, 1, 500)):
        est = RiskEstimate.from_samples(p)
        assert est.mode == "uncertain", est


def test_two_peaks_are_conflicting() -> None:
    rng = _rng()
    p = np.concatenate([rng.normal(0.1, 0.03, 100), rng.normal(0.9, 0.03, 100)]).clip(0, 1)
    est = RiskEstimate.from_samples(p)
    assert est.mode == "conflicting"
    w1, mu1, _, w2, mu2, _ = est.mixture
    assert mu1 == pytest.approx(0.1, abs=0.02) and mu2 == pytest.approx(0.9, abs=0.02)
    assert w1 == pytest.approx(0.5, abs=0.05) and w2 == pytest.approx(0.5, abs=0.05)
    assert est.ashman_d > 10
    # a small second peak (15 %) still counts; a 3 % blip does not
    unequal = np.concatenate([rng.normal(0.2, 0.05, 170), rng.normal(0.8, 0.05, 30)]).clip(0, 1)
    assert RiskEstimate.from_samples(unequal).mode == "conflicting"
    blip = np.concatenate([rng.normal(0.2, 0.02, 194), rng.normal(0.8, 0.02, 6)]).clip(0, 1)
    assert RiskEstimate.from_samples(blip).mode != "conflicting"


def test_thresholds_are_configurable() -> None:
    p = np.clip(_rng().normal(0.5, 0.05, 300), 0, 1)
    assert RiskEstimate.from_samples(p).mode == "certain"
    assert RiskEstimate.from_samples(p, ModeRule(uncertain_std=0.03)).mode == "uncertain"


def test_vectorised_over_vehicles_matches_one_by_one() -> None:
    rng = _rng()
    cols = [np.clip(rng.normal(0.8, 0.02, 100), 0, 1), rng.beta(3, 3, 100),
            np.concatenate([rng.normal(0.1, 0.03, 50), rng.normal(0.9, 0.03, 50)])]
    probs = np.stack(cols, axis=1)  # [n_samples, V], as mc_predict returns
    many = summarize(probs)
    assert [e.mode for e in many] == ["certain", "uncertain", "conflicting"]
    for col, est in zip(cols, many, strict=True):
        one = RiskEstimate.from_samples(col).to_dict()
        assert one.pop("mode") == est.mode
        for key, value in one.items():
            assert value == pytest.approx(getattr(est, key), rel=1e-9, abs=1e-12), key
    arrays = summarize_arrays(probs)
    assert arrays["p_mean"].shape == (3,) and list(arrays["mode"]) == ["certain", "uncertain", "conflicting"]


def test_degenerate_inputs() -> None:
    est = RiskEstimate.from_samples(np.full(50, 0.3))
    assert est.mode == "certain" and est.p_std == pytest.approx(0.0, abs=1e-12)
    one = RiskEstimate.from_samples(np.array([0.7]))
    assert one.mode == "certain" and one.p_mean == pytest.approx(0.7)
    with pytest.raises(ValueError, match="NaN"):
        RiskEstimate.from_samples(np.array([0.1, np.nan, 0.2]))
    assert set(est.to_dict()) >= {"p_mean", "p_std", "p_q05", "p_q95", "mu", "sigma", "mode", "n_samples"}


def test_could_conflict_bound_by_hand() -> None:
    # min_gap 0.2, min_weight 0.1: a conflicting column needs max - min >= 0.2 and
    # sigma >= 0.2 * sqrt(0.1 * 0.9) = 0.06.
    rule = ModeRule()
    got = could_conflict(np.array([0.0599, 0.06, 0.5, 0.5]), np.array([1.0, 0.2, 0.1999, 0.2]), rule)
    assert got.tolist() == [False, True, False, True]
    # the bound is tight: two point masses 0.2 apart with weights 0.1 / 0.9 have sigma = 0.2 * 0.3
    x = np.r_[np.full(10, 0.4), np.full(90, 0.6)]
    assert x.std() == pytest.approx(0.06, rel=1e-12) and could_conflict(np.array([x.std()]), np.array([np.ptp(x)]), rule)[0]
    assert summarize_arrays(x[:, None])["mode"][0] == "conflicting"


def test_mode_only_fit_gives_the_same_modes() -> None:
    rng = _rng()
    cols = [np.clip(rng.normal(rng.uniform(0, 1), rng.uniform(0.005, 0.2), 100), 0, 1) for _ in range(150)]
    for _ in range(150):  # two peaks, gaps and weights around the rule's thresholds
        k = int(rng.integers(5, 60))
        lo, gap = rng.uniform(0, 0.6), rng.uniform(0.1, 0.4)
        cols.append(np.clip(np.r_[rng.normal(lo, 0.01, k), rng.normal(lo + gap, 0.01, 100 - k)], 0, 1))
    cols += [np.r_[np.full(10, 0.4), np.full(90, 0.6)], np.full(100, 0.02)]
    probs = np.stack(cols, axis=1)
    full = summarize_arrays(probs)
    lean = summarize_arrays(probs, fit_all=False)
    assert list(lean["mode"]) == list(full["mode"])
    for key in ("p_mean", "p_std", "p_q05", "p_q95", "sigma"):
        np.testing.assert_array_equal(lean[key], full[key])
    skipped = ~could_conflict(full["sigma"], np.ptp(probs, axis=0), ModeRule())
    assert 50 < skipped.sum() < len(cols) - 50  # both paths are exercised
    assert "conflicting" in set(full["mode"][~skipped]) and "conflicting" not in set(full["mode"][skipped])
    assert (lean["ashman_d"][skipped] == 0).all() and (lean["mixture"][skipped, 0] == 1).all()
    np.testing.assert_array_equal(lean["mixture"][~skipped], full["mixture"][~skipped])


def _reference_em(x: np.ndarray, rule: ModeRule) -> tuple[np.ndarray, ...]:
    """The textbook EM (two-pass variances, separate log densities), one row at a time."""
    from scipy.special import expit

    from risk_plugin.model.uncertainty import _two_means_split

    n = len(x)
    r1 = (np.arange(n) >= _two_means_split(x[None])[0]).astype(float)
    for it in range(rule.em_iterations + 1):
        n1 = min(max(r1.sum(), 1e-9), n - 1e-9)
        n0 = n - n1
        mu1, mu0 = (r1 * x).sum() / n1, ((1 - r1) * x).sum() / n0
        v1 = max((r1 * (x - mu1) ** 2).sum() / n1, rule.var_floor)
        v0 = max(((1 - r1) * (x - mu0) ** 2).sum() / n0, rule.var_floor)
        l1 = np.log(n1 / n) - 0.5 * (np.log(2 * np.pi * v1) + (x - mu1) ** 2 / v1)
        l0 = np.log(n0 / n) - 0.5 * (np.log(2 * np.pi * v0) + (x - mu0) ** 2 / v0)
        if it < rule.em_iterations:
            r1 = expit(l1 - l0)
    return np.array([n0, n1]) / n, np.array([mu0, mu1]), np.array([v0, v1]), np.logaddexp(l0, l1).sum()


def test_mixture_fit_rowwise_and_vectorised_equal_the_textbook_em() -> None:
    from risk_plugin.model.uncertainty import _fit_row, _fit_rows

    rng = _rng()
    rule = ModeRule()
    x = np.sort(np.clip(np.r_[rng.normal(0.3, 0.05, (12, 60)).T, rng.normal(0.6, 0.1, (12, 40)).T].T, 0, 1), axis=1)
    x[0] = np.sort(rng.uniform(0, 1, 100))
    x[1] = np.sort(np.r_[np.full(50, 0.01), np.full(50, 0.99)])  # variances at the floor
    rows = _fit_rows(x, rule)
    for i, xi in enumerate(x):
        ref = _reference_em(xi, rule)
        one = _fit_row(xi, rule)
        for got_rows, got_one, want in zip(rows, one, ref, strict=True):
            np.testing.assert_allclose(np.asarray(got_rows)[i], want, rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(np.asarray(got_one), want, rtol=1e-8, atol=1e-12)
