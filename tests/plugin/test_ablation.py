"""Mean ablation: withheld cameras give the branch's fitted mean, withheld sensors their training mean."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from risk_plugin.errors import UserError
from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict
from risk_plugin.model.familiarity import Familiarity, GaussianFit, camera_columns
from risk_plugin.plugin.ablation import build_ablation, check_ablation

CFG = ModelConfig(cameras=("left", "dash"), image_size=32, state_dim=4, action_dim=2, stem_stride=8, filters=4,
                  stem_channels=4, lstm_hidden=8, head_hidden=8, mc_scope="head")
# the state row: two ego columns, one radar column, one conflict column
META = {"cameras": ["left", "dash"], "state_columns": ["speed_mps", "accel_mps2", "radar_range_m", "conflict_gap_s"]}
CONV = 4 * 4 * 2 * 4  # grid 4x4 (32 / 8), 2 cameras, 4 filters


def _batch(b: int = 3):
    g = torch.Generator().manual_seed(0)
    return {"images": torch.randint(0, 256, (b, 2, 5, 3, 32, 32), generator=g, dtype=torch.uint8),
            "state": torch.randn(b, 5, 4, generator=g), "action": torch.randn(b, 5, 2, generator=g)}


def _model() -> DPM:
    torch.manual_seed(0)
    model = DPM(CFG).eval()
    model.set_normalization(state_mean=torch.tensor([10.0, 0.5, 40.0, 3.0]), state_std=torch.tensor([2.0, 1.0, 5.0, 1.5]),
                            action_mean=torch.tensor([12.0, 0.25]), action_std=torch.tensor([3.0, 0.5]))
    return model


def test_unknown_groups_and_groups_the_model_does_not_read_are_refused_in_one_line():
    assert check_ablation(("cameras", "dash", "ego", "radar", "conflict"), META) == \
        ("cameras", "dash", "ego", "radar", "conflict")
    with pytest.raises(UserError, match="unknown --ablate 'lidar'.*left, dash"):
        check_ablation(("lidar",), META)
    with pytest.raises(UserError, match="reads no road columns"):
        check_ablation(("road",), META)


def test_a_filled_camera_branch_gives_its_fill_and_leaves_the_other_camera_alone():
    model, batch = _model(), _batch()
    cols = camera_columns(CFG)
    plain: dict = {}
    p_plain = mc_predict(model, batch, 4, seed=1, features_out=plain)
    fill = torch.full((CONV,), float("nan"))
    fill[cols["dash"]] = torch.arange(len(cols["dash"]), dtype=torch.float32) / 100.0
    filled: dict = {}
    p_filled = mc_predict(model, batch, 4, seed=1, features_out=filled, conv_fill=fill)
    f, f0 = filled["fused"].numpy(), plain["fused"].numpy()
    # the dash columns are the fill in every row; the left camera's and the state branch's are untouched
    assert np.allclose(f[:, cols["dash"]], (np.arange(len(cols["dash"])) / 100.0)[None, :])
    assert np.array_equal(f[:, cols["left"]], f0[:, cols["left"]]) and np.array_equal(f[:, CONV:], f0[:, CONV:])
    # every row now has the same dash part, and the risk changed
    assert not torch.allclose(p_plain, p_filled)
    # an all-NaN fill withholds nothing
    same = mc_predict(model, batch, 4, seed=1, conv_fill=torch.full((CONV,), float("nan")))
    assert torch.equal(same, p_plain)


def test_withheld_sensors_standardise_to_zero_and_the_action_to_its_mean():
    model = _model()
    abl = build_ablation(("radar", "ego"), model, META)
    state = np.random.default_rng(0).normal(size=(2, 5, 4)).astype(np.float32)
    action = np.ones((2, 5, 2), dtype=np.float32)
    s, a = abl.apply_inputs(state, action)
    # speed, acceleration and the radar column sit at the means 10, 0.5, 40; the conflict column is kept
    assert np.array_equal(s[..., 0], np.full((2, 5), 10.0)) and np.array_equal(s[..., 2], np.full((2, 5), 40.0))
    assert np.array_equal(s[..., 1], np.full((2, 5), 0.5)) and np.array_equal(s[..., 3], state[..., 3])
    z = (torch.from_numpy(s) - model.state_mean) / model.state_std
    assert torch.equal(z[..., :3], torch.zeros(2, 5, 3))
    assert np.array_equal(a, np.broadcast_to(np.array([12.0, 0.25], dtype=np.float32), (2, 5, 2)))
    assert np.array_equal(state[..., 0], np.random.default_rng(0).normal(size=(2, 5, 4)).astype(np.float32)[..., 0])  # a copy
    assert abl.conv_fill is None


def test_withheld_cameras_take_each_cameras_fitted_mean_and_need_a_per_camera_fit():
    model = _model()
    with pytest.raises(UserError, match="familiarity fit per camera"):
        build_ablation(("cameras",), model, META)
    cols = camera_columns(CFG)

    def fit(value: float, cam: str) -> GaussianFit:
        n = len(cols[cam])
        return GaussianFit(np.full(n, value), np.eye(n)[:1], np.ones(1), 1.0, 1.0, cols[cam])

    model.familiarity = Familiarity({"fused@left": fit(0.25, "left"), "fused@dash": fit(-0.5, "dash")}, {})
    both = build_ablation(("cameras",), model, META).conv_fill.numpy()
    assert np.all(both[cols["left"]] == 0.25) and np.all(both[cols["dash"]] == -0.5)
    one = build_ablation(("dash",), model, META).conv_fill.numpy()
    assert np.all(np.isnan(one[cols["left"]])) and np.all(one[cols["dash"]] == -0.5)
