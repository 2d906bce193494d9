"""The four scenarios in real SUMO: outcomes, delay boundaries, SUMO cross-check, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.sim.episode import run_episode
from risk_plugin.sim.scenarios import (
    _RANGES,
    SCENARIOS,
    distance_after,
    sample_params,
    time_to_cover,
)

DELAYS = np.round(np.arange(0.0, 4.01, 0.25), 2)


def test_kinematics_by_hand():
    assert distance_after(2.0, accel=2.0, vmax=10.0) == pytest.approx(4.0)  # ½·2·2²
    assert distance_after(6.0, accel=2.0, vmax=10.0) == pytest.approx(25.0 + 10.0)  # ramp 5 s = 25 m, then 1 s
    assert time_to_cover(35.0, accel=2.0, vmax=10.0) == pytest.approx(6.0)
    assert time_to_cover(4.0, accel=2.0, vmax=10.0) == pytest.approx(2.0)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_sampled_parameters_stay_in_documented_ranges(scenario):
    for seed in range(20):
        p = sample_params(scenario, delay_s=1.0, seed=seed)
        for name in ("foe_max_speed_mps", "foe_accel_mps2", "ego_target_speed_mps", "ego_accel_mps2",
                     "ego_length_m", "foe_length_m", "foe_start_m"):
            lo, hi = _RANGES[name]
            assert lo <= getattr(p, name) <= hi
        assert 15.0 <= p.ego_start_m <= 140.0


@pytest.mark.parametrize("scenario", ["from_right", "from_left"])
def test_crossing_delay_sweep_has_both_outcomes_and_one_collision_interval(scenario):
    for seed in range(4):
        results = [run_episode(sample_params(scenario, delay_s=float(d), seed=seed), seed=seed) for d in DELAYS]
        hits = np.array([r.collided for r in results])
        assert hits.any() and not hits.all(), f"seed {seed}: {hits}"
        idx = np.flatnonzero(hits)
        assert np.all(np.diff(idx) == 1), f"collisions not one contiguous delay interval: {hits}"
        cd = results[0].params.conflict_delay_s
        assert DELAYS[idx[0]] - 0.25 <= cd <= DELAYS[idx[-1]] + 0.25
        far = np.abs(DELAYS - cd) > 1.25
        assert not hits[far].any()
        for r in results:
            # SUMO agrees with the boxes, one step apart at most.  Grazes that overlap for only one
            # or two steps (a few cm) can slip between SUMO's checks, so only those may be unseen.
            overlap_steps = int(np.sum(r.min_distance_per_step_m == 0.0))
            if r.sumo_collision_time_s is not None:
                assert r.collided and abs(r.sumo_collision_time_s - r.event_time_s) <= 0.1 + 1e-9
            elif r.collided:
                assert overlap_steps <= 2
            if not r.collided:
                assert r.min_distance_m > 0.0 and overlap_steps == 0


def test_headon_miss_never_and_headon_collision_always_collide():
    for seed in range(4):
        for delay in (0.0, 1.5, 4.0):
            miss = run_episode(sample_params("headon_miss", delay_s=delay, seed=seed), seed=seed)
            hit = run_episode(sample_params("headon_collision", delay_s=delay, seed=seed), seed=seed)
            assert not miss.collided and miss.min_distance_m > 1.0  # opposite lanes: 3.5 m - 1.8 m apart
            assert miss.min_distance_m == pytest.approx(3.5 - 1.8, abs=0.01)
            assert hit.collided


def test_labels_and_proprioception_are_consistent():
    r = run_episode(sample_params("from_right", delay_s=2.0, seed=7), seed=7)
    p = r.params
    # time_to_event_s counts down to zero at the event
    np.testing.assert_allclose(r.time_to_event_s, r.event_time_s - r.time_s)
    assert r.time_s[-1] <= r.event_time_s + p.margin_s + 1e-9
    speed = r.state_true[:, 3]
    before = r.time_s <= p.delay_s
    assert np.all(speed[before] == 0.0)
    assert np.all(r.action[before] == 0.0)
    # one second after the start the ego has accelerated at its full acceleration
    i = int(np.argmin(np.abs(r.time_s - (p.delay_s + 1.0))))
    assert speed[i] == pytest.approx(p.ego_accel_mps2 * 1.0, abs=p.ego_accel_mps2 * 0.05 + 1e-6)
    assert r.action[i, 0] == p.ego_target_speed_mps and r.action[i, 1] == 1.0
    assert np.all(r.state_true[:, 2] == 0.0)  # heading east all the way


def test_same_seed_same_episode_different_seed_different_episode():
    a = run_episode(sample_params("from_left", delay_s=1.0, seed=11), seed=11)
    b = run_episode(sample_params("from_left", delay_s=1.0, seed=11), seed=11)
    c = run_episode(sample_params("from_left", delay_s=1.0, seed=12), seed=12)
    assert a.summary() == b.summary()
    for f in ("time_s", "state_true", "action", "time_to_event_s"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.summary()["parameters"] != c.summary()["parameters"]
    assert not np.array_equal(a.state_true[:50], c.state_true[:50])


def test_libsumo_and_traci_agree():
    p = sample_params("from_right", delay_s=1.0, seed=5)
    a, b = run_episode(p, seed=5, backend="libsumo"), run_episode(p, seed=5, backend="traci")
    assert a.summary() == b.summary()
    np.testing.assert_allclose(a.state_true, b.state_true)


def test_bad_parameters_are_user_errors():
    with pytest.raises(UserError, match="unknown scenario"):
        sample_params("sideways", delay_s=1.0, seed=0)
    with pytest.raises(UserError, match="delay"):
        sample_params("from_left", delay_s=-0.5, seed=0)
    p = sample_params("from_left", delay_s=1.0, seed=0)
    with pytest.raises(UserError, match="ego_accel_mps2"):
        dataclasses.replace(p, ego_accel_mps2=float("nan"))
