"""Usage: tables.py BASE LABEL=SWEEP [LABEL=SWEEP ...]

One Markdown table per truth (rule, SUMO's list): for each braking sweep (its ``dpm`` or ``ttc`` variant
rows), judged against BASE's runs without reaction of the same nets (the same traffic: nothing reacts
there), the collisions avoided and false brakes per hour, and where the collisions without reaction went
(report.collider_outcomes). A SWEEP may be BASE itself (its own braking variants); LABEL=SWEEP:VARIANT
picks one variant of a sweep that has several."""
import sys
from pathlib import Path

from risk_plugin.judge.report import closed_loop_table, rows_with_logs

base = Path(sys.argv[1])
none = [r for r in rows_with_logs(base) if r["variant"] == "none"]
cols = ("none_collisions", "collisions_avoided", "false_brakes_per_hour", "avoided_braked", "avoided_unbraked",
        "still_later", "still_unbraked", "still_braked_late", "still_braked_early", "made_braked", "made_unbraked")
heads = ("without reaction", "avoided", "false brakes / h", "avoided: own brake", "avoided: another's",
         "hit > 5 s later", "hit, not braked", "hit, braked < 1 s before", "hit, braked ≥ 1 s before",
         "made: braked", "made: not braked", "made: kinds")
lines = {"rule": [], "sumo": []}
for arg in sys.argv[2:]:
    label, _, spec = arg.partition("=")
    folder, _, variant = spec.partition(":")
    runs = [r for r in rows_with_logs(folder) if r["variant"] != "none" and (not variant or r["variant"] == variant)]
    for line in closed_loop_table(base, none + runs, 0.5):
        if line["variant"] != "none" and line["truth"] in lines:
            kinds = line["made_kinds"]
            kinds = "–" if kinds is None else ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) or "–"
            lines[line["truth"]].append(f"| {label} | " + " | ".join(str(line[c]) for c in cols) + f" | {kinds} |")
for truth, rows in lines.items():
    print(f"\n{truth}:\n\n| brake on | " + " | ".join(heads) + " |\n|---|" + "---|" * len(heads))
    print("\n".join(rows))
