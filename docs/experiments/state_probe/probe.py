"""How much of a coming collision do the traffic model's state columns tell, without the cameras?

A probe, not part of the package (docs/experiments/2026-12-traffic-history.md, 2026-12-20, "Where the ranking stops"). SUMO only, no
rendering: every vehicle of each net's run, every 0.5 s, gets the DPM's state columns with exact
values (speed, acceleration, the radar's eight, the road's nine) and twelve candidate columns about
the *foe* (the radar's closest-approach target and the earliest conflict closer than 3 m: its speed,
acceleration, its own right of way and distance to its junction). A gradient-boosted classifier
trained on the training nets' rows is then judged on held-out traffic-eval directories, on exactly
the rows the DPM was logged on (matched by vehicle, the latest probe row at or before the log's).
Each row also gets the conflict sensor's nine columns (``risk_plugin.sim.conflict``, key ``C``), and
``judge`` reports the classifier with them too when the features have them.

    python docs/experiments/state_probe/probe.py features --out FEAT TRAINING_NETS_DIR EVAL_DIR/nets ...
    python docs/experiments/state_probe/probe.py judge --features FEAT --train data \\
        --evals EVAL1,EVAL4,EVAL5 [--also OTHER1,OTHER4,OTHER5] [--curve]

``features`` names each net's file ``<parent of the nets dir>_<net>.npz`` and skips files already
written (a killed run resumes). ``judge`` reads a traffic-eval directory's features from the file
tag of its own name; ``--also`` are evaluations of another model on the same nets (same order).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BASE = 19  # speed, accel, RADAR_COLUMNS (8), ROAD_COLUMNS (9): the traffic model's state columns
SAMPLE_EVERY_STEPS = 10  # 0.5 s at SUMO's 0.05-s step, the traffic-eval prediction interval
HORIZON_S = 5.0


def net_features(sumocfg: Path, out: Path, *, end_s: float = 300.0) -> None:
    """One net's rows (``X``: BASE + 12 foe columns), times, vehicle ids and time to own collision."""
    from risk_plugin.sim.conflict import CONFLICT_COLUMNS, ConflictMap
    from risk_plugin.sim.geometry import NearestSearch
    from risk_plugin.sim.radar import RadarConfig, kinematics, radar_row
    from risk_plugin.sim.road import Road
    from risk_plugin.sim.session import SessionConfig, SumoSession, snapshot

    cfg = RadarConfig()
    rows, crows, ids, times, hit, roads = [], [], [], [], {}, {}
    with SumoSession(SessionConfig(sumocfg=str(sumocfg), step_length_s=0.05, seed=0)) as session:
        sim, k = session.sim, 0
        conflicts = ConflictMap(sim)
        while session.time_s < end_s - 1e-9 and sim.simulation.getMinExpectedNumber() > 0:
            session.step()
            k, t = k + 1, session.time_s
            for pair in session.collisions():
                for vid in pair:
                    hit.setdefault(vid, t)
            if k % SAMPLE_EVERY_STEPS:
                continue
            states = snapshot(sim)
            vids = [s.vehicle_id for s in states]
            centres, vel, yaws = kinematics(states)
            acc = np.array([s.accel_mps2 for s in states])
            spd = np.array([s.speed_mps for s in states])
            nearest = NearestSearch(states)
            road = np.stack([roads.setdefault(v, Road()).read(sim, v) for v in vids]) if vids else None
            for i, vid in enumerate(vids):
                if vid in hit and hit[vid] < t:
                    continue  # after its collision: no longer a prediction
                others = np.flatnonzero(np.arange(len(vids)) != i)
                rel_pos, rel_vel = centres[others] - centres[i], vel[others] - vel[i]
                box_m, near_id = nearest.nearest(vid)
                near = None if near_id is None else int(np.flatnonzero(others == vids.index(near_id))[0])
                base = radar_row(rel_pos, rel_vel, float(yaws[i]), near, box_m, cfg)
                foe = np.zeros(12)
                foe[[4, 9]] = cfg.horizon_s, cfg.range_m
                in_range = np.hypot(*rel_pos.T) <= cfg.range_m if len(others) else np.zeros(0, bool)
                if in_range.any():
                    p, w, j_all = rel_pos[in_range], rel_vel[in_range], others[in_range]
                    vv = np.einsum("ij,ij->i", w, w)
                    tt = np.clip(-np.einsum("ij,ij->i", p, w) / np.maximum(vv, 1e-12), 0.0, cfg.horizon_s)
                    miss = np.hypot(*(p + w * tt[:, None]).T)
                    j = j_all[int(np.argmin(miss))]  # the radar's closest-approach target
                    foe[0:4] = spd[j], acc[j], road[j, 0], road[j, 1]
                    foe[5:9] = road[j, 2:6]
                    conflict = miss < 3.0
                    foe[10] = conflict.sum()
                    if conflict.any():
                        c = np.flatnonzero(conflict)[int(np.argmin(tt[conflict]))]
                        foe[4], foe[9], foe[11] = tt[c], miss[c], acc[j_all[c]]
                rows.append(np.r_[spd[i], acc[i], base, road[i], foe])
                crows.append(conflicts.read(vid))
                ids.append(vid)
                times.append(t)
    ids_a, times_a = np.array(ids), np.array(times)
    hit_t = np.array([hit.get(v, np.inf) for v in ids], dtype=np.float64)
    np.savez_compressed(out, X=np.array(rows, np.float32).reshape(-1, BASE + 12), t=times_a,
                        ttc=hit_t - times_a, ids=ids_a,
                        C=np.array(crows, np.float32).reshape(-1, len(CONFLICT_COLUMNS)))


def _gbm(x: np.ndarray, y: np.ndarray):
    from sklearn.ensemble import HistGradientBoostingClassifier

    return HistGradientBoostingClassifier(max_iter=300, learning_rate=0.1, random_state=0).fit(x, y)


def _rows(z: dict) -> np.ndarray:
    # the conflict columns, when the features were made with them, after the foe's
    return np.c_[z["X"], z["C"]] if "C" in z else z["X"]


def _training_rows(feat: Path, tag: str, *, nets: int | None = None, keep_calm: float = 0.3, seed: int = 0):
    # in the factory's plan order (the net index), so that "the first N nets" are a smaller corpus's
    files = sorted(feat.glob(f"{tag}_*.npz"), key=lambda f: int(f.stem.rsplit("-", 1)[1]))[:nets]
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for f in files:
        z = dict(np.load(f))
        y = z["ttc"] <= HORIZON_S
        keep = y | (rng.random(len(y)) < keep_calm)  # every positive, a sample of the calm rows
        xs.append(_rows(z)[keep])
        ys.append(y[keep])
    return np.concatenate(xs), np.concatenate(ys), len(files)


def _matched(feat: Path, eval_dirs: list[str], also: list[str]):
    """The DPM log rows of each evaluation with the probe row of the same vehicle at or before them."""
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    out = {"X": [], "y": [], "unseen": [], "dpm": [], "also": []}
    for k, ev in enumerate(eval_dirs):
        report = json.loads((Path(ev) / "traffic_eval.json").read_text())
        trained = set(report["config"]["trained_junction_types"])
        for net_id, summary in sorted(report["nets"].items()):
            z = dict(np.load(feat / f"{Path(ev).name}_{net_id}.npz"))
            at = {(str(v), int(round(t * 20))): i for i, (v, t) in enumerate(zip(z["ids"], z["t"], strict=True))}
            logs = [read_log(Path(d) / "runs" / f"{net_id}.parquet") for d in [ev, *also[k:k + 1]]]
            logs = [t.filter(pc.equal(t["method"], "dpm")) for t in logs]
            vid, ts = logs[0]["vehicle_id"].to_pylist(), logs[0]["time_s"].to_pylist()
            idx = []
            for v, t in zip(vid, ts, strict=True):
                step = int(round(t * 20))
                j = next((at[(v, step - b)] for b in range(SAMPLE_EVERY_STEPS) if (v, step - b) in at), -1)
                idx.append(j)
            idx = np.array(idx)
            ok = idx >= 0
            out["X"].append(_rows(z)[idx[ok]])
            ttc = np.nan_to_num(logs[0]["time_to_collision_s"].to_numpy(zero_copy_only=False).astype(float), nan=np.inf)
            out["y"].append(ttc[ok] <= HORIZON_S)
            out["unseen"].append(np.full(int(ok.sum()), summary["junction_type"] not in trained))
            out["dpm"].append(logs[0]["p_mean"].to_numpy()[ok])
            if len(logs) > 1:
                assert logs[1]["vehicle_id"].to_pylist() == vid, f"{also[k]} ran other traffic on {net_id}"
                out["also"].append(logs[1]["p_mean"].to_numpy()[ok])
    return {k: np.concatenate(v) if v else None for k, v in out.items()}


def _line(name: str, y: np.ndarray, unseen: np.ndarray, score: np.ndarray) -> str:
    from sklearn.metrics import average_precision_score, roc_auc_score

    part = [f"AUROC {roc_auc_score(y, score):.3f}", f"AP {average_precision_score(y, score):.3f}"]
    for label, m in (("seen", ~unseen), ("unseen", unseen)):
        if y[m].any() and not y[m].all():
            part.append(f"{label} {roc_auc_score(y[m], score[m]):.3f}")
    return f"{name:28s} " + "  ".join(part)


def judge(feat: Path, train_tag: str, eval_dirs: list[str], also: list[str], curve: bool) -> None:
    x, y, n = _training_rows(feat, train_tag)
    m = _matched(feat, eval_dirs, also)
    print(f"training rows {len(y)} ({int(y.sum())} positive) from {n} nets; matched held-out rows "
          f"{len(m['y'])} ({int(m['y'].sum())} positive)")
    print(_line("DPM (--evals)", m["y"], m["unseen"], m["dpm"]))
    if m["also"] is not None:
        print(_line("DPM (--also)", m["y"], m["unseen"], m["also"]))
    sets = [("GBM, state columns", list(range(BASE))), ("GBM, state + foe columns", list(range(BASE + 12)))]
    if x.shape[1] > BASE + 12:
        conflict = list(range(BASE + 12, x.shape[1]))
        sets += [("GBM, state + conflict", list(range(BASE)) + conflict),
                 ("GBM, state + foe + conflict", list(range(x.shape[1])))]
    for name, cols in sets:
        print(_line(name, m["y"], m["unseen"], _gbm(x[:, cols], y).predict_proba(m["X"][:, cols])[:, 1]))
    if curve:
        for nets in (24, 36, 48, 60, 72):
            xc, yc, got = _training_rows(feat, train_tag, nets=nets)
            s = _gbm(xc[:, :BASE], yc).predict_proba(m["X"][:, :BASE])[:, 1]
            print(_line(f"GBM, state, first {got} nets", m["y"], m["unseen"], s))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("features", help="SUMO-only rows of every net of the given nets directories")
    f.add_argument("--out", required=True, type=Path)
    f.add_argument("nets_dirs", nargs="+", type=Path)
    j = sub.add_parser("judge", help="a GBM on the training nets' rows judged on the DPM's held-out rows")
    j.add_argument("--features", required=True, type=Path)
    j.add_argument("--train", default="data", help="file tag of the training nets (default: data)")
    j.add_argument("--evals", required=True)
    j.add_argument("--also", default="")
    j.add_argument("--curve", action="store_true", help="also the GBM trained on the first 24 .. 72 nets")
    a = ap.parse_args()
    if a.cmd == "features":
        a.out.mkdir(parents=True, exist_ok=True)
        for nets in a.nets_dirs:
            for cfg in sorted(nets.glob("*/scenario.sumocfg")):
                out = a.out / f"{nets.resolve().parent.name}_{cfg.parent.name}.npz"
                if not out.exists():
                    net_features(cfg, out)
                print(out.name, flush=True)
    else:
        judge(a.features, a.train, a.evals.split(","), [d for d in a.also.split(",") if d], a.curve)


if __name__ == "__main__":
    main()
