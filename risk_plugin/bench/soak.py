"""A long plugin run with traffic, sampling the process's memory: is it flat?

``risk-plugin bench soak --sim-s 3600`` (:func:`run_soak`) runs the plugin on
``intersection_traffic.sumocfg`` (about 1,100 vehicles/h, a share of them equipped), on a given
``--sumocfg`` or on a big generated grid (``--grid N``, :mod:`risk_plugin.bench.grid_traffic`), and prints one
JSON line per simulated ``--every-s`` with the resident memory, the Python heap (allocated blocks,
gc-tracked objects) and equipped vehicles, then a summary. Why both: RSS also holds native
allocator high-water marks (torch's CPU allocator, pybullet, malloc arenas) that rise once to the
largest batch seen and stay; a leak shows as Python objects or RSS that keep growing after that.
"""
from __future__ import annotations

import gc
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from risk_plugin.errors import FieldError


@dataclass(frozen=True, kw_only=True)
class SoakConfig:
    sim_s: float = 3600.0  # simulated seconds
    every_s: float = 300.0  # memory sample period, simulated s
    equip_probability: float = 0.1
    samples: int = 20  # MC-dropout passes per prediction
    every: int = 10  # predict every k-th 20 Hz frame
    log: str | None = None  # keep the risk log here (.parquet or .csv)
    model: str | None = None  # None: the shipped model
    sumocfg: str | None = None  # None: the built-in intersection_traffic.sumocfg
    ttc_baseline: bool = True  # SUMO's SSM device (TTC) beside the DPM; its memory is SUMO's own

    def __post_init__(self) -> None:
        for name in ("sim_s", "every_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise FieldError("SoakConfig", name, f"must be a finite number of seconds > 0, got {v}")
        self.run_config()  # the plugin's and the run's own checks, before anything runs

    def run_config(self) -> Any:
        """The :class:`~risk_plugin.plugin.run.RunConfig` of the soak."""
        from risk_plugin.plugin.config import PluginConfig
        from risk_plugin.plugin.run import RunConfig
        from risk_plugin.sim.equip import EquipPolicy

        cfg = self.sumocfg or str(Path(str(resources.files("sumo_nets") / "intersection_traffic.sumocfg")))
        return RunConfig(sumocfg=str(cfg), end_s=self.sim_s, model=self.model, log=self.log,
                         plugin=PluginConfig(samples=self.samples, every=self.every, seed=0,
                                             ttc_baseline=self.ttc_baseline),
                         equip=EquipPolicy(probability=self.equip_probability, seed=0))


def run_soak(config: SoakConfig, *, emit: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the soak; ``emit`` gets each memory sample as it is taken; returns the summary.

    A run in which no vehicle got equipped is sampled once, at its end.
    """
    import psutil

    from risk_plugin.plugin.run import run

    proc = psutil.Process()
    samples: list[dict[str, Any]] = []
    t_wall = time.perf_counter()
    next_sample = [0.0]
    max_batch = [0]

    def sample(now: float, vehicles: int, equipped_with_images: int) -> None:
        try:  # the render worker's (a child process) memory is the run's too
            children_mb = sum(c.memory_info().rss for c in proc.children(recursive=True)) / 2**20
        except psutil.Error:  # a child that ended between the listing and the reading
            children_mb = float("nan")
        row = {"sim_s": round(now, 2), "wall_s": round(time.perf_counter() - t_wall, 1),
               "rss_mb": round(proc.memory_info().rss / 2**20, 1), "children_rss_mb": round(children_mb, 1),
               "vehicles": vehicles,
               "equipped_with_images": equipped_with_images, "max_batch": max_batch[0],
               "py_blocks": sys.getallocatedblocks(), "py_objects": len(gc.get_objects()),
               "modules": len(sys.modules)}  # a one-off jump here is a lazy import, not a leak
        samples.append(row)
        if emit is not None:
            emit(row)

    def on_frame(now: float, states: Any, images: Any, verdicts: Any) -> None:
        max_batch[0] = max(max_batch[0], len(verdicts))
        if now + 1e-9 >= next_sample[0]:
            next_sample[0] += config.every_s
            sample(now, len(states), len(images))

    on_frame.needs_images = False  # type: ignore[attr-defined]  # it counts who was drawn: the run need not wait

    res = run(config.run_config(), on_frame=on_frame)
    if not samples:
        sample(res.simulated_s, 0, 0)
    first = samples[1] if len(samples) > 1 else samples[0]  # after start-up allocations
    log_bytes = res.log_path.stat().st_size if res.log_path is not None and res.log_path.is_file() else None
    return {"summary": True, "sim_s": res.simulated_s, "wall_s": round(res.wall_s, 1),
            "realtime_factor": round(res.simulated_s / res.wall_s, 4) if res.wall_s > 0 else None,
            "vehicles_max": max(s["vehicles"] for s in samples), "log_bytes": log_bytes,
            "equipped_vehicles": res.equipped, "evaluations": res.evaluations,
            "rss_mb_first": first["rss_mb"], "rss_mb_last": samples[-1]["rss_mb"],
            "rss_mb_max": max(s["rss_mb"] for s in samples),
            "rss_growth_mb": round(samples[-1]["rss_mb"] - first["rss_mb"], 1),
            "py_objects_first": first["py_objects"], "py_objects_last": samples[-1]["py_objects"],
            "py_blocks_first": first["py_blocks"], "py_blocks_last": samples[-1]["py_blocks"],
            "max_batch": max_batch[0]}
