"""``risk-plugin bench mc``: cost of MC-dropout passes for one vehicle, fp32 and bf16 side by side.

Setting: the shipped model's architecture (3 cameras, 5 frames, images+state+action; its image size
and grid) in both MC scopes side by side (``gal``: masks on every connection, each pass reruns the
ConvLSTM; ``head``: masks on the branch outputs and head, the branches shared by all passes),
untrained weights (speed does not depend on their values), one vehicle. Each figure is the median of ``repeats``
timed ``mc_predict`` calls after a warm-up call, fp32 and bf16 alternating so machine noise hits
both alike. The target ``mc_ratio_100_over_1 <= 10`` says 100 passes cost at most ten single passes.
"""
from __future__ import annotations

import statistics
import time
from typing import Any

SAMPLES = (1, 10, 100, 1000)
DTYPES = ("fp32", "bf16")


def shipped_config() -> Any:
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import shipped_model_dir

    return read_meta(shipped_model_dir())["model_config"]


def flops_per_pass(model: Any, batch: dict[str, Any]) -> tuple[int, int]:
    """(FLOPs of one MC pass, FLOPs shared by all passes) of one sequence, as torch counts them
    (``FlopCounterMode``: matmuls and convolutions; the element-wise gate maths is not counted)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from risk_plugin.model.dpm import mc_predict

    counts = []
    for n in (1, 2):
        with FlopCounterMode(display=False) as fc, torch.inference_mode():
            mc_predict(model, batch, n, seed=0)
        counts.append(fc.get_total_flops())
    per_pass = counts[1] - counts[0]
    return per_pass, counts[0] - per_pass


def gemm_gflops(dtype: str, *, n: int = 1024, repeats: int = 5) -> float:
    """This CPU's attainable matmul throughput (a square n×n GEMM), the roofline's compute roof."""
    import torch

    dt = torch.bfloat16 if dtype == "bf16" else torch.float32
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g).to(dt), torch.randn(n, n, generator=g).to(dt)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def bench_mc(*, repeats: int = 5, samples: tuple[int, ...] = SAMPLES) -> list[dict]:
    """One JSON-able row per (MC scope, dtype, n_samples), FLOPs and ratios per scope, the GEMM roofs."""
    import dataclasses

    import torch

    from risk_plugin.model.dpm import MC_SCOPES

    base = shipped_config()
    rows: list[dict] = []
    for scope in MC_SCOPES:
        rows += _bench_scope(dataclasses.replace(base, mc_scope=scope), repeats=repeats, samples=samples,
                             shipped=scope == base.mc_scope)
    context = {"threads": torch.get_num_threads(), "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    for d in DTYPES:
        rows.append({"bench": "mc", "figure": "gemm_peak_gflops", "value": round(gemm_gflops(d, repeats=repeats), 1),
                     "unit": "GFLOP/s", "dtype": d, **context})
    return rows


def _bench_scope(cfg: Any, *, repeats: int, samples: tuple[int, ...], shipped: bool) -> list[dict]:
    import torch

    from risk_plugin.model.dpm import DPM, mc_predict

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = DPM(cfg).eval()
    g = torch.Generator().manual_seed(0)
    k, s, t = len(cfg.cameras), cfg.image_size, cfg.seq_len
    batch = {"images": torch.randint(0, 256, (1, k, t, 3, s, s), generator=g, dtype=torch.uint8),
             "state": torch.randn(1, t, cfg.state_dim, generator=g),
             "action": torch.randn(1, t, cfg.action_dim, generator=g)}
    context = {"mc_scope": cfg.mc_scope, "shipped_scope": shipped, "image_size": s, "vehicles": 1, "cameras": k,
               "frames": t, "repeats": repeats, "threads": torch.get_num_threads(),
               "cpu_capability": torch.backends.cpu.get_cpu_capability()}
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
    per_pass, shared = flops_per_pass(model, batch)
    rows.append({"bench": "mc", "figure": "flops_per_pass", "value": per_pass, "unit": "FLOP",
                 "shared_flops_per_sequence": shared, **context})
    for d in DTYPES:
        for n in samples:
            if n >= 100:
                rows.append({"bench": "mc", "figure": "mc_gflops", "unit": "GFLOP/s", "dtype": d, "n_samples": n,
                             "value": round((per_pass * n + shared) / medians[(d, n)] / 1e9, 2), **context})
    if 1 in samples and 100 in samples:
        rows += [{"bench": "mc", "figure": "mc_ratio_100_over_1", "unit": "ratio", "dtype": d,
                  "value": round(medians[(d, 100)] / medians[(d, 1)], 2), **context} for d in DTYPES]
    return rows
