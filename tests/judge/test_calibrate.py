"""`risk-plugin calibrate` on traffic-eval directories written by hand: the fitted map, the chosen
threshold (the lowest of the grid within the false-flag bound), the written model and card, the
one-line refusals, and traffic-eval's refusal of the nets a model was calibrated on."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from risk_plugin.errors import UserError
from risk_plugin.judge.calibrate import THRESHOLD_GRID, CalibrateConfig, calibrate, read_eval_logs
from risk_plugin.judge.traffic_eval import score_rows
from risk_plugin.model.calibration import Calibration
from risk_plugin.model.checkpoint import load, read_meta, weights_sha256
from risk_plugin.plugin.risklog import RiskLog
from tests.helpers import one_line_error, run_cli

EVERY = 10  # a logged prediction stands for 0.5 s of driving


def _net_log(path, rng, *, colliders, calm, spike=0.05):
    """One net's risk log: ``colliders`` vehicles whose p climbs over the 5 s before their collision
    at t = 20 s, ``calm`` vehicles with a low p and a spike on a ``spike`` share of frames."""
    log = RiskLog(path)
    collisions = {}
    for i in range(colliders + calm):
        vid = f"v{i}"
        for k in range(60):  # 30 s, one row per 0.5 s
            t = 0.5 * k
            if i < colliders:
                if t > 20:
                    break
                p = 0.3 + 0.65 * max(0.0, 1 - (20 - t) / 6) + 0.02 * rng.random()
            else:
                p = 0.05 + 0.1 * rng.random() + (0.5 * rng.random() if rng.random() < spike else 0.0)
            log.append(time_s=t, vehicle_id=vid, method="dpm", p_mean=p, p_std=0.01, p_q05=p, p_q95=p,
                       mode="certain", flagged=p >= 0.5, n_samples=10, latency_ms=1.0)
        if i < colliders:
            collisions[vid] = 20.0
    log.close(collisions)


def _eval_dir(root, model_dir, *, seed=7, sha=None, calibration=None, rng_seed=0, spikes=(0.05, 0.05)):
    rng = np.random.default_rng(rng_seed)
    (root / "runs").mkdir(parents=True)
    nets = {"grid-0000": {}, "spider-0001": {}}
    for n, spike in zip(nets, spikes, strict=True):
        _net_log(root / "runs" / f"{n}.parquet", rng, colliders=4, calm=40, spike=spike)
    report = {"config": {"plugin": {"every": EVERY}, "factory": {"nets": 2, "seed": seed,
                                                                 "junction_types": ["priority"]}},
              "model_weights_sha256": sha or weights_sha256(model_dir), "model_calibration": calibration,
              "nets": nets}
    (root / "traffic_eval.json").write_text(json.dumps(report))
    return root


def test_calibrate_fits_the_runs_and_picks_the_lowest_threshold_within_the_bound(tmp_path, tiny_model_dir):
    (tiny_model_dir / "MODEL_CARD.md").write_text("# Model card\n\nuntrained\n")
    (tiny_model_dir / "split.json").write_text('{"format": "risk-plugin-split"}\n')
    ev = _eval_dir(tmp_path / "eval", tiny_model_dir)
    out = tmp_path / "calibrated"
    written = calibrate(CalibrateConfig(model=str(tiny_model_dir), evals=(str(ev),), max_false_flags_per_hour=30,
                                        max_calm_flagged_share=0.01, confidence=0), out=out, command="risk-plugin calibrate ...")
    cal = written["calibration"]
    # a logistic fit with an intercept matches the observed rate exactly: mean fitted p = share of positives
    assert cal["mean_p_after"] == pytest.approx(cal["positive_share"], abs=1e-9)
    rows, _ = read_eval_logs(ev, weights_sha256(tiny_model_dir))
    y = np.nan_to_num(rows.column("time_to_collision_s").to_numpy(zero_copy_only=False), nan=np.inf) <= 5
    assert cal["rows"] == rows.num_rows == 2 * (4 * 41 + 40 * 60) and cal["positive_rows"] == int(y.sum())
    # 8 colliders, 11 rows each within 5 s of their collision (t = 15, 15.5, .., 20)
    assert cal["positive_rows"] == 8 * 11
    # the threshold (the model names no flag time constant: on each prediction): re-drawn here from
    # the calibrated p, it keeps within 30 false flags an hour and 1 % of calm frames, and every lower
    # value of the grid breaks one of the two
    fit = Calibration(scale=cal["scale"], bias=cal["bias"])
    p = fit.apply(rows.column("p_mean").to_numpy(zero_copy_only=False))
    t = written["serving"]["flag_threshold"]
    assert written["serving"]["flag_time_constant_s"] == 0.0
    i = THRESHOLD_GRID.index(t)

    def scores(threshold):
        tb = rows.set_column(rows.column_names.index("flagged"), "flagged", pa.array(p >= threshold))
        s = score_rows(tb, every=EVERY)["dpm"]
        return s["false_flags_per_hour"], s["calm_flagged_share"]

    assert scores(t)[0] <= 30 and scores(t)[1] <= 0.01
    assert all(ff > 30 or calm > 0.01 for ff, calm in map(scores, THRESHOLD_GRID[:i]))
    assert cal["flag_threshold_choice"]["false_flags_per_hour"] == pytest.approx(scores(t)[0])
    # the written model: the same weights, served with the map and the threshold
    model, meta = load(out)
    assert model.calibration == fit and weights_sha256(out) == weights_sha256(tiny_model_dir)
    assert meta["serving"]["flag_threshold"] == t and meta["calibration"]["fitted_on"][0]["seed"] == 7
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith("# Model card") and "## Calibration to traffic" in card and f"threshold {t:g}" in card
    assert meta["serving"]["react_quantile_threshold"] == t  # it brakes on p_q05 above the same point
    # the training split travels with the weights (a fine-tune of the calibrated model keeps it)
    assert (out / "split.json").read_text() == (tiny_model_dir / "split.json").read_text()
    # calibrating again on logs of the calibrated model composes the two maps
    ev2 = _eval_dir(tmp_path / "eval2", out, calibration={"scale": fit.scale, "bias": fit.bias}, rng_seed=1, seed=8)
    again = calibrate(CalibrateConfig(model=str(out), evals=(str(ev2),)), out=tmp_path / "twice")["calibration"]
    assert again["mean_p_after"] == pytest.approx(again["positive_share"], abs=1e-9)
    assert read_meta(tmp_path / "twice")["calibration"]["scale"] == again["scale"]
    # ... and keeps where the first map was fitted: judging the twice-calibrated model on either
    # calibration's nets is refused, and its card names both fits
    from risk_plugin.data.factory import FactoryConfig
    from risk_plugin.judge.traffic_eval import _refuse_calibration_nets, calibration_nets

    twice = read_meta(tmp_path / "twice")
    assert again["composed_onto"]["scale"] == cal["scale"] and again["composed_onto"]["fitted_on"] == cal["fitted_on"]
    assert [f["seed"] for f in calibration_nets(twice)] == [8, 7]
    for seed in (7, 8):
        with pytest.raises(UserError, match=f"factory seed {seed}"):
            _refuse_calibration_nets(twice, FactoryConfig(nets=2, seed=seed))
    _refuse_calibration_nets(twice, FactoryConfig(nets=2, seed=9))
    assert "composed onto the calibration the runs were made with" in (tmp_path / "twice" / "MODEL_CARD.md").read_text()


def test_the_served_rule_is_the_one_that_warns_most(tmp_path, tiny_model_dir):
    """A model that flags on a 2-s average is offered that rule and the raw flag; what is served is
    the candidate with the most warned collisions (then the longer lead), each at its own lowest
    threshold within the bounds."""
    meta = json.loads((tiny_model_dir / "model.json").read_text())
    (tiny_model_dir / "model.json").write_text(json.dumps({**meta, "serving": {"flag_time_constant_s": 2.0}}))
    ev = _eval_dir(tmp_path / "eval", tiny_model_dir)
    written = calibrate(CalibrateConfig(model=str(tiny_model_dir), evals=(str(ev),), max_false_flags_per_hour=60,
                                        max_calm_flagged_share=0.02, confidence=0), out=tmp_path / "out")
    choice = written["calibration"]["flag_threshold_choice"]
    cands = choice["candidates"]
    assert [c["time_constant_s"] for c in cands] == [0.0, 2.0]
    assert all(c["false_flags_per_hour"] <= 60 and c["calm_flagged_share"] <= 0.02 for c in cands)
    best = max(cands, key=lambda c: (c["warned_collisions"], c["mean_lead_time_s"] or 0.0))
    assert (choice["time_constant_s"], choice["threshold"]) == (best["time_constant_s"], best["threshold"])
    assert written["serving"] == {"flag_time_constant_s": best["time_constant_s"], "flag_threshold": best["threshold"],
                                  "react_quantile_threshold": best["threshold"], "every": 10}


def test_net_counts_agree_with_score_rows(tmp_path, tiny_model_dir):
    """The threshold search's per-net counts, pooled or for one net, are what score_rows reports for
    the same flags (false flags per hour, calm share flagged)."""
    from risk_plugin.judge.traffic_eval import NetFlagCounts, pooled_rates

    ev = _eval_dir(tmp_path / "eval", tiny_model_dir, spikes=(0.02, 0.2))
    rows, _ = read_eval_logs(ev, weights_sha256(tiny_model_dir))
    counts = NetFlagCounts(rows)
    assert counts.net_names == ["eval/grid-0000", "eval/spider-0001"]
    assert counts.rows.tolist() == [4 * 41 + 40 * 60] * 2 and counts.calm_rows.tolist() == [40 * 60] * 2
    p = rows.column("p_mean").to_numpy(zero_copy_only=False)
    for threshold in (0.2, 0.35, 0.5, 0.9):
        flagged = p >= threshold
        ff, calm = counts.counts(flagged)
        table = rows.set_column(rows.column_names.index("flagged"), "flagged", pa.array(flagged))
        s = score_rows(table, every=EVERY)["dpm"]
        ff_rate, calm_share = pooled_rates(counts, ff, calm, every=EVERY)
        assert ff_rate[0] == pytest.approx(s["false_flags_per_hour"]) and calm_share[0] == pytest.approx(
            s["calm_flagged_share"])
        for i, name in enumerate(counts.net_names):  # one net alone: a draw that holds only that net
            one = score_rows(table.filter(pa.compute.starts_with(table.column("vehicle_id"), name + "/")),
                             every=EVERY)["dpm"]
            w = np.eye(2)[i]
            assert pooled_rates(counts, ff, calm, every=EVERY, weights=w)[0][0] == pytest.approx(
                one["false_flags_per_hour"])


def test_confidence_holds_the_bounds_on_the_worse_net(tmp_path, tiny_model_dir):
    """Two nets, one with ten times the other's spikes. Drawing 2 nets from 2 gives both copies of the
    worse one a quarter of the time, so the 0.9 quantile of the pooled rates is the worse net's own
    rate: the served threshold is the lowest at which each net alone keeps within both bounds, above
    the threshold of the point estimates."""
    ev = _eval_dir(tmp_path / "eval", tiny_model_dir, spikes=(0.02, 0.2))
    rows, _ = read_eval_logs(ev, weights_sha256(tiny_model_dir))

    def served(confidence):
        cfg = CalibrateConfig(model=str(tiny_model_dir), evals=(str(ev),), max_false_flags_per_hour=40,
                              max_calm_flagged_share=0.02, confidence=confidence)
        return calibrate(cfg, out=tmp_path / f"out{confidence}")["calibration"]

    cal = served(0.9)
    fit = Calibration(scale=cal["scale"], bias=cal["bias"])
    p = fit.apply(rows.column("p_mean").to_numpy(zero_copy_only=False))

    def worst_net(threshold):
        table = rows.set_column(rows.column_names.index("flagged"), "flagged", pa.array(p >= threshold))
        nets = [score_rows(table.filter(pa.compute.starts_with(table.column("vehicle_id"), f"eval/{n}/")),
                           every=EVERY)["dpm"] for n in ("grid-0000", "spider-0001")]
        return max(s["false_flags_per_hour"] for s in nets), max(s["calm_flagged_share"] for s in nets)

    choice = cal["flag_threshold_choice"]
    t = choice["threshold"]
    ff, calm = worst_net(t)
    assert choice["confidence"] == 0.9 and choice["nets"] == 2 and choice["bootstrap_resamples"] == 2000
    assert choice["false_flags_per_hour_bound"] == pytest.approx(ff) and choice["calm_flagged_share_bound"] == (
        pytest.approx(calm))
    assert ff <= 40 and calm <= 0.02
    assert all(f > 40 or c > 0.02 for f, c in map(worst_net, THRESHOLD_GRID[:THRESHOLD_GRID.index(t)]))
    point = served(0)["flag_threshold_choice"]
    assert point["threshold"] < t and "false_flags_per_hour_bound" not in point
    assert choice["false_flags_per_hour"] <= point["false_flags_per_hour"]  # pooled, at the higher threshold


def test_calibrate_refuses_in_one_line(tmp_path, tiny_model_dir):
    good = _eval_dir(tmp_path / "good", tiny_model_dir)
    other = _eval_dir(tmp_path / "other", tiny_model_dir, sha="0" * 64)
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "traffic_eval.json").write_text("{not json")
    (tmp_path / "listed").mkdir()
    (tmp_path / "listed" / "traffic_eval.json").write_text("[1]")
    cases = [
        (["--evals", ""], "--evals must name at least one traffic-eval directory"),
        (["--evals", str(tmp_path / "broken")], "is not valid JSON"),
        (["--evals", str(tmp_path / "listed")], "is not a traffic-eval report"),
        (["--evals", str(other)], "evaluated other weights"),
        (["--evals", str(tmp_path / "empty")], "no traffic_eval.json"),
        (["--evals", str(good), "--max-false-flags-per-hour", "-1"], "--max-false-flags-per-hour must be"),
        (["--evals", str(good), "--max-calm-flagged-share", "2"], "--max-calm-flagged-share must be in [0, 1]"),
        (["--evals", str(good), "--out", str(tiny_model_dir)], "the model's own directory"),
        (["--evals", str(good), "--confidence", "1"], "--confidence must be in [0, 1)"),
        (["--evals", str(good), "--bootstrap-resamples", "5"], "--bootstrap-resamples must be an integer >= 100"),
    ]
    for args, needle in cases:
        argv = ["calibrate", "--model", str(tiny_model_dir), "--out", str(tmp_path / "out"), *args]
        if "--out" in args:
            argv = ["calibrate", "--model", str(tiny_model_dir), *args]
        rc, _, err = run_cli(argv)
        assert needle in one_line_error(rc, err), (args, err)
    assert not (tmp_path / "out").exists()  # nothing written on a refusal
    rc, stdout, err = run_cli(["calibrate", "--model", str(tiny_model_dir), "--evals", str(good),
                               "--out", str(tmp_path / "out")])
    assert rc == 0, err
    assert stdout.startswith("calibration scale") and "\nflag on each p_mean >= " in stdout


def test_traffic_eval_refuses_the_nets_the_model_was_calibrated_on():
    from risk_plugin.data.factory import FactoryConfig
    from risk_plugin.judge.traffic_eval import _refuse_calibration_nets

    meta = {"calibration": {"scale": 1.0, "bias": -2.0, "fitted_on": [{"dir": "cal", "seed": 2}]}}
    _refuse_calibration_nets(meta, FactoryConfig(nets=2, seed=1))  # other nets: fine
    with pytest.raises(UserError, match="calibrated on nets of factory seed 2"):
        _refuse_calibration_nets(meta, FactoryConfig(nets=2, seed=2))


def test_calibrate_leaves_out_a_warning_head_fitted_on_the_old_risk(tmp_path, tiny_model_dir):
    """The head reads the calibrated p: a recalibrated copy cannot keep it (it would be refused on load)."""
    from risk_plugin.model import checkpoint
    from risk_plugin.model.warning import WIDTH, WarningHead

    model, meta = load(tiny_model_dir)
    rng = np.random.default_rng(0)
    model.warning = WarningHead(np.zeros(WIDTH), np.ones(WIDTH), rng.normal(size=(4, WIDTH)), np.zeros(4),
                                rng.normal(size=4), 0.0, 0.5, {"calibration": {"scale": 1.0, "bias": 0.0}})
    src = tmp_path / "with_head"
    checkpoint.save(src, model, {k: v for k, v in meta.items() if k not in checkpoint.RESERVED})
    assert load(src)[0].warning is not None
    ev = _eval_dir(tmp_path / "eval", src)
    said: list[str] = []
    out = tmp_path / "calibrated"
    calibrate(CalibrateConfig(model=str(src), evals=(str(ev),), max_false_flags_per_hour=30,
                              max_calm_flagged_share=0.01, confidence=0), out=out, command="risk-plugin calibrate ...",
              log=said.append)
    again, meta2 = load(out)
    assert again.warning is None and "warning" not in meta2 and not (out / "warning.safetensors").exists()
    assert any("warning head" in m and "left out" in m for m in said)


def test_calibrate_writes_what_the_brake_reacts_on(tmp_path, tiny_model_dir):
    """--react-on goes into serving.react_on and the card; without it the model's own stays."""
    from risk_plugin.errors import FieldError
    from risk_plugin.plugin.config import PluginConfig, resolve_for_model

    (tiny_model_dir / "MODEL_CARD.md").write_text("# Model card\n\nuntrained\n")
    ev = _eval_dir(tmp_path / "eval", tiny_model_dir)
    bounds = dict(max_false_flags_per_hour=30, max_calm_flagged_share=0.01, confidence=0)
    calibrate(CalibrateConfig(model=str(tiny_model_dir), evals=(str(ev),), react_on="flag", **bounds), out=tmp_path / "flag")
    meta = read_meta(tmp_path / "flag")
    assert meta["serving"]["react_on"] == "flag"
    assert "`run --react brake` brakes on the served flag." in (tmp_path / "flag" / "MODEL_CARD.md").read_text()
    assert resolve_for_model(PluginConfig(), meta).react_on == "flag"
    # calibrated again without --react-on: the source's choice is kept
    ev2 = _eval_dir(tmp_path / "eval2", tmp_path / "flag", calibration={"scale": meta["calibration"]["scale"],
                                                                        "bias": meta["calibration"]["bias"]}, seed=8)
    calibrate(CalibrateConfig(model=str(tmp_path / "flag"), evals=(str(ev2),), **bounds), out=tmp_path / "kept")
    assert read_meta(tmp_path / "kept")["serving"]["react_on"] == "flag"
    # no choice anywhere: none written, and the plugin brakes on p_q05 at the operating point
    calibrate(CalibrateConfig(model=str(tiny_model_dir), evals=(str(ev),), **bounds), out=tmp_path / "plain")
    plain = read_meta(tmp_path / "plain")
    assert "react_on" not in plain["serving"]
    t = plain["serving"]["react_quantile_threshold"]
    assert f"brakes on `p_q05 >= {t:g}`" in (tmp_path / "plain" / "MODEL_CARD.md").read_text()
    with pytest.raises(FieldError, match="react_on must be one of p_q05, p_mean, flag"):
        CalibrateConfig(evals=(str(ev),), react_on="brake")
    rc, _, err = run_cli(["calibrate", "--model", str(tiny_model_dir), "--evals", str(ev), "--out",
                          str(tmp_path / "bad"), "--react-on", "brake"])
    assert rc == 2 and "--react-on" in err and not (tmp_path / "bad").exists()
