"""Splits and folds: grouped folds never leak an episode, episode hold-outs draw as pinned, the fold
engine trains, tests and resumes; ANOVA and the fold summary match hand computations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.learn.fold_stats import anova, summarize_folds, summary_of
from risk_plugin.learn.folds import run_folds
from risk_plugin.learn.splits import fold_indices, fold_validation_split, hold_out_episodes
from risk_plugin.learn.train import TrainConfig
from risk_plugin.model.dpm import ModelConfig
from tests.helpers import SyntheticWindows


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


def _lists(split: tuple[np.ndarray, np.ndarray]) -> tuple[list[int], list[int]]:
    return split[0].tolist(), split[1].tolist()


def test_hold_out_episodes_draws_as_the_splitters_it_replaced() -> None:
    """Expected indices recorded from train.split_by_episode (no labels), experiment.stratified_episode_split
    (labels) and cv.val_split (fold_validation_split) before the three were merged into hold_out_episodes."""
    ids = ["a", "a", "b", "c", "c", "d"]
    # no labels: round(0.5 * 4) = 2 of the 4 episodes; 0.1 -> round 0, at least 1; 0.99 -> round 4, at most 3
    assert _lists(hold_out_episodes(ids, 0.5, seed=0)) == ([2, 5], [0, 1, 3, 4])  # a, c held out
    assert _lists(hold_out_episodes(ids, 0.5, seed=1)) == ([3, 4, 5], [0, 1, 2])  # a, b
    assert _lists(hold_out_episodes(ids, 0.1, seed=0)) == ([0, 1, 2, 5], [3, 4])  # c
    assert _lists(hold_out_episodes(ids, 0.99, seed=0)) == ([5], [0, 1, 2, 3, 4])  # all but d
    for y in (0.0, 1.0):  # labels of a single class: the same draw as no labels
        assert _lists(hold_out_episodes(ids, 0.5, seed=0, labels=[y] * 6)) == ([2, 5], [0, 1, 3, 4])
    # stratified: e0, e1 collide, e2..e5 do not (3 windows each)
    ids6 = [f"e{e}" for e in range(6) for _ in range(3)]
    lab6 = [float(e < 2) for e in range(6) for _ in range(3)]
    # 0.25: round(1.0) = 1 of the 4 negatives (e4), max(1, round(0.5)) = 1 of the 2 positives (e1)
    assert _lists(hold_out_episodes(ids6, 0.25, seed=0, labels=lab6)) == (
        [0, 1, 2, 6, 7, 8, 9, 10, 11, 15, 16, 17], [3, 4, 5, 12, 13, 14])
    # 0.5: 2 of 4 negatives (e4, e5), 1 of 2 positives (at most all but one: e1)
    assert _lists(hold_out_episodes(ids6, 0.5, seed=3, labels=lab6)) == (
        [0, 1, 2, 6, 7, 8, 9, 10, 11], [3, 4, 5, 12, 13, 14, 15, 16, 17])
    # one episode per class: one of the two, at random
    assert _lists(hold_out_episodes(["p", "p", "n", "n"], 0.3, seed=0, labels=[1, 1, 0, 0])) == ([2, 3], [0, 1])
    assert _lists(hold_out_episodes(["p", "p", "n", "n"], 0.3, seed=1, labels=[1, 1, 0, 0])) == ([0, 1], [2, 3])
    # a collision episode whose early windows are labelled 0 (online labels) still counts as one: a, d
    # positive, b, c negative; one of each held out (a, b)
    assert _lists(hold_out_episodes(["a", "a", "b", "b", "c", "d"], 0.5, seed=0, labels=[0, 1, 0, 0, 0, 1])) == (
        [4, 5], [0, 1, 2, 3])
    with pytest.raises(UserError, match="at least 2 episodes"):
        hold_out_episodes(["x", "x"], 0.5, seed=0)
    with pytest.raises(UserError, match="at least 2 episodes"):
        hold_out_episodes(["x"], 0.5, seed=0, labels=[1.0])
    # a fold's early-stopping set: its training part holds a, b, c (window 4 only), d, e
    fold_ids = ["a", "a", "b", "b", "c", "c", "d", "d", "e", "e"]
    train_idx = np.array([0, 1, 2, 3, 4, 6, 7, 8, 9])
    # round(0.3 * 5) = 2 of its 5 episodes (c, e); random windows: round(0.3 * 9) = 3 of its 9 windows
    assert _lists(fold_validation_split(fold_ids, train_idx, 0.3, "episodes", 0)) == ([0, 1, 2, 3, 6, 7], [4, 8, 9])
    assert _lists(fold_validation_split(fold_ids, train_idx, 0.3, "random-windows", 0)) == (
        [0, 1, 3, 7, 8, 9], [2, 4, 6])
    assert _lists(fold_validation_split(fold_ids, train_idx, 0.0, "episodes", 0)) == (train_idx.tolist(), [])


def test_stratified_hold_out_keeps_both_classes() -> None:
    ids = [f"e{e}" for e in range(6) for _ in range(3)]
    labels = [float(e < 2) for e in range(6) for _ in range(3)]
    tr, va = hold_out_episodes(ids, 0.25, seed=0, labels=labels)
    held = {ids[i] for i in va}
    assert {labels[i] for i in va} == {0.0, 1.0} and not held & {ids[i] for i in tr}
    assert len(tr) + len(va) == len(ids)
    with pytest.raises(UserError):
        hold_out_episodes(["e0"] * 3, 0.5, seed=0, labels=[1.0] * 3)


def test_run_folds_trains_tests_and_resumes(tmp_path) -> None:
    ds = SyntheticWindows(episodes=9, windows_per_episode=3, seed=0)
    ds.fingerprint = "syn0-9x3"  # every fold's signature records the data's fingerprint
    cfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                      stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8)
    train_cfg = TrainConfig(epochs=1, batch_size=8, threads=1)
    logged: list[str] = []
    run = run_folds(tmp_path, cfg, ds, train_cfg, k=3, split="episodes", seed=0, n_samples=0, label="t",
                    log=logged.append)
    assert (run.ran, run.skipped) == (3, 0) and [d["fold"] for d in run.docs] == [0, 1, 2]
    tested: list[int] = []
    for d in run.docs:
        # 9 episodes in 3 grouped folds: 3 test episodes (9 windows), 6 training episodes of which
        # round(0.1 * 6) = 1 (3 windows) is the early-stopping set
        assert (d["n_train"], d["n_val"], d["n_test"], d["test_episodes"]) == (15, 3, 9, 3)
        assert not set(d["train_episode_ids"]) & set(d["test_episode_ids"])
        assert d["epochs_run"] == 1 and (tmp_path / d["checkpoint"] / "model.json").is_file()
        with np.load(tmp_path / d["predictions"]) as z:
            assert {ds.episode_ids[i] for i in z["index"]} == set(d["test_episode_ids"])
            assert z["labels"].tolist() == ds.labels[z["index"]].tolist()
            accuracy = float(((z["p"] >= 0.5) == (z["labels"] >= 0.5)).mean())  # the fold's metric, by hand
            tested += z["index"].tolist()
        assert d["metrics"]["accuracy"] == pytest.approx(accuracy) and d["metrics"]["n"] == 9
        assert d["metrics"]["mean_p_std"] == 0.0  # n_samples 0: the deterministic net
    assert sorted(tested) == list(range(len(ds)))  # every window tested exactly once
    accs = [d["metrics"]["accuracy"] for d in run.docs]
    s = summary_of(run.docs)["accuracy"]
    assert s["folds"] == 3 and s["mean"] == pytest.approx(sum(accs) / 3)
    assert s["std"] == pytest.approx(math.sqrt(sum((a - s["mean"]) ** 2 for a in accs) / 3))
    again = run_folds(tmp_path, cfg, ds, train_cfg, k=3, split="episodes", seed=0, n_samples=0, label="t",
                      log=logged.append)
    assert (again.ran, again.skipped) == (0, 3) and again.docs == run.docs
    assert logged[3:] == [f"[t] fold {f}/3: done before, skipped" for f in (1, 2, 3)]
    with pytest.raises(UserError, match=r"other settings \(n_samples differ\)"):
        run_folds(tmp_path, cfg, ds, train_cfg, k=3, split="episodes", seed=0, n_samples=2, log=logged.append)
