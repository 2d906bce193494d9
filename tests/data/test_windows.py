"""WindowDataset: windows counted by hand, labels, time to event, camera order, DataLoader workers."""
from __future__ import annotations

import pickle
from collections import Counter

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from risk_plugin.data.dataset import read_manifest
from risk_plugin.data.generate import GenerateConfig, generate
from risk_plugin.data.windows import WindowDataset, parse_inputs
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("win") / "data"
    generate(GenerateConfig(episodes=4, seed=9, record=RecordConfig(image_size=32)), out=out, workers=1,
             progress=False)
    return out


def _frames_in_horizon(data, row, horizon_s=5.0):
    """By hand: frame times are multiples of 0.05 s; keep those with 0 <= event - t <= horizon."""
    with h5py.File(data / row["file"]) as f:
        t = f["time_s"][()]
    tte = row["event_time_s"] - t
    idx = np.flatnonzero((tte >= -1e-6) & (tte <= horizon_s + 1e-6))
    return idx, t


@pytest.mark.parametrize("stride", [1, 3])
def test_window_counts_labels_and_time_to_event(data, stride):
    rows = read_manifest(data)
    ds = WindowDataset(data, stride=stride)
    total = 0
    for row in rows:
        idx, t = _frames_in_horizon(data, row)
        n = len(idx)
        assert n == 101  # every episode's event is more than 5 s in: frames at E-5.00 ... E-0.00
        expected = (n - 5) // stride + 1
        mine = [i for i, e in enumerate(ds.episode_ids) if e == row["episode_id"]]
        assert len(mine) == expected
        assert all(ds.labels[i] == float(row["collided"]) for i in mine)
        # first window ends at its 5th frame: 5.0 - 4 × 0.05 = 4.8 s before the event
        assert ds.time_to_event_s[mine[0]] == pytest.approx(4.8, abs=1e-4)
        last = ds[mine[-1]]
        assert last["time_to_event_s"].item() == pytest.approx(5.0 - (4 + (expected - 1) * stride) * 0.05, abs=1e-4)
        if stride == 1:
            assert last["time_to_event_s"].item() == pytest.approx(0.0, abs=1e-4)  # ends on the event frame
        total += expected
    assert len(ds) == total and len(ds.episode_ids) == total and ds.labels.shape == (total,)
    assert ds.labels.dtype == np.float32


def test_item_shapes_dtypes_and_camera_order(data):
    rows = read_manifest(data)
    ds = WindowDataset(data, cameras=("right", "left"), inputs="images+state+action")
    item = ds[7]
    row = next(r for r in rows if r["episode_id"] == item["episode_id"])
    idx, _ = _frames_in_horizon(data, row)
    start = idx[0] + 7
    assert item["images"].dtype == torch.uint8 and tuple(item["images"].shape) == (2, 5, 3, 32, 32)
    assert item["state"].dtype == torch.float32 and tuple(item["state"].shape) == (5, ds.state_dim)
    assert item["action"].dtype == torch.float32 and tuple(item["action"].shape) == (5, ds.action_dim)
    assert item["label"].dtype == torch.float32 and item["label"].shape == ()
    assert item["time_to_event_s"].dtype == torch.float32
    with h5py.File(data / row["file"]) as f:
        right = f["images/right"][start:start + 5]
        left = f["images/left"][start:start + 5]
        state = f["state"][start:start + 5]
        action = f["action"][start:start + 5]
    assert not np.array_equal(right, left)
    np.testing.assert_array_equal(item["images"][0].numpy(), right.transpose(0, 3, 1, 2))  # channels first
    np.testing.assert_array_equal(item["images"][1].numpy(), left.transpose(0, 3, 1, 2))
    np.testing.assert_array_equal(item["state"].numpy(), state)
    np.testing.assert_array_equal(item["action"].numpy(), action)
    # the recorded state whatever the camera selection: 5 sensor columns + 3 recorded mounts × 5
    assert ds.state_dim == 5 + 3 * 5 and ds.action_dim == 2 and ds.image_size == 32


def test_inputs_selection_subset_and_fingerprint(data):
    rows = read_manifest(data)
    only_images = WindowDataset(data, inputs="images", cameras=("dash",))
    assert set(only_images[0]) == {"images", "label", "time_to_event_s", "weight", "episode_id"}
    assert set(WindowDataset(data, inputs="images+state")[0]) == {"images", "state", "label", "time_to_event_s",
                                                                  "weight", "episode_id"}
    assert float(only_images[0]["weight"]) == 1.0  # scenario episodes carry no sample_weight: they weigh 1
    assert parse_inputs("state+images") == ("images", "state")
    with pytest.raises(UserError):
        parse_inputs("images+lidar")
    subset = WindowDataset(data, episode_ids=[rows[2]["episode_id"]])
    assert set(subset.episode_ids) == {rows[2]["episode_id"]} and len(subset) == 97
    with pytest.raises(UserError, match="not in"):
        WindowDataset(data, episode_ids=["nope-000000"])
    a, b = WindowDataset(data), WindowDataset(data)
    assert a.fingerprint == b.fingerprint
    assert WindowDataset(data, stride=2).fingerprint != a.fingerprint
    assert subset.fingerprint != a.fingerprint
    with pytest.raises(UserError):
        WindowDataset(data, seq_len=0)


def test_missing_camera_is_a_user_error(tmp_path):
    out = tmp_path / "dash_only"
    generate(GenerateConfig(episodes=1, seed=1, scenarios=("headon_collision",),
                            record=RecordConfig(cameras=("dash",), image_size=32)), out=out, workers=1, progress=False)
    assert len(WindowDataset(out, cameras=("dash",))) == 97
    with pytest.raises(UserError, match="left.*has dash"):
        WindowDataset(out, cameras=("left", "dash"))


def test_dataloader_with_two_workers_and_pickling(data):
    ds = WindowDataset(data, stride=4)
    ds[0]  # opens a handle in this process: it must not travel to the workers
    clone = pickle.loads(pickle.dumps(ds))
    assert len(clone) == len(ds) and clone[3]["episode_id"] == ds[3]["episode_id"]
    seen: Counter[str] = Counter()
    n = 0
    for batch in DataLoader(ds, batch_size=8, num_workers=2, shuffle=True,
                            generator=torch.Generator().manual_seed(0)):
        assert batch["images"].shape[1:] == (3, 5, 3, 32, 32)
        n += batch["images"].shape[0]
        seen.update(batch["episode_id"])
    assert n == len(ds) and seen == Counter(ds.episode_ids)


def test_online_rule_uses_whole_episodes_with_horizon_labels(data):
    """By hand: every frame of a no-collision episode, the frames up to the collision of a collision
    episode; label 1 only when the window's last frame is within 5 s before a collision."""
    rows = read_manifest(data)
    ds = WindowDataset(data, stride=2, label_rule="online")
    paper = WindowDataset(data, stride=2)
    assert ds.fingerprint != paper.fingerprint and ds.label_rule == "online"
    assert {bool(r["collided"]) for r in rows} == {True, False}
    for row in rows:
        with h5py.File(data / row["file"]) as f:
            t = f["time_s"][()]
        tte = row["event_time_s"] - t
        n = int(np.sum(tte >= -1e-6)) if row["collided"] else len(t)
        mine = [i for i, e in enumerate(ds.episode_ids) if e == row["episode_id"]]
        assert len(mine) == (n - 5) // 2 + 1
        first, last = ds[mine[0]], ds[mine[-1]]
        assert first["time_to_event_s"].item() == pytest.approx(tte[4], abs=1e-4)  # first window ends at frame 5
        assert last["time_to_event_s"].item() == pytest.approx(tte[4 + 2 * (len(mine) - 1)], abs=1e-4)
        for i in mine:
            t_end = float(ds.time_to_event_s[i])
            expected = float(bool(row["collided"]) and -1e-4 <= t_end <= 5.0 + 1e-4)
            assert ds.labels[i] == expected and ds.episode_collided[i] == float(row["collided"])
            assert t_end >= -1e-4 or not row["collided"]  # nothing after a collision
        if not row["collided"]:
            assert float(ds.time_to_event_s[mine[-1]]) < 0  # the car that has passed is in the data
        else:
            assert float(ds.time_to_event_s[mine[0]]) > 5.0  # so is the approach before the horizon
            assert ds.labels[mine[0]] == 0.0 and ds.labels[mine[-1]] == 1.0
    with pytest.raises(UserError, match="label rule"):
        WindowDataset(data, label_rule="future")


def test_with_inputs_reads_no_images_and_keeps_the_windows(data):
    ds = WindowDataset(data, stride=7)
    light = ds.with_inputs(["state"])
    assert len(light) == len(ds) and light.episode_ids == ds.episode_ids
    item, full = light[3], ds[3]
    assert "images" not in item and "action" not in item and torch.equal(item["state"], full["state"])
    assert item["label"] == full["label"] and ds.inputs == ("images", "state", "action")
    light.close()  # closing the view leaves the original's open files alone
    assert torch.equal(ds[3]["images"], full["images"])
