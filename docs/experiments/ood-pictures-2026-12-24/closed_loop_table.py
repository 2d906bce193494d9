"""Usage: closed_loop_table.py LOOPS (the folder holding the sweeps s1, s2_fb, s3_dark and s4_dark_fb).

The closed loop of issue 33 with the refitted risk.ood: on three familiar nets, with their cameras as
rendered and with every camera dark, braking on the shipped model (its warning head's flag) alone,
on TTC alone, and on the model with `--fallback ttc` (held 2 s). The runs without reaction and the
TTC runs do not look at the pictures, so both camera conditions share them (s1); each variant is
judged against the same none runs. Prints one Markdown table per truth, and per fallback run how
many of its braked vehicles first braked while on TTC."""
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from risk_plugin.judge.report import _log_path, closed_loop_table
from risk_plugin.plugin.risklog import read_log

L = Path(sys.argv[1])


def rows_of(name):
    folder = L / name
    return [dict(r, log=str(_log_path(folder, r))) for r in
            (json.loads(x) for x in (folder / "runs.jsonl").read_text().splitlines() if x.strip())
            if _log_path(folder, r) is not None]


s1, s2, s3, s4 = (rows_of(n) for n in ("s1", "s2_fb", "s3_dark", "s4_dark_fb"))
none = [r for r in s1 if r["variant"] == "none"]
ttc = [r for r in s1 if r["variant"] == "ttc"]
dpm = [r for r in s1 if r["variant"] == "dpm"]
cases = {"as rendered": {"brake on the model": dpm, "brake on TTC": ttc, "the model, --fallback ttc": s2},
         "every camera dark": {"brake on the model": s3, "brake on TTC": ttc, "the model, --fallback ttc": s4}}
cols = ("collisions", "none_collisions", "collisions_avoided", "brakes", "false_brakes", "false_brakes_per_hour",
        "median_brake_lead_s")
pooled: dict[tuple[str, str], dict[str, float]] = {}
print("| cameras | variant | truth | " + " | ".join(cols) + " |")
print("|---|---|---|" + "---|" * len(cols))
for cam, variants in cases.items():
    for name, runs in variants.items():
        for line in closed_loop_table(L, none + runs, 0.5):
            if line["variant"] == "none":
                continue
            print(f"| {cam} | {name} | {line['truth']} | " + " | ".join(str(line[c]) for c in cols) + " |")
            acc = pooled.setdefault((name, line["truth"]), {"avoided": 0, "none": 0, "false_brakes": 0, "hours": 0.0})
            acc["avoided"] += line["collisions_avoided"] or 0
            acc["none"] += line["none_collisions"] or 0
            acc["false_brakes"] += line["false_brakes"] or 0
            acc["hours"] += line["equipped_hours"]
print("\nPooled over both camera conditions:\n")
print("| variant | truth | avoided / without reaction | false brakes per equipped hour |")
print("|---|---|---|---|")
for (name, truth), a in pooled.items():
    print(f"| {name} | {truth} | {a['avoided']} / {a['none']} | {a['false_brakes'] / max(a['hours'], 1e-9):.2f} |")
# how many of the fallback runs' braked vehicles first braked while their window was unfamiliar
for label, runs in (("as rendered", s2), ("every camera dark", s4)):
    n_b = n_ood = 0
    for r in runs:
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
