"""``risk-plugin bench sim``: scenario-loop speed with libsumo and traci, side by side."""
from __future__ import annotations

import statistics
import time

from risk_plugin.sim.episode import run_episode
from risk_plugin.sim.scenarios import SCENARIOS, sample_params


def _steps_per_s(backend: str, seed: int) -> tuple[float, float]:
    """(steps/s of the stepping loop, mean SUMO start-up s) over one episode of each scenario."""
    steps, loop_s, total_s = 0, 0.0, 0.0
    for i, scenario in enumerate(SCENARIOS):
        t0 = time.perf_counter()
        r = run_episode(sample_params(scenario, delay_s=1.0, seed=seed + i), seed=seed, backend=backend)
        total_s += time.perf_counter() - t0
        steps += r.n_steps
        loop_s += r.loop_wall_s
    return steps / loop_s, (total_s - loop_s) / len(SCENARIOS)


def bench_sim(*, repeats: int = 5) -> list[dict]:
    """Median steps/s of the scenario loop (SUMO step + control + snapshot + box labels) per backend.

    Start-up (process spawn, net loading, socket connect) is excluded from the loop figure and
    reported separately, since a long run amortises it.
    """
    _steps_per_s("libsumo", 0), _steps_per_s("traci", 0)  # warm-up (imports, page cache)
    runs: dict[str, list[tuple[float, float]]] = {"libsumo": [], "traci": []}
    for r in range(repeats):  # interleaved, so machine noise hits both alike
        for backend in runs:
            runs[backend].append(_steps_per_s(backend, r))
    rows = []
    for b, v in runs.items():
        ctx = {"step_length_s": 0.05, "scenarios": len(SCENARIOS), "repeats": repeats, "backend": b}
        rows.append({"bench": "sim", "figure": f"steps_per_s_{b}", "unit": "steps/s",
                     "value": round(statistics.median(x[0] for x in v), 1), **ctx})
        rows.append({"bench": "sim", "figure": f"startup_s_{b}", "unit": "s",
                     "value": round(statistics.median(x[1] for x in v), 4), **ctx})
    speed = {b: statistics.median(x[0] for x in v) for b, v in runs.items()}
    rows.append({"bench": "sim", "figure": "libsumo_over_traci", "unit": "ratio", "repeats": repeats,
                 "value": round(speed["libsumo"] / speed["traci"], 2)})
    return rows
