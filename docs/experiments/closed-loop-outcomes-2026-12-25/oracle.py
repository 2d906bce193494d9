"""Usage: oracle.py BASE OUT LEAD_S [--brake-hard] [--until-clear MARGIN_S]

The closed loop's ceiling: every vehicle that collides in BASE's runs without reaction (by the truth rule or
SUMO's own list) is braked exactly LEAD_S before that collision, at its first prediction from then on (the
model's own 0.5-s cadence), and held until 2 s after it; nobody else is braked. A perfect warning LEAD_S ahead,
with the plugin's own brake: what no model can beat with this reaction. Writes OUT as a sweep folder (sweep.json,
runs.jsonl, logs/) whose variant ``dpm`` rows `risk-plugin report OUT --without-reaction BASE` judges like any
braking sweep. Runs two nets at a time (fork); one torch thread each."""
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from risk_plugin.config import to_dict
from risk_plugin.judge.report import _log_path, load_log, read_sweep, truth_collisions
from risk_plugin.plugin import listener
from risk_plugin.plugin.sweep import run_traffic_point, traffic_key, traffic_log_name

base_dir, out = Path(sys.argv[1]), Path(sys.argv[2])
lead_s, hard = float(sys.argv[3]), "--brake-hard" in sys.argv
# --until-clear: the release waits for the crossing traffic too (run/sweep --brake-until-clear)
until_clear = float(sys.argv[sys.argv.index("--until-clear") + 1]) if "--until-clear" in sys.argv else None
config, rows = read_sweep(base_dir)
none = [r for r in rows if r["variant"] == "none"]
doomed = {}  # sumocfg -> vehicle -> the first collision without reaction, by the rule or SUMO's list
for r in none:
    truths = truth_collisions(load_log(_log_path(base_dir, r)))
    times = {}
    for truth in ("rule", "sumo"):
        for vid, t in truths.get(truth, {}).items():
            times[vid] = min(t, times.get(vid, t))
    doomed[r["sumocfg"]] = times
config = replace(config, variants=("dpm",), plugin=replace(config.plugin, react="brake", react_source="dpm", brake_hard=hard,
                                                          brake_until_clear_s=until_clear,
                                                          brake_or_ttc_s=None, fallback="none"))
_original = listener.RiskPlugin._react


def _point(r):
    times = doomed[r["sumocfg"]]

    def oracle(self, vid, trigger, hold, speed_mps, now):
        t = times.get(vid)
        trigger = t is not None and t - lead_s - 1e-9 <= now < t
        hold = t is not None and now < t + 2.0
        return _original(self, vid, trigger, hold, speed_mps, now)

    listener.RiskPlugin._react = oracle
    point = {k: r[k] for k in ("sumocfg", "scale", "equip_probability", "seed")}
    point.update(variant="dpm", flag_threshold=config.flag_thresholds[0])
    name = traffic_log_name(point, config.log_names()[point["sumocfg"]])
    return run_traffic_point(point, config, r["sumocfg"], str(out / "logs" / name), f"logs/{name}")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(to_dict(config), indent=1))
    done = set()
    if (out / "runs.jsonl").exists():
        done = {traffic_key(json.loads(line)) for line in (out / "runs.jsonl").read_text().splitlines() if line}
    todo = [r for r in none if traffic_key({**r, "variant": "dpm", "flag_threshold": config.flag_thresholds[0]}) not in done]
    with ProcessPoolExecutor(2) as pool, open(out / "runs.jsonl", "a") as f:
        for row in pool.map(_point, todo):
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(row["sumocfg"], "collisions", len(row["collisions"]), "brakes", len(row["brakes"]), flush=True)
