"""Plain trajectory output of an episode (``simulate --out`` without rendering)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

from risk_plugin.sim.episode import ACTION_COLUMNS, TRUE_STATE_COLUMNS, EpisodeResult


def episode_name(result: EpisodeResult) -> str:
    return f"{result.params.scenario}_d{result.params.delay_s:.2f}_s{result.seed}"


def write_trajectories(result: EpisodeResult, out_dir: str | Path) -> list[Path]:
    """Write ``<name>.vehicles.csv`` (every vehicle, every step), ``<name>.ego.csv`` and ``<name>.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = episode_name(result)
    vehicles = out / f"{name}.vehicles.csv"
    ego = out / f"{name}.ego.csv"
    summary = out / f"{name}.json"
    tmp = vehicles.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", "vehicle_id", "x_front_m", "y_front_m", "angle_deg", "speed_mps", "accel_mps2",
                    "length_m", "width_m"])
        for t, s in result.trajectories:
            w.writerow([f"{t:.2f}", s.vehicle_id, f"{s.x_front_m:.4f}", f"{s.y_front_m:.4f}", f"{s.angle_deg:.4f}",
                        f"{s.speed_mps:.4f}", f"{s.accel_mps2:.4f}", s.length_m, s.width_m])
    tmp.replace(vehicles)
    tmp = ego.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", *TRUE_STATE_COLUMNS, *ACTION_COLUMNS, "min_distance_m", "time_to_event_s"])
        for i in range(result.n_steps):
            w.writerow([f"{result.time_s[i]:.2f}", *(f"{v:.5f}" for v in result.state_true[i]),
                        *(f"{v:.4f}" for v in result.action[i]),
                        f"{result.min_distance_per_step_m[i]:.4f}", f"{result.time_to_event_s[i]:.2f}"])
    tmp.replace(ego)
    summary.write_text(json.dumps(result.summary(), indent=2))
    return [vehicles, ego, summary]
