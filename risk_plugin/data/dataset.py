"""The dataset directory (docs/architecture.md §3): ``dataset.json``, ``manifest.parquet``, ``episodes/<id>.h5``.

The manifest is the record of what is *finished*: a row is added only after its episode file was
renamed into place, and the manifest itself is replaced atomically (:mod:`risk_plugin.files`), so a
reader — or a resumed run — never sees a half-written row or file.  Rows are sorted by
``episode_id`` so two runs with the same seed produce equal manifests whatever the finishing order.

``check_dataset`` re-verifies every file against its row (schema, shapes, checksum, size) and
flags files the manifest does not know; ``dataset_stats`` summarises counts, balance and sizes.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from risk_plugin.data.episode_io import EpisodeFileError, content_sha256, one_line, read_episode
from risk_plugin.errors import UserError
from risk_plugin.files import TMP_MARK, atomic_write_bytes

# How windows are cut and labelled for training (risk_plugin.data.windows explains both); here, not
# there, so the CLI can offer the choice without importing torch.
LABEL_RULES = ("episode", "online")

DATASET_FORMAT = "risk-plugin-dataset"
DATASET_FORMAT_VERSION = 1
DATASET_JSON = "dataset.json"
MANIFEST = "manifest.parquet"
EPISODES_DIR = "episodes"
UNLISTED_DIR = ".unlisted"  # under episodes/: what a resume found there and did not write, moved aside

# (name, pyarrow type name, nullable); the order is the manifest's column order.
MANIFEST_FIELDS: tuple[tuple[str, str, bool], ...] = (
    ("episode_id", "string", False),
    ("file", "string", False),
    ("source", "string", False),
    ("scenario", "string", False),
    ("seed", "int64", False),
    ("parameters", "string", False),
    ("delay_s", "float64", True),
    ("collided", "bool", False),
    ("event_time_s", "float64", False),
    ("min_distance_m", "float64", False),
    ("n_frames", "int64", False),
    ("sha256", "string", False),
    ("bytes", "int64", False),
)
MANIFEST_COLUMNS: tuple[str, ...] = tuple(name for name, _, _ in MANIFEST_FIELDS)


def manifest_schema() -> Any:
    import pyarrow as pa

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([pa.field(n, types[t], nullable=nullable) for n, t, nullable in MANIFEST_FIELDS])


def episode_file(episode_id: str) -> str:
    """The manifest's ``file`` value: relative to the dataset directory, so a dataset can move."""
    return f"{EPISODES_DIR}/{episode_id}.h5"


# -- dataset.json -----------------------------------------------------------------------------
def write_dataset_json(data_dir: str | os.PathLike[str], info: dict[str, Any]) -> Path:
    path = Path(data_dir) / DATASET_JSON
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"format": DATASET_FORMAT, "format_version": DATASET_FORMAT_VERSION, **info}
    atomic_write_bytes(path, (json.dumps(body, indent=2, sort_keys=True) + "\n").encode())
    return path


def read_dataset_json(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(data_dir) / DATASET_JSON
    if not path.is_file():
        raise UserError(f"{data_dir} is not a dataset (no {DATASET_JSON})")
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{path} is unreadable: {one_line(exc)}") from None
    if not isinstance(info, dict) or info.get("format") != DATASET_FORMAT:
        raise UserError(f"{path} is not a risk-plugin dataset description")
    return info


def software_versions() -> dict[str, str | None]:
    """Versions that decide the bytes of a dataset; read from package metadata (no simulator starts)."""
    from importlib import metadata

    from risk_plugin import __version__

    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    return {
        "risk_plugin": __version__,
        "sumo": version("eclipse-sumo") or version("libsumo"),
        "libsumo": version("libsumo"),
        "pybullet": version("pybullet"),
        "torch": version("torch"),
        "h5py": version("h5py"),
        "numpy": version("numpy"),
    }


# -- manifest ---------------------------------------------------------------------------------
def _normalise_row(row: dict[str, Any]) -> dict[str, Any]:
    missing = [c for c in MANIFEST_COLUMNS if c not in row]
    if missing:
        raise ValueError(f"manifest row {row.get('episode_id')!r} lacks {missing}")
    out = {c: row[c] for c in MANIFEST_COLUMNS}
    if not isinstance(out["parameters"], str):
        out["parameters"] = json.dumps(out["parameters"], sort_keys=True, default=str)
    return out


def write_manifest(data_dir: str | os.PathLike[str], rows: Iterable[dict[str, Any]]) -> Path:
    """Replace the manifest atomically with ``rows`` sorted by ``episode_id``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ordered = sorted((_normalise_row(r) for r in rows), key=lambda r: r["episode_id"])
    ids = [r["episode_id"] for r in ordered]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate episode ids in the manifest")
    table = pa.Table.from_pylist(ordered, schema=manifest_schema())
    path = Path(data_dir) / MANIFEST
    # built in memory, written in one plain write: a full disk is one OSError, the old manifest stays
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())
    return path


def read_manifest(data_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of the manifest (sorted by episode id); empty when there is none yet."""
    import pyarrow.parquet as pq

    path = Path(data_dir) / MANIFEST
    if not path.exists():
        return []
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError for a damaged file
        raise UserError(f"manifest {path} is unreadable (damaged or not a parquet file): {one_line(exc)}") from None
    missing = [c for c in MANIFEST_COLUMNS if c not in table.column_names]
    if missing:
        raise UserError(f"manifest {path} lacks columns {missing}")
    return sorted(table.select(list(MANIFEST_COLUMNS)).to_pylist(), key=lambda r: r["episode_id"])


# -- verification -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Expectation:
    """What every episode of one dataset must look like (from ``dataset.json``)."""

    cameras: tuple[str, ...]
    image_size: int | None
    step_length_s: float | None

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> Expectation:
        record = info.get("config", {}).get("record", {})
        cams = tuple(record.get("cameras", ()))
        return cls(cameras=cams, image_size=record.get("image_size"), step_length_s=info.get("step_length_s"))


def episode_problem(path: Path, row: dict[str, Any], expect: Expectation) -> str | None:
    """Why the file at ``path`` does not match its manifest ``row``; ``None`` when it does."""
    if not path.is_file():
        return "missing (listed in the manifest, no file)"
    size = path.stat().st_size
    try:
        rec = read_episode(path)
    except EpisodeFileError as exc:
        return str(exc).replace(f" {path}", "", 1)
    T = rec.n_frames
    problems: list[str] = []
    if rec.episode_id != row["episode_id"]:
        problems.append(f"episode_id attribute {rec.episode_id!r} differs from the manifest's")
    if T != row["n_frames"]:
        problems.append(f"{T} frames, the manifest says {row['n_frames']}")
    if T == 0:
        problems.append("no frames")
    for name, arr, cols in (("state", rec.state, rec.state_columns), ("state_true", rec.state_true, rec.state_true_columns),
                            ("action", rec.action, rec.action_columns)):
        if arr.ndim != 2 or arr.shape[0] != T or arr.shape[1] != len(cols):
            problems.append(f"{name} has shape {arr.shape}, expected ({T}, {len(cols)})")
    for name, arr in (("time_s", rec.time_s), ("time_to_event_s", rec.time_to_event_s)):
        if arr.shape != (T,):
            problems.append(f"{name} has shape {arr.shape}, expected ({T},)")
    if expect.cameras and tuple(rec.cameras) != expect.cameras:
        problems.append(f"cameras {list(rec.cameras)}, the dataset has {list(expect.cameras)}")
    for cam, img in rec.images.items():
        hw = (expect.image_size, expect.image_size) if expect.image_size else img.shape[1:3]
        if img.dtype.name != "uint8" or img.shape != (T, *hw, 3):
            problems.append(f"images/{cam} is {img.dtype}{list(img.shape)}, expected uint8{[T, *hw, 3]}")
    if expect.step_length_s is not None and not math.isclose(rec.step_length_s, expect.step_length_s, abs_tol=1e-9):
        problems.append(f"step length {rec.step_length_s} s, the dataset records {expect.step_length_s} s")
    if bool(rec.collided) != bool(row["collided"]):
        problems.append("collided attribute differs from the manifest's")
    if problems:
        return "; ".join(problems)
    digest = content_sha256(rec.arrays())
    if digest != row["sha256"]:
        return f"checksum mismatch (sha256 {digest[:12]}…, manifest {row['sha256'][:12]}…)"
    if size != row["bytes"]:
        return f"{size} bytes, the manifest says {row['bytes']}"
    return None


def verify_checksums(data_dir: str | os.PathLike[str], rows: Iterable[dict[str, Any]] | None = None, *,
                     progress: bool = False) -> float:
    """Compare each episode's content sha256 with its manifest row (``dataset check``'s checksum test
    alone); raises :class:`EpisodeFileError` naming the first episode that differs. Returns the seconds.

    The checksum is over the decoded arrays (HDF5-layout independent), so this decodes every image
    of every episode: about as long as one pass over the data. ``progress``: a bar on stderr.
    """
    import sys
    import time

    from tqdm import tqdm

    t0 = time.perf_counter()
    data = Path(data_dir)
    rows = list(read_manifest(data) if rows is None else rows)
    # closed (its line ended) before an error propagates, so the error starts a line of its own
    with tqdm(rows, desc="verifying episode checksums", unit="ep", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        for row in bar:
            try:
                _verify_one(data, row)
            except EpisodeFileError:
                bar.leave = False  # the bar is wiped: the error is the one line the user reads
                raise
    return time.perf_counter() - t0


def check_file_size(path: Path, row: dict[str, Any]) -> None:
    """The episode file of a manifest row is there and of the size the manifest says (cheap: no read)."""
    if not path.is_file():
        raise EpisodeFileError(f"episode file not found: {path}")
    size = path.stat().st_size
    if size != row["bytes"]:
        raise EpisodeFileError(f"episode file {path} has {size} bytes, the manifest says {row['bytes']} "
                               f"(truncated or replaced)")


def _verify_one(data: Path, row: dict[str, Any]) -> None:
    """One row's file: present, of its size, of its content checksum (else EpisodeFileError)."""
    path = data / row["file"]
    check_file_size(path, row)
    digest = content_sha256(read_episode(path).arrays())
    if digest != row["sha256"]:
        raise EpisodeFileError(f"episode {row['episode_id']} ({path}) does not match its manifest checksum "
                               f"(sha256 {digest[:12]}…, manifest {row['sha256'][:12]}…): its content changed "
                               f"after it was generated; `risk-plugin dataset check {data}` lists every such file")


@dataclass
class CheckReport:
    n_rows: int = 0
    n_ok: int = 0
    bad: list[tuple[str, str]] = field(default_factory=list)  # (file relative to DATA, reason)

    @property
    def ok(self) -> bool:
        return not self.bad


def check_dataset(data_dir: str | os.PathLike[str]) -> CheckReport:
    """Verify every manifest row's file and flag files the manifest does not list."""
    data = Path(data_dir)
    info = read_dataset_json(data)
    expect = Expectation.from_info(info)
    rows = read_manifest(data)
    report = CheckReport(n_rows=len(rows))
    listed: set[str] = set()
    for row in rows:
        listed.add(row["file"])
        expected_file = episode_file(row["episode_id"])
        if row["file"] != expected_file:
            report.bad.append((row["file"], f"manifest file name should be {expected_file}"))
            continue
        problem = episode_problem(data / row["file"], row, expect)
        if problem is None:
            report.n_ok += 1
        else:
            report.bad.append((row["file"], problem))
    ep_dir = data / EPISODES_DIR
    if ep_dir.is_dir():
        for p in sorted(ep_dir.iterdir()):
            rel = f"{EPISODES_DIR}/{p.name}"
            if rel in listed or _set_aside(p):
                continue
            reason = ("leftover temporary file of an interrupted write" if TMP_MARK in p.name
                      else "not in the manifest")
            report.bad.append((rel, reason))
    return report


def _set_aside(p: Path) -> bool:
    """``episodes/.unlisted/``: files a ``generate --resume`` found there and did not write, moved
    aside (never deleted); not part of the dataset."""
    return p.name == UNLISTED_DIR and p.is_dir()


def file_problems(data_dir: str | os.PathLike[str], rows: Iterable[dict[str, Any]]) -> dict[str, int]:
    """What the file system alone shows (no file is opened): listed files that are missing or whose
    size differs from the manifest's, and files in episodes/ the manifest does not list."""
    data = Path(data_dir)
    missing = size_differs = 0
    listed: set[str] = set()
    for r in rows:
        listed.add(r["file"])
        try:
            size = (data / r["file"]).stat().st_size
        except OSError:
            missing += 1
            continue
        size_differs += int(size != r["bytes"])
    ep_dir = data / EPISODES_DIR
    unlisted = sum(1 for p in ep_dir.iterdir() if f"{EPISODES_DIR}/{p.name}" not in listed
                   and not _set_aside(p)) if ep_dir.is_dir() else 0
    return {"missing": missing, "size_differs": size_differs, "unlisted": unlisted}


def file_problems_hint(data_dir: str | os.PathLike[str], problems: dict[str, int]) -> str | None:
    """One line that says what looks wrong and to run ``dataset check`` (None when nothing does)."""
    words = [f"{n} {what}" for what, n in (("episode file(s) missing", problems.get("missing", 0)),
                                           ("file(s) whose size differs from the manifest's", problems.get("size_differs", 0)),
                                           ("file(s) in episodes/ not in the manifest", problems.get("unlisted", 0)))
             if n]
    if not words:
        return None
    return (f"hint: these counts are the manifest's, but {'; '.join(words)}; "
            f"run `risk-plugin dataset check {data_dir}` to verify every file")


# -- stats ------------------------------------------------------------------------------------
def dataset_stats(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Counts per scenario, collided share, frames and sizes (bytes per frame vs raw uint8), all from
    the manifest; ``file_problems`` / ``hint``: missing, resized or unlisted files, seen from the file
    system alone (no content is read: ``check_dataset`` does that)."""
    info = read_dataset_json(data_dir)
    rows = read_manifest(data_dir)
    expect = Expectation.from_info(info)
    per: dict[str, dict[str, Any]] = {}
    for r in rows:
        s = per.setdefault(r["scenario"], {"episodes": 0, "collided": 0, "frames": 0, "bytes": 0})
        s["episodes"] += 1
        s["collided"] += int(bool(r["collided"]))
        s["frames"] += int(r["n_frames"])
        s["bytes"] += int(r["bytes"])
    for s in per.values():
        s["collided_share"] = round(s["collided"] / s["episodes"], 4) if s["episodes"] else None
    # what each episode is: a scenario episode, or (traffic, --select events) collision / near_miss / calm
    kinds: dict[str, dict[str, int]] = {}
    replay_mismatches = 0  # events: the recording run must repeat the pre-pass's traffic exactly
    contact_kinds: dict[str, dict[str, int]] = {}
    for r in rows:
        kind = "scenario" if r["source"] == "scenario" else \
            str(json.loads(r["parameters"] or "{}").get("kind", "traffic"))
        k = kinds.setdefault(kind, {"episodes": 0, "collided": 0, "frames": 0})
        k["episodes"] += 1
        k["collided"] += int(bool(r["collided"]))
        k["frames"] += int(r["n_frames"])
        params = json.loads(r["parameters"] or "{}") if r["source"] != "scenario" else {}
        # the pre-pass picks every contact; the label is the label truth's (a touch is no collision)
        touched = bool(r["collided"]) if "label_truth" not in params else \
            params.get("sumo_collision_time_s") is not None or params.get("geometric_collision_time_s") is not None
        if kind in ("collision", "near_miss", "calm") and touched != (kind == "collision"):
            replay_mismatches += 1
        if params.get("contact_kind"):  # traffic episodes: their first contact's kind (sim/contacts.py)
            c = contact_kinds.setdefault(params["contact_kind"], {"episodes": 0, "collided": 0})
            c["episodes"] += 1
            c["collided"] += int(bool(r["collided"]))
    n = len(rows)
    frames = sum(int(r["n_frames"]) for r in rows)
    size = sum(int(r["bytes"]) for r in rows)
    collided = sum(int(bool(r["collided"])) for r in rows)
    raw = len(expect.cameras) * (expect.image_size or 0) ** 2 * 3
    bpf = size / frames if frames else None
    return {
        "data_dir": str(data_dir),
        "episodes": n,
        "collided": collided,
        "collided_share": round(collided / n, 4) if n else None,
        "frames": frames,
        "bytes": size,
        "bytes_per_frame": round(bpf, 1) if bpf is not None else None,
        "raw_bytes_per_frame": raw,
        "compression_ratio": round(raw / bpf, 3) if bpf and raw else None,
        "cameras": list(expect.cameras),
        "image_size": expect.image_size,
        "step_length_s": expect.step_length_s,
        "per_scenario": dict(sorted(per.items())),
        "per_kind": dict(sorted(kinds.items())),
        "per_contact_kind": dict(sorted(contact_kinds.items())),
        "replay_mismatches": replay_mismatches,
        "file_problems": (problems := file_problems(data_dir, rows)),
        "hint": file_problems_hint(data_dir, problems),
    }


def format_stats(stats: dict[str, Any]) -> str:
    lines = [f"{'scenario':<22}{'episodes':>9}{'collided':>9}{'share':>7}{'frames':>9}{'MB':>9}"]
    for name, s in stats["per_scenario"].items():
        share = "-" if s["collided_share"] is None else f"{s['collided_share']:.2f}"
        lines.append(f"{name:<22}{s['episodes']:>9}{s['collided']:>9}{share:>7}{s['frames']:>9}{s['bytes'] / 1e6:>9.2f}")
    share = "-" if stats["collided_share"] is None else f"{stats['collided_share']:.2f}"
    lines.append(f"{'total':<22}{stats['episodes']:>9}{stats['collided']:>9}{share:>7}{stats['frames']:>9}"
                 f"{stats['bytes'] / 1e6:>9.2f}")
    if len(stats.get("per_kind", {})) > 1:
        lines.append("by kind: " + ", ".join(f"{k} {v['episodes']} episodes ({v['collided']} collided, {v['frames']} "
                                             f"frames)" for k, v in stats["per_kind"].items()))
    if stats.get("per_contact_kind"):
        lines.append("first contacts by kind (collided: by the label truth): " + ", ".join(
            f"{k} {v['episodes']} ({v['collided']} collided)" for k, v in stats["per_contact_kind"].items()))
    if stats.get("replay_mismatches"):
        lines.append(f"replay: {stats['replay_mismatches']} event episode(s) did not repeat the pre-pass's outcome "
                     "(a collision that did not happen again, or one that did where none was): the recording run's "
                     "traffic differed from the pre-pass's, so something in it changed SUMO")
    if stats["bytes_per_frame"] is not None:
        lines.append(f"bytes/frame {stats['bytes_per_frame']:.0f} (all arrays, compressed) vs raw uint8 images "
                     f"{stats['raw_bytes_per_frame']} ({len(stats['cameras'])}×{stats['image_size']}²×3): "
                     f"ratio {stats['compression_ratio']}")
    if stats.get("hint"):
        lines.append(stats["hint"])
    return "\n".join(lines)
