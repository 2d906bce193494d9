"""A model inside SUMO on the built-in scenarios: how often it flags misses, by episode part, and
how early (and how steadily) it flags collisions.

``python -m risk_plugin.plugin.evaluation MODEL [MODEL ...] --seeds 101-104 --samples 30`` runs, for each
model and seed, the plugin (``risk-plugin run --scenario …``, the ego equipped) on: each crossing
scenario at its sampled conflict delay (a collision) and 1.5 s later (a miss), ``headon_miss`` at
delays 0, 1 and 2 s, and ``headon_collision`` at 1 s. One JSON line per run, then a summary line
per (model, scenario, outcome) with the share of 20 Hz frames flagged (``p_mean >= 0.5``) over the
whole run, more than 5 s before the event, in the last 5 s and after it, and for collisions the
*sustained lead*: how long before the collision the flag went up and stayed up.

The event is the collision, or the closest approach of the unperturbed episode for a miss.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CROSSING_MISS_EXTRA_DELAY_S = 1.5
HEADON_MISS_DELAYS_S = (0.0, 1.0, 2.0)


def cases(seeds: Sequence[int]) -> list[tuple[str, float, int, str]]:
    """(scenario, delay, seed, intended outcome) for every seed."""
    from risk_plugin.sim.scenarios import sample_params

    out = []
    for seed in seeds:
        for scen in ("from_right", "from_left"):
            conflict = sample_params(scen, delay_s=0.0, seed=seed).conflict_delay_s
            out += [(scen, conflict, seed, "collision"), (scen, conflict + CROSSING_MISS_EXTRA_DELAY_S, seed, "miss")]
        out += [("headon_miss", d, seed, "miss") for d in HEADON_MISS_DELAYS_S]
        out.append(("headon_collision", 1.0, seed, "collision"))
    return out


def _share(rows: list[dict[str, Any]]) -> float | None:
    return sum(bool(r["flagged"]) for r in rows) / len(rows) if rows else None


def evaluate_run(model: Any, meta: dict[str, Any], scenario: str, delay_s: float, seed: int, *,
                 samples: int) -> dict[str, Any]:
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.episode import run_episode
    from risk_plugin.sim.scenarios import sample_params

    event_s = run_episode(sample_params(scenario, delay_s=delay_s, seed=seed), seed=seed).event_time_s
    with tempfile.TemporaryDirectory() as td:
        log = Path(td) / "risk.parquet"
        res = run(RunConfig(scenario=scenario, delay_s=delay_s, seed=seed, log=str(log),
                            plugin=PluginConfig(samples=samples, ttc_baseline=False, seed=0)),
                  model=model, model_meta=meta)
        rows = [r for r in read_log(log).to_pylist() if r["method"] == "dpm" and r["vehicle_id"] == "ego"]
    collided = "ego" in res.collisions
    ev = res.collisions["ego"] if collided else event_s

    def part(lo: float, hi: float) -> list[dict[str, Any]]:
        return [r for r in rows if lo <= ev - r["time_s"] < hi]

    rec: dict[str, Any] = {"scenario": scenario, "delay_s": round(delay_s, 3), "seed": seed, "collided": collided,
                           "frames": len(rows), "share_all": _share(rows), "share_before_horizon": _share(part(5.0, 1e9)),
                           "share_last_5s": _share(part(0.0, 5.0)), "share_after": _share(part(-1e9, 0.0))}
    if collided:
        lead = None
        for r in sorted((r for r in rows if r["time_s"] <= ev), key=lambda r: -r["time_s"]):
            if not r["flagged"]:
                break
            lead = ev - r["time_s"]
        rec["sustained_lead_s"] = lead
    return rec


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, bool], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r["model"], r["scenario"], r["collided"])].append(r)
    out = []
    for (model, scen, collided), rs in sorted(groups.items()):
        row: dict[str, Any] = {"summary": True, "model": model, "scenario": scen, "collided": collided, "runs": len(rs)}
        for key in ("share_all", "share_before_horizon", "share_last_5s", "share_after", "sustained_lead_s"):
            xs = [r[key] for r in rs if r.get(key) is not None]
            if key in rs[0] or xs:
                row[key] = round(statistics.mean(xs), 4) if xs else None
        if collided:
            row["runs_without_sustained_flag"] = sum(r.get("sustained_lead_s") is None for r in rs)
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> None:
    from risk_plugin.cli.main import _int_range
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", help="model directories (default: the shipped model)")
    ap.add_argument("--seeds", type=_int_range, default=_int_range("101-104"), help="e.g. 101-104 or 1,5,9")
    ap.add_argument("--samples", type=int, default=30, help="MC passes per prediction")
    args = ap.parse_args(argv)
    records = []
    for mdir in args.models or [None]:
        path = resolve_model_dir(mdir)
        model, meta = load(path)
        for scen, delay, seed, _ in cases(args.seeds):
            rec = {"model": str(path), **evaluate_run(model, meta, scen, delay, seed, samples=args.samples)}
            records.append(rec)
            print(json.dumps(rec), flush=True)
    for row in summarize(records):
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
