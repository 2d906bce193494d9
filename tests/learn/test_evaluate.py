"""Metrics against values worked out by hand: ECE, MCC, Brier, mTTA and TTA at 80 % recall."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from risk_plugin.learn.evaluate import (
    compute_metrics,
    evaluate,
    expected_calibration_error,
    jsonable,
    reliability_diagram,
    time_to_accident,
)
from risk_plugin.model.dpm import DPM, ModelConfig
from tests.helpers import SyntheticWindows


def test_ece_by_hand() -> None:
    # one window per bin: ECE = mean |y - p| = (0.1 + 0.4 + 0.65 + 0.1) / 4
    assert expected_calibration_error(np.array([0, 0, 1, 1]), np.array([0.1, 0.4, 0.35, 0.9])) == \
        pytest.approx(0.3125)
    # shared bins: bin 1 {0.10, 0.12 | y 0, 1}, bin 13 {0.90, 0.91 | y 1, 0}, bin 7 {0.5 | y 1}
    y, p = np.array([0, 1, 1, 0, 1]), np.array([0.10, 0.12, 0.90, 0.91, 0.5])
    assert expected_calibration_error(y, p) == pytest.approx((2 * 0.39 + 2 * 0.405 + 0.5) / 5)
    rel = reliability_diagram(y, p)
    assert len(rel) == 15 and sum(b["count"] for b in rel) == 5
    assert rel[1]["count"] == 2 and rel[1]["mean_p"] == pytest.approx(0.11) and rel[1]["frac_pos"] == 0.5
    assert math.isnan(rel[0]["mean_p"])
    assert reliability_diagram(np.array([1]), np.array([1.0]))[14]["count"] == 1  # p = 1 is in the last bin
    assert expected_calibration_error(np.array([1, 0]), np.array([1.0, 0.0])) == 0.0


def test_classification_metrics_by_hand() -> None:
    y = np.array([1, 1, 0, 0])
    p = np.array([0.9, 0.4, 0.2, 0.1])
    m = compute_metrics(y, p)
    assert m["accuracy"] == 0.75
    assert m["mcc"] == pytest.approx(2 / math.sqrt(12))  # tp 1, fn 1, tn 2, fp 0
    assert m["brier"] == pytest.approx((0.01 + 0.36 + 0.04 + 0.01) / 4)
    assert m["auroc"] == 1.0 and m["average_precision"] == 1.0
    assert (m["tp"], m["fn"], m["tn"], m["fp"]) == (1, 1, 2, 0)
    one_class = compute_metrics(np.zeros(3), np.array([0.1, 0.2, 0.7]))
    assert math.isnan(one_class["auroc"]) and math.isnan(one_class["average_precision"])


def _tta_case() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    rows = [  # episode, label, time_to_event_s, p
        *[("A", 1, t, q) for t, q in zip([0.2, 0.15, 0.1, 0.05, 0.0], [0.3, 0.6, 0.4, 0.7, 0.8], strict=True)],
        *[("B", 1, t, q) for t, q in zip([0.1, 0.05, 0.0], [0.9, 0.9, 0.6], strict=True)],
        *[("C", 1, t, q) for t, q in zip([0.1, 0.05, 0.0], [0.45, 0.5, 0.4], strict=True)],
        *[("D", 0, t, 0.99) for t in (0.1, 0.05, 0.0)],
    ]
    ids = [r[0] for r in rows]
    return (np.array([r[1] for r in rows], float), np.array([r[3] for r in rows]), np.array([r[2] for r in rows]),
            ids)


def test_mtta_by_hand() -> None:
    y, p, tte, ids = _tta_case()
    order = np.random.default_rng(0).permutation(len(y))  # window order must not matter
    out = time_to_accident(y[order], p[order], tte[order], [ids[i] for i in order], threshold=0.5)
    # A stays >= 0.5 from t=0.05 (0.4 at 0.10 breaks it), B from 0.10, C is missed at the event
    assert out["mtta_s"] == pytest.approx((0.05 + 0.10) / 2)
    assert out["episode_recall"] == pytest.approx(2 / 3)
    assert out["collision_episodes"] == 3
    # 80 % recall of 3 episodes needs all 3: threshold = C's final 0.4; TTAs 0.15, 0.10, 0.10
    assert out["tta_r80_threshold"] == pytest.approx(0.4)
    assert out["tta_r80_s"] == pytest.approx((0.15 + 0.10 + 0.10) / 3)


def test_metrics_include_tta_and_are_jsonable() -> None:
    y, p, tte, ids = _tta_case()
    m = compute_metrics(y, p, time_to_event_s=tte, episode_ids=ids)
    assert m["mtta_s"] == pytest.approx(0.075)
    text = json.dumps(jsonable({**m, "x": float("nan"), "arr": np.float32(1.5)}), allow_nan=False)
    assert '"x": null' in text and '"arr": 1.5' in text


def test_evaluate_runs_on_a_dataset() -> None:
    ds = SyntheticWindows(episodes=4, windows_per_episode=3, seed=2)
    model = DPM(ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                            stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8))
    torch.manual_seed(0)
    det = evaluate(model, ds, n_samples=0, seed=0, batch_size=5)
    mc = evaluate(model, ds, n_samples=8, seed=0, batch_size=5)
    assert det["n"] == mc["n"] == 12 and det["mean_p_std"] == 0.0 and mc["mean_p_std"] > 0
    assert len(det["reliability"]) == 15
    assert jsonable(mc) == jsonable(evaluate(model, ds, n_samples=8, seed=0, batch_size=5))  # seeded
