"""5-frame windows cut at read time from a dataset directory, for PyTorch (docs/architecture.md §3).

Two label rules (``label_rule``):

* ``"episode"`` (the paper's, the default): only frames within the last ``horizon_s`` before each
  episode's event are used (``0 <= time_to_event_s <= horizon_s``, the paper's "last 5 s"); they
  are cut into windows of ``seq_len`` frames every ``stride`` frames, and every window carries its
  episode's outcome as label, so an episode with N such frames gives ``(N - seq_len) // stride + 1``
  windows.
* ``"online"`` (what the plugin is asked every step): every window of the episode is used, and
  the label says whether a collision happens within ``horizon_s`` of the window's last frame
  (collided and ``0 <= time_to_event_s <= horizon_s``). Windows of a collision episode that end
  after the collision are dropped: there is nothing left to predict. So the net also sees the
  approach before the horizon and the car that has passed, both labelled "no collision within
  the horizon" — the windows a model trained by the paper's rule never saw but meets online.

The index (which window is which frames of which file) is built once from the small arrays;
images are read lazily.  HDF5 handles are opened on first use *in each process* and never
pickled, so the dataset works with ``DataLoader(num_workers=...)``.  A missing, truncated or
corrupt file raises :class:`EpisodeFileError` naming it.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from risk_plugin.data.dataset import (
    LABEL_RULES,
    check_file_size,
    read_dataset_json,
    read_manifest,
    verify_checksums,
)
from risk_plugin.data.episode_io import EpisodeFileError, one_line
from risk_plugin.errors import UserError

INPUT_KINDS = ("images", "state", "action")
TTE_TOL_S = 1e-4  # time_to_event_s is float32: 5.0 s may read as 5.0000002


def parse_inputs(inputs: str | Iterable[str]) -> tuple[str, ...]:
    """``"images+state+action"`` (or any ``+``-joined subset, or a sequence) → canonical tuple."""
    parts = inputs.split("+") if isinstance(inputs, str) else list(inputs)
    parts = [p.strip() for p in parts if p.strip()]
    unknown = [p for p in parts if p not in INPUT_KINDS]
    if unknown or not parts:
        raise UserError(f"unknown inputs {unknown or '(none)'}; use a '+'-joined subset of {'+'.join(INPUT_KINDS)}")
    return tuple(k for k in INPUT_KINDS if k in parts)


def _corrupt(path: Path, exc: BaseException) -> EpisodeFileError:
    return EpisodeFileError(f"episode file {path} is unreadable or corrupt: {one_line(exc)}")


class WindowDataset(Dataset):
    """Windows of ``seq_len`` frames from the episodes of ``data_dir``; see the module docstring.

    Each item: ``images`` uint8 [K, T, 3, H, W] (cameras in the given order), ``state`` float32
    [T, S], ``action`` float32 [T, A] (each only when selected in ``inputs``), ``label`` float32
    (by ``label_rule``), ``time_to_event_s`` float32 (at the window's last frame), ``episode_id``.
    ``episode_collided`` holds each window's episode outcome (equal to ``labels`` under the
    ``"episode"`` rule).

    ``verify``: before indexing, compare every episode's content sha256 with the manifest
    (:func:`~risk_plugin.data.dataset.verify_checksums`; decodes every image once, ``progress``
    shows a bar; ``verify_s`` is what it took). Without it only file sizes are compared.
    """

    def __init__(
        self,
        data_dir: str | os.PathLike[str],
        *,
        cameras: Sequence[str] = ("left", "dash", "right"),
        inputs: str | Iterable[str] = "images+state+action",
        seq_len: int = 5,
        stride: int = 1,
        horizon_s: float = 5.0,
        label_rule: str = "episode",
        episode_ids: Iterable[str] | None = None,
        verify: bool = False,
        progress: bool = False,
        max_open_files: int = 64,
    ) -> None:
        if seq_len < 1 or stride < 1:
            raise UserError(f"seq_len and stride must be >= 1, got {seq_len}, {stride}")
        if not horizon_s > 0:
            raise UserError(f"horizon_s must be > 0, got {horizon_s}")
        if label_rule not in LABEL_RULES:
            raise UserError(f"unknown label rule {label_rule!r}; use one of {', '.join(LABEL_RULES)}")
        self.label_rule = label_rule
        self.data_dir = Path(data_dir)
        info = read_dataset_json(self.data_dir)
        self.cameras = tuple(cameras)
        self.inputs = parse_inputs(inputs)
        self.seq_len, self.stride, self.horizon_s = int(seq_len), int(stride), float(horizon_s)
        have = tuple(info.get("config", {}).get("record", {}).get("cameras", ()))
        missing = [c for c in self.cameras if c not in have]
        if missing or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise UserError(f"camera(s) {', '.join(missing) or self.cameras} not in dataset {self.data_dir} "
                            f"(it has {', '.join(have) or 'no cameras'})")
        rows = read_manifest(self.data_dir)
        if episode_ids is not None:
            wanted = list(dict.fromkeys(episode_ids))
            by_id = {r["episode_id"]: r for r in rows}
            unknown = [e for e in wanted if e not in by_id]
            if unknown:
                raise UserError(f"episode id(s) not in {self.data_dir}: {', '.join(unknown[:5])}")
            rows = [by_id[e] for e in wanted]
        self._rows = rows
        self._paths = [self.data_dir / r["file"] for r in rows]
        self.verify_s: float | None = None
        if verify:  # decodes every image once: see verify_checksums
            self.verify_s = verify_checksums(self.data_dir, rows, progress=progress)
        self._max_open = max(1, int(max_open_files))
        self._files: OrderedDict[int, Any] = OrderedDict()
        self._pid: int | None = None

        index: list[tuple[int, int]] = []
        tte_last: list[float] = []
        self.state_columns: tuple[str, ...] = ()
        self.action_columns: tuple[str, ...] = ()
        self.image_size: int | None = None
        self.step_length_s: float | None = None
        for e, (row, path) in enumerate(zip(rows, self._paths, strict=True)):
            tte = self._read_index_arrays(path, row)
            if len(tte) > 1 and not np.all(np.diff(tte) < 0):
                raise EpisodeFileError(f"episode file {path}: time_to_event_s is not decreasing")
            if label_rule == "episode":
                keep = (tte >= -TTE_TOL_S) & (tte <= self.horizon_s + TTE_TOL_S)
            elif bool(row["collided"]):
                keep = tte >= -TTE_TOL_S  # frames after the collision predict nothing
            else:
                keep = np.ones(len(tte), dtype=bool)
            sel = np.flatnonzero(keep)  # one contiguous run: tte decreases
            n = len(sel)
            for start in range(0, n - self.seq_len + 1, self.stride) if n >= self.seq_len else ():
                index.append((e, int(sel[0]) + start))
                tte_last.append(float(tte[sel[0] + start + self.seq_len - 1]))
        self._index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        self.episode_ids: list[str] = [rows[e]["episode_id"] for e, _ in index]
        self.episode_collided = np.asarray([float(bool(rows[e]["collided"])) for e, _ in index], dtype=np.float32)
        self.time_to_event_s = np.asarray(tte_last, dtype=np.float32)
        if label_rule == "episode":
            self.labels = self.episode_collided.copy()
        else:
            in_horizon = (self.time_to_event_s >= -TTE_TOL_S) & (self.time_to_event_s <= self.horizon_s + TTE_TOL_S)
            self.labels = (self.episode_collided * in_horizon).astype(np.float32)
        # a calm traffic segment stands for all the calm driving not kept (record_traffic's sample_weight)
        ep_weight = [float(json.loads(r.get("parameters") or "{}").get("sample_weight", 1.0)) for r in rows]
        self.weights = np.asarray([ep_weight[e] for e, _ in index], dtype=np.float32)
        self.episodes: list[str] = [r["episode_id"] for r in rows]
        fp = {"sha256": [r["sha256"] for r in rows], "episode_ids": self.episodes, "cameras": list(self.cameras),
              "inputs": list(self.inputs), "seq_len": self.seq_len, "stride": self.stride,
              "horizon_s": self.horizon_s}
        if label_rule != "episode":  # fingerprints of datasets made before the rule existed stay valid
            fp["label_rule"] = label_rule
        self.fingerprint = hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest()

    # -- index ---------------------------------------------------------------------------------
    def _read_index_arrays(self, path: Path, row: dict[str, Any]) -> np.ndarray:
        """Open ``path`` briefly: sizes, cameras, columns, ``time_to_event_s``; then close it."""
        import h5py

        check_file_size(path, row)
        try:
            with h5py.File(path, "r") as f:
                cams = json.loads(f.attrs["cameras"])
                missing = [c for c in self.cameras if c not in cams]
                if missing:
                    raise UserError(f"episode file {path} lacks camera(s) {', '.join(missing)} (it has "
                                    f"{', '.join(cams)})")
                tte = np.asarray(f["time_to_event_s"][()], dtype=np.float64)
                state_cols = tuple(json.loads(f["state"].attrs["columns"]))
                action_cols = tuple(json.loads(f["action"].attrs["columns"]))
                shapes = [f[f"images/{c}"].shape for c in self.cameras]
                step = float(f.attrs["step_length_s"])
                n = tte.shape[0]
                if f["state"].shape != (n, len(state_cols)) or f["action"].shape != (n, len(action_cols)) \
                        or any(s[0] != n or len(s) != 4 or s[3] != 3 for s in shapes) or n != row["n_frames"]:
                    raise EpisodeFileError(f"episode file {path} has inconsistent array shapes")
        except (EpisodeFileError, UserError):
            raise
        except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
            raise _corrupt(path, exc) from None
        if not self.state_columns:
            self.state_columns, self.action_columns = state_cols, action_cols
            self.image_size = int(shapes[0][1])
            self.step_length_s = step
        elif (state_cols, action_cols) != (self.state_columns, self.action_columns):
            raise EpisodeFileError(f"episode file {path} has other state/action columns than the first episode")
        elif any(s[1:3] != (self.image_size, self.image_size) for s in shapes) or abs(step - self.step_length_s) > 1e-9:
            raise EpisodeFileError(f"episode file {path} has another image size or step length than the first episode")
        return tte

    @property
    def state_dim(self) -> int:
        return len(self.state_columns)

    @property
    def action_dim(self) -> int:
        return len(self.action_columns)

    def __len__(self) -> int:
        return int(self._index.shape[0])

    def with_inputs(self, inputs: Iterable[str]) -> WindowDataset:
        """The same windows and labels, reading only ``inputs`` (may be empty: labels only).

        Why: a pass over labels and state/action statistics need not decode every image.
        """
        wanted = set(inputs)
        view = copy.copy(self)
        view.inputs = tuple(k for k in INPUT_KINDS if k in wanted)
        view._files, view._pid = OrderedDict(), None  # never share (or close) this object's handles
        return view

    # -- lazy per-process handles --------------------------------------------------------------
    def _file(self, e: int) -> Any:
        import h5py

        if self._pid != os.getpid():  # a forked DataLoader worker: never share the parent's handles
            self._files = OrderedDict()
            self._pid = os.getpid()
        f = self._files.get(e)
        if f is None:
            path = self._paths[e]
            if not path.is_file():
                raise EpisodeFileError(f"episode file not found: {path}")
            try:
                f = h5py.File(path, "r")
            except OSError as exc:
                raise _corrupt(path, exc) from None
            self._files[e] = f
            while len(self._files) > self._max_open:
                _, old = self._files.popitem(last=False)
                old.close()
        else:
            self._files.move_to_end(e)
        return f

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        e, start = (int(v) for v in self._index[i])
        sl = slice(start, start + self.seq_len)
        f = self._file(e)
        item: dict[str, Any] = {}
        try:
            if "images" in self.inputs:
                imgs = np.stack([f[f"images/{c}"][sl] for c in self.cameras])  # K, T, H, W, 3
                item["images"] = torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 1, 4, 2, 3)))
            if "state" in self.inputs:
                item["state"] = torch.from_numpy(np.asarray(f["state"][sl], dtype=np.float32))
            if "action" in self.inputs:
                item["action"] = torch.from_numpy(np.asarray(f["action"][sl], dtype=np.float32))
        except (OSError, KeyError, ValueError) as exc:
            raise _corrupt(self._paths[e], exc) from None
        item["label"] = torch.tensor(self.labels[i], dtype=torch.float32)
        item["time_to_event_s"] = torch.tensor(self.time_to_event_s[i], dtype=torch.float32)
        item["weight"] = torch.tensor(self.weights[i], dtype=torch.float32)
        item["episode_id"] = self.episode_ids[i]
        return item

    def close(self) -> None:
        while self._files:
            _, f = self._files.popitem()
            f.close()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_files"] = OrderedDict()  # open h5py handles are never pickled
        state["_pid"] = None
        return state

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
