"""``risk-plugin warning-fit``: the warning head (:mod:`risk_plugin.model.warning`) fitted on the risk
logs of traffic-evaluations (runs without reaction), and the same head scored on other runs.

The fit reads, per net, the DPM's rows and SUMO's readings of the same vehicle at the same
prediction, builds each row's features in time order (as the plugin does), labels them by a
truth (:mod:`risk_plugin.sim.contacts`; vehicles whose only contacts the truth does not count are
left out) and trains the head for the event. Its threshold is the one that, on the same runs,
warns the most collisions at least ``lead_s`` ahead within ``budget`` false onsets per equipped
hour (ties: the fewest false onsets): in-sample, so judge it on other nets
(:func:`score_with_head` puts the head's rows into any risk log as method ``warning``).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError
from risk_plugin.model.warning import (
    MEASURES,
    WarningHead,
    base_row,
    event_targets,
    features_in_time,
    head_width,
    train_head,
)

DEFAULT_BUDGET_PER_HOUR = 10.0
DEFAULT_LEAD_S = 1.0
DEFAULT_TARGET_HORIZON_S = 3.0


def log_features(log: Any, sensors: Sequence[str] = ()) -> tuple[Any, np.ndarray]:
    """The DPM rows of one risk log and each row's warning-head features (their order), from the
    DPM's risk, the baselines' measures of the same vehicle and time (no reading: no encounter) and
    the sensor groups ``sensors`` the DPM row carries (``risk_plugin.sim.frames.SENSOR_GROUPS``)."""
    import pyarrow.compute as pc

    # imported here: the CLI's parser reads this module's defaults without loading the simulator's
    from risk_plugin.sim.frames import pressing, sensor_group_columns

    columns = sensor_group_columns(sensors)
    missing = [c for c in columns if c not in log.column_names]
    if missing:
        raise UserError(f"the risk log has no {missing[0]} column: a warning head reading the {', '.join(sensors)} "
                        f"sensor(s) is fitted on runs of a model that senses them, logged by this version")
    dpm = log.filter(pc.equal(log.column("method"), "dpm"))
    vids = dpm.column("vehicle_id").to_pylist()
    times = dpm.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
    at = {(v, round(float(t), 3)): i for i, (v, t) in enumerate(zip(vids, times, strict=True))}
    measures = np.full((len(vids), len(MEASURES)), np.nan)
    for j, (name, _) in enumerate(MEASURES):
        rows = log.filter(pc.equal(log.column("method"), name))
        if rows.num_rows == 0 or "measure" not in rows.column_names:
            raise UserError(f"the risk log has no {name} readings: the warning head reads SUMO's {', '.join(m for m, _ in MEASURES)} "
                            f"(run with the default --baselines)")
        values = rows.column("measure").to_numpy(zero_copy_only=False).astype(np.float64)
        for v, t, m in zip(rows.column("vehicle_id").to_pylist(), rows.column("time_s").to_pylist(), values, strict=True):
            i = at.get((v, round(float(t), 3)))
            if i is not None:
                measures[i, j] = m
    col = {c: dpm.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in ("p_mean", "p_q05", "p_q95", "p_std")}
    sensed = np.stack([dpm.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in columns], axis=1) \
        if columns else np.zeros((len(vids), 0))
    if not np.isfinite(sensed).all():
        raise UserError(f"the risk log's dpm rows lack {', '.join(sensors)} readings (NaN): logged by another model?")
    sensed = pressing(columns, sensed)
    base = np.stack([base_row(col["p_mean"][i], col["p_q05"][i], col["p_q95"][i], col["p_std"][i], measures[i],
                              sensed[i])
                     for i in range(len(vids))]) if vids else np.zeros((0, head_width(len(columns)) // 3), np.float32)
    return dpm, features_in_time(vids, times, base)


def eval_logs(evals: Sequence[str | Path]) -> list[tuple[str, Any]]:
    """(``<eval>/<net>``, risk log) of every net of each traffic-evaluation, in order."""
    from risk_plugin.judge.calibrate import read_eval_report
    from risk_plugin.plugin.risklog import read_log

    out = []
    for e in evals:
        e = Path(e)
        for net in read_eval_report(e)["nets"]:
            out.append((f"{e.name}/{net}", read_log(e / "runs" / f"{net}.parquet")))
    return out


def _truth_dpm(log: Any, truth: str, sensors: Sequence[str] = ()) -> tuple[Any, np.ndarray, np.ndarray]:
    """The DPM rows scored by ``truth`` (judge.decision.truth_rows), their features, and a keep mask."""
    import pyarrow.compute as pc

    from risk_plugin.judge.decision import truth_rows

    dpm, x = log_features(log, sensors)
    kept = truth_rows(log, truth)
    kept = kept.filter(pc.equal(kept.column("method"), "dpm"))
    keep_ids = set(kept.column("vehicle_id").to_pylist())
    mask = np.array([v in keep_ids for v in dpm.column("vehicle_id").to_pylist()], dtype=bool)
    return kept, x[mask], mask


def fit_warning_head(evals: Sequence[str | Path], *, truth: str = "rule", lead_s: float = DEFAULT_LEAD_S,
                     target_horizon_s: float = DEFAULT_TARGET_HORIZON_S, budget_per_hour: float = DEFAULT_BUDGET_PER_HOUR,
                     hidden: int = 32, epochs: int = 8, seed: int = 0, sensors: Sequence[str] = (),
                     log: Callable[[str], None] = lambda m: None) -> tuple[WarningHead, dict[str, Any]]:
    """The head fitted on every net of ``evals`` and its threshold (module docstring); with the
    in-sample operating point."""
    from risk_plugin.plugin.risklog import HORIZON_S
    from risk_plugin.sim.contacts import check_truth

    check_truth(truth)
    if not 0 <= lead_s < target_horizon_s <= HORIZON_S:
        raise UserError(f"need 0 <= --lead ({lead_s}) < --target-horizon ({target_horizon_s}) <= the horizon ({HORIZON_S} s)")
    if not budget_per_hour > 0:
        raise UserError(f"--budget must be > 0 false onsets per hour, got {budget_per_hour}")
    sensors = tuple(sensors)
    from risk_plugin.sim.frames import sensor_group_columns

    columns = sensor_group_columns(sensors)  # an unknown group: one line, before any log is read
    xs, ys, ws, scored = [], [], [], []
    for name, table in eval_logs(evals):
        kept, x, _ = _truth_dpm(table, truth, sensors)
        y, w = event_targets(kept.column("time_to_collision_s").to_numpy(zero_copy_only=False), lead_s=lead_s,
                             horizon_s=target_horizon_s)
        xs.append(x)
        ys.append(y)
        ws.append(w)
        scored.append((name, kept))
    if not xs:
        raise UserError("no nets in these evaluations")
    intervals = sorted({i for i in (_interval_or_none(named) for named in scored) if i is not None})
    if not intervals:
        raise UserError("cannot tell the prediction interval from these logs (no vehicle with two predictions)")
    if len(intervals) > 1:  # its change and running maximum are per prediction: one interval only
        raise UserError(f"these evaluations predicted at different intervals ({', '.join(f'{i:g} s' for i in intervals)}): "
                        "fit the warning head on runs of one --every")
    x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
    log(f"warning-fit: {len(x)} predictions of {len(scored)} nets, {int(y.sum())} of them {lead_s:g}-{target_horizon_s:g} s "
        f"before a {truth} collision")
    weights = train_head(x, y, w, hidden=hidden, epochs=epochs, seed=seed)
    head = WarningHead(weights["mean"], weights["std"], weights["w1"], weights["b1"], weights["w2"], float(weights["b2"][0]),
                       threshold=1.0, block={"sensors": list(sensors), "sensor_columns": list(columns)})
    scores = [head.score(xi) for xi in xs]
    point = choose_threshold(scored, scores, lead_s=lead_s, budget_per_hour=budget_per_hour,
                             eval_interval_s=intervals[0])
    head.threshold = point["threshold"]
    head.block = {"eval_interval_s": intervals[0], "truth": truth, "lead_s": lead_s, "target_horizon_s": target_horizon_s, "budget_per_hour": budget_per_hour,
                  "sensors": list(sensors), "sensor_columns": list(columns), "hidden": hidden, "epochs": epochs, "seed": seed, "rows": int(len(x)), "nets": len(scored),
                  "fitted_on": [str(e) for e in evals], "in_sample": point}
    return head, point


def choose_threshold(scored: Sequence[tuple[str, Any]], scores: Sequence[np.ndarray], *, lead_s: float,
                     budget_per_hour: float, eval_interval_s: float | None = None) -> dict[str, Any]:
    """The threshold on ``scores`` (one array per table of ``scored``) that warns the most collisions at
    least ``lead_s`` ahead within ``budget_per_hour`` false onsets (ties: more warned, then fewer false onsets)."""
    from risk_plugin.judge.decision import thresholds_of, warning_outcome
    from risk_plugin.plugin.risklog import FlagTimeline

    vids, times, ttc = [], [], []
    for name, table in scored:
        vids += [f"{name}:{v}" for v in table.column("vehicle_id").to_pylist()]
        times.append(table.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64))
        ttc.append(table.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(np.float64))
    timeline = FlagTimeline(vids, np.concatenate(times), np.concatenate(ttc))
    s = np.concatenate(scores)
    interval = eval_interval_s if eval_interval_s is not None else _interval(scored)
    hours = max(len(s) * interval / 3600.0, 1e-12)
    best = None
    for t in thresholds_of(s):
        flag = s >= t
        o = warning_outcome(timeline, flag, hours)
        if o["false_onsets_per_hour"] > budget_per_hour + 1e-9:
            continue
        in_time = int((timeline.leads_s(flag) >= lead_s - 1e-9).sum())
        key = (in_time, o["warned"], -o["false_onsets_per_hour"])
        if best is None or key > best[0]:
            best = (key, {"threshold": float(t), "warned_in_time": in_time, **o})
    if best is None:
        raise UserError(f"no threshold keeps within {budget_per_hour:g} false onsets per hour on these runs")
    return best[1]


def _interval(scored: Sequence[tuple[str, Any]]) -> float:
    """The prediction interval of the logs (the smallest step between one vehicle's rows)."""
    for _, table in scored:
        vids = np.asarray(table.column("vehicle_id").to_pylist(), dtype=object)
        t = table.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
        order = np.lexsort((t, vids.astype(str)))
        same = vids[order][1:] == vids[order][:-1]
        steps = np.diff(t[order])[same]
        steps = steps[steps > 1e-9]
        if len(steps):
            return float(np.round(steps.min(), 3))
    raise UserError("cannot tell the prediction interval from these logs (no vehicle with two predictions)")


def _interval_or_none(named: tuple[str, Any]) -> float | None:
    try:
        return _interval([named])
    except UserError:  # a net where no vehicle was predicted twice says nothing of the interval
        return None


def score_with_head(log: Any, head: WarningHead) -> Any:
    """``log`` with the head's rows added as method ``warning`` (``p_mean`` the score, ``flagged`` at
    its threshold), what the plugin logs when it serves the head."""
    import pyarrow as pa
    import pyarrow.compute as pc

    # a run that served the head logged its rows already: they are replaced, not doubled
    log = log.filter(pc.not_equal(log.column("method"), "warning"))
    dpm, x = log_features(log, head.sensors)
    score = head.score(x).astype(np.float32)
    cols = {}
    for name in log.column_names:
        c = dpm.column(name)
        if name == "method":
            c = pa.array(["warning"] * dpm.num_rows, pa.string())
        elif name in ("p_mean", "p_q05", "p_q95"):
            c = pa.array(score, c.type)
        elif name == "p_std":
            c = pa.array(np.zeros(dpm.num_rows, np.float32), c.type)
        elif name == "flagged":
            c = pa.array(score >= head.threshold, pa.bool_())
        elif name == "measure":
            c = pa.array(np.full(dpm.num_rows, np.nan), c.type)
        cols[name] = c
    return pa.concat_tables([log, pa.table(cols, schema=log.schema)])


def judge_head(evals: Sequence[str | Path], head: WarningHead, *, truths: Sequence[str] = ("rule", "sumo")) -> dict[str, Any]:
    """The decision (:func:`risk_plugin.judge.decision.decision_table`) of the DPM, SUMO's TTC and the
    head on every net of ``evals`` (runs the head never saw), scored offline exactly as served."""
    tables = [_judged_rows(name, score_with_head(log, head)) for name, log in eval_logs(evals)]
    if not tables:
        raise UserError("no nets to judge the warning head on")
    return _judged(tables, evals, truths)


def require_folds(evals: Sequence[str | Path]) -> None:
    """Cross-validation needs two evaluations or more: one line otherwise."""
    if len(evals) < 2:
        raise UserError("--cv needs at least two --evals: each is judged by a head fitted on the others")


def cross_validate(evals: Sequence[str | Path], *, truths: Sequence[str] = ("rule", "sumo"),
                   log: Callable[[str], None] = lambda m: None, **fit: Any) -> dict[str, Any]:
    """Each evaluation of ``evals`` judged by a head fitted (with ``fit``, threshold and all) on the
    others, the folds pooled into one decision: the head's out-of-sample figures, as served, from the
    runs the fit has (which sensors to read, how long a horizon, is chosen here, not on the nets that judge)."""
    require_folds(evals)
    tables = []
    for held in evals:
        head, _ = fit_warning_head([e for e in evals if e != held], **fit)
        tables += [_judged_rows(name, score_with_head(t, head)) for name, t in eval_logs([held])]
        log(f"warning-fit --cv: {held} judged by the head of the other {len(evals) - 1} (threshold {head.threshold:.4g})")
    return {**_judged(tables, evals, truths), "folds": len(evals)}


def _judged_rows(name: str, table: Any) -> Any:
    """A net's log with the head's rows, its vehicles named by the net (they are pooled with others')."""
    import pyarrow as pa

    table = table.set_column(table.column_names.index("vehicle_id"), "vehicle_id",
                             pa.array([f"{name}:{v}" for v in table.column("vehicle_id").to_pylist()], pa.string()))
    return table.select([c for c in table.column_names if c in _JUDGED_COLUMNS])


def _judged(tables: list[Any], evals: Sequence[str | Path], truths: Sequence[str]) -> dict[str, Any]:
    import pyarrow as pa

    from risk_plugin.judge.decision import decision_table, strip_curves

    table = pa.concat_tables(tables, promote_options="default")
    interval = _interval([("all", table.filter(pa.compute.equal(table.column("method"), "dpm")))])
    out = {"evals": [str(e) for e in evals], "nets": len(tables), "eval_interval_s": interval, "decisions": {}}
    for truth in truths:
        d = decision_table(table, eval_interval_s=interval, truth=truth, methods=("dpm", "ttc", "warning"))
        out["decisions"][truth] = strip_curves(d)
        out["decisions"][truth]["calm_flagged_share"] = _calm_shares(table, truth)
    return out


_JUDGED_COLUMNS = ("time_s", "vehicle_id", "method", "p_mean", "p_std", "p_q05", "p_q95", "mode", "flagged", "n_samples",
                   "latency_ms", "measure", "collided_later", "time_to_collision_s", "time_to_rule_collision_s",
                   "time_to_sumo_collision_s")


def _calm_shares(table: Any, truth: str) -> dict[str, float]:
    """Calm frames flagged as served, per method (each as logged; the warning's rows are flagged at its threshold)."""
    import pyarrow.compute as pc

    from risk_plugin.judge.decision import truth_rows
    from risk_plugin.plugin.risklog import FlagTimeline

    scored = truth_rows(table, truth)
    out = {}
    for method in ("dpm", "ttc", "warning"):
        rows = scored.filter(pc.equal(scored.column("method"), method))
        if rows.num_rows == 0:
            continue
        tl = FlagTimeline.of(rows)
        flags = tl.sorted_flags(rows.column("flagged").to_numpy(zero_copy_only=False).astype(bool))
        out[method] = float(flags[tl.calm].mean()) if tl.calm.any() else 0.0
    return out


def judge_markdown(res: dict[str, Any]) -> str:
    from risk_plugin.judge.decision import decision_markdown

    if "folds" in res:
        lead = (f"Cross-validated on the {res['nets']} nets of the fit's {res['folds']} evaluations: each judged by a "
                f"head fitted (threshold and all) on the other {res['folds'] - 1}, the folds pooled; scored offline "
                f"from their risk logs exactly as the plugin serves it.")
    else:
        lead = (f"The warning head judged on {res['nets']} nets it was not fitted on ({', '.join(res['evals'])}); "
                f"scored offline from their risk logs exactly as the plugin serves it.")
    parts = [lead, ""]
    for truth, d in res["decisions"].items():
        calm = ", ".join(f"{m} {100 * v:.2f} %" for m, v in d["calm_flagged_share"].items())
        parts += [decision_markdown(d), f"Calm frames flagged as served ({truth}): {calm}.", ""]
    return "\n".join(parts)


def write_warning_model(model_dir: str | Path | None, evals: Sequence[str | Path], out: str | Path, *, command: str,
                        log: Callable[[str], None] = lambda m: None, **fit: Any) -> WarningHead:
    """A copy of the model in ``model_dir`` (or the shipped one) with the head fitted on ``evals`` (its
    weights, calibration and familiarity unchanged); the card gets the fit's section."""
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.model import checkpoint
    from risk_plugin.model.shipped import resolve_model_dir

    src = resolve_model_dir(str(model_dir) if model_dir is not None else None)
    out = check_output_dir(out, what="--out")
    if out.resolve() == src.resolve():
        raise UserError(f"--out {out} is the model itself; write the fitted copy elsewhere")
    from risk_plugin.judge.calibrate import read_eval_report

    sha = checkpoint.weights_sha256(src)
    for e in evals:
        judged = read_eval_report(e)["model_weights_sha256"]
        if judged != sha:
            raise UserError(f"{e} ran other weights than {src}: the head reads this model's risk, fit it on its own runs")
    head, _ = fit_warning_head(evals, log=log, **fit)
    model, meta = checkpoint.load(src)
    head.block = {**head.block, "command": command, "calibration": {"scale": model.calibration.scale,
                                                                   "bias": model.calibration.bias}}
    model.warning = head
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    from risk_plugin.judge.traffic_eval import FRAME_S

    # served by default at the interval it was fitted at (model.json serving.every)
    keep["serving"] = {**(meta.get("serving") or {}), "every": int(round(head.block["eval_interval_s"] / FRAME_S))}
    checkpoint.save(out, model, keep, calibration_provenance={k: v for k, v in (meta.get("calibration") or {}).items()
                                                              if k not in ("scale", "bias")} or None)
    for name in (checkpoint.SPLIT, checkpoint.CARD):
        if (src / name).is_file():
            atomic_write_text(out / name, (src / name).read_text())
    return head
