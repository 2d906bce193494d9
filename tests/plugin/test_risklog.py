"""The risk log: streaming, ground truth at the end, scores worked out by hand; crash-safe parts,
the lock, a full disk."""
from __future__ import annotations

import errno
import math
import os
import time

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.plugin.risklog import (
    COLUMNS,
    FlagTimeline,
    LogWriteError,
    RiskLog,
    lock_path,
    parts_dir,
    read_log,
    score_log,
)


def _row(t, vid, p, flagged, method="dpm"):
    return dict(time_s=t, vehicle_id=vid, method=method, p_mean=p, p_std=0.0, p_q05=p, p_q95=p, mode="certain",
                flagged=flagged, n_samples=10, latency_ms=1.0)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_ground_truth_filled_at_close(tmp_path, suffix):
    log = RiskLog(tmp_path / f"risk{suffix}", flush_rows=2)  # several row groups
    for t in (1.0, 2.0, 3.0, 4.0):
        log.append(**_row(t, "a", 0.1 * t, t >= 3.0))
        log.append(**_row(t, "b", 0.05, False))
    assert log.partial.exists()  # rows are on disk while the run goes on
    assert sorted(p.name for p in log.parts.iterdir()) == [f"part-00000{i}.parquet" for i in (1, 2, 3, 4)]
    assert read_log(tmp_path / f"risk{suffix}").num_rows == 8  # unfinished: read from the parts
    path = log.close({"a": 3.5})
    assert not log.partial.exists() and not lock_path(path).exists()
    t = read_log(path)
    rows = [r for r in t.to_pylist() if r["vehicle_id"] == "a"]
    assert [r["collided_later"] for r in rows] == [True, True, True, False]
    np.testing.assert_allclose([r["time_to_collision_s"] for r in rows[:3]], [2.5, 1.5, 0.5])
    assert rows[3]["time_to_collision_s"] is None or math.isnan(rows[3]["time_to_collision_s"])
    assert not any(r["collided_later"] for r in t.to_pylist() if r["vehicle_id"] == "b")


def test_scores_by_hand(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet")
    # vehicle a collides at t=10: flagged from t=7 (lead 3 s); vehicle b never collides, one false flag.
    for t in np.arange(0.0, 10.0, 1.0):
        log.append(**_row(float(t), "a", 0.9 if t >= 7 else 0.2, bool(t >= 7)))
        log.append(**_row(float(t), "b", 0.6 if t == 4 else 0.1, bool(t == 4)))
    table = read_log(log.close({"a": 10.0}))
    (s,) = score_log(table, eval_interval_s=1.0, horizon_s=5.0)
    # positives: a's rows with 0 < ttc <= 5 -> t = 5..9 (5 rows); a@5,6 have p 0.2 below b@4's 0.6
    assert s.positives == 5 and s.collisions == 1 and s.warned_collisions == 1
    assert s.mean_lead_time_s == pytest.approx(3.0)
    assert s.false_flags_per_hour == pytest.approx(1 / (20 / 3600))
    # ranking: 0.9 (x3, pos), 0.6 (neg), 0.2 (x7 a: 2 pos + 5 neg), 0.1 (x9 neg)
    assert 0.0 < s.average_precision < 1.0 and 0.5 < s.auroc < 1.0


def test_flag_timeline_by_hand_on_shuffled_rows():
    """Rows in any order: what counts is each vehicle's own time order. Vehicle ``a`` collides at
    t = 6.5 (first row ahead of it: t = 1 with 5.5 s to go), flagged at t = 1 (5.5 s ahead: beyond
    the 5-s horizon, so a false flag), off at 2, on again at 3 (lead 3.5 s) and 4. Vehicle ``b`` never
    collides: flagged at 0 and 1 (one rising edge), off at 2, on at 3. ``c`` is flagged at t = 0 right
    after ``b``'s flagged row at 1 in the table: a vehicle's first row is a rising edge even when the
    row before it in vehicle order is flagged."""
    rows = [("b", 3.0, False, True), ("a", 1.0, True, True), ("c", 0.0, False, True), ("a", 4.0, True, True),
            ("b", 0.0, False, True), ("a", 0.0, False, False), ("a", 2.0, True, False), ("b", 1.0, False, True),
            ("a", 3.0, True, True), ("b", 2.0, False, False)]
    vid = [r[0] for r in rows]
    t = [r[1] for r in rows]
    ttc = [6.5 - ti if ahead else math.nan for _, ti, ahead, _ in rows]
    flagged = np.array([r[3] for r in rows])
    tl = FlagTimeline(vid, t, ttc, horizon_s=5.0)
    assert tl.collisions == 1 and tl.collision_time.tolist()[0] == 6.5 and math.isnan(tl.collision_time[1])
    # sorted: a@0..4, b@0..3, c@0; a's rows at 2, 3, 4 are within 5 s of 6.5 (positive), a@1 is not
    assert tl.positive.tolist() == [False, False, True, True, True] + [False] * 5
    assert tl.calm.tolist() == [False] * 5 + [True] * 5
    # rising edges: a@1, a@3, b@0, b@3, c@0; a@3 is followed by the collision within 5 s
    assert tl.false_flags(flagged).tolist() == [False, True, False, False, False, True, False, False, True, True]
    np.testing.assert_allclose(tl.leads_s(flagged), [3.5])
    assert tl.leads_s(np.zeros(len(rows), bool)).size == 0


def test_bad_log_name(tmp_path):
    with pytest.raises(ValueError, match=r"\.parquet or \.csv"):
        RiskLog(tmp_path / "risk.txt")


def test_rows_reach_the_disk_within_the_flush_time(tmp_path):
    """A row waits at most flush_s in memory, also when nothing new is logged (poll, every step);
    the parts are plain Parquet files any Parquet reader takes as one folder (pyarrow datasets, and so
    pandas.read_parquet), an in-flight temporary one skipped."""
    import pyarrow.parquet as pq

    path = tmp_path / "risk.parquet"
    log = RiskLog(path, flush_s=0.2)
    log.append(**_row(0.0, "a", 0.1, False))
    log.poll()
    assert log.rows_on_disk == 0  # younger than 0.2 s: still in memory
    time.sleep(0.25)
    log.poll()
    assert log.rows_on_disk == 1
    log.append(**_row(0.05, "a", 0.2, False))
    time.sleep(0.25)
    log.append(**_row(0.10, "a", 0.3, True))  # the oldest row in memory is 0.25 s old: flushed with it
    assert log.rows_on_disk == 3
    (log.parts / ".part-000003.parquet.tmp-99999").write_bytes(b"half a file of a killed write")
    t = read_log(path)
    assert t.column_names == list(COLUMNS) and t.column("time_s").to_pylist() == [0.0, 0.05, 0.10]
    assert sorted(pq.read_table(log.parts).column("time_s").to_pylist()) == [0.0, 0.05, 0.10]
    final = read_log(log.close({}))
    assert final.num_rows == 3 and final.column_names == [*COLUMNS, "collided_later", "time_to_collision_s"]
    assert not log.parts.exists()


def test_one_writer_per_log_and_a_dead_writers_lock_blocks_nobody(tmp_path):
    path = tmp_path / "risk.parquet"
    first = RiskLog(path)
    first.append(**_row(0.0, "a", 0.1, False))
    first.flush()
    with pytest.raises(UserError, match=rf"being written by another run \(pid {os.getpid()}\)"):
        RiskLog(path)  # flock conflicts between open files, even in one process
    assert read_log(path).num_rows == 1 and lock_path(path).read_text().strip() == str(os.getpid())
    first.close({})
    # a killed writer leaves its lock file (and pid) behind, but the kernel dropped its flock
    lock_path(path).write_text("999999999\n")
    again = RiskLog(path)
    assert lock_path(path).read_text().strip() == str(os.getpid())
    again.abandon()  # refused before anything was logged: the finished log stays as it was
    assert not lock_path(path).exists() and not parts_dir(path).exists() and read_log(path).num_rows == 1


def test_parts_of_an_unfinished_earlier_run_are_replaced(tmp_path):
    path = tmp_path / "risk.csv"
    killed = RiskLog(path)
    for t in (0.0, 0.05, 0.1):
        killed.append(**_row(t, "old", 0.5, False))
    killed.flush()
    killed._release()  # what a kill -9 leaves: parts, no final file, no lock holder
    assert read_log(path).column("vehicle_id").to_pylist() == ["old"] * 3
    log = RiskLog(path)
    log.append(**_row(1.0, "new", 0.1, False))
    rows = read_log(log.close({})).to_pylist()
    assert [r["vehicle_id"] for r in rows] == ["new"]


def test_a_full_disk_keeps_the_rows_written_before(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    path = tmp_path / "risk.parquet"
    log = RiskLog(path, flush_rows=2)
    for t in (0.0, 0.05):
        log.append(**_row(t, "a", 0.1, False))
    assert log.rows_on_disk == 2
    real = pq.write_table

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pq, "write_table", full)
    log.append(**_row(0.10, "a", 0.1, False))
    with pytest.raises(LogWriteError, match=r"No space left on device\); the 2 rows written before are in "):
        log.append(**_row(0.15, "a", 0.1, False))
    assert read_log(path).num_rows == 2 and not list(log.parts.glob(".*"))  # no half part left
    with pytest.raises(LogWriteError, match="No space left"):
        log.close({})
    assert not path.exists() and read_log(path).num_rows == 2 and not lock_path(path).exists()
    # the rows that could not be written stayed in memory: with space again, nothing was lost
    monkeypatch.setattr(pq, "write_table", real)
    log2 = RiskLog(tmp_path / "again.parquet", flush_rows=2)
    monkeypatch.setattr(pq, "write_table", full)
    for t in (0.0, 0.05, 0.10):
        try:
            log2.append(**_row(t, "a", 0.1, False))
        except LogWriteError:
            pass
    monkeypatch.setattr(pq, "write_table", real)
    assert read_log(log2.close({})).column("time_s").to_pylist() == [0.0, 0.05, 0.10]
