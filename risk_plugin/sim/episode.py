"""One episode of a built-in scenario: the scenario driver steps SUMO, the frame loop labels it.

``run_episode`` drives SUMO with the :class:`~risk_plugin.sim.scenarios.ScenarioDriver` and calls
the one :class:`~risk_plugin.sim.frames.FrameLoop` after every step: it tracks the ego's box
distance to the nearest other vehicle (the label) and, given a ``record`` config, the ego's
Kalman estimate, camera images and action per 20 Hz frame (what ``generate`` writes).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from render.poses import VehicleState
from risk_plugin.sim.frames import ACTION_COLUMNS, ActionFn, FrameLoop, RecordConfig, VehicleFrame
from risk_plugin.sim.geometry import label_episode
from risk_plugin.sim.scenarios import EGO_ID, ScenarioDriver, ScenarioParams, default_net_file
from risk_plugin.sim.session import SessionConfig, SumoSession

TRUE_STATE_COLUMNS = ("x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
__all__ = ["ACTION_COLUMNS", "TRUE_STATE_COLUMNS", "EpisodeResult", "run_episode", "scenario_action"]


def scenario_action(driver: ScenarioDriver) -> ActionFn:
    """The ego's action in a scenario: what the driver commanded for the step just taken."""
    def action(sim: Any, vehicle_id: str, state: VehicleState, t_s: float) -> tuple[float, float]:
        return driver.action(t_s - 0.05, state.speed_mps)

    return action


@dataclass
class EpisodeResult:
    """Per-step records of one episode, cut at the event plus the margin."""

    params: ScenarioParams
    seed: int
    step_length_s: float
    time_s: np.ndarray
    state_true: np.ndarray  # [T, len(TRUE_STATE_COLUMNS)]
    action: np.ndarray  # [T, len(ACTION_COLUMNS)]
    min_distance_per_step_m: np.ndarray
    collided: bool
    event_time_s: float
    min_distance_m: float
    time_to_event_s: np.ndarray
    sumo_collision_time_s: float | None
    loop_wall_s: float = 0.0  # wall time of the stepping loop alone (no SUMO start-up)
    frames: list[VehicleFrame] = field(repr=False, default_factory=list)  # the ego's, with a record config
    trajectories: list[tuple[float, VehicleState]] = field(repr=False, default_factory=list)

    @property
    def n_steps(self) -> int:
        return int(self.time_s.shape[0])

    def summary(self) -> dict[str, Any]:
        return {
            "scenario": self.params.scenario,
            "seed": self.seed,
            "parameters": asdict(self.params),
            "collided": self.collided,
            "event_time_s": round(self.event_time_s, 4),
            "min_distance_m": round(self.min_distance_m, 4),
            "n_steps": self.n_steps,
            "step_length_s": self.step_length_s,
            "sumo_collision_time_s": self.sumo_collision_time_s,
        }


def run_episode(
    params: ScenarioParams,
    *,
    seed: int,
    backend: str = "libsumo",
    net_file: str | Path | None = None,
    record: RecordConfig | None = None,
    bridge: Any = None,
    keep_trajectories: bool = False,
) -> EpisodeResult:
    """Run one scenario episode in its own SUMO session and label it from box geometry.

    With ``record``, the ego's frames (Kalman estimate, camera images when a ``bridge`` is given,
    action) are kept in ``frames``; the sensors are seeded with ``seed``.
    """
    config = SessionConfig(net_file=str(net_file or default_net_file()), step_length_s=0.05,
                           seed=seed, backend=backend)
    driver = ScenarioDriver(params)
    action_fn = scenario_action(driver)
    times: list[float] = []
    true_rows: list[tuple[float, ...]] = []
    actions: list[tuple[float, float]] = []
    dists: list[float] = []
    overlaps: list[bool] = []
    frames: list[VehicleFrame] = []
    trajectories: list[tuple[float, VehicleState]] = []
    with SumoSession(config) as session:
        sim = session.sim
        dt = session.step_length_s
        driver.setup(sim)
        loop = FrameLoop(sim, record=record, step_length_s=dt, action_fn=action_fn, bridge=bridge)
        loop.spawn(EGO_ID, sensor_seed=seed)
        contact = loop.contact(EGO_ID)
        n_max = int(round(params.max_duration_s / dt))
        loop_start = time.perf_counter()
        for _ in range(n_max):
            driver.before_step(sim, session.time_s + dt)
            session.step()
            tick = loop.tick()
            assert tick is not None  # the ego stays tracked
            t = tick.time_s
            ego = next((s for s in tick.states if s.vehicle_id == EGO_ID), None)
            if ego is None:  # the ego left the network: nothing more to record
                break
            d, hit = contact.distance_m, contact.distance_m == 0.0
            frame = tick.vehicles.get(EGO_ID)
            times.append(t)
            true_rows.append((ego.centre_xy[0], ego.centre_xy[1], ego.yaw_rad, ego.speed_mps, ego.accel_mps2))
            actions.append(frame.action if frame is not None and frame.action is not None
                           else action_fn(sim, EGO_ID, ego, t))
            dists.append(d)
            overlaps.append(hit)
            if frame is not None:
                frames.append(frame)
            if keep_trajectories:
                trajectories.extend((t, s) for s in tick.states)
            event = contact.overlap_t if contact.overlap_t is not None else contact.closest_t
            # Stop once the event is ``margin_s`` behind us and, for a miss, the cars are parting.
            if t >= event + params.margin_s and (contact.overlap_t is not None or d > contact.closest_m + 1.0):
                break
            if len(tick.states) < 2 and t > params.delay_s + params.margin_s:
                break  # the foe has left: the closest approach is behind us
        loop_wall_s = time.perf_counter() - loop_start
    collided, event_time, min_d, tte = label_episode(times, dists, overlaps)
    # Keep frames from t=0 to the event plus the margin, so any horizon can be cut later.
    keep = np.asarray(times) <= event_time + params.margin_s + 1e-9
    n = int(keep.sum())
    return EpisodeResult(
        params=params, seed=seed, step_length_s=dt,
        time_s=np.asarray(times[:n]), state_true=np.asarray(true_rows[:n], dtype=np.float64),
        action=np.asarray(actions[:n], dtype=np.float64), min_distance_per_step_m=np.asarray(dists[:n]),
        collided=collided, event_time_s=event_time, min_distance_m=min_d, time_to_event_s=tte[:n],
        sumo_collision_time_s=contact.sumo_hit_t, loop_wall_s=loop_wall_s, frames=frames[:n],
        trajectories=[(t, s) for t, s in trajectories if t <= event_time + params.margin_s + 1e-9],
    )
