"""Which vehicle classes carry the plugin: by default the classes the shipped models were trained on
(passenger cars); a bicycle is left unequipped with a warning unless --equip-vclass names it."""
from __future__ import annotations

import pytest

from risk_plugin.errors import FieldError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.run import RunConfig, run
from risk_plugin.sim.equip import TRAINED_VCLASSES, EquipPolicy
from tests.helpers import build_tiny_net, one_line_error, run_cli

MIXED = ('<vType id="car" speedDev="0"/><vType id="bike" vClass="bicycle" speedDev="0"/>'
         '<vehicle id="c0" type="car" depart="0" departSpeed="max"><route edges="aj jb"/></vehicle>'
         '<vehicle id="b0" type="bike" depart="0" departSpeed="max"><route edges="bj ja"/></vehicle>'
         '<vehicle id="c1" type="car" depart="1" departSpeed="max"><route edges="bj ja"/></vehicle>')


def test_policy_filters_only_the_probability_rule():
    p = EquipPolicy(probability=1.0, seed=0)
    assert p.vclasses == TRAINED_VCLASSES == ("passenger",)
    assert p.equips("c0", "car", "passenger") and not p.equips("b0", "bike", "bicycle")
    assert p.equips("b0", "bike")  # class unknown (not asked): not filtered
    # listed ids and the vType rule equip whatever the class
    assert EquipPolicy(ids=("b0",)).equips("b0", "bike", "bicycle")
    assert EquipPolicy(vtype="bike").equips("b0", "bike", "bicycle")
    assert EquipPolicy(probability=1.0, vclasses=None).equips("b0", "bike", "bicycle")
    with pytest.raises(FieldError, match="unknown vClass"):
        EquipPolicy(vclasses=("car",))
    with pytest.raises(FieldError, match="names no vClass"):
        EquipPolicy(vclasses=())


def test_a_bicycle_is_not_equipped_by_default(tmp_path, tiny_model_dir, one_torch_thread):
    sumocfg = build_tiny_net(tmp_path / "net", flows=MIXED)
    cfg = dict(sumocfg=str(sumocfg), model=str(tiny_model_dir), end_s=4.0,
               plugin=PluginConfig(samples=2, color_by_risk=False))
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    def logged(res):
        return set(pc.unique(read_log(res.log_path).column("vehicle_id")).to_pylist())

    res = run(RunConfig(**cfg, log=str(tmp_path / "a.parquet"), equip=EquipPolicy(probability=1.0, seed=0)))
    assert logged(res) == {"c0", "c1"}  # the two cars; the bicycle drives unequipped
    assert any("left 1 bicycle unequipped" in w for w in res.extra["warnings"])
    res = run(RunConfig(**cfg, log=str(tmp_path / "b.parquet"), equip=EquipPolicy(probability=1.0, seed=0, vclasses=None)))
    assert logged(res) == {"c0", "c1", "b0"} and not res.extra["warnings"]
    rc, _, err = run_cli(["run", str(sumocfg), "--equip-probability", "1", "--equip-vclass", "bike"])
    assert "--equip-vclass has unknown vClass(es) 'bike'" in one_line_error(rc, err)


def _model_of_classes(tmp_path, vclasses):
    """The tiny DPM's checkpoint, its model.json naming ``vclasses`` as trained_vclasses (None: no key)."""
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import DPM, ModelConfig

    cfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=5 + 5, action_dim=2, stem_stride=8,
                      filters=4, stem_channels=4, lstm_hidden=8, head_hidden=8)
    out = tmp_path / f"model_{'_'.join(vclasses or ['none'])}"
    checkpoint.save(out, DPM(cfg), {} if vclasses is None else {"trained_vclasses": list(vclasses)})
    return out


def test_the_cli_equips_the_classes_its_model_was_trained_on(tmp_path, one_torch_thread):
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    sumocfg = build_tiny_net(tmp_path / "net", flows=MIXED)

    def logged(model, *extra):
        log = tmp_path / f"{model.name}{len(extra)}.parquet"
        rc, _, err = run_cli(["run", str(sumocfg), "--model", str(model), "--end", "4", "--samples", "2",
                              "--equip-probability", "1", "--log", str(log), "--no-progress", *extra])
        assert rc == 0, err
        return set(pc.unique(read_log(log).column("vehicle_id")).to_pylist()), err

    # a model of cars (no trained_vclasses: every model trained before it) equips the cars only, and says so
    ids, err = logged(_model_of_classes(tmp_path, None))
    assert ids == {"c0", "c1"} and "left 1 bicycle unequipped: it draws from passenger only" in err
    # a model trained on bicycles too equips the bicycle without being told
    both = _model_of_classes(tmp_path, ["passenger", "bicycle"])
    ids, err = logged(both)
    assert ids == {"c0", "c1", "b0"} and "unequipped" not in err
    # --equip-vclass still decides when given
    assert logged(both, "--equip-vclass", "passenger")[0] == {"c0", "c1"}


def test_a_model_json_naming_no_real_class_is_one_line(tmp_path):
    from risk_plugin.cli.args import equip_vclasses
    from risk_plugin.errors import UserError
    from risk_plugin.plugin.config import model_vclasses

    assert model_vclasses({}) == TRAINED_VCLASSES
    assert model_vclasses({"trained_vclasses": ["passenger", "bus", "passenger"]}) == ("passenger", "bus")
    for bad in (["car"], [], "bicycle", [3]):
        with pytest.raises(UserError, match="trained_vclasses must be a non-empty list of SUMO vClasses"):
            model_vclasses({"trained_vclasses": bad})
    assert equip_vclasses("all", None) is None and equip_vclasses("bus,truck", None) == ("bus", "truck")
    sumocfg = build_tiny_net(tmp_path / "net", flows=MIXED)
    model = _model_of_classes(tmp_path, ["car"])
    rc, _, err = run_cli(["run", str(sumocfg), "--model", str(model), "--end", "1", "--equip-probability", "1"])
    assert "trained_vclasses must be a non-empty list" in one_line_error(rc, err)
