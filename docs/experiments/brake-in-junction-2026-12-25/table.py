"""Usage: table.py BASE FLAG NBIJ

The closed loop with and without ``--no-brake-in-junction`` on one set of nets: BASE a sweep with the
runs without reaction (``none``) and braking on SUMO's TTC (``ttc``); FLAG a sweep whose ``dpm`` variant
brakes on the model's own rule (BASE itself when its ``dpm`` variant does); NBIJ the sweep with
``--variants dpm,ttc --no-brake-in-junction``. Every braking run is judged against BASE's runs without
reaction (the same traffic: nothing reacts there). Prints one Markdown table, by truth."""
import sys
from pathlib import Path

from risk_plugin.judge.report import closed_loop_table, rows_with_logs

base, flag, nbij = (rows_with_logs(a) for a in sys.argv[1:4])
none = [r for r in base if r["variant"] == "none"]
cols = ("none_collisions", "collisions", "collisions_avoided", "brakes", "false_brakes", "false_brakes_per_hour",
        "median_brake_lead_s")
lines = []
for label, runs in (("the flag", [r for r in flag if r["variant"] == "dpm"]),
                    ("the flag, --no-brake-in-junction", [r for r in nbij if r["variant"] == "dpm"]),
                    ("SUMO's TTC", [r for r in base if r["variant"] == "ttc"]),
                    ("SUMO's TTC, --no-brake-in-junction", [r for r in nbij if r["variant"] == "ttc"])):
    for line in closed_loop_table(Path(sys.argv[1]), none + runs, 0.5):
        if line["variant"] != "none" and line["truth"] != "any":
            lines.append((line["truth"], label, line))
print("| truth | brake on | " + " | ".join(cols) + " |")
print("|---|---|" + "---|" * len(cols))
for truth, label, line in sorted(lines, key=lambda t: t[0]):
    print(f"| {truth} | {label} | " + " | ".join(str(line.get(c)) for c in cols) + " |")
