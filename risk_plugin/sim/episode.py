"""One co-simulation episode of a built-in scenario: SUMO steps, geometry labels, ego records.

``run_episode`` is the loop; an optional ``observer`` (the rendering/sensor glue) is called
after each step with the snapshot so it can add camera images and sensor estimates.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from render.poses import VehicleState
from risk_plugin.sim.geometry import Box, box_distance, boxes_overlap, label_episode
from risk_plugin.sim.scenarios import EGO_ID, ScenarioDriver, ScenarioParams, default_net_file
from risk_plugin.sim.session import SessionConfig, SumoSession

TRUE_STATE_COLUMNS = ("x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
ACTION_COLUMNS = ("commanded_speed_mps", "accelerator")

Observer = Callable[[float, list[VehicleState]], None]


def state_box(s: VehicleState) -> Box:
    cx, cy = s.centre_xy
    return (cx, cy, s.yaw_rad, s.length_m, s.width_m)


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
    observer: Observer | None = None,
    keep_trajectories: bool = False,
) -> EpisodeResult:
    """Run one scenario episode in its own SUMO session and label it from box geometry."""
    config = SessionConfig(net_file=str(net_file or default_net_file()), step_length_s=0.05,
                           seed=seed, backend=backend)
    driver = ScenarioDriver(params)
    times: list[float] = []
    true_rows: list[tuple[float, ...]] = []
    actions: list[tuple[float, float]] = []
    dists: list[float] = []
    overlaps: list[bool] = []
    trajectories: list[tuple[float, VehicleState]] = []
    sumo_collision: float | None = None
    with SumoSession(config) as session:
        sim = session.sim
        dt = session.step_length_s
        driver.setup(sim)
        best_d, best_t = math.inf, 0.0
        first_overlap: float | None = None
        n_max = int(round(params.max_duration_s / dt))
        loop_start = time.perf_counter()
        for _ in range(n_max):
            t_next = session.time_s + dt
            driver.before_step(sim, t_next)
            session.step()
            t = session.time_s
            if sumo_collision is None and any(EGO_ID in pair for pair in session.collisions()):
                sumo_collision = t
            states = session.snapshot()
            ego = next((s for s in states if s.vehicle_id == EGO_ID), None)
            if ego is None:  # the ego left the network: nothing more to record
                break
            ego_box = state_box(ego)
            others = [s for s in states if s.vehicle_id != EGO_ID]
            d = min((box_distance(ego_box, state_box(o)) for o in others), default=math.inf)
            hit = any(boxes_overlap(ego_box, state_box(o)) for o in others)
            times.append(t)
            true_rows.append((ego.centre_xy[0], ego.centre_xy[1], ego.yaw_rad, ego.speed_mps, ego.accel_mps2))
            actions.append(driver.action(t - dt, ego.speed_mps))
            dists.append(d)
            overlaps.append(hit)
            if keep_trajectories:
                trajectories.extend((t, s) for s in states)
            if observer is not None:
                observer(t, states)
            if hit and first_overlap is None:
                first_overlap = t
            if d < best_d:
                best_d, best_t = d, t
            event = first_overlap if first_overlap is not None else best_t
            # Stop once the event is ``margin_s`` behind us and, for a miss, the cars are parting.
            if t >= event + params.margin_s and (first_overlap is not None or d > best_d + 1.0):
                break
            if not others and t > params.delay_s + params.margin_s:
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
        sumo_collision_time_s=sumo_collision, loop_wall_s=loop_wall_s,
        trajectories=[(t, s) for t, s in trajectories if t <= event_time + params.margin_s + 1e-9],
    )
