"""A model inside SUMO on the built-in scenarios: how often it flags misses, by episode part, and
how early (and how steadily) it flags collisions.

``risk-plugin plugin-eval MODEL [MODEL ...] --seeds 101-104 --samples 30`` (:func:`run_evaluation`) runs,
for each model and seed, the plugin (``risk-plugin run --scenario …``, the ego equipped) on: each crossing
scenario at its sampled conflict delay (a collision) and 1.5 s later (a miss), ``headon_miss`` at
delays 0, 1 and 2 s, and ``headon_collision`` at 1 s. One JSON line per run, then a summary line
per (model, scenario, outcome) with the share of 20 Hz frames flagged (``p_mean >= 0.5``) over the
whole run, more than 5 s before the event, in the last 5 s and after it, and for collisions the
*sustained lead*: how long before the collision the flag went up and stayed up.

The event is the collision, or the closest approach of the unperturbed episode for a miss.
"""
from __future__ import annotations

import statistics
import tempfile
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from risk_plugin.errors import FieldError
from risk_plugin.sim.scenarios import SCENARIOS

CROSSING_MISS_EXTRA_DELAY_S = 1.5
HEADON_MISS_DELAYS_S = (0.0, 1.0, 2.0)


@dataclass(frozen=True, kw_only=True)
class PluginEvalConfig:
    models: tuple[str, ...] = ()  # model directories; none: the shipped model
    seeds: tuple[int, ...] = (101, 102, 103, 104)
    samples: int = 30  # MC passes per prediction
    scenarios: tuple[str, ...] = SCENARIOS  # which scenarios' cases run

    def __post_init__(self) -> None:
        if not self.seeds or not all(isinstance(s, int) and s >= 0 for s in self.seeds):
            raise FieldError("PluginEvalConfig", "seeds", f"must be one or more integers >= 0, got {self.seeds}")
        if not (isinstance(self.samples, int) and self.samples >= 0):
            raise FieldError("PluginEvalConfig", "samples", f"must be an integer >= 0, got {self.samples}")
        unknown = [s for s in self.scenarios if s not in SCENARIOS]
        if unknown or not self.scenarios:
            raise FieldError("PluginEvalConfig", "scenarios", f"must name scenarios of {', '.join(SCENARIOS)}, "
                             f"got {','.join(self.scenarios) or 'none'}")


def cases(seeds: Sequence[int], scenarios: Sequence[str] = SCENARIOS) -> list[tuple[str, float, int, str]]:
    """(scenario, delay, seed, intended outcome) for every seed (of the given scenarios only)."""
    from risk_plugin.sim.scenarios import sample_params

    out: list[tuple[str, float, int, str]] = []
    for seed in seeds:
        for scen in ("from_right", "from_left"):
            if scen not in scenarios:
                continue
            conflict = sample_params(scen, delay_s=0.0, seed=seed).conflict_delay_s
            out += [(scen, conflict, seed, "collision"), (scen, conflict + CROSSING_MISS_EXTRA_DELAY_S, seed, "miss")]
        if "headon_miss" in scenarios:
            out += [("headon_miss", d, seed, "miss") for d in HEADON_MISS_DELAYS_S]
        if "headon_collision" in scenarios:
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


def run_evaluation(config: PluginEvalConfig, *,
                   emit: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Every case for every model: ``emit`` gets each run's record as it finishes and then each
    summary row; returns the summary rows (:func:`summarize`)."""
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir

    paths = [resolve_model_dir(m) for m in config.models or (None,)]  # every model is checked first
    records = []
    for path in paths:
        model, meta = load(path)
        for scen, delay, seed, _ in cases(config.seeds, config.scenarios):
            rec = {"model": str(path), **evaluate_run(model, meta, scen, delay, seed, samples=config.samples)}
            records.append(rec)
            if emit is not None:
                emit(rec)
    rows = summarize(records)
    for row in rows:
        if emit is not None:
            emit(row)
    return rows
