"""The warning head (model/warning.py): its features worked out by hand (the base row, the change and
the running maximum, in time per vehicle), the event's labels, the net's score by hand, training on a
toy set, the file it travels in (and every way that file can be wrong) and the checkpoint round trip."""
from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.model import checkpoint
from risk_plugin.model.calibration import Calibration
from risk_plugin.model.warning import (
    BASE_WIDTH,
    FILE,
    HISTORY,
    MEASURES,
    WIDTH,
    WarningHead,
    base_row,
    check_calibration,
    event_targets,
    features_in_time,
    head_width,
    load_warning,
    row_features,
    save_warning,
    train_head,
)
from risk_plugin.sim.conflict import CONFLICT_COLUMNS
from risk_plugin.sim.frames import pressing
from risk_plugin.sim.frames import sensor_group_columns as sensor_columns
from risk_plugin.sim.radar import RADAR_COLUMNS

NAN, INF = math.nan, math.inf
LN3 = math.log(3.0)  # logit(0.75) = -logit(0.25)


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def _head(*, hidden: int = 3, width: int = WIDTH, seed: int = 0, threshold: float = 0.25,
          block: dict | None = None) -> WarningHead:
    rng = np.random.default_rng(seed)
    return WarningHead(mean=rng.normal(size=width), std=rng.uniform(0.5, 2.0, size=width),
                       w1=rng.normal(size=(hidden, width)), b1=rng.normal(size=hidden), w2=rng.normal(size=hidden),
                       b2=float(rng.normal()), threshold=threshold,
                       block=dict(block if block is not None else {"truth": "rule",
                                                                   "calibration": {"scale": 2.0, "bias": -1.0}}))


def test_the_layout_constants():
    assert [m for m, _ in MEASURES] == ["ttc", "drac", "pet", "ttc2d"]
    assert (BASE_WIDTH, WIDTH, HISTORY, FILE) == (12, 36, 4, "warning.safetensors")


# -- the base row by hand ---------------------------------------------------------------------------
def test_base_row_by_hand():
    row = base_row(0.5, 0.5, 0.5, 0.01, [1.0, 4.0, NAN, INF])
    assert row.dtype == np.float32 and row.shape == (BASE_WIDTH,)
    # logit(0.5) = 0 three times; 10 * 0.01; TTC 1 s -> 1/(1+1); DRAC 4 -> 4/5; PET NaN, 2-D TTC inf: none
    np.testing.assert_allclose(row, [0, 0, 0, 0.1, 1, 0.5, 1, 0.8, 0, 0, 0, 0], rtol=1e-6)
    row = base_row(0.75, 0.25, 0.75, 0.2, [3.0, 2.5, 0.0, 9.0])
    np.testing.assert_allclose(row, [LN3, -LN3, LN3, 2.0, 1, 0.25, 1, 0.5, 1, 1.0, 1, 0.1], rtol=1e-6)


# -- the sensor readings a head may read besides ---------------------------------------------------
def test_sensor_groups_and_the_widths_they_make():
    assert sensor_columns(()) == ()
    assert sensor_columns(["conflict"]) == CONFLICT_COLUMNS
    assert sensor_columns(("radar", "conflict")) == (*RADAR_COLUMNS, *CONFLICT_COLUMNS)  # in the order asked
    # 3 x (12 + 9 conflict columns), 3 x (12 + 9 + 8 radar columns)
    assert (head_width(), head_width(9), head_width(17)) == (36, 63, 87)
    with pytest.raises(UserError, match="unknown sensor group 'lidar' for the warning head: one of conflict, radar, road"):
        sensor_columns(["conflict", "lidar"])


def test_base_row_with_sensors_negates_times_and_distances_so_the_maximum_keeps_the_most_pressing():
    cols = ("conflict_gap_s", "conflict_foe_dist_m", "conflict_foe_speed_mps", "conflict_count")
    np.testing.assert_array_equal(pressing(cols, [[0.75, 20.0, 12.0, 2.0]]), [[-0.75, -20.0, 12.0, 2.0]])
    now = base_row(0.5, 0.5, 0.5, 0.0, [NAN] * 4, pressing(cols, [0.75, 20.0, 12.0, 2.0]))
    assert now.shape == (BASE_WIDTH + 4,) and now.dtype == np.float32
    np.testing.assert_allclose(now[BASE_WIDTH:], [-0.75, -20.0, 12.0, 2.0])
    before = base_row(0.5, 0.5, 0.5, 0.0, [NAN] * 4, pressing(cols, [2.0, 10.0, 15.0, 0.0]))
    x = row_features([before], now)
    w = BASE_WIDTH + 4
    assert x.shape == (3 * w,)
    # the change: the gap fell by 1.25 s (+1.25), the foe 10 m further (-10), 3 m/s slower, 2 more foes
    np.testing.assert_allclose(x[w + BASE_WIDTH:2 * w], [1.25, -10.0, -3.0, 2.0])
    # the maximum: the smaller gap (now), the nearer foe (before), the faster foe (before), more foes (now)
    np.testing.assert_allclose(x[2 * w + BASE_WIDTH:], [-0.75, -10.0, 15.0, 2.0])
    with pytest.raises(UserError, match="sensor column conflict_count reads nan"):
        pressing(cols, [[0.75, 20.0, 12.0, 1.0], [0.75, 20.0, 12.0, NAN]])
    with pytest.raises(UserError, match="a sensor reading of the warning head is inf"):
        base_row(0.5, 0.5, 0.5, 0.0, [NAN] * 4, [0.75, INF])
    with pytest.raises(ValueError, match="readings for 4 columns"):  # one value per column
        pressing(cols, [0.75])


def test_a_head_reading_sensors_round_trips_and_a_block_that_disagrees_with_its_file_is_refused(tmp_path):
    width = head_width(9)
    head = _head(width=width, block={"truth": "rule", "sensors": ["conflict"], "sensor_columns": list(CONFLICT_COLUMNS)})
    assert head.sensors == ("conflict",) and head.columns == CONFLICT_COLUMNS
    block = save_warning(tmp_path, head)
    assert (block["width"], block["sensors"], block["sensor_columns"]) == (63, ["conflict"], list(CONFLICT_COLUMNS))
    back = load_warning(tmp_path, json.loads(json.dumps(block)))
    x = np.random.default_rng(3).normal(size=(7, width))
    np.testing.assert_array_equal(back.score(x), head.score(x))
    assert back.columns == CONFLICT_COLUMNS
    with pytest.raises(UserError, match="the warning head is not 36 features wide"):  # the block says no sensors
        load_warning(tmp_path, {**block, "sensors": [], "sensor_columns": []})
    with pytest.raises(UserError, match="must both name the sensors or neither"):
        load_warning(tmp_path, {**block, "sensor_columns": []})
    with pytest.raises(UserError, match="warning.sensors must be a list of names"):
        load_warning(tmp_path, {**block, "sensors": "conflict"})


def test_base_row_clips_the_readings_and_the_probabilities():
    # TTC -1 counts as 0 -> 1; DRAC 100 -> 20 / 5; PET 50 s -> 30 s -> 1/31; a negative DRAC -> 0
    np.testing.assert_allclose(base_row(0.5, 0.5, 0.5, 0.0, [-1.0, 100.0, 50.0, 0.0]),
                               [0, 0, 0, 0, 1, 1.0, 1, 4.0, 1, 1 / 31, 1, 1.0], rtol=1e-6)
    np.testing.assert_allclose(base_row(0.5, 0.5, 0.5, 0.0, [-INF, -3.0, NAN, NAN])[4:8], [0, 0, 1, 0])
    # p of 0 or 1: logit of 1e-6 / 1 - 1e-6, not inf
    edge = math.log(1e-6 / (1 - 1e-6))
    np.testing.assert_allclose(base_row(0.0, 0.0, 1.0, 0.0, [NAN] * 4)[:3], [edge, edge, -edge], rtol=1e-6)
    with pytest.raises(ValueError):  # one reading per measure, in MEASURES order
        base_row(0.5, 0.5, 0.5, 0.0, [1.0, 2.0, 3.0])


# -- the change and the running maximum -------------------------------------------------------------
def test_row_features_without_history_has_no_change_and_the_base_as_maximum():
    base = base_row(0.75, 0.25, 0.75, 0.2, [3.0, 2.5, 0.0, 9.0])
    x = row_features([], base)
    assert x.shape == (WIDTH,) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:BASE_WIDTH], base)
    np.testing.assert_array_equal(x[BASE_WIDTH:2 * BASE_WIDTH], np.zeros(BASE_WIDTH))
    np.testing.assert_array_equal(x[2 * BASE_WIDTH:], base)


def test_row_features_change_is_against_the_last_and_the_maximum_looks_back_history_minus_one():
    history = [np.full(BASE_WIDTH, v, dtype=np.float32) for v in (9.0, 8.0, 1.0, 3.0, 2.0)]
    base = (0.5 * np.arange(BASE_WIDTH)).astype(np.float32)  # 0, 0.5, .., 5.5
    x = row_features(history, base)
    np.testing.assert_array_equal(x[:BASE_WIDTH], base)
    np.testing.assert_allclose(x[BASE_WIDTH:2 * BASE_WIDTH], base - 2.0)  # the last row was 2
    # the 9 and 8 are more than HISTORY - 1 = 3 rows back: the maximum is of 1, 3, 2 and the current row
    np.testing.assert_allclose(x[2 * BASE_WIDTH:], [3, 3, 3, 3, 3, 3, 3, 3.5, 4, 4.5, 5, 5.5])
    # one row of history: change against it, maximum of the two
    one = row_features([np.full(BASE_WIDTH, 1.25, dtype=np.float32)], base)
    np.testing.assert_allclose(one[BASE_WIDTH:2 * BASE_WIDTH], base - 1.25)
    np.testing.assert_allclose(one[2 * BASE_WIDTH:], np.maximum(base, 1.25))


def test_features_in_time_is_each_vehicles_rows_in_time_order_any_input_order():
    rng = np.random.default_rng(3)
    n_each = 7  # more than HISTORY: the maximum's window slides
    base = {v: rng.normal(size=(n_each, BASE_WIDTH)).astype(np.float32) for v in ("veh.10", "veh.9")}
    times = {v: 0.5 * np.arange(n_each) + (0.25 if v == "veh.9" else 0.0) for v in base}
    expected = {}
    for v in base:
        rows = []
        for k in range(n_each):
            rows.append(row_features(list(base[v][:k]), base[v][k]))
        expected[v] = np.stack(rows)
    # interleave the two vehicles and shuffle the rows
    vids = [v for v in base for _ in range(n_each)]
    ks = [k for _ in base for k in range(n_each)]
    perm = rng.permutation(len(vids))
    vids_p = [vids[i] for i in perm]
    ks_p = [ks[i] for i in perm]
    t = np.array([times[v][k] for v, k in zip(vids_p, ks_p, strict=True)])
    b = np.stack([base[v][k] for v, k in zip(vids_p, ks_p, strict=True)])
    x = features_in_time(vids_p, t, b)
    assert x.shape == (2 * n_each, WIDTH) and x.dtype == np.float32
    for i, (v, k) in enumerate(zip(vids_p, ks_p, strict=True)):
        np.testing.assert_array_equal(x[i], expected[v][k], err_msg=f"{v} row {k}")
    # the first row in time of each vehicle: no change, its own maximum
    first = [i for i, k in enumerate(ks_p) if k == 0]
    for i in first:
        np.testing.assert_array_equal(x[i, BASE_WIDTH:2 * BASE_WIDTH], 0.0)
    # and the 5th row's maximum is of rows 2..5 only (0-based 1..4)
    i5 = next(i for i, (v, k) in enumerate(zip(vids_p, ks_p, strict=True)) if v == "veh.9" and k == 4)
    np.testing.assert_array_equal(x[i5, 2 * BASE_WIDTH:], base["veh.9"][1:5].max(axis=0))


# -- the event's labels ------------------------------------------------------------------------------
def test_event_targets_by_hand():
    y, w = event_targets(np.array([NAN, 0.5, 1.0, 2.0, 3.0, 4.0]), lead_s=1.0, horizon_s=3.0)
    np.testing.assert_array_equal(y, [0, 0, 1, 1, 1, 0])  # 1 and 3 s are both in [lead, horizon]
    np.testing.assert_array_equal(w, [1, 0, 3, 3, 3, 1])  # too late to act on: left out
    assert y.dtype == np.float32 and w.dtype == np.float32
    y, w = event_targets(np.array([INF, 0.0, 0.99, 1.5, 3.01]), lead_s=1.0, horizon_s=3.0, early_weight=2.0)
    np.testing.assert_array_equal(y, [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(w, [1, 0, 0, 2, 1])


# -- the net by hand ---------------------------------------------------------------------------------
def test_score_of_a_tiny_net_by_hand():
    mean, std = np.zeros(WIDTH), np.ones(WIDTH)
    mean[0], std[0] = 1.0, 2.0
    w1 = np.zeros((2, WIDTH))
    w1[0, 0], w1[0, 4], w1[1, 0] = 1.0, 2.0, -1.0
    head = WarningHead(mean, std, w1, b1=np.array([0.0, 0.5]), w2=np.array([1.0, -2.0]), b2=0.25, threshold=0.5,
                       block={})
    x = np.zeros((3, WIDTH))
    x[0, 0], x[0, 4] = 3.0, 1.0  # z0 = 1, z4 = 1: h = (1 + 2, max(-1 + .5, 0)) = (3, 0) -> 3 + .25
    x[1, 0] = -1.0  # z0 = -1: h = (0, 1.5) -> -3 + .25
    # row 2 all zero: z0 = -0.5: h = (0, 1) -> -2 + .25
    np.testing.assert_allclose(head.score(x), [_sigmoid(3.25), _sigmoid(-2.75), _sigmoid(-1.75)], rtol=1e-12)
    # a huge logit is clipped, no overflow
    big = np.zeros((2, WIDTH))
    big[0, 0], big[1, 0] = 1e6, -1e6
    with np.errstate(all="raise"):
        s = head.score(big)
    assert s[0] == pytest.approx(1.0) and 0 < s[1] < 1e-25


# -- training ----------------------------------------------------------------------------------------
def _toy(n: int = 400, seed: int = 0):
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.2).astype(np.float32)
    x = rng.normal(scale=0.2, size=(n, 4)).astype(np.float32)
    x[:, 0] += 2.0 * y  # feature 0 separates the classes (by 0.9 on this draw)
    return x, y, np.ones(n, np.float32)


def _as_head(weights: dict) -> WarningHead:
    return WarningHead(weights["mean"], weights["std"], weights["w1"], weights["b1"], weights["w2"],
                       float(weights["b2"][0]), threshold=0.5, block={})


def test_train_head_separates_a_separable_set_and_is_deterministic_for_a_seed():
    x, y, w = _toy()
    a = train_head(x, y, w, hidden=8, epochs=50, seed=0, lr=1e-2)
    b = train_head(x, y, w, hidden=8, epochs=50, seed=0, lr=1e-2)
    c = train_head(x, y, w, hidden=8, epochs=50, seed=1, lr=1e-2)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["w1"], c["w1"])
    assert a["w1"].shape == (8, 4) and a["b1"].shape == (8,) and a["w2"].shape == (8,) and a["b2"].shape == (1,)
    np.testing.assert_allclose(a["mean"], x.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(a["std"], x.std(axis=0) + 1e-4, rtol=1e-6)
    s = _as_head(a).score(x)
    assert s[y > 0].min() > 0.8 and s[y == 0].max() < 0.4  # every positive above every negative, by far
    assert s[y > 0].mean() > 0.95 and s[y == 0].mean() < 0.05


def test_rows_of_weight_zero_do_not_move_the_fit():
    x, y, w = _toy(seed=1)
    w[:50] = 0.0
    flipped = y.copy()
    flipped[:50] = 1.0 - flipped[:50]
    a = train_head(x, y, w, hidden=4, epochs=3, seed=0)
    b = train_head(x, flipped, w, hidden=4, epochs=3, seed=0)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_train_head_refuses_nan_features_and_one_sided_sets():
    x, y, w = _toy(n=40)
    bad = x.copy()
    bad[3, 2] = np.nan
    with pytest.raises(UserError, match="NaN/inf"):
        train_head(bad, y, w, epochs=1)
    bad[3, 2] = np.inf
    with pytest.raises(UserError, match="NaN/inf"):
        train_head(bad, y, w, epochs=1)
    for labels, weights in ((np.zeros_like(y), w), (np.ones_like(y), w), (y, np.where(y > 0, 0.0, 1.0))):
        with pytest.raises(UserError, match="needs rows on both sides: no collision of the truth in time"):
            train_head(x, labels.astype(np.float32), weights.astype(np.float32), epochs=1)
    with pytest.raises(ValueError, match="one length"):
        train_head(x, y[:-1], w, epochs=1)
    with pytest.raises(ValueError, match="non-empty"):
        train_head(x[:0], y[:0], w[:0], epochs=1)


# -- the file ---------------------------------------------------------------------------------------
def test_save_and_load_round_trip_gives_identical_scores(tmp_path):
    head = _head()
    block = save_warning(tmp_path, head)
    data = (tmp_path / FILE).read_bytes()
    assert block == {"truth": "rule", "calibration": {"scale": 2.0, "bias": -1.0}, "file": FILE, "threshold": 0.25,
                     "width": WIDTH, "sensors": [], "sensor_columns": [], "hidden": 3, "sha256": hashlib.sha256(data).hexdigest()}
    back = load_warning(tmp_path, json.loads(json.dumps(block)))  # as model.json gives it back
    x = np.random.default_rng(1).normal(size=(20, WIDTH))
    np.testing.assert_array_equal(back.score(x), head.score(x))
    for k in ("mean", "std", "w1", "b1", "w2"):
        np.testing.assert_array_equal(getattr(back, k), getattr(head, k), err_msg=k)
    assert (back.b2, back.threshold) == (head.b2, 0.25) and back.block == block
    # without a sha256 in the block (hand-written): loaded too
    assert load_warning(tmp_path, {k: v for k, v in block.items() if k != "sha256"}).threshold == 0.25


def test_a_corrupt_or_missing_file_or_sha256_mismatch_is_one_user_error(tmp_path):
    block = save_warning(tmp_path, _head())
    (tmp_path / "other").mkdir()
    other = save_warning(tmp_path / "other", _head(seed=5))
    (tmp_path / FILE).write_bytes((tmp_path / "other" / FILE).read_bytes())  # another fit's file
    with pytest.raises(UserError, match=f"{FILE} does not match model.json's sha256"):
        load_warning(tmp_path, block)
    assert load_warning(tmp_path, other).b2 == _head(seed=5).b2
    (tmp_path / FILE).write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00not json")
    unsigned = {k: v for k, v in block.items() if k != "sha256"}
    with pytest.raises(UserError, match="is corrupt or not a warning head") as exc:
        load_warning(tmp_path, unsigned)
    assert "\n" not in str(exc.value)
    (tmp_path / FILE).unlink()
    with pytest.raises(UserError, match=f"names a warning head but {FILE} cannot be read"):
        load_warning(tmp_path, block)


def test_a_file_missing_a_tensor_is_corrupt(tmp_path):
    import torch
    from safetensors.torch import save as st_save

    head = _head()
    tensors = {k: torch.from_numpy(np.asarray(getattr(head, k), dtype=np.float64)) for k in ("mean", "std", "w1", "b1")}
    (tmp_path / FILE).write_bytes(st_save(tensors))  # no w2, no b2
    with pytest.raises(UserError, match="is corrupt or not a warning head"):
        load_warning(tmp_path, {"file": FILE, "threshold": 0.5})


@pytest.mark.parametrize("b2", ["scalar", "empty", "bfloat16"])
def test_a_file_with_a_b2_of_another_shape_or_dtype_is_corrupt(tmp_path, b2):
    import torch
    from safetensors.torch import save as st_save

    head = _head()
    tensors = {k: torch.from_numpy(np.asarray(getattr(head, k), dtype=np.float64)) for k in ("mean", "std", "w1", "b1", "w2")}
    tensors["b2"] = {"scalar": torch.tensor(0.5, dtype=torch.float64), "empty": torch.zeros(0, dtype=torch.float64),
                     "bfloat16": torch.zeros(1, dtype=torch.bfloat16)}[b2]
    (tmp_path / FILE).write_bytes(st_save(tensors))
    if b2 == "bfloat16":  # another float type is still a number: read as float64
        assert load_warning(tmp_path, {"file": FILE, "threshold": 0.5}).b2 == 0.0
        return
    with pytest.raises(UserError, match="is corrupt or not a warning head"):
        load_warning(tmp_path, {"file": FILE, "threshold": 0.5})


def test_a_head_of_another_width_is_refused(tmp_path):
    block = save_warning(tmp_path, _head(width=WIDTH - 1))
    with pytest.raises(UserError, match=f"the warning head is not {WIDTH} features wide"):
        load_warning(tmp_path, block)


@pytest.mark.parametrize("field,value", [("w1", np.nan), ("b1", np.inf), ("mean", np.nan), ("b2", np.nan),
                                         ("std", 0.0), ("std", -1.0)])
def test_nan_weights_or_a_std_of_zero_are_refused(tmp_path, field, value):
    head = _head()
    if field == "b2":
        head.b2 = value
    else:
        getattr(head, field).flat[1] = value
    block = save_warning(tmp_path, head)
    with pytest.raises(UserError, match="the warning head holds NaN/inf or a std <= 0"):
        load_warning(tmp_path, block)


@pytest.mark.parametrize("threshold", [1.5, -0.1, math.nan, True, "0.5", None])
def test_a_bad_threshold_is_refused_before_the_file_is_read(tmp_path, threshold):
    block = {**save_warning(tmp_path, _head()), "threshold": threshold}
    with pytest.raises(UserError, match=r"warning.threshold must be a number in \[0, 1\]"):
        load_warning(tmp_path / "nowhere", block)


@pytest.mark.parametrize("block", [None, [1], "warning.safetensors", {"file": "other.safetensors", "threshold": 0.5},
                                   {"threshold": 0.5}])
def test_a_block_that_names_no_head_file_is_refused(tmp_path, block):
    with pytest.raises(UserError, match=f"warning must be an object naming file '{FILE}'"):
        load_warning(tmp_path, block)


def test_check_calibration_refuses_a_head_of_another_calibration(tmp_path):
    head = _head()  # fitted under scale 2, bias -1
    check_calibration(head, Calibration(scale=2.0, bias=-1.0), tmp_path)
    for cal in (Calibration(), Calibration(scale=2.0, bias=-1.001), Calibration(scale=2.5, bias=-1.0)):
        with pytest.raises(UserError, match="fitted on the risk of another calibration.*warning-fit"):
            check_calibration(head, cal, tmp_path)
    check_calibration(_head(block={}), Calibration(scale=3.0, bias=1.0), tmp_path)  # no calibration named: no check
    only_bias = _head(block={"calibration": {"bias": 0.5}})  # the scale defaults to 1
    check_calibration(only_bias, Calibration(scale=1.0, bias=0.5), tmp_path)
    with pytest.raises(UserError, match="another calibration"):
        check_calibration(only_bias, Calibration(scale=2.0, bias=0.5), tmp_path)


# -- the checkpoint ---------------------------------------------------------------------------------
def test_checkpoint_carries_the_head(tiny_model_dir, tmp_path):
    model, meta = checkpoint.load(tiny_model_dir)
    assert model.warning is None
    model.calibration = Calibration(scale=2.0, bias=-1.0)
    head = _head()  # fitted under that calibration
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    fitted = checkpoint.save(tmp_path / "fitted", model, keep, warning=head)
    doc = json.loads((fitted / checkpoint.META).read_text())
    assert doc["warning"]["sha256"] == hashlib.sha256((fitted / FILE).read_bytes()).hexdigest()
    assert (doc["warning"]["threshold"], doc["warning"]["width"], doc["warning"]["hidden"]) == (0.25, WIDTH, 3)
    m2, meta2 = checkpoint.load(fitted)
    x = np.random.default_rng(2).normal(size=(10, WIDTH))
    np.testing.assert_array_equal(m2.warning.score(x), head.score(x))
    assert m2.warning.threshold == 0.25 and meta2["note"] == "untrained, for tests"
    assert (m2.calibration.scale, m2.calibration.bias) == (2.0, -1.0)

    # saved again with the default warning="model": the model's own head goes along, bytes unchanged
    keep2 = {k: v for k, v in meta2.items() if k not in checkpoint.RESERVED}
    copy = checkpoint.save(tmp_path / "copy", m2, keep2)
    assert (copy / FILE).read_bytes() == (fitted / FILE).read_bytes()
    np.testing.assert_array_equal(checkpoint.load(copy)[0].warning.score(x), head.score(x))

    # warning=None: none written, none named, none loaded
    bare = checkpoint.save(tmp_path / "bare", m2, keep2, warning=None)
    assert not (bare / FILE).exists() and "warning" not in json.loads((bare / checkpoint.META).read_text())
    assert checkpoint.load(bare)[0].warning is None
    with pytest.raises(ValueError, match="warning must be a WarningHead, None or 'model'"):
        checkpoint.save(tmp_path / "x", m2, keep2, warning="yes")
    with pytest.raises(ValueError, match="reserved key"):
        checkpoint.save(tmp_path / "x", m2, {"warning": {}})


def test_checkpoint_refuses_a_head_of_another_calibration_and_a_missing_head_file(tiny_model_dir, tmp_path):
    model, meta = checkpoint.load(tiny_model_dir)
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    model.calibration = Calibration(scale=2.0, bias=-0.5)  # recalibrated since the head's fit (2, -1)
    out = checkpoint.save(tmp_path / "recalibrated", model, keep, warning=_head())
    with pytest.raises(UserError, match="the warning head was fitted on the risk of another calibration") as exc:
        checkpoint.load(out)
    assert str(out) in str(exc.value) and "\n" not in str(exc.value)
    # an identity-calibrated model and a head fitted under the identity: fine
    model.calibration = Calibration()
    ok = checkpoint.save(tmp_path / "identity", model, keep,
                         warning=_head(block={"calibration": {"scale": 1.0, "bias": 0.0}}))
    assert checkpoint.load(ok)[0].warning is not None
    (ok / FILE).unlink()
    with pytest.raises(UserError, match=f"model.json names a warning head but {FILE} cannot be read"):
        checkpoint.load(ok)
