"""Event-level warnings (decision.py) on small risk logs built by hand, scored by hand.

The log: rows every 0.5 s. Calm vehicles ``a`` and ``b`` are logged from 0 to 19.5 s (40 rows each);
``c`` collides at t = 10 and is logged from 0 to 10 s (21 rows): 101 rows per method, i.e.
101 * 0.5 s = 50.5 s of equipped driving, so one false onset is 1 / (101 * 0.5 / 3600) = 71.3 per hour.

DPM (p_mean): ``c`` 0.1 before 5 s, 0.4 from 5 s, 0.8 from 7 s (3 s before its collision); ``a`` 0.1
with one spike of 0.6 at 3 s; ``b`` 0.05.
SUMO's TTC (measure, s): ``c`` 1.0 s from 9 s on (flagged as served, 1.5 s), no encounter before;
``a`` optionally one 1.2 s reading at 12 s (flagged: a false onset); ``b`` no encounter (NaN).
"""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.decision import (
    check_baselines,
    decision_table,
    headline,
    method_score,
    method_tradeoff,
    truth_rows,
)
from risk_plugin.plugin.baselines import BASELINES

DT = 0.5
NAN = math.nan
ROWS = 101
ONE_PER_HOUR = 1.0 / (ROWS * DT / 3600.0)  # one false onset in the log, per equipped hour
TRUTH_COLUMNS = {"any": "time_to_collision_s", "rule": "time_to_rule_collision_s",
                 "sumo": "time_to_sumo_collision_s"}


def f32(x: float) -> float:
    """The value as the log keeps p_mean (float32), read back."""
    return float(np.float32(x))


def times(until: float) -> list[float]:
    return [i * DT for i in range(int(round(until / DT)) + 1)]


def vehicle(vid: str, method: str, ts: list[float], p_mean, *, measure=NAN, flagged=None,
            collision: dict[str, float | None] | None = None) -> dict[str, list]:
    """One vehicle's rows: ``p_mean`` and ``measure`` as a function of t (or a constant); ``collision``
    its collision time by each truth (``any``, ``rule``, ``sumo``; a missing truth: none)."""
    def per_row(v):
        return [float(v(t)) if callable(v) else float(v) for t in ts]

    p, m = per_row(p_mean), per_row(measure)
    flags = [bool(flagged(t)) for t in ts] if flagged is not None else [x >= 0.5 for x in p]
    out: dict[str, list] = {"time_s": list(ts), "vehicle_id": [vid] * len(ts), "method": [method] * len(ts),
                            "p_mean": p, "flagged": flags, "measure": m}
    collision = collision or {}
    for truth, column in TRUTH_COLUMNS.items():
        tc = collision.get(truth)
        out[column] = [tc - t if tc is not None and t <= tc + 1e-9 else NAN for t in ts]
    out["collided_later"] = [math.isfinite(x) for x in out["time_to_collision_s"]]
    return out


def table(*parts: dict[str, list]) -> pa.Table:
    cols = {k: sum((p[k] for p in parts), []) for k in parts[0]}
    types = {"time_s": pa.float64(), "vehicle_id": pa.string(), "method": pa.string(), "p_mean": pa.float32(),
             "flagged": pa.bool_(), "measure": pa.float64()}
    return pa.table({k: pa.array(v, types.get(k, pa.float64() if k != "collided_later" else pa.bool_()))
                     for k, v in cols.items()})


EVERY_TRUTH_AT_10 = {"any": 10.0, "rule": 10.0, "sumo": 10.0}


def dpm_rows() -> list[dict[str, list]]:
    calm = times(19.5)
    return [
        vehicle("a", "dpm", calm, lambda t: 0.6 if t == 3.0 else 0.1),
        vehicle("b", "dpm", calm, 0.05),
        vehicle("c", "dpm", times(10.0), lambda t: 0.8 if t >= 7.0 else 0.4 if t >= 5.0 else 0.1,
                collision=EVERY_TRUTH_AT_10),
    ]


def ttc_rows(*, false_spike: bool) -> list[dict[str, list]]:
    calm = times(19.5)

    def ttc_a(t):
        return 1.2 if false_spike and t == 12.0 else math.inf

    return [
        vehicle("a", "ttc", calm, 0.0, measure=ttc_a, flagged=lambda t: ttc_a(t) <= 1.5),
        vehicle("b", "ttc", calm, 0.0, measure=NAN, flagged=lambda t: False),
        vehicle("c", "ttc", times(10.0), 0.0, measure=lambda t: 1.0 if t >= 9.0 else math.inf,
                flagged=lambda t: t >= 9.0, collision=EVERY_TRUTH_AT_10),
    ]


def log(*, false_spike: bool = True) -> pa.Table:
    return table(*dpm_rows(), *ttc_rows(false_spike=false_spike))


def at(curve: list[dict], threshold: float) -> dict:
    (point,) = [c for c in curve if c["threshold"] == threshold]
    return point


def point(result: dict, budget: float) -> dict:
    (p,) = [p for p in result["operating_points"] if p["budget_per_hour"] == budget]
    return p


# -- one method's curve ---------------------------------------------------------------------------

def test_a_score_rising_3_s_before_the_collision_warns_it_3_s_ahead():
    d = decision_table(log(), eval_interval_s=DT, truth="rule")
    dpm = d["methods"]["dpm"]
    assert dpm["rows"] == ROWS and dpm["hours"] == pytest.approx(ROWS * DT / 3600)
    # threshold 0.6 (below c's 0.8 from 7 s, above its 0.4): c is first flagged at 7 s -> lead 10 - 7 = 3;
    # a's spike at 3 s is flagged too: one rising edge with no collision of a after it
    p = at(dpm["curve"], f32(0.6))
    assert (p["collisions"], p["warned"], p["warned_1s"], p["warned_2s"]) == (1, 1, 1, 1)
    assert p["mean_lead_s"] == pytest.approx(3.0) and p["median_lead_s"] == pytest.approx(3.0)
    assert p["share_warned_1s"] == 1.0
    assert p["false_onsets_per_hour"] == pytest.approx(ONE_PER_HOUR)
    assert p["false_onsets_per_hour"] == pytest.approx(71.287, abs=1e-3)  # 3600 / 50.5
    # threshold 0.8: the spike drops out, the warning stays
    p = at(dpm["curve"], f32(0.8))
    assert (p["warned"], p["mean_lead_s"], p["false_onsets_per_hour"]) == (1, pytest.approx(3.0), 0.0)
    # threshold 0.4: c from 5 s, the start of the 5 s horizon (its rising edge at ttc = 5 is no false one)
    p = at(dpm["curve"], f32(0.4))
    assert (p["warned"], p["mean_lead_s"], p["false_onsets_per_hour"]) == (1, pytest.approx(5.0),
                                                                          pytest.approx(ONE_PER_HOUR))
    # threshold 0.1: a, c flagged from their first row (c's at ttc 10 > 5: false), b not
    p = at(dpm["curve"], f32(0.1))
    assert p["false_onsets_per_hour"] == pytest.approx(2 * ONE_PER_HOUR)
    assert p["mean_lead_s"] == pytest.approx(5.0)  # its first flag within the horizon: t = 5
    # the lowest threshold flags every row: three false onsets, one per vehicle
    p = at(dpm["curve"], f32(0.05))
    assert p["false_onsets_per_hour"] == pytest.approx(3 * ONE_PER_HOUR)
    assert [c["threshold"] for c in dpm["curve"]] == [f32(x) for x in (0.05, 0.1, 0.4, 0.6, 0.8)]


def test_a_late_warning_counts_at_1_s_but_not_at_2_s():
    # TTC flags c from 9 s: lead 1.0, at least 1 s ahead but not 2 s
    d = decision_table(log(), eval_interval_s=DT, truth="rule")
    logged = d["methods"]["ttc"]["as_logged"]
    assert (logged["warned"], logged["warned_1s"], logged["warned_2s"]) == (1, 1, 0)
    assert logged["mean_lead_s"] == pytest.approx(1.0)
    assert logged["share_warned_2s"] == 0.0
    assert logged["false_onsets_per_hour"] == pytest.approx(ONE_PER_HOUR)  # a's 1.2 s reading at 12 s


def test_operating_points_keep_within_their_budget():
    d = decision_table(log(), eval_interval_s=DT, truth="rule")
    dpm = d["methods"]["dpm"]
    # 70 per hour is below one false onset (71.3): only 0.8 stays within, and still warns 3 s ahead
    p70 = point(dpm, 70)
    assert p70["threshold"] == f32(0.8)
    assert (p70["false_onsets_per_hour"], p70["warned_1s"], p70["mean_lead_s"]) == (0.0, 1, pytest.approx(3.0))
    assert point(dpm, 1)["threshold"] == f32(0.8)
    # 100 per hour allows the spike: 0.4 warns as many, earlier (5 s)
    p100 = point(dpm, 100)
    assert p100["threshold"] == f32(0.4) and p100["mean_lead_s"] == pytest.approx(5.0)
    for p in dpm["operating_points"]:
        assert p["false_onsets_per_hour"] <= p["budget_per_hour"] + 1e-9
    # TTC's threshold is drawn on -measure: -1.0 flags readings of at most 1.0 s (c's), not a's 1.2 s
    ttc = d["methods"]["ttc"]
    assert point(ttc, 1)["threshold"] == -1.0
    assert (point(ttc, 1)["warned"], point(ttc, 1)["false_onsets_per_hour"]) == (1, 0.0)
    assert point(ttc, 100)["threshold"] in (-1.0, -1.2)


def test_no_threshold_within_a_budget_warns_nothing():
    # every row flagged at every threshold: b's only value, 0.05, flags it from its first row
    rows = table(vehicle("b", "dpm", times(19.5), 0.05))
    r = method_tradeoff(rows, "dpm", eval_interval_s=DT, budgets=(1.0,))
    (p,) = r["operating_points"]
    assert p["threshold"] is None
    assert (p["warned"], p["false_onsets_per_hour"], p["collisions"]) == (0, 0.0, 0)
    # one false onset in 40 rows of 0.5 s: 3600 / 20 per hour
    assert r["curve"][0]["false_onsets_per_hour"] == pytest.approx(180.0)


def test_onsets_are_rising_edges_per_vehicle_whatever_the_row_order():
    # a flagged 2..3 s and again 6 s (two onsets), rows shuffled and b between them
    ts = times(9.5)
    a = vehicle("a", "dpm", ts, lambda t: 0.9 if 2.0 <= t <= 3.0 or t == 6.0 else 0.1)
    b = vehicle("b", "dpm", ts, 0.9)  # flagged all along: one onset
    rows = table(a, b)
    order = np.random.default_rng(0).permutation(rows.num_rows)
    r = method_tradeoff(rows.take(order), "dpm", eval_interval_s=DT)
    hours = 40 * DT / 3600
    assert at(r["curve"], f32(0.9))["false_onsets_per_hour"] == pytest.approx(3 / hours)


# -- the headline -------------------------------------------------------------------------------------

def test_headline_compares_the_dpm_at_ttcs_false_onset_rate():
    d = decision_table(log(false_spike=True), eval_interval_s=DT, truth="rule")
    h = d["headline"]
    # TTC as served: 1 false onset (71.3 / h), c warned 1 s ahead. Within 71.3 / h the DPM's best is
    # 0.4 (lead 5 s) over 0.6 and 0.8 (3 s): 4 s earlier
    assert h["reference"] == "ttc" and h["false_onsets_per_hour"] == pytest.approx(ONE_PER_HOUR)
    assert (h["collisions"], h["reference_warned"], h["reference_warned_1s"]) == (1, 1, 1)
    assert h["reference_mean_lead_s"] == pytest.approx(1.0)
    assert h["dpm"]["threshold"] == f32(0.4)
    assert h["dpm"]["mean_lead_s"] == pytest.approx(5.0)
    assert h["warned_ratio"] == 1.0 and h["lead_gain_s"] == pytest.approx(4.0)


def test_headline_with_a_ttc_that_never_warns_falsely():
    # TTC's rate is now 0: the DPM may not use the spike either, 0.8 (lead 3 s): 2 s earlier than TTC
    h = decision_table(log(false_spike=False), eval_interval_s=DT, truth="rule")["headline"]
    assert h["false_onsets_per_hour"] == 0.0
    assert h["dpm"]["threshold"] == f32(0.8)
    assert h["lead_gain_s"] == pytest.approx(2.0)


def test_no_headline_without_both_methods():
    d = decision_table(table(*dpm_rows()), eval_interval_s=DT, truth="rule")
    assert d["headline"] is None and list(d["methods"]) == ["dpm"]
    assert headline({}) is None
    assert list(decision_table(log(), eval_interval_s=DT, methods=["ttc"])["methods"]) == ["ttc"]


# -- the truths ----------------------------------------------------------------------------------------

def test_truth_rows_drop_vehicles_whose_only_contact_the_truth_does_not_count():
    calm = times(19.5)
    rows = table(
        *dpm_rows(),
        # x: a box-only crossing at 6 s (the rule counts it, SUMO never saw it)
        vehicle("x", "dpm", times(6.0), lambda t: 0.8 if t >= 4.0 else 0.1, collision={"any": 6.0, "rule": 6.0}),
        # t: a touch in a queue at 6 s (boxes only, and the rule does not count it)
        vehicle("t", "dpm", calm, 0.1, collision={"any": 6.0}),
    )
    def vids(tbl):
        return set(tbl.column("vehicle_id").to_pylist())

    assert vids(truth_rows(rows, "any")) == {"a", "b", "c", "x", "t"}
    assert vids(truth_rows(rows, "rule")) == {"a", "b", "c", "x"}
    assert vids(truth_rows(rows, "sumo")) == {"a", "b", "c"}
    # the kept rows carry the truth's collision times: under "rule", x collides at 6
    rule = truth_rows(rows, "rule")
    x = rule.filter(pc.equal(rule.column("vehicle_id"), "x"))
    np.testing.assert_allclose(x.column("time_to_collision_s").to_numpy(), [6.0 - t for t in times(6.0)])
    assert all(x.column("collided_later").to_pylist())
    # scored: 2 collisions by the rule (x warned 2 s ahead at 0.8), 1 by SUMO, 3 of any contact
    for truth, n in (("rule", 2), ("sumo", 1), ("any", 3)):
        p = at(decision_table(rows, eval_interval_s=DT, truth=truth)["methods"]["dpm"]["curve"], f32(0.8))
        assert p["collisions"] == n
    p = at(decision_table(rows, eval_interval_s=DT, truth="rule")["methods"]["dpm"]["curve"], f32(0.8))
    assert p["mean_lead_s"] == pytest.approx((3.0 + 2.0) / 2)


def test_a_vehicle_with_a_later_counted_collision_is_kept():
    # y touched at 3 s (any) and crossed at 8 s (rule and sumo): kept, its collision at 8
    y_rows = vehicle("y", "dpm", times(8.0), 0.1, collision={"any": 3.0, "rule": 8.0, "sumo": 8.0})
    rows = table(*dpm_rows(), y_rows)
    kept = truth_rows(rows, "sumo")
    y = kept.filter(pc.equal(kept.column("vehicle_id"), "y"))
    assert y.num_rows == 17
    assert y.column("time_to_collision_s").to_pylist()[0] == 8.0


def test_unknown_truth_and_a_log_without_the_truth_are_refused():
    with pytest.raises(UserError, match="nope"):
        truth_rows(log(), "nope")
    old = log().drop_columns(["time_to_rule_collision_s", "time_to_sumo_collision_s"])
    with pytest.raises(UserError, match="time_to_rule_collision_s"):
        decision_table(old, eval_interval_s=DT, truth="rule")
    assert decision_table(old, eval_interval_s=DT, truth="any")["methods"]["dpm"]["rows"] == ROWS


# -- baselines' orientation ---------------------------------------------------------------------------

def test_a_lower_ttc_is_more_critical():
    ttc = [3.0, 1.0, math.inf, NAN]  # s: 3 s, 1 s, no encounter (inf and NaN)
    rows = table(vehicle("c", "ttc", [0.0, 0.5, 1.0, 1.5], 0.3, measure=lambda t: ttc[int(t * 2)]))
    score = method_score(rows, "ttc")
    np.testing.assert_array_equal(score, [-3.0, -1.0, -np.inf, -np.inf])
    assert score[1] > score[0]  # 1 s to collision is more critical than 3 s
    np.testing.assert_array_equal(BASELINES["pet"].critical_score([0.5, math.inf]), [-0.5, -np.inf])


def test_a_higher_drac_is_more_critical():
    rows = table(vehicle("c", "drac", [0.0, 0.5, 1.0], 0.3, measure=lambda t: [2.0, 5.0, NAN][int(t * 2)]))
    np.testing.assert_array_equal(method_score(rows, "drac"), [2.0, 5.0, -np.inf])


def test_a_log_older_than_measure_is_scored_on_p_mean():
    rows = table(vehicle("c", "ttc", [0.0, 0.5], lambda t: 0.25 + t))
    np.testing.assert_allclose(method_score(rows.drop_columns(["measure"]), "ttc"), [0.25, 0.75])
    # a measure column of NaN only (no encounter ever logged) is one too
    np.testing.assert_allclose(method_score(rows, "ttc"), [0.25, 0.75])


def test_check_baselines():
    assert check_baselines(["ttc", "drac"]) == ("ttc", "drac")
    with pytest.raises(UserError, match="nope"):
        check_baselines(["ttc", "nope"])


# -- the brake rule -------------------------------------------------------------------------------

def test_brake_candidates_by_hand():
    from risk_plugin.judge.decision import brake_candidates, brake_candidates_markdown

    tb = log()
    tb = tb.append_column("p_q05", pa.array(np.asarray(tb.column("p_mean"), dtype=np.float64) / 2))
    got = brake_candidates(tb, eval_interval_s=DT, truth="rule", lead_s=1.0, statistics=("p_mean", "p_q05"),
                           thresholds=(0.3, 0.5, 0.9))
    # TTC brakes c 1 s ahead (flagged from 9 s) and a, which never collides, at its 12 s spike
    assert got["reference"] == {"rule": "ttc flag", "collisions": 1, "braked_in_time": 1, "braked_before": 1,
                                "median_lead_s": 1.0, "false_brakes": 1, "false_brakes_per_hour": round(ONE_PER_HOUR, 2)}
    rows = {r["rule"]: r for r in got["candidates"]}
    # p_mean >= 0.3 first meets c at 5 s (5 s ahead), >= 0.5 at 7 s (3 s); both brake a at its 3 s spike
    # of 0.6; p_q05 (half of p_mean here) >= 0.3 meets c at 7 s and a's spike (0.3)
    expect = {"p_mean >= 0.3": (1, 5.0, 1), "p_mean >= 0.5": (1, 3.0, 1), "p_mean >= 0.9": (0, None, 0),
              "p_q05 >= 0.3": (1, 3.0, 1), "p_q05 >= 0.5": (0, None, 0), "p_q05 >= 0.9": (0, None, 0)}
    # the served flag (p_mean >= 0.5 in this log) brakes c from 7 s and a at its spike; with TTC at or below
    # any S it is the same: TTC reaches c (9 s) after the flag has, and a's 1.2-s reading at 12 s after its spike
    from risk_plugin.judge.decision import UNION_TTC_S

    expect |= {"flag": (1, 3.0, 1)} | {f"flag or ttc <= {s:g} s": (1, 3.0, 1) for s in UNION_TTC_S}
    assert {k: (r["braked_in_time"], r["median_lead_s"], r["false_brakes"]) for k, r in rows.items()} == expect
    assert rows["flag or ttc <= 1.5 s"]["ttc_s"] == 1.5 and rows["flag"]["ttc_s"] is None
    # within TTC's one false brake (+10 %), every rule that brakes c in time ties: the first is taken
    assert got["chosen"]["rule"] == "p_mean >= 0.3"
    # a brake must come 4 s ahead: only p_mean >= 0.3 does; TTC does not
    late = brake_candidates(tb, eval_interval_s=DT, lead_s=4.0, statistics=("p_mean",), thresholds=(0.3, 0.5))
    # (the flag, 3 s ahead, alone or with TTC: not in time either)
    assert [r["braked_in_time"] for r in late["candidates"]] == [1, 0] + [0] * 9 and late["reference"]["braked_in_time"] == 0
    assert late["chosen"]["rule"] == "p_mean >= 0.3"
    # no false brake allowed (TTC's one removed): nothing that brakes c in time stays within the budget
    quiet = tb.filter(pc.invert(pc.and_(pc.equal(tb.column("method"), "ttc"), pc.equal(tb.column("vehicle_id"), "a"))))
    assert brake_candidates(quiet, eval_interval_s=DT, statistics=("p_mean",), thresholds=(0.3,))["chosen"] is None
    md = brake_candidates_markdown(got)
    assert "| p_mean >= 0.3 (chosen) | 1 | 1 | 1 | 5.0 | 1 |" in md and len(md.splitlines()) == 4 + 1 + 6 + 1 + 8
    with pytest.raises(UserError, match="no DPM rows"):
        brake_candidates(tb.filter(pc.equal(tb.column("method"), "ttc")), eval_interval_s=DT)


# -- the DPM's flag or TTC's warning ----------------------------------------------------------------

def union_log() -> pa.Table:
    """Two collisions at 10 s, each seen by one method. ``c``: the DPM 0.8 from 7 s (3 s ahead), TTC
    nothing; ``d``: the DPM 0.2 throughout, TTC 1.0 s from 9 s (1 s ahead, flagged as served). Calm:
    ``a`` DPM 0.3 and one TTC reading of 1.2 s at 12 s (flagged: a false onset); ``b`` DPM 0.25.
    122 rows per method: one false onset is 59.0 per hour."""
    calm, crash = times(19.5), times(10.0)
    ttc_a = lambda t: 1.2 if t == 12.0 else math.inf  # noqa: E731
    ttc_d = lambda t: 1.0 if t >= 9.0 else math.inf  # noqa: E731
    return table(
        vehicle("a", "dpm", calm, 0.3), vehicle("b", "dpm", calm, 0.25),
        vehicle("c", "dpm", crash, lambda t: 0.8 if t >= 7.0 else 0.1, collision=EVERY_TRUTH_AT_10),
        vehicle("d", "dpm", crash, 0.2, collision=EVERY_TRUTH_AT_10),
        vehicle("a", "ttc", calm, 0.0, measure=ttc_a, flagged=lambda t: ttc_a(t) <= 1.5),
        vehicle("b", "ttc", calm, 0.0, measure=NAN, flagged=lambda t: False),
        vehicle("c", "ttc", crash, 0.0, measure=math.inf, flagged=lambda t: False, collision=EVERY_TRUTH_AT_10),
        vehicle("d", "ttc", crash, 0.0, measure=ttc_d, flagged=lambda t: t >= 9.0, collision=EVERY_TRUTH_AT_10))


def test_the_dpm_or_ttc_warns_what_each_sees_alone():
    from risk_plugin.judge.decision import UNION, decision_markdown

    d = decision_table(union_log(), eval_interval_s=DT, truth="rule")
    one = 1.0 / (122 * DT / 3600.0)
    # alone, each warns one of the two within one false onset: TTC d (1 s ahead, a's reading false),
    # the DPM c at 0.8 (3 s ahead, none false); the DPM needs two false onsets (a, b) to reach d
    assert d["headline"]["reference_warned"] == 1 and d["headline"]["false_onsets_per_hour"] == pytest.approx(one)
    assert d["headline"]["dpm"]["warned"] == 1
    assert point(d["methods"]["dpm"], 1)["warned"] == 1
    # together: p >= 0.8 or TTC <= 1 s (a's 1.2 s is not) warns both with no false onset, leads 3 and 1 s
    p = point(d["methods"][UNION], 1)
    assert (p["threshold"], p["ttc_s"], p["warned"], p["warned_1s"]) == (f32(0.8), 1.0, 2, 2)
    assert p["false_onsets_per_hour"] == 0.0 and p["mean_lead_s"] == pytest.approx(2.0)
    h = d["headline_union"]
    assert h["method"] == UNION and h["dpm"]["warned"] == 2 and h["warned_ratio"] == 2.0
    assert h["lead_gain_s"] == pytest.approx(1.0)
    # as logged: the DPM's flag (p >= 0.5: c) or TTC's (d, and a's false reading)
    logged = d["methods"][UNION]["as_logged"]
    assert (logged["warned"], logged["false_onsets_per_hour"]) == (2, pytest.approx(one))
    md = decision_markdown(d)
    assert "| dpm_or_ttc | 0.0 (≤ 1) | p ≥ 0.8 or TTC ≤ 1 s | 2 / 2 | 2 |" in md
    assert "the DPM's flag or TTC's warning warns 2 of 2" in md
    # served as the DPM's flag or TTC <= 1 s (run --brake-or-ttc 1): a's 1.2 s is no longer a false onset
    served = decision_table(union_log(), eval_interval_s=DT, truth="rule", union_ttc_s=1.0)["methods"][UNION]
    assert (served["as_logged"]["warned"], served["as_logged"]["false_onsets_per_hour"]) == (2, 0.0)
    assert "| dpm_or_ttc | 0.0 (as served, TTC ≤ 1 s) | – | 2 / 2 |" in decision_markdown(
        decision_table(union_log(), eval_interval_s=DT, truth="rule", union_ttc_s=1.0))
    # without TTC in the log (or not asked for) there is no union
    assert UNION not in decision_table(table(*dpm_rows()), eval_interval_s=DT)["methods"]
    assert list(decision_table(union_log(), eval_interval_s=DT, methods=["dpm", "ttc"])["methods"]) == ["dpm", "ttc"]
