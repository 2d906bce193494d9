"""Usage: closed_loop_table.py LABEL=BASE,FALLBACK [LABEL=BASE,FALLBACK ...]

The closed loop of issue 33 per kind of net: BASE a sweep with ``--variants none,dpm,ttc`` (no
reaction, braking on the shipped model alone, braking on TTC alone), FALLBACK a sweep of the same nets
with ``--variants dpm --fallback ttc`` (the model, TTC deciding while the window is unfamiliar and
2 s after). Each variant is judged against the same none runs. Prints one Markdown table of every
case and truth, the pooled counts, and per fallback sweep how many of its braked vehicles first braked
while on TTC."""
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from risk_plugin.judge.report import _log_path, closed_loop_table
from risk_plugin.plugin.risklog import read_log


def rows_of(folder):
    folder = Path(folder)
    return [dict(r, log=str(_log_path(folder, r))) for r in
            (json.loads(x) for x in (folder / "runs.jsonl").read_text().splitlines() if x.strip())
            if _log_path(folder, r) is not None]


cases = {}
for arg in sys.argv[1:]:
    label, dirs = arg.split("=", 1)
    base, fb = dirs.split(",")
    cases[label] = (Path(base), rows_of(base), rows_of(fb))
cols = ("collisions", "none_collisions", "collisions_avoided", "brakes", "false_brakes", "false_brakes_per_hour",
        "median_brake_lead_s")
pooled: dict[tuple[str, str], dict[str, float]] = {}
print("| nets | variant | truth | " + " | ".join(cols) + " |")
print("|---|---|---|" + "---|" * len(cols))
for label, (base, s_base, s_fb) in cases.items():
    none = [r for r in s_base if r["variant"] == "none"]
    variants = {"brake on the model": [r for r in s_base if r["variant"] == "dpm"],
                "brake on TTC": [r for r in s_base if r["variant"] == "ttc"], "the model, --fallback ttc": s_fb}
    for name, runs in variants.items():
        for line in closed_loop_table(base, none + runs, 0.5):
            if line["variant"] == "none":
                continue
            print(f"| {label} | {name} | {line['truth']} | " + " | ".join(str(line[c]) for c in cols) + " |")
            acc = pooled.setdefault((name, line["truth"]), {"avoided": 0, "none": 0, "false_brakes": 0, "hours": 0.0})
            acc["avoided"] += line["collisions_avoided"] or 0
            acc["none"] += line["none_collisions"] or 0
            acc["false_brakes"] += line["false_brakes"] or 0
            acc["hours"] += line["equipped_hours"]
print(f"\nPooled over {', '.join(cases)}:\n")
print("| variant | truth | avoided / without reaction | false brakes per equipped hour |")
print("|---|---|---|---|")
for (name, truth), a in sorted(pooled.items(), key=lambda kv: (kv[0][1], kv[0][0])):
    print(f"| {name} | {truth} | {a['avoided']} / {a['none']} | {a['false_brakes'] / max(a['hours'], 1e-9):.2f} |")
for label, (_, _, s_fb) in cases.items():  # the fallback runs' braked vehicles that first braked on TTC
    n_b = n_ood = 0
    for r in s_fb:
        tb = read_log(r["log"])
        d = tb.filter(pc.equal(tb.column("method"), "dpm"))
        v = np.asarray(d.column("vehicle_id").to_pylist(), dtype=object)
        t, o = d.column("time_s").to_numpy(), d.column("ood").to_numpy()
        for vid, at in r["brakes"].items():
            m = np.flatnonzero((v == vid) & (t <= at + 1e-6))
            if len(m):
                n_b += 1
                n_ood += bool((o[m][t[m] >= at - 2.0 - 1e-6] >= 1.0).any())  # unfamiliar within the 2-s hold
    print(f"\n{label}, --fallback ttc: {n_b} braked vehicles, {n_ood} of them first braked while on TTC")
