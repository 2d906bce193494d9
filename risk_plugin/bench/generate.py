"""Generation benchmark (``risk-plugin bench generate``): throughput for 1 and 2 workers, file size.

Figures, measured in one process on the same machine, side by side:

- ``episodes_per_s`` / ``frames_per_s`` for ``workers`` 1 (in-process) and 2 (local Ray): median
  over ``repeats`` fresh datasets of ``episodes`` scenario episodes, after one warm-up dataset.
  Episode time only: Ray's start-up is excluded (one Ray instance serves all 2-worker repeats).
- ``scaling_2_workers``: episodes/s with 2 workers over 1 worker. Why 24 episodes: an episode takes
  about 0.9 s, and with 6 the last episode of a dataset runs alone on one worker for about a seventh
  of the run, which is the tail of a small batch, not the throughput of two workers (measured: with
  12 episodes, two plain processes scale 1.96 and Ray 1.80; Ray's own processes take the rest).
- ``bytes_per_frame``: episode-file bytes per frame (all arrays, gzip), beside the raw uint8 bytes
  of that frame's images (``raw_bytes_per_frame``) and their ``compression_ratio``.
"""
from __future__ import annotations

import os
import statistics
import tempfile
from pathlib import Path
from typing import Any

from risk_plugin.data.dataset import dataset_stats
from risk_plugin.data.generate import GenerateConfig, generate
from risk_plugin.sim.frames import RecordConfig


def _runs(config: GenerateConfig, root: Path, *, workers: int, repeats: int) -> list[dict[str, Any]]:
    quiet = lambda _msg: None  # noqa: E731
    generate(config, out=root / f"w{workers}-warmup", workers=workers, progress=False, log=quiet)
    return [generate(config, out=root / f"w{workers}-{i}", workers=workers, progress=False, log=quiet)
            for i in range(repeats)]


def bench_generate(*, repeats: int = 3, episodes: int = 24, image_size: int = 64, seed: int = 0) -> list[dict[str, Any]]:
    """One JSON-able row per figure (see the module docstring)."""
    import ray

    config = GenerateConfig(episodes=episodes, seed=seed, record=RecordConfig(image_size=image_size))
    context = {"episodes": episodes, "image_size": image_size, "cameras": len(config.record.cameras),
               "repeats": repeats, "cpu_count": os.cpu_count()}
    rows: list[dict[str, Any]] = []
    eps: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-generate-") as tmp:
        root = Path(tmp)
        results = {1: _runs(config, root, workers=1, repeats=repeats)}
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            results[2] = _runs(config, root, workers=2, repeats=repeats)
        finally:
            ray.shutdown()
        for workers, runs in results.items():
            eps[workers] = statistics.median(r["episodes_per_s"] for r in runs)
            fps = statistics.median(r["frames_per_s"] for r in runs)
            rows.append({"bench": "generate", "figure": "episodes_per_s", "value": round(eps[workers], 3),
                         "unit": "episodes/s", "workers": workers, **context})
            rows.append({"bench": "generate", "figure": "frames_per_s", "value": round(fps, 1),
                         "unit": "frames/s", "workers": workers, **context})
        rows.append({"bench": "generate", "figure": "scaling_2_workers", "value": round(eps[2] / eps[1], 3),
                     "unit": "ratio", "workers": 2, **context})
        stats = dataset_stats(root / "w1-0")
        rows.append({"bench": "generate", "figure": "bytes_per_frame", "value": stats["bytes_per_frame"],
                     "unit": "bytes", "raw_bytes_per_frame": stats["raw_bytes_per_frame"],
                     "compression_ratio": stats["compression_ratio"], "workers": 1, **context})
    return rows
