"""The roofline's FLOP count (``bench mc``): torch's count of one MC pass against the sum worked out by hand."""
from __future__ import annotations

import torch

from risk_plugin.bench.mc import flops_per_pass
from risk_plugin.model.dpm import DPM, ModelConfig


def test_flops_per_pass_equal_the_hand_count():
    cfg = ModelConfig(cameras=("left", "dash", "right"), image_size=32, stem_stride=4, stem_channels=8, filters=8,
                      state_dim=20, action_dim=2, lstm_hidden=16, head_hidden=32, state_used=(3, 4))
    model = DPM(cfg).eval()
    k, t, s = 3, 5, 32
    batch = {"images": torch.zeros(1, k, t, 3, s, s, dtype=torch.uint8), "state": torch.zeros(1, t, 20),
             "action": torch.zeros(1, t, 2)}
    per_pass, shared = flops_per_pass(model, batch)
    g, f, c, kk = 8, 8, 8, 9  # 8x8 grid, 8 filters, 8 stem channels, 3x3 kernel
    # ConvLSTM: 4 gates = 4f outputs per camera and cell; step 0 has no hidden state to convolve
    conv = 2 * k * g * g * 4 * f * kk * (c + (t - 1) / t * f) * t
    d_in, hid = 2 + 2, 16  # the state columns read (speed, accel) + the action; LSTM width
    lstm = 2 * 4 * hid * (d_in * t + hid * (t - 1))
    head = 2 * ((k * f * g * g + hid) * 32 + 32)
    assert per_pass == conv + lstm + head
    # the patchify stem runs once per sequence, whatever the number of passes: 4x4x3 -> 8 per camera
    assert shared == 2 * k * t * g * g * c * (4 * 4 * 3)


def test_head_scope_pass_is_the_head_alone():
    """mc_scope="head": a pass costs only the fusion head; the stem, ConvLSTM and LSTM are shared."""
    cfg = ModelConfig(cameras=("left", "dash", "right"), image_size=32, stem_stride=4, stem_channels=8, filters=8,
                      state_dim=20, action_dim=2, lstm_hidden=16, head_hidden=32, state_used=(3, 4), mc_scope="head")
    k, t, s = 3, 5, 32
    batch = {"images": torch.zeros(1, k, t, 3, s, s, dtype=torch.uint8), "state": torch.zeros(1, t, 20),
             "action": torch.zeros(1, t, 2)}
    per_pass, shared = flops_per_pass(DPM(cfg).eval(), batch)
    g, f, c, kk, hid = 8, 8, 8, 9, 16
    assert per_pass == 2 * ((k * f * g * g + hid) * 32 + 32)  # 99,392 FLOP, 1/81 of a Gal pass
    conv = 2 * k * g * g * 4 * f * kk * (c + (t - 1) / t * f) * t
    lstm = 2 * 4 * hid * (4 * t + hid * (t - 1))
    assert shared == conv + lstm + 2 * k * t * g * g * c * (4 * 4 * 3)
