"""``risk-plugin sweep``: closed-loop runs of the built-in scenarios × delays × seeds on Ray.

Every grid point runs three times: no reaction, braking on the DPM's confident flag, braking on
SUMO's TTC warning.  One JSON line per finished run is appended (and fsync'ed) to
``OUT/runs.jsonl``, so a killed sweep loses only the runs in flight and a rerun into the same
folder does only what is missing.  The summary table counts collisions per variant and false
brakes (a brake in a run that would not have collided without reaction).
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from risk_plugin.errors import FieldError, UserError
from risk_plugin.files import atomic_write_text
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.sim.scenarios import SCENARIOS

VARIANTS = ("none", "dpm", "ttc")


@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    scenarios: tuple[str, ...] = SCENARIOS
    delays_s: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
    seeds: tuple[int, ...] = (0,)
    model: str | None = None
    plugin: PluginConfig = field(default_factory=PluginConfig)
    variants: tuple[str, ...] = VARIANTS

    def __post_init__(self) -> None:
        for s in self.scenarios:
            if s not in SCENARIOS:
                raise FieldError("SweepConfig", "scenarios",
                                 f"names an unknown scenario {s!r}; choose from {', '.join(SCENARIOS)}")
        for d in self.delays_s:
            if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
                raise FieldError("SweepConfig", "delays_s", f"must be finite numbers of seconds >= 0, got {d}")
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise FieldError("SweepConfig", "variants", (f"has unknown sweep variant(s) {bad}" if bad else
                                                         "must name at least one sweep variant")
                             + f"; choose from {', '.join(VARIANTS)}")

    def grid(self) -> list[dict[str, Any]]:
        return [{"scenario": s, "delay_s": float(d), "seed": int(seed), "variant": v}
                for s in self.scenarios for d in self.delays_s for seed in self.seeds for v in self.variants]


def run_key(point: dict[str, Any]) -> str:
    return f"{point['scenario']}|{point['delay_s']:.3f}|{point['seed']}|{point['variant']}"


def run_point(point: dict[str, Any], config: SweepConfig, log_dir: str | None = None) -> dict[str, Any]:
    """One closed-loop run (in whatever process calls it: one libsumo per process)."""
    from risk_plugin.plugin.run import RunConfig, run

    v = point["variant"]
    plugin = replace(config.plugin, react="none" if v == "none" else "brake",
                     react_source="ttc" if v == "ttc" else "dpm", seed=point["seed"], color_by_risk=False)
    log = None
    if log_dir is not None:
        log = str(Path(log_dir) / f"{point['scenario']}_d{point['delay_s']:.2f}_s{point['seed']}_{v}.parquet")
    result = run(RunConfig(scenario=point["scenario"], delay_s=point["delay_s"], seed=point["seed"],
                           model=config.model, plugin=plugin, log=log))
    return {**point, "collided": "ego" in result.collisions, "collision_time_s": result.collisions.get("ego"),
            "braked": bool(result.extra.get("brakes")), "brake_time_s": (result.extra.get("brakes") or {}).get("ego"),
            "first_flag_time_s": result.extra.get("first_flag", {}).get("ego"),
            "realtime_factor": result.summary()["realtime_factor"], "log": log}


def _done(path: Path) -> dict[str, dict[str, Any]]:
    """Finished runs; a line cut by a kill is dropped from the file (that run is redone), so
    the next append starts on a fresh line."""
    done: dict[str, dict[str, Any]] = {}
    if not path.is_file():
        return done
    good = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        done[run_key(row)] = row
        good.append(line)
    atomic_write_text(path, "".join(g + "\n" for g in good))
    return done


def sweep(config: SweepConfig, *, out: str | Path, workers: int = 1, address: str | None = None,
          progress: bool = True, keep_logs: bool = True) -> list[dict[str, Any]]:
    """Run the grid (skipping runs already in ``out/runs.jsonl``); returns all rows."""
    from tqdm import tqdm

    if workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "sweep.json"
    resolved = json.dumps(asdict(config), sort_keys=True, default=str)
    if cfg_path.exists() and cfg_path.read_text() != resolved:
        raise UserError(f"{out} holds a sweep with another configuration; use a new --out folder")
    cfg_path.write_text(resolved)
    runs_path = out / "runs.jsonl"
    done = _done(runs_path)
    todo = [p for p in config.grid() if run_key(p) not in done]
    log_dir = str(out / "logs") if keep_logs else None
    bar = tqdm(total=len(todo), desc="sweep", unit="run", disable=not progress)
    with runs_path.open("a") as fh:
        def record(row: dict[str, Any]) -> None:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            done[run_key(row)] = row
            bar.update(1)

        if workers == 1 and address is None:
            for p in todo:
                record(run_point(p, config, log_dir))
        else:
            import ray

            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                     log_to_driver=False, configure_logging=False, ignore_reinit_error=True)
            try:
                remote = ray.remote(num_cpus=1)(run_point)
                pending = [remote.remote(p, config, log_dir) for p in todo]
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    record(ray.get(ready[0]))
            finally:
                ray.shutdown()
    bar.close()
    return [done[run_key(p)] for p in config.grid()]


def summary_table(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scenario: collisions per variant and false brakes (brakes where 'none' did not collide)."""
    by = {run_key(r): r for r in rows}
    table = []
    for scenario in sorted({r["scenario"] for r in rows}, key=lambda s: SCENARIOS.index(s)):
        pts = sorted({(r["delay_s"], r["seed"]) for r in rows if r["scenario"] == scenario})
        line: dict[str, Any] = {"scenario": scenario, "runs": len(pts)}
        for v in VARIANTS:
            got = [by.get(run_key({"scenario": scenario, "delay_s": d, "seed": s, "variant": v})) for d, s in pts]
            got = [g for g in got if g is not None]
            if not got:
                continue
            line[f"collisions_{v}"] = sum(g["collided"] for g in got)
            if v != "none":
                false = 0
                for g in got:
                    base = by.get(run_key({**g, "variant": "none"}))
                    false += int(g["braked"] and base is not None and not base["collided"])
                line[f"brakes_{v}"] = sum(g["braked"] for g in got)
                line[f"false_brakes_{v}"] = false
        table.append(line)
    total: dict[str, Any] = {"scenario": "all", "runs": sum(t["runs"] for t in table)}
    for k in table[0] if table else []:
        if k not in ("scenario", "runs"):
            total[k] = sum(t.get(k, 0) for t in table)
    return [*table, total]


def markdown(table: Sequence[dict[str, Any]]) -> str:
    cols = ["scenario", "runs", "collisions_none", "collisions_dpm", "collisions_ttc", "brakes_dpm",
            "false_brakes_dpm", "brakes_ttc", "false_brakes_ttc"]
    cols = [c for c in cols if any(c in t for t in table)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(t.get(c, "–")) for c in cols) + " |" for t in table]
    return "\n".join(lines)
