"""Co-simulation of a built-in scenario episode: SUMO + pybullet cameras + Kalman sensors.

The ego's recorded ``state`` is the filtered estimate (:data:`risk_plugin.sim.sensors.STATE_COLUMNS`)
followed by its camera mounts in the vehicle frame (the paper feeds the camera position to the
model); ``state_true`` has the same columns with exact values.  Nothing about the foe is recorded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from render.bridge import Bridge, BridgeConfig
from render.camera import CAMERA_NAMES, CameraConfig, mount_columns, mount_vector
from render.errors import RenderError
from render.poses import VehicleState
from risk_plugin.data.episode_io import EpisodeRecord
from risk_plugin.errors import UserError
from risk_plugin.sim.episode import ACTION_COLUMNS, run_episode
from risk_plugin.sim.scenarios import EGO_ID, ScenarioParams, default_net_file
from risk_plugin.sim.sensors import STATE_COLUMNS, SensorConfig, Sensors


@dataclass(frozen=True, kw_only=True)
class RecordConfig:
    """What an episode records: cameras, image size, sensor noise, render range."""

    cameras: tuple[str, ...] = CAMERA_NAMES
    image_size: int = 64
    sensors: SensorConfig = field(default_factory=SensorConfig)
    range_m: float = 100.0
    renderer: str = "tiny"

    def __post_init__(self) -> None:
        unknown = [c for c in self.cameras if c not in CAMERA_NAMES]
        if unknown or not self.cameras:
            raise UserError(f"unknown camera(s) {unknown or '(none)'}; choose from {', '.join(CAMERA_NAMES)}")
        if not (8 <= self.image_size <= 512):
            raise UserError(f"image size must be between 8 and 512 pixels, got {self.image_size}")

    def bridge_config(self) -> BridgeConfig:
        cam = CameraConfig(cameras=tuple(self.cameras), width_px=self.image_size, height_px=self.image_size,
                           renderer=self.renderer)
        return BridgeConfig(camera=cam, range_m=self.range_m)


def state_columns(cameras: tuple[str, ...]) -> tuple[str, ...]:
    return (*STATE_COLUMNS, *mount_columns(tuple(cameras)))


def open_bridge(net_file: str | Path, config: RecordConfig) -> Bridge:
    try:
        return Bridge(net_file, config.bridge_config())
    except RenderError as exc:
        raise UserError(str(exc)) from None


def record_scenario_episode(
    params: ScenarioParams,
    *,
    seed: int,
    episode_id: str,
    config: RecordConfig | None = None,
    net_file: str | Path | None = None,
    render: bool = True,
    bridge: Bridge | None = None,
) -> EpisodeRecord:
    """Run one scenario episode with cameras and sensors; the frames are cut like the labels.

    ``bridge`` may be passed to reuse one pybullet world over many episodes of the same net.
    """
    cfg = config or RecordConfig()
    net = Path(net_file) if net_file else default_net_file()
    sensors = Sensors(cfg.sensors, seed=seed)
    frames: dict[str, list[np.ndarray]] = {c: [] for c in cfg.cameras} if render else {}
    est_rows: list[np.ndarray] = []
    true_rows: list[np.ndarray] = []
    mounts_row: list[np.ndarray] = []
    own_bridge = bridge is None and render
    br = open_bridge(net, cfg) if own_bridge else bridge
    last_t = [0.0]

    def observe(t_s: float, states: list[VehicleState]) -> None:
        ego = next(s for s in states if s.vehicle_id == EGO_ID)
        est, true = sensors.read(ego, t_s - last_t[0] if est_rows else 0.05)
        last_t[0] = t_s
        if br is not None:
            br.sync(states, [EGO_ID])
            for cam, img in br.render(EGO_ID).items():
                frames[cam].append(img)
            if not mounts_row:
                mounts_row.append(mount_vector(br.camera_mounts(EGO_ID)))
        elif not mounts_row:
            from render.camera import camera_mounts

            mounts_row.append(mount_vector(camera_mounts(ego.length_m, ego.width_m, ego.height_m,
                                                         cfg.bridge_config().camera)))
        est_rows.append(est)
        true_rows.append(true)

    try:
        result = run_episode(params, seed=seed, net_file=net, observer=observe)
    finally:
        if own_bridge and br is not None:
            br.close()
    n = result.n_steps
    mounts = np.repeat(mounts_row[0][None, :], n, axis=0)
    return EpisodeRecord(
        episode_id=episode_id, collided=result.collided, event_time_s=result.event_time_s,
        step_length_s=result.step_length_s, time_s=result.time_s,
        images={c: np.stack(v[:n]) for c, v in frames.items()},
        state=np.concatenate([np.asarray(est_rows[:n]), mounts], axis=1).astype(np.float32),
        state_columns=state_columns(cfg.cameras),
        state_true=np.concatenate([np.asarray(true_rows[:n]), mounts], axis=1).astype(np.float32),
        state_true_columns=state_columns(cfg.cameras),
        action=result.action.astype(np.float32), action_columns=ACTION_COLUMNS,
        time_to_event_s=result.time_to_event_s.astype(np.float32),
        meta={"source": "scenario", "scenario": params.scenario, "seed": seed,
              "parameters": result.summary()["parameters"], "min_distance_m": result.min_distance_m,
              "sumo_collision_time_s": result.sumo_collision_time_s},
    )
