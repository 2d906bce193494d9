"""``risk-plugin report``: a risk log's scores and trade-off, a sweep folder's table and figures, refusals."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from risk_plugin.judge.report import (
    eval_interval_s,
    read_sweep,
    results_markdown,
    results_table,
    scores_markdown,
    tradeoff,
    ttc_encoded,
)
from risk_plugin.judge.sweep_tables import markdown, summary_table
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.risklog import read_log, score_log
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.plugin.sweep import SweepConfig, sweep
from risk_plugin.sim.equip import EquipPolicy
from tests.helpers import COLLIDING_FLOWS, build_tiny_net, one_line_error, run_cli

ROOT = Path(__file__).resolve().parents[2]
PNG = b"\x89PNG\r\n\x1a\n"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def tiny_traffic(tmp_path):
    return build_tiny_net(tmp_path / "net", flows=COLLIDING_FLOWS)


@pytest.fixture
def risk_log(tmp_path, tiny_model_dir, tiny_traffic):
    """One 5 s run without reaction, every vehicle equipped and flagged (threshold 0)."""
    log = tmp_path / "logs" / "risk.parquet"
    res = run(RunConfig(sumocfg=str(tiny_traffic), model=str(tiny_model_dir), end_s=5.0, log=str(log),
                        plugin=PluginConfig(samples=2, flag_threshold=0.0, color_by_risk=False),
                        equip=EquipPolicy(probability=1.0, seed=0)))
    assert set(res.collisions) == {"m", "p"}
    return log


def _scores(path):
    return [s.as_dict() for s in score_log(read_log(path), eval_interval_s=0.05)]


def test_report_on_a_risk_log(tmp_path, risk_log):
    rc, out, err = run_cli(["report", str(risk_log), "--json"])
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["kind"] == "log" and rep["eval_interval_s"] == pytest.approx(0.05) and rep["equipped_vehicles"] == 3
    assert rep["scores"] == _scores(risk_log)
    dpm = next(s for s in rep["scores"] if s["method"] == "dpm")
    assert (dpm["collisions"], dpm["warned_collisions"]) == (2, 2)  # flagged from the first evaluation
    assert rep["figures"] == [str(risk_log.parent / "risk.tradeoff.png")]
    assert Path(rep["figures"][0]).read_bytes()[:8] == PNG
    # the same table in text, and the figure where --out says; a CSV log reads the same
    rc, out, err = run_cli(["report", str(risk_log), "--out", str(tmp_path / "figs")])
    assert rc == 0, err
    assert scores_markdown(rep["scores"]) in out and "3 equipped vehicles" in out
    assert (tmp_path / "figs" / "risk.tradeoff.png").read_bytes()[:8] == PNG
    import pyarrow.csv as pcsv

    csv = tmp_path / "risk.csv"
    pcsv.write_csv(read_log(risk_log), csv)
    rc, out, err = run_cli(["report", str(csv), "--json"])
    assert rc == 0, err
    for a, b in zip(json.loads(out)["scores"], rep["scores"], strict=True):
        assert a == {k: pytest.approx(v) if isinstance(v, float) else v for k, v in b.items()}


def test_tradeoff_worked_out_by_hand(risk_log):
    table = read_log(risk_log)
    assert ttc_encoded(table)  # flagged exactly when 1 - ttc / 3 >= 0.5
    curves = tradeoff([(table, 0.05)], dpm_marked=(0.0, 1.0), ttc_threshold_s=1.5)
    dpm = {p["threshold"]: p for p in curves["dpm"]["points"]}
    rows = sum(1 for m in table.column("method").to_pylist() if m == "dpm")
    hours = rows * 0.05 / 3600
    # threshold 0: every vehicle flagged from its first evaluation on: both colliders warned, q's flag false
    assert (dpm[0.0]["warned"], dpm[0.0]["collisions"], dpm[0.0]["share_warned"], dpm[0.0]["false_flags"]) == (2, 2, 1.0, 1)
    assert dpm[0.0]["false_flags_per_h"] == pytest.approx(1 / hours) and dpm[0.0]["marked"]
    # threshold 1: nothing is ever flagged
    assert (dpm[1.0]["warned"], dpm[1.0]["share_warned"], dpm[1.0]["false_flags"]) == (0, 0.0, 0)
    warned = [p["warned"] for p in curves["dpm"]["points"]]
    assert warned == sorted(warned, reverse=True)  # a higher threshold never warns of more
    assert curves["dpm"]["as_logged"]["warned"] == 2  # the log's own flags (threshold 0)
    # TTC thresholds in seconds, read back from the score; 1.5 s is the logged one
    ttc = curves["ttc"]["points"]
    assert [p["threshold"] for p in ttc] == [round(0.15 * k, 4) for k in range(1, 20)]
    own = next(p for p in ttc if p["marked"])
    assert own["threshold"] == 1.5 and {k: v for k, v in own.items() if k not in ("threshold", "marked")} == {
        k: v for k, v in curves["ttc"]["as_logged"].items() if k not in ("threshold", "marked")}
    warned = [p["warned"] for p in ttc]
    assert warned == sorted(warned)  # a longer TTC threshold never warns of fewer
    # a score that does not follow 1 - ttc / (2 threshold): the trade-off runs over the score itself
    assert tradeoff([(table, 0.05)], ttc_threshold_s=None)["ttc"]["axis"] == "TTC score threshold"


def test_evaluation_interval_is_read_from_the_log():
    import pyarrow as pa

    every_2 = pa.table({"time_s": [0.0, 0.1, 0.2, 0.05, 0.15, 0.3], "vehicle_id": ["a", "a", "a", "b", "b", "b"],
                        "method": ["dpm"] * 6})
    assert eval_interval_s(every_2) == pytest.approx(0.1)  # b's 0.15 s gap is a broken window, not the rate
    assert eval_interval_s(every_2.slice(0, 1)) == 0.05  # one row: the 20 Hz frame


def test_report_on_a_traffic_sweep_folder(tmp_path, tiny_model_dir, tiny_traffic):
    out = tmp_path / "sweep"
    rc, printed, err = run_cli(["sweep", "--out", str(out), "--sumocfg", str(tiny_traffic), "--seeds", "0",
                                "--variants", "none,dpm", "--flag-threshold", "0,1", "--equip-probability", "1",
                                "--end", "5", "--react-quantile", "0", "--samples", "2", "--model",
                                str(tiny_model_dir), "--no-progress"])
    assert rc == 0, err
    for f in ("tradeoff.png", "collisions_by_variant.png"):
        (out / f).unlink()
    rc, again, err = run_cli(["report", str(out)])
    assert rc == 0, err
    md = (out / "summary.md").read_text().strip()
    assert md in printed and md in again  # the same table as the sweep printed
    assert (out / "tradeoff.png").read_bytes()[:8] == PNG and (out / "collisions_by_variant.png").read_bytes()[:8] == PNG
    rc, js, err = run_cli(["report", str(out), "--json", "--out", str(tmp_path / "figs")])
    assert rc == 0, err
    rep = json.loads(js)
    _, rows = read_sweep(out)
    assert rep["kind"] == "sumocfg sweep" and rep["runs"] == 3 and rep["missing_runs"] == 0
    assert rep["table"] == results_table(rows) and md.startswith(results_markdown(rep["table"]).strip())
    # then the warning trade-off of the run without reaction, against the truth rule
    assert rep["decision"]["truth"] == "rule" and "Runs without reaction, pooled." in md
    assert set(rep["decision"]["methods"]) == {"dpm", "ttc", "drac", "pet", "ttc2d", "dpm_or_ttc"}
    # none at 0 and 1, dpm at 0 and 1: the none run is one run, its DPM flags rescored at each threshold
    assert [(t["variant"], t["flag_threshold"], t["runs"]) for t in rep["table"]] == [
        ("none", 0.0, 1), ("dpm", 0.0, 1), ("none", 1.0, 1), ("dpm", 1.0, 1)]
    none0, _, none1, _ = rep["table"]
    assert (none0["warned_dpm"], none1["warned_dpm"]) == (2, 0) and none0["collisions"] == none1["collisions"] == 2
    assert sorted(Path(f).parent.name for f in rep["figures"]) == ["figs", "figs"]
    # a missing log: the table stands (it is the rows'), the figure says what it lacks
    next((out / "logs").glob("*_none.parquet")).unlink()
    rc, js, err = run_cli(["report", str(out), "--json"])
    assert rc == 0, err
    rep2 = json.loads(js)
    assert rep2["table"] == rep["table"] and rep2["notes"] == ["1 risk log(s) of runs without reaction are missing"]


def test_report_on_a_scenario_sweep_folder(tmp_path, tiny_model_dir):
    cfg = SweepConfig(scenarios=("headon_collision",), delays_s=(0.5,), seeds=(0,), model=str(tiny_model_dir),
                      plugin=PluginConfig(samples=2), variants=("none",))
    out = tmp_path / "sweep"
    rows = sweep(cfg, out=out, workers=1, progress=False)
    rc, printed, err = run_cli(["report", str(out), "--json"])
    assert rc == 0, err
    rep = json.loads(printed)
    assert rep["kind"] == "scenario sweep" and rep["table"] == summary_table(rows)
    rc, text, _ = run_cli(["report", str(out)])
    assert markdown(summary_table(rows)) in text
    assert {Path(f).name for f in rep["figures"]} == {"tradeoff.png", "collisions_by_variant.png"}


def test_report_draws_without_pyplot(risk_log):
    code = ("import sys; from risk_plugin.judge.report import report; "
            f"report({str(risk_log)!r}); assert 'matplotlib.pyplot' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)


def test_report_refusals(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "garbage.parquet").write_bytes(b"not parquet at all")
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "other.parquet")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "sweep.json").write_text("{not json")
    cases = [
        ([str(tmp_path / "missing")], "not found"),
        ([str(tmp_path / "missing.parquet")], "risk log"),
        ([str(tmp_path / "empty")], "is neither a risk log nor a sweep folder"),
        ([str(tmp_path / "notes.txt")], "is neither a risk log"),
        ([str(tmp_path / "garbage.parquet")], "is not a readable risk log"),
        ([str(tmp_path / "other.parquet")], "is not a finished risk log: no column(s) time_s"),
        ([str(broken)], "is not a sweep configuration"),
        ([str(tmp_path / "other.parquet"), "--out", str(tmp_path / "notes.txt")], "exists and is not a directory"),
    ]
    for argv, line in cases:
        rc, _, err = run_cli(["report", *argv])
        assert line in one_line_error(rc, err), (argv, err)


def test_run_records_which_collisions_sumo_itself_reported(tmp_path, tiny_model_dir, tiny_traffic):
    """`sumo_collisions` holds exactly the equipped vehicles SUMO's own collision list named, at the
    step it named them (a SUMO-only run of the same scenario and seed), never before their first
    contact; traffic-eval's split reads them as SUMO-reported collisions."""
    from risk_plugin.judge.traffic_eval import collision_sources
    from risk_plugin.sim.session import SessionConfig, SumoSession

    res = run(RunConfig(sumocfg=str(tiny_traffic), model=str(tiny_model_dir), end_s=5.0, log=str(tmp_path / "r.parquet"),
                        plugin=PluginConfig(samples=2, color_by_risk=False), equip=EquipPolicy(probability=1.0, seed=0)))
    sumo_only: dict[str, float] = {}
    with SumoSession(SessionConfig(sumocfg=str(tiny_traffic), step_length_s=0.05, seed=0)) as s:
        while s.time_s < 5.0 - 1e-9:
            s.step()
            for pair in s.collisions():
                for vid in pair:
                    sumo_only.setdefault(vid, s.time_s)
    recorded = res.extra["sumo_collisions"]
    assert sumo_only and recorded == pytest.approx(sumo_only)
    assert all(recorded[v] >= res.collisions[v] - 1e-9 for v in recorded)
    assert res.summary()["sumo_collisions"] == recorded
    assert collision_sources({"net": res.summary()}) == {f"net/{v}": "sumo" for v in res.collisions}


def test_closed_loop_by_truth_worked_out_by_hand(tmp_path):
    from risk_plugin.judge.report import closed_loop_markdown, closed_loop_table
    from risk_plugin.plugin.risklog import RiskLog

    def log(name, any_, rule):
        lg = RiskLog(tmp_path / "logs" / name)
        for t in (0.0, 0.5, 1.0, 1.5):
            for vid in "abc":
                lg.append(time_s=t, vehicle_id=vid, method="dpm", p_mean=0.1, p_std=0.0, p_q05=0.1, p_q95=0.1,
                          mode="certain", flagged=False, n_samples=2, latency_ms=1.0)
        lg.close(any_, truths={"rule": rule, "sumo": {}})
        return f"logs/{name}"

    point = {"sumocfg": "x.sumocfg", "scale": 1.0, "equip_probability": 1.0, "seed": 0}
    # without reaction a and b collide (a by the rule too: b's contact is one the rule does not count);
    # braking on the DPM stops a (braked at 1.0 s, 2 s before its collision) and c (never collided)
    none = {**point, "variant": "none", "flag_threshold": None, "brakes": {},
            "log": log("none.parquet", {"a": 3.0, "b": 4.0}, {"a": 3.0})}
    dpm = {**point, "variant": "dpm", "flag_threshold": 0.1, "brakes": {"a": 1.0, "c": 2.0},
           "log": log("dpm.parquet", {"b": 4.0}, {})}
    table = closed_loop_table(tmp_path, [none, dpm], eval_interval_s=0.5)
    got = {(t["variant"], t["truth"]): t for t in table}
    assert [(t["variant"], t["truth"]) for t in table] == [("none", "rule"), ("none", "sumo"), ("none", "any"),
                                                           ("dpm", "rule"), ("dpm", "sumo"), ("dpm", "any")]
    hours = 12 * 0.5 / 3600  # 3 vehicles x 4 predictions, 0.5 s apart
    assert got["none", "any"]["collisions"] == 2 and got["none", "any"]["collisions_avoided"] is None
    assert {k: got["dpm", "any"][k] for k in ("collisions", "none_collisions", "collisions_avoided", "avoided_share",
                                               "brakes", "false_brakes", "braked_colliders", "median_brake_lead_s")} == {
        "collisions": 1, "none_collisions": 2, "collisions_avoided": 1, "avoided_share": 0.5, "brakes": 2,
        "false_brakes": 1, "braked_colliders": 1, "median_brake_lead_s": 2.0}
    assert got["dpm", "any"]["false_brakes_per_hour"] == pytest.approx(round(1 / hours, 2))
    assert (got["dpm", "rule"]["none_collisions"], got["dpm", "rule"]["avoided_share"], got["dpm", "rule"]["false_brakes"]) == (1, 1.0, 1)
    # SUMO reported nothing: nothing to avoid, and both brakes are false by its account
    assert (got["dpm", "sumo"]["none_collisions"], got["dpm", "sumo"]["avoided_share"], got["dpm", "sumo"]["false_brakes"],
            got["dpm", "sumo"]["median_brake_lead_s"]) == (0, None, 2, None)
    md = closed_loop_markdown(table)
    assert len(md.splitlines()) == 2 + 6 and "| dpm | 0.1 | any | 1 |" in md
