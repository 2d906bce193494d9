"""Delay sweep of the four scenarios: collision share per delay over many seeds (docs/scenarios.md).

Run: ``python -m risk_plugin.sim.delay_sweep --seeds 20`` — prints a Markdown report.
"""
from __future__ import annotations

import argparse

import numpy as np

from risk_plugin.sim.episode import run_episode
from risk_plugin.sim.scenarios import CROSSING, SCENARIOS, sample_params


def sweep(*, seeds: int, delays: np.ndarray) -> dict[str, np.ndarray]:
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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args(argv)
    delays = np.round(np.arange(0.0, 4.01, 0.25), 2)
    res = sweep(seeds=args.seeds, delays=delays)
    print(f"Collision share over {args.seeds} seeds per delay (s):\n")
    print("| scenario | " + " | ".join(f"{d:g}" for d in delays) + " |")
    print("|---|" + "---|" * len(delays))
    for sc in SCENARIOS:
        print(f"| `{sc}` | " + " | ".join(f"{v:.2f}" for v in res[sc].mean(axis=0)) + " |")
    rel = np.round(np.arange(-2.0, 2.01, 0.25), 2)
    print("\nCrossing scenarios by delay relative to each seed's conflict delay "
          "(`delay_s - conflict_delay_s`), collision share:\n")
    print("| scenario | " + " | ".join(f"{d:+g}" for d in rel) + " |")
    print("|---|" + "---|" * len(rel))
    notes = []
    for sc in CROSSING:
        hits, cds = res[sc], res[f"{sc}.conflict_delay_s"]
        row = []
        for r in rel:
            sel = [hits[s, j] for s in range(args.seeds) for j, d in enumerate(delays)
                   if abs((d - cds[s]) - r) <= 0.125]
            row.append(f"{np.mean(sel):.2f} (n={len(sel)})" if sel else "–")
        print(f"| `{sc}` | " + " | ".join(row) + " |")
        contiguous = all(np.all(np.diff(np.flatnonzero(h)) == 1) for h in hits if h.any())
        both = all(h.any() and not h.all() for h in hits)
        notes.append(f"`{sc}`: every seed has both outcomes: {both}; collisions form one delay interval "
                     f"per seed: {contiguous}")
    print("\n" + "\n\n".join(notes))


if __name__ == "__main__":
    main()
