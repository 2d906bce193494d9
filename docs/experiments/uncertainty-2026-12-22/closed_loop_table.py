"""Usage: closed_loop_table.py LOOPS (the folder holding the sweeps loop_fb_cam and loop_nofb).
The closed loop of issue 33: none and DPM+fallback (loop_fb_cam), DPM alone and TTC (loop_nofb),
all against the same none runs; plus how many of the fallback run's brakes came while ood >= 1."""
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from risk_plugin.judge.report import _log_path, closed_loop_table
from risk_plugin.plugin.risklog import read_log

L = Path(sys.argv[1])
fb, nofb = L / "loop_fb_cam", L / "loop_nofb"
rows_fb = [json.loads(x) for x in (fb / "runs.jsonl").read_text().splitlines() if x.strip()]
rows_no = [json.loads(x) for x in (nofb / "runs.jsonl").read_text().splitlines() if x.strip()]
none = [dict(r, log=str(_log_path(fb, r))) for r in rows_fb if r["variant"] == "none"]
dpm_fb = [dict(r, log=str(_log_path(fb, r))) for r in rows_fb if r["variant"] == "dpm"]
done = {r["sumocfg"] for r in none} & {r["sumocfg"] for r in dpm_fb} & {r["sumocfg"] for r in rows_no if r["variant"] == "dpm"} & {r["sumocfg"] for r in rows_no if r["variant"] == "ttc"}


def keep(rs):
    return [r for r in rs if r["sumocfg"] in done]


print(f"nets with every variant: {len(done)}")
t1 = closed_loop_table(nofb, keep(none) + keep([dict(r, log=str(_log_path(nofb, r))) for r in rows_no]), 0.5)
t2 = closed_loop_table(fb, keep(none) + keep(dpm_fb), 0.5)
cols = ("collisions", "none_collisions", "collisions_avoided", "brakes", "false_brakes", "false_brakes_per_hour", "braked_colliders", "median_brake_lead_s")
print("| variant | truth | " + " | ".join(cols) + " |")
for name, t in (("", t1), ("+fallback", t2)):
    for line in t:
        if name and line["variant"] != "dpm":
            continue
        print(f"| {line['variant']}{name} | {line['truth']} | " + " | ".join(str(line[c]) for c in cols) + " |")
# the fallback run's brakes: how many came while the vehicle's window had ood >= 1
n_b = n_ood = 0
for r in keep(dpm_fb):
    tb = read_log(r["log"])
    d = tb.filter(pc.equal(tb.column("method"), "dpm"))
    v = np.asarray(d.column("vehicle_id").to_pylist(), dtype=object)
    t, o = d.column("time_s").to_numpy(), d.column("ood").to_numpy()
    for vid, tb_ in r["brakes"].items():
        m = np.flatnonzero((v == vid) & (t <= tb_ + 1e-6))
        if len(m):
            n_b += 1
            n_ood += bool(o[m[np.argmax(t[m])]] >= 1.0)
print(f"fallback run: {n_b} braked vehicles, {n_ood} of them first braked on a window with ood >= 1")
