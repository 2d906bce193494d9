"""Where a braking run's collisions went (report.collider_outcomes), worked out by hand, and
``report --without-reaction``: a braking sweep judged against another sweep's runs without reaction."""
from __future__ import annotations

import json

import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.report import brake_starts_of, closed_loop_table, collider_outcomes, outcomes_markdown


def test_every_collider_without_reaction_and_every_made_collision_by_hand():
    base = {"a": 10.0, "b": 20.0, "c": 30.0, "d": 40.0, "e": 50.0, "f": 60.0, "k": 90.0}
    here = {"c": 30.0, "d": 40.2, "e": 54.0, "g": 70.0, "h": 80.0, "k": 96.0}
    starts = {
        "a": [8.0],          # braked 2 s before its collision: avoided by its brake
        # b: never braked, and no collision either: its partner's brake moved it (avoided, not braked)
        "c": [1.0, 29.5],    # the brake 29 s before was for an earlier conflict; 0.5 s before: late
        "d": [38.5],         # 1.5 s before: in time, and still hit (0.2 s later)
        "e": [52.0],         # its collision came 4 s later than without reaction; this brake is 2 s after the
                             # earlier time, so it counts (within 5 s of it, before it collided here): late (-2 s)
        "f": [54.0],         # 6 s before: too long before to be for it; avoided all the same: not braked for it
        "g": [68.0],         # no collision without reaction, braked 2 s before this one: its brake put it there
        # h: no collision without reaction, never braked: run into by the traffic the brakes changed
        "k": [86.0],         # braked 4 s ahead, and collided 6 s after its time without reaction: hit later
    }
    contacts = [{"vehicle_id": "g", "other_id": "x", "time_s": 70.0, "source": "boxes", "kind": "crossing"},
                {"vehicle_id": "h", "other_id": "g", "time_s": 80.0, "source": "sumo", "kind": "rear_end"},
                {"vehicle_id": "h", "other_id": "y", "time_s": 95.0, "source": "boxes", "kind": "side_swipe"}]
    got = collider_outcomes(base, here, starts, contacts=contacts)
    assert {k: got[k] for k in ("avoided_braked", "avoided_unbraked", "still_later", "still_unbraked",
                                "still_braked_late", "still_braked_early", "made_braked", "made_unbraked")} == {
        "avoided_braked": 1, "avoided_unbraked": 2, "still_later": 1, "still_unbraked": 0, "still_braked_late": 2,
        "still_braked_early": 1, "made_braked": 1, "made_unbraked": 1}
    # g braked at 68 for its own; h's contact at its collision time is the rear-end into g, which had braked
    # 12 s before h's collision (not for it: more than 5 s), so h did not run into a braking vehicle
    assert got["made_kinds"] == {"crossing": 1, "rear_end": 1} and got["made_partner_braked"] == 0
    # the identities: here = still + made; avoided = base - here = avoided_* - made_*
    still = got["still_later"] + got["still_unbraked"] + got["still_braked_late"] + got["still_braked_early"]
    assert still + got["made_braked"] + got["made_unbraked"] == len(here)
    assert got["avoided_braked"] + got["avoided_unbraked"] - got["made_braked"] - got["made_unbraked"] == len(base) - len(here)
    # a follower that runs into a vehicle braking for it within 5 s: run into while braking
    near = collider_outcomes({}, {"h": 80.0}, {"g": [77.0]}, contacts=contacts)
    assert near["made_unbraked"] == 1 and near["made_partner_braked"] == 1
    # without contacts the kinds are unknown, not empty
    assert collider_outcomes(base, here, starts)["made_kinds"] is None


def test_a_still_collider_never_braked_before_it_collided_here():
    # braked only after its collision here (the brake came when it was already too late)
    got = collider_outcomes({"a": 10.0}, {"a": 10.1}, {"a": [10.3]})
    assert got["still_unbraked"] == 1 and got["still_braked_late"] == 0


def test_brake_starts_of_a_row_before_brake_starts_is_its_first_brake():
    assert brake_starts_of({"brakes": {"7": 3.5}}) == {"7": [3.5]}
    assert brake_starts_of({"brakes": {"7": 3.5}, "brake_starts": {"7": [3.5, 9.0]}}) == {"7": [3.5, 9.0]}


def _log(path, any_, rule):
    from risk_plugin.plugin.risklog import RiskLog

    lg = RiskLog(path)
    for t in (0.0, 0.5, 1.0, 1.5):
        for vid in "abc":
            lg.append(time_s=t, vehicle_id=vid, method="dpm", p_mean=0.1, p_std=0.0, p_q05=0.1, p_q95=0.1,
                      mode="certain", flagged=False, n_samples=2, latency_ms=1.0)
    lg.close(any_, truths={"rule": rule, "sumo": {}})


POINT = {"sumocfg": "x.sumocfg", "scale": 1.0, "equip_probability": 1.0, "seed": 0}
# the rest of a sweep row (plugin/sweep.run_traffic_point) that the results table reads
ROW = {"equipped": 3, "evaluations": 12, "simulated_s": 2.0, "wall_s": 1.0, "realtime_factor": 2.0,
       "eval_interval_s": 0.5, "scores": {}, "dpm_by_threshold": {}}


def test_closed_loop_table_carries_the_outcomes(tmp_path):
    _log(tmp_path / "none.parquet", {"a": 3.0, "b": 4.0}, {"a": 3.0, "b": 4.0})
    _log(tmp_path / "dpm.parquet", {"b": 4.0, "c": 5.0}, {"b": 4.0, "c": 5.0})
    none = {**POINT, "variant": "none", "flag_threshold": None, "brakes": {}, "log": "none.parquet"}
    dpm = {**POINT, "variant": "dpm", "flag_threshold": 0.1, "brakes": {"a": 1.0, "c": 4.0},
           "brake_starts": {"a": [1.0], "c": [4.0]}, "log": "dpm.parquet",
           "contacts": [{"vehicle_id": "c", "other_id": "b", "time_s": 5.0, "source": "boxes", "kind": "rear_end"}]}
    table = closed_loop_table(tmp_path, [none, dpm], eval_interval_s=0.5)
    line = next(t for t in table if t["variant"] == "dpm" and t["truth"] == "rule")
    # a braked 2 s ahead and avoided; b unbraked, still; c braked 1 s before a collision it had not had
    assert {k: line[k] for k in ("avoided_braked", "still_unbraked", "made_braked", "made_kinds",
                                 "made_partner_braked", "first_brakes_only", "collisions_avoided")} == {
        "avoided_braked": 1, "still_unbraked": 1, "made_braked": 1, "made_kinds": {"rear_end": 1},
        "made_partner_braked": 0, "first_brakes_only": False, "collisions_avoided": 0}
    assert next(t for t in table if t["variant"] == "none")["avoided_braked"] is None
    md = outcomes_markdown(table)
    assert "| dpm | 0.1 | rule | 2 | 1 | 0 | 0 | 1 | 0 | 0 | 1 | 0 | 0 | rear_end 1 | 2 | 0 |" in md
    assert "first brake only" not in md
    assert outcomes_markdown([t for t in table if t["variant"] == "none"]) == ""


def _sweep_dir(root, name, variants, rows, *, end_s=60.0):
    from risk_plugin.config import to_dict
    from risk_plugin.plugin.sweep import TrafficSweepConfig

    folder = root / name
    (folder / "logs").mkdir(parents=True)
    cfg = TrafficSweepConfig(sumocfgs=("x.sumocfg",), equip_probabilities=(1.0,), flag_thresholds=(0.1,),
                             variants=variants, end_s=end_s)
    (folder / "sweep.json").write_text(json.dumps(to_dict(cfg)))
    with open(folder / "runs.jsonl", "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    return folder


def test_report_without_reaction_judges_a_braking_sweep_run_apart(tmp_path):
    from risk_plugin.judge.report import sweep_report

    base = _sweep_dir(tmp_path, "base", ("none",), [{**POINT, **ROW, "variant": "none", "flag_threshold": None, "brakes": {},
                                                     "collisions": {"a": 3.0}, "log": "logs/none.parquet"}])
    _log(base / "logs" / "none.parquet", {"a": 3.0}, {"a": 3.0})
    brake = _sweep_dir(tmp_path, "brake", ("dpm",), [{**POINT, **ROW, "variant": "dpm", "flag_threshold": 0.1,
                                                      "brakes": {"a": 1.0}, "collisions": {}, "log": "logs/dpm.parquet"}])
    _log(brake / "logs" / "dpm.parquet", {}, {})
    alone = sweep_report(brake, figures=False)
    assert all(t["none_collisions"] is None for t in alone["closed_loop"])
    rep = sweep_report(brake, figures=False, without_reaction=base)
    line = next(t for t in rep["closed_loop"] if t["variant"] == "dpm" and t["truth"] == "rule")
    assert (line["none_collisions"], line["collisions_avoided"], line["avoided_braked"]) == (1, 1, 1)
    assert line["first_brakes_only"] is True  # these rows predate brake_starts
    with pytest.raises(UserError, match="has runs without reaction of its own"):
        sweep_report(base, figures=False, without_reaction=base)
    other = _sweep_dir(tmp_path, "other", ("none",), [], end_s=30.0)
    with pytest.raises(UserError, match="its end .* not the same traffic"):
        sweep_report(brake, figures=False, without_reaction=other)
    with pytest.raises(UserError, match="not a sweep folder"):
        sweep_report(brake, figures=False, without_reaction=tmp_path)


def test_report_without_reaction_on_the_command_line(tmp_path):
    from tests.helpers import one_line_error, run_cli

    base = _sweep_dir(tmp_path, "base", ("none",), [])
    rc, _, err = run_cli(["report", str(base / "runs.jsonl"), "--without-reaction", str(base)])
    assert "risk log" in one_line_error(rc, err)
    rc, _, err = run_cli(["report", str(base), "--without-reaction", str(tmp_path / "missing")])
    assert "not a sweep folder" in one_line_error(rc, err)
