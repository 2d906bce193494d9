"""Cross-validation folds by episode never leak an episode; ANOVA matches a hand computation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.learn.cv import anova, cross_validate, fold_indices, summarize_folds
from risk_plugin.learn.train import SyntheticWindows, TrainConfig
from risk_plugin.model.dpm import ModelConfig


class Windows:
    """Just the attributes fold_indices reads."""

    def __init__(self, episodes: int, per: int) -> None:
        self.episode_ids = [f"ep{e:02d}" for e in range(episodes) for _ in range(per)]
        self.labels = np.array([float(e % 3 == 0) for e in range(episodes) for _ in range(per)])

    def __len__(self) -> int:
        return len(self.episode_ids)


def test_episode_folds_never_share_an_episode() -> None:
    ds = Windows(episodes=30, per=7)
    folds = fold_indices(ds, k=10, seed=0)
    assert len(folds) == 10
    seen_test = []
    for train_idx, test_idx in folds:
        train_eps = {ds.episode_ids[i] for i in train_idx}
        test_eps = {ds.episode_ids[i] for i in test_idx}
        assert not train_eps & test_eps
        assert len(train_idx) + len(test_idx) == len(ds)
        assert set(ds.labels[test_idx]) == {0.0, 1.0}  # stratified: both classes in every fold
        seen_test.extend(test_idx.tolist())
    assert sorted(seen_test) == list(range(len(ds)))  # every window tested exactly once
    assert [t.tolist() for _, t in folds] == [t.tolist() for _, t in fold_indices(ds, k=10, seed=0)]


def test_random_window_split_is_the_leaky_one() -> None:
    ds = Windows(episodes=30, per=7)
    folds = fold_indices(ds, k=10, split="random-windows", seed=0)
    leaks = [bool({ds.episode_ids[i] for i in tr} & {ds.episode_ids[i] for i in te}) for tr, te in folds]
    assert all(leaks)
    with pytest.raises(UserError, match="split must be"):
        fold_indices(ds, k=10, split="windows", seed=0)
    with pytest.raises(UserError, match="at least 10 episodes"):
        fold_indices(Windows(episodes=5, per=3), k=10, seed=0)


def test_anova_by_hand() -> None:
    groups = {"a": [1.0, 2.0, 3.0], "b": [4.0, 5.0, 6.0], "c": [7.0, 8.0, 9.0]}
    # grand mean 5; SSB = 3*(9+0+9) = 54 (df 2); SSW = 3*2 = 6 (df 6); F = 27 / 1 = 27
    out = anova(groups)
    assert out["F"] == pytest.approx(27.0)
    assert out["df_between"] == 2 and out["df_within"] == 6
    assert out["p"] == pytest.approx(0.001, abs=5e-4)
    with pytest.raises(UserError, match="at least 2 configurations"):
        anova({"a": [1.0, 2.0]})


def test_summary_uses_population_std_like_the_paper() -> None:
    # the paper's per-fold accuracies (Table 2): mean 0.8219, std 0.0790
    acc = [0.8099, 0.8646, 0.8125, 0.8854, 0.9427, 0.7031, 0.7891, 0.8307, 0.6797, 0.9010]
    s = summarize_folds([{"accuracy": a} for a in acc], keys=["accuracy"])["accuracy"]
    assert s["mean"] == pytest.approx(0.8219, abs=1e-4) and s["std"] == pytest.approx(0.0790, abs=1e-4)
    assert math.isnan(summarize_folds([{"mcc": float("nan")}], keys=["mcc"])["mcc"]["mean"])


def test_cross_validate_end_to_end() -> None:
    ds = SyntheticWindows(episodes=9, windows_per_episode=3, seed=0)
    cfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                      stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8)
    seen: list[int] = []
    res = cross_validate(cfg, ds, TrainConfig(epochs=1, batch_size=8, threads=1), k=3, seed=0, progress=False,
                         on_fold=lambda f: seen.append(f["fold"]))
    assert seen == [0, 1, 2] and len(res.values("accuracy")) == 3
    assert res.summary["accuracy"]["folds"] == 3
    assert sum(f["n_test"] for f in res.folds) == len(ds)
    assert all(f["n_val"] > 0 for f in res.folds)
    assert res.to_dict()["split"] == "episodes"
