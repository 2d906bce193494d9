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
* ``grow_split``: the hold-out of a corpus grown in place (``generate --resume`` with more nets),
  continuing an earlier training's split: its training episodes stay training, its validation
  episodes stay validation, and only the new episodes are drawn. Why: ``hold_out_episodes`` of a
  larger episode set is another permutation, so a model fine-tuned on the grown corpus from the
  earlier weights (``train --init``) would be validated on episodes those weights were fitted to.
* ``Split`` / ``read_split``: the episode lists ``train`` writes to ``split.json`` beside every model.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from risk_plugin.errors import UserError

if TYPE_CHECKING:
    from torch.utils.data import Dataset

SPLITS = ("episodes", "random-windows")
SPLIT_CHOICES = (*SPLITS, "both")
SPLIT_FILE = "split.json"  # model.checkpoint.SPLIT, not imported here: that module loads torch
SPLIT_FORMAT = "risk-plugin-split"


@dataclass(frozen=True)
class Split:
    """Which episodes a model was fitted to (``training``) and validated on (``validation``)."""

    training: tuple[str, ...]
    validation: tuple[str, ...]

    def __post_init__(self) -> None:
        both = set(self.training) & set(self.validation)
        if both:
            raise UserError(f"a split holds {len(both)} episode(s) in both training and validation, "
                            f"e.g. {sorted(both)[0]!r}")

    def to_dict(self, **provenance: object) -> dict[str, object]:
        return {"format": SPLIT_FORMAT, "format_version": 1, **provenance,
                "training": sorted(self.training), "validation": sorted(self.validation)}


def split_of(episode_ids: Sequence[str], train_idx: Sequence[int], val_idx: Sequence[int]) -> Split:
    """The episode lists of window indices ``train_idx`` / ``val_idx`` into ``episode_ids``."""
    ids = [str(e) for e in episode_ids]
    return Split(tuple(sorted({ids[int(i)] for i in train_idx})), tuple(sorted({ids[int(i)] for i in val_idx})))


def read_split(path: str | Path) -> Split:
    """The ``split.json`` at ``path`` (or in the model directory ``path``); one-line errors."""
    p = Path(path)
    if p.is_dir():
        p = p / SPLIT_FILE
    if not p.is_file():
        raise UserError(f"--split-from {path}: no {SPLIT_FILE} there (every training since the split file "
                        "was introduced writes one beside its model)")
    try:
        raw = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"--split-from {p}: not readable JSON ({err})") from None
    if not isinstance(raw, dict) or raw.get("format") != SPLIT_FORMAT:
        raise UserError(f"--split-from {p}: not a {SPLIT_FORMAT} file")
    lists = [raw.get(k) for k in ("training", "validation")]
    if not all(isinstance(v, list) and all(isinstance(e, str) for e in v) for v in lists):
        raise UserError(f"--split-from {p}: 'training' and 'validation' must be lists of episode ids")
    return Split(tuple(lists[0]), tuple(lists[1]))  # type: ignore[arg-type]


def grow_split(episode_ids: Sequence[str], fraction: float, *, seed: int, base: Split,
               labels: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train, holdout) window indices that continue ``base`` on a grown corpus.

    ``base``'s training episodes are trained on and its validation episodes held out; the episodes
    ``base`` does not name (the corpus's new ones) are drawn by ``hold_out_episodes`` (``fraction``
    per class, seeded); one new episode alone is trained on. Every episode of ``base`` must be in
    ``episode_ids``: a split continues only on the corpus it was drawn on or one grown from it.
    """
    ids = [str(e) for e in episode_ids]
    present = set(ids)
    named = set(base.training) | set(base.validation)
    missing = sorted(named - present)
    if missing:
        raise UserError(f"--split-from: {len(missing)} of its {len(named)} episodes are not in this dataset "
                        f"(e.g. {missing[0]!r}); a split continues only on its corpus or one grown from it")
    held = set(base.validation)
    new_pos = [i for i, e in enumerate(ids) if e not in named]
    if len({ids[i] for i in new_pos}) >= 2:
        new_labels = None if labels is None else [labels[i] for i in new_pos]
        _, new_held = hold_out_episodes([ids[i] for i in new_pos], fraction, seed=seed, labels=new_labels)
        held.update(ids[new_pos[int(j)]] for j in new_held)
    mask = np.array([e in held for e in ids])
    return np.flatnonzero(~mask), np.flatnonzero(mask)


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
