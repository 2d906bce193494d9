"""``ModelConfig.state_used``: the net reads only the chosen state columns (after normalisation), the
config checks the indices, checkpoints keep them, old checkpoints read all columns, and
``model_for`` turns column names into indices."""
from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from risk_plugin.config import from_mapping
from risk_plugin.errors import UserError
from risk_plugin.learn.window_data import model_for
from risk_plugin.model import checkpoint
from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict
from risk_plugin.model.shipped import shipped_model_dir

COLUMNS = ("x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
CFG = ModelConfig(cameras=("dash",), image_size=16, state_dim=5, action_dim=2, stem_channels=4, stem_stride=4,
                  filters=4, lstm_hidden=6, head_hidden=8, state_used=(3, 4))
MEAN = torch.tensor([100.0, -50.0, 0.5, 8.0, 0.2])
STD = torch.tensor([20.0, 10.0, 1.5, 3.0, 0.7])


def _model(cfg: ModelConfig = CFG, seed: int = 0) -> DPM:
    torch.manual_seed(seed)
    model = DPM(cfg).eval()
    model.set_normalization(state_mean=MEAN[: cfg.state_dim], state_std=STD[: cfg.state_dim],
                            action_mean=torch.tensor([0.1, -0.1]), action_std=torch.tensor([1.5, 2.5]))
    return model


def _batch(b: int = 3, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.randint(0, 256, (b, 1, 5, 3, 16, 16), generator=g, dtype=torch.uint8),
            "state": MEAN + STD * torch.randn(b, 5, 5, generator=g), "action": torch.randn(b, 5, 2, generator=g)}


def test_net_reads_only_the_used_columns() -> None:
    model, batch = _model(), _batch()
    assert model.state_branch.ih.weight.shape == (4 * 6, 2 + 2)  # two state columns + the action
    assert model.mask_shapes()["state_x"] == (4,)
    assert model.state_mean.shape == (5,)  # normalisation still covers every column of the data
    ref_det = model(**batch, n_samples=0)
    ref_mc = model(**batch, n_samples=4, generator=torch.Generator().manual_seed(7))

    moved = {**batch, "state": batch["state"].clone()}
    moved["state"][..., 0] += 1e3  # x, y and heading: anything at all
    moved["state"][..., 1] -= 1e3
    moved["state"][..., 2] = torch.randn(3, 5) * 1e6
    assert torch.equal(model(**moved, n_samples=0), ref_det)
    assert torch.equal(model(**moved, n_samples=4, generator=torch.Generator().manual_seed(7)), ref_mc)

    faster = {**batch, "state": batch["state"].clone()}
    faster["state"][..., 3] += 5.0  # speed is read
    assert not torch.allclose(model(**faster, n_samples=0), ref_det, atol=1e-4)
    harder = {**batch, "state": batch["state"].clone()}
    harder["state"][..., 4] -= 2.0  # and acceleration
    assert not torch.allclose(model(**harder, n_samples=0), ref_det, atol=1e-4)


@pytest.mark.parametrize("used", [(3, 4), (4, 3), (0, 2, 4)])
def test_selection_is_after_normalisation_in_the_given_order(used) -> None:
    """The net equals a net trained on just those columns (in that order) with their own statistics."""
    model = _model(replace(CFG, state_used=used))
    narrow = DPM(replace(CFG, state_dim=len(used), state_used=())).eval()
    cols = list(used)
    narrow.load_state_dict({**model.state_dict(), "state_mean": MEAN[cols], "state_std": STD[cols]})
    assert narrow.state_branch.ih.weight.shape == model.state_branch.ih.weight.shape == (24, len(used) + 2)
    batch = _batch()
    only = {**batch, "state": batch["state"][..., cols]}
    torch.testing.assert_close(model(**batch, n_samples=0), narrow(**only, n_samples=0), rtol=0, atol=1e-6)
    torch.testing.assert_close(mc_predict(model, batch, 5, seed=2), mc_predict(narrow, only, 5, seed=2),
                               rtol=0, atol=1e-6)


def test_state_branch_width_without_action_and_default_all_columns() -> None:
    assert replace(CFG, inputs="images+state").state_input_dim == 2
    assert DPM(replace(CFG, inputs="images+state")).state_branch.ih.weight.shape == (24, 2)
    assert replace(CFG, state_used=()).state_input_dim == 5 + 2
    assert replace(CFG, inputs="images").state_input_dim == 0


@pytest.mark.parametrize("bad", [(5,), (-1,), (3, 3), (3.0,), (True,), ("3",), (0, 1, 2, 3, 4, 5)])
def test_config_rejects_bad_indices(bad) -> None:
    with pytest.raises(ValueError, match=r"^state_used must be distinct column indices in \[0, 5\), got "):
        replace(CFG, state_used=bad)
    with pytest.raises(UserError, match=r"^model_config: state_used must be distinct"):
        from_mapping(ModelConfig, {"state_dim": 5, "state_used": list(bad)}, where="model_config")


def test_config_from_a_list_is_a_tuple() -> None:
    cfg = from_mapping(ModelConfig, {"state_dim": 5, "state_used": [3, 4]})
    assert cfg.state_used == (3, 4) and isinstance(cfg.state_used, tuple)
    assert cfg == replace(ModelConfig(), state_dim=5, state_used=(3, 4))  # hashable, compares by value
    assert ModelConfig(state_dim=5, state_used=[4, 3]).state_used == (4, 3)


def test_checkpoint_round_trip_keeps_state_used(tmp_path) -> None:
    model, batch = _model(), _batch()
    d = checkpoint.save(tmp_path / "ckpt", model)
    assert json.loads((d / checkpoint.META).read_text())["model_config"]["state_used"] == [3, 4]
    loaded, meta = checkpoint.load(d)
    assert meta["model_config"] == CFG and loaded.config.state_used == (3, 4)
    assert isinstance(loaded.config.state_used, tuple)
    assert torch.equal(mc_predict(loaded, batch, 6, seed=3), mc_predict(model, batch, 6, seed=3))


def test_old_checkpoint_without_state_used_reads_all_columns(tmp_path) -> None:
    all_cols = replace(CFG, state_used=())
    model, batch = _model(all_cols), _batch()
    d = checkpoint.save(tmp_path / "old", model)
    doc = json.loads((d / checkpoint.META).read_text())
    del doc["model_config"]["state_used"]  # as written before the field existed
    (d / checkpoint.META).write_text(json.dumps(doc))
    loaded, meta = checkpoint.load(d)
    assert meta["model_config"].state_used == () and meta["model_config"] == all_cols
    assert torch.equal(mc_predict(loaded, batch, 4, seed=0), mc_predict(model, batch, 4, seed=0))


def test_shipped_models_read_the_columns_they_were_trained_on() -> None:
    """The paper model's model.json predates state_used: it loads reading every column. The traffic
    model reads speed, acceleration, the radar's columns, the road's and the conflicts'; the one it
    was widened from (traffic48) all but the conflicts'."""
    d = shipped_model_dir("paper")
    assert "state_used" not in json.loads((d / checkpoint.META).read_text())["model_config"]
    model, meta = checkpoint.load(d)
    cfg = meta["model_config"]
    assert cfg.state_used == ()
    assert model.state_branch.ih.weight.shape[1] == cfg.state_dim + cfg.action_dim == cfg.state_input_dim
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS
    from risk_plugin.sim.radar import RADAR_COLUMNS
    from risk_plugin.sim.road import ROAD_COLUMNS

    for name, extra in (("traffic", CONFLICT_COLUMNS), ("traffic48", ())):
        model, meta = checkpoint.load(shipped_model_dir(name))
        cfg = meta["model_config"]
        assert [meta["state_columns"][i] for i in cfg.state_used] == ["speed_mps", "accel_mps2", *RADAR_COLUMNS,
                                                                      *ROAD_COLUMNS, *extra]
        n_state = 2 + len(RADAR_COLUMNS) + len(ROAD_COLUMNS) + len(extra)
        assert model.state_branch.ih.weight.shape[1] == n_state + cfg.action_dim == cfg.state_input_dim


def _data(**over):
    return SimpleNamespace(**{"state_columns": COLUMNS, "image_size": 32, "state_dim": 5, "action_dim": 2, **over})


def test_model_for_maps_names_to_indices() -> None:
    base = ModelConfig()
    cfg = model_for(base, _data(), ("dash",), "images+state+action", ("speed_mps", "accel_mps2"))
    assert (cfg.state_used, cfg.state_dim, cfg.image_size, cfg.cameras) == ((3, 4), 5, 32, ("dash",))
    assert model_for(base, _data(), ("dash",), "images+state", ("accel_mps2", "x_m")).state_used == (4, 0)
    # no names: the base config's choice stands (all columns by default)
    assert model_for(base, _data(), ("dash",), "images+state+action").state_used == ()
    assert model_for(replace(base, state_used=(1,)), _data(), ("dash",), "images+state").state_used == (1,)


def test_model_for_refuses_names_not_in_the_data() -> None:
    with pytest.raises(UserError) as err:
        model_for(ModelConfig(), _data(), ("dash",), "images+state", ("speed_mps", "yaw_rate", "lane"))
    assert str(err.value) == ("--state-columns: yaw_rate, lane not in the data's state columns "
                              "(x_m, y_m, heading_rad, speed_mps, accel_mps2)")
    with pytest.raises(UserError, match=r"^model config: state_used must be distinct .* got \[3, 3\]$"):
        model_for(ModelConfig(), _data(), ("dash",), "images+state", ("speed_mps", "speed_mps"))
    # a base config's indices that the data has no column for
    with pytest.raises(UserError, match=r"^model config: state_used .* in \[0, 2\), got \[3\]$"):
        model_for(replace(ModelConfig(), state_used=(3,)), _data(state_columns=COLUMNS[:2], state_dim=2),
                  ("dash",), "images+state")
