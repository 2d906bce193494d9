"""The risk log (docs/architecture.md §3): one row per equipped vehicle per evaluated step, per method.

Rows stream into ``<log>.partial.parquet`` row groups while the simulation runs (a crash keeps
what was written); :meth:`RiskLog.close` adds the ground truth known at the end (collisions that
really happened) and writes the final Parquet or CSV atomically.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

COLUMNS = ("time_s", "vehicle_id", "method", "p_mean", "p_std", "p_q05", "p_q95", "mode", "flagged",
           "n_samples", "latency_ms")
TRUTH_COLUMNS = ("collided_later", "time_to_collision_s")
HORIZON_S = 5.0  # the model's horizon: a warning counts if the collision follows within it


def _schema() -> Any:
    import pyarrow as pa

    return pa.schema([
        ("time_s", pa.float64()), ("vehicle_id", pa.string()), ("method", pa.string()),
        ("p_mean", pa.float32()), ("p_std", pa.float32()), ("p_q05", pa.float32()), ("p_q95", pa.float32()),
        ("mode", pa.string()), ("flagged", pa.bool_()), ("n_samples", pa.int32()), ("latency_ms", pa.float32()),
    ])


class RiskLog:
    """Streams rows to disk; ``close(collisions)`` writes the final log with ground truth."""

    def __init__(self, path: str | os.PathLike[str], *, flush_rows: int = 2000) -> None:
        path = Path(path)
        if path.suffix not in (".parquet", ".csv"):
            raise ValueError(f"risk log must end in .parquet or .csv, got {path.name}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.partial = path.with_name(path.name + ".partial.parquet")
        self._rows: dict[str, list[Any]] = {c: [] for c in COLUMNS}
        # Opened now, not at the first flush: pyarrow's Parquet and filesystem modules load here,
        # at start-up (+30 MB RSS once), instead of showing as a memory jump an hour into a run.
        import pyarrow.parquet as pq

        self._writer: Any = pq.ParquetWriter(self.partial, _schema())
        self._flush_rows = flush_rows
        self.n_rows = 0

    def append(self, **row: Any) -> None:
        for c in COLUMNS:
            self._rows[c].append(row[c])
        self.n_rows += 1
        if len(self._rows["time_s"]) >= self._flush_rows:
            self.flush()

    def flush(self) -> None:
        import pyarrow as pa

        if not self._rows["time_s"]:
            return
        table = pa.table(self._rows, schema=_schema())
        self._writer.write_table(table)
        self._rows = {c: [] for c in COLUMNS}

    def close(self, collisions: dict[str, float]) -> Path:
        """Finish: ground truth from ``collisions`` (vehicle id → first collision time)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._writer is None:  # closed before: the final log is written
            return self.path
        self.flush()
        self._writer.close()
        self._writer = None
        table = pq.read_table(self.partial)
        times = table.column("time_s").to_numpy()
        vids = table.column("vehicle_id").to_pylist()
        t_coll = np.array([collisions.get(v, math.nan) for v in vids], dtype=np.float64)
        later = np.nan_to_num(t_coll, nan=-np.inf) >= times - 1e-9
        ttc = np.where(later, t_coll - times, np.nan)
        table = table.append_column("collided_later", pa.array(later, pa.bool_()))
        table = table.append_column("time_to_collision_s", pa.array(ttc, pa.float64()))
        from risk_plugin.files import atomic_path

        with atomic_path(self.path) as tmp:
            if self.path.suffix == ".csv":
                import pyarrow.csv as pcsv

                pcsv.write_csv(table, tmp)
            else:
                pq.write_table(table, tmp)
        self.partial.unlink(missing_ok=True)
        return self.path


def read_log(path: str | os.PathLike[str]) -> Any:
    """The log as a pyarrow Table (Parquet or CSV)."""
    path = Path(path)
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


def score_log(table: Any, *, eval_interval_s: float, horizon_s: float = HORIZON_S) -> list[Score]:
    """AP / AUROC of the risk against 'collides within the horizon', warning lead time before each
    collision (first flag within the horizon before it), and false flags (rising edges not followed
    by a collision within the horizon) per hour of equipped driving."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    d = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    out = []
    for method in sorted(set(d["method"].tolist())):
        m = d["method"] == method
        t, vid, p, flag = d["time_s"][m], d["vehicle_id"][m], d["p_mean"][m], d["flagged"][m].astype(bool)
        ttc = d["time_to_collision_s"][m].astype(np.float64)
        y = np.nan_to_num(ttc, nan=np.inf) <= horizon_s
        ap = float(average_precision_score(y, p)) if 0 < y.sum() < len(y) else math.nan
        auc = float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else math.nan
        leads, n_coll, false_flags = [], 0, 0
        for v in sorted(set(vid.tolist())):
            sel = vid == v
            order = np.argsort(t[sel])
            tv, fv, tcv = t[sel][order], flag[sel][order], ttc[sel][order]
            rising = fv & ~np.concatenate([[False], fv[:-1]])
            false_flags += int(np.sum(rising & ~(np.nan_to_num(tcv, nan=np.inf) <= horizon_s)))
            if np.isfinite(tcv).any():
                n_coll += 1
                t_coll = float(tv[np.isfinite(tcv)][0] + tcv[np.isfinite(tcv)][0])
                warn = fv & (tv >= t_coll - horizon_s) & (tv <= t_coll)
                if warn.any():
                    leads.append(t_coll - float(tv[warn][0]))
        hours = max(len(t) * eval_interval_s / 3600.0, 1e-12)
        out.append(Score(method=method, rows=int(len(t)), positives=int(y.sum()), average_precision=ap, auroc=auc,
                         collisions=n_coll, warned_collisions=len(leads),
                         mean_lead_time_s=float(np.mean(leads)) if leads else math.nan,
                         false_flags_per_hour=false_flags / hours))
    return out
