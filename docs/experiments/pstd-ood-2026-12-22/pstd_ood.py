"""Preliminary (issue 33): does the DPM's p_std tell unfamiliar windows from familiar ones?

Usage: ``python pstd_ood.py EVAL_DIR TOWN_LOG.parquet``. Familiar: the DPM rows of a traffic-eval of
held-out factory nets (EVAL_DIR/runs/*.parquet). Unfamiliar: a run's risk log on the made-up OSM
town, all rows and by vehicle class (read from the id prefix ``<class>_``; numeric ids are passenger
cars). Prints the AUROC of p_std (higher = unfamiliar) and, for reference, of p_mean.
"""
import glob
import re
import sys

import numpy as np
import pyarrow.parquet as pq
from sklearn.metrics import roc_auc_score


def dpm_rows(path: str) -> dict[str, np.ndarray]:
    t = pq.read_table(path)
    m = np.array(t.column("method").to_pylist()) == "dpm"
    return {c: np.array(t.column(c).to_pylist())[m] for c in ("vehicle_id", "p_std", "p_mean")}


def vclass_of(vehicle_id: str) -> str:
    match = re.match(r"^([a-z]+)_", vehicle_id)
    return match.group(1) if match else "passenger"


def main(eval_dir: str, town_log: str) -> None:
    fam = [dpm_rows(f) for f in sorted(glob.glob(f"{eval_dir}/runs/*.parquet"))]
    familiar = {k: np.concatenate([d[k] for d in fam]) for k in ("p_std", "p_mean")}
    town = dpm_rows(town_log)
    cls = np.array([vclass_of(v) for v in town["vehicle_id"]])
    print(f"familiar rows {len(familiar['p_std'])}, mean p_std {familiar['p_std'].mean():.5f}")
    groups = [("osm town, all", np.ones(len(cls), bool))] + [(f"osm town, {c}", cls == c) for c in sorted(set(cls))]
    for name, sel in groups:
        y = np.r_[np.zeros(len(familiar["p_std"])), np.ones(int(sel.sum()))]
        a = roc_auc_score(y, np.r_[familiar["p_std"], town["p_std"][sel]])
        b = roc_auc_score(y, np.r_[familiar["p_mean"], town["p_mean"][sel]])
        print(f"{name:24s} rows {int(sel.sum()):6d} mean p_std {town['p_std'][sel].mean():.5f}  "
              f"AUROC(p_std) {a:.3f}  AUROC(p_mean) {b:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
