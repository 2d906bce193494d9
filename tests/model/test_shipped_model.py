"""The shipped paper model (`--model paper`) inside SUMO: it sees a crossing collision coming and stays calm on a miss."""
from __future__ import annotations

import math

import pytest

from risk_plugin.model.checkpoint import load
from risk_plugin.model.shipped import shipped_model_dir
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.risklog import read_log
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.sim.episode import run_episode
from risk_plugin.sim.scenarios import sample_params

PLUGIN = PluginConfig(samples=30, ttc_baseline=False, seed=0)


@pytest.fixture(scope="module")
def shipped():
    return load(shipped_model_dir("paper"))


def _ego_rows(path):
    return [r for r in read_log(path).to_pylist() if r["method"] == "dpm" and r["vehicle_id"] == "ego"]


def test_shipped_model_is_small_and_documented(shipped):
    model, meta = shipped
    d = shipped_model_dir("paper")
    assert (d / "model.safetensors").stat().st_size < 5 * 2**20
    assert (d / "MODEL_CARD.md").is_file()
    assert tuple(meta["cameras"]) == ("left", "dash", "right") and meta["image_size"] == 64
    assert "training_data_fingerprint" in meta or "training_data" in meta


@pytest.mark.slow
@pytest.mark.parametrize("seed", [101, 102])
def test_flag_rises_before_a_crossing_collision(tmp_path, shipped, seed):
    p = sample_params("from_right", delay_s=0.0, seed=seed)
    delay = p.conflict_delay_s  # both reach the conflict point together: a sure collision
    log = tmp_path / "risk.parquet"
    res = run(RunConfig(scenario="from_right", delay_s=delay, seed=seed, plugin=PLUGIN, log=str(log)),
              model=shipped[0], model_meta=shipped[1])
    t_coll = res.collisions["ego"]
    rows = _ego_rows(log)
    flagged = [r["time_s"] for r in rows if r["flagged"]]
    assert flagged and min(flagged) < t_coll - 0.5, f"first flag {min(flagged, default=None)}, collision {t_coll}"
    last_second = [r["p_mean"] for r in rows if t_coll - 1.0 <= r["time_s"] < t_coll]
    assert min(last_second) > 0.5


@pytest.mark.slow
@pytest.mark.parametrize("seed", [101, 102])
def test_risk_stays_low_on_a_headon_miss(tmp_path, shipped, seed):
    """Over the whole run — the approach long before the closest point, the last 5 s, and after the
    cars have passed (the shipped model is trained on whole episodes, `--labels online`)."""
    params = sample_params("headon_miss", delay_s=1.0, seed=seed)
    event_s = run_episode(params, seed=seed).event_time_s
    log = tmp_path / "risk.parquet"
    res = run(RunConfig(scenario="headon_miss", delay_s=1.0, seed=seed, plugin=PLUGIN, log=str(log)),
              model=shipped[0], model_meta=shipped[1])
    assert not res.collisions
    rows = _ego_rows(log)
    assert len([r for r in rows if event_s - 5.0 <= r["time_s"] <= event_s]) >= 95  # 20 Hz over 5 s
    assert max(r["time_s"] for r in rows) > event_s + 1.0 and min(r["time_s"] for r in rows) < event_s - 5.0
    share_flagged = sum(r["flagged"] for r in rows) / len(rows)
    assert share_flagged < 0.03 and not math.isnan(share_flagged)


@pytest.mark.slow
def test_no_flag_before_the_horizon_or_after_a_crossing_car_has_passed(tmp_path, shipped):
    """A crossing car that misses by 1.5 s: whatever the last 5 s say, the approach before them and
    the time after the closest point are calm."""
    seed = 103
    delay = sample_params("from_right", delay_s=0.0, seed=seed).conflict_delay_s + 1.5
    event_s = run_episode(sample_params("from_right", delay_s=delay, seed=seed), seed=seed).event_time_s
    log = tmp_path / "risk.parquet"
    res = run(RunConfig(scenario="from_right", delay_s=delay, seed=seed, plugin=PLUGIN, log=str(log)),
              model=shipped[0], model_meta=shipped[1])
    assert not res.collisions
    outside = [r for r in _ego_rows(log) if not 0.0 <= event_s - r["time_s"] < 5.0]
    assert len(outside) > 40
    assert sum(r["flagged"] for r in outside) / len(outside) < 0.05


def test_the_default_model_is_the_traffic_model_and_the_paper_model_is_reachable_by_name():
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import resolve_model_dir

    traffic, paper = read_meta(resolve_model_dir(None)), read_meta(resolve_model_dir("paper"))
    assert resolve_model_dir(None) == resolve_model_dir("traffic") == shipped_model_dir()
    assert traffic["model_config"].image_size == 32 and paper["model_config"].image_size == 64
    # the traffic model reads speed, acceleration, its radar, the road and the conflicts: no net's
    # absolute coordinates; the model it was widened from (by name traffic48) reads all but the conflicts
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS
    from risk_plugin.sim.radar import RADAR_COLUMNS, RadarConfig
    from risk_plugin.sim.road import ROAD_COLUMNS

    cols = traffic["state_columns"]
    assert [cols[i] for i in traffic["model_config"].state_used] == ["speed_mps", "accel_mps2", *RADAR_COLUMNS,
                                                                      *ROAD_COLUMNS, *CONFLICT_COLUMNS]
    assert traffic["radar"] == vars(RadarConfig()) and traffic["road"] is True and traffic["conflict"] is True
    assert {"--radar", "--road", "--conflict"} <= set(traffic["data_command"].split())
    before = read_meta(resolve_model_dir("traffic48"))
    assert resolve_model_dir("traffic48") == shipped_model_dir("traffic48") != shipped_model_dir()
    assert [before["state_columns"][i] for i in before["model_config"].state_used] == [
        "speed_mps", "accel_mps2", *RADAR_COLUMNS, *ROAD_COLUMNS]
    assert traffic["init_from"]["dir"] == "risk_plugin/model/traffic48_model"
    assert traffic["init_from"]["new_state_columns"] == list(CONFLICT_COLUMNS)
    assert "radar" not in paper and "road" not in paper  # the paper model reads the paper's inputs
    assert traffic["train_config"]["sample_weights"] is False  # class-balanced (docs/traffic.md §3)
    # its split (rebuilt from the corpus and checked against training_data_fingerprint) travels with it,
    # so a fine-tune on a grown corpus (train --init traffic --split-from traffic) validates cleanly
    from risk_plugin.learn.splits import read_split

    split = read_split(shipped_model_dir())
    assert (len(split.training), len(split.validation)) == (traffic["dataset"]["train_episodes"],
                                                            traffic["dataset"]["val_episodes"])
    assert sum(e.startswith(("from_", "headon_")) for e in split.training + split.validation) == 160
    card = (shipped_model_dir() / "MODEL_CARD.md").read_text()
    assert "## By net: held-out factory nets" in card and "--factory-nets 72" in card
    # traffic48's split continued onto the 72 nets: its episodes keep their side
    from risk_plugin.learn.splits import read_split as _read

    old_split = _read(shipped_model_dir("traffic48"))
    assert set(old_split.training) <= set(split.training) and set(old_split.validation) <= set(split.validation)
    # calibrated to whole traffic runs on nets of factory seeds 2 and 3, then again on its own runs of
    # seeds 1, 4, 5 and 6 (never the training's 0 nor the by-net table's 7, 8, 9), and served with the
    # flag rule chosen there (docs/traffic.md §3); traffic48 on seeds 2 and 3 alone
    from risk_plugin.judge.traffic_eval import calibration_nets
    from risk_plugin.model.calibration import IDENTITY, from_meta
    from risk_plugin.plugin.config import model_flag_threshold, model_flag_time_constant

    cal = traffic["calibration"]
    assert [f["seed"] for f in cal["fitted_on"]] == [1, 4, 5, 6]
    assert [f["seed"] for f in cal["composed_onto"]["fitted_on"]] == [2, 3]
    assert {f["seed"] for f in calibration_nets(traffic)}.isdisjoint({0, 7, 8, 9})
    assert [f["seed"] for f in calibration_nets(before)] == [2, 3]
    assert from_meta(traffic).bias < 0 and cal["mean_p_after"] == pytest.approx(cal["positive_share"], abs=1e-6)
    assert model_flag_threshold(traffic) == cal["flag_threshold_choice"]["threshold"] < 0.5
    # the bounds held with 0.9 confidence over draws of the 32 calibration nets, not only on them
    choice = cal["flag_threshold_choice"]
    assert (choice["confidence"], choice["nets"]) == (0.9, 32)
    assert choice["false_flags_per_hour_bound"] <= choice["max_false_flags_per_hour"]
    assert choice["calm_flagged_share_bound"] <= choice["max_calm_flagged_share"]
    assert choice["false_flags_per_hour"] <= choice["false_flags_per_hour_bound"]
    assert model_flag_threshold(traffic, "react_quantile_threshold") == model_flag_threshold(traffic)
    assert model_flag_time_constant(traffic) == cal["flag_threshold_choice"]["time_constant_s"]
    assert "## Calibration to traffic" in card and card.index("## Calibration to traffic") < card.index("## By net")
    # the paper model: uncalibrated, 0.5, the raw flag (the demo's braking hold was tuned on it)
    assert from_meta(paper) == IDENTITY and model_flag_threshold(paper) == 0.5
    assert model_flag_time_constant(paper) == 0.0


def test_the_mixed_model_is_bundled_by_name_and_calibrated_on_nets_no_other_step_used():
    """`--model mixed` (docs/traffic.md §3, "A corpus with every road user"): the shipped model's inputs
    and weights trained further on every road user and both careless styles, the loss weighted to the
    lead, calibrated on factory seeds 41 and 42 and braking on its own flag."""
    from risk_plugin.judge.traffic_eval import calibration_nets
    from risk_plugin.model.calibration import from_meta
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.config import model_flag_threshold

    mixed, traffic = read_meta(resolve_model_dir("mixed")), read_meta(resolve_model_dir("traffic"))
    assert resolve_model_dir("mixed") == shipped_model_dir("mixed") != shipped_model_dir()
    assert (shipped_model_dir("mixed") / "model.safetensors").stat().st_size < 5 * 2**20
    assert mixed["state_columns"] == traffic["state_columns"]
    assert mixed["model_config"].state_used == traffic["model_config"].state_used
    assert mixed["init_from"]["dir"] == "risk_plugin/model/shipped_model"
    assert mixed["train_config"]["early_weight"] == 3.0
    data = mixed["data_command"].split()
    assert data[data.index("--factory-seed") + 1] == "40" and data[data.index("--label-truth") + 1] == "rule"
    assert "bicycle:0.06" in data[data.index("--vehicle-mix") + 1]
    assert data[data.index("--careless-style") + 1] == "ignore_foes,tailgate"
    # calibrated on seeds 41 and 42: neither its corpus (40) nor the nets it was judged on (43-46)
    cal = mixed["calibration"]
    assert [f["seed"] for f in cal["fitted_on"]] == [41, 42]
    assert {f["seed"] for f in calibration_nets(mixed)}.isdisjoint({40, 43, 44, 45, 46})
    assert from_meta(mixed).bias < 0 and cal["mean_p_after"] == pytest.approx(cal["positive_share"], abs=1e-4)
    choice = cal["flag_threshold_choice"]
    assert model_flag_threshold(mixed) == choice["threshold"] < 0.5
    assert choice["false_flags_per_hour_bound"] <= choice["max_false_flags_per_hour"] == 20
    assert choice["calm_flagged_share_bound"] <= choice["max_calm_flagged_share"] == 0.005
    # it brakes on its flag: braking on p_q05 at the operating point came too late in the loop
    assert mixed["serving"]["react_on"] == "flag"
    assert "## Calibration to traffic" in (shipped_model_dir("mixed") / "MODEL_CARD.md").read_text()
    # it equips every road user it was trained on; the default model, cars
    from risk_plugin.plugin.config import served_vclasses

    assert served_vclasses("mixed") == ("passenger", "bus", "truck", "motorcycle", "bicycle")
    assert served_vclasses("mixed") == tuple(mixed["dataset"]["vclasses"])
    assert served_vclasses(None) == served_vclasses("traffic48") == served_vclasses("paper") == ("passenger",)
    # its familiarity (risk.ood) is fitted on its own kind of traffic, on nets of seed 46 that nothing else used
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.familiarity import feature_dims, load_familiarity

    fam = mixed["familiarity"]
    assert [f["seed"] for f in fam["factories"]] == [46] and fam["rows"] > 30_000
    assert fam["factories"][0]["careless_style"] == "ignore_foes,tailgate"
    assert fam["domain"]["vclasses"] == sorted(served_vclasses("mixed"))
    assert "allway_stop" not in fam["domain"]["junction_types"]  # never in its corpus: unfamiliar
    model, _ = load(shipped_model_dir("mixed"))
    loaded = load_familiarity(shipped_model_dir("mixed"), fam, feature_dims=feature_dims(model))
    assert loaded.domain is not None and set(loaded.domain.vclasses) == set(served_vclasses("mixed"))
