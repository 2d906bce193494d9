"""Issue 33 end to end with real SUMO, pybullet and a tiny model: traffic-eval keeps the features,
``familiarity`` fits them, the served ``ood`` equals the offline score, ``uncertainty`` judges it,
and ``--fallback ttc`` hands the brake to TTC exactly where ``ood >= 1``."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pyarrow.compute as pc
import pytest

from risk_plugin.errors import FieldError, UserError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import brake_signals
from risk_plugin.plugin.risklog import read_log


def _eval(tiny_model_dir, out, **plugin):
    from risk_plugin.data.factory import FactoryConfig
    from risk_plugin.judge.traffic_eval import TrafficEvalConfig, run_traffic_eval

    cfg = TrafficEvalConfig(model=str(tiny_model_dir), end_s=12.0, equip_probability=1.0,
                            factory=FactoryConfig(nets=1, seed=1, kinds=("junction",), insert_until_s=10.0),
                            plugin=PluginConfig(samples=2, every=2, baselines=("ttc",), **plugin))
    return cfg, run_traffic_eval(cfg, out=out, features=True)


@pytest.mark.slow
def test_features_fit_serve_and_judge(tmp_path, tiny_model_dir, one_torch_thread):
    from risk_plugin.judge.traffic_eval import run_traffic_eval
    from risk_plugin.judge.uncertainty import (
        eval_rows,
        judge_uncertainty,
        uncertainty_markdown,
        write_fitted_model,
    )
    from risk_plugin.model.checkpoint import load, read_meta

    cfg, report = _eval(tiny_model_dir, tmp_path / "fit", signals=("gal_std",), gal_samples=2)
    net = next(iter(report["nets"]))
    log = read_log(tmp_path / "fit" / "runs" / f"{net}.parquet")
    dpm = log.filter(pc.equal(log.column("method"), "dpm"))
    with np.load(tmp_path / "fit" / "runs" / f"{net}.features.npz") as z:
        # one feature row per DPM row, in the log's order
        assert z["vehicle_id"].tolist() == dpm.column("vehicle_id").to_pylist()
        assert np.allclose(z["time_s"], dpm.column("time_s").to_numpy())
        assert z["fused"].shape[0] == dpm.num_rows > 20 and z["hidden"].shape == (dpm.num_rows, 8)
        assert z["image"].shape == (dpm.num_rows, 7)  # the one camera's image statistics
    gal = dpm.column("gal_std").to_numpy()
    assert np.isfinite(gal).all() and (gal >= 0).all()  # a spread over 2 Gal-scope passes per row
    ttc = log.filter(pc.equal(log.column("method"), "ttc"))
    assert np.isnan(ttc.column("gal_std").to_numpy()).all()  # baselines carry no DPM signal

    # an evaluation run before --features is run again (its nets lack the files), not kept
    (tmp_path / "fit" / "runs" / f"{net}.features.npz").unlink()
    run_traffic_eval(cfg, out=tmp_path / "fit", features=True)
    assert (tmp_path / "fit" / "runs" / f"{net}.features.npz").is_file()

    block = write_fitted_model(tiny_model_dir, [tmp_path / "fit"], tmp_path / "fitted", components=4, quantile=0.9,
                               command="test", domain_tolerance=0.25)
    assert block["domain"]["tolerance"] == 0.25 and block["domain"]["radius_m"] == 60.0
    assert block["rows"] == dpm.num_rows and block["nets"] == 1 and block["quantile"] == 0.9
    assert set(block["signal_cutoffs"]) == {"p_std", "gal_std"}
    assert block["signal_cutoffs"]["gal_std"] == pytest.approx(np.quantile(gal, 0.9))
    model, meta = load(tmp_path / "fitted")
    assert model.familiarity is not None and read_meta(tmp_path / "fitted")["familiarity"]["sha256"] == block["sha256"]
    fam = model.familiarity
    assert fam.domain is not None and fam.domain.vclasses == ("passenger",)
    # the fit's own runs were made before it had a domain: their logs lack its column, and are refused
    with pytest.raises(UserError, match="no ood_domain column"):
        eval_rows(tmp_path / "fit", fam)
    density = type(fam)(fam.fits, {k: v for k, v in fam.block.items() if k != "domain"})
    rows, _ = eval_rows(tmp_path / "fit", density)
    offline = rows.column("ood").to_numpy()
    # the threshold is the fit's own 0.9 quantile: a tenth of the fitted windows at or above 1
    assert np.mean(offline >= 1.0) == pytest.approx(0.1, abs=1.5 / len(offline) + 0.01)

    # served: the same traffic with the fitted model logs ood, and it is the offline score
    cfg2, _ = _eval(tmp_path / "fitted", tmp_path / "served")
    served = read_log(tmp_path / "served" / "runs" / f"{net}.parquet")
    s_dpm = served.filter(pc.equal(served.column("method"), "dpm"))
    assert s_dpm.column("vehicle_id").to_pylist() == dpm.column("vehicle_id").to_pylist()
    # the same drivers and net the domain was fitted on: inside it everywhere, so ood is the density's
    assert (s_dpm.column("ood_domain").to_numpy() == 0.0).all()
    # (the kept features are float16, the served ones float32: up to about 1 % apart on this tiny fit)
    assert np.allclose(s_dpm.column("ood").to_numpy(), offline, rtol=2e-2, atol=2e-3)
    assert np.allclose(eval_rows(tmp_path / "served", fam)[0].column("ood").to_numpy(), offline, rtol=2e-2, atol=2e-3)
    assert "gal_std" not in served.column_names  # only the signals asked for

    # a dark camera: another evaluation, judged against the familiar one
    _eval(tmp_path / "fitted", tmp_path / "dark", image_fault="dark")
    res = judge_uncertainty(tmp_path / "served", {"dark": tmp_path / "dark"}, familiarity=model.familiarity)
    sig = res["kinds"]["dark"]["signals"]
    assert set(sig) == {"p_std", "mode", "gal_std", "ood", "ood_fused", "ood_image", "ood_sensors", "ood_hidden",
                        "ood_domain"}
    # the same net and drivers as the fit's: inside the driving domain everywhere
    assert sig["ood_domain"]["mean_familiar"] == 0.0 and sig["ood_domain"]["mean_unfamiliar"] == 0.0
    assert sig["ood_sensors"]["auroc"] is None  # the tiny model senses nothing: no sensor part
    # the pictures' statistics see a dark camera at once (its luminance is 0.3 of the familiar)
    assert sig["ood_image"]["auroc"] > 0.99 and sig["ood_image"]["unfamiliar_above_cutoff"] > 0.99
    # the served ood is the least familiar of the two parts
    d_rows, _ = eval_rows(tmp_path / "dark", model.familiarity)
    both = np.maximum(d_rows.column("ood_fused").to_numpy(), d_rows.column("ood_image").to_numpy())
    assert np.allclose(d_rows.column("ood").to_numpy(), both)
    assert sig["gal_std"]["auroc"] is None  # the dark run did not log gal_std
    assert 0.0 <= sig["ood"]["auroc"] <= 1.0 and sig["ood"]["familiar_above_cutoff"] == pytest.approx(
        np.mean(offline >= 1.0), abs=0.05)  # (the served run's features are the fit's to float16)
    assert res["score"] == "dpm"  # the tiny model has no warning head: the guard judges p_mean
    g = res["guard"]
    assert g["all"]["rows"] == 2 * dpm.num_rows  # both evaluations pooled (no vehicle left out: no contacts)
    assert g["ood"]["certain"]["rows"] == round(g["all"]["rows"] * (1 - g["ood"]["share_uncertain"]))
    rk = g["ood"]["ranking"]  # the two sides of the cutoff split the rows and their positives
    assert rk["certain"]["rows"] + rk["uncertain"]["rows"] == g["all"]["rows"]
    # what the kind does to the risk: its own windows alone (no vehicle mix: every window), beside the familiar's
    assert res["kinds"]["dark"]["risk"]["rows"] == res["kinds"]["dark"]["rows"] == dpm.num_rows
    assert res["familiar_risk"]["rows"] == res["familiar_rows"] and res["trained_vclasses"] == ["passenger"]
    assert "What each kind does to the risk" in uncertainty_markdown(res)
    # the DPM-or-TTC fallback is scored on every pooled row, as the TTC fallback is
    assert g["ood"]["fallback_either"]["rows"] == g["all"]["rows"]
    json.dumps(res)  # the report is JSON as written


def test_fallback_hands_the_brake_to_ttc_only_where_the_model_does_not_know():
    est = SimpleNamespace(p_mean=0.9, p_q05=0.8)
    dpm = PluginConfig(react="brake", react_quantile_threshold=0.5)
    fb = PluginConfig(react="brake", react_quantile_threshold=0.5, fallback="ttc")
    # familiar window: the DPM decides, with or without the fallback
    for cfg in (dpm, fb):
        assert brake_signals(cfg, est, flagged=True, ttc_flag=False, unfamiliar=False) == (True, True)
    # unfamiliar window: with the fallback TTC decides both the trigger and the hold
    assert brake_signals(fb, est, flagged=True, ttc_flag=False, unfamiliar=True) == (False, False)
    assert brake_signals(fb, SimpleNamespace(p_mean=0.0, p_q05=0.0), flagged=False, ttc_flag=True,
                         unfamiliar=True) == (True, True)
    assert brake_signals(dpm, est, flagged=True, ttc_flag=False, unfamiliar=True) == (True, True)
    # a TTC source ignores the DPM whatever ood says
    ttc = PluginConfig(react="brake", react_source="ttc", fallback="ttc")
    assert brake_signals(ttc, est, flagged=True, ttc_flag=False, unfamiliar=False) == (False, False)


def test_fallback_either_adds_ttc_where_the_model_does_not_know_and_keeps_the_dpm():
    est, calm = SimpleNamespace(p_mean=0.9, p_q05=0.8), SimpleNamespace(p_mean=0.0, p_q05=0.0)
    fb = PluginConfig(react="brake", react_quantile_threshold=0.5, fallback="either")
    # unfamiliar: the DPM's confident brake stays (--fallback ttc would drop it), TTC's joins it
    assert brake_signals(fb, est, flagged=True, ttc_flag=False, unfamiliar=True) == (True, True)
    assert brake_signals(fb, calm, flagged=False, ttc_flag=True, unfamiliar=True) == (True, True)
    assert brake_signals(fb, calm, flagged=False, ttc_flag=False, unfamiliar=True) == (False, False)
    # a flag that is not yet confident holds a brake but does not start one, as without the fallback
    assert brake_signals(fb, calm, flagged=True, ttc_flag=False, unfamiliar=True) == (False, True)
    # familiar: TTC's flag brakes nothing
    assert brake_signals(fb, calm, flagged=False, ttc_flag=True, unfamiliar=False) == (False, False)
    with pytest.raises(FieldError, match="fallback"):
        PluginConfig(fallback="either", ttc_baseline=False)


def test_an_unfamiliar_window_keeps_the_vehicle_on_ttc_for_the_hold():
    from risk_plugin.plugin.listener import unfamiliar_until

    until = -math.inf
    seen = []
    for now, ood in ((0.0, 0.5), (0.5, 1.2), (1.0, 0.3), (2.0, 0.3), (2.5, 0.3), (3.0, 1.0), (5.5, 0.2)):
        u, until = unfamiliar_until(until, now, ood, 2.0)
        seen.append(u)
    # unfamiliar at 0.5 s: on TTC until 2.5 s (1.0 and 2.0 s), off at 2.5 s; again at 3.0 s until 5.0 s
    assert seen == [False, True, True, True, False, True, False]
    # no hold: only the unfamiliar windows themselves; NaN (no fit) never
    assert [unfamiliar_until(-math.inf, 1.0, o, 0.0)[0] for o in (0.99, 1.0, math.nan)] == [False, True, False]


def test_fallback_without_a_fit_is_refused_before_sumo_starts(tmp_path, tiny_model_dir):
    from risk_plugin.plugin.run import RunConfig, run

    log = tmp_path / "risk.parquet"
    with pytest.raises(UserError, match="familiarity"):
        run(RunConfig(scenario="from_right", model=str(tiny_model_dir), log=str(log),
                      plugin=PluginConfig(samples=2, react="brake", fallback="ttc")))
    assert not log.exists()


def test_a_fit_reading_a_sensor_the_model_lacks_is_refused_before_the_log(tmp_path, tiny_model_dir):
    from risk_plugin.model import checkpoint
    from risk_plugin.model.familiarity import feature_dims, fit_familiarity
    from risk_plugin.plugin.run import RunConfig, run

    model, meta = checkpoint.load(tiny_model_dir)
    rng = np.random.default_rng(0)
    fam = fit_familiarity({"fused": [rng.normal(size=(50, feature_dims(model)["fused"]))],
                           "sensors": [rng.normal(size=(50, 1))]}, components=2, quantile=0.9,
                          provenance={"sensor_columns": ["radar_range_m"]})  # the tiny model has no radar
    fitted = checkpoint.save(tmp_path / "fitted", model, {k: v for k, v in meta.items() if k not in checkpoint.RESERVED},
                             familiarity=fam)
    log = tmp_path / "risk.parquet"
    with pytest.raises(UserError, match="familiarity fit reads sensor column radar_range_m, which the model does not sense"):
        run(RunConfig(scenario="from_right", model=str(fitted), log=str(log), plugin=PluginConfig(samples=2)))
    assert not log.exists()


def test_the_shipped_fit_served_in_sumo_equals_its_offline_score(tmp_path):
    """The shipped model's risk.ood (fused features, pictures and sensor readings) as served in SUMO is
    the score the judge computes from the kept features and the log's sensor columns."""
    from risk_plugin.judge.traffic_eval import FeatureKeeper
    from risk_plugin.judge.uncertainty import _columns
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import shipped_model_dir
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy
    from tests.helpers import build_tiny_net

    fam = load(shipped_model_dir())[0].familiarity
    assert {k.split("@")[0] for k in fam.fits} >= {"fused", "image", "sensors"} and len(fam.sensor_columns) == 26
    keeper = FeatureKeeper()
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(build_tiny_net(tmp_path / "net")), model="traffic", end_s=20.0, log=str(log),
                  plugin=PluginConfig(samples=4, every=10), equip=EquipPolicy(probability=1.0, seed=0)),
        feature_sink=keeper)
    keeper.save(tmp_path / "f.npz")
    table = read_log(log)
    dpm = table.filter(pc.equal(table.column("method"), "dpm"))
    with np.load(tmp_path / "f.npz") as z:
        feats = {k: z[k] for k in z.files}
    assert feats["vehicle_id"].tolist() == dpm.column("vehicle_id").to_pylist() and dpm.num_rows > 10
    feats["sensors"] = _columns(dpm, fam.sensor_columns)
    # the driving domain only the run could read: build_tiny_net's default drivers at a priority junction, all
    # in the domain of the factory's nets (its passenger cars are 5 m long, SUMO's default type is too)
    feats["domain"] = dpm.column("ood_domain").to_numpy()
    assert fam.domain is not None and (feats["domain"] == 0.0).all()
    served = dpm.column("ood").to_numpy()
    # the kept fused features are float16: the scores agree to a few parts in a thousand
    assert np.allclose(served, fam.ood(feats), rtol=5e-3, atol=1e-4)


def test_the_served_domain_sees_an_unseen_junction_type_and_an_unseen_driver_nearby(tmp_path, tiny_model_dir):
    """In SUMO: a domain fitted without priority junctions and with tau = 1 only scores 2 for the windows
    driving into build_tiny_net's priority junction, and (0.75 / (0.1 * 1)) = 7.5 for those within 60 m of
    a driver with tau 0.25; ``ood`` is at least that part."""
    from risk_plugin.model import checkpoint
    from risk_plugin.model.domain import DrivingDomain
    from risk_plugin.model.familiarity import Familiarity, GaussianFit, feature_dims
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy
    from tests.helpers import build_tiny_net

    model, meta = checkpoint.load(tiny_model_dir)
    dim = feature_dims(model)["fused"]
    fit = GaussianFit(np.zeros(dim), np.eye(dim)[:1], np.ones(1), 1e6, 1e9)  # the density: never unfamiliar here
    domain = DrivingDomain(("dead_end",), ("passenger",), {"tau": (1.0, 1.0)})
    fam = Familiarity({"fused": fit}, {"file": "familiarity.safetensors", "quantile": 0.99, "components": 1, "rows": 1,
                                       "features": ["fused"], "domain": domain.to_block()})
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    fitted = checkpoint.save(tmp_path / "fitted", model, keep, familiarity=fam)
    flows = ('<vType id="tg" tau="0.25"/>'
             '<flow id="ab" begin="0" end="60" period="4" from="aj" to="jb"/>'
             '<flow id="cb" begin="20" end="60" period="30" from="cj" to="jb" type="tg"/>')
    cfg = build_tiny_net(tmp_path / "net", flows=flows)
    log = tmp_path / "risk.parquet"
    run(RunConfig(sumocfg=str(cfg), model=str(fitted), end_s=40.0, log=str(log),
                  plugin=PluginConfig(samples=2, every=4, baselines=("ttc",)),
                  equip=EquipPolicy(probability=1.0, seed=0)))
    table = read_log(log)
    dpm = table.filter(pc.equal(table.column("method"), "dpm"))
    dom, ood = dpm.column("ood_domain").to_numpy(), dpm.column("ood").to_numpy()
    assert set(np.round(dom, 6).tolist()) <= {0.0, 2.0, 7.5}
    assert (dom == 2.0).any() and (dom == 7.5).any() and (dom == 0.0).any()  # ahead of j, near tg, and past j
    assert (ood >= dom).all() and np.allclose(ood[dom > 0], dom[dom > 0])
    early = dpm.column("time_s").to_numpy() < 20.0  # before the first tailgater departs, none scores 7.5
    assert not (dom[early] == 7.5).any()
