"""The ablation table: one model on the same traffic, each evaluation's inputs named by its --ablate."""
from __future__ import annotations

import json

import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.ablation import ablation_markdown, ablation_table
from risk_plugin.plugin.config import PluginConfig, resolve_for_model


def _report(ablate: list[str], *, auroc: float, warned_1s: int, seed: int = 30) -> dict:
    point = {"budget_per_hour": 10.0, "threshold": 0.1, "false_onsets_per_hour": 9.0, "collisions": 8, "warned": 6,
             "warned_1s": warned_1s, "warned_2s": 1, "mean_lead_s": 1.5, "median_lead_s": 1.0}
    decision = {"methods": {"dpm": {"operating_points": [point], "as_logged": {**point, "false_onsets_per_hour": 7.5}}},
                "headline": {"false_onsets_per_hour": 6.0, "reference_warned": 7, "reference_warned_1s": 5,
                             "reference_mean_lead_s": 1.25, "dpm": {**point, "warned": 5, "warned_1s": 2}}}
    return {"config": {"model": "traffic", "factory": {"seed": seed, "nets": 4, "junction_types": ["priority"]},
                       "equip_probability": 0.4, "end_s": 200.0, "seed": 0,
                       "plugin": {"samples": 30, "every": 10, "seed": 0, "flag_threshold": 0.087,
                                  "flag_time_constant_s": 0.0, **({"ablate": ablate} if ablate else {})}},
            "model_weights_sha256": "abc", "nets": {"a": {}, "b": {}},
            "pooled": {"dpm": {"auroc": auroc, "average_precision": 0.2, "calm_flagged_share": 0.003}},
            "decision": {"rule": decision, "sumo": decision}}


def _write(tmp_path, name: str, report: dict):
    d = tmp_path / name
    d.mkdir()
    (d / "traffic_eval.json").write_text(json.dumps(report))
    return d


def test_rows_follow_each_evaluations_ablate_and_read_its_figures(tmp_path):
    full = _write(tmp_path, "full", _report([], auroc=0.95, warned_1s=4))
    cams = _write(tmp_path, "cams", _report(["cameras"], auroc=0.90, warned_1s=3))
    res = ablation_table([full, cams])
    assert [r["label"] for r in res["rows"]] == ["all inputs", "without cameras"]
    row = res["rows"][1]["rule"]
    assert (row["auroc"], row["budget_warned_1s"], row["at_ttc_rate_warned"], row["at_ttc_rate_warned_1s"]) == (0.90, 3, 5, 2)
    assert row["as_served_false_onsets_per_hour"] == 7.5 and row["ttc_warned"] == 7
    text = ablation_markdown(res)
    assert "| without cameras | 0.900 | 0.200 | 5 (2) | 1.50 | 3 | 6, 7.5 | 0.30 % |" in text


def test_evaluations_of_other_traffic_or_twice_the_same_inputs_are_refused(tmp_path):
    full = _write(tmp_path, "full", _report([], auroc=0.95, warned_1s=4))
    other = _write(tmp_path, "other", _report(["radar"], auroc=0.9, warned_1s=4, seed=31))
    with pytest.raises(UserError, match="differ in factory"):
        ablation_table([full, other])
    again = _write(tmp_path, "again", _report([], auroc=0.9, warned_1s=4))
    with pytest.raises(UserError, match="both 'all inputs'"):
        ablation_table([full, again])
    with pytest.raises(UserError, match="no traffic_eval.json"):
        ablation_table([tmp_path / "missing"])


def test_the_plugin_refuses_an_ablation_the_model_cannot_take_before_sumo_starts():
    meta = {"cameras": ["dash"], "state_columns": ["speed_mps", "accel_mps2"]}
    assert resolve_for_model(PluginConfig(ablate=("ego", "ego", "dash")), meta).ablate == ("ego", "dash")
    with pytest.raises(UserError, match="reads no conflict columns"):
        resolve_for_model(PluginConfig(ablate=("conflict",)), meta)
    with pytest.raises(UserError, match="unknown --ablate"):
        resolve_for_model(PluginConfig(ablate=("left",)), meta)
