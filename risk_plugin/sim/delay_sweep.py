"""Delay sweep of the four scenarios: collision share per delay over many seeds (docs/scenarios.md).

Run: ``risk-plugin delay-sweep --seeds 20`` (:func:`report`) — prints a Markdown report.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from risk_plugin.errors import FieldError
from risk_plugin.sim.episode import run_episode
from risk_plugin.sim.scenarios import CROSSING, SCENARIOS, sample_params

DELAYS_S: tuple[float, ...] = tuple(float(d) for d in np.round(np.arange(0.0, 4.01, 0.25), 2))
RELATIVE_S: tuple[float, ...] = tuple(float(d) for d in np.round(np.arange(-2.0, 2.01, 0.25), 2))


@dataclass(frozen=True, kw_only=True)
class DelaySweepConfig:
    seeds: int = 20  # seeds 0 .. seeds-1 per delay
    delays_s: tuple[float, ...] = DELAYS_S

    def __post_init__(self) -> None:
        if not (isinstance(self.seeds, int) and self.seeds >= 1):
            raise FieldError("DelaySweepConfig", "seeds", f"must be an integer >= 1, got {self.seeds}")
        if not self.delays_s:
            raise FieldError("DelaySweepConfig", "delays_s", "must name at least one delay")
        for d in self.delays_s:
            if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
                raise FieldError("DelaySweepConfig", "delays_s", f"must be finite numbers of seconds >= 0, got {d}")


def sweep(*, seeds: int, delays: Sequence[float] | np.ndarray) -> dict[str, np.ndarray]:
    """collided[scenario] as a seeds × delays boolean array, plus the conflict delays."""
    out: dict[str, np.ndarray] = {}
    for scenario in SCENARIOS:
        hits = np.zeros((seeds, len(delays)), dtype=bool)
        cds = np.full(seeds, np.nan)
        for s in range(seeds):
            for j, d in enumerate(delays):
                r = run_episode(sample_params(scenario, delay_s=float(d), seed=s), seed=s)
                hits[s, j] = r.collided
                cds[s] = r.params.conflict_delay_s if r.params.conflict_delay_s is not None else np.nan
        out[scenario] = hits
        out[f"{scenario}.conflict_delay_s"] = cds
    return out


def report(config: DelaySweepConfig) -> str:
    """Run the sweep; the Markdown report: collision share per delay, then the crossing scenarios by
    delay relative to each seed's conflict delay."""
    seeds, delays = config.seeds, np.asarray(config.delays_s, dtype=float)
    res = sweep(seeds=seeds, delays=delays)
    lines = [f"Collision share over {seeds} seeds per delay (s):", "",
             "| scenario | " + " | ".join(f"{d:g}" for d in delays) + " |", "|---|" + "---|" * len(delays)]
    for sc in SCENARIOS:
        lines.append(f"| `{sc}` | " + " | ".join(f"{v:.2f}" for v in res[sc].mean(axis=0)) + " |")
    rel = np.asarray(RELATIVE_S)
    lines += ["", "Crossing scenarios by delay relative to each seed's conflict delay "
              "(`delay_s - conflict_delay_s`), collision share:", "",
              "| scenario | " + " | ".join(f"{d:+g}" for d in rel) + " |", "|---|" + "---|" * len(rel)]
    notes = []
    for sc in CROSSING:
        hits, cds = res[sc], res[f"{sc}.conflict_delay_s"]
        row = []
        for r in rel:
            sel = [hits[s, j] for s in range(seeds) for j, d in enumerate(delays)
                   if abs((d - cds[s]) - r) <= 0.125]
            row.append(f"{np.mean(sel):.2f} (n={len(sel)})" if sel else "–")
        lines.append(f"| `{sc}` | " + " | ".join(row) + " |")
        contiguous = all(np.all(np.diff(np.flatnonzero(h)) == 1) for h in hits if h.any())
        both = all(h.any() and not h.all() for h in hits)
        notes.append(f"`{sc}`: every seed has both outcomes: {both}; collisions form one delay interval "
                     f"per seed: {contiguous}")
    lines += ["", "\n\n".join(notes)]
    return "\n".join(lines)
