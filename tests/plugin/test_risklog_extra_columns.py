"""The risk log's uncertainty columns (RiskLog.add_columns): float32, NaN where a row gives none, named
before the first row; a log without them keeps the old schema."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from risk_plugin.plugin.risklog import COLUMNS, TRUTH_COLUMNS, RiskLog, read_log

OLD_SCHEMA = [("time_s", pa.float64()), ("vehicle_id", pa.string()), ("method", pa.string()),
              ("p_mean", pa.float32()), ("p_std", pa.float32()), ("p_q05", pa.float32()), ("p_q95", pa.float32()),
              ("mode", pa.string()), ("flagged", pa.bool_()), ("n_samples", pa.int32()),
              ("latency_ms", pa.float32()), ("measure", pa.float64()),
              ("collided_later", pa.bool_()), ("time_to_collision_s", pa.float64())]


def _row(t, vid, method="dpm", **extra):
    return dict(time_s=t, vehicle_id=vid, method=method, p_mean=0.25, p_std=0.0, p_q05=0.25, p_q95=0.25,
                mode="certain", flagged=False, n_samples=10, latency_ms=1.0, **extra)


def _fields(schema) -> list[tuple[str, pa.DataType]]:
    return [(f.name, f.type) for f in schema]


@pytest.mark.parametrize("flush_rows", [1, 100])  # one part per row, or all rows in one
def test_extra_columns_are_float32_and_nan_where_a_row_has_none(tmp_path, flush_rows):
    log = RiskLog(tmp_path / "risk.parquet", flush_rows=flush_rows)
    log.add_columns(("ood", "gal_std"))
    log.append(**_row(1.0, "a", ood=0.5, gal_std=0.25))
    log.append(**_row(1.0, "a", method="ttc"))  # a baseline gives neither
    log.append(**_row(2.0, "a", ood=2.0))  # no gal_std this row
    path = log.close({})
    table = pq.read_table(path)
    assert _fields(table.schema) == [*OLD_SCHEMA[:12], ("ood", pa.float32()), ("gal_std", pa.float32()),
                                     *OLD_SCHEMA[12:]]
    ood = table.column("ood").to_numpy(zero_copy_only=False)
    gal = table.column("gal_std").to_numpy(zero_copy_only=False)
    np.testing.assert_array_equal(ood, np.array([0.5, np.nan, 2.0], dtype=np.float32))
    np.testing.assert_array_equal(gal, np.array([0.25, np.nan, np.nan], dtype=np.float32))
    assert table.column("ood").null_count == 0  # NaN, not null
    assert table.column("method").to_pylist() == ["dpm", "ttc", "dpm"]


def test_extra_columns_are_in_the_parts_of_an_unfinished_log(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet", flush_rows=1)
    log.add_columns(("ood",))
    log.append(**_row(1.0, "a", ood=1.5))
    part = read_log(tmp_path / "risk.parquet")  # still running: the parts
    assert part.column("ood").type == pa.float32() and part.column("ood").to_pylist() == [1.5]
    log.close({})


def test_columns_given_at_open_and_added_merge_in_order(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet", extra_columns=("ood",))
    log.add_columns(("gal_std", "ood", "ood_hidden"))
    assert log.extra_columns == ("ood", "gal_std", "ood_hidden")
    log.append(**_row(0.5, "b", ood_hidden=3.0))
    table = read_log(log.close({}))
    assert table.column_names[12:15] == ["ood", "gal_std", "ood_hidden"]
    assert table.column("ood_hidden").to_pylist() == [3.0]
    assert math.isnan(table.column("ood").to_pylist()[0])


def test_add_columns_after_the_first_row_is_refused_and_the_log_goes_on(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet", flush_rows=1)  # the row is flushed already: still refused
    log.append(**_row(1.0, "a"))
    with pytest.raises(ValueError, match="before its first row"):
        log.add_columns(("ood",))
    assert log.extra_columns == ()
    log.append(**_row(2.0, "a", ood=1.0))  # a value for a column the log does not have is ignored
    table = pq.read_table(log.close({"a": 3.0}))
    assert _fields(table.schema) == OLD_SCHEMA
    assert table.num_rows == 2
    np.testing.assert_allclose(table.column("time_to_collision_s").to_numpy(), [2.0, 1.0])


@pytest.mark.parametrize("name", ["p_mean", "measure", *TRUTH_COLUMNS])
def test_add_columns_refuses_a_column_of_every_log(tmp_path, name):
    log = RiskLog(tmp_path / "risk.parquet")
    with pytest.raises(ValueError, match="column of every risk log"):
        log.add_columns(("ood", name))
    assert log.extra_columns == ()  # nothing half-added
    log.abandon()


def test_a_log_without_extras_has_exactly_the_old_schema(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet")
    log.append(**_row(1.0, "a"))
    table = pq.read_table(log.close({}))
    assert _fields(table.schema) == OLD_SCHEMA
    assert tuple(table.column_names[:12]) == COLUMNS
    # an empty add_columns changes nothing either
    log = RiskLog(tmp_path / "empty.parquet")
    log.add_columns(())
    log.append(**_row(1.0, "a"))
    assert _fields(pq.read_table(log.close({})).schema) == OLD_SCHEMA


def test_add_columns_refuses_a_truth_time_column(tmp_path):
    log = RiskLog(tmp_path / "risk.parquet")
    with pytest.raises(ValueError, match="column"):
        log.add_columns(("time_to_rule_collision_s",))
    log.abandon()


def test_extra_columns_at_open_are_checked_like_added_ones(tmp_path):
    try:
        log = RiskLog(tmp_path / "risk.parquet", extra_columns=("p_mean",))
    except ValueError as exc:
        assert "column of every risk log" in str(exc)
        return
    log.abandon()  # the lock goes back either way
    pytest.fail("RiskLog accepted the extra column 'p_mean', a column of every risk log")
