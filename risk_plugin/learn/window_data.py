"""The windows a run trains and tests on: a configuration's WindowDataset, an optional seeded subset, its ModelConfig.

``open_windows`` turns a missing or empty dataset into a one-line UserError before any training
starts; ``verify_data`` checks every episode's content checksum against the manifest (once per run); ``max_windows`` keeps a seeded random subset (a ``WindowSubset``, which keeps the
attributes folds, reports and figures read). ``model_for`` fills a base ModelConfig with the
cameras and inputs of a configuration and the image size and state/action widths of the data,
which always come from the data, never from flags.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError


def _subset_class() -> type:
    """``WindowSubset``, defined on first use so that importing this module does not import torch."""
    from torch.utils.data import Subset

    class WindowSubset(Subset):
        """A seeded subset of a WindowDataset's windows that keeps the attributes folds and figures read."""

        def __init__(self, dataset: Any, indices: Sequence[int], tag: str) -> None:
            super().__init__(dataset, list(indices))
            self.episode_ids = [dataset.episode_ids[i] for i in self.indices]
            self.labels = np.asarray(dataset.labels, dtype=np.float32)[self.indices]
            self.episode_collided = np.asarray(getattr(dataset, "episode_collided", dataset.labels),
                                               dtype=np.float32)[self.indices]
            self.label_rule = getattr(dataset, "label_rule", "episode")
            self.image_size, self.state_dim, self.action_dim = dataset.image_size, dataset.state_dim, dataset.action_dim
            self.fingerprint = f"{dataset.fingerprint}:{tag}"
            for name in ("state_columns", "action_columns", "data_dir", "cameras"):
                if hasattr(dataset, name):
                    setattr(self, name, getattr(dataset, name))

    return WindowSubset


def open_windows(data_dir: str | Path, cameras: Sequence[str], inputs: str, *, seq_len: int = 5, stride: int = 1,
                 horizon_s: float = 5.0, max_windows: int | None = None, seed: int = 0,
                 label_rule: str = "episode") -> Any:
    """The WindowDataset of a study configuration (UserError for a missing/empty dataset).

    ``max_windows`` keeps a seeded random subset of that many windows (the same subset for every
    configuration, since windows do not depend on cameras/inputs): a lever to make runs affordable.
    """
    import hashlib

    from risk_plugin.data.episode_io import EpisodeFileError
    from risk_plugin.data.windows import WindowDataset

    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UserError(f"data directory not found: {data_dir}")
    try:
        ds = WindowDataset(data_dir, cameras=tuple(cameras), inputs=inputs, seq_len=seq_len, stride=stride,
                           horizon_s=horizon_s, label_rule=label_rule)
    except EpisodeFileError as exc:
        raise UserError(str(exc)) from None
    if len(ds) == 0:
        n_eps = len(set(getattr(ds, "episodes", []) or []))
        raise UserError(f"dataset {data_dir} has no {seq_len}-frame windows"
                        + (f" ({n_eps} episodes)" if n_eps else " (no finished episodes in its manifest)"))
    if max_windows is not None and len(ds) > max_windows:
        idx = np.sort(np.random.default_rng(seed).permutation(len(ds))[:max_windows])
        tag = hashlib.sha256(idx.tobytes()).hexdigest()[:12]
        ds = _subset_class()(ds, idx.tolist(), f"max{max_windows}-{tag}")
    return ds


def verify_data(data_dir: str | Path, *, progress: bool = False) -> float:
    """Every episode's content checksum against the manifest, once per run, after the cheap checks
    and before any training (a one-line UserError naming the first episode that differs; seconds).

    Why here and not per window: the checksum is over the decoded arrays, so this decodes every
    image once (about 11 s for 600 episodes of 3x64x64 frames on 2 cores, a fifth of one epoch's
    data loading); ``progress`` shows a bar on stderr.
    """
    from risk_plugin.data.dataset import verify_checksums
    from risk_plugin.data.episode_io import EpisodeFileError

    try:
        return verify_checksums(data_dir, progress=progress)
    except EpisodeFileError as exc:
        raise UserError(str(exc)) from None


def model_for(base: Any, ds: Any, cameras: Sequence[str], inputs: str,
              state_columns: Sequence[str] = ()) -> Any:
    """``base`` ModelConfig with cameras/inputs and the data's image size and state/action widths;
    ``state_columns`` (names) → the indices of the state columns the net reads."""
    have = list(getattr(ds, "state_columns", ()) or ())
    unknown = [c for c in state_columns if c not in have]
    if unknown:
        raise UserError(f"--state-columns: {', '.join(unknown)} not in the data's state columns ({', '.join(have)})")
    used = tuple(have.index(c) for c in state_columns) if state_columns else base.state_used
    try:
        return replace(base, cameras=tuple(cameras), inputs=inputs, image_size=int(ds.image_size),
                       state_dim=int(ds.state_dim), action_dim=int(ds.action_dim), state_used=used)
    except ValueError as exc:
        raise UserError(f"model config: {exc}") from None
