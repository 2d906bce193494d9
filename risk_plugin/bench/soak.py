"""A long plugin run with traffic, sampling the process's memory: is it flat?

``python -m risk_plugin.bench.soak --sim-s 3600`` runs the plugin on ``intersection_traffic.sumocfg``
(about 1,100 vehicles/h, a share of them equipped) and prints one JSON line per simulated
``--every-s`` with the resident memory, the Python heap (allocated blocks, gc-tracked objects) and
equipped vehicles, then a summary. Why both: RSS also holds native allocator high-water marks
(torch's CPU allocator, pybullet, malloc arenas) that rise once to the largest batch seen and stay;
a leak shows as Python objects or RSS that keep growing after that.
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from importlib import resources
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    import psutil

    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sim-s", type=float, default=3600.0)
    ap.add_argument("--every-s", type=float, default=300.0, help="memory sample period, simulated s")
    ap.add_argument("--equip-probability", type=float, default=0.1)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--every", type=int, default=10, help="predict every k-th frame")
    ap.add_argument("--log", default=None)
    ap.add_argument("--model", default=None)
    args = ap.parse_args(argv)
    proc = psutil.Process()
    cfg = Path(str(resources.files("sumo_nets") / "intersection_traffic.sumocfg"))
    samples: list[dict] = []
    t_wall = time.perf_counter()
    next_sample = [0.0]

    max_batch = [0]

    def on_frame(now: float, states, images, verdicts) -> None:
        max_batch[0] = max(max_batch[0], len(verdicts))
        if now + 1e-9 >= next_sample[0]:
            next_sample[0] += args.every_s
            row = {"sim_s": round(now, 2), "wall_s": round(time.perf_counter() - t_wall, 1),
                   "rss_mb": round(proc.memory_info().rss / 2**20, 1), "vehicles": len(states),
                   "equipped_with_images": len(images), "max_batch": max_batch[0],
                   "py_blocks": sys.getallocatedblocks(), "py_objects": len(gc.get_objects()),
                   "modules": len(sys.modules)}  # a one-off jump here is a lazy import, not a leak
            samples.append(row)
            print(json.dumps(row), flush=True)

    res = run(RunConfig(sumocfg=str(cfg), end_s=args.sim_s, model=args.model, log=args.log,
                        plugin=PluginConfig(samples=args.samples, every=args.every, seed=0),
                        equip=EquipPolicy(probability=args.equip_probability, seed=0)), on_frame=on_frame)
    first = samples[1] if len(samples) > 1 else samples[0]  # after start-up allocations
    print(json.dumps({"summary": True, "sim_s": res.simulated_s, "wall_s": round(res.wall_s, 1),
                      "equipped_vehicles": res.equipped, "evaluations": res.evaluations,
                      "rss_mb_first": first["rss_mb"], "rss_mb_last": samples[-1]["rss_mb"],
                      "rss_mb_max": max(s["rss_mb"] for s in samples),
                      "rss_growth_mb": round(samples[-1]["rss_mb"] - first["rss_mb"], 1),
                      "py_objects_first": first["py_objects"], "py_objects_last": samples[-1]["py_objects"],
                      "py_blocks_first": first["py_blocks"], "py_blocks_last": samples[-1]["py_blocks"],
                      "max_batch": max_batch[0]}), flush=True)


if __name__ == "__main__":
    main()
