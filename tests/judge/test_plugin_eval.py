"""plugin_eval: the case list and the summary, checked on records worked out by hand."""
from __future__ import annotations

import pytest

from risk_plugin.cli.args import int_range
from risk_plugin.judge.plugin_eval import CROSSING_MISS_EXTRA_DELAY_S, cases, summarize
from risk_plugin.sim.scenarios import sample_params


def test_cases_per_seed():
    got = cases([7])
    assert len(got) == 2 * 2 + 3 + 1
    conflict = sample_params("from_right", delay_s=0.0, seed=7).conflict_delay_s
    assert ("from_right", conflict, 7, "collision") in got
    assert ("from_right", conflict + CROSSING_MISS_EXTRA_DELAY_S, 7, "miss") in got
    assert [c[1] for c in got if c[0] == "headon_miss"] == [0.0, 1.0, 2.0]
    assert list(int_range("101-104")) == [101, 102, 103, 104] and list(int_range("1,5")) == [1, 5]


def test_summary_means_by_model_scenario_and_outcome():
    base = {"model": "m", "scenario": "from_right", "share_before_horizon": 0.0, "share_after": 0.0}
    recs = [
        {**base, "collided": True, "share_all": 0.6, "share_last_5s": 0.9, "sustained_lead_s": 4.0},
        {**base, "collided": True, "share_all": 0.4, "share_last_5s": 0.7, "sustained_lead_s": None},
        {**base, "collided": False, "share_all": 0.1, "share_last_5s": 0.2},
    ]
    miss, hit = summarize(recs)  # sorted by (model, scenario, collided)
    assert hit["runs"] == 2 and hit["share_all"] == pytest.approx(0.5) and hit["share_last_5s"] == pytest.approx(0.8)
    assert hit["sustained_lead_s"] == pytest.approx(4.0) and hit["runs_without_sustained_flag"] == 1
    assert miss["runs"] == 1 and miss["share_all"] == pytest.approx(0.1) and "sustained_lead_s" not in miss
