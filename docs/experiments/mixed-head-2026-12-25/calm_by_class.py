"""Usage: calm_by_class.py RISK_LOG [RISK_LOG ...]

The share of calm vehicles' predictions flagged (``flagged`` of the ``dpm`` rows, and of the ``ttc``
rows beside), in all and by vehicle class: a vehicle is calm when no collision of the rule follows
any of its rows (risklog.FlagTimeline). What docs/traffic.md §1 measures on the made-up town."""
import sys
from collections import defaultdict

import numpy as np
import pyarrow.compute as pc

from risk_plugin.judge.uncertainty import vehicle_class
from risk_plugin.plugin.risklog import FlagTimeline, read_log, with_truth

counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
for path in sys.argv[1:]:
    log = with_truth(read_log(path), "rule")
    for method in ("dpm", "ttc"):
        rows = log.filter(pc.equal(log.column("method"), method))
        timeline = FlagTimeline.of(rows)
        flagged = timeline.sorted_flags(rows.column("flagged").to_numpy(zero_copy_only=False))
        names = timeline.vehicle_names[timeline.vehicle]
        for cls in ("all", *sorted({vehicle_class(v) for v in names})):
            m = timeline.calm & (np.ones(len(names), bool) if cls == "all"
                                 else np.array([vehicle_class(v) == cls for v in names]))
            counts[(method, cls)][0] += int(flagged[m].sum())
            counts[(method, cls)][1] += int(m.sum())
print("| method | class | calm predictions | flagged | share |")
print("|---|---|---|---|---|")
for (method, cls), (f, n) in sorted(counts.items()):
    print(f"| {method} | {cls} | {n} | {f} | {100 * f / max(n, 1):.2f} % |")
