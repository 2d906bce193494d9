"""Platt scaling: the fit against an answer worked out by hand and a known generating model, the
map on every MC pass, its round trip through a checkpoint and the refusals of a bad block."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from risk_plugin.errors import UserError
from risk_plugin.model.calibration import IDENTITY, Calibration, fit_platt, from_meta, logit
from risk_plugin.model.checkpoint import load, read_meta, save, weights_sha256
from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict

CFG = ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                  stem_stride=8, filters=4, lstm_hidden=6, head_hidden=8)


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.asarray(z, dtype=np.float64)))


def test_fit_two_groups_by_hand():
    # Two values of p, logits 0 and 1. With two parameters and two groups the maximum-likelihood
    # fit reproduces each group's rate exactly: bias = logit(0.2), scale + bias = logit(0.5) = 0.
    p = np.r_[np.full(1000, 0.5), np.full(1000, _sigmoid(1.0))]
    y = np.r_[np.arange(1000) < 200, np.arange(1000) < 500]
    cal = fit_platt(p, y)
    assert cal.bias == pytest.approx(math.log(0.2 / 0.8), abs=1e-9)
    assert cal.scale == pytest.approx(-math.log(0.2 / 0.8), abs=1e-9)
    assert cal.apply(np.array([0.5, _sigmoid(1.0)])) == pytest.approx([0.2, 0.5], abs=1e-9)


def test_fit_recovers_the_generating_map():
    rng = np.random.default_rng(0)
    z = rng.uniform(-4, 4, 200_000)
    y = rng.random(z.size) < _sigmoid(0.6 * z - 2.5)  # a score too confident and too high: the usual case
    cal = fit_platt(_sigmoid(z), y)
    assert cal.scale == pytest.approx(0.6, abs=0.02) and cal.bias == pytest.approx(-2.5, abs=0.03)


def test_identity_and_composition():
    p = np.array([1e-4, 0.1, 0.5, 0.9])
    assert IDENTITY.is_identity and IDENTITY.apply(p) == pytest.approx(p, rel=1e-9)
    first, second = Calibration(scale=2.0, bias=-1.0), Calibration(scale=0.5, bias=0.25)
    # second(first(p)): 0.5 * (2 z - 1) + 0.25 = z - 0.25
    both = second.after(first)
    assert (both.scale, both.bias) == (1.0, -0.25)
    assert both.apply(p) == pytest.approx(second.apply(first.apply(p)), rel=1e-9)
    assert logit(np.array([0.0, 1.0])) == pytest.approx([math.log(1e-12), -math.log(1e-12)], rel=1e-5)  # clipped


@pytest.mark.parametrize(("p", "y", "message"), [
    (np.array([0.1, 0.2]), np.array([0, 0]), "both outcomes"),
    (np.array([0.1, np.nan]), np.array([0, 1]), "NaN"),
    (np.array([0.1, 0.2, 0.3]), np.array([0, 1]), "3 probabilities but 2 labels"),
    (np.array([]), np.array([]), "no rows"),
    (np.r_[np.full(50, 0.1), np.full(50, 0.9)], np.r_[np.arange(50) < 40, np.arange(50) < 10], "invert"),
])
def test_fit_refuses(p, y, message):
    with pytest.raises(UserError, match=message):
        fit_platt(p, y)


def _batch():
    g = torch.Generator().manual_seed(1)
    return {"images": torch.randint(0, 256, (3, 1, 5, 3, 32, 32), generator=g, dtype=torch.uint8),
            "state": torch.randn(3, 5, 3, generator=g), "action": torch.randn(3, 5, 2, generator=g)}


def test_mc_predict_maps_every_pass():
    torch.manual_seed(0)
    model = DPM(CFG).eval()
    raw = mc_predict(model, _batch(), 8, seed=3).double().numpy()
    model.calibration = Calibration(scale=0.5, bias=-2.0)
    got = mc_predict(model, _batch(), 8, seed=3).double().numpy()
    want = _sigmoid(0.5 * logit(raw) - 2.0)
    assert got.shape == (8, 3) and got == pytest.approx(want, abs=1e-6)
    # the deterministic net too
    model.calibration = IDENTITY
    raw0 = mc_predict(model, _batch(), 0, seed=0).double().numpy()
    model.calibration = Calibration(scale=0.5, bias=-2.0)
    assert mc_predict(model, _batch(), 0, seed=0).double().numpy() == pytest.approx(_sigmoid(0.5 * logit(raw0) - 2),
                                                                                   abs=1e-6)


def test_checkpoint_round_trip_keeps_the_calibration_and_the_weights(tmp_path):
    torch.manual_seed(0)
    model = DPM(CFG).eval()
    plain = save(tmp_path / "plain", model, {"note": "x"})
    assert "calibration" not in read_meta(plain) and load(plain)[0].calibration == IDENTITY
    model.calibration = Calibration(scale=0.7, bias=-3.0)
    d = save(tmp_path / "cal", model, {"note": "x"}, calibration_provenance={"rows": 12})
    meta = json.loads((d / "model.json").read_text())
    assert meta["calibration"] == {"scale": 0.7, "bias": -3.0, "rows": 12}
    again, _ = load(d)
    assert again.calibration == Calibration(scale=0.7, bias=-3.0)
    assert torch.equal(mc_predict(again, _batch(), 4, seed=1), mc_predict(model, _batch(), 4, seed=1))
    assert weights_sha256(d) == weights_sha256(plain)  # the same weights: a calibration is no retraining
    with pytest.raises(ValueError, match="reserved"):
        save(tmp_path / "x", model, {"calibration": {"scale": 1.0, "bias": 0.0}})


@pytest.mark.parametrize(("block", "message"), [
    ("yes", "calibration must be an object"),
    ({"scale": "1", "bias": 0.0}, "calibration.scale must be a finite number"),
    ({"scale": 1.0}, "calibration.bias must be a finite number"),
    ({"scale": float("nan"), "bias": 0.0}, "calibration.scale must be a finite number"),
    ({"scale": -1.0, "bias": 0.0}, "calibration.scale must be > 0"),
])
def test_bad_calibration_block_is_one_line(tmp_path, block, message):
    assert from_meta({}) == IDENTITY
    with pytest.raises(UserError, match=message):
        from_meta({"calibration": block})
    d = save(tmp_path / "m", DPM(CFG), {})
    meta = json.loads((d / "model.json").read_text())
    meta["calibration"] = block
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=message):
        load(d)
