"""Real SUMO + real pybullet: the ego's cameras see the foe where the scenario puts it."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from render.camera import MOUNT_FIELDS
from risk_plugin.data.episode_io import EpisodeFileError, content_sha256, read_episode, write_episode
from risk_plugin.data.record_scenario import record_scenario_episode
from risk_plugin.errors import UserError
from risk_plugin.sim.frames import RecordConfig
from risk_plugin.sim.scenarios import sample_params
from risk_plugin.sim.sensors import STATE_COLUMNS

SMALL = RecordConfig(image_size=32)


def _foe_pixels(record, lo_s: float, hi_s: float) -> dict[str, int]:
    sel = (record.time_to_event_s >= lo_s) & (record.time_to_event_s < hi_s)
    out = {}
    for cam, img in record.images.items():
        im = img[sel].astype(int)  # the foe is red (220, 30, 30), shaded by the light
        out[cam] = int(((im[..., 0] > 120) & (im[..., 1] < 70) & (im[..., 2] < 70)).sum())
    return out


@pytest.fixture(scope="module")
def from_right():
    return record_scenario_episode(sample_params("from_right", delay_s=1.0, seed=4), seed=4, episode_id="fr",
                                   config=SMALL)


def test_foe_from_the_right_is_seen_on_the_right_not_the_left(from_right):
    seen = _foe_pixels(from_right, 0.3, 2.0)
    assert seen["right"] + seen["dash"] > 20
    assert seen["left"] == 0


def test_foe_from_the_left_is_seen_on_the_left_not_the_right():
    r = record_scenario_episode(sample_params("from_left", delay_s=1.0, seed=4), seed=4, episode_id="fl",
                                config=SMALL)
    seen = _foe_pixels(r, 0.3, 2.0)
    assert seen["left"] + seen["dash"] > 20
    assert seen["right"] == 0


def test_record_layout_and_state_columns(from_right):
    r = from_right
    T = r.n_frames
    assert set(r.images) == {"left", "dash", "right"}
    assert all(img.shape == (T, 32, 32, 3) and img.dtype == np.uint8 for img in r.images.values())
    assert r.state.shape == r.state_true.shape == (T, len(STATE_COLUMNS) + 3 * len(MOUNT_FIELDS))
    assert r.state_columns[:5] == STATE_COLUMNS and r.state_columns[5] == "left_x_m"
    # the camera mounts are constant and equal in estimate and truth
    np.testing.assert_array_equal(r.state[:, 5:], r.state_true[:, 5:])
    assert np.all(r.state[:, 5:] == r.state[0, 5:])
    # the Kalman estimate tracks the true position to well under a metre
    assert np.sqrt(np.mean((r.state[:, :2] - r.state_true[:, :2]) ** 2)) < 0.5
    assert r.time_s[-1] <= r.event_time_s + 1.0 + 1e-6


def test_same_seed_gives_byte_identical_images_and_checksum(from_right, tmp_path):
    again = record_scenario_episode(sample_params("from_right", delay_s=1.0, seed=4), seed=4, episode_id="fr",
                                    config=SMALL)
    for cam in from_right.images:
        assert np.array_equal(from_right.images[cam], again.images[cam])
    a = write_episode(tmp_path / "a.h5", from_right)
    b = write_episode(tmp_path / "b.h5", again)
    assert a["sha256"] == b["sha256"] == content_sha256(read_episode(tmp_path / "a.h5").arrays())


def test_episode_file_round_trip_and_damage(from_right, tmp_path):
    path = tmp_path / "ep.h5"
    write_episode(path, from_right)
    back = read_episode(path)
    assert back.collided == from_right.collided and back.cameras == ("left", "dash", "right")
    np.testing.assert_array_equal(back.images["dash"], from_right.images["dash"])
    assert back.state_columns == from_right.state_columns
    assert not list(tmp_path.glob("*.tmp-*"))  # written under a temporary name, then renamed
    cut = tmp_path / "cut.h5"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(EpisodeFileError, match="cut.h5"):
        read_episode(cut)


def test_bad_record_config():
    with pytest.raises(UserError, match="unknown camera"):
        RecordConfig(cameras=("roof",))
    with pytest.raises(UserError, match="image size"):
        RecordConfig(image_size=4)


def test_simulate_render_preview_cli(cli_cmd, cli_env, tmp_path):
    r = subprocess.run([*cli_cmd, "simulate", "--scenario", "headon_collision", "--delay", "0.5", "--seed", "1",
                        "--render", "--image-size", "32", "--cameras", "dash", "--out", str(tmp_path), "--preview",
                        "--json"], capture_output=True, text=True, env=cli_env, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)  # stdout is exactly one JSON object
    h5, png, mp4 = (tmp_path / f for f in map(lambda p: p.rsplit("/", 1)[-1], out["files"]))
    rec = read_episode(h5)
    assert rec.cameras == ("dash",) and rec.images["dash"].shape[1:] == (32, 32, 3)
    assert rec.collided and out["sha256"] == content_sha256(rec.arrays())
    assert png.stat().st_size > 1000 and mp4.stat().st_size > 1000
