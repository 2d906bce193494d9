"""The risk log (docs/architecture.md §3): one row per equipped vehicle per evaluated step, per method.

Crash-safe on disk. While the simulation runs, rows are buffered and written as closed Parquet
files ``<log>.parts/part-000001.parquet``, ``part-000002.parquet``, ... (each written to a hidden
temporary name and renamed when complete, :func:`risk_plugin.files.atomic_path` with ``hidden=True``) at least
every ``flush_s`` (1 s) of wall time or every ``flush_rows`` rows, whichever comes first; so after a
``kill -9`` every row older than about a second is in a complete part that pyarrow, pandas and
:func:`read_log` read. Nothing is ever reopened or rewritten while the run goes on (memory and the
cost of a flush stay flat over hours). :meth:`RiskLog.close` adds the ground truth known at the end
(collisions that really happened), writes the final Parquet or CSV atomically and removes the parts.

One run writes a log at a time: ``<log>.lock`` holds an exclusive ``flock`` (and the writer's pid)
while a :class:`RiskLog` is open; a second writer is refused at once. The kernel drops the lock
when its process dies, so the lock file a killed run leaves behind blocks nobody.
"""
from __future__ import annotations

import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

COLUMNS = ("time_s", "vehicle_id", "method", "p_mean", "p_std", "p_q05", "p_q95", "mode", "flagged",
           "n_samples", "latency_ms", "measure")
TRUTH_COLUMNS = ("collided_later", "time_to_collision_s")
# the collision time by each truth (sim/contacts.py TRUTHS): "any" is time_to_collision_s itself
TRUTH_TIME_COLUMNS = {"any": "time_to_collision_s", "rule": "time_to_rule_collision_s",
                      "sumo": "time_to_sumo_collision_s"}
HORIZON_S = 5.0  # the model's horizon: a warning counts if the collision follows within it
FLUSH_S = 1.0  # the longest a logged row waits in memory before it is on disk (wall time)
FLUSH_ROWS = 2000
_PART = re.compile(r"^part-(\d+)\.parquet$")


def _schema(extra: tuple[str, ...] = ()) -> Any:
    """The log's columns; ``extra``: the uncertainty columns a run adds (float32, NaN where a row has none)."""
    import pyarrow as pa

    return pa.schema([
        ("time_s", pa.float64()), ("vehicle_id", pa.string()), ("method", pa.string()),
        ("p_mean", pa.float32()), ("p_std", pa.float32()), ("p_q05", pa.float32()), ("p_q95", pa.float32()),
        ("mode", pa.string()), ("flagged", pa.bool_()), ("n_samples", pa.int32()), ("latency_ms", pa.float32()),
        ("measure", pa.float64()), *((c, pa.float32()) for c in extra),
    ])


def parts_dir(path: str | os.PathLike[str]) -> Path:
    """Where the rows of the log at ``path`` are while its run goes on: ``<log>.parts/``."""
    path = Path(path)
    return path.with_name(path.name + ".parts")


def lock_path(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _part_name(n: int) -> str:
    return f"part-{n:06d}.parquet"


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def _lock(lock: Path, log: Path) -> int:
    """An exclusive flock on ``lock`` (created if missing), with our pid written in it; the fd.

    A holder that finishes unlinks the lock file while still holding it, so a waiter that got the
    lock of an unlinked file retries on the file now at the path (the usual flock-file protocol)."""
    import fcntl

    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UserError(f"risk log {log}: cannot create its lock file {lock} ({_reason(exc)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            os.close(fd)
            who = f" (pid {holder})" if holder.isdigit() else ""
            raise UserError(f"risk log {log} is being written by another run{who}; it holds {lock}") from None
        except OSError as exc:
            os.close(fd)
            raise UserError(f"risk log {log}: cannot lock {lock} ({_reason(exc)})") from None
        try:
            st, now = os.fstat(fd), os.stat(lock)
            same = (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino)
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError as exc:
        _unlock(fd, lock)
        raise UserError(f"risk log {log}: cannot write its lock file {lock} ({_reason(exc)})") from None
    return fd


def _unlock(fd: int, lock: Path) -> None:
    try:
        lock.unlink(missing_ok=True)  # while still holding it: see _lock
    except OSError:
        pass
    os.close(fd)


class LogWriteError(UserError):
    """The risk log could not be written (disk full, folder gone); the message says where the rows
    written before are."""


def _check_extra_columns(names: tuple[str, ...]) -> None:
    clash = [c for c in names if c in COLUMNS or c in TRUTH_COLUMNS or c in TRUTH_TIME_COLUMNS.values()]
    if clash:
        raise ValueError(f"{clash[0]!r} is a column of every risk log")


class RiskLog:
    """Streams rows to ``<log>.parts/``; ``close(collisions)`` writes the final log with ground truth."""

    def __init__(self, path: str | os.PathLike[str], *, flush_rows: int = FLUSH_ROWS,
                 flush_s: float = FLUSH_S, extra_columns: tuple[str, ...] = ()) -> None:
        path = Path(path)
        if path.suffix not in (".parquet", ".csv"):
            raise ValueError(f"risk log must end in .parquet or .csv, got {path.name}")
        _check_extra_columns(tuple(extra_columns))
        # Opened now, not at the first flush: pyarrow's Parquet and filesystem modules load here,
        # at start-up (+30 MB RSS once), instead of showing as a memory jump an hour into a run.
        import pyarrow.parquet  # noqa: F401

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"risk log {path}: cannot create its folder ({_reason(exc)})") from None
        self.path = path
        self.parts = parts_dir(path)
        self._lock_file = lock_path(path)
        self._lock_fd: int | None = _lock(self._lock_file, path)
        self._made_parts = not self.parts.is_dir()
        try:
            self.parts.mkdir(exist_ok=True)
        except OSError as exc:
            self._release()
            raise UserError(f"risk log {path}: cannot create {self.parts} ({_reason(exc)})") from None
        self._stale = True  # parts an earlier, unfinished run may have left: removed before our first
        # the uncertainty columns (ood, ...): NaN where a row has none (checked before the lock is taken)
        self.extra_columns = tuple(dict.fromkeys(extra_columns))
        self._columns = COLUMNS + self.extra_columns
        self._rows: dict[str, list[Any]] = {c: [] for c in self._columns}
        self._oldest: float | None = None  # monotonic time of the oldest row in memory
        self._flush_rows = flush_rows
        self._flush_s = flush_s
        self._next_part = 1
        self.n_rows = 0  # rows appended
        self.rows_on_disk = 0  # rows in complete parts
        self._closed = False

    def add_columns(self, names: tuple[str, ...]) -> None:
        """Add uncertainty columns (float32) before the first row: the plugin names them once it
        knows its model (the log is opened first, to take its lock)."""
        if self.n_rows:
            raise ValueError("columns can only be added to a risk log before its first row")
        _check_extra_columns(names)
        self.extra_columns = tuple(dict.fromkeys((*self.extra_columns, *names)))
        self._columns = COLUMNS + self.extra_columns
        self._rows = {c: [] for c in self._columns}

    @property
    def partial(self) -> Path:
        """The folder the rows stream into while the run goes on (the parts)."""
        return self.parts

    def append(self, **row: Any) -> None:
        row.setdefault("measure", math.nan)  # a baseline's own value (TTC in s, DRAC in m/s²); NaN for the DPM
        for c in COLUMNS:
            self._rows[c].append(row[c])
        for c in self.extra_columns:
            self._rows[c].append(row.get(c, math.nan))
        self.n_rows += 1
        if self._oldest is None:
            self._oldest = time.monotonic()
        if len(self._rows["time_s"]) >= self._flush_rows or time.monotonic() - self._oldest >= self._flush_s:
            self.flush()

    def poll(self) -> None:
        """Flush when the oldest row in memory is ``flush_s`` old: the run calls this every step, so
        rows reach the disk on time also while nothing new is logged."""
        if self._oldest is not None and time.monotonic() - self._oldest >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the rows in memory as the next part. On an error they stay in memory (a later
        flush or :meth:`close` tries again) and a :class:`LogWriteError` says where the rest is."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from risk_plugin.files import atomic_path

        if not self._rows["time_s"]:
            return
        table = pa.table(self._rows, schema=_schema(self.extra_columns))
        part = self.parts / _part_name(self._next_part)
        try:
            self._clear_stale()
            with atomic_path(part, hidden=True) as tmp:
                pq.write_table(table, tmp)
        except OSError as exc:
            raise self._write_error(f"cannot write {part.name}", exc) from exc
        # one assignment: a KeyboardInterrupt (SIGTERM) lands before or after all four stores, not between
        empty: dict[str, list[Any]] = {c: [] for c in self._columns}
        self._next_part, self.rows_on_disk, self._rows, self._oldest = (
            self._next_part + 1, self.rows_on_disk + table.num_rows, empty, None)

    def close(self, collisions: dict[str, float], *, truths: dict[str, dict[str, float]] | None = None) -> Path:
        """Finish: ground truth from ``collisions`` (vehicle id → first collision time, every contact), and
        for each other truth in ``truths`` (``rule``, ``sumo``: vehicle id → its first collision by that
        truth) the time to it, ``time_to_<truth>_collision_s`` (:data:`TRUTH_TIME_COLUMNS`)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        from risk_plugin.files import atomic_path

        if self._closed:  # closed before: the final log is written
            return self.path
        try:
            self.flush()
            try:
                self._clear_stale()
            except OSError as exc:
                raise self._write_error(f"cannot clear {self.parts}", exc) from exc
            table = self._read_parts()
            times = table.column("time_s").to_numpy()
            vids = table.column("vehicle_id").to_pylist()
            later, ttc = _time_to(collisions, vids, times)
            table = table.append_column("collided_later", pa.array(later, pa.bool_()))
            table = table.append_column("time_to_collision_s", pa.array(ttc, pa.float64()))
            for truth, column in TRUTH_TIME_COLUMNS.items():
                if truth != "any" and truths is not None and truth in truths:
                    table = table.append_column(column, pa.array(_time_to(truths[truth], vids, times)[1], pa.float64()))
            try:
                with atomic_path(self.path) as tmp:
                    if self.path.suffix == ".csv":
                        import pyarrow.csv as pcsv

                        pcsv.write_csv(table, tmp)
                    else:
                        pq.write_table(table, tmp)
            except OSError as exc:
                raise self._write_error("cannot write the final log", exc) from exc
            try:  # the final log is complete: its parts go
                for n in range(1, self._next_part):
                    (self.parts / _part_name(n)).unlink(missing_ok=True)
                self._stale = True  # and what killed writes may have left (hidden temporary parts)
                self._clear_stale()
                self.parts.rmdir()
            except OSError:
                pass
        finally:
            self._closed = True
            self._release()
        return self.path

    def abandon(self) -> None:
        """Give the path back without writing a log (a run refused before it logged anything): the
        lock is released and the empty parts folder removed; an older log there stays as it was."""
        if self._closed:
            return
        self._closed = True
        if self._next_part == 1 and self._made_parts:
            try:
                self.parts.rmdir()
            except OSError:
                pass
        self._release()

    # -- internals --------------------------------------------------------------------------
    def _release(self) -> None:
        if self._lock_fd is not None:
            fd, self._lock_fd = self._lock_fd, None
            _unlock(fd, self._lock_file)

    def _clear_stale(self) -> None:
        """Remove the parts of an earlier unfinished run at this path (its rows are replaced, as its
        final log would be), once, before our first part."""
        if not self._stale:
            return
        for p in self.parts.iterdir():
            if _PART.match(p.name) or (p.name.startswith(".part-") and ".tmp-" in p.name):
                p.unlink(missing_ok=True)
        self._stale = False

    def _read_parts(self) -> Any:
        import pyarrow as pa
        import pyarrow.parquet as pq

        tables = [pq.read_table(self.parts / _part_name(n)) for n in range(1, self._next_part)]
        return pa.concat_tables(tables) if tables else _schema(self.extra_columns).empty_table()

    def _write_error(self, what: str, exc: OSError) -> LogWriteError:
        kept = (f"the {self.rows_on_disk} rows written before are in {self.parts} (read_log reads them)"
                if self.rows_on_disk else "no rows had been written yet")
        return LogWriteError(f"risk log {self.path}: {what} ({_reason(exc)}); {kept}")


def _time_to(collisions: dict[str, float], vids: list[str], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: whether its vehicle's collision is still ahead, and how long until it (NaN when none)."""
    t_coll = np.array([collisions.get(v, math.nan) for v in vids], dtype=np.float64)
    later = np.nan_to_num(t_coll, nan=-np.inf) >= times - 1e-9
    return later, np.where(later, t_coll - times, np.nan)


def with_truth(table: Any, truth: str) -> Any:
    """``table`` scored against ``truth`` (``rule``, ``sumo``, ``any``): its ``time_to_collision_s`` and
    ``collided_later`` are that truth's. A log that does not carry the truth is refused in one line."""
    import pyarrow as pa

    from risk_plugin.sim.contacts import check_truth

    column = TRUTH_TIME_COLUMNS[check_truth(truth)]
    if column == "time_to_collision_s":
        return table
    if column not in table.column_names:
        raise UserError(f"the risk log has no {column} (written before the truth rule, or unfinished): "
                        f"score it with --truth any")
    ttc = table.column(column)
    table = table.set_column(table.column_names.index("time_to_collision_s"), "time_to_collision_s", ttc)
    later = pa.array(np.isfinite(ttc.to_numpy(zero_copy_only=False).astype(np.float64)), pa.bool_())
    return table.set_column(table.column_names.index("collided_later"), "collided_later", later)


def read_parts(folder: str | os.PathLike[str]) -> Any:
    """The rows of an unfinished log: every complete part in ``folder`` in order (11 columns, no
    ground truth); an empty table when there is none yet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    numbered = []
    for p in Path(folder).iterdir():
        m = _PART.match(p.name)
        if m:
            numbered.append((int(m.group(1)), p))
    tables = [pq.read_table(p) for _, p in sorted(numbered)]
    return pa.concat_tables(tables) if tables else _schema().empty_table()


def read_log(path: str | os.PathLike[str]) -> Any:
    """The log as a pyarrow Table (Parquet or CSV). A log whose run has not finished (killed, or
    still going) has no final file yet: then the rows of its parts, without the ground-truth
    columns (:func:`read_parts`)."""
    path = Path(path)
    parts = parts_dir(path)
    if not path.exists() and parts.is_dir():
        try:
            return read_parts(parts)
        except FileNotFoundError:  # the run finished meanwhile: its final file replaced the parts
            if not path.exists():
                raise
    if path.suffix == ".csv":
        import pyarrow.csv as pcsv

        return pcsv.read_csv(path)
    import pyarrow.parquet as pq

    return pq.read_table(path)


@dataclass(frozen=True)
class Score:
    method: str
    rows: int
    positives: int
    average_precision: float
    auroc: float
    collisions: int
    warned_collisions: int
    mean_lead_time_s: float
    false_flags_per_hour: float

    def as_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in self.__dict__.items()}


class FlagTimeline:
    """One method's rows of a risk log ordered by vehicle, then time: the single definition of what
    a flag does, counted with no loop over vehicles. ``score_log``, ``traffic-eval``'s calm share and
    ``calibrate``'s threshold search (``traffic_eval.NetFlagCounts``) all count through it.

    A row is *positive* when a collision follows within ``horizon_s``; a vehicle is *calm* when none
    of its rows has a collision ahead. For a bool per row (the table's order), a *false flag* is a
    rising edge (flagged, and the vehicle's previous row was not) on a row that is not positive; a
    colliding vehicle is *warned* when it is flagged within ``horizon_s`` before its collision, the
    lead being the collision time less the first such row's time."""

    def __init__(self, vehicle_ids: Any, time_s: Any, time_to_collision_s: Any, *, horizon_s: float = HORIZON_S
                 ) -> None:
        vids = np.asarray(vehicle_ids, dtype=object)
        times = np.asarray(time_s, dtype=np.float64)
        ttc = np.asarray(time_to_collision_s, dtype=np.float64)
        self.vehicle_names, vehicle = np.unique(vids, return_inverse=True)
        self.order = np.lexsort((times, vehicle))
        self.vehicle = vehicle[self.order]
        self.time = times[self.order]
        self.first = np.concatenate([[True], self.vehicle[1:] != self.vehicle[:-1]])
        ttc_sorted = ttc[self.order]
        self.positive = np.nan_to_num(ttc_sorted, nan=np.inf) <= horizon_s
        self.horizon_s = horizon_s
        # each colliding vehicle's collision: its first row with a collision ahead, plus that time
        ahead = np.flatnonzero(np.isfinite(ttc_sorted))
        colliders, first_ahead = np.unique(self.vehicle[ahead], return_index=True)
        self.collision_time = np.full(len(self.vehicle_names), np.nan)
        self.collision_time[colliders] = (self.time + ttc_sorted)[ahead[first_ahead]]
        self.calm = np.isnan(self.collision_time)[self.vehicle]

    @classmethod
    def of(cls, table: Any, *, horizon_s: float = HORIZON_S) -> FlagTimeline:
        return cls(table.column("vehicle_id").to_pylist(),
                   table.column("time_s").to_numpy(zero_copy_only=False),
                   table.column("time_to_collision_s").to_numpy(zero_copy_only=False), horizon_s=horizon_s)

    @property
    def collisions(self) -> int:
        return int(np.isfinite(self.collision_time).sum())

    def sorted_flags(self, flagged: Any) -> np.ndarray:
        return np.asarray(flagged, dtype=bool)[self.order]

    def false_flags(self, flagged: Any) -> np.ndarray:
        """Per row in vehicle-then-time order: a rising edge not followed by a collision in time."""
        f = self.sorted_flags(flagged)
        rising = f & ~(np.concatenate([[False], f[:-1]]) & ~self.first)
        return rising & ~self.positive

    def leads_s(self, flagged: Any) -> np.ndarray:
        """The warning lead of each warned colliding vehicle, in vehicle order."""
        f = self.sorted_flags(flagged)
        t_coll = self.collision_time[self.vehicle]
        with np.errstate(invalid="ignore"):
            warn = f & (self.time >= t_coll - self.horizon_s) & (self.time <= t_coll)
        rows = np.flatnonzero(warn)
        warned, first = np.unique(self.vehicle[rows], return_index=True)
        return self.collision_time[warned] - self.time[rows[first]]


def score_log(table: Any, *, eval_interval_s: float, horizon_s: float = HORIZON_S) -> list[Score]:
    """AP / AUROC of the risk against 'collides within the horizon', warning lead time before each
    collision (first flag within the horizon before it), and false flags (rising edges not followed
    by a collision within the horizon) per hour of equipped driving (:class:`FlagTimeline`)."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    d = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    out = []
    for method in sorted(set(d["method"].tolist())):
        m = d["method"] == method
        p, flag = d["p_mean"][m], d["flagged"][m].astype(bool)
        timeline = FlagTimeline(d["vehicle_id"][m], d["time_s"][m], d["time_to_collision_s"][m], horizon_s=horizon_s)
        y = np.nan_to_num(d["time_to_collision_s"][m].astype(np.float64), nan=np.inf) <= horizon_s
        ap = float(average_precision_score(y, p)) if 0 < y.sum() < len(y) else math.nan
        auc = float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else math.nan
        leads = timeline.leads_s(flag)
        hours = max(len(p) * eval_interval_s / 3600.0, 1e-12)
        out.append(Score(method=method, rows=int(len(p)), positives=int(y.sum()), average_precision=ap, auroc=auc,
                         collisions=timeline.collisions, warned_collisions=len(leads),
                         mean_lead_time_s=float(np.mean(leads)) if len(leads) else math.nan,
                         false_flags_per_hour=int(timeline.false_flags(flag).sum()) / hours))
    return out


def flag_scores(table: Any, time_constant_s: float) -> np.ndarray:
    """What the plugin drew each logged row's flag on: ``p_mean``, or with a time constant its
    exponential average over that vehicle's earlier rows (:func:`smoothed_risk`, as the plugin does)."""
    from risk_plugin.plugin.config import smoothed_risk

    p = table.column("p_mean").to_numpy(zero_copy_only=False).astype(np.float64)
    if not time_constant_s:
        return p
    vids = table.column("vehicle_id").to_pylist()
    times = table.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
    score = np.empty_like(p)
    last: dict[str, tuple[float, float]] = {}
    for i in sorted(range(len(p)), key=lambda i: (vids[i], times[i])):
        score[i] = smoothed_risk(last.get(vids[i]), float(p[i]), float(times[i]), time_constant_s)
        last[vids[i]] = (float(score[i]), float(times[i]))
    return score
