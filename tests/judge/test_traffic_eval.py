"""traffic-eval: the scores of a risk log worked out by hand (calm share flagged, mean p_std and
score_log's numbers per method), the report table, and a real evaluation on two small factory nets
that pools, splits seen/unseen junction types, resumes and refuses another config in its folder."""
from __future__ import annotations

import json
import math

import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.traffic_eval import THRESHOLDS, format_report, score_rows
from risk_plugin.plugin.risklog import COLUMNS, TRUTH_COLUMNS, RiskLog, read_log

# (vehicle, time) -> (p_mean, flagged, p_std) per method. Vehicle a collides at t = 4 s (a row after
# it, at t = 5, is no calm row: a is a colliding vehicle); b and c never collide.
DPM = {("a", 0): (0.3, False, 0.1), ("a", 1): (0.6, True, 0.2), ("a", 2): (0.8, True, 0.1),
       ("a", 3): (0.9, True, 0.2), ("a", 5): (0.05, False, 0.3),
       ("b", 0): (0.1, False, 0.05), ("b", 1): (0.2, False, 0.05), ("b", 2): (0.7, True, 0.05),
       ("b", 3): (0.1, False, 0.05),
       ("c", 0): (0.1, False, 0.0), ("c", 1): (0.1, False, 0.0), ("c", 2): (0.1, False, 0.0),
       ("c", 3): (0.1, False, 0.0)}
TTC = {("a", 0): (0.0, False), ("a", 1): (0.2, False), ("a", 2): (0.5, True), ("a", 3): (1.0, True),
       ("a", 5): (0.0, False),
       ("b", 0): (0.0, False), ("b", 1): (0.0, False), ("b", 2): (0.0, False), ("b", 3): (0.0, False),
       ("c", 0): (0.0, False), ("c", 1): (0.3, True), ("c", 2): (0.0, False), ("c", 3): (0.3, True)}


def _row(t, vid, method, p, flagged, p_std):
    return dict(time_s=float(t), vehicle_id=vid, method=method, p_mean=p, p_std=p_std, p_q05=p, p_q95=p,
                mode="certain", flagged=flagged, n_samples=10, latency_ms=1.0)


@pytest.fixture
def table(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet")
    for (vid, t) in sorted(DPM, key=lambda k: (k[1], k[0])):  # as a run logs: time-major, both methods
        log.append(**_row(t, vid, "dpm", *DPM[vid, t]))
        log.append(**_row(t, vid, "ttc", *TTC[vid, t], 0.0))
    tb = read_log(log.close({"a": 4.0}))
    assert tuple(tb.column_names) == COLUMNS + TRUTH_COLUMNS and tb.num_rows == 26
    return tb


def test_scores_by_hand(table):
    # every=2: one row stands for 0.1 s of equipped driving; 13 rows per method = 1.3 s
    hours = 13 * 0.1 / 3600
    got = score_rows(table, every=2)
    assert set(got) == {"dpm", "ttc"}
    # dpm: positives a@0..3 (ttc 4..1 s) p 0.3 0.6 0.8 0.9; negatives 0.05 0.1x6 0.2 0.7.
    # AUROC: 0.3 and 0.6 beat 8 of 9 negatives, 0.8 and 0.9 all 9 -> 34/36.
    # AP: ranked 0.9+ 0.8+ 0.7- 0.6+ 0.3+ -> (1 + 1 + 3/4 + 4/5) / 4.
    # a first flagged at t=1 -> lead 3 s; b's flag at t=2 is the one false flag.
    # calm rows: b and c (8), one flagged; mean p_std over all 13 dpm rows: (0.6 + 0.3 + 0.2) / 13.
    assert got["dpm"] == {
        "method": "dpm", "rows": 13, "positives": 4, "auroc": pytest.approx(34 / 36),
        "average_precision": pytest.approx((1 + 1 + 0.75 + 0.8) / 4), "collisions": 1, "warned_collisions": 1,
        "mean_lead_time_s": pytest.approx(3.0), "false_flags_per_hour": pytest.approx(1 / hours),
        "calm_rows": 8, "calm_flagged_share": 1 / 8, "mean_p_std": pytest.approx(1.1 / 13, rel=1e-6),
        # is p the chance it claims? 4 of 13 rows are followed by a collision within 5 s; the 13 p sum
        # to 4.15; squared errors 0.7² 0.4² 0.2² 0.1² (a, y 1) + 0.05² 0.1²x6 0.2² 0.7² (y 0) = 1.2925.
        # ECE, 15 bins: 0.05 and the six 0.1s (y 0) in two bins, each other p alone in its bin:
        # (0.05 + 6 x 0.1 + 0.2 + |0.3-1| + |0.6-1| + 0.7 + |0.8-1| + |0.9-1|) / 13 = 2.95 / 13
        "mean_p": pytest.approx(4.15 / 13, rel=1e-6), "positive_share": 4 / 13,
        "brier": pytest.approx(1.2925 / 13, rel=1e-6), "ece": pytest.approx(2.95 / 13, rel=1e-6)}
    # ttc: positives 0.0 0.2 0.5 1.0; negatives 0.0x7, 0.3x2. AUROC: 0.0 ties 7 (3.5), 0.2 beats 7,
    # 0.5 and 1.0 beat 9 -> 28.5/36. AP: thresholds 1.0 (P 1, R 1/4), 0.5 (1, 1/2), 0.3 (1/2, 1/2),
    # 0.2 (3/5, 3/4), 0.0 (4/13, 1). a first flagged at t=2 -> lead 2 s; c rises twice: 2 false flags,
    # and 2 of the 8 calm rows are flagged.
    assert got["ttc"] == {
        "method": "ttc", "rows": 13, "positives": 4, "auroc": pytest.approx(28.5 / 36),
        "average_precision": pytest.approx(0.25 + 0.25 + 0.25 * 3 / 5 + 0.25 * 4 / 13),
        "collisions": 1, "warned_collisions": 1, "mean_lead_time_s": pytest.approx(2.0),
        "false_flags_per_hour": pytest.approx(2 / hours), "calm_rows": 8, "calm_flagged_share": 2 / 8,
        "mean_p_std": 0.0}
    json.dumps(got, allow_nan=False)  # plain JSON values


def test_scores_without_calm_rows_or_positives(table):
    import pyarrow.compute as pc

    only_a = table.filter(pc.equal(table.column("vehicle_id"), "a"))
    got = score_rows(only_a, every=1)
    assert got["dpm"]["calm_rows"] == 0 and got["dpm"]["calm_flagged_share"] is None
    assert got["dpm"]["mean_p_std"] == pytest.approx(0.9 / 5, rel=1e-6)
    calm = table.filter(pc.not_equal(table.column("vehicle_id"), "a"))
    got = score_rows(calm, every=1)
    # one class only: no AUROC/AP (None, not NaN); the calm numbers are as before
    assert got["dpm"]["auroc"] is None and got["dpm"]["average_precision"] is None
    assert got["dpm"]["mean_lead_time_s"] is None and got["dpm"]["collisions"] == 0
    assert (got["dpm"]["calm_rows"], got["dpm"]["calm_flagged_share"]) == (8, 1 / 8)
    assert score_rows(table.slice(0, 0), every=1) == {}


def test_collision_sources_by_hand():
    from risk_plugin.judge.traffic_eval import collision_sources

    # a: SUMO reported it 0.5 s after the boxes touched (the same collision); b: 1.5 s after (later
    # than SUMO_MATCH_S: another event); c: SUMO never did
    summary = {"collisions": {"a": 10.0, "b": 20.0, "c": 30.0}, "sumo_collisions": {"a": 10.5, "b": 21.5}}
    assert collision_sources({"net": summary}) == {"net/a": "sumo", "net/b": "contact", "net/c": "contact"}
    assert collision_sources({"net": {"collisions": {}, "sumo_collisions": {}}}) == {}
    # a run from before the split, alone or beside one that recorded it: no split of part of the nets
    assert collision_sources({"net": {"collisions": {"a": 1.0}}}) is None
    assert collision_sources({"net": summary, "old": {"collisions": {"a": 1.0}}}) is None


def test_score_by_source_leaves_the_other_colliders_out(table):
    import pyarrow.compute as pc

    from risk_plugin.judge.traffic_eval import score_by_source

    calm = score_rows(table.filter(pc.not_equal(table.column("vehicle_id"), "a")), every=2)
    got = score_by_source(table, {"a": "sumo"}, every=2)
    # a (the one collider) is SUMO's: its kind scores as the whole table, the other kind as the calm
    # vehicles alone (no collision, the same 8 calm rows and 1 false flag)
    assert got == {"sumo": score_rows(table, every=2), "contact": calm}
    assert got["contact"]["dpm"]["collisions"] == 0 and got["contact"]["dpm"]["calm_rows"] == 8
    assert score_by_source(table, {"a": "contact"}, every=2) == {"sumo": calm, "contact": score_rows(table, every=2)}
    assert score_by_source(table, None, every=2) is None


def _s(method, auroc, ap, warned, coll, lead, ff, calm, pstd):
    return {"method": method, "auroc": auroc, "average_precision": ap, "warned_collisions": warned,
            "collisions": coll, "mean_lead_time_s": lead, "false_flags_per_hour": ff, "calm_flagged_share": calm,
            "mean_p_std": pstd}


def test_format_report_rows_and_dashes():
    report = {
        "nets": {
            "grid-0000": {"kind": "grid", "junction_type": "priority",
                          "scores": {"ttc": _s("ttc", 0.61234, 0.2, 1, 2, 0.5, 12.345, 0.01, 0.0),
                                     "dpm": _s("dpm", 0.9, 0.45678, 2, 2, 1.234, 3.0, 0.00123, 0.04567)}},
            "junction-0001": {"kind": "junction", "junction_type": "allway_stop",
                              "scores": {"dpm": _s("dpm", None, math.nan, 0, 0, None, 0.0, None, 0.1)}},
            "spider-0002": {"kind": "spider", "junction_type": "priority", "scores": {}},  # no rows at all
        },
        "pooled": {"dpm": _s("dpm", 0.8, 0.4, 2, 2, 1.234, 1.5, 0.0005, 0.07),
                   "ttc": _s("ttc", 0.6, 0.2, 1, 2, 0.5, 6.2, 0.01, 0.0)},
        "in_distribution": {"dpm": _s("dpm", 0.9, 0.45678, 2, 2, 1.234, 3.0, 0.00123, 0.04567)},
        "out_of_distribution": {},
    }
    assert format_report(report) == (
        "| net | kind | junction | method | AUROC | AP | warned / collisions | mean lead s | false flags / h "
        "| calm flagged | mean p_std |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
        "| grid-0000 | grid | priority | dpm | 0.900 | 0.457 | 2 / 2 | 1.23 | 3.0 | 0.0012 | 0.0457 |\n"
        "| grid-0000 | grid | priority | ttc | 0.612 | 0.200 | 1 / 2 | 0.50 | 12.3 | 0.0100 | 0.0000 |\n"
        "| junction-0001 | junction | allway_stop | dpm | – | – | 0 / 0 | – | 0.0 | – | 0.1000 |\n"
        "| **all held-out nets** |  |  | dpm | 0.800 | 0.400 | 2 / 2 | 1.23 | 1.5 | 0.0005 | 0.0700 |\n"
        "| **all held-out nets** |  |  | ttc | 0.600 | 0.200 | 1 / 2 | 0.50 | 6.2 | 0.0100 | 0.0000 |\n"
        "| seen junction types |  |  | dpm | 0.900 | 0.457 | 2 / 2 | 1.23 | 3.0 | 0.0012 | 0.0457 |\n")


# -- a real evaluation on two small factory nets -------------------------------------------------
def test_run_traffic_eval_pools_resumes_and_refuses_another_config(tmp_path, tiny_model_dir, one_torch_thread):
    from dataclasses import replace

    from risk_plugin.data.factory import FactoryConfig
    from risk_plugin.judge.traffic_eval import TrafficEvalConfig, run_traffic_eval
    from risk_plugin.plugin.config import PluginConfig

    # seed 1 plans junction-0000 with priority (a trained type) and junction-0001 with allway_stop (not)
    cfg = TrafficEvalConfig(model=str(tiny_model_dir), end_s=12.0, equip_probability=1.0,
                            factory=FactoryConfig(nets=2, seed=1, kinds=("junction",), insert_until_s=10.0),
                            plugin=PluginConfig(samples=2, every=2, baselines=("ttc",)))
    out = tmp_path / "eval"
    said: list[str] = []
    report = run_traffic_eval(cfg, out=out, log=said.append)
    nets = ["junction-0000", "junction-0001"]
    assert list(report["nets"]) == nets and report["rejected_nets"] == {}
    assert [(report["nets"][n]["junction_type"], report["nets"][n]["kind"]) for n in nets] == [
        ("priority", "junction"), ("allway_stop", "junction")]
    for n in nets:
        assert (out / "runs" / f"{n}.parquet").is_file() and (out / "runs" / f"{n}.json").is_file()
        summary = json.loads((out / "runs" / f"{n}.json").read_text())
        assert summary["simulated_s"] == pytest.approx(12.0) and summary["equipped_vehicles"] >= 1
        tb = read_log(out / "runs" / f"{n}.parquet")
        scores = report["nets"][n]["scores"]
        assert set(scores) == {"dpm", "ttc"} and scores["dpm"]["rows"] == scores["ttc"]["rows"] > 0
        assert scores["dpm"]["rows"] * 2 == tb.num_rows
        assert scores["dpm"]["collisions"] == len(summary["collisions"])
    # seen / unseen junction types: one net each, so each is that net's scores exactly
    assert report["in_distribution"] == report["nets"]["junction-0000"]["scores"]
    assert report["out_of_distribution"] == report["nets"]["junction-0001"]["scores"]
    # pooled: sums of the nets (vehicle ids are prefixed by net, so the same SUMO id on two nets is
    # two vehicles: false flags add up exactly), p_std averaged over rows
    per = [report["nets"][n]["scores"] for n in nets]
    for method in ("dpm", "ttc"):
        pooled, a, b = report["pooled"][method], per[0][method], per[1][method]
        for key in ("rows", "positives", "collisions", "warned_collisions", "calm_rows"):
            assert pooled[key] == a[key] + b[key], (method, key)
        assert pooled["false_flags_per_hour"] * pooled["rows"] == pytest.approx(
            a["false_flags_per_hour"] * a["rows"] + b["false_flags_per_hour"] * b["rows"])
        assert pooled["mean_p_std"] == pytest.approx(
            (a["mean_p_std"] * a["rows"] + b["mean_p_std"] * b["rows"]) / pooled["rows"], rel=1e-6)
    assert report["pooled"]["ttc"]["mean_p_std"] == 0.0
    # how far the pooled figures move over draws of the nets: drawing 2 of 2 with replacement gives
    # one net twice a quarter of the time each, so the central 90 % interval runs from the lower net's
    # own rate to the higher's
    for method in ("dpm", "ttc"):
        span = report["pooled_interval"][method]
        assert (span["level"], span["nets"]) == (0.9, 2)
        for key in ("false_flags_per_hour", "calm_flagged_share"):
            own = sorted(s[method][key] or 0.0 for s in per)
            assert span[key] == pytest.approx(own), (method, key)
    # what was written is what was returned
    assert json.loads((out / "traffic_eval.json").read_text()) == json.loads(json.dumps(report, default=str))
    md = (out / "traffic_eval.md").read_text()
    # header, 2 nets x 2 methods, pooled, seen, unseen; the intervals (blank, caption, blank, one per
    # method); the collisions by source (blank, caption, blank, header, 2 sources x 2 methods); then the
    # calibration table (blank, caption, blank, header and pooled / seen / unseen) and the threshold
    # table (blank, caption, blank, header)
    from risk_plugin.judge.traffic_eval import decision_lines

    assert md == format_report(report) and len(md.splitlines()) == (2 + 4 + 2 + 2 + 2 + 5 + 5 + 4 + 3 + 2 + 3 + 5
                                                                     + len(THRESHOLDS)
                                                                     + len("\n".join(decision_lines(report)).splitlines()))
    # the decision by each truth, the rule's first, for the DPM, the one baseline logged and either of them
    assert list(report["decision"]) == ["rule", "sumo", "any"]
    for truth, d in report["decision"].items():
        assert d["truth"] == truth and set(d["methods"]) == {"dpm", "ttc", "dpm_or_ttc"}
        assert d["headline_union"]["reference_warned"] == d["headline"]["reference_warned"]
    # every run recorded SUMO's own collisions: the two sources split the pooled collisions
    assert all("sumo_collisions" in report["nets"][n] for n in nets)
    by_source = report["by_collision_source"]
    for method in ("dpm", "ttc"):
        assert (by_source["sumo"][method]["collisions"] + by_source["contact"][method]["collisions"]
                == report["pooled"][method]["collisions"])
        assert by_source["sumo"][method]["calm_rows"] == report["pooled"][method]["calm_rows"]
    a, b = (report["nets"][n]["scores"]["dpm"] for n in nets)
    for key in ("mean_p", "positive_share", "brier"):  # row means: they pool weighted by rows
        assert report["pooled"]["dpm"][key] * report["pooled"]["dpm"]["rows"] == pytest.approx(
            a[key] * a["rows"] + b[key] * b["rows"], rel=1e-6)
    # the threshold table re-draws the DPM's flags: at the run's own threshold it equals the pooled score
    at_run = next(r for r in report["dpm_by_threshold"] if r["threshold"] == 0.5)
    assert at_run["false_flags_per_hour"] == report["pooled"]["dpm"]["false_flags_per_hour"]
    assert at_run["calm_flagged_share"] == report["pooled"]["dpm"]["calm_flagged_share"]
    shares = [r["calm_flagged_share"] for r in report["dpm_by_threshold"]]
    assert shares == sorted(shares, reverse=True)  # a higher threshold never flags more
    assert any(m.startswith("traffic-eval: junction-0000 (junction, priority,") for m in said)

    # a second call keeps both runs (no simulation: the run summaries stay byte for byte) and reports the same
    before = {n: (out / "runs" / f"{n}.json").read_bytes() for n in nets}
    mtimes = {n: (out / "runs" / f"{n}.parquet").stat().st_mtime_ns for n in nets}
    said.clear()
    again = run_traffic_eval(cfg, out=out, log=said.append)
    assert again == report
    assert [m for m in said if m.startswith("traffic-eval:")] == [f"traffic-eval: {n} kept" for n in nets]
    assert {n: (out / "runs" / f"{n}.json").read_bytes() for n in nets} == before
    assert {n: (out / "runs" / f"{n}.parquet").stat().st_mtime_ns for n in nets} == mtimes

    # another config into the same folder is refused before anything is touched
    sig = (out / "config.json").read_bytes()
    with pytest.raises(UserError, match=r"holds an evaluation with another config; use another --out$"):
        run_traffic_eval(replace(cfg, seed=1), out=out)
    assert (out / "config.json").read_bytes() == sig


def test_flag_scores_are_the_plugins_average_per_vehicle_by_hand():
    """Rows out of order and two vehicles interleaved: each vehicle's score is its own exponential
    average in time order (0.5 s apart and a 0.5/ln 2 s constant: half the new prediction)."""
    import pyarrow as pa

    from risk_plugin.judge.traffic_eval import flag_scores

    table = pa.table({"vehicle_id": ["a", "b", "a", "b", "a"], "time_s": [1.0, 0.0, 0.0, 0.5, 0.5],
                      "p_mean": pa.array([0.8, 0.6, 0.2, 0.0, 0.8], pa.float32())})
    tau = 0.5 / math.log(2.0)
    assert flag_scores(table, tau) == pytest.approx([0.65, 0.6, 0.2, 0.3, 0.5])
    assert flag_scores(table, 0.0) == pytest.approx([0.8, 0.6, 0.2, 0.0, 0.8])  # off: p_mean itself


def test_equip_vclass_of_an_evaluation_is_checked_and_absent_from_old_config_json(tmp_path):
    from risk_plugin.config import to_dict
    from risk_plugin.errors import FieldError
    from risk_plugin.judge.traffic_eval import TrafficEvalConfig
    from tests.helpers import one_line_error, run_cli

    assert "equip_vclasses" not in to_dict(TrafficEvalConfig())  # saved evaluations still resume
    assert TrafficEvalConfig(equip_vclasses=["bicycle"]).equip_vclasses == ("bicycle",)
    with pytest.raises(FieldError, match="TrafficEvalConfig.equip_vclasses has unknown vClass"):
        TrafficEvalConfig(equip_vclasses=("plane",))
    rc, _, err = run_cli(["traffic-eval", "--out", str(tmp_path / "e"), "--equip-vclass", "plane"])
    assert "--equip-vclass has unknown vClass(es) 'plane'" in one_line_error(rc, err)
    assert not (tmp_path / "e").exists()
