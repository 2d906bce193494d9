"""Uncertainty signals judged as a user relies on them: ``risk-plugin familiarity`` and ``risk-plugin uncertainty``.

A signal of "do not trust this risk" is worth what it does on held-out runs, two ways (issue
"Uncertainty that tells the user when not to trust the risk"):

* **a detector of the unfamiliar** — AUROC of the signal, the windows of a familiar evaluation
  (held-out nets like the training ones) against those of each unfamiliar kind (an unseen junction
  type, an OSM city, other vehicle classes, camera faults, ...). For an evaluation whose vehicle mix
  holds classes the model was not trained on (``model.json`` ``trained_vclasses``) only those classes'
  windows count as unfamiliar (the cars around them are the trained kind); a mix of trained classes
  only (a model trained on every road user, judged on dark pictures) leaves every window unfamiliar;
* **a guard on the risk** — the DPM's warning trade-off (:mod:`risk_plugin.judge.decision`) on the
  windows the signal calls *certain* (below its cutoff) against all windows, pooled over every
  evaluation given; and the *fallback*: on the windows called uncertain, SUMO's TTC flag as served
  decides instead of the DPM (what ``run --fallback ttc`` does in the loop), or joins it (``--fallback
  either``), against the DPM alone and TTC alone on the same rows. Beside them, what each kind does to
  the risk on its own windows (:func:`risk_on`): a guard can only help where a kind makes it worse.

Signals (higher = less trustworthy): ``p_std`` (the served MC spread), ``mode`` (the served
``risk.mode`` other than ``certain``), ``gal_std`` (the spread of
Gal-scope passes, logged by ``--signals gal_std``), ``ood`` and ``ood_hidden`` (the familiarity
scores of :mod:`risk_plugin.model.familiarity` on the fused and hidden features, computed here from
the features ``traffic-eval --features`` kept, so one run serves every fit). A signal's cutoff is
its ``quantile`` (the fit's, 0.99) over the windows the familiarity was fitted on: ``ood`` is
scaled so that its cutoff is 1.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError
from risk_plugin.judge.calibrate import read_eval_report
from risk_plugin.model.domain import DEFAULT_RADIUS_M, DEFAULT_TOLERANCE

SIGNALS = ("p_std", "mode", "gal_std", "ood", "ood_fused", "ood_image", "ood_sensors", "ood_hidden", "ood_domain")
FRAME_S = 0.05
MIN_CLASS_ROWS = 20  # a class-conditional fit needs this many windows of a class
SUMMARY_BUDGETS = (1, 2, 3, 5, 7, 10, 15, 20)  # per equipped hour: the part of the trade-off a user runs at
# what the guard judges: "served", the warning head's score where the model has one (what run flags and
# brakes on), else p_mean; "p_mean", the DPM's own score always
SCORES = ("served", "p_mean")


# -- reading traffic-eval directories -------------------------------------------------------------
def _load_features(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{path} is corrupt or not a features file: {exc}") from None


def eval_features(eval_dir: str | Path, *, weights_sha256: str | None = None) -> list[tuple[str, dict[str, np.ndarray]]]:
    """``(net_id, features)`` of every net of a ``traffic-eval --features`` directory; refuses one run
    with other weights than ``weights_sha256`` (features of another model mean nothing to this one)."""
    eval_dir = Path(eval_dir)
    report = read_eval_report(eval_dir)
    if weights_sha256 is not None and report.get("model_weights_sha256") not in (None, weights_sha256):
        raise UserError(f"{eval_dir} was run with other weights than the model's (model_weights_sha256 differs)")
    out = []
    for net_id in report["nets"]:
        path = eval_dir / "runs" / f"{net_id}.features.npz"
        if not path.is_file():
            raise UserError(f"{eval_dir}: net {net_id} has no features file (run traffic-eval with --features)")
        out.append((net_id, _load_features(path)))
    if not out:
        raise UserError(f"{eval_dir}: no nets")
    return out


def check_rows_match(features: dict[str, np.ndarray], vehicle_ids: list[str], times: np.ndarray,
                     where: str) -> None:
    """A net's kept features are one row per DPM row of its risk log, in its order: refuse them otherwise."""
    if features["vehicle_id"].astype(str).tolist() != vehicle_ids or \
            not np.allclose(features["time_s"].astype(np.float64), times):
        raise UserError(f"{where}'s features do not match its risk log row for row (a run written by another "
                        f"traffic-eval?)")


def vehicle_class(vehicle_id: str) -> str:
    """The vClass a factory demand gives a vehicle id: mixed classes are ``<class>_<n>`` (randomTrips'
    ``--prefix``), passenger cars plain numbers; an id of the user's own demand counts as passenger."""
    from risk_plugin.data.factory import MIX_VCLASSES

    head = vehicle_id.rsplit("/", 1)[-1].split("_", 1)[0]
    return head if head in MIX_VCLASSES else "passenger"


def at_predictions(log: Any, method: str, column: str, vids: list[str], times: np.ndarray, missing: Any) -> list[Any]:
    """``column`` of a risk log's ``method`` rows at each (vehicle, time) of ``vids``/``times`` (the DPM
    rows' predictions); ``missing`` where that method has no row then."""
    import pyarrow.compute as pc

    rows = log.filter(pc.equal(log.column("method"), method))
    by = {(v, round(float(t), 3)): x for v, t, x in zip(
        rows.column("vehicle_id").to_pylist(), rows.column("time_s").to_pylist(), rows.column(column).to_pylist(),
        strict=True)}
    return [by.get((v, round(float(t), 3)), missing) for v, t in zip(vids, times, strict=True)]


def eval_rows(eval_dir: str | Path, familiarity: Any = None, *, label: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The DPM rows of a traffic-eval directory (vehicle ids prefixed ``<net>/``, and ``<label>/``
    before that when given: evaluations of one factory seed share net ids) with, per row,
    ``ttc_flag`` (SUMO's TTC as served at the same prediction, False where it had no row),
    ``vclass``, ``net``, and ``ood``/``ood_hidden`` when ``familiarity`` is given (from the kept
    features; NaN where the fit lacks that kind). Also the evaluation's report."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    eval_dir = Path(eval_dir)
    report = read_eval_report(eval_dir)
    tables = []
    for net_id in report["nets"]:
        log = read_log(eval_dir / "runs" / f"{net_id}.parquet")
        dpm = log.filter(pc.equal(log.column("method"), "dpm"))
        vids = dpm.column("vehicle_id").to_pylist()
        times = dpm.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
        cols: dict[str, Any] = {
            # the warning head's score and flag (a model with a head), SUMO's TTC flag, as served at each prediction
            "warn_score": pa.array(at_predictions(log, "warning", "p_mean", vids, times, math.nan), pa.float64()),
            "warn_flagged": pa.array(at_predictions(log, "warning", "flagged", vids, times, False), pa.bool_()),
            "ttc_flag": pa.array(at_predictions(log, "ttc", "flagged", vids, times, False), pa.bool_()),
            "vclass": pa.array([vehicle_class(v) for v in vids]),
            "net": pa.array([net_id] * len(vids), pa.string()),
        }
        if familiarity is not None:
            feats = _load_features(eval_dir / "runs" / f"{net_id}.features.npz")
            check_rows_match(feats, vids, times, f"{eval_dir}: net {net_id}")
            if familiarity.sensor_columns:  # the sensor readings the fit scores: the log's, as served
                missing = [c for c in familiarity.sensor_columns if c not in dpm.column_names]
                if missing:
                    raise UserError(f"{eval_dir}: net {net_id}'s risk log has no {missing[0]} column, which the "
                                    f"familiarity fit reads")
                feats["sensors"] = _columns(dpm, familiarity.sensor_columns)
            if familiarity.domain is not None:  # the driving domain's score: only the run could read it (the log's)
                if "ood_domain" not in dpm.column_names:
                    raise UserError(f"{eval_dir}: net {net_id}'s risk log has no ood_domain column, which the "
                                    f"familiarity fit's driving domain scores (run traffic-eval again)")
                feats["domain"] = signal_values(dpm, "ood_domain")
            cols["ood"] = pa.array(familiarity.ood(feats))  # as served: the least familiar of its parts
            for name, kind in (("ood_fused", "fused"), ("ood_image", "image"), ("ood_sensors", "sensors"),
                               ("ood_hidden", "hidden")):
                cols[name] = pa.array(familiarity.score(feats, kind) if familiarity.has(kind) and kind in feats
                                      else np.full(len(vids), np.nan))
        for name, col in cols.items():
            if name in dpm.column_names:
                dpm = dpm.drop_columns([name])
            dpm = dpm.append_column(name, col)
        prefix = f"{label}/{net_id}" if label else net_id
        dpm = dpm.set_column(dpm.column_names.index("vehicle_id"), "vehicle_id",
                             pa.array([f"{prefix}/{v}" for v in vids], pa.string()))
        tables.append(dpm)
    if not tables:
        raise UserError(f"{eval_dir}: no nets")
    return pa.concat_tables(tables, promote_options="default"), report


def log_sensor_columns(rows: Any) -> tuple[str, ...]:
    """The model's sensor columns (radar, road, conflicts) a risk log's rows carry, in their order."""
    from risk_plugin.sim.frames import sensor_state_columns

    return sensor_state_columns(tuple(rows.column_names))


def _columns(rows: Any, columns: Sequence[str]) -> np.ndarray:
    return np.stack([rows.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in columns], axis=1)


def signal_values(rows: Any, signal: str) -> np.ndarray:
    """The signal per row (float64; NaN where the rows do not carry it). ``mode``: 1 where the served
    ``risk.mode`` is not ``certain`` (uncertain or conflicting), else 0."""
    if signal == "mode":
        return (np.asarray(rows.column("mode").to_pylist(), dtype=object) != "certain").astype(np.float64)
    if signal not in rows.column_names:
        return np.full(rows.num_rows, np.nan)
    return rows.column(signal).to_numpy(zero_copy_only=False).astype(np.float64)


# -- fitting ----------------------------------------------------------------------------------------
def fit_from_evals(model_dir: str | Path, evals: Sequence[str | Path], *, components: int, quantile: float,
                   per_class: bool = False, per_camera: bool = False, domain: bool = True,
                   domain_tolerance: float = DEFAULT_TOLERANCE, domain_radius_m: float = DEFAULT_RADIUS_M) -> Any:
    """A familiarity fit of the model in ``model_dir`` on the features of ``evals``, with the cutoffs of
    the logged signals (p_std, gal_std) at the same quantile of those windows. ``per_class``: one
    Gaussian for the windows a collision follows within the horizon (any contact) and one for the
    rest (DDU's class-conditional density), so a rare dangerous window is not unfamiliar for being rare.
    ``per_camera``: the fused features' Gaussian is one per camera (its columns of the ConvLSTM
    output), a window scored by its least familiar camera. ``domain``: the driving domain of the
    evaluations' nets too (:mod:`risk_plugin.model.domain`; each net replayed in SUMO alone), served as a
    part of ``ood``."""
    from risk_plugin.model.checkpoint import read_meta, weights_sha256
    from risk_plugin.model.familiarity import (
        CLASS_SEP,
        FEATURES,
        PART_SEP,
        SERVED,
        Familiarity,
        calibrate_served,
        camera_columns,
        fit_familiarity,
        image_columns,
    )
    from risk_plugin.plugin.risklog import HORIZON_S

    if domain:  # an impossible scale is refused before any features are read
        from risk_plugin.model.domain import check_scale

        check_scale(domain_tolerance, domain_radius_m)
    sha = weights_sha256(model_dir)
    rows: dict[str, list[np.ndarray]] = {}
    logged: dict[str, list[np.ndarray]] = {"p_std": [], "gal_std": []}  # the logged signals' cutoffs
    nets = 0
    windows: list[dict[str, np.ndarray]] = []  # every net's features, for the served calibration
    sensor_columns: tuple[str, ...] | None = None
    for e in evals:
        table, _ = eval_rows(e)  # read once: the class labels, the logged signals and the sensor readings
        cols = log_sensor_columns(table)
        if sensor_columns is not None and cols != sensor_columns:
            raise UserError(f"{e} logged other sensor columns than the evaluations before it")
        sensor_columns = cols
        for s, parts in logged.items():
            v = signal_values(table, s)
            parts.append(v[np.isfinite(v)])
        ahead = np.nan_to_num(table.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(float),
                              nan=np.inf) <= HORIZON_S
        net_of = np.asarray(table.column("net").to_pylist(), dtype=object)
        vids = [v.split("/", 1)[1] for v in table.column("vehicle_id").to_pylist()]  # less the "<net>/" prefix
        times = table.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
        for net_id, feats in eval_features(e, weights_sha256=sha):
            on = net_of == net_id
            if per_class or cols:
                check_rows_match(feats, [v for v, o in zip(vids, on, strict=True) if o], times[on],
                                 f"{e}: net {net_id}")
            if cols:
                feats["sensors"] = _columns(table, cols)[on]
            windows.append({k: v for k, v in feats.items() if k in SERVED})
            pos = ahead[on]
            for k in FEATURES:
                if k not in feats:  # kept before this kind was (no image statistics): fit what there is
                    continue
                x = feats[k].astype(np.float64)
                if not len(x):
                    continue
                if per_class:
                    rows.setdefault(k, []).append(x[~pos])
                    rows.setdefault(k + CLASS_SEP + "collision", []).append(x[pos])
                else:
                    rows.setdefault(k, []).append(x)
            nets += 1
    # a class with too few windows for a Gaussian (no collision in the runs) is left out
    rows = {k: v for k, v in rows.items() if CLASS_SEP not in k or sum(map(len, v)) >= MIN_CLASS_ROWS}
    classes = ["calm", "collision"] if any(CLASS_SEP in k for k in rows) else ["calm"] if per_class else ["all"]
    indexes: dict[str, np.ndarray] = {}
    if per_camera:
        model_config = read_meta(model_dir)["model_config"]  # read_meta gives a ModelConfig
        columns = camera_columns(model_config)
        for kind, cols_of in (("fused", columns), ("image", image_columns(model_config.cameras))):
            for key in [k for k in rows if k.split(CLASS_SEP, 1)[0] == kind]:
                arrays = rows.pop(key)
                for cam, ix in cols_of.items():
                    part = f"{kind}{PART_SEP}{cam}" + key[len(kind):]
                    rows[part], indexes[part] = arrays, ix
    fam = fit_familiarity(rows, components=components, quantile=quantile, indexes=indexes,
                          provenance={"fitted_on": [str(Path(e)) for e in evals], "nets": nets, "classes": classes,
                                      **({"sensor_columns": list(sensor_columns)} if sensor_columns else {}),
                                      "factories": [_factory_of(e) for e in evals],
                                      "parts": sorted(columns) if per_camera else ["all"]})
    # the served ood, the least familiar of its parts, cut where one part is: at the quantile of these windows
    fam = calibrate_served(fam, windows, quantile=quantile)
    block = {**fam.block, "signal_cutoffs": {s: float(np.quantile(np.concatenate(v), quantile))
                                             for s, v in logged.items() if sum(map(len, v))}}
    if domain:
        block["domain"] = evals_domain(evals, tolerance=domain_tolerance, radius_m=domain_radius_m).to_block()
    return Familiarity(fam.fits, block)


def evals_domain(evals: Sequence[str | Path], *, tolerance: float = DEFAULT_TOLERANCE,
                 radius_m: float = DEFAULT_RADIUS_M) -> Any:
    """The driving domain of the nets of traffic-eval directories, each replayed as its run was (its end
    time and SUMO seed): :func:`risk_plugin.plugin.domain.fit_domain`."""
    from risk_plugin.plugin.domain import fit_domain

    scenarios = []
    for e in evals:
        report = read_eval_report(Path(e))
        end_s, seed = float(report["config"]["end_s"]), int(report["config"].get("seed", 0))
        for net_id in report["nets"]:
            cfg = Path(e) / "nets" / net_id / "scenario.sumocfg"
            if not cfg.is_file():
                raise UserError(f"{e}: net {net_id} has no {cfg.name} to replay for the driving domain")
            scenarios.append((cfg, end_s, seed))
    return fit_domain(scenarios, tolerance=tolerance, radius_m=radius_m)


def _factory_of(eval_dir: str | Path) -> dict[str, Any]:
    """What made an evaluation's nets (its saved factory config), for the fit's provenance."""
    f = read_eval_report(Path(eval_dir))["config"]["factory"]
    return {k: f[k] for k in ("seed", "nets", "kinds", "junction_types", "osm_file", "net_file", "vehicle_mix",
                              "careless_style") if k in f}


def write_fitted_model(model_dir: str | Path, evals: Sequence[str | Path], out: str | Path, *, components: int,
                       quantile: float, command: str, per_class: bool = False, per_camera: bool = False,
                       log: Any = None, domain: bool = True, domain_tolerance: float = DEFAULT_TOLERANCE,
                       domain_radius_m: float = DEFAULT_RADIUS_M) -> dict[str, Any]:
    """Copy the model to ``out`` with a familiarity fit on ``evals``; returns the model.json block."""
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.model import checkpoint
    from risk_plugin.model.shipped import resolve_model_dir

    say = log or (lambda m: None)
    src = resolve_model_dir(str(model_dir) if model_dir is not None else None)
    out = check_output_dir(out, what="--out")
    if out.resolve() == src.resolve():
        raise UserError(f"--out {out} is the model itself; write the fitted copy elsewhere")
    fam = fit_from_evals(src, evals, components=components, quantile=quantile, per_class=per_class,
                         per_camera=per_camera, domain=domain, domain_tolerance=domain_tolerance,
                         domain_radius_m=domain_radius_m)
    fam = type(fam)(fam.fits, {**fam.block, "command": command})
    model, meta = checkpoint.load(src)
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    keep["familiarity_from"] = {"dir": str(model_dir) if model_dir is not None else "traffic"}  # as given
    checkpoint.save(out, model, keep, calibration_provenance={k: v for k, v in (meta.get("calibration") or {}).items()
                                                              if k not in ("scale", "bias")} or None,
                    familiarity=fam)
    for name in (checkpoint.SPLIT, checkpoint.CARD):
        if (src / name).is_file():
            atomic_write_text(out / name, (src / name).read_text())
    block = checkpoint.read_meta(out)["familiarity"]
    say(f"familiarity: {block['rows']} windows of {block['nets']} nets; cutoffs {block['signal_cutoffs']}")
    if (out / checkpoint.CARD).is_file():
        from risk_plugin.judge.traffic_eval import put_card_section

        put_card_section(out, FIT_BEGIN, FIT_END, fit_card_section(block))
    return block


FIT_BEGIN = "<!-- familiarity: begin -->"
FIT_END = "<!-- familiarity: end -->"


def fit_card_section(block: dict[str, Any]) -> str:
    nets = "; ".join(
        f"{f['nets']} nets of factory seed {f['seed']}" + (f" over {Path(f.get('osm_file') or f.get('net_file')).name}"
                                                          if f.get("osm_file") or f.get("net_file") else
                                                          f", junction types {', '.join(f['junction_types'])}")
        for f in block.get("factories", [])) or ", ".join(block["fitted_on"])
    classes = block.get("classes", [])
    pictures = (", one of the pictures' statistics (luminance, contrast, edges, sharpness, motion, colour cast)"
                if any(k.startswith("image") for k in block["features"]) else "")
    sensors = f", one of the {len(block['sensor_columns'])} sensor readings" if block.get("sensor_columns") else ""
    return (f"## Familiarity (risk.ood)\n\n`{block.get('command', '')}`\n\n"
            f"A probabilistic-PCA Gaussian ({block['components']} components"
            f"{', one per class: ' + ' and '.join(classes) if len(classes) > 1 else ''}"
            f"{', one per camera: ' + ', '.join(block['parts']) if len(block.get('parts', [])) > 1 else ''}"
            f"{' scored by the least familiar' if len(block.get('parts', [])) > 1 else ''}) of the fused features"
            f"{pictures}{sensors} of {block['rows']} windows ({nets}; traffic-eval --features runs of this model); "
            f"`risk.ood` is each window's Mahalanobis distance under its least familiar part over that part's "
            f"{block['quantile']:g} quantile of those windows' own, scaled so that `risk.ood >= 1` is a window less "
            f"familiar than {block['quantile']:.0%} of them.{_domain_sentence(block.get('domain'))} What it detects and "
            f"what it does not: `risk-plugin uncertainty`.\n")


def _domain_sentence(domain: Any) -> str:
    if not domain:
        return ""
    return (f" `risk.ood` is also at least the driving domain's score: the fitted nets' junction types "
            f"({', '.join(domain['junction_types'])}), vehicle classes ({', '.join(domain['vclasses'])}) and the range of "
            f"each of {len(domain['ranges'])} driver parameters (car following, size, junction and lane-change models), "
            f"checked for the junction ahead and every vehicle within {domain['radius_m']:g} m; 1 is "
            f"{domain['tolerance']:.0%} of a range's magnitude outside it, 2 an unseen junction type or class.")


# -- judging ------------------------------------------------------------------------------------------
def _auroc(familiar: np.ndarray, unfamiliar: np.ndarray) -> float | None:
    from sklearn.metrics import roc_auc_score

    a, b = familiar[np.isfinite(familiar)], unfamiliar[np.isfinite(unfamiliar)]
    if not len(a) or not len(b):
        return None
    return float(roc_auc_score(np.r_[np.zeros(len(a)), np.ones(len(b))], np.r_[a, b]))


def unfamiliar_rows(table: Any, report: dict[str, Any], trained_vclasses: Sequence[str] = ("passenger",)) -> Any:
    """The rows that are unfamiliar in an unfamiliar evaluation: with a vehicle mix that holds classes
    outside ``trained_vclasses``, those classes' rows (the vehicles around them are the trained kind);
    otherwise all (what is unfamiliar is the net, the drivers or the pictures, for every vehicle)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    mix = (report.get("config", {}).get("factory") or {}).get("vehicle_mix") or []
    if any(str(c) not in trained_vclasses for c, _ in mix):
        return table.filter(pc.invert(pc.is_in(table.column("vclass"), value_set=pa.array(list(trained_vclasses)))))
    return table


def _summary(points: list[dict[str, Any]]) -> float | None:
    shares = [p["share_warned_1s"] for p in points if p["budget_per_hour"] in SUMMARY_BUDGETS]
    return float(np.mean(shares)) if shares and all(s is not None for s in shares) else None


def _tradeoff(rows: Any, *, every: int, time_constant_s: float, flag_at: Any = None) -> dict[str, Any]:
    """The DPM's operating points (:func:`~risk_plugin.judge.decision.method_tradeoff`) on ``rows``,
    without the curve; ``flag_at``: the flag rule (the fallback's)."""
    from risk_plugin.judge.decision import method_tradeoff

    t = method_tradeoff(rows, "dpm", eval_interval_s=every * FRAME_S, time_constant_s=time_constant_s,
                        flag_at=flag_at)
    return {"rows": t["rows"], "hours": t["hours"],
            "collisions": t["operating_points"][0]["collisions"],
            "operating_points": [{k: p[k] for k in ("budget_per_hour", "threshold", "warned", "warned_1s",
                                                    "share_warned_1s", "false_onsets_per_hour", "mean_lead_s")}
                                 for p in t["operating_points"]],
            "mean_share_warned_1s": _summary(t["operating_points"])}


def _ranking(rows: Any, mask: np.ndarray) -> dict[str, Any]:
    """Is the risk worse where the signal says uncertain? The DPM's AUROC and Brier score on the rows
    of ``mask`` against "a collision follows within the horizon" (the rows' truth)."""
    from sklearn.metrics import roc_auc_score

    from risk_plugin.plugin.risklog import HORIZON_S

    p = rows.column("p_mean").to_numpy(zero_copy_only=False).astype(np.float64)[mask]
    ttc = rows.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(np.float64)[mask]
    y = np.nan_to_num(ttc, nan=np.inf) <= HORIZON_S
    return {"rows": int(mask.sum()), "positives": int(y.sum()),
            "auroc": float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else None,
            "brier": float(np.mean((p - y) ** 2)) if len(y) else None,
            "mean_p": float(p.mean()) if len(p) else None, "positive_share": float(y.mean()) if len(y) else None}


def _ttc_alone(rows: Any, *, every: int) -> dict[str, Any]:
    from risk_plugin.judge.decision import warning_outcome
    from risk_plugin.plugin.risklog import FlagTimeline

    hours = max(rows.num_rows * every * FRAME_S / 3600.0, 1e-12)
    flags = rows.column("ttc_flag").to_numpy(zero_copy_only=False).astype(bool)
    o = warning_outcome(FlagTimeline.of(rows), flags, hours)
    return {k: o[k] for k in ("collisions", "warned", "warned_1s", "share_warned_1s", "false_onsets_per_hour",
                              "mean_lead_s")}


def held_uncertain(rows: Any, uncertain: np.ndarray, hold_s: float) -> np.ndarray:
    """Per row, is its vehicle on the fallback: an uncertain window now or within the last ``hold_s``
    seconds of that vehicle's windows (``run --fallback ttc --fallback-hold``; the served rule,
    :func:`~risk_plugin.plugin.listener.unfamiliar_until`, applied to the rows in time order)."""
    from risk_plugin.plugin.listener import unfamiliar_until

    vids = rows.column("vehicle_id").to_pylist()
    times = rows.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
    out = np.zeros(len(vids), dtype=bool)
    until: dict[str, float] = {}
    for i in np.lexsort((times, np.asarray(vids, dtype=object).astype(str))):
        v = vids[i]
        out[i], until[v] = unfamiliar_until(until.get(v, -math.inf), float(times[i]),
                                            1.0 if uncertain[i] else 0.0, hold_s)
    return out


def judge_uncertainty(familiar: str | Path, unfamiliar: dict[str, str | Path], *, familiarity: Any = None,
                      truth: str = "rule", signals: Sequence[str] = SIGNALS, log: Any = None,
                      fallback_hold_s: float | None = None, score: str = "served",
                      trained_vclasses: Sequence[str] = ("passenger",)) -> dict[str, Any]:
    """See the module docstring: per kind and signal the detector's AUROC (and the share of unfamiliar /
    familiar windows above the cutoff), and what the kind does to the risk (:func:`risk_on`); pooled,
    the guard and the fallback. ``trained_vclasses``: the model's (:func:`unfamiliar_rows`)."""
    import pyarrow as pa

    from risk_plugin.judge.decision import truth_rows

    say = log or (lambda m: None)
    if not unfamiliar:
        raise UserError("--unfamiliar names no kind=DIR")
    if score not in SCORES:
        raise UserError(f"unknown --score {score!r}: one of {', '.join(SCORES)}")
    cutoffs: dict[str, float] = {"ood": 1.0, "mode": 0.5}
    if familiarity is not None:
        q = familiarity.block.get("quantile")
        cutoffs.update(familiarity.block.get("signal_cutoffs") or {})
        for name, kind in (("ood_fused", "fused"), ("ood_image", "image"), ("ood_sensors", "sensors"),
                           ("ood_hidden", "hidden")):
            cutoffs[name] = 1.0 if familiarity.has(kind) else math.nan
        cutoffs["ood_domain"] = 1.0 if familiarity.domain is not None else math.nan
    else:
        q = None
    say(f"uncertainty: familiar {familiar}")
    fam_rows, fam_report = eval_rows(familiar, familiarity, label="familiar")
    every = int(fam_report["config"]["plugin"]["every"])
    tau = float(fam_report["config"]["plugin"].get("flag_time_constant_s") or 0.0)
    from risk_plugin.plugin.config import PluginConfig

    hold = PluginConfig().fallback_hold_s if fallback_hold_s is None else float(fallback_hold_s)
    # the familiar windows' risk, judged as each kind's below (the DPM's p_mean and its flag's time
    # constant; the served switch further down sets tau for the pooled guard only)
    familiar_risk = risk_on(fam_rows, truth=truth, every=every, time_constant_s=tau)
    kinds: dict[str, Any] = {}
    pooled = [fam_rows]
    for kind, d in unfamiliar.items():
        say(f"uncertainty: {kind} {d}")
        rows, report = eval_rows(d, familiarity, label=f"kind={kind}")
        if int(report["config"]["plugin"]["every"]) != every:
            raise UserError(f"{d} predicts every {report['config']['plugin']['every']} frames, {familiar} every "
                            f"{every}: judge runs made alike")
        pooled.append(rows)
        odd = unfamiliar_rows(rows, report, trained_vclasses)
        per_signal = {}
        for s in signals:
            a, b = signal_values(fam_rows, s), signal_values(odd, s)
            c = cutoffs.get(s, math.nan)
            per_signal[s] = {"auroc": _auroc(a, b),
                             "mean_familiar": float(np.nanmean(a)) if np.isfinite(a).any() else None,
                             "mean_unfamiliar": float(np.nanmean(b)) if np.isfinite(b).any() else None,
                             "unfamiliar_above_cutoff": float(np.mean(b[np.isfinite(b)] >= c))
                             if np.isfinite(c) and np.isfinite(b).any() else None,
                             "familiar_above_cutoff": float(np.mean(a[np.isfinite(a)] >= c))
                             if np.isfinite(c) and np.isfinite(a).any() else None}
        kinds[kind] = {"dir": str(d), "rows": odd.num_rows, "signals": per_signal,
                       "risk": risk_on(odd, truth=truth, every=every, time_constant_s=tau) if odd.num_rows else None}
    everything = truth_rows(pa.concat_tables(pooled, promote_options="default"), truth)
    warned = everything.column("warn_score").to_numpy(zero_copy_only=False).astype(np.float64)
    if score == "served" and np.isfinite(warned).all() and len(warned):
        # the model's warning head decides what is served: judge its score and flag, not p_mean's
        everything = everything.set_column(everything.column_names.index("p_mean"), "p_mean", pa.array(warned))
        everything = everything.set_column(everything.column_names.index("flagged"), "flagged",
                                           everything.column("warn_flagged"))
        judged, tau = "warning", 0.0
    else:
        judged = "dpm"
    guard: dict[str, Any] = {"all": _tradeoff(everything, every=every, time_constant_s=tau),
                             "ttc_alone": _ttc_alone(everything, every=every)}
    for s in signals:
        c = cutoffs.get(s, math.nan)
        v = signal_values(everything, s)
        if not (np.isfinite(c) and np.isfinite(v).any()):
            continue
        certain = np.isfinite(v) & (v < c)
        entry = {"cutoff": c, "share_uncertain": float(1.0 - certain.mean()),
                 "certain": _tradeoff(everything.filter(pa.array(certain)), every=every, time_constant_s=tau)}
        ttc_flag = everything.column("ttc_flag").to_numpy(zero_copy_only=False).astype(bool)
        on_ttc = held_uncertain(everything, ~certain, hold)
        entry["fallback_ttc"] = _tradeoff(everything, every=every, time_constant_s=tau,
                                          flag_at=lambda score, t, on_ttc=on_ttc, ttc=ttc_flag:
                                          np.where(on_ttc, ttc, score >= t))
        entry["fallback_either"] = _tradeoff(everything, every=every, time_constant_s=tau,
                                             flag_at=lambda score, t, on_ttc=on_ttc, ttc=ttc_flag:
                                             (score >= t) | (on_ttc & ttc))
        entry["fallback_hold_s"] = hold
        entry["ranking"] = {"certain": _ranking(everything, certain), "uncertain": _ranking(everything, ~certain)}
        guard[s] = entry
    return {"familiar": str(familiar), "truth": truth, "score": judged, "quantile": q, "cutoffs": cutoffs, "every": every,
            "flag_time_constant_s": tau, "familiar_rows": fam_rows.num_rows,
            "familiar_risk": familiar_risk,
            "trained_vclasses": list(trained_vclasses), "kinds": kinds, "guard": guard,
            "targets": targets(kinds, guard)}


def risk_on(rows: Any, *, truth: str, every: int, time_constant_s: float) -> dict[str, Any]:
    """What the DPM's risk is worth on these windows alone (one kind's, or the familiar ones): its
    AUROC against "a collision follows within the horizon" and its warning trade-off. A guard can only
    help where a kind makes the risk worse than on the familiar windows; where it does not (a model
    that reads the road state through dark pictures), calling those windows uncertain removes good
    warnings with the bad."""
    from risk_plugin.judge.decision import truth_rows

    judged = truth_rows(rows, truth)
    ranking = _ranking(judged, np.ones(judged.num_rows, dtype=bool))
    t = _tradeoff(judged, every=every, time_constant_s=time_constant_s)
    pts = {p["budget_per_hour"]: p for p in t["operating_points"]}
    return {"rows": judged.num_rows, "hours": t["hours"], "collisions": t["collisions"], "auroc": ranking["auroc"],
            "warned_1s_within_10": pts[10]["warned_1s"] if 10 in pts else None,
            "mean_share_warned_1s": t["mean_share_warned_1s"]}


def targets(kinds: dict[str, Any], guard: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets per signal: AUROC >= 0.80 on every kind; the guarded trade-off strictly
    better than all windows'; the fallback at least as good as the better of the DPM and TTC."""
    out = {}
    base = guard["all"]["mean_share_warned_1s"]
    ttc = guard["ttc_alone"]
    for s in dict.fromkeys(s for k in kinds.values() for s in k["signals"]):
        aurocs = [k["signals"][s]["auroc"] for k in kinds.values()]
        g = guard.get(s)
        out[s] = {"min_auroc": min(aurocs) if all(a is not None for a in aurocs) else None,
                  "auroc_target_met": all(a is not None and a >= 0.80 for a in aurocs),
                  "guard_better": (g["certain"]["mean_share_warned_1s"] or 0.0) > (base or 0.0) if g else None}
        if g:
            fb = {p["budget_per_hour"]: p for p in g["fallback_ttc"]["operating_points"]}
            either = {p["budget_per_hour"]: p for p in g.get("fallback_either", {}).get("operating_points", [])}
            dp = {p["budget_per_hour"]: p for p in guard["all"]["operating_points"]}
            rate = ttc["false_onsets_per_hour"]
            at = [b for b in fb if b <= rate + 1e-9]  # the largest budget within TTC's own rate
            b0 = max(at) if at else None
            out[s]["fallback_at_ttc_rate"] = ({"budget_per_hour": b0, "fallback_warned_1s": fb[b0]["warned_1s"],
                                               "either_warned_1s": either[b0]["warned_1s"] if b0 in either else None,
                                               "dpm_warned_1s": dp[b0]["warned_1s"], "ttc_warned_1s": ttc["warned_1s"]}
                                              if b0 is not None else None)
    return out


# -- the report ------------------------------------------------------------------------------------------
def _f(v: Any, fmt: str = ".3f") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def uncertainty_markdown(res: dict[str, Any]) -> str:
    signals = sorted({s for k in res["kinds"].values() for s in k["signals"]}, key=lambda s: SIGNALS.index(s)
                     if s in SIGNALS else 99)
    lines = ["## Uncertainty: which signal says when not to trust the risk\n",
             f"Familiar windows: {res['familiar']} ({res['familiar_rows']} DPM windows). Detector: AUROC of each "
             f"signal, familiar against unfamiliar windows (higher = the signal is larger on the unfamiliar); in "
             f"brackets the share of unfamiliar / familiar windows at or above the signal's cutoff.\n",
             "| kind | windows | " + " | ".join(signals) + " |", "|---|---|" + "---|" * len(signals)]
    for kind, k in res["kinds"].items():
        cells = []
        for s in signals:
            e = k["signals"][s]
            share = (f" ({_f(e['unfamiliar_above_cutoff'], '.0%')} / {_f(e['familiar_above_cutoff'], '.0%')})"
                     if e["unfamiliar_above_cutoff"] is not None else "")
            cells.append(_f(e["auroc"]) + share)
        lines.append(f"| {kind} | {k['rows']} | " + " | ".join(cells) + " |")
    if "familiar_risk" in res:
        lines += ["", f"What each kind does to the risk, its windows alone ({res['truth']} collisions; the DPM's p_mean ranked "
                  "against a collision within 5 s, and collisions warned at least 1 s ahead within 10 false onsets per "
                  "equipped hour and on average over the budgets below). A guard can only help where a kind's risk is "
                  "worse than the familiar windows':", "",
                  "| windows of | rows | equipped h | collisions | AUROC | warned ≥ 1 s within 10 / h | mean share |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in [("familiar", res["familiar_risk"])] + [(k, v["risk"]) for k, v in res["kinds"].items()
                                                                if v.get("risk")]:
            lines.append(f"| {name} | {r['rows']} | {r['hours']:.2f} | {r['collisions']} | {_f(r['auroc'])} | "
                         f"{_f(r['warned_1s_within_10'], 'd')} | {_f(r['mean_share_warned_1s'], '.3f')} |")
    g = res["guard"]
    lines += ["", f"Guard and fallback, every window of the evaluations above, pooled ({res['truth']} collisions; share of the collisions "
              f"warned at least 1 s ahead at each false-onset budget per equipped hour; mean over budgets "
              f"{', '.join(map(str, SUMMARY_BUDGETS))}):", ""]
    budgets = [p["budget_per_hour"] for p in g["all"]["operating_points"] if p["budget_per_hour"] in (1, 3, 5, 10, 20)]
    lines += ["| windows | rows | collisions | " + " | ".join(f"≤{b:g}/h" for b in budgets) + " | mean |",
              "|---|---|---|" + "---|" * (len(budgets) + 1)]

    def row(name: str, t: dict[str, Any]) -> str:
        pts = {p["budget_per_hour"]: p for p in t["operating_points"]}
        return (f"| {name} | {t['rows']} | {t['collisions']} | "
                + " | ".join(f"{_f(pts[b]['share_warned_1s'], '.2f')} ({pts[b]['warned_1s']})" for b in budgets)
                + f" | {_f(t['mean_share_warned_1s'], '.3f')} |")

    lines.append(row("all (" + ("the warning head" if res.get("score") == "warning" else "DPM p_mean") + ")", g["all"]))
    for s in signals:
        if s in g:
            lines.append(row(f"{s} < {g[s]['cutoff']:.4g} ({g[s]['share_uncertain']:.1%} uncertain)", g[s]["certain"]))
    for s in signals:
        if s in g:
            lines.append(row(f"DPM, TTC where {s} ≥ cutoff (held {g[s].get('fallback_hold_s', 0):g} s)",
                             g[s]["fallback_ttc"]))
    for s in signals:
        if s in g and "fallback_either" in g[s]:
            lines.append(row(f"DPM, or TTC where {s} ≥ cutoff (held {g[s].get('fallback_hold_s', 0):g} s)",
                             g[s]["fallback_either"]))
    judged = "the warning head's score" if res.get("score") == "warning" else "the DPM's p_mean"
    lines += ["", f"Is the risk worse where the signal says uncertain? The AUROC of {judged} (and its Brier score; "
              "its mean against the share of windows a collision follows within 5 s) on the windows on either side of the cutoff:",
              "", "| signal | certain windows | AUROC | Brier | mean p / share | uncertain windows | AUROC | Brier | "
              "mean p / share |", "|---|---|---|---|---|---|---|---|---|"]
    for s in signals:
        if s in g and "ranking" in g[s]:
            c, u = g[s]["ranking"]["certain"], g[s]["ranking"]["uncertain"]
            lines.append(f"| {s} | {c['rows']} ({c['positives']} +) | {_f(c['auroc'])} | {_f(c['brier'], '.4f')} | "
                         f"{_f(c['mean_p'], '.4f')} / {_f(c['positive_share'], '.4f')} | {u['rows']} ({u['positives']} +) | "
                         f"{_f(u['auroc'])} | {_f(u['brier'], '.4f')} | {_f(u['mean_p'], '.4f')} / "
                         f"{_f(u['positive_share'], '.4f')} |")
    t = g["ttc_alone"]
    lines += ["", f"TTC alone as served: {t['warned_1s']} of {t['collisions']} collisions warned at least 1 s ahead "
              f"({_f(t['share_warned_1s'], '.2f')}) at {t['false_onsets_per_hour']:.1f} false onsets per equipped hour.",
              ""]
    for s in signals:
        tg = res["targets"].get(s)
        if tg is None:
            continue
        fb = tg.get("fallback_at_ttc_rate")
        lines.append(f"- {s}: lowest AUROC {_f(tg['min_auroc'])} (target ≥ 0.80: {'met' if tg['auroc_target_met'] else 'not met'})"
                     + (f"; guard {'better' if tg['guard_better'] else 'not better'} than all windows"
                        if tg["guard_better"] is not None else "")
                     + (f"; within TTC's false-onset rate (≤{fb['budget_per_hour']:g}/h) the fallback warns {fb['fallback_warned_1s']} "
                        f"≥1 s ahead" + (f" (the DPM or TTC there: {fb['either_warned_1s']})"
                                         if fb.get("either_warned_1s") is not None else "")
                        + f", the DPM {fb['dpm_warned_1s']}, TTC {fb['ttc_warned_1s']}" if fb else ""))
    return "\n".join(lines) + "\n"
