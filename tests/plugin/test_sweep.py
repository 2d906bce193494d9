"""Closed-loop sweep: the table adds up, a rerun does only what is missing, configs cannot mix."""
from __future__ import annotations

import pytest

from risk_plugin.errors import UserError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.sweep import SweepConfig, summary_table, sweep


def test_sweep_resumes_and_counts(tmp_path, tiny_model_dir):
    cfg = SweepConfig(scenarios=("headon_collision",), delays_s=(0.5,), seeds=(0,), model=str(tiny_model_dir),
                      plugin=PluginConfig(samples=4), variants=("none", "dpm"))
    out = tmp_path / "sweep"
    rows = sweep(cfg, out=out, workers=1, progress=False)
    assert len(rows) == 2
    assert all(r["collided"] for r in rows if r["variant"] == "none")  # head-on collisions always happen
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # a run cut by a kill leaves a partial last line: it is ignored and redone
    (out / "runs.jsonl").write_text(lines[0] + '\n{"scenario": "headon_col')
    again = sweep(cfg, out=out, workers=1, progress=False)
    assert again[0] == rows[0]  # kept as it was, not rerun
    fixed = (out / "runs.jsonl").read_text().splitlines()
    assert len(fixed) == 2 and fixed[0] == lines[0]  # the cut line was dropped and only that run redone

    def outcome(r):
        return {k: v for k, v in r.items() if k != "realtime_factor"}

    assert [outcome(r) for r in again] == [outcome(r) for r in rows]
    table = summary_table(again)
    line = next(t for t in table if t["scenario"] == "headon_collision")
    assert line["runs"] == 1 and line["collisions_none"] == 1
    assert line["false_brakes_dpm"] == 0  # every 'none' run collided, so no brake can be false
    with pytest.raises(UserError, match="another configuration"):
        sweep(SweepConfig(scenarios=("headon_miss",), model=str(tiny_model_dir)), out=out, workers=1, progress=False)
