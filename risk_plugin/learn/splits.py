"""How windows are divided into training, validation and test sets: k-fold folds and episode hold-outs.

Every split in the project is made here, so ``risk-plugin train``'s validation episodes, a fold's
early-stopping set and ``train``'s own hold-out all follow one rule:

* ``fold_indices``: k (train, test) pairs. ``"episodes"`` (default): ``StratifiedGroupKFold`` by
  episode, so the overlapping windows of one episode never sit on both sides of a fold; stratified
  so every fold sees both classes. ``"random-windows"``: ``KFold`` over shuffled windows, the
  paper's split, which leaks near-identical neighbouring windows from training into test. Kept so
  both numbers can be shown side by side.
* ``hold_out_episodes``: ``fraction`` of the episodes (never single windows) held out, drawn per
  class when window labels are given.
* ``fold_validation_split``: a fold's early-stopping set, carved out of its training part with the
  fold's own policy (episodes, or random windows under the random-window split).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from risk_plugin.errors import UserError

if TYPE_CHECKING:
    from torch.utils.data import Dataset

SPLITS = ("episodes", "random-windows")
SPLIT_CHOICES = (*SPLITS, "both")


def hold_out_episodes(episode_ids: Sequence[str], fraction: float, *, seed: int,
                      labels: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train, holdout) window indices with ``fraction`` of the episodes held out, seeded.

    Without ``labels`` all episodes are drawn together: ``round(fraction * episodes)`` of them, at
    least one, never all. With per-window ``labels`` (an episode is a collision episode when any of
    its windows is labelled >= 0.5) the same draw is made within each class that has at least two
    episodes, non-collision class first. Why per class: with few episodes a plain draw can hold out
    one class only, and then the validation AUROC/MCC a model card reports are undefined. When every
    class has a single episode, one of the two is held out at random. Either way at least one
    episode of each class stays for training.

    Episode ids are compared as strings (their order decides the draw).
    """
    ids = [str(e) for e in episode_ids]
    window_labels = np.zeros(len(ids)) if labels is None else np.asarray(labels, dtype=np.float64)
    collided: dict[str, bool] = {}
    for e, y in zip(ids, window_labels.tolist(), strict=True):
        collided[e] = collided.get(e, False) or y >= 0.5
    uniq = sorted(collided)
    if len(uniq) < 2:
        raise UserError(f"need at least 2 episodes to hold out a validation split, got {len(uniq)}")
    rng = np.random.default_rng(seed)
    held: set[str] = set()
    for positive in (False, True):
        eps = [e for e in uniq if collided[e] == positive]
        if len(eps) >= 2:
            n = min(max(1, round(fraction * len(eps))), len(eps) - 1)
            held.update(rng.permutation(eps)[:n].tolist())
    if not held:  # two episodes, one per class
        held = {str(rng.choice(uniq))}
    mask = np.array([e in held for e in ids])
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def fold_validation_split(ids: Sequence[str], train_idx: np.ndarray, fraction: float, split: str,
                          seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(fit, validation) of a fold's training windows ``train_idx``, for early stopping: ``fraction``
    of its episodes (grouped split) or of its windows (random-window split)."""
    if fraction <= 0:
        return train_idx, train_idx[:0]
    if split == "episodes":
        tr, va = hold_out_episodes([ids[i] for i in train_idx], fraction, seed=seed)
    else:
        perm = np.random.default_rng(seed).permutation(len(train_idx))
        n_val = max(1, round(fraction * len(train_idx)))
        va, tr = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    return train_idx[tr], train_idx[va]


def _ids_and_labels(dataset: Dataset) -> tuple[list[str], np.ndarray]:
    ids = [str(e) for e in dataset.episode_ids]  # type: ignore[attr-defined]
    labels = np.asarray(dataset.labels, dtype=np.float64).reshape(-1)  # type: ignore[attr-defined]
    if len(ids) != len(labels) or len(ids) != len(dataset):  # type: ignore[arg-type]
        raise UserError(f"dataset has {len(dataset)} windows but {len(ids)} episode ids and "  # type: ignore[arg-type]
                        f"{len(labels)} labels")
    return ids, labels


def fold_indices(dataset: Dataset, *, k: int = 10, split: str = "episodes",
                 seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` (train, test) window-index pairs under ``split`` (see the module docstring).

    ``dataset`` has per-window ``episode_ids`` and ``labels`` (as WindowDataset and WindowSubset do).
    """
    from sklearn.model_selection import KFold, StratifiedGroupKFold

    if split not in SPLITS:
        raise UserError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if k < 2:
        raise UserError(f"k must be >= 2, got {k}")
    ids, labels = _ids_and_labels(dataset)
    idx = np.arange(len(ids))
    if split == "random-windows":
        if len(ids) < k:
            raise UserError(f"{k}-fold CV needs at least {k} windows, got {len(ids)}")
        return [(tr, te) for tr, te in KFold(n_splits=k, shuffle=True, random_state=seed).split(idx)]
    n_eps = len(set(ids))
    if n_eps < k:
        raise UserError(f"{k}-fold CV by episode needs at least {k} episodes, got {n_eps}")
    y = (labels >= 0.5).astype(int)
    splitter = StratifiedGroupKFold(n_splits=k, shuffle=True, random_state=seed)
    return [(tr, te) for tr, te in splitter.split(idx, y, groups=ids)]
