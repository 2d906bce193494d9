"""Familiarity: the probabilistic-PCA Mahalanobis distance worked out by hand, the moments, the fit's
threshold, the file it travels in (and every way that file can be wrong), and the checkpoint round trip."""
from __future__ import annotations

import hashlib
import json
import re

import numpy as np
import pytest
import torch

from risk_plugin.errors import UserError
from risk_plugin.model import checkpoint
from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict
from risk_plugin.model.familiarity import (
    CLASS_SEP,
    FILE,
    FeatureMoments,
    GaussianFit,
    feature_dims,
    fit_familiarity,
    load_familiarity,
    save_familiarity,
    to_tensors,
)

DIMS = {"fused": 5, "hidden": 3}  # a fake model's feature widths (load_familiarity's feature_dims)


def _rows(n: int, stds, *, seed: int = 0, mean=None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, len(stds))) * np.asarray(stds, dtype=np.float64)
    return x + (0.0 if mean is None else np.asarray(mean, dtype=np.float64))


def _cov_of(mean, comps, variances, s2) -> np.ndarray:
    """The covariance a probabilistic-PCA fit stands for: its components' variances plus s2 elsewhere."""
    d = mean.shape[0]
    return comps.T @ np.diag(variances) @ comps + s2 * (np.eye(d) - comps.T @ comps)


def _fam(seed: int = 0):
    rows = {"fused": [_rows(300, [3.0, 2.0, 1.0, 0.5, 0.2], seed=seed)],
            "hidden": [_rows(300, [1.0, 4.0, 0.3], seed=seed + 1)]}
    return fit_familiarity(rows, components=2, quantile=0.9, provenance={"fitted_on": ["here"]})


# -- the distance by hand ---------------------------------------------------------------------------
def test_d2_by_hand_axis_component():
    # one kept direction e1 with variance 4; the other two share the residual variance 1
    fit = GaussianFit(mean=np.zeros(3), components=np.array([[1.0, 0.0, 0.0]]), variances=np.array([4.0]),
                      residual_variance=1.0, threshold_d2=1.5)
    x = np.array([[2.0, 1.0, 1.0],    # 2^2/4 + (1 + 1)/1 = 3
                  [0.0, 0.0, 0.0],    # at the mean: 0
                  [-4.0, 0.0, 3.0]])  # 16/4 + 9/1 = 13
    np.testing.assert_allclose(fit.d2(x), [3.0, 0.0, 13.0])
    np.testing.assert_allclose(fit.score(x), [2.0, 0.0, 13.0 / 1.5])  # d2 / threshold


def test_d2_by_hand_oblique_component_and_mean():
    # kept direction (1, 1, 0)/sqrt2 with variance 2, residual variance 0.5, mean (1, 0, -1)
    v = np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2.0)
    fit = GaussianFit(mean=np.array([1.0, 0.0, -1.0]), components=v, variances=np.array([2.0]),
                      residual_variance=0.5, threshold_d2=3.0)
    # z = x - mean = (1, 1, 1): projection sqrt2 -> 2/2 = 1; residual |z|^2 - 2 = 1 -> 1/0.5 = 2; d2 = 3
    # z = (1, -1, 0): orthogonal to v -> residual 2 -> 2/0.5 = 4
    x = np.array([[2.0, 1.0, 0.0], [2.0, -1.0, -1.0]])
    np.testing.assert_allclose(fit.d2(x), [3.0, 4.0])
    np.testing.assert_allclose(fit.score(x), [1.0, 4.0 / 3.0])


def test_d2_refuses_features_of_another_width():
    fit = GaussianFit(np.zeros(3), np.eye(3)[:1], np.ones(1), 1.0, 1.0)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        fit.d2(np.zeros((2, 4)))


def test_all_but_one_components_is_the_exact_mahalanobis_distance():
    stds = [3.0, 2.0, 1.0, 0.5]
    x = _rows(500, stds, seed=1)
    m = FeatureMoments(4)
    m.add(x)
    mean, comps, variances, s2 = m.fit(components=3)  # D - 1 kept: the residual is one direction
    fit = GaussianFit(mean, comps, variances, s2, 1.0)
    mu, cov = x.mean(axis=0), np.cov(x, rowvar=False)
    q = _rows(20, [4.0] * 4, seed=2)
    z = q - mu
    exact = np.einsum("nd,de,ne->n", z, np.linalg.inv(cov), z)
    np.testing.assert_allclose(fit.d2(q), exact, rtol=1e-8)
    # the fitted variances are the known ones (sorted), within sampling error
    np.testing.assert_allclose(np.r_[variances, s2], np.square(stds), rtol=0.15)
    # one component only is not the full distance (the two middle directions then share one variance)
    m1 = GaussianFit(*m.fit(components=1), 1.0)
    assert not np.allclose(m1.d2(q), exact, rtol=1e-3)


def test_components_are_capped_at_d_minus_1_and_rows_minus_1():
    m = FeatureMoments(4)
    m.add(_rows(50, [1.0, 2.0, 3.0, 4.0]))
    assert m.fit(components=100)[1].shape == (3, 4)
    m = FeatureMoments(4)
    m.add(_rows(3, [1.0, 2.0, 3.0, 4.0]))  # 3 rows span 2 directions around their mean
    _, comps, _, _ = m.fit(components=100)
    assert comps.shape == (2, 4)
    np.testing.assert_allclose(comps @ comps.T, np.eye(2), atol=1e-10)  # rows orthonormal


# -- moments ------------------------------------------------------------------------------------------
def test_moments_in_chunks_equal_numpy_on_all_rows():
    x = _rows(10, [2.0, 1.0, 0.5], seed=3, mean=[10.0, -5.0, 1.0])
    chunked = FeatureMoments(3)
    for part in (x[:3], x[3:4], x[4:]):
        chunked.add(part)
    whole = FeatureMoments(3)
    whole.add(x)
    assert chunked.n == 10
    for m in (chunked, whole):
        mean, comps, variances, s2 = m.fit(components=2)  # D - 1: the fit holds the whole covariance
        np.testing.assert_allclose(mean, np.mean(x, axis=0), rtol=1e-12)
        np.testing.assert_allclose(_cov_of(mean, comps, variances, s2), np.cov(x, rowvar=False, ddof=1),
                                   rtol=1e-9, atol=1e-12)


def test_moments_refuse_nan_and_inf_and_keep_what_they_had():
    m = FeatureMoments(2)
    m.add(np.array([[1.0, 2.0], [3.0, 4.0]]))
    for bad in (np.array([[np.nan, 1.0]]), np.array([[1.0, np.inf]])):
        with pytest.raises(ValueError, match="NaN"):
            m.add(bad)
    assert m.n == 2
    np.testing.assert_allclose(m.fit(components=1)[0], [2.0, 3.0])  # the refused rows left no trace


@pytest.mark.parametrize("n", [0, 1])
def test_moments_need_two_rows(n):
    m = FeatureMoments(3)
    if n:
        m.add(np.ones((n, 3)))
    with pytest.raises(UserError, match="at least 2"):
        m.fit(components=1)


# -- fit_familiarity ----------------------------------------------------------------------------------
def test_threshold_is_the_quantile_of_the_fitted_rows_own_d2():
    stds = [3.0, 2.0, 1.0, 0.5, 0.2]
    parts = [_rows(700, stds, seed=4), _rows(600, stds, seed=5), _rows(700, stds, seed=6)]
    fam = fit_familiarity({"fused": parts}, components=2, quantile=0.9)
    fit = fam.fits["fused"]
    allrows = np.concatenate(parts)
    assert fit.threshold_d2 == pytest.approx(np.quantile(fit.d2(allrows), 0.9))
    share = float(np.mean(fit.score(allrows) >= 1.0))
    assert share == pytest.approx(0.1, abs=0.02)
    # rows far from the data are far less familiar than the cutoff
    far = allrows[:50] + 30.0
    assert fit.score(far).min() > 50.0
    assert fam.block["rows"] == 2000 and fam.block["quantile"] == 0.9 and fam.block["features"] == ["fused"]


def test_fit_per_kind_and_provenance_in_the_block():
    fam = _fam()
    assert sorted(fam.fits) == ["fused", "hidden"]
    assert fam.fits["fused"].dim == 5 and fam.fits["hidden"].dim == 3
    assert fam.block["features"] == ["fused", "hidden"] and fam.block["fitted_on"] == ["here"]
    # Familiarity.score reads the named kind, a torch tensor as well as an array
    x = _rows(4, [1.0] * 3, seed=9)
    np.testing.assert_allclose(fam.score({"hidden": torch.from_numpy(x)}, "hidden"), fam.fits["hidden"].score(x))


@pytest.mark.parametrize("quantile", [0.2, 1.0, 0.4999])
def test_invalid_quantile_is_a_user_error(quantile):
    with pytest.raises(UserError, match="quantile"):
        fit_familiarity({"fused": [_rows(20, [1.0, 1.0])]}, quantile=quantile)


def test_no_rows_of_a_kind_is_a_user_error():
    with pytest.raises(UserError, match="no fused feature rows"):
        fit_familiarity({"fused": [np.zeros((0, 3))]})


def test_class_conditional_score_is_the_nearer_class(tmp_path):
    calm = _rows(400, [1.0, 1.0, 1.0], seed=10, mean=[-10.0, 0.0, 0.0])
    coll = _rows(100, [1.0, 1.0, 1.0], seed=11, mean=[10.0, 0.0, 0.0])
    fam = fit_familiarity({"fused": [calm], f"fused{CLASS_SEP}collision": [coll]}, components=1, quantile=0.9)
    assert fam.block["rows"] == 500  # both classes' windows
    assert fam.has("fused") and not fam.has("hidden")
    probe = np.array([[-10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    each = [fam.fits[k].score(probe) for k in ("fused", f"fused{CLASS_SEP}collision")]
    got = fam.score({"fused": probe})
    np.testing.assert_array_equal(got, np.minimum(*each))
    assert got[0] < 1.0 and got[1] < 1.0 and got[2] > 5.0  # each centre is familiar, the gap is not
    assert each[0][1] > 50.0  # the collision centre, under the calm Gaussian alone, is far out
    with pytest.raises(KeyError):
        fam.score({"hidden": probe}, "hidden")
    # the class fits travel in the file like the plain ones
    block = save_familiarity(tmp_path, fam)
    assert block["features"] == ["fused", f"fused{CLASS_SEP}collision"]
    back = load_familiarity(tmp_path, block, feature_dims={"fused": 3})
    np.testing.assert_allclose(back.score({"fused": probe}), got, rtol=1e-5)
    with pytest.raises(UserError, match=re.escape("fit is for 3-wide features, the model's are 4")):
        load_familiarity(tmp_path, block, feature_dims={"fused": 4})


# -- the file ------------------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    fam = _fam()
    block = save_familiarity(tmp_path, fam)
    data = (tmp_path / FILE).read_bytes()
    assert block["sha256"] == hashlib.sha256(data).hexdigest() and block["file"] == FILE
    back = load_familiarity(tmp_path, json.loads(json.dumps(block)), feature_dims=DIMS)  # as model.json holds it
    assert sorted(back.fits) == ["fused", "hidden"]
    for kind, x in (("fused", _rows(30, [5.0] * 5, seed=7)), ("hidden", _rows(30, [5.0] * 3, seed=8))):
        f = fam.fits[kind]
        # stored as float32: the loaded fit is the float32 rounding of the fitted one, exactly
        f32 = GaussianFit(*(a.astype(np.float32).astype(np.float64) for a in (f.mean, f.components, f.variances)),
                          float(np.float32(f.residual_variance)), float(np.float32(f.threshold_d2)))
        np.testing.assert_array_equal(back.fits[kind].score(x), f32.score(x))
        np.testing.assert_allclose(back.fits[kind].score(x), f.score(x), rtol=1e-5)
    # and saving what was loaded writes the same bytes (float32 -> float32 is exact)
    again = tmp_path / "again"
    again.mkdir()
    assert save_familiarity(again, back)["sha256"] == block["sha256"]


def test_corrupt_file_is_a_user_error(tmp_path):
    block = save_familiarity(tmp_path, _fam())
    path = tmp_path / FILE
    data = bytearray(path.read_bytes())
    data[:8] = b"\xff" * 8  # the header length: absurd
    path.write_bytes(bytes(data))
    block["sha256"] = hashlib.sha256(bytes(data)).hexdigest()  # so the sha check is not what catches it
    with pytest.raises(UserError, match="corrupt"):
        load_familiarity(tmp_path, block, feature_dims=DIMS)


def test_changed_bytes_fail_the_sha256(tmp_path):
    block = save_familiarity(tmp_path, _fam())
    path = tmp_path / FILE
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # one bit of the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(UserError, match="sha256"):
        load_familiarity(tmp_path, block, feature_dims=DIMS)


def test_missing_file_is_a_user_error(tmp_path):
    block = save_familiarity(tmp_path, _fam())
    (tmp_path / FILE).unlink()
    with pytest.raises(UserError, match="cannot be read"):
        load_familiarity(tmp_path, block, feature_dims=DIMS)


def test_width_mismatch_is_a_user_error(tmp_path):
    block = save_familiarity(tmp_path, _fam())
    with pytest.raises(UserError, match=r"'fused' fit is for 5-wide features, the model's are 6"):
        load_familiarity(tmp_path, block, feature_dims={"fused": 6, "hidden": 3})
    with pytest.raises(UserError, match=r"'hidden' fit .* model's are None"):
        load_familiarity(tmp_path, block, feature_dims={"fused": 5})


def test_bad_blocks_are_user_errors(tmp_path):
    block = save_familiarity(tmp_path, _fam())
    for bad in (None, [1], {**block, "file": "other.safetensors"}):
        with pytest.raises(UserError, match="familiarity must be an object"):
            load_familiarity(tmp_path, bad, feature_dims=DIMS)
    with pytest.raises(UserError, match="no complete 'extra' fit"):
        load_familiarity(tmp_path, {**block, "features": ["fused", "extra"]}, feature_dims=DIMS)
    with pytest.raises(UserError, match="no 'fused' features"):
        load_familiarity(tmp_path, {**block, "features": ["hidden"]}, feature_dims=DIMS)


def _write_tensors(directory, tensors) -> dict:
    from safetensors.torch import save as st_save

    data = st_save(tensors)
    (directory / FILE).write_bytes(data)
    return {"file": FILE, "features": ["fused"], "sha256": hashlib.sha256(data).hexdigest()}


@pytest.mark.parametrize("where", ["mean", "components", "variances", "s2_nan", "threshold_zero", "variance_zero"])
def test_nan_or_nonpositive_values_are_user_errors(tmp_path, where):
    t = {k: v for k, v in to_tensors(_fam()).items() if k.startswith("fused.")}
    if where in ("mean", "components", "variances"):
        t[f"fused.{where}"].view(-1)[0] = float("nan")
    elif where == "s2_nan":
        t["fused.scalars"][0] = float("nan")
    elif where == "threshold_zero":
        t["fused.scalars"][1] = 0.0
    else:
        t["fused.variances"][1] = 0.0
    block = _write_tensors(tmp_path, t)
    with pytest.raises(UserError, match=r"NaN/inf or a variance <= 0"):
        load_familiarity(tmp_path, block, feature_dims=DIMS)


# -- with a model ---------------------------------------------------------------------------------------
def _batch(b: int, *, seed: int = 0, k: int = 1, size: int = 32, t: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.randint(0, 256, (b, k, t, 3, size, size), dtype=torch.uint8, generator=g),
            "state": torch.randn(b, t, 10, generator=g), "action": torch.randn(b, t, 2, generator=g)}


def _features(model: DPM, batch) -> dict[str, torch.Tensor]:
    d: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        logits = model(batch["images"], batch["state"], batch["action"], n_samples=0, features_out=d)
    d["logits"] = logits
    return d


def test_features_are_what_the_head_reads(tiny_model_dir):
    model, _ = checkpoint.load(tiny_model_dir)
    # 1 camera x 4 filters x (32/8)^2 grid + 8 LSTM units; head_hidden 8
    # and 7 image statistics of its one camera
    assert feature_dims(model) == {"fused": 1 * 4 * 4 * 4 + 8, "hidden": 8, "image": 7}
    batch = _batch(6)
    d = _features(model, batch)
    assert d["fused"].shape == (6, 72) and d["hidden"].shape == (6, 8)
    with torch.no_grad():
        np.testing.assert_allclose(d["hidden"].numpy(), model.head_fc(d["fused"]).numpy(), rtol=1e-5, atol=1e-6)
        logits = model.head_out(torch.relu(d["hidden"])).view(1, -1)
    np.testing.assert_allclose(d["logits"].numpy(), logits.numpy(), rtol=1e-5, atol=1e-6)
    # a Gal-scope model's stochastic passes rerun the branches: no deterministic features then
    empty: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        model(batch["images"], batch["state"], batch["action"], n_samples=2, features_out=empty)
    assert empty == {}


def test_checkpoint_carries_the_fit(tiny_model_dir, tmp_path):
    model, meta = checkpoint.load(tiny_model_dir)
    assert model.familiarity is None
    d = _features(model, _batch(40, seed=1))
    fam = fit_familiarity({k: [d[k].numpy().astype(np.float64)] for k in ("fused", "hidden")},
                          components=8, quantile=0.9)
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    fitted = checkpoint.save(tmp_path / "fitted", model, keep, familiarity=fam)
    m2, meta2 = checkpoint.load(fitted)
    assert m2.familiarity is not None and meta2["note"] == "untrained, for tests"
    assert meta2["familiarity"]["sha256"] == hashlib.sha256((fitted / FILE).read_bytes()).hexdigest()
    probe = _features(m2, _batch(5, seed=2))
    for kind in ("fused", "hidden"):
        np.testing.assert_allclose(m2.familiarity.score(probe, kind), fam.score(probe, kind), rtol=1e-5)
    # the fitted rows score below 1 in about 90 % of cases (the 0.9 quantile), reloaded too
    assert np.mean(m2.familiarity.score(d) < 1.0) == pytest.approx(0.9, abs=0.05)

    # saved again with the default familiarity="model": the model's own fit goes along, bytes unchanged
    keep2 = {k: v for k, v in meta2.items() if k not in checkpoint.RESERVED}
    copy = checkpoint.save(tmp_path / "copy", m2, keep2)
    m3, meta3 = checkpoint.load(copy)
    assert m3.familiarity is not None
    assert meta3["familiarity"]["sha256"] == meta2["familiarity"]["sha256"]
    np.testing.assert_array_equal(m3.familiarity.score(probe), m2.familiarity.score(probe))

    # familiarity=None: no fit written, none named, none loaded
    bare = checkpoint.save(tmp_path / "bare", m2, keep2, familiarity=None)
    assert not (bare / FILE).exists()
    assert "familiarity" not in json.loads((bare / checkpoint.META).read_text())
    assert checkpoint.load(bare)[0].familiarity is None


def test_checkpoint_with_a_width_mismatched_fit_is_refused(tiny_model_dir, tmp_path):
    model, meta = checkpoint.load(tiny_model_dir)
    wrong = fit_familiarity({"fused": [_rows(50, [1.0] * 7)]}, components=2)  # 7-wide, the model's are 72
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    out = checkpoint.save(tmp_path / "wrong", model, keep, familiarity=wrong)
    with pytest.raises(UserError, match="7-wide features, the model's are 72"):
        checkpoint.load(out)


def _model(scope: str) -> DPM:
    torch.manual_seed(0)
    cfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=10, action_dim=2, stem_stride=8, filters=4,
                      stem_channels=4, lstm_hidden=8, head_hidden=8, mc_scope=scope)
    return DPM(cfg).eval()


@pytest.mark.parametrize("scope", ["head", "gal"])
@pytest.mark.parametrize("max_rows", [None, 12])
def test_mc_predict_features_change_nothing(scope, max_rows):
    model = _model(scope)
    batch = _batch(4, seed=3)
    plain = mc_predict(model, batch, 10, seed=5, max_rows=max_rows)
    d: dict[str, torch.Tensor] = {}
    with_features = mc_predict(model, batch, 10, seed=5, max_rows=max_rows, features_out=d)
    torch.testing.assert_close(with_features, plain, rtol=0, atol=0)
    assert float(plain.std(dim=0).max()) > 0  # the passes differ: dropout is on
    # the features are those of the deterministic net
    det = _features(model, batch)
    torch.testing.assert_close(d["fused"], det["fused"])
    torch.testing.assert_close(d["hidden"], det["hidden"])
    # n_samples=0: the deterministic probabilities, features as well
    d0: dict[str, torch.Tensor] = {}
    p0 = mc_predict(model, batch, 0, seed=5, features_out=d0)
    torch.testing.assert_close(p0, torch.sigmoid(det["logits"]))
    torch.testing.assert_close(d0["fused"], det["fused"])


# -- a fit per camera (issue 33: one dead camera is not averaged away) ------------------------------
def test_camera_columns_follow_the_convlstm_layout_by_hand():
    from types import SimpleNamespace

    from risk_plugin.model.familiarity import camera_columns

    # 2 cameras, 2 filters, a 2x2 grid: the flat order is (cell, camera, filter)
    cols = camera_columns(SimpleNamespace(cameras=("left", "dash"), filters=2, grid=2))
    assert cols["left"].tolist() == [0, 1, 4, 5, 8, 9, 12, 13]
    assert cols["dash"].tolist() == [2, 3, 6, 7, 10, 11, 14, 15]


def test_camera_columns_match_the_models_fused_features():
    import torch

    from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict
    from risk_plugin.model.familiarity import camera_columns

    cfg = ModelConfig(cameras=("left", "dash"), image_size=32, state_dim=4, action_dim=2, stem_stride=8,
                      filters=4, stem_channels=4, lstm_hidden=8, head_hidden=8, mc_scope="head")
    torch.manual_seed(0)
    model = DPM(cfg).eval()
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (2, 2, 5, 3, 32, 32), generator=g, dtype=torch.uint8)
    batch = {"images": images, "state": torch.randn(2, 5, 4, generator=g), "action": torch.randn(2, 5, 2, generator=g)}
    before: dict = {}
    mc_predict(model, batch, 2, seed=0, features_out=before)
    dark = dict(batch, images=images.clone())
    dark["images"][:, 1] = 0  # the dash camera dies
    after: dict = {}
    mc_predict(model, dark, 2, seed=0, features_out=after)
    cols = camera_columns(cfg)
    changed = (before["fused"] != after["fused"]).any(dim=0).numpy()
    # only the dash camera's columns (and the state branch's, which does not see images: none) change
    assert changed[cols["dash"]].all() and not changed[cols["left"]].any()
    assert not changed[4 * 4 * 2 * 4:].any()


def test_a_window_scores_by_its_least_familiar_part_and_its_nearest_class():
    from risk_plugin.model.familiarity import Familiarity, GaussianFit

    def unit(dim, index, threshold=1.0):  # identity covariance, mean 0: d2 = |x|^2
        return GaussianFit(np.zeros(dim), np.eye(dim)[:1], np.ones(1), 1.0, threshold, np.asarray(index))

    fam = Familiarity({"fused@a": unit(2, [0, 1]), "fused@a|collision": unit(2, [0, 1], threshold=4.0),
                       "fused@b": unit(1, [2])}, {})
    x = np.array([[1.0, 1.0, 0.5], [0.0, 0.0, 3.0]])
    # row 0: part a min(2/1, 2/4) = 0.5, part b 0.25 -> 0.5; row 1: a 0, b 9 -> 9
    assert fam.score({"fused": x}).tolist() == pytest.approx([0.5, 9.0])


def test_a_per_camera_fit_round_trips_and_a_bad_index_is_refused(tmp_path):
    from risk_plugin.model.familiarity import fit_familiarity, load_familiarity, save_familiarity

    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 6))
    fam = fit_familiarity({"fused@a": [x], "fused@b": [x]}, components=2, quantile=0.9,
                          indexes={"fused@a": np.array([0, 1, 2]), "fused@b": np.array([3, 4, 5])})
    assert fam.fits["fused@a"].dim == 3 and fam.block["rows"] == 300
    block = save_familiarity(tmp_path, fam)
    back = load_familiarity(tmp_path, block, feature_dims={"fused": 6})
    assert back.fits["fused@b"].index.tolist() == [3, 4, 5]
    assert np.allclose(back.score({"fused": x}), fam.score({"fused": x}), rtol=1e-5)
    # the same file read for a model whose features are narrower than the columns it names
    with pytest.raises(UserError, match="columns outside"):
        load_familiarity(tmp_path, block, feature_dims={"fused": 5})


def test_checkpoint_save_takes_model_none_or_a_fit_for_familiarity(tmp_path, tiny_model_dir):
    from risk_plugin.model import checkpoint

    model, _ = checkpoint.load(tiny_model_dir)
    with pytest.raises(ValueError, match="familiarity must be"):
        checkpoint.save(tmp_path / "m", model, familiarity="yes")


# -- what the pictures look like: image statistics by hand ----------------------------------------------
def _window(frames) -> np.ndarray:
    """[1, 1, T, 3, H, W] uint8 from T greyscale H x W frames (0..255)."""
    f = np.asarray(frames, dtype=np.uint8)
    return np.repeat(f[:, None], 3, axis=1)[None, None]


def test_image_statistics_by_hand():
    from risk_plugin.model.familiarity import IMAGE_STATISTICS, image_statistics

    # two 2x2 grey frames: [[0, 255], [0, 255]] then the same one step brighter everywhere (51 = 0.2)
    a = np.array([[0, 255], [0, 255]])
    s = dict(zip(IMAGE_STATISTICS, image_statistics(_window([a, np.minimum(a + 51, 255)]))[0].tolist(), strict=True))
    # luminance: frame 1 mean 0.5; frame 2 (51, 255, 51, 255)/255 = 0.6 -> 0.55
    assert s["luminance"] == pytest.approx(0.55, abs=1e-6)
    # contrast: frame 1 std 0.5, frame 2 std 0.4 -> 0.45
    assert s["contrast"] == pytest.approx(0.45, abs=1e-6)
    # edges: |dx| 1.0 (frame 1), 0.8 (frame 2); |dy| 0 -> mean of log(eps + 1.0) and log(eps + 0.8)
    g1, g2 = np.log(1e-3 + 1.0), np.log(1e-3 + 0.8)
    assert s["log_gradient"] == pytest.approx((g1 + g2) / 2, abs=1e-6)
    assert s["log_sharpness"] == pytest.approx((g1 - np.log(1e-3 + 0.5) + g2 - np.log(1e-3 + 0.4)) / 2, abs=1e-6)
    # motion: two of the four pixels moved by 0.2 -> mean |dY| 0.1
    assert s["log_motion"] == pytest.approx(np.log(1e-3 + 0.1), abs=1e-6)
    assert s["red_minus_blue"] == pytest.approx(0.0, abs=1e-7)  # grey: no colour cast
    assert s["green_minus_luminance"] == pytest.approx(0.0, abs=1e-6)


def test_image_statistics_are_camera_major_and_see_colour_darkness_and_blur():
    from risk_plugin.model.familiarity import IMAGE_STATISTICS, image_columns, image_statistics
    from risk_plugin.sim.image_faults import box_blur

    rng = np.random.default_rng(0)
    scene = rng.integers(0, 256, size=(2, 3, 16, 16), dtype=np.uint8)  # T=2 colour frames
    red = scene.copy()
    red[:, 0] = 255  # the red channel saturated
    dark = (scene.astype(np.float32) * 0.3).round().astype(np.uint8)
    blurred = np.stack([box_blur(f.transpose(1, 2, 0), 5).transpose(2, 0, 1) for f in scene])
    stats = image_statistics(np.stack([scene, red, dark, blurred])[None])  # one window, 4 cameras
    s = len(IMAGE_STATISTICS)
    assert stats.shape == (1, 4 * s) and stats.dtype == np.float32
    cols = image_columns(["plain", "red", "dark", "blurred"])
    assert cols["red"].tolist() == list(range(s, 2 * s))
    per = {cam: dict(zip(IMAGE_STATISTICS, stats[0, ix].tolist(), strict=True)) for cam, ix in cols.items()}
    assert per["red"]["red_minus_blue"] > per["plain"]["red_minus_blue"] + 0.3
    assert per["dark"]["luminance"] == pytest.approx(0.3 * per["plain"]["luminance"], rel=0.01)
    # darkness scales edges and contrast alike: sharpness stays; a blur lowers it
    assert per["dark"]["log_sharpness"] == pytest.approx(per["plain"]["log_sharpness"], abs=0.05)
    assert per["blurred"]["log_sharpness"] < per["plain"]["log_sharpness"] - 0.5


def test_image_statistics_refuse_a_wrong_layout():
    from risk_plugin.model.familiarity import image_statistics

    with pytest.raises(ValueError, match=r"\[B, K, T, 3, H, W\]"):
        image_statistics(np.zeros((1, 2, 3, 8, 8), np.uint8))


def test_served_ood_is_the_least_familiar_of_the_fused_features_and_the_pictures():
    from risk_plugin.model.familiarity import Familiarity

    def unit(dim):  # identity covariance, mean 0: score = |x|^2
        return GaussianFit(np.zeros(dim), np.eye(dim)[:1], np.ones(1), 1.0, 1.0)

    fam = Familiarity({"fused": unit(2), "image": unit(1), "hidden": unit(1)}, {})
    feats = {"fused": np.array([[1.0, 0.0], [0.0, 0.5]]), "image": np.array([[0.5], [2.0]]),
             "hidden": np.array([[9.0], [9.0]])}  # hidden is not served
    assert fam.ood(feats).tolist() == pytest.approx([1.0, 4.0])
    # features kept before the pictures were scored: refused, not judged by another score
    with pytest.raises(UserError, match="image features that these features lack"):
        fam.ood({"fused": feats["fused"]})
    # a fit without an image part serves the fused score alone
    assert Familiarity({"fused": unit(2)}, {}).ood({"fused": feats["fused"]}).tolist() == pytest.approx([1.0, 0.25])


def test_feature_dims_count_the_image_statistics_per_camera(tiny_model_dir):
    from risk_plugin.model.familiarity import IMAGE_STATISTICS

    model, _ = checkpoint.load(tiny_model_dir)
    assert feature_dims(model)["image"] == len(IMAGE_STATISTICS) * len(model.config.cameras)


def _sensor_fit(columns):
    rng = np.random.default_rng(3)
    return fit_familiarity({"fused": [rng.normal(size=(200, 72))], "sensors": [rng.normal(size=(200, len(columns)))]},
                           components=4, quantile=0.9, provenance={"sensor_columns": list(columns)})


def test_a_sensor_fit_names_its_columns_and_round_trips(tmp_path):
    fam = _sensor_fit(["radar_range_m", "link_stop"])
    assert fam.sensor_columns == ("radar_range_m", "link_stop")
    block = save_familiarity(tmp_path, fam)
    back = load_familiarity(tmp_path, block, feature_dims={"fused": 72})  # the width comes from the block
    x = {"fused": np.zeros((3, 72)), "sensors": np.array([[0.0, 0.0], [0.0, 5.0], [0.0, 0.0]])}
    assert np.allclose(back.score(x, "sensors"), fam.score(x, "sensors"), rtol=1e-5)
    assert back.ood(x)[1] > back.ood(x)[0]  # the unusual sensor reading is the less familiar window
    with pytest.raises(UserError, match="sensors features that these features lack"):
        back.ood({"fused": x["fused"]})


@pytest.mark.parametrize("columns", [[], "link_stop", ["a", "a"], ["a", ""], [1]])
def test_bad_sensor_columns_are_refused_in_one_line(tmp_path, columns):
    block = save_familiarity(tmp_path, _sensor_fit(["a", "b"]))
    with pytest.raises(UserError, match="familiarity.sensor_columns must be a list of distinct column names"):
        load_familiarity(tmp_path, {**block, "sensor_columns": columns}, feature_dims={"fused": 72})


def test_a_sensor_fit_of_another_width_than_its_columns_is_refused(tmp_path):
    block = save_familiarity(tmp_path, _sensor_fit(["a", "b"]))
    with pytest.raises(UserError, match="'sensors' fit is for 2-wide features, the model's are 3"):
        load_familiarity(tmp_path, {**block, "sensor_columns": ["a", "b", "c"]}, feature_dims={"fused": 72})


def test_image_statistics_of_many_vehicles_are_each_vehicles_own():
    """Read a few vehicles at a time (for the cache), the numbers are those of each vehicle alone."""
    from risk_plugin.model.familiarity import image_statistics

    x = np.random.default_rng(3).integers(0, 256, (9, 2, 5, 3, 8, 8), dtype=np.uint8)
    alone = np.concatenate([image_statistics(x[i:i + 1]) for i in range(9)])
    np.testing.assert_array_equal(image_statistics(x), alone)
