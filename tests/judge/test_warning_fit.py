"""`risk-plugin warning-fit` (judge/warning_fit.py) on risk logs written by hand: each baseline's reading
put beside the DPM row of the same vehicle and time, the threshold chosen by hand-countable outcomes,
the head's rows in a log, a fit that learns to warn a collision SUMO's TTC sees coming, and the
one-line refusals (bad parameters, a missing --judge, --out onto the model itself).

The synthetic runs (:func:`_write_net`): rows every 0.5 s. Colliders ``c0``..``c3`` collide at
t = 10 s (every truth) and are logged from 0 to 10 s (21 rows); their TTC reads from 7 s (3 s ahead)
on, falling from 2.5 s to 0.2 s, their DRAC 3 m/s^2 from 8 s. Calm vehicles ``a0``..``a11`` are logged
from 0 to 19.5 s (40 rows), the DPM spiking to 0.9 on 5 % of their rows, TTC reading a harmless 5-8 s
on 20 %. ``o0`` touches another at 10 s in a way the rule and SUMO do not count: left out under
--truth rule. The DPM's own risk says nothing about the collisions.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.warning_fit import (
    choose_threshold,
    eval_logs,
    fit_warning_head,
    log_features,
    score_with_head,
    write_warning_model,
)
from risk_plugin.model import checkpoint
from risk_plugin.model.warning import BASE_WIDTH, FILE, WIDTH, WarningHead
from risk_plugin.plugin.risklog import RiskLog, _schema
from tests.helpers import one_line_error, run_cli

NAN, INF = math.nan, math.inf
DT = 0.5
T_COLL = 10.0
LN3 = math.log(3.0)
BASELINES = ("ttc", "drac", "pet", "ttc2d")
TRUTH_TIME = ("time_to_collision_s", "time_to_rule_collision_s", "time_to_sumo_collision_s")


# -- a risk log by hand -----------------------------------------------------------------------------
def _row(t: float, vid: str, method: str, *, p=(0.0, 0.0, 0.0, 0.0), measure=NAN, t_coll=None) -> dict:
    """One row; ``p`` = (p_mean, p_q05, p_q95, p_std); ``t_coll`` the collision time by every truth."""
    ttc = t_coll - t if t_coll is not None and t <= t_coll + 1e-9 else NAN
    return {"time_s": t, "vehicle_id": vid, "method": method, "p_mean": p[0], "p_std": p[3], "p_q05": p[1],
            "p_q95": p[2], "mode": "certain" if method == "dpm" else "baseline", "flagged": False, "n_samples": 10,
            "latency_ms": 1.0, "measure": measure, "collided_later": math.isfinite(ttc),
            **{c: ttc for c in TRUTH_TIME}}


def _table(rows: list[dict]) -> pa.Table:
    schema = _schema()
    for c in TRUTH_TIME:
        schema = schema.append(pa.field(c, pa.float64()))
    schema = schema.insert(12, pa.field("collided_later", pa.bool_()))
    return pa.table({f.name: pa.array([r[f.name] for r in rows], f.type) for f in schema}, schema=schema)


# vehicle c at 0, 0.5 and 1 s, vehicle a at 0.5 and 1 s: the DPM's risk and SUMO's readings
HAND_DPM = {("c", 0.0): (0.5, 0.5, 0.5, 0.0), ("c", 0.5): (0.5, 0.5, 0.5, 0.1), ("c", 1.0): (0.75, 0.25, 0.75, 0.05),
            ("a", 0.5): (0.25, 0.25, 0.25, 0.0), ("a", 1.0): (0.25, 0.25, 0.25, 0.0)}
HAND_READINGS = {  # ttc, drac, pet, ttc2d; NaN / inf: no encounter
    ("c", 0.0): (INF, NAN, NAN, NAN), ("c", 0.5): (3.0, 2.5, NAN, 4.0), ("c", 1.0): (1.0, NAN, 0.0, 1.5),
    ("a", 0.5): (9.0, NAN, NAN, NAN), ("a", 1.0): (4.0, 10.0, 1.0, NAN)}


def _hand_log(*, without: str | None = None) -> pa.Table:
    rows = []
    # the baselines first, in reverse, at times a little off the DPM's (as float sums are); and a reading
    # at a time with no DPM row, which goes nowhere
    for (vid, t), readings in reversed(HAND_READINGS.items()):
        for name, m in zip(BASELINES, readings, strict=True):
            if name != without:
                rows.append(_row(t + 3e-7, vid, name, measure=m, t_coll=2.0 if vid == "c" else None))
    if without != "ttc":
        rows.append(_row(1.5, "c", "ttc", measure=0.1, t_coll=2.0))
    for key in (("c", 1.0), ("a", 0.5), ("c", 0.0), ("a", 1.0), ("c", 0.5)):  # not in time order
        rows.append(_row(key[1], key[0], "dpm", p=HAND_DPM[key], t_coll=2.0 if key[0] == "c" else None))
    return _table(rows)


def test_log_features_puts_each_reading_beside_the_dpm_row_of_its_vehicle_and_time():
    dpm, x = log_features(_hand_log())
    keys = list(zip(dpm.column("vehicle_id").to_pylist(), dpm.column("time_s").to_pylist(), strict=True))
    assert keys == [("c", 1.0), ("a", 0.5), ("c", 0.0), ("a", 1.0), ("c", 0.5)]  # the log's DPM rows, its order
    assert x.shape == (5, WIDTH)
    at = {k: x[i] for i, k in enumerate(keys)}
    # c at 0.5 s: logit 0.5 = 0, 10 * 0.1; TTC 3 -> 1/4, DRAC 2.5 -> 0.5, no PET, 2-D TTC 4 -> 1/5
    c05 = [0, 0, 0, 1.0, 1, 0.25, 1, 0.5, 0, 0, 1, 0.2]
    # c at 1 s: logits ln3, -ln3, ln3, 10 * 0.05; TTC 1 -> 1/2, DRAC gone, PET 0 -> 1, 2-D TTC 1.5 -> 0.4
    c10 = [LN3, -LN3, LN3, 0.5, 1, 0.5, 0, 0, 1, 1.0, 1, 0.4]
    change = np.subtract(c10, c05)
    peak = np.max([np.zeros(BASE_WIDTH), c05, c10], axis=0)  # c at 0 s: all zero
    np.testing.assert_allclose(at["c", 1.0], [*c10, *change, *peak], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(at["c", 0.0], np.zeros(WIDTH), atol=1e-7)
    # a at 1 s: logit 0.25 = -ln3; TTC 4 -> 0.2, DRAC 10 -> 2, PET 1 -> 0.5; not c's readings of that time
    a05 = [-LN3, -LN3, -LN3, 0, 1, 0.1, 0, 0, 0, 0, 0, 0]
    a10 = [-LN3, -LN3, -LN3, 0, 1, 0.2, 1, 2.0, 1, 0.5, 0, 0]
    np.testing.assert_allclose(at["a", 1.0], [*a10, *np.subtract(a10, a05), *np.maximum(a05, a10)], rtol=1e-6,
                               atol=1e-7)


def test_a_log_without_one_of_the_readings_is_refused_in_one_line():
    for name in BASELINES:
        with pytest.raises(UserError, match=f"the risk log has no {name} readings.*default --baselines") as exc:
            log_features(_hand_log(without=name))
        assert "\n" not in str(exc.value)


COPIED = ("time_s", "vehicle_id", "mode", "n_samples", "latency_ms", "collided_later", *TRUTH_TIME)


def _with_gap(table: pa.Table, gaps: dict) -> pa.Table:
    """``table`` with a conflict_gap_s column (``gaps`` on the DPM rows by (vehicle, time), NaN elsewhere)."""
    keys = zip(table.column("vehicle_id").to_pylist(), table.column("time_s").to_pylist(),
               table.column("method").to_pylist(), strict=True)
    return table.append_column("conflict_gap_s", pa.array(
        [gaps[v, t] if m == "dpm" else NAN for v, t, m in keys], pa.float32()))


def test_log_features_reads_the_sensor_columns_of_the_dpm_rows_and_refuses_a_log_without_them():
    from risk_plugin.judge.warning_fit import log_features as features
    from risk_plugin.sim.frames import SENSOR_GROUPS

    # a one-column "group" for the hand log: the conflict gap alone (the rest of the group is refused below)
    gaps = {("c", 0.0): 4.0, ("c", 0.5): 2.0, ("c", 1.0): -0.5, ("a", 0.5): 10.0, ("a", 1.0): 10.0}
    table = _with_gap(_hand_log(), gaps)
    with pytest.raises(UserError, match="the risk log has no conflict_ego_time_s column: a warning head reading the "
                                        "conflict sensor") as exc:
        features(table, ["conflict"])
    assert "\n" not in str(exc.value)
    saved = SENSOR_GROUPS["conflict"]
    SENSOR_GROUPS["conflict"] = ("conflict_gap_s",)
    try:
        dpm, x = features(table, ["conflict"])
        keys = list(zip(dpm.column("vehicle_id").to_pylist(), dpm.column("time_s").to_pylist(), strict=True))
        w = BASE_WIDTH + 1
        assert x.shape == (5, 3 * w)
        at = {k: x[i] for i, k in enumerate(keys)}
        # c at 1 s: the gap -0.5 is read as +0.5 (negated), its change +2.5, its maximum over 4, 2, -0.5 the -(-0.5)
        assert (at["c", 1.0][BASE_WIDTH], at["c", 1.0][w + BASE_WIDTH], at["c", 1.0][2 * w + BASE_WIDTH]) == (0.5, 2.5, 0.5)
        # the other columns are the head's without sensors
        _, plain = log_features(_hand_log())
        np.testing.assert_array_equal(np.delete(x, [BASE_WIDTH, w + BASE_WIDTH, 2 * w + BASE_WIDTH], axis=1), plain)
        gaps[("a", 0.5)] = NAN  # a DPM row without the reading: logged by a model without the sensor
        with pytest.raises(UserError, match="the risk log's dpm rows lack conflict readings"):
            features(_with_gap(_hand_log(), gaps), ["conflict"])
    finally:
        SENSOR_GROUPS["conflict"] = saved


def _same(a: pa.Table, b: pa.Table) -> None:
    """The same columns and values, NaN equal to NaN."""
    assert a.schema == b.schema and a.num_rows == b.num_rows
    for c in a.column_names:
        np.testing.assert_array_equal(a.column(c).to_numpy(zero_copy_only=False),
                                      b.column(c).to_numpy(zero_copy_only=False), err_msg=c)


def test_score_with_head_adds_one_warning_row_per_dpm_row_flagged_at_its_threshold():
    # one hidden unit on the TTC criticality: score = sigmoid(4 * (1 / (1 + TTC)) - 2), 0.5 at TTC 1 s
    w1 = np.zeros((1, WIDTH))
    w1[0, 5] = 1.0
    head = WarningHead(np.zeros(WIDTH), np.ones(WIDTH), w1, np.zeros(1), np.array([4.0]), -2.0, threshold=0.5,
                       block={})
    log = _hand_log()
    out = score_with_head(log, head)
    assert out.schema == log.schema and out.num_rows == log.num_rows + 5
    _same(out.slice(0, log.num_rows), log)  # the log's own rows as they were
    warn = out.slice(log.num_rows)
    assert warn.column("method").to_pylist() == ["warning"] * 5
    dpm = log.slice(log.num_rows - 5)
    _same(warn.select(list(COPIED)), dpm.select(list(COPIED)))
    # in the DPM rows' order: c 1 s (TTC 1), a 0.5 s (TTC 9), c 0 s (none), a 1 s (TTC 4), c 0.5 s (TTC 3)
    expected = [1 / (1 + math.exp(-(4 * crit - 2))) for crit in (0.5, 0.1, 0.0, 0.2, 0.25)]
    for c in ("p_mean", "p_q05", "p_q95"):
        np.testing.assert_allclose(warn.column(c).to_numpy(), expected, rtol=1e-6)
    assert warn.column("p_std").to_pylist() == [0.0] * 5
    assert np.isnan(warn.column("measure").to_numpy()).all()
    assert warn.column("flagged").to_pylist() == [True, False, False, False, False]  # 0.5 >= 0.5
    head.threshold = 0.2
    flagged = score_with_head(log, head).slice(log.num_rows).column("flagged").to_pylist()
    assert flagged == [True, False, False, True, True]  # 0.5, 0.31, 0.25 >= 0.2 > 0.18, 0.12


def test_score_with_head_on_a_log_of_a_run_that_served_the_head_keeps_one_warning_row_per_dpm_row():
    w1 = np.zeros((1, WIDTH))
    w1[0, 5] = 1.0
    head = WarningHead(np.zeros(WIDTH), np.ones(WIDTH), w1, np.zeros(1), np.array([4.0]), -2.0, threshold=0.5,
                       block={})
    served = score_with_head(_hand_log(), head)  # as the plugin logs a run with the head: 5 warning rows
    again = score_with_head(served, head)
    assert again.column("method").to_pylist().count("warning") == 5


# -- the threshold by hand --------------------------------------------------------------------------
def _timeline_table(vehicles: list[tuple[str, float, float | None]]) -> pa.Table:
    """(vehicle, last time, collision time or None) -> rows every 0.5 s from 0."""
    rows = {"vehicle_id": [], "time_s": [], "time_to_collision_s": []}
    for vid, end, t_coll in vehicles:
        for k in range(int(round(end / DT)) + 1):
            t = k * DT
            rows["vehicle_id"].append(vid)
            rows["time_s"].append(t)
            rows["time_to_collision_s"].append(t_coll - t if t_coll is not None else NAN)
    return pa.table(rows)


def _scores(table: pa.Table, by_vehicle: dict) -> np.ndarray:
    vids = table.column("vehicle_id").to_pylist()
    times = table.column("time_s").to_pylist()
    return np.array([by_vehicle.get(v, lambda t: 0.0)(t) for v, t in zip(vids, times, strict=True)])


def _threshold_example(*, calm_top: bool = False):
    """Two nets, 82 rows (41 s of driving: one false onset is 3600 / 41 = 87.8 per hour). Both nets have a
    vehicle ``c`` colliding at 5 s (the net's name tells them apart) and calm vehicles (``a``, ``e``).

    x/c: 0.9 from 3 s (2 s ahead); x/a: one 0.7 at 1 s (a false onset); x/e: 0 (or 0.95 at 0 and 0.5 s);
    y/c: 0.4 from 2 s (3 s ahead), 0.6 from 4.5 s (0.5 s ahead); y/a: one 0.5 at 6 s (a false onset)."""
    x = _timeline_table([("c", 5.0, 5.0), ("a", 9.5, None), ("e", 9.5, None)])
    y = _timeline_table([("c", 5.0, 5.0), ("a", 9.5, None)])
    sx = _scores(x, {"c": lambda t: 0.9 if t >= 3 else 0.0, "a": lambda t: 0.7 if t == 1 else 0.0,
                     **({"e": lambda t: 0.95 if t <= 0.5 else 0.0} if calm_top else {})})
    sy = _scores(y, {"c": lambda t: 0.6 if t >= 4.5 else 0.4 if t >= 2 else 0.0, "a": lambda t: 0.5 if t == 6 else 0.0})
    return [("x", x), ("y", y)], [sx, sy]


ONE_PER_HOUR = 3600 / (82 * DT)


@pytest.mark.parametrize("budget,threshold,in_time,warned,false_onsets,mean_lead", [
    (50.0, 0.9, 1, 1, 0, 2.0),  # no false onset allowed: only x/c, 2 s ahead
    (0.0, 0.9, 1, 1, 0, 2.0),
    (100.0, 0.6, 1, 2, 1, 1.25),  # one: 0.6 warns y/c too, 0.5 s ahead (0.7 costs the same onset, warns fewer)
    (200.0, 0.4, 2, 2, 2, 2.5),  # two: 0.4 warns y/c 3 s ahead
    (300.0, 0.4, 2, 2, 2, 2.5),  # three: 0 warns as many as 0.4, with three false onsets: 0.4
])
def test_choose_threshold_warns_the_most_collisions_in_time_within_the_budget(budget, threshold, in_time, warned,
                                                                             false_onsets, mean_lead):
    scored, scores = _threshold_example()
    p = choose_threshold(scored, scores, lead_s=1.0, budget_per_hour=budget, eval_interval_s=DT)
    assert p["threshold"] == threshold
    assert (p["warned_in_time"], p["warned"], p["collisions"]) == (in_time, warned, 2)
    assert p["false_onsets_per_hour"] == pytest.approx(false_onsets * ONE_PER_HOUR)
    assert p["mean_lead_s"] == pytest.approx(mean_lead)
    # the interval read from the logs: 0.5 s, the same point
    assert choose_threshold(scored, scores, lead_s=1.0, budget_per_hour=budget) == p


def test_choose_threshold_counts_in_time_against_its_lead():
    scored, scores = _threshold_example()
    # with a lead of 0.5 s, y/c's 0.5 s warning counts: one false onset warns both in time at 0.6
    p = choose_threshold(scored, scores, lead_s=0.5, budget_per_hour=100.0, eval_interval_s=DT)
    assert (p["threshold"], p["warned_in_time"]) == (0.6, 2)
    # with 2.5 s only y/c's 3 s warning counts
    p = choose_threshold(scored, scores, lead_s=2.5, budget_per_hour=200.0, eval_interval_s=DT)
    assert (p["threshold"], p["warned_in_time"], p["warned"]) == (0.4, 1, 2)


def test_no_threshold_within_the_budget_is_one_user_error():
    scored, scores = _threshold_example(calm_top=True)  # the top scores are a calm vehicle's
    with pytest.raises(UserError, match="no threshold keeps within 50 false onsets per hour"):
        choose_threshold(scored, scores, lead_s=1.0, budget_per_hour=50.0, eval_interval_s=DT)
    p = choose_threshold(scored, scores, lead_s=1.0, budget_per_hour=100.0, eval_interval_s=DT)
    assert (p["threshold"], p["warned_in_time"]) == (0.9, 1)  # x/e's onset is the one allowed


def test_choose_threshold_tries_the_highest_score():
    # x/c's single 0.9 at 3 s is the only row above x/a's 0.7: at 0.9 one collision is warned 2 s ahead with no
    # false onset, every lower threshold costs x/a's onset (87.8 per hour)
    scored, _ = _threshold_example()
    x = scored[0][1]
    sx = _scores(x, {"c": lambda t: 0.9 if t == 3 else 0.0, "a": lambda t: 0.7 if t == 1 else 0.0})
    p = choose_threshold(scored, [sx, np.zeros(scored[1][1].num_rows)], lead_s=1.0, budget_per_hour=50.0,
                         eval_interval_s=DT)
    assert (p["threshold"], p["warned_in_time"], p["false_onsets_per_hour"]) == (0.9, 1, 0.0)


# -- the synthetic runs and the fit -----------------------------------------------------------------
def _write_net(path, rng) -> None:
    log = RiskLog(path)
    vehicles = [(f"c{i}", "collider") for i in range(4)] + [(f"a{i}", "calm") for i in range(12)] + [("o0", "other")]
    every, counted = {}, {}
    for vid, kind in vehicles:
        end = 19.5 if kind == "calm" else T_COLL
        for k in range(int(round(end / DT)) + 1):
            t = k * DT
            p = 0.05 + 0.1 * rng.random()
            if kind == "calm" and rng.random() < 0.05:
                p = 0.9
            log.append(time_s=t, vehicle_id=vid, method="dpm", p_mean=p, p_std=0.02, p_q05=0.5 * p, p_q95=2 * p,
                       mode="certain", flagged=p >= 0.5, n_samples=10, latency_ms=1.0)
            if kind == "collider":
                ttc = max(T_COLL - t - 0.5, 0.2) if t >= T_COLL - 3 else INF
                drac = 3.0 if t >= T_COLL - 2 else NAN
            else:
                ttc = 5.0 + 3.0 * rng.random() if rng.random() < 0.2 else INF
                drac = NAN
            for name, m in (("ttc", ttc), ("drac", drac), ("pet", NAN), ("ttc2d", ttc)):
                log.append(time_s=t, vehicle_id=vid, method=name, p_mean=0.0, p_std=0.0, p_q05=0.0, p_q95=0.0,
                           mode="baseline", flagged=bool(m >= 4.0) if name == "drac" else bool(m <= 1.5),
                           n_samples=0, latency_ms=0.0, measure=m)
        if kind != "calm":
            every[vid] = T_COLL
        if kind == "collider":
            counted[vid] = T_COLL
    log.close(every, truths={"rule": counted, "sumo": counted})


def _eval_dir(root, *, sha: str = "abc", nets=("n0", "n1"), seed: int = 0, write_logs: bool = True):
    rng = np.random.default_rng(seed)
    (root / "runs").mkdir(parents=True)
    if write_logs:
        for n in nets:
            _write_net(root / "runs" / f"{n}.parquet", rng)
    (root / "traffic_eval.json").write_text(json.dumps({"nets": {n: {} for n in nets}, "model_weights_sha256": sha}))
    return root


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return _eval_dir(tmp_path_factory.mktemp("warning_fit") / "eval")


@pytest.fixture(scope="module")
def fitted(synthetic):
    messages = []
    head, point = fit_warning_head([synthetic], hidden=16, epochs=30, seed=0, log=messages.append)
    return head, point, messages


def test_eval_logs_reads_every_net_of_each_evaluation(synthetic):
    logs = eval_logs([synthetic])
    assert [name for name, _ in logs] == ["eval/n0", "eval/n1"]
    # 4 colliders and o0 of 21 rows, 12 calm vehicles of 40; the DPM and four baselines
    assert [t.num_rows for _, t in logs] == [5 * (5 * 21 + 12 * 40)] * 2


def test_the_fit_learns_to_warn_the_collisions_the_ttc_sees_coming(synthetic, fitted):
    head, point, messages = fitted
    # o0's rows are left out under the rule: 2 nets x (4 x 21 + 12 x 40); 8 colliders x 5 rows 1-3 s ahead
    assert messages == ["warning-fit: 1128 predictions of 2 nets, 40 of them 1-3 s before a rule collision"]
    # in sample: all 8 collisions warned at the TTC's first reading, 3 s ahead, with no false onset
    assert (point["collisions"], point["warned"], point["warned_in_time"], point["warned_1s"]) == (8, 8, 8, 8)
    assert point["false_onsets_per_hour"] == 0.0
    assert point["mean_lead_s"] == 3.0 and point["median_lead_s"] == 3.0
    assert head.threshold == point["threshold"] and 0.0 < head.threshold < 1.0
    assert head.block == {"eval_interval_s": DT, "truth": "rule", "lead_s": 1.0, "target_horizon_s": 3.0, "budget_per_hour": 10.0,
                          "sensors": [], "sensor_columns": [], "hidden": 16, "epochs": 30, "seed": 0, "rows": 1128, "nets": 2,
                          "fitted_on": [str(synthetic)], "in_sample": point}
    # the head ranks every row 1-3 s before a collision above every calm vehicle's row (the DPM's spikes
    # and the harmless TTC readings included): what it learned, not the threshold's luck
    for _, log in eval_logs([synthetic]):
        dpm, x = log_features(log)
        s = head.score(x)
        ttc = dpm.column("time_to_collision_s").to_numpy(zero_copy_only=False)
        vids = np.array(dpm.column("vehicle_id").to_pylist())
        ahead = (ttc >= 1.0) & (ttc <= 3.0) & (vids != "o0")
        calm = np.char.startswith(vids.astype(str), "a")
        assert ahead.sum() == 20 and calm.sum() == 480
        assert s[ahead].min() >= head.threshold > s[calm].max()


def test_the_fit_is_deterministic_for_a_seed(synthetic, fitted):
    head, point, _ = fitted
    again, point2 = fit_warning_head([synthetic], hidden=16, epochs=30, seed=0)
    np.testing.assert_array_equal(again.w1, head.w1)
    assert again.threshold == head.threshold and point2 == point


@pytest.mark.parametrize("kwargs,needle", [
    ({"lead_s": 3.0}, "need 0 <= --lead (3.0) < --target-horizon (3.0) <= the horizon (5.0 s)"),
    ({"lead_s": 2.0, "target_horizon_s": 1.5}, "need 0 <= --lead"),
    ({"lead_s": -0.5}, "need 0 <= --lead"),
    ({"target_horizon_s": 6.0}, "<= the horizon (5.0 s)"),
    ({"budget_per_hour": 0.0}, "--budget must be > 0 false onsets per hour, got 0.0"),
    ({"budget_per_hour": -1.0}, "--budget must be > 0"),
    ({"budget_per_hour": math.nan}, "--budget must be > 0"),
    ({"truth": "bogus"}, "unknown --truth 'bogus'"),
])
def test_bad_parameters_are_refused_before_any_log_is_read(tmp_path, kwargs, needle):
    with pytest.raises(UserError) as exc:
        fit_warning_head([tmp_path / "not-there"], **kwargs)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_runs_without_a_collision_or_nets_are_refused(tmp_path):
    with pytest.raises(UserError, match="no traffic_eval.json"):
        fit_warning_head([tmp_path / "not-there"])
    with pytest.raises(UserError, match="no nets in these evaluations"):
        fit_warning_head([_eval_dir(tmp_path / "empty", nets=(), write_logs=False)])
    calm = tmp_path / "calm"
    (calm / "runs").mkdir(parents=True)
    rows = [_row(k * DT, "a", m, p=(0.1, 0.05, 0.2, 0.01), measure=INF if m != "dpm" else NAN)
            for k in range(20) for m in ("dpm", *BASELINES)]
    import pyarrow.parquet as pq

    pq.write_table(_table(rows), calm / "runs" / "n.parquet")
    (calm / "traffic_eval.json").write_text(json.dumps({"nets": {"n": {}}, "model_weights_sha256": "abc"}))
    with pytest.raises(UserError, match="needs rows on both sides"):
        fit_warning_head([calm])


# -- the written model and the command --------------------------------------------------------------
def test_runs_at_two_prediction_intervals_are_refused_in_one_line(tmp_path, synthetic):
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    other = _eval_dir(tmp_path / "other", nets=("n0",))
    path = other / "runs" / "n0.parquet"
    table = read_log(path)
    import pyarrow.parquet as pq

    # every other prediction kept: the same runs at twice the interval
    k = pc.round(pc.divide(table.column("time_s"), DT)).cast("int64")
    pq.write_table(table.filter(pc.equal(pc.bit_wise_and(k, 1), 0)), path)
    with pytest.raises(UserError, match=rf"different intervals \({DT:g} s, {2 * DT:g} s\): fit the warning head on runs of one --every"):
        fit_warning_head([synthetic, other], hidden=4, epochs=1)


def test_write_warning_model_refuses_runs_of_other_weights_and_the_model_as_out(tmp_path, tiny_model_dir):
    other = _eval_dir(tmp_path / "other", sha="0" * 64, write_logs=False)
    with pytest.raises(UserError, match="ran other weights than"):
        write_warning_model(tiny_model_dir, [other], tmp_path / "out", command="x")
    with pytest.raises(UserError, match="is the model itself"):
        write_warning_model(tiny_model_dir, [other], tiny_model_dir, command="x")
    assert not (tmp_path / "out").exists() and not (tiny_model_dir / FILE).exists()


def test_the_command_with_a_missing_judge_dir_fails_before_the_fit(tmp_path, tiny_model_dir):
    # --evals is not there either: the --judge check comes first, before anything is read or fitted
    rc, out, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", str(tmp_path / "no-evals"),
                            "--out", str(tmp_path / "out"), "--judge", str(tmp_path / "no-judge")])
    line = one_line_error(rc, err)
    assert f"--judge {tmp_path / 'no-judge'}: no traffic_eval.json" in line and out == ""
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("sensors", [[], ["lidar"]])
def test_cv_with_one_evaluation_or_an_unknown_sensor_fails_before_the_fit(tmp_path, tiny_model_dir, synthetic, sensors):
    extra = ["--sensors", ",".join(sensors)] if sensors else ["--cv"]
    rc, out, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", str(synthetic),
                            "--out", str(tmp_path / "out"), *extra])
    line = one_line_error(rc, err)
    assert ("unknown sensor group 'lidar'" if sensors else "--cv needs at least two --evals") in line
    assert not (tmp_path / "out").exists()


def test_cross_validate_pools_each_evaluation_judged_by_the_head_of_the_others(tmp_path):
    from risk_plugin.judge.warning_fit import cross_validate, judge_head

    a = _eval_dir(tmp_path / "a", seed=1, nets=("n0",))
    b = _eval_dir(tmp_path / "b", seed=2, nets=("n0", "n1"))
    fit = {"hidden": 8, "epochs": 10, "seed": 0}
    cv = cross_validate([a, b], **fit)
    assert (cv["folds"], cv["nets"]) == (2, 3)
    # the same as judging a by the head fitted on b and b by the head fitted on a: served counts add up
    head_b, _ = fit_warning_head([b], **fit)
    head_a, _ = fit_warning_head([a], **fit)
    parts = [judge_head([a], head_b), judge_head([b], head_a)]
    for truth in ("rule", "sumo"):
        pooled = cv["decisions"][truth]["methods"]["warning"]["as_logged"]
        each = [p["decisions"][truth]["methods"]["warning"]["as_logged"] for p in parts]
        for k in ("collisions", "warned", "warned_1s", "warned_2s"):
            assert pooled[k] == sum(e[k] for e in each), (truth, k)
        assert pooled["collisions"] == 12  # four colliders a net
    assert cross_validate([a, b], **fit) == cv  # deterministic
    with pytest.raises(UserError, match="--cv needs at least two --evals"):
        cross_validate([a], **fit)


def test_the_command_with_cv_writes_the_out_of_sample_judgement(tmp_path, tiny_model_dir):
    sha = checkpoint.weights_sha256(tiny_model_dir)
    a = _eval_dir(tmp_path / "a", sha=sha, seed=1, nets=("n0",))
    b = _eval_dir(tmp_path / "b", sha=sha, seed=2, nets=("n0",))
    rc, stdout, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", f"{a},{b}",
                               "--out", str(tmp_path / "fitted"), "--cv", "--json"])
    assert rc == 0, err
    res = json.loads(stdout)
    assert (res["cv"]["folds"], res["cv"]["nets"]) == (2, 2)
    assert res["cv"]["decisions"]["rule"]["methods"]["warning"]["as_logged"]["collisions"] == 8
    assert "warning-fit --cv: " in err and "judged by the head of the other 1" in err
    text = (tmp_path / "fitted" / "warning_fit.md").read_text()
    assert "Cross-validated on the 2 nets of the fit's 2 evaluations" in text


def test_the_command_refuses_out_onto_the_model(tmp_path, tiny_model_dir, synthetic):
    before = sorted(p.name for p in tiny_model_dir.iterdir())
    rc, _, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", str(synthetic),
                          "--out", str(tiny_model_dir)])
    assert "is the model itself; write the fitted copy elsewhere" in one_line_error(rc, err)
    assert sorted(p.name for p in tiny_model_dir.iterdir()) == before
    rc, _, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", str(synthetic),
                          "--out", str(tmp_path / "out"), "--truth", "bogus"])
    assert "unknown --truth 'bogus'" in one_line_error(rc, err)


def test_the_command_writes_the_model_with_its_head_and_judges_it(tmp_path, tiny_model_dir):
    (tiny_model_dir / "MODEL_CARD.md").write_text("# Model card\n\nuntrained\n")
    ev = _eval_dir(tmp_path / "eval", sha=checkpoint.weights_sha256(tiny_model_dir), nets=("n0",))
    out = tmp_path / "fitted"
    rc, stdout, err = run_cli(["warning-fit", "--model", str(tiny_model_dir), "--evals", str(ev), "--out", str(out),
                               "--judge", str(ev), "--json"])
    assert rc == 0, err
    assert err.startswith("warning-fit: 564 predictions of 1 nets, 20 of them 1-3 s before a rule collision")
    res = json.loads(stdout)
    assert json.loads((out / "warning_fit.json").read_text()) == res
    assert "cv" not in res
    model, meta = checkpoint.load(out)
    assert model.warning is not None and model.warning.threshold == res["threshold"] == meta["warning"]["threshold"]
    assert meta["warning"]["calibration"] == {"scale": 1.0, "bias": 0.0} and meta["warning"]["rows"] == 564
    assert meta["warning"]["command"].startswith("risk-plugin warning-fit")
    assert checkpoint.weights_sha256(out) == checkpoint.weights_sha256(tiny_model_dir)  # the weights unchanged
    assert "## The warning head" in (out / "MODEL_CARD.md").read_text()
    # judged on the runs it was fitted on: the head's rows as logged do exactly what the in-sample point did
    point = res["in_sample"]
    served = res["judged"]["decisions"]["rule"]["methods"]["warning"]["as_logged"]
    assert (served["warned"], served["collisions"]) == (point["warned"], point["collisions"]) == (point["warned"], 4)
    assert served["false_onsets_per_hour"] == pytest.approx(point["false_onsets_per_hour"])
    assert served["warned_1s"] == point["warned_in_time"]
    assert res["judged"]["eval_interval_s"] == DT and res["judged"]["nets"] == 1
    # the head is served by default at the interval it was fitted at
    assert meta["warning"]["eval_interval_s"] == DT and meta["serving"]["every"] == round(DT / 0.05)
    # and the head in the written model scores the runs as the fitted one did
    dpm, x = log_features(eval_logs([ev])[0][1])
    flagged = score_with_head(eval_logs([ev])[0][1], model.warning).slice(5 * dpm.num_rows).column("flagged")
    assert flagged.to_pylist() == (model.warning.score(x) >= res["threshold"]).tolist()


def test_the_shipped_head_served_in_sumo_equals_its_offline_score(tmp_path):
    """The plugin's warning rows (real SUMO, the shipped model) are what score_with_head computes from
    the same log's DPM and baseline rows, and risk.flag follows the head's threshold."""
    import numpy as np
    import pyarrow.compute as pc

    from risk_plugin.judge.warning_fit import score_with_head
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import shipped_model_dir
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(cfg), model="traffic", end_s=20.0, log=str(log),
                  plugin=PluginConfig(samples=4, every=10), equip=EquipPolicy(probability=1.0, seed=0)))
    table = read_log(log)
    served = table.filter(pc.equal(table.column("method"), "warning"))
    dpm = table.filter(pc.equal(table.column("method"), "dpm"))
    assert served.num_rows == dpm.num_rows > 10
    head = load(shipped_model_dir())[0].warning
    offline = score_with_head(table, head)
    offline = offline.filter(pc.equal(offline.column("method"), "warning"))
    s, o = (np.asarray(t.column("p_mean")) for t in (served, offline))
    assert np.abs(s - o).max() < 1e-5
    assert np.array_equal(np.asarray(served.column("flagged")), o >= head.threshold)


def test_a_head_reading_the_sensors_served_in_sumo_equals_its_offline_score(tmp_path):
    """A head that reads the conflict and road sensors besides (random weights, saved into a copy of the
    shipped model): served in SUMO, its rows are what score_with_head computes from the run's log, whose
    dpm rows carry every sensor column of the prediction frame."""
    import pyarrow.compute as pc

    from risk_plugin.model.checkpoint import RESERVED, load, save
    from risk_plugin.model.shipped import shipped_model_dir
    from risk_plugin.model.warning import head_width
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS
    from risk_plugin.sim.equip import EquipPolicy
    from risk_plugin.sim.radar import RADAR_COLUMNS
    from risk_plugin.sim.road import ROAD_COLUMNS
    from tests.helpers import build_tiny_net

    model, meta = load(shipped_model_dir())
    from risk_plugin.sim.frames import sensor_group_columns

    columns = sensor_group_columns(["conflict", "road"])
    width = head_width(len(columns))
    rng = np.random.default_rng(0)
    # fitted-looking standardisation: the sensors' own scales, so the score moves with them
    head = WarningHead(mean=np.zeros(width), std=np.full(width, 3.0), w1=rng.normal(size=(8, width)),
                       b1=rng.normal(size=8), w2=rng.normal(size=8), b2=-1.0, threshold=0.5,
                       block={**model.warning.block, "sensors": ["conflict", "road"], "sensor_columns": list(columns)})
    copy = save(tmp_path / "model", model, {k: v for k, v in meta.items() if k not in RESERVED}, warning=head)
    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(cfg), model=str(copy), end_s=20.0, log=str(log),
                  plugin=PluginConfig(samples=4, every=10), equip=EquipPolicy(probability=1.0, seed=0)))
    table = read_log(log)
    for c in (*RADAR_COLUMNS, *ROAD_COLUMNS, *CONFLICT_COLUMNS):  # the model's sensors, on its dpm rows only
        assert c in table.column_names, c
    dpm = table.filter(pc.equal(table.column("method"), "dpm"))
    assert not np.isnan(np.asarray(dpm.column("conflict_gap_s"))).any()
    assert np.isnan(np.asarray(table.filter(pc.equal(table.column("method"), "ttc")).column("conflict_gap_s"))).all()
    assert len(set(np.asarray(dpm.column("junction_dist_m")).round(1))) > 5  # read as the vehicles drive
    served = table.filter(pc.equal(table.column("method"), "warning"))
    assert served.num_rows == dpm.num_rows > 10
    offline = score_with_head(table, load(copy)[0].warning)
    offline = offline.filter(pc.equal(offline.column("method"), "warning"))
    s, o = (np.asarray(t.column("p_mean")) for t in (served, offline))
    assert s.std() > 1e-3  # the score moves
    assert np.abs(s - o).max() < 1e-5
    assert np.array_equal(np.asarray(served.column("flagged")), o >= 0.5)


def test_a_head_reading_a_sensor_the_model_lacks_is_refused_in_one_line(tmp_path, tiny_model_dir):
    from risk_plugin.model.checkpoint import RESERVED, load, save
    from risk_plugin.model.warning import head_width
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy
    from tests.helpers import build_tiny_net

    model, meta = load(tiny_model_dir)  # senses no radar, road or conflicts
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS

    width = head_width(len(CONFLICT_COLUMNS))
    head = WarningHead(mean=np.zeros(width), std=np.ones(width), w1=np.zeros((2, width)), b1=np.zeros(2),
                       w2=np.zeros(2), b2=0.0, threshold=0.5,
                       block={"truth": "rule", "sensors": ["conflict"], "sensor_columns": list(CONFLICT_COLUMNS)})
    copy = save(tmp_path / "model", model, {k: v for k, v in meta.items() if k not in RESERVED}, warning=head)
    cfg = build_tiny_net(tmp_path / "net")
    with pytest.raises(UserError, match="the model's warning head reads the conflict sensor.s., which the model does "
                                        "not sense") as exc:
        run(RunConfig(sumocfg=str(cfg), model=str(copy), end_s=4.0, log=str(tmp_path / "r.parquet"),
                      plugin=PluginConfig(samples=2, every=10), equip=EquipPolicy(probability=1.0, seed=0)))
    assert "\n" not in str(exc.value)


def test_without_sumos_readings_or_with_another_flag_threshold_the_run_says_what_risk_flag_is(tmp_path):
    import pyarrow.compute as pc

    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy
    from tests.helpers import build_tiny_net

    cfg = build_tiny_net(tmp_path / "net")
    equip = EquipPolicy(probability=1.0, seed=0)
    log = tmp_path / "a.parquet"
    res = run(RunConfig(sumocfg=str(cfg), model="traffic", end_s=8.0, log=str(log), equip=equip,
                        plugin=PluginConfig(samples=2, every=10, ttc_baseline=False)))
    said = res.summary()["warnings"]
    assert any("risk.flag is the DPM's own (p >= 0.087276)" in w for w in said), said
    table = read_log(log)
    assert not pc.any(pc.equal(table.column("method"), "warning")).as_py()
    res = run(RunConfig(sumocfg=str(cfg), model="traffic", end_s=8.0, log=str(tmp_path / "b.parquet"), equip=equip,
                        plugin=PluginConfig(samples=2, every=10, flag_threshold=0.3)))
    assert any("--flag-threshold 0.3 sets only the DPM's own flag" in w for w in res.summary()["warnings"])
    res = run(RunConfig(sumocfg=str(cfg), model="traffic", end_s=8.0, log=str(tmp_path / "c.parquet"), equip=equip,
                        plugin=PluginConfig(samples=2, every=10)))
    assert not [w for w in res.summary()["warnings"] if "warning head" in w]
    # at another interval than the head's fit (0.5 s) the run says its flag is not the judged one
    res = run(RunConfig(sumocfg=str(cfg), model="traffic", end_s=8.0, log=str(tmp_path / "d.parquet"), equip=equip,
                        plugin=PluginConfig(samples=2, every=2)))
    assert [w for w in res.summary()["warnings"] if "warning head" in w] == [
        "the model's warning head was fitted on a prediction every 0.5 s; this run predicts every 0.1 s (--every 2): "
        "its risk.flag is not the one judged (--every 10 is)"]
