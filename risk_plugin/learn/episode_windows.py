"""A model's input window cut out of an episode file, and the check that the episode fits the model.

Used by ``risk-plugin predict`` (the window ending at a given time) and by the study's MC-dropout
histograms (windows at given times before the event). The window is a batch of one in the item
contract of ``WindowDataset`` (``images`` uint8 [1, K, T, 3, H, W] in the model's camera order,
``state`` and ``action`` float32 [1, T, .]).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from risk_plugin.errors import UserError


def frame_at(record: Any, time_s: float, seq_len: int = 5) -> int:
    """Index of the frame nearest ``time_s``; UserError outside the episode or with < seq_len frames up to it."""
    t = np.asarray(record.time_s, dtype=np.float64)
    if not len(t):
        raise UserError(f"episode {record.episode_id} has no frames")
    half = 0.5 * float(record.step_length_s)
    if not (t[0] - half <= time_s <= t[-1] + half):
        raise UserError(f"--time {time_s:g} s is outside episode {record.episode_id} "
                        f"({t[0]:.2f} .. {t[-1]:.2f} s)")
    i = int(np.argmin(np.abs(t - time_s)))
    if i + 1 < seq_len:
        raise UserError(f"--time {time_s:g} s: only {i + 1} frame(s) up to t={t[i]:.2f} s, a window needs "
                        f"{seq_len}; the earliest time is {t[seq_len - 1]:.2f} s")
    return i


def episode_window(record: Any, frame: int, cfg: Any) -> dict[str, Any]:
    """The ``seq_len``-frame window ending at ``frame`` as a batch of one, in the model's camera order."""
    import torch

    lo, hi = frame - cfg.seq_len + 1, frame + 1
    imgs = np.stack([record.images[c][lo:hi] for c in cfg.cameras])  # K, T, H, W, 3
    batch: dict[str, Any] = {"images": torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 1, 4, 2, 3)))[None]}
    batch["state"] = torch.from_numpy(np.asarray(record.state[lo:hi], dtype=np.float32))[None]
    batch["action"] = torch.from_numpy(np.asarray(record.action[lo:hi], dtype=np.float32))[None]
    return batch


def check_episode(meta: Mapping[str, Any], record: Any) -> None:
    """UserError (one line) unless the episode provides what the checkpoint needs."""
    from risk_plugin.model.checkpoint import check_compatible

    cfg = meta["model_config"]
    if not record.images:
        raise UserError(f"episode {record.episode_id} has no camera images (recorded without rendering)")
    if any(c not in record.images for c in cfg.cameras):
        check_compatible(meta, cameras=tuple(record.images))
    size = int(next(iter(record.images.values())).shape[1])
    check_compatible(meta, image_size=size)
    for kind, dim, have in (("state", cfg.state_dim, record.state_columns),
                            ("action", cfg.action_dim, record.action_columns)):
        want = meta.get(f"{kind}_columns")
        if want is not None and list(want) != list(have):
            raise UserError(f"the model was trained on {kind} columns {','.join(want)} but the episode has "
                            f"{','.join(have)}")
        if len(have) != dim and (cfg.uses_state if kind == "state" else cfg.uses_action):
            raise UserError(f"the model expects {dim} {kind} columns, the episode has {len(have)}")
