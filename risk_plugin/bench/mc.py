"""``risk-plugin bench mc``: cost of MC-dropout passes for one vehicle, fp32 and bf16 side by side.

Setting: the default model (3 cameras, 64x64, 5 frames, images+state+action), untrained weights
(speed does not depend on their values), one vehicle. Each figure is the median of ``repeats``
timed ``mc_predict`` calls after a warm-up call, fp32 and bf16 alternating so machine noise hits
both alike. The target ``mc_ratio_100_over_1 <= 10`` says 100 passes cost at most ten single passes.
"""
from __future__ import annotations

import statistics
import time

SAMPLES = (1, 10, 100, 1000)
DTYPES = ("fp32", "bf16")


def bench_mc(*, repeats: int = 5, samples: tuple[int, ...] = SAMPLES) -> list[dict]:
    """One JSON-able row per (dtype, n_samples) and one ratio row per dtype."""
    import torch

    from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict

    cfg = ModelConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = DPM(cfg).eval()
    g = torch.Generator().manual_seed(0)
    k, s, t = len(cfg.cameras), cfg.image_size, cfg.seq_len
    batch = {"images": torch.randint(0, 256, (1, k, t, 3, s, s), generator=g, dtype=torch.uint8),
             "state": torch.randn(1, t, cfg.state_dim, generator=g),
             "action": torch.randn(1, t, cfg.action_dim, generator=g)}
    context = {"image_size": s, "vehicles": 1, "cameras": k, "frames": t, "repeats": repeats,
               "threads": torch.get_num_threads(), "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    medians: dict[tuple[str, int], float] = {}
    for n in samples:
        for dtype in DTYPES:  # warm-up: allocator, oneDNN primitive caches
            mc_predict(model, batch, n, seed=0, bf16=dtype == "bf16")
        runs: dict[str, list[float]] = {d: [] for d in DTYPES}
        for r in range(repeats):
            for dtype in DTYPES:
                t0 = time.perf_counter()
                mc_predict(model, batch, n, seed=r, bf16=dtype == "bf16")
                runs[dtype].append(time.perf_counter() - t0)
        for dtype in DTYPES:
            medians[(dtype, n)] = statistics.median(runs[dtype])
    rows = [{"bench": "mc", "figure": "mc_seconds", "value": round(medians[(d, n)], 6), "unit": "s",
             "n_samples": n, "dtype": d, **context} for n in samples for d in DTYPES]
    if 1 in samples and 100 in samples:
        rows += [{"bench": "mc", "figure": "mc_ratio_100_over_1", "unit": "ratio", "dtype": d,
                  "value": round(medians[(d, 100)] / medians[(d, 1)], 2), **context} for d in DTYPES]
    return rows
