"""Usage: closed_loop_table.py BASE [LABEL=SWEEP ...]

The closed loop of issue 31 on one set of nets: BASE a sweep with ``--variants none,dpm,ttc`` (no
reaction, braking on its model, braking on SUMO's TTC), each SWEEP a sweep of the same nets with
``--variants dpm`` and another model (LABEL names it). Every braking variant is judged against BASE's
runs without reaction (the same traffic: nothing reacts there). Prints one Markdown table, by truth."""
import sys
from pathlib import Path

from risk_plugin.judge.report import closed_loop_table, rows_with_logs

base = Path(sys.argv[1])
s_base = rows_with_logs(base)
none = [r for r in s_base if r["variant"] == "none"]
variants = {"brake on BASE's model": [r for r in s_base if r["variant"] == "dpm"],
            "brake on SUMO's TTC": [r for r in s_base if r["variant"] == "ttc"]}
for arg in sys.argv[2:]:
    label, folder = arg.split("=", 1)
    variants[f"brake on {label}"] = [r for r in rows_with_logs(folder) if r["variant"] == "dpm"]
cols = ("none_collisions", "collisions", "collisions_avoided", "brakes", "false_brakes", "false_brakes_per_hour",
        "median_brake_lead_s", "runs")
lines = []
for name, runs in variants.items():
    for line in closed_loop_table(base, none + runs, 0.5):
        if line["variant"] != "none":
            lines.append((line["truth"], name, line))
print("| truth | variant | " + " | ".join(cols) + " |")
print("|---|---|" + "---|" * len(cols))
for truth, name, line in sorted(lines, key=lambda t: t[0]):
    print(f"| {truth} | {name} | " + " | ".join(str(line.get(c)) for c in cols) + " |")
