"""Episode files (docs/architecture.md §3): one HDF5 file per episode, written atomically, checksummed.

Layout: attrs ``schema_version, episode_id, collided, event_time_s, step_length_s, cameras`` (+
``source``, ``seed``, ``parameters`` as JSON); datasets ``time_s [T]``, ``images/<camera>
uint8 [T,H,W,3]`` (one chunk per frame, gzip), ``state [T,S]`` and ``state_true [T,S]`` float32
and ``action [T,A]`` float32 with a ``columns`` attr each, ``time_to_event_s [T]``.
"""
from __future__ import annotations

import hashlib
import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
ARRAY_NAMES = ("time_s", "state", "state_true", "action", "time_to_event_s")
REQUIRED_ATTRS = ("schema_version", "episode_id", "collided", "event_time_s", "step_length_s", "cameras")


def one_line(text: object) -> str:
    """``text`` as one printable line: its lines joined by "; ", control and other unprintable
    characters written as Python escapes (``\\x0e``), so an error from a library that quotes the bad
    bytes of a damaged file prints as one readable line."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in "; ".join(parts))


class EpisodeFileError(ValueError):
    """An episode file that is missing, truncated, corrupt or not of our schema; names the file."""


@dataclass
class EpisodeRecord:
    """Everything recorded about one episode's ego vehicle."""

    episode_id: str
    collided: bool
    event_time_s: float
    step_length_s: float
    time_s: np.ndarray
    images: dict[str, np.ndarray]  # camera -> uint8 [T,H,W,3]; may be empty (no rendering)
    state: np.ndarray
    state_columns: tuple[str, ...]
    state_true: np.ndarray
    state_true_columns: tuple[str, ...]
    action: np.ndarray
    action_columns: tuple[str, ...]
    time_to_event_s: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)  # source, seed, parameters, min_distance_m ...

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.images)

    @property
    def n_frames(self) -> int:
        return int(self.time_s.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {
            "time_s": np.asarray(self.time_s, dtype=np.float64),
            "state": np.asarray(self.state, dtype=np.float32),
            "state_true": np.asarray(self.state_true, dtype=np.float32),
            "action": np.asarray(self.action, dtype=np.float32),
            "time_to_event_s": np.asarray(self.time_to_event_s, dtype=np.float32),
        }
        for cam, img in self.images.items():
            out[f"images/{cam}"] = np.asarray(img, dtype=np.uint8)
        return out


def content_sha256(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the arrays (name, dtype, shape, bytes; sorted by name): independent of HDF5 layout."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(tuple(a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_episode(path: str | os.PathLike[str], record: EpisodeRecord, *, compression: int = 4) -> dict[str, Any]:
    """Write atomically (:func:`risk_plugin.files.atomic_path`); returns ``{sha256, bytes}``.

    The HDF5 file is built in memory (h5py's ``core`` driver, no backing store) and written to disk
    in one plain write. Why: when the disk fills up mid-write, HDF5 itself fails in its close and
    object destructors (a flood of ignored exceptions, then a segfault); a plain write fails with
    one ``OSError`` (``ENOSPC``) that callers can report, and the temporary file is removed. The
    bytes are those HDF5 writes to a file on disk (checked byte for byte).
    """
    import h5py

    from risk_plugin.files import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = record.arrays()
    T = record.n_frames
    for name, a in arrays.items():
        if a.shape[0] != T:
            raise ValueError(f"episode {record.episode_id}: {name} has {a.shape[0]} rows, time_s has {T}")
    # the in-memory file's name is never stored, but two open at once must differ (HDF5 refuses)
    with h5py.File(f"risk-plugin-{uuid.uuid4().hex}.h5", "w", driver="core", backing_store=False) as f:
        f.attrs.update({
            "schema_version": SCHEMA_VERSION,
            "episode_id": record.episode_id,
            "collided": bool(record.collided),
            "event_time_s": float(record.event_time_s),
            "step_length_s": float(record.step_length_s),
            "cameras": json.dumps(list(record.cameras)),
            "meta": json.dumps(record.meta, default=str),
        })
        for name, a in arrays.items():
            if name.startswith("images/"):
                f.create_dataset(name, data=a, chunks=(1, *a.shape[1:]) if T else None,
                                 compression="gzip", compression_opts=compression, shuffle=True)
            else:
                f.create_dataset(name, data=a)
        for name, cols in (("state", record.state_columns), ("state_true", record.state_true_columns),
                           ("action", record.action_columns)):
            f[name].attrs["columns"] = json.dumps(list(cols))
        f.flush()
        image = f.id.get_file_image()
    with atomic_path(path) as tmp:
        tmp.write_bytes(image)
    return {"sha256": content_sha256(arrays), "bytes": path.stat().st_size}


def read_episode(path: str | os.PathLike[str], *, images: bool = True) -> EpisodeRecord:
    """Read a whole episode; any defect raises :class:`EpisodeFileError` naming the file."""
    import h5py


    path = Path(path)
    if not path.is_file():
        raise EpisodeFileError(f"episode file not found: {path}")
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            missing = [a for a in REQUIRED_ATTRS if a not in attrs]
            if missing:
                raise EpisodeFileError(f"episode file {path} lacks attributes {missing}")
            if int(attrs["schema_version"]) != SCHEMA_VERSION:
                raise EpisodeFileError(f"episode file {path} has schema {attrs['schema_version']}, "
                                       f"expected {SCHEMA_VERSION}")
            cameras = json.loads(attrs["cameras"])
            data = {n: f[n][()] for n in ARRAY_NAMES}
            imgs = {c: f[f"images/{c}"][()] for c in cameras} if images else {}
            cols = {n: tuple(json.loads(f[n].attrs["columns"])) for n in ("state", "state_true", "action")}
    except EpisodeFileError:
        raise
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise EpisodeFileError(f"episode file {path} is unreadable or corrupt: {one_line(exc)}") from None
    return EpisodeRecord(
        episode_id=str(attrs["episode_id"]), collided=bool(attrs["collided"]),
        event_time_s=float(attrs["event_time_s"]), step_length_s=float(attrs["step_length_s"]),
        time_s=data["time_s"], images=imgs, state=data["state"], state_columns=cols["state"],
        state_true=data["state_true"], state_true_columns=cols["state_true"], action=data["action"],
        action_columns=cols["action"], time_to_event_s=data["time_to_event_s"],
        meta=json.loads(attrs.get("meta", "{}")),
    )
