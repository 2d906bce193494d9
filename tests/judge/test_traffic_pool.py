"""`risk-plugin traffic-pool` on traffic-eval directories written by hand: pooled figures worked out
by hand, the split by junction type, the card section, and the one-line refusals."""
from __future__ import annotations

import json

import pytest

from risk_plugin.errors import FieldError, UserError
from risk_plugin.judge.traffic_pool import TrafficPoolConfig, pool_traffic_evals
from risk_plugin.model.checkpoint import weights_sha256
from risk_plugin.plugin.risklog import RiskLog
from tests.helpers import one_line_error, run_cli

EVERY = 10  # one logged row stands for 0.5 s of driving
PLUGIN = {"every": EVERY, "samples": 30, "flag_threshold": 0.5, "flag_time_constant_s": 0.0, "ttc_threshold_s": 1.5}


def _net_log(path, *, warned: bool, calm_flags: int):
    """One net's log, both methods alike: a collider with 41 rows (t = 0 .. 20 s, collision at 20 s),
    flagged from t = 17 s when ``warned``, with p 0.9 from 15 s; a calm vehicle with 60 rows
    (t = 0 .. 29.5 s) flagged on ``calm_flags`` separate single rows (t = 5, 15, ..), p 0.6 there and 0.1
    elsewhere."""
    log = RiskLog(path)
    for method in ("dpm", "ttc"):
        for k in range(41):
            t = 0.5 * k
            log.append(time_s=t, vehicle_id=f"c-{method}", method=method, p_mean=0.9 if t >= 15 else 0.2,
                       p_std=0.01, p_q05=0.5, p_q95=0.5, mode="certain", flagged=warned and t >= 17,
                       n_samples=30, latency_ms=1.0)
        flag_times = {5.0 + 10.0 * j for j in range(calm_flags)}
        for k in range(60):
            t = 0.5 * k
            log.append(time_s=t, vehicle_id=f"q-{method}", method=method, p_mean=0.6 if t in flag_times else 0.1,
                       p_std=0.01, p_q05=0.5, p_q95=0.5, mode="certain", flagged=t in flag_times,
                       n_samples=30, latency_ms=1.0)
    log.close({"c-dpm": 20.0, "c-ttc": 20.0})


def _eval_dir(root, model_dir, *, seed, nets, calibration=None, plugin=None, sha=None, sumo=None):
    """A finished traffic-eval directory: ``nets`` maps net id to (junction type, warned, calm flags);
    ``sumo``: whether SUMO itself reported each net's collision (None: runs from before that record)."""
    (root / "runs").mkdir(parents=True)
    for net_id, (_, warned, calm_flags) in nets.items():
        _net_log(root / "runs" / f"{net_id}.parquet", warned=warned, calm_flags=calm_flags)
    report = {"config": {"plugin": {**PLUGIN, **(plugin or {})},
                         "factory": {"nets": len(nets), "seed": seed, "junction_types": ["priority", "allway_stop"]},
                         "trained_junction_types": ["priority"]},
              "model": str(model_dir), "model_weights_sha256": sha or weights_sha256(model_dir),
              "model_calibration": calibration, "horizon_s": 5.0,
              "nets": {n: {"kind": "grid", "junction_type": jt, "lanes": 1} for n, (jt, _, _) in nets.items()}}
    if sumo is not None:
        for summary in report["nets"].values():
            summary["collisions"] = {"c-dpm": 20.0, "c-ttc": 20.0}
            summary["sumo_collisions"] = {"c-dpm": 20.0, "c-ttc": 20.0} if sumo else {}
    (root / "traffic_eval.json").write_text(json.dumps(report))
    return root


def test_pooled_figures_are_those_worked_out_by_hand(tmp_path, tiny_model_dir):
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 2)})
    b = _eval_dir(tmp_path / "eval4", tiny_model_dir, seed=4, nets={"grid-0000": ("allway_stop", False, 0)})
    report = pool_traffic_evals(TrafficPoolConfig(evals=(str(a), str(b))), out=tmp_path / "pooled")
    d = report["pooled"]["dpm"]
    # two nets (the same net id in both evaluations: kept apart), one collision each, one warned 3 s ahead
    assert report["nets"] == 2 and d["collisions"] == 2 and d["warned_collisions"] == 1
    assert d["mean_lead_time_s"] == pytest.approx(3.0)
    # 2 false flags in 2 x 101 rows of 0.5 s: 2 / (101 s / 3600) per hour
    assert d["rows"] == 202 and d["false_flags_per_hour"] == pytest.approx(2 * 3600 / 101)
    # 2 of the 120 calm rows flagged
    assert d["calm_flagged_share"] == pytest.approx(2 / 120)
    # each evaluation's own row: the first warned its collision with 2 false flags in 50.5 s
    first, second = (e["scores"]["dpm"] for e in report["evals"])
    assert (first["warned_collisions"], second["warned_collisions"]) == (1, 0)
    assert first["false_flags_per_hour"] == pytest.approx(2 * 3600 / 50.5) and second["false_flags_per_hour"] == 0
    # seen junction types (priority) are the first evaluation's net, unseen (allway_stop) the second's
    assert report["in_distribution"]["dpm"]["warned_collisions"] == 1
    assert report["out_of_distribution"]["dpm"]["warned_collisions"] == 0
    assert report["in_distribution"]["dpm"]["rows"] + report["out_of_distribution"]["dpm"]["rows"] == 202
    # the bootstrap is over the two nets; TTC is pooled beside the DPM; the files are written
    assert report["pooled_interval"]["dpm"]["nets"] == 2 and report["pooled"]["ttc"]["collisions"] == 2
    served = next(r for r in report["dpm_by_threshold"] if r["threshold"] == 0.5)
    assert served["warned_collisions"] == 2  # re-drawn from p: the unflagged collider's p 0.9 from t = 15 s
    assert json.loads((tmp_path / "pooled" / "traffic_pool.json").read_text())["nets"] == 2
    md = (tmp_path / "pooled" / "traffic_pool.md").read_text()
    assert "| factory seed 1 | 1 nets |" in md and "**all 2 nets**" in md
    # the warning trade-off of both evaluations as one set (these logs carry every contact's truth only)
    (truth,) = report["decision"]
    logged = report["decision"][truth]["methods"]["dpm"]["as_logged"]
    assert truth == "any" and (logged["collisions"], logged["warned"]) == (2, 1)
    assert logged["false_onsets_per_hour"] == pytest.approx(2 * 3600 / 101) and logged["mean_lead_s"] == pytest.approx(3.0)
    assert "Warnings against any collisions" in md
    # an impossible bound for the union as served is one line
    with pytest.raises(FieldError, match="union_ttc_s must be a finite number of seconds > 0"):
        TrafficPoolConfig(evals=(str(a),), union_ttc_s=0.0)
    rc, _, err = run_cli(["traffic-pool", "--evals", str(a), "--out", str(tmp_path / "p2"), "--union-ttc", "nan"])
    assert "--union-ttc must be a finite number of seconds > 0" in one_line_error(rc, err)


def test_collisions_split_by_who_saw_them(tmp_path, tiny_model_dir):
    """The first evaluation's collision (warned 3 s ahead) is one SUMO reported, the second's (not
    warned) only the boxes' contact saw: each kind is scored with both evaluations' calm vehicles."""
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 2)}, sumo=True)
    b = _eval_dir(tmp_path / "eval4", tiny_model_dir, seed=4, nets={"grid-0000": ("allway_stop", False, 0)},
                  sumo=False)
    report = pool_traffic_evals(TrafficPoolConfig(evals=(str(a), str(b))), out=tmp_path / "pooled")
    sumo, contact = (report["by_collision_source"][k]["dpm"] for k in ("sumo", "contact"))
    assert (sumo["collisions"], sumo["warned_collisions"], sumo["mean_lead_time_s"]) == (1, 1, pytest.approx(3.0))
    assert (contact["collisions"], contact["warned_collisions"], contact["mean_lead_time_s"]) == (1, 0, None)
    assert sumo["calm_rows"] == contact["calm_rows"] == 120  # both evaluations' calm vehicles, each time
    assert sumo["rows"] == 202 - 41 and contact["rows"] == 202 - 41  # the other kind's collider left out
    md = (tmp_path / "pooled" / "traffic_pool.md").read_text()
    assert "SUMO itself reported 1 (within 1 s" in md and "only the boxes' contact saw the other 1" in md
    assert "| SUMO reported | dpm | 1 / 1 | 3.00 |" in md and "| contact only | dpm | 0 / 1 | – |" in md
    # an evaluation from before the record: no split (not a split of some nets passed off as all)
    c = _eval_dir(tmp_path / "eval5", tiny_model_dir, seed=5, nets={"grid-0000": ("priority", True, 0)})
    report = pool_traffic_evals(TrafficPoolConfig(evals=(str(a), str(c))), out=tmp_path / "pooled2")
    assert report["by_collision_source"] is None
    assert "who saw them" not in (tmp_path / "pooled2" / "traffic_pool.md").read_text()


def test_card_section_is_written_once_and_only_for_the_judged_model(tmp_path, tiny_model_dir):
    (tiny_model_dir / "MODEL_CARD.md").write_text("# Model card\n\nuntrained\n")
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 1)})
    b = _eval_dir(tmp_path / "eval4", tiny_model_dir, seed=4, nets={"grid-0000": ("priority", False, 0)})
    argv = ["traffic-pool", "--evals", f"{a},{b}", "--out", str(tmp_path / "pooled"), "--card", str(tiny_model_dir)]
    for _ in range(2):  # a rerun replaces the section
        rc, out, err = run_cli(argv)
        assert rc == 0, err
    card = (tiny_model_dir / "MODEL_CARD.md").read_text()
    assert card.startswith("# Model card") and card.count("## Pooled: every held-out evaluation") == 1
    assert "2 nets of factory seeds 1, 4" in card and "| **all 2 nets** |  |  | dpm |" in card
    # another model's card is refused and left as it was
    other = tmp_path / "other"
    other.mkdir()
    for f in ("model.json", "model.safetensors"):
        (other / f).write_bytes((tiny_model_dir / f).read_bytes())
    meta = json.loads((other / "model.json").read_text())
    meta["calibration"] = {"scale": 2.0, "bias": -1.0}
    (other / "model.json").write_text(json.dumps(meta))
    (other / "MODEL_CARD.md").write_text("# Other\n")
    rc, _, err = run_cli([*argv[:-1], str(other)])
    assert "another calibration" in one_line_error(rc, err)
    assert (other / "MODEL_CARD.md").read_text() == "# Other\n"


@pytest.mark.parametrize(("change", "message"), [
    ({"sha": "f" * 64}, "other weights"),
    ({"calibration": {"scale": 1.1, "bias": -4.0}}, "another calibration"),
    ({"plugin": {"flag_threshold": 0.2}}, "another flag_threshold"),
    ({"plugin": {"every": 5}}, "another every"),
    ({"seed": 1}, "both hold nets of factory seed 1"),
])
def test_refuses_evaluations_of_another_served_model(tmp_path, tiny_model_dir, change, message):
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 0)})
    b = _eval_dir(tmp_path / "eval4", tiny_model_dir, **{"seed": 4, **change},
                  nets={"grid-0000": ("priority", True, 0)})
    out = tmp_path / "pooled"
    rc, _, err = run_cli(["traffic-pool", "--evals", f"{a},{b}", "--out", str(out)])
    assert message in one_line_error(rc, err)
    assert not out.exists()  # nothing written


def test_refuses_what_is_not_a_finished_evaluation(tmp_path, tiny_model_dir):
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 0)})
    rc, _, err = run_cli(["traffic-pool", "--evals", f"{a},{tmp_path / 'nope'}", "--out", str(tmp_path / "o")])
    assert "no traffic_eval.json" in one_line_error(rc, err)
    (a / "runs" / "grid-0000.parquet").unlink()
    with pytest.raises(UserError, match="risk log of net grid-0000 is missing"):
        pool_traffic_evals(TrafficPoolConfig(evals=(str(a),)), out=tmp_path / "o")
    with pytest.raises(FieldError, match="twice"):
        TrafficPoolConfig(evals=(str(a), str(a)))
    assert not (tmp_path / "o").exists()


def test_one_seed_drawn_with_other_junction_types_is_other_nets(tmp_path, tiny_model_dir):
    """An all-way-stop evaluation of a seed beside that seed's evaluation of the trained types: the same
    seed draws other nets when the factory's junction types differ, so both pool."""
    a = _eval_dir(tmp_path / "eval", tiny_model_dir, seed=1, nets={"grid-0000": ("priority", True, 0)})
    b = _eval_dir(tmp_path / "allway", tiny_model_dir, seed=1, nets={"grid-0000": ("allway_stop", False, 0)})
    report = json.loads((b / "traffic_eval.json").read_text())
    report["config"]["factory"]["junction_types"] = ["allway_stop"]
    (b / "traffic_eval.json").write_text(json.dumps(report))
    pooled = pool_traffic_evals(TrafficPoolConfig(evals=(str(a), str(b))), out=tmp_path / "pooled")
    assert pooled["nets"] == 2 and pooled["pooled"]["dpm"]["collisions"] == 2
