"""Training: learns a separable toy task, is deterministic, fits normalisation, refuses NaN."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from risk_plugin.config import from_mapping
from risk_plugin.errors import UserError
from risk_plugin.learn.splits import hold_out_episodes
from risk_plugin.learn.train import TrainConfig, train
from risk_plugin.model.dpm import ModelConfig, mc_predict
from tests.helpers import SyntheticWindows

MODEL = ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                    stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8)
FAST = TrainConfig(epochs=12, batch_size=16, lr=1e-2, patience=4, threads=1)


@pytest.fixture(scope="module")
def trained() -> tuple:
    ds = SyntheticWindows(episodes=24, seed=0)
    return ds, *train(MODEL, ds, None, FAST, seed=0, progress=False)


def test_learns_separable_toy_task(trained: tuple) -> None:
    _, model, hist = trained
    test = SyntheticWindows(episodes=12, seed=1)
    batch = next(iter(DataLoader(test, batch_size=len(test))))
    p = mc_predict(model, batch, 0, seed=0)[0]
    accuracy = float(((p >= 0.5).float() == batch["label"]).float().mean())
    assert accuracy >= 0.85, hist.epochs
    assert hist.best_epoch >= 1 and hist.epochs[0]["train_loss"] > hist.epochs[hist.best_epoch - 1]["train_loss"]
    assert hist.n_train + hist.n_val == 24 * 6 and hist.n_val > 0
    assert len(hist.fingerprint) == 16


def test_same_seed_identical_weights(trained: tuple) -> None:
    ds, model, hist = trained
    cfg = TrainConfig(epochs=2, batch_size=16, lr=1e-2, threads=1)
    a, ha = train(MODEL, ds, None, cfg, seed=3, progress=False)
    b, hb = train(MODEL, ds, None, cfg, seed=3, progress=False)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    assert ha.epochs[-1]["train_loss"] == hb.epochs[-1]["train_loss"]
    c, _ = train(MODEL, ds, None, cfg, seed=4, progress=False)
    assert not torch.equal(a.head_out.weight, c.head_out.weight)


def test_does_not_touch_global_rng() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    train(MODEL, SyntheticWindows(episodes=4, windows_per_episode=2), None,
          TrainConfig(epochs=1, batch_size=8, threads=1), seed=0, progress=False)
    assert torch.equal(torch.rand(3), expected)


def test_normalisation_from_training_windows(trained: tuple) -> None:
    ds, model, _ = trained
    # synthetic state is N(10, 2^2) per column: the buffers hold the training statistics
    assert np.allclose(model.state_mean.numpy(), 10.0, atol=0.5)
    assert np.allclose(model.state_std.numpy(), 2.0, atol=0.4)


def test_class_balanced_pos_weight() -> None:
    class Skewed(Dataset):
        def __init__(self) -> None:
            self.base = SyntheticWindows(episodes=8, windows_per_episode=2)
            self.keep = [i for i, it in enumerate(self.base.items) if it["label"] == 0 or i < 2]

        def __len__(self) -> int:
            return len(self.keep)

        def __getitem__(self, i: int) -> dict:
            return self.base[self.keep[i]]

    _, hist = train(MODEL, Skewed(), None, TrainConfig(epochs=1, val_fraction=0.0, threads=1), seed=0,
                    progress=False)
    assert hist.pos_weight == pytest.approx(8 / 2)  # 4 negative episodes x 2 windows vs 2 positive windows


def test_nan_input_is_a_clear_error() -> None:
    ds = SyntheticWindows(episodes=4, windows_per_episode=2)
    ds.items[3]["state"] = ds.items[3]["state"].clone()
    ds.items[3]["state"][1, 0] = float("nan")
    with pytest.raises(UserError, match=r"non-finite values .* 'state' of episode\(s\) syn0-001"):
        train(MODEL, ds, None, TrainConfig(epochs=1, threads=1), seed=0, progress=False)


def test_episode_hold_out_and_config() -> None:
    ids = [f"e{i // 3}" for i in range(30)]
    tr, va = hold_out_episodes(ids, 0.2, seed=0)
    assert len(va) == 6 and not {ids[i] for i in tr} & {ids[i] for i in va}
    with pytest.raises(UserError, match="unknown key"):
        from_mapping(TrainConfig, {"epoch": 3})
    with pytest.raises(UserError, match="val_fraction"):
        from_mapping(TrainConfig, {"val_fraction": 1.5})


# -- the early-warning weight: the loss pays most for a risk that rises in time --------------------
def test_early_weight_weighs_positives_early_enough_to_act_on():
    import math

    from risk_plugin.learn.train import _WeightedBCE

    loss_fn = _WeightedBCE(2.0, weighted=False, early_weight=3.0, early_window_s=(1.0, 3.0))
    y = torch.tensor([1.0, 1.0, 1.0, 0.0, 1.0])
    tte = torch.tensor([0.5, 2.0, 3.5, 2.0, 1.0])  # too late, early, outside the horizon's front, calm, the edge
    w = loss_fn.window_weights({"time_to_event_s": tte}, y)
    assert w.tolist() == [1.0, 3.0, 1.0, 1.0, 3.0]  # a negative 2 s ahead is not weighted: it has no event
    logits = torch.tensor([0.0, 1.0, -1.0, 2.0, 0.5])
    # by hand: positive: pos_weight * log(1 + e^-x); negative: log(1 + e^x)
    per = [2 * math.log(2), 2 * math.log(1 + math.exp(-1)), 2 * math.log(1 + math.exp(1)),
           math.log(1 + math.exp(2)), 2 * math.log(1 + math.exp(-0.5))]
    expected = sum(a * b for a, b in zip(per, [1, 3, 1, 1, 3], strict=True)) / 9
    assert float(loss_fn(logits, y, w)) == pytest.approx(expected, rel=1e-6)
    # at 1 every window weighs alike: the plain mean, as before
    plain = _WeightedBCE(2.0, weighted=False)
    assert plain.window_weights({"time_to_event_s": tte}, y) is None
    assert float(plain(logits, y, None)) == pytest.approx(sum(per) / 5, rel=1e-6)
    # with sample weights both multiply
    both = _WeightedBCE(1.0, weighted=True, early_weight=2.0)
    w2 = both.window_weights({"time_to_event_s": tte, "weight": torch.tensor([1.0, 2.0, 1.0, 5.0, 1.0])}, y)
    assert w2.tolist() == [1.0, 4.0, 1.0, 5.0, 2.0]


@pytest.mark.parametrize("fields", [{"early_weight": 0.5}, {"early_weight": float("nan")},
                                    {"early_window_s": (3.0, 1.0)}, {"early_window_s": (-1.0, 2.0)},
                                    {"early_window_s": (1.0,)}])
def test_a_bad_early_weight_is_refused(fields):
    with pytest.raises(ValueError, match="early_w"):
        TrainConfig(**fields)


def test_the_early_weight_is_saved_only_when_set():
    from risk_plugin.config import to_dict

    assert "early_weight" not in to_dict(TrainConfig()) and "early_window_s" not in to_dict(TrainConfig())
    d = to_dict(TrainConfig(early_weight=3.0))
    assert d["early_weight"] == 3.0
    assert from_mapping(TrainConfig, d, where="train config") == TrainConfig(early_weight=3.0)


def test_training_with_an_early_weight_is_seeded_and_moves_the_weights(trained: tuple) -> None:
    ds = trained[0]  # windows 0.05 s apart, counting down to the event at 0.25, 0.2, ... 0 s
    base = TrainConfig(epochs=1, batch_size=16, lr=1e-2, threads=1)
    early = TrainConfig(epochs=1, batch_size=16, lr=1e-2, threads=1, early_weight=4.0, early_window_s=(0.1, 0.2))
    a, _ = train(MODEL, ds, None, early, seed=3, progress=False)
    b, _ = train(MODEL, ds, None, early, seed=3, progress=False)
    c, _ = train(MODEL, ds, None, base, seed=3, progress=False)
    assert torch.equal(a.head_out.weight, b.head_out.weight)
    assert not torch.equal(a.head_out.weight, c.head_out.weight)
