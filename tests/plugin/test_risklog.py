"""The risk log: streaming, ground truth at the end, scores worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from risk_plugin.plugin.risklog import RiskLog, read_log, score_log


def _row(t, vid, p, flagged, method="dpm"):
    return dict(time_s=t, vehicle_id=vid, method=method, p_mean=p, p_std=0.0, p_q05=p, p_q95=p, mode="certain",
                flagged=flagged, n_samples=10, latency_ms=1.0)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_ground_truth_filled_at_close(tmp_path, suffix):
    log = RiskLog(tmp_path / f"risk{suffix}", flush_rows=2)  # several row groups
    for t in (1.0, 2.0, 3.0, 4.0):
        log.append(**_row(t, "a", 0.1 * t, t >= 3.0))
        log.append(**_row(t, "b", 0.05, False))
    assert log.partial.exists()  # rows are on disk while the run goes on
    path = log.close({"a": 3.5})
    assert not log.partial.exists()
    t = read_log(path)
    rows = [r for r in t.to_pylist() if r["vehicle_id"] == "a"]
    assert [r["collided_later"] for r in rows] == [True, True, True, False]
    np.testing.assert_allclose([r["time_to_collision_s"] for r in rows[:3]], [2.5, 1.5, 0.5])
    assert rows[3]["time_to_collision_s"] is None or math.isnan(rows[3]["time_to_collision_s"])
    assert not any(r["collided_later"] for r in t.to_pylist() if r["vehicle_id"] == "b")


def test_scores_by_hand(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet")
    # vehicle a collides at t=10: flagged from t=7 (lead 3 s); vehicle b never collides, one false flag.
    for t in np.arange(0.0, 10.0, 1.0):
        log.append(**_row(float(t), "a", 0.9 if t >= 7 else 0.2, bool(t >= 7)))
        log.append(**_row(float(t), "b", 0.6 if t == 4 else 0.1, bool(t == 4)))
    table = read_log(log.close({"a": 10.0}))
    (s,) = score_log(table, eval_interval_s=1.0, horizon_s=5.0)
    # positives: a's rows with 0 < ttc <= 5 -> t = 5..9 (5 rows); a@5,6 have p 0.2 below b@4's 0.6
    assert s.positives == 5 and s.collisions == 1 and s.warned_collisions == 1
    assert s.mean_lead_time_s == pytest.approx(3.0)
    assert s.false_flags_per_hour == pytest.approx(1 / (20 / 3600))
    # ranking: 0.9 (x3, pos), 0.6 (neg), 0.2 (x7 a: 2 pos + 5 neg), 0.1 (x9 neg)
    assert 0.0 < s.average_precision < 1.0 and 0.5 < s.auroc < 1.0


def test_bad_log_name(tmp_path):
    with pytest.raises(ValueError, match=r"\.parquet or \.csv"):
        RiskLog(tmp_path / "risk.txt")
