"""RiskEstimate: summaries and the certain / uncertain / conflicting rule on hand-made pass samples."""
from __future__ import annotations

import numpy as np
import pytest

from risk_plugin.model.uncertainty import ModeRule, RiskEstimate, summarize, summarize_arrays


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
