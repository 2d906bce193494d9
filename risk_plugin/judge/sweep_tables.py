"""The scenario sweep's table: per built-in scenario, collisions per reaction variant and false
brakes (``make demo``'s summary.md, ``risk-plugin sweep`` on the scenarios)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from risk_plugin.plugin.sweep import VARIANTS, run_key
from risk_plugin.sim.scenarios import SCENARIOS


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
