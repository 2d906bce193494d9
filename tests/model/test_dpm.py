"""DPM: the paper's gate equations, Gal masks fixed over time, batched MC passes = separate passes."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from risk_plugin.config import from_mapping
from risk_plugin.errors import UserError
from risk_plugin.model.dpm import DPM, ModelConfig, PeepholeConvLSTMCell, mc_predict

TINY = dict(cameras=("left", "dash"), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
            stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8)


def tiny_config(**overrides: object) -> ModelConfig:
    return ModelConfig(**{**TINY, **overrides})  # type: ignore[arg-type]


def tiny_batch(cfg: ModelConfig, b: int = 3, *, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    k, s, t = len(cfg.cameras), cfg.image_size, cfg.seq_len
    return {"images": torch.randint(0, 256, (b, k, t, 3, s, s), generator=g, dtype=torch.uint8),
            "state": torch.randn(b, t, cfg.state_dim, generator=g),
            "action": torch.randn(b, t, cfg.action_dim, generator=g)}


def reference_step(x, h, c, wx, wh, b, wci, wcf, wco, pad):
    """The paper's equations, written out gate by gate with plain conv2d (NCHW, one branch)."""
    f = wci.shape[0]
    conv = [F.conv2d(x, wx[k * f:(k + 1) * f], b[k * f:(k + 1) * f], padding=pad)
            + F.conv2d(h, wh[k * f:(k + 1) * f], padding=pad) for k in range(4)]
    i = torch.sigmoid(conv[0] + wci * c)
    fg = torch.sigmoid(conv[1] + wcf * c)
    c_new = fg * c + i * torch.tanh(conv[2])
    o = torch.sigmoid(conv[3] + wco * c_new)
    return o * torch.tanh(c_new), c_new


def test_gate_equations_match_hand_written_reference() -> None:
    torch.manual_seed(0)
    cell = PeepholeConvLSTMCell(in_channels=3, filters=4, kernel=3, rows=5, cols=6)
    with torch.no_grad():
        for p in cell.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    x, h, c = torch.randn(2, 3, 5, 6), torch.randn(2, 4, 5, 6), torch.randn(2, 4, 5, 6)
    wx, wh = cell.w_x, cell.w_h
    assert wx.shape == (16, 3, 3, 3) and wh.shape == (16, 4, 3, 3)
    h_ref, c_ref = reference_step(x, h, c, wx, wh, cell.conv.bias, cell.w_ci, cell.w_cf, cell.w_co, 1)
    h_new, c_new = cell(x, (h, c))
    torch.testing.assert_close(h_new, h_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(c_new, c_ref, rtol=1e-5, atol=1e-5)
    # zero initial state: the shortcut that skips W_h*H and W_c(.)C_prev gives the same numbers
    h0, c0 = cell(x)
    h0_ref, c0_ref = reference_step(x, torch.zeros_like(h), torch.zeros_like(c), wx, wh, cell.conv.bias,
                                    cell.w_ci, cell.w_cf, cell.w_co, 1)
    torch.testing.assert_close(h0, h0_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(c0, c0_ref, rtol=1e-5, atol=1e-5)


def test_grouped_cell_is_independent_branches() -> None:
    """groups=K is K separate cells: branch g's output depends only on branch g's weights and inputs."""
    torch.manual_seed(1)
    cell = PeepholeConvLSTMCell(in_channels=2, filters=3, kernel=3, rows=4, cols=4, groups=2)
    x, h, c = torch.randn(2, 4, 4, 4), torch.randn(2, 6, 4, 4), torch.randn(2, 6, 4, 4)
    h_new, c_new = cell(x, (h, c))
    for g in range(2):
        ws = slice(g * 12, (g + 1) * 12)
        fs = slice(g * 3, (g + 1) * 3)
        h_ref, c_ref = reference_step(x[:, g * 2:(g + 1) * 2], h[:, fs], c[:, fs], cell.w_x[ws], cell.w_h[ws],
                                      cell.conv.bias[ws], cell.w_ci[fs], cell.w_cf[fs], cell.w_co[fs], 1)
        torch.testing.assert_close(h_new[:, fs], h_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(c_new[:, fs], c_ref, rtol=1e-5, atol=1e-5)


def test_peepholes_are_parameters_with_gradients() -> None:
    cfg = tiny_config()
    model = DPM(cfg)
    cell = model.convlstm[0]
    for name in ("w_ci", "w_cf", "w_co"):
        p = getattr(cell, name)
        assert isinstance(p, torch.nn.Parameter)
        assert p.shape == (len(cfg.cameras) * cfg.filters, cfg.grid, cfg.grid)
        assert any(p is q for q in model.parameters())
    loss = model(**tiny_batch(cfg), n_samples=1, generator=torch.Generator().manual_seed(0)).sum()
    loss.backward()
    for name in ("w_ci", "w_cf", "w_co"):
        grad = getattr(cell, name).grad
        assert grad is not None and grad.abs().sum() > 0


def _record_steps(model: DPM) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
    """Capture (x, h) as fed to each ConvLSTM step: both already multiplied by their masks."""
    calls: list[tuple[torch.Tensor, torch.Tensor | None]] = []
    cell = model.convlstm[-1]
    original = cell.step

    def step(x, h, c, *, peep=None):
        calls.append((x.detach().clone(), None if h is None else h.detach().clone()))
        return original(x, h, c, peep=peep)

    cell.step = step  # type: ignore[method-assign]
    return calls


def test_masks_fixed_over_time_and_resampled_per_pass() -> None:
    cfg = tiny_config(layers=2, dropout=0.5)
    model = DPM(cfg)
    calls = _record_steps(model)
    states: list[torch.Tensor] = []
    model.state_branch.hh.register_forward_hook(lambda mod, inp, out: states.append(inp[0].detach().clone()))
    batch = tiny_batch(cfg, b=1)
    model(**batch, n_samples=2, generator=torch.Generator().manual_seed(3))
    assert len(calls) == cfg.seq_len
    # layer-2 inputs (layer-1 outputs) and recurrent H are non-zero almost surely, so their zeros are the mask
    x_zero = [(x == 0) for x, _ in calls]
    h_zero = [(h == 0) for _, h in calls[1:]]
    s_zero = [(s == 0) for s in states]
    for zeros in (x_zero, h_zero, s_zero):
        assert all(torch.equal(z, zeros[0]) for z in zeros), "mask changed between time steps"
        assert zeros[0].any(), "dropout 0.5 dropped nothing"
        assert not torch.equal(zeros[0][0], zeros[0][1]), "both passes drew the same mask"


def test_deterministic_net_without_samples() -> None:
    cfg = tiny_config()
    model = DPM(cfg)
    batch = tiny_batch(cfg)
    a = model(**batch, n_samples=0)
    b = model(**batch, n_samples=0, generator=torch.Generator().manual_seed(99))
    assert a.shape == (1, 3)
    assert torch.equal(a, b)
    p = mc_predict(model, batch, 0, seed=5)
    torch.testing.assert_close(p, torch.sigmoid(a))


def test_mc_predict_reproducible_and_equal_to_separate_passes() -> None:
    cfg = tiny_config(dropout=0.3)
    model = DPM(cfg).eval()
    batch = tiny_batch(cfg, b=3)
    p1 = mc_predict(model, batch, 7, seed=11)
    p2 = mc_predict(model, batch, 7, seed=11)
    assert p1.shape == (7, 3)
    assert torch.equal(p1, p2)
    assert not torch.equal(p1, mc_predict(model, batch, 7, seed=12))
    assert p1.std(dim=0).min() > 0, "MC passes should differ"
    # the same masks, one pass and one sequence at a time, give the batched numbers
    masks = model.sample_masks(7, 3, generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        for j in range(7):
            for i in range(3):
                one = {k: v[j:j + 1, i:i + 1] for k, v in masks.items()}
                single = {k: v[i:i + 1] for k, v in batch.items()}
                logit = model(**single, n_samples=1, masks=one)
                torch.testing.assert_close(torch.sigmoid(logit)[0, 0], p1[j, i], rtol=1e-5, atol=1e-6)
    # chunked rows draw the same masks
    torch.testing.assert_close(mc_predict(model, batch, 7, seed=11, max_rows=6), p1, rtol=1e-5, atol=1e-6)


def test_stem_is_shared_across_passes() -> None:
    """The deterministic stem runs once on B rows, not n_samples * B."""
    cfg = tiny_config()
    model = DPM(cfg)
    seen: list[int] = []
    real_conv = F.conv2d

    def spy(x, w, *args, **kwargs):
        if w.shape[-1] == cfg.stem_stride and w.shape[1] == 3:
            seen.append(x.shape[0])
        return real_conv(x, w, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(F, "conv2d", spy)
    try:
        mc_predict(model, tiny_batch(cfg, b=2), 50, seed=0)
    finally:
        mp.undo()
    assert seen == [2 * cfg.seq_len]


def test_bf16_autocast_close_to_fp32() -> None:
    cfg = tiny_config()
    model = DPM(cfg)
    batch = tiny_batch(cfg)
    p32 = mc_predict(model, batch, 5, seed=1)
    p16 = mc_predict(model, batch, 5, seed=1, bf16=True)
    assert p16.dtype == torch.float32
    torch.testing.assert_close(p16, p32, atol=0.05, rtol=0)


def test_inputs_modes_and_normalisation() -> None:
    for inputs in ("images", "images+state", "images+state+action"):
        cfg = tiny_config(inputs=inputs)
        model = DPM(cfg)
        assert hasattr(model, "state_branch") == (inputs != "images")
        assert model(**tiny_batch(cfg), n_samples=2).shape == (2, 3)
    cfg = tiny_config()
    plain = DPM(cfg)
    scaled = DPM(cfg)
    scaled.load_state_dict(plain.state_dict())
    scaled.set_normalization(state_mean=torch.full((3,), 5.0), state_std=torch.full((3,), 10.0),
                             action_mean=torch.tensor([1.0, -1.0]), action_std=torch.tensor([2.0, 0.5]))
    batch = tiny_batch(cfg)
    raw = {**batch, "state": batch["state"] * 10 + 5,
           "action": batch["action"] * torch.tensor([2.0, 0.5]) + torch.tensor([1.0, -1.0])}
    torch.testing.assert_close(scaled(**raw, n_samples=0), plain(**batch, n_samples=0), rtol=1e-5, atol=1e-5)
    assert scaled.normalization()["state_mean"] == [5.0, 5.0, 5.0]


def test_bad_inputs_are_clear_errors() -> None:
    cfg = tiny_config()
    model = DPM(cfg)
    batch = tiny_batch(cfg)
    with pytest.raises(ValueError, match="images must be"):
        model(batch["images"][:, :1], batch["state"], batch["action"], n_samples=0)
    with pytest.raises(ValueError, match="state must be"):
        model(batch["images"], batch["state"][..., :2], batch["action"], n_samples=0)
    bad = {**batch, "state": batch["state"].clone()}
    bad["state"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        mc_predict(model, bad, 3, seed=0)


def test_config_validation() -> None:
    with pytest.raises(UserError, match="unknown key"):
        from_mapping(ModelConfig, {"filterz": 3})
    with pytest.raises(UserError, match="inputs must be"):
        from_mapping(ModelConfig, {"inputs": "pixels"})
    with pytest.raises(UserError, match="divisible"):
        from_mapping(ModelConfig, {"image_size": 30, "stem_stride": 4})
    cfg = from_mapping(ModelConfig, {"cameras": ["dash"], "image_size": 32})
    assert cfg.cameras == ("dash",) and cfg.grid == 4


def test_head_scope_masks_only_branch_outputs_and_head() -> None:
    cfg = tiny_config(mc_scope="head")
    assert set(DPM(cfg).mask_shapes()) == {"conv_out", "state_out", "head"}
    assert {"conv0_x", "conv0_h", "state_x", "state_h"} <= set(DPM(tiny_config()).mask_shapes())
    with pytest.raises(ValueError, match="mc_scope must be one of gal, head"):
        tiny_config(mc_scope="all")


def test_head_scope_runs_the_convlstm_once_on_b_rows() -> None:
    cfg = tiny_config(mc_scope="head", layers=2)
    model = DPM(cfg).eval()
    calls = _record_steps(model)
    p = mc_predict(model, tiny_batch(cfg, b=2), 50, seed=0)
    assert p.shape == (50, 2) and p.std(dim=0).min() > 0, "head-scope passes should still differ"
    assert [x.shape[0] for x, _ in calls] == [2] * cfg.seq_len  # B rows, not 50 * B


def test_head_scope_equals_gal_path_with_unit_branch_masks() -> None:
    """Reference: the Gal path reruns the branches for every pass; with its branch masks all ones and the
    same output/head masks it must give the head-scope fast path's numbers (fp32, 1e-5)."""
    head_cfg = tiny_config(mc_scope="head", dropout=0.3)
    head = DPM(head_cfg).eval()
    gal = DPM(tiny_config(dropout=0.3)).eval()
    gal.load_state_dict(head.state_dict())
    batch = tiny_batch(head_cfg, b=3)
    n = 6
    fast = mc_predict(head, batch, n, seed=4)
    masks = head.sample_masks(n, 3, generator=torch.Generator().manual_seed(4))
    full = {name: torch.ones(n, 3, *shape) for name, shape in gal.mask_shapes().items()}
    full.update(masks)
    with torch.no_grad():
        ref = torch.sigmoid(gal(**batch, n_samples=n, masks=full))
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
    # and a head-scope pass trains: gradients reach the ConvLSTM through the output mask
    head.train()
    head(**batch, n_samples=1, generator=torch.Generator().manual_seed(0)).sum().backward()
    assert head.convlstm[0].conv.weight.grad.abs().sum() > 0


def test_a_checkpoint_config_without_mc_scope_is_the_papers() -> None:
    cfg = from_mapping(ModelConfig, {k: v for k, v in TINY.items()}, where="model.json")
    assert cfg.mc_scope == "gal"


@pytest.mark.parametrize("scope", ["gal", "head"])
def test_one_row_of_masks_is_shared_by_every_sequence(scope: str) -> None:
    """Masks ``[n, 1, ...]`` (the plugin's bank) give what the same masks copied to every row give."""
    cfg = tiny_config(mc_scope=scope, dropout=0.3)
    model = DPM(cfg).eval()
    batch = tiny_batch(cfg, b=3)
    bank = model.sample_masks(6, 1, generator=torch.Generator().manual_seed(1))
    shared = mc_predict(model, batch, 6, seed=0, masks=bank)
    copied = mc_predict(model, batch, 6, seed=99, masks={k: v.expand(6, 3, *v.shape[2:]).contiguous()
                                                         for k, v in bank.items()})
    torch.testing.assert_close(shared, copied, rtol=1e-5, atol=1e-6)
    assert shared.std(dim=0).min() > 0
    with pytest.raises(ValueError, match="masks hold 6 passes"):
        mc_predict(model, batch, 5, seed=0, masks=bank)


@pytest.mark.parametrize("rows_of_masks", [1, 3])
def test_masked_head_fc_equals_masking_each_pass_then_the_linear_layer(rows_of_masks: int) -> None:
    """The head-scope shortcut (head_fc is linear: mask (.) z then W equals the mask times z-scaled W)
    against the literal computation: n*B masked copies, concatenated, through head_fc. A branch
    without a mask is used as is in every pass."""
    model = DPM(tiny_config(mc_scope="head", dropout=0.3)).eval()
    g = torch.Generator().manual_seed(5)
    n, b = 7, 3
    d_conv = model.head_fc.in_features - model.config.lstm_hidden
    z_conv, z_state = torch.randn(b, d_conv, generator=g), torch.randn(b, model.config.lstm_hidden, generator=g)
    masks = {"conv_out": (torch.rand(n, rows_of_masks, d_conv, generator=g) < 0.7).float() / 0.7}
    branches = [(z_conv, "conv_out"), (z_state, "state_out")]
    with torch.no_grad():
        fast = model._masked_head_fc(branches, masks, n, b)
        copies = torch.cat([(z_conv.unsqueeze(0) * masks["conv_out"]).reshape(n * b, d_conv),
                            z_state.repeat(n, 1)], dim=1)
        ref = model.head_fc(copies)
    assert fast.shape == (n * b, model.config.head_hidden)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
