"""A recorded episode of a built-in scenario: the ego's frames from the frame loop, as an episode file.

The ego's recorded ``state`` is the filtered estimate (:data:`risk_plugin.sim.sensors.STATE_COLUMNS`)
followed by its camera mounts in the vehicle frame (the paper feeds the camera position to the
model); ``state_true`` has the same columns with exact values.  Nothing about the foe is recorded.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from render.bridge import Bridge
from risk_plugin.data.episode_io import EpisodeRecord
from risk_plugin.sim.episode import ACTION_COLUMNS, run_episode
from risk_plugin.sim.frames import RecordConfig, open_bridge, record_state_columns
from risk_plugin.sim.scenarios import ScenarioParams, default_net_file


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
    own_bridge = bridge is None and render
    br = open_bridge(net, cfg) if own_bridge else (bridge if render else None)
    try:
        result = run_episode(params, seed=seed, net_file=net, record=cfg, bridge=br)
    finally:
        if own_bridge and br is not None:
            br.close()
    frames = result.frames
    cols = record_state_columns(cfg)
    images = {c: np.stack([f.images[c] for f in frames]) for c in cfg.cameras} if br is not None else {}
    return EpisodeRecord(
        episode_id=episode_id, collided=result.collided, event_time_s=result.event_time_s,
        step_length_s=result.step_length_s, time_s=result.time_s, images=images,
        state=np.stack([f.state_row for f in frames]),
        state_columns=cols,
        state_true=np.stack([f.true_row for f in frames]),
        state_true_columns=cols,
        action=result.action.astype(np.float32), action_columns=ACTION_COLUMNS,
        time_to_event_s=result.time_to_event_s.astype(np.float32),
        meta={"source": "scenario", "scenario": params.scenario, "seed": seed,
              "parameters": result.summary()["parameters"], "min_distance_m": result.min_distance_m,
              "sumo_collision_time_s": result.sumo_collision_time_s},
    )
