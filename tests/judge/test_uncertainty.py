"""risk-plugin uncertainty / familiarity: the vehicle class of an id, the detector's AUROC by hand, and
the bad inputs of the commands (and of run's --fallback) as one-line errors."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.judge.uncertainty import _auroc, vehicle_class
from tests.helpers import one_line_error, run_cli

REPO = Path(__file__).resolve().parents[2]
SUMOCFG = REPO / "sumo_nets" / "intersection_traffic.sumocfg"


@pytest.mark.parametrize("vid, vclass", [
    ("net/bus_3", "bus"),
    ("net/17", "passenger"),
    ("bicycle_0", "bicycle"),
    ("grid_4/truck_12", "truck"),  # only the last part of a prefixed id counts
    ("a/b/motorcycle_1", "motorcycle"),
    ("busy_1", "passenger"),  # not a mix class
    ("flow_ab.3", "passenger"),  # the user's own demand
    ("ego", "passenger"),
])
def test_vehicle_class(vid, vclass):
    assert vehicle_class(vid) == vclass


def test_auroc_by_hand():
    assert _auroc(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 1.0  # every unfamiliar above
    assert _auroc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 0.0
    assert _auroc(np.array([1.0, 1.0]), np.array([1.0, 1.0])) == 0.5  # ties: no information
    # pairs (familiar < unfamiliar): 0<1, 0<3, 2<3 yes; 2<1 no -> 3/4
    assert _auroc(np.array([0.0, 2.0]), np.array([1.0, 3.0])) == pytest.approx(0.75)
    # NaN rows do not count; nothing left on a side: no AUROC
    assert _auroc(np.array([0.0, math.nan]), np.array([math.nan, 1.0])) == 1.0
    assert _auroc(np.array([math.nan]), np.array([1.0])) is None
    assert _auroc(np.array([0.0]), np.array([])) is None


@pytest.mark.parametrize("unfamiliar", ["bad", "a=", "=dir", "a=x,a=y"])
def test_uncertainty_unfamiliar_without_kind_is_one_line(tmp_path, unfamiliar):
    rc, _, err = run_cli(["uncertainty", "--familiar", str(tmp_path / "fam"), "--unfamiliar", unfamiliar,
                          "--out", str(tmp_path / "out")])
    assert "--unfamiliar" in one_line_error(rc, err)
    assert not (tmp_path / "out").exists()


def test_uncertainty_unknown_signal_is_one_line(tmp_path):
    rc, _, err = run_cli(["uncertainty", "--familiar", str(tmp_path / "fam"), "--unfamiliar", f"osm={tmp_path}",
                          "--signals", "p_std,nope", "--out", str(tmp_path / "out")])
    line = one_line_error(rc, err)
    assert "nope" in line and "p_std, mode, gal_std, ood, ood_fused, ood_image, ood_sensors, ood_hidden" in line
    assert not (tmp_path / "out").exists()


def test_familiarity_of_missing_evals_is_one_line(tmp_path):
    rc, _, err = run_cli(["familiarity", "--evals", "/nonexistent", "--out", str(tmp_path / "out")])
    line = one_line_error(rc, err)
    assert "/nonexistent" in line and "traffic_eval.json" in line
    assert not (tmp_path / "out").exists()
    rc, _, err = run_cli(["familiarity", "--evals", "/nonexistent", "--out", str(tmp_path / "out"),
                          "--components", "0"])
    assert "--components" in one_line_error(rc, err)


def test_run_fallback_bogus_is_a_usage_error():
    rc, _, err = run_cli(["run", "--fallback", "bogus", "x.sumocfg"])
    assert rc == 2 and "--fallback" in err and "bogus" in err


def test_run_gal_samples_error_names_the_flag(tmp_path):
    rc, _, err = run_cli(["run", str(SUMOCFG), "--equip-probability", "0.5", "--gal-samples", "1",
                          "--log", str(tmp_path / "risk.parquet")])
    line = one_line_error(rc, err)
    assert "--gal-samples" in line and "[2, 1000]" in line
    assert not (tmp_path / "risk.parquet").exists()


@pytest.mark.parametrize("fallback", ["ttc", "either"])
def test_run_fallback_needs_a_familiarity_fit(tmp_path, tiny_model_dir, fallback):
    # a model without a fit: refused (after SUMO starts, within ~2 s), no log written
    log = tmp_path / "risk.parquet"
    rc, _, err = run_cli(["run", str(SUMOCFG), "--model", str(tiny_model_dir), "--fallback", fallback,
                          "--equip-probability", "0.5", "--end", "1", "--log", str(log), "--no-progress"])
    line = one_line_error(rc, err)
    assert f"--fallback {fallback}" in line and "familiarity" in line
    assert not log.exists()


@pytest.mark.parametrize("flags,named", [(["--quantile", "1.5"], "--quantile"), (["--components", "0"], "--components")])
def test_familiarity_bad_numbers_are_one_line_before_any_work(tmp_path, flags, named):
    rc, _, err = run_cli(["familiarity", "--evals", str(tmp_path / "nothing"), "--out", str(tmp_path / "out"), *flags])
    line = one_line_error(rc, err)
    assert named in line and not (tmp_path / "out").exists()


def test_the_offline_fallback_holds_each_vehicle_as_the_served_rule_does():
    import pyarrow as pa

    from risk_plugin.judge.uncertainty import held_uncertain

    # two vehicles interleaved, out of time order; a holds from its uncertain 1.0 s window until 3.0 s
    rows = pa.table({"vehicle_id": ["a", "b", "a", "a", "b", "a", "a"],
                     "time_s": [2.0, 0.5, 1.0, 0.5, 1.0, 3.0, 2.5]})
    uncertain = np.array([False, True, True, False, False, False, False])
    held = held_uncertain(rows, uncertain, 2.0)
    # a: 0.5 no, 1.0 yes, 2.0 yes (held), 2.5 yes, 3.0 no; b: 0.5 yes, 1.0 yes (held)
    assert held.tolist() == [True, True, True, False, True, False, True]
    assert held_uncertain(rows, uncertain, 0.0).tolist() == uncertain.tolist()


def test_uncertainty_bad_fallback_hold_is_one_line(tmp_path):
    rc, _, err = run_cli(["uncertainty", "--familiar", str(tmp_path / "fam"), "--unfamiliar", f"osm={tmp_path}",
                          "--fallback-hold", "-2", "--out", str(tmp_path / "out")])
    assert "--fallback-hold must be seconds in [0, 3600], got -2.0" in one_line_error(rc, err)
    assert not (tmp_path / "out").exists()


def test_uncertainty_unknown_score_is_one_line(tmp_path):
    rc, _, err = run_cli(["uncertainty", "--familiar", str(tmp_path / "fam"), "--unfamiliar", f"osm={tmp_path}",
                          "--score", "p_max", "--out", str(tmp_path / "out")])
    assert "unknown --score 'p_max': one of served, p_mean" in one_line_error(rc, err)
    assert not (tmp_path / "out").exists()


def test_unfamiliar_rows_are_the_untrained_classes_or_every_row():
    import pyarrow as pa

    from risk_plugin.judge.uncertainty import unfamiliar_rows

    rows = pa.table({"vehicle_id": ["1", "bus_2", "bicycle_3", "4"],
                     "vclass": ["passenger", "bus", "bicycle", "passenger"]})
    mixed = {"config": {"factory": {"vehicle_mix": [["bus", 0.05], ["bicycle", 0.06]]}}}
    # a passenger-car model: only the mixed classes' windows are unfamiliar
    assert unfamiliar_rows(rows, mixed).column("vehicle_id").to_pylist() == ["bus_2", "bicycle_3"]
    # a model trained on buses too: the bicycles alone
    assert unfamiliar_rows(rows, mixed, ("passenger", "bus")).column("vehicle_id").to_pylist() == ["bicycle_3"]
    # trained on every class of the mix: what is unfamiliar (the pictures, the net) is every window's
    every = ("passenger", "bus", "bicycle")
    assert unfamiliar_rows(rows, mixed, every).num_rows == 4
    assert unfamiliar_rows(rows, {"config": {"factory": None}}).num_rows == 4  # no mix: every window



def test_the_report_says_what_each_kind_does_to_the_risk():
    from risk_plugin.judge.uncertainty import uncertainty_markdown

    risk = {"rows": 120, "hours": 0.5, "collisions": 3, "auroc": 0.9, "warned_1s_within_10": 2, "mean_share_warned_1s": 0.5}
    pts = [{"budget_per_hour": b, "share_warned_1s": 0.5, "warned_1s": 1} for b in (1, 3, 5, 10, 20)]
    trade = {"rows": 240, "collisions": 3, "operating_points": pts, "mean_share_warned_1s": 0.5}
    res = {"familiar": "fam", "familiar_rows": 120, "truth": "rule", "score": "dpm", "targets": {},
           "familiar_risk": risk,
           "kinds": {"dark": {"rows": 120, "signals": {"ood": {"auroc": 1.0, "unfamiliar_above_cutoff": None}},
                              "risk": dict(risk, auroc=0.8, warned_1s_within_10=None)},
                     "empty": {"rows": 0, "signals": {"ood": {"auroc": None, "unfamiliar_above_cutoff": None}},
                               "risk": None}},
           "guard": {"all": trade, "ttc_alone": {"warned_1s": 1, "collisions": 3, "share_warned_1s": 0.33,
                                                 "false_onsets_per_hour": 4.0}}}
    md = uncertainty_markdown(res)
    assert "| familiar | 120 | 0.50 | 3 | 0.900 | 2 | 0.500 |" in md
    assert "| dark | 120 | 0.50 | 3 | 0.800 | – | 0.500 |" in md  # nothing warned within budget: a dash
    assert "| empty |" not in md.split("What each kind does to the risk")[1].split("Guard and fallback")[0]
