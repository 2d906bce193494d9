"""``risk-plugin report``: the scores of a risk log, the results table of a sweep folder, their figures.

The results table of a traffic sweep (:func:`results_table`) has one line per (sumocfg, demand
scale, equipped share, flag threshold, variant), summed over the seeds:

* ``runs``; ``equipped``: vehicles evaluated; ``collisions``: equipped vehicles in a collision (the
  plugin's ground truth: SUMO's collision list or the box check);
* ``collisions_avoided``: collisions of the ``none`` run of the same (sumocfg, seed, scale, share)
  minus this run's (negative: the reaction caused more); ``brakes``: vehicles braked by the
  reaction; ``false_brakes``: braked vehicles that did not collide in that ``none`` run (both None
  for ``none`` itself or without a ``none`` run);
* per method (``dpm``, ``ttc``): ``warned_*`` collisions flagged within the horizon before them,
  ``lead_*_s`` their mean lead time (pooled over the warned collisions), ``ap_*`` / ``auroc_*``
  (the mean over the runs where they are defined), ``false_flags_per_h_*`` (flags not followed by
  a collision, per equipped-vehicle hour, pooled); the DPM's flag columns of a ``none`` or ``ttc``
  line are at the line's threshold (recomputed from the log: those runs do not depend on it);
* ``rtf``: simulated over wall-clock seconds, pooled.

Figures (:mod:`risk_plugin.judge.figures`): ``tradeoff.png``, the share of collisions
warned against false flags per equipped-vehicle hour as the threshold moves, recomputed from the
risk logs of the ``none`` runs (for the DPM over thresholds on ``p_mean``; for the TTC over TTC
thresholds in seconds, read back from the logged score ``1 - ttc / (2 * threshold)``, or over the
score where the log does not follow that encoding); ``collisions_by_variant.png``.
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from risk_plugin.errors import UserError
from risk_plugin.judge.sweep_tables import markdown, summary_table
from risk_plugin.plugin.risklog import HORIZON_S
from risk_plugin.plugin.sweep import (
    FRAME_PERIOD_S,
    VARIANTS,
    SweepConfig,
    TrafficSweepConfig,
    key_of,
    method_scores,
    read_rows,
    traffic_key,
)

METHODS = ("dpm", "ttc")
TABLE_COLUMNS = (
    "sumocfg", "scale", "equip_probability", "flag_threshold", "variant", "runs", "equipped", "collisions",
    "collisions_avoided", "brakes", "false_brakes", "warned_dpm", "warned_ttc", "lead_dpm_s", "lead_ttc_s",
    "ap_dpm", "ap_ttc", "auroc_dpm", "auroc_ttc", "false_flags_per_h_dpm", "false_flags_per_h_ttc", "rtf")
HEADERS = {
    "equip_probability": "equipped share", "flag_threshold": "threshold", "collisions_avoided": "avoided",
    "false_brakes": "false brakes", "warned_dpm": "warned dpm", "warned_ttc": "warned ttc",
    "lead_dpm_s": "lead dpm s", "lead_ttc_s": "lead ttc s", "ap_dpm": "AP dpm", "ap_ttc": "AP ttc",
    "auroc_dpm": "AUROC dpm", "auroc_ttc": "AUROC ttc", "false_flags_per_h_dpm": "false flags/h dpm",
    "false_flags_per_h_ttc": "false flags/h ttc", "rtf": "RTF"}
DIGITS = {"lead": 3, "ap": 4, "auroc": 4, "false": 2, "rtf": 3}
LOG_COLUMNS = ("time_s", "vehicle_id", "method", "p_mean", "flagged", "time_to_collision_s")
DPM_GRID = tuple(round(0.05 * i, 2) for i in range(1, 20))  # 0.05 .. 0.95
TTC_GRID = tuple(round(0.1 * i, 1) for i in range(1, 20))  # TTC thresholds as multiples of the logged one


# -- the results table of a traffic sweep --------------------------------------------------------
def _round(name: str, value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(value, DIGITS[name.split("_")[0]])


def _method_columns(scores: list[dict[str, Any] | None], method: str) -> dict[str, Any]:
    got = [s for s in scores if s is not None]
    out: dict[str, Any] = {f"warned_{method}": None, f"lead_{method}_s": None, f"ap_{method}": None,
                           f"auroc_{method}": None, f"false_flags_per_h_{method}": None}
    if not got:
        return out
    warned = sum(int(s["warned_collisions"]) for s in got)
    out[f"warned_{method}"] = warned
    leads = [(s["mean_lead_time_s"], s["warned_collisions"]) for s in got
             if s["warned_collisions"] and s["mean_lead_time_s"] is not None]
    if leads:
        out[f"lead_{method}_s"] = _round("lead", sum(t * n for t, n in leads) / sum(n for _, n in leads))
    for name, key in (("ap", "average_precision"), ("auroc", "auroc")):
        values = [s[key] for s in got if s[key] is not None]
        out[f"{name}_{method}"] = _round(name, sum(values) / len(values)) if values else None
    rows = sum(int(s["rows"]) for s in got)
    if rows:  # every run has the same evaluation interval: hours are proportional to rows
        out[f"false_flags_per_h_{method}"] = _round(
            "false", sum(s["false_flags_per_hour"] * s["rows"] for s in got) / rows)
    return out


def _dpm_scores(row: dict[str, Any], threshold: float) -> dict[str, Any] | None:
    return (row.get("dpm_by_threshold") or {}).get(repr(float(threshold)))


def results_table(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The one results table of a traffic sweep (see the module docstring), from its rows."""
    rows = list(rows)
    by_key = {traffic_key(r): r for r in rows}

    def base(r: dict[str, Any]) -> dict[str, Any] | None:
        return by_key.get(traffic_key({**r, "variant": "none", "flag_threshold": None}))

    thresholds: set[float] = set()
    buckets: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        if r["flag_threshold"] is not None:
            thresholds.add(float(r["flag_threshold"]))
        thresholds.update(float(t) for t in r.get("dpm_by_threshold") or {})
        buckets.setdefault((r["sumocfg"], r["scale"], r["equip_probability"], r["variant"], r["flag_threshold"]),
                           []).append(r)
    table = []
    for s in dict.fromkeys(r["sumocfg"] for r in rows):
        for x in sorted({r["scale"] for r in rows if r["sumocfg"] == s}):
            for p in sorted({r["equip_probability"] for r in rows if r["sumocfg"] == s}):
                for t in sorted(thresholds):
                    for v in VARIANTS:
                        group = buckets.get((s, x, p, v, t if v == "dpm" else None), [])
                        if group:
                            table.append(_line(group, base, s=s, scale=x, equip=p, threshold=t, variant=v))
    return table


def _line(group: list[dict[str, Any]], base: Any, *, s: str, scale: float, equip: float, threshold: float,
          variant: str) -> dict[str, Any]:
    line: dict[str, Any] = {"sumocfg": s, "scale": scale, "equip_probability": equip, "flag_threshold": threshold,
                            "variant": variant, "runs": len(group), "equipped": sum(r["equipped"] for r in group),
                            "collisions": sum(len(r["collisions"]) for r in group)}
    pairs = [(r, base(r)) for r in group] if variant != "none" else []
    pairs = [(r, b) for r, b in pairs if b is not None]
    line["collisions_avoided"] = (sum(len(b["collisions"]) - len(r["collisions"]) for r, b in pairs)
                                  if pairs else None)
    line["brakes"] = sum(len(r["brakes"]) for r in group)
    line["false_brakes"] = (sum(len(set(r["brakes"]) - set(b["collisions"])) for r, b in pairs)
                            if pairs else None)
    line.update(_method_columns([_dpm_scores(r, threshold) for r in group], "dpm"))
    line.update(_method_columns([(r.get("scores") or {}).get("ttc") for r in group], "ttc"))
    wall = sum(r["wall_s"] for r in group)
    line["rtf"] = _round("rtf", sum(r["simulated_s"] for r in group) / wall) if wall > 0 else None
    return {c: line[c] for c in TABLE_COLUMNS}


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def results_markdown(table: Sequence[dict[str, Any]]) -> str:
    cols = [c for c in TABLE_COLUMNS if any(t.get(c) is not None for t in table) or c in TABLE_COLUMNS[:6]]
    lines = ["| " + " | ".join(HEADERS.get(c, c) for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_cell(t.get(c)) for c in cols) + " |" for t in table]
    return "\n".join(lines)


# -- risk logs -----------------------------------------------------------------------------------
def load_log(path: str | Path) -> Any:
    """A finished risk log, or one line saying why ``path`` is not one."""
    from risk_plugin.plugin.risklog import read_log

    path = Path(path)
    try:
        table = read_log(path)
    except FileNotFoundError:
        raise UserError(f"risk log {path} not found") from None
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path} is not a readable risk log ({first})") from None
    missing = [c for c in LOG_COLUMNS if c not in table.column_names]
    if missing:
        raise UserError(f"{path} is not a finished risk log: no column(s) {', '.join(missing)}")
    return table


def eval_interval_s(table: Any) -> float:
    """The log's evaluation interval (``--every`` frames of 0.05 s): the shortest gap between two
    rows of one vehicle and method, in whole frames."""
    import numpy as np

    t = table.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64)
    if len(t) < 2:
        return FRAME_PERIOD_S
    _, vehicle = np.unique(np.asarray(table.column("vehicle_id").to_pylist(), dtype=object).astype(str),
                           return_inverse=True)
    _, method = np.unique(np.asarray(table.column("method").to_pylist(), dtype=object).astype(str),
                          return_inverse=True)
    order = np.lexsort((t, vehicle, method))
    same = (vehicle[order][1:] == vehicle[order][:-1]) & (method[order][1:] == method[order][:-1])
    gaps = np.diff(t[order])[same]
    gaps = gaps[gaps > 1e-6]
    if not len(gaps):
        return FRAME_PERIOD_S
    return FRAME_PERIOD_S * max(1, round(float(gaps.min()) / FRAME_PERIOD_S))


def ttc_encoded(table: Any) -> bool:
    """Does the log's TTC score follow ``1 - ttc / (2 * threshold)`` (flagged exactly when the score
    is >= 0.5, up to float32 rounding)? Then TTC thresholds in seconds can be read back from it."""
    import numpy as np
    import pyarrow.compute as pc

    rows = table.filter(pc.equal(table.column("method"), "ttc"))
    if rows.num_rows == 0:
        return False
    s = rows.column("p_mean").to_numpy(zero_copy_only=False).astype(np.float64)
    f = rows.column("flagged").to_numpy(zero_copy_only=False).astype(bool)
    clear = np.abs(s - 0.5) > 1e-6
    return bool(np.all((s >= 0.5)[clear] == f[clear]) and np.all((s >= 0) & (s <= 1)))


def _pooled(scores: list[tuple[dict[str, Any] | None, float]], threshold: float | None,
            marked: bool) -> dict[str, Any]:
    warned = collisions = 0
    false_flags = hours = 0.0
    for s, eval_s in scores:
        if s is None:
            continue
        h = s["rows"] * eval_s / 3600.0
        warned += s["warned_collisions"]
        collisions += s["collisions"]
        false_flags += s["false_flags_per_hour"] * h
        hours += h
    return {"threshold": threshold, "warned": warned, "collisions": collisions,
            "share_warned": warned / collisions if collisions else None,
            "false_flags": round(false_flags), "hours": hours,
            "false_flags_per_h": false_flags / hours if hours > 0 else None, "marked": marked}


def tradeoff(logs: Sequence[tuple[Any, float]], *, dpm_marked: Sequence[float] = (),
             ttc_threshold_s: float | None = None) -> dict[str, dict[str, Any]]:
    """The warning trade-off pooled over ``logs`` ((table, evaluation interval) pairs): per method,
    one point per threshold (warned collisions, their share, false flags per equipped-vehicle
    hour) and the point as logged. ``dpm_marked``: DPM thresholds to mark (the swept ones);
    ``ttc_threshold_s``: the SSM threshold the logs were written with (None: TTC over its score)."""
    curves: dict[str, dict[str, Any]] = {}
    present = {m for table, _ in logs for m in set(table.column("method").to_pylist())}
    if "dpm" in present:
        grid = sorted(set(DPM_GRID) | {float(t) for t in dpm_marked})
        curves["dpm"] = {"label": "DPM (threshold on p_mean)", "unit": "", "axis": "p_mean threshold",
                         "points": [_pooled([(method_scores(tb, "dpm", eval_interval_s=e,
                                                            flagged=lambda p, t=t: p >= t), e) for tb, e in logs],
                                            t, t in dpm_marked) for t in grid]}
    if "ttc" in present:
        encoded = ttc_threshold_s is not None and all(ttc_encoded(tb) for tb, _ in logs)
        points = []
        if encoded:
            assert ttc_threshold_s is not None
            for k in TTC_GRID:  # tau = k * threshold: ttc <= tau <=> score >= 1 - k / 2 (> 0 for k < 2)
                tau = round(k * ttc_threshold_s, 4)
                own = k == 1.0  # the logged flags themselves
                flag = None if own else (lambda s, c=1 - k / 2: s >= c)
                points.append(_pooled([(method_scores(tb, "ttc", eval_interval_s=e, flagged=flag), e)
                                       for tb, e in logs], tau, own))
            curves["ttc"] = {"label": "SUMO TTC (threshold in s)", "unit": " s", "axis": "TTC threshold (s)",
                             "points": points}
        else:
            for c in DPM_GRID:
                points.append(_pooled([(method_scores(tb, "ttc", eval_interval_s=e,
                                                      flagged=lambda s, c=c: s >= c), e) for tb, e in logs], c, False))
            curves["ttc"] = {"label": "SUMO TTC (threshold on its score)", "unit": "", "axis": "TTC score threshold",
                             "points": points}
    for method, curve in curves.items():
        curve["as_logged"] = _pooled([(method_scores(tb, method, eval_interval_s=e), e) for tb, e in logs],
                                     None, False)
    return curves


def resolve_truth(tables: Sequence[Any], truth: str | None) -> str:
    """``truth``, checked; None: ``rule`` when every table carries it, else ``any`` (older logs)."""
    from risk_plugin.plugin.risklog import TRUTH_TIME_COLUMNS
    from risk_plugin.sim.contacts import check_truth

    if truth is not None:
        return check_truth(truth)
    return "rule" if all(TRUTH_TIME_COLUMNS["rule"] in t.column_names for t in tables) else "any"


def pooled_logs(logs: Sequence[tuple[Any, float]]) -> tuple[Any, list[Any]]:
    """Several runs' risk logs as one table (vehicle ids are per run: qualified by the run when
    there are several), and the tables so qualified."""
    import pyarrow as pa

    tables = []
    for i, (t, _) in enumerate(logs):
        ids = t.column("vehicle_id").to_pylist() if len(logs) == 1 else [f"{i}/{v}" for v in t.column("vehicle_id").to_pylist()]
        tables.append(t.set_column(t.column_names.index("vehicle_id"), "vehicle_id", pa.array(ids, pa.string())))
    return pa.concat_tables(tables, promote_options="default"), tables


def decision_of(logs: Sequence[tuple[Any, float]], truth: str | None) -> dict[str, Any] | None:
    """The warning trade-off (judge/decision.py) pooled over ``logs`` ((table, evaluation interval)
    pairs of one interval), thresholds drawn on the logged p_mean and measures."""
    from risk_plugin.judge.decision import decision_table, strip_curves

    if not logs:
        return None
    table, tables = pooled_logs(logs)
    truth = resolve_truth(tables, truth)
    return strip_curves(decision_table(table, eval_interval_s=logs[0][1], truth=truth))


def brake_rule_report(folder: str | Path, *, truth: str | None = None, lead_s: float = 1.0,
                      false_brake_margin: float = 0.10) -> dict[str, Any]:
    """``risk-plugin brake-rule SWEEP``: the DPM brake rules a traffic sweep's runs without reaction
    support (:func:`risk_plugin.judge.decision.brake_candidates`), pooled over those runs."""
    from risk_plugin.judge.decision import brake_candidates, brake_candidates_markdown

    folder = Path(folder)
    if not lead_s >= 0:
        raise UserError(f"--lead must be >= 0 s, got {lead_s}")
    if not false_brake_margin >= 0:
        raise UserError(f"--false-brake-margin must be >= 0, got {false_brake_margin}")
    config, rows = read_sweep(folder)
    if not isinstance(config, TrafficSweepConfig):
        raise UserError(f"{folder} is a sweep of the built-in scenarios: brake-rule reads a --sumocfg sweep")
    paths = [p for r in rows if r["variant"] == "none" and (p := _log_path(folder, r)) is not None]
    if not paths:
        raise UserError(f"{folder} has no finished run without reaction (variant none) with its risk log")
    logs = [(load_log(p), FRAME_PERIOD_S * config.plugin.every) for p in paths]
    table, tables = pooled_logs(logs)
    truth = resolve_truth(tables, truth)
    result = brake_candidates(table, eval_interval_s=logs[0][1], truth=truth, lead_s=lead_s,
                              false_brake_margin=false_brake_margin)
    return {"folder": str(folder), "runs": len(paths), **result, "markdown": brake_candidates_markdown(result)}


def log_report(path: str | Path, *, out: str | Path | None = None, ttc_threshold_s: float | None = None,
               figures: bool = True, truth: str | None = None) -> dict[str, Any]:
    """One risk log: its per-method scores, its warning trade-off against ``truth`` (judge/decision.py)
    and its trade-off figure (``out``, default its folder)."""
    from risk_plugin.judge.decision import decision_markdown

    path = Path(path)
    table = load_log(path)
    eval_s = eval_interval_s(table)
    resolve_truth([table], truth)  # a truth the log does not carry is refused before any work
    scores = [s for m in sorted(set(table.column("method").to_pylist()))
              if (s := method_scores(table, m, eval_interval_s=eval_s)) is not None]
    equipped = len(set(table.column("vehicle_id").to_pylist()))
    decision = decision_of([(table, eval_s)], truth)
    result: dict[str, Any] = {"kind": "log", "log": str(path), "eval_interval_s": eval_s,
                              "equipped_vehicles": equipped, "scores": scores, "decision": decision,
                              "markdown": scores_markdown(scores) + "\n" + decision_markdown(decision),
                              "figures": []}
    if figures:
        from risk_plugin.judge.figures import tradeoff_figure

        curves = tradeoff([(table, eval_s)], ttc_threshold_s=ttc_threshold_s)
        result["tradeoff"] = curves
        target = Path(out) if out is not None else path.parent
        result["figures"].append(str(tradeoff_figure(
            curves, target / f"{path.stem}.tradeoff.png",
            title=f"{path.name}: warning trade-off ({equipped} equipped vehicles)")))
    return result


SCORE_COLUMNS = (("method", "method"), ("rows", "rows"), ("positives", "positives"), ("average_precision", "AP"),
                 ("auroc", "AUROC"), ("collisions", "collisions"), ("warned_collisions", "warned"),
                 ("mean_lead_time_s", "mean lead s"), ("false_flags_per_hour", "false flags/h"))


def scores_markdown(scores: Sequence[dict[str, Any]]) -> str:
    def cell(key: str, v: Any) -> str:
        if isinstance(v, float) and key != "method":
            return f"{v:.4g}" if key in ("average_precision", "auroc") else f"{v:.3g}"
        return _cell(v)

    lines = ["| " + " | ".join(h for _, h in SCORE_COLUMNS) + " |", "|" + "---|" * len(SCORE_COLUMNS)]
    lines += ["| " + " | ".join(cell(k, s.get(k)) for k, _ in SCORE_COLUMNS) + " |" for s in scores]
    return "\n".join(lines)


# -- sweep folders -------------------------------------------------------------------------------
def is_sweep_dir(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / "sweep.json").is_file()


def read_sweep(folder: str | Path) -> tuple[SweepConfig | TrafficSweepConfig, list[dict[str, Any]]]:
    """A sweep folder's config and its finished rows in grid order (nothing is written: a sweep
    may still be running into it)."""
    from risk_plugin.config import from_mapping

    folder = Path(folder)
    try:
        data = json.loads((folder / "sweep.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{folder / 'sweep.json'} is not a sweep configuration ({exc})") from None
    if not isinstance(data, dict):
        raise UserError(f"{folder / 'sweep.json'} is not a sweep configuration")
    cls = TrafficSweepConfig if "sumocfgs" in data else SweepConfig
    config = from_mapping(cls, data, where=str(folder / "sweep.json"))
    key = key_of(config)
    done, _ = read_rows(folder / "runs.jsonl", key)
    return config, [done[k] for k in dict.fromkeys(key(p) for p in config.grid()) if k in done]


def _log_path(folder: Path, row: dict[str, Any]) -> Path | None:
    log = row.get("log")
    if not log:
        return None
    for p in (folder / log, Path(log), folder / "logs" / Path(log).name):
        if p.is_file():
            return p
    return None


def rows_with_logs(folder: str | Path) -> list[dict[str, Any]]:
    """A sweep folder's finished rows (:func:`read_sweep`) that have their risk log, each row's ``log`` the
    log's resolved path: rows of several sweeps can then be judged together (:func:`closed_loop_table`)."""
    folder = Path(folder)
    return [dict(r, log=str(p)) for r in read_sweep(folder)[1] if (p := _log_path(folder, r)) is not None]


def truth_collisions(table: Any) -> dict[str, dict[str, float]]:
    """Each truth's colliders in a finished risk log: vehicle id -> collision time (the log's truth
    columns, read through :class:`~risk_plugin.plugin.risklog.FlagTimeline`; a log from before the
    truth rule has only ``any``)."""
    import numpy as np

    from risk_plugin.plugin.risklog import TRUTH_TIME_COLUMNS, FlagTimeline

    ids = table.column("vehicle_id").to_pylist()
    times = table.column("time_s").to_numpy(zero_copy_only=False)
    out: dict[str, dict[str, float]] = {}
    for truth, col in TRUTH_TIME_COLUMNS.items():
        if col in table.column_names:
            timeline = FlagTimeline(ids, times, table.column(col).to_numpy(zero_copy_only=False))
            out[truth] = {str(v): round(float(t), 3) for v, t in zip(timeline.vehicle_names, timeline.collision_time,
                                                                   strict=True) if np.isfinite(t)}
    return out


CLOSED_LOOP_COLUMNS = ("variant", "flag_threshold", "truth", "runs", "equipped_hours", "collisions",
                       "none_collisions", "collisions_avoided", "avoided_share", "brakes", "false_brakes",
                       "false_brakes_per_hour", "braked_colliders", "median_brake_lead_s")
# where each collision without reaction went (collider_outcomes), beside the collisions the brakes made
OUTCOME_COLUMNS = ("avoided_braked", "avoided_unbraked", "still_later", "still_unbraked", "still_braked_late",
                   "still_braked_early", "made_braked", "made_unbraked")
LATE_BRAKE_S = 1.0  # a brake less than this before the collision is late (the warning's "at least 1 s ahead")


def _brake_before(starts: Sequence[float], t: float, *, since: float) -> float | None:
    """The latest brake start in ``[since, t)``, or None."""
    got = [s for s in starts if since - 1e-9 <= s < t - 1e-9]
    return max(got) if got else None


def collider_outcomes(base: dict[str, float], here: dict[str, float], brake_starts: dict[str, Sequence[float]], *,
                      contacts: Sequence[dict[str, Any]] | None = None, late_s: float = LATE_BRAKE_S,
                      horizon_s: float = HORIZON_S) -> dict[str, Any]:
    """Where a braking run's collisions went, against the run without reaction of the same traffic.

    ``base`` / ``here``: colliders (vehicle id -> first collision time, one truth) without reaction and in
    the braking run; ``brake_starts``: each vehicle's brake starts in the braking run. A brake *for* a
    collision at time t starts within ``horizon_s`` (the warning's horizon) before t: an older one was for
    an earlier conflict and has been released. Every collider without reaction is one of

    * ``avoided_braked``: no collision here, braked for its collision without reaction;
    * ``avoided_unbraked``: no collision here, not braked for it (another vehicle's reaction moved it);
    * ``still_later``: collided here, but more than ``horizon_s`` after its collision without reaction: that
      one was avoided, and the vehicle met another conflict later (a brake released, the traffic moved on);
    * ``still_unbraked``: collided here, no brake for it before it collided here (not warned, or too late
      even for that);
    * ``still_braked_late``: braked less than ``late_s`` before its collision without reaction;
    * ``still_braked_early``: braked at least ``late_s`` before it and collided all the same (hit while
      stopping or stopped, or the collision only came later);

    and every collider here that had none without reaction, a collision the reaction *made*, is
    ``made_braked`` (it had braked for it: its brake put it there) or ``made_unbraked`` (it ran into, or was
    run into by, the traffic the brakes changed). So ``len(here) = still_* + made_*`` and the collisions
    avoided, ``len(base) - len(here) = avoided_* - made_*``.

    With the braking run's ``contacts`` (``vehicle_id``, ``other_id``, ``time_s``, ``kind``: the sweep row's)
    also ``made_kinds`` (contact kind -> made collisions: the kind of its contact at its collision time) and
    ``made_partner_braked`` (made collisions whose other vehicle had braked for it: run into while braking);
    both None without contacts."""
    out: dict[str, Any] = dict.fromkeys(OUTCOME_COLUMNS, 0)
    out["made_kinds"], out["made_partner_braked"] = ({}, 0) if contacts is not None else (None, None)
    at: dict[str, list[dict[str, Any]]] = {}
    for c in contacts or ():
        at.setdefault(str(c["vehicle_id"]), []).append(c)
    for vid, t0 in base.items():
        starts = brake_starts.get(vid, ())
        if vid not in here:
            braked = _brake_before(starts, t0, since=t0 - horizon_s) is not None
            out["avoided_braked" if braked else "avoided_unbraked"] += 1
            continue
        start = _brake_before(starts, here[vid], since=t0 - horizon_s)
        if here[vid] > t0 + horizon_s + 1e-9:
            out["still_later"] += 1
        elif start is None:
            out["still_unbraked"] += 1
        else:
            out["still_braked_late" if t0 - start < late_s - 1e-9 else "still_braked_early"] += 1
    for vid, t1 in here.items():
        if vid not in base:
            braked = _brake_before(brake_starts.get(vid, ()), t1, since=t1 - horizon_s) is not None
            out["made_braked" if braked else "made_unbraked"] += 1
            if contacts is not None and at.get(vid):
                contact = min(at[vid], key=lambda c: abs(float(c["time_s"]) - t1))
                out["made_kinds"][contact["kind"]] = out["made_kinds"].get(contact["kind"], 0) + 1
                other = str(contact["other_id"])
                out["made_partner_braked"] += _brake_before(brake_starts.get(other, ()), t1,
                                                            since=t1 - horizon_s) is not None
    return out


def brake_starts_of(row: dict[str, Any]) -> dict[str, list[float]]:
    """A sweep row's brake starts per vehicle: ``brake_starts``, or for a row written before it (only each
    vehicle's first brake, ``brakes``) that first brake alone."""
    starts = row.get("brake_starts")
    if isinstance(starts, dict):
        return {str(v): [float(t) for t in ts] for v, ts in starts.items()}
    return {str(v): [float(t)] for v, t in (row.get("brakes") or {}).items()}


def closed_loop_table(folder: Path, rows: list[dict[str, Any]], eval_interval_s: float) -> list[dict[str, Any]]:
    """The closed loop by truth, pooled over a traffic sweep's points and seeds: per reaction
    variant (and DPM threshold) and truth, the collisions, those avoided against the ``none`` run of
    the same point, brakes, false brakes (braked vehicles that did not collide, by that truth, without
    reaction) per equipped hour, and the median *brake lead*: for the braked vehicles that collided
    without reaction, how long before that collision the first brake came (a brake needs time); and
    where the collisions without reaction went (:func:`collider_outcomes`, ``OUTCOME_COLUMNS``: None
    without a ``none`` run; ``first_brakes_only`` where a row predates ``brake_starts``). A row's log is
    found relative to ``folder`` or at its own (absolute) path, so runs of several sweeps can be judged
    together."""
    import statistics

    from risk_plugin.sim.contacts import TRUTHS

    by_key = {traffic_key(r): r for r in rows}
    found: dict[str, tuple[dict[str, dict[str, float]], int]] = {}
    for r in rows:
        p = _log_path(folder, r)
        if p is None:
            continue
        tb = load_log(p)
        dpm_rows = sum(1 for m in tb.column("method").to_pylist() if m == "dpm")
        found[traffic_key(r)] = (truth_collisions(tb), dpm_rows)
    groups: dict[tuple[str, Any], list[dict[str, Any]]] = {}
    for r in rows:
        if traffic_key(r) in found:
            groups.setdefault((r["variant"], r["flag_threshold"]), []).append(r)
    order = {v: i for i, v in enumerate(VARIANTS)}
    table = []
    for (variant, threshold), group in sorted(groups.items(), key=lambda kv: (order[kv[0][0]], kv[0][1] or 0.0)):
        hours = sum(found[traffic_key(r)][1] for r in group) * eval_interval_s / 3600.0
        for truth in TRUTHS:
            if not all(truth in found[traffic_key(r)][0] for r in group):
                continue
            line: dict[str, Any] = {"variant": variant, "flag_threshold": threshold, "truth": truth, "runs": len(group),
                                    "equipped_hours": round(hours, 4),
                                    "collisions": sum(len(found[traffic_key(r)][0][truth]) for r in group)}
            pairs = []
            for r in group:
                b = by_key.get(traffic_key({**r, "variant": "none", "flag_threshold": None}))
                if variant != "none" and b is not None and traffic_key(b) in found:
                    pairs.append((r, found[traffic_key(b)][0][truth]))
            columns = (*CLOSED_LOOP_COLUMNS, *OUTCOME_COLUMNS, "made_kinds", "made_partner_braked", "first_brakes_only")
            line.update({k: None for k in columns if k not in line})
            if pairs:
                none_n = sum(len(base) for _, base in pairs)
                this_n = sum(len(found[traffic_key(r)][0][truth]) for r, _ in pairs)
                brakes = [(vid, float(t), base) for r, base in pairs for vid, t in (r.get("brakes") or {}).items()]
                leads = [base[vid] - t for vid, t, base in brakes if vid in base]
                false = sum(1 for vid, _, base in brakes if vid not in base)
                line.update({"none_collisions": none_n, "collisions_avoided": none_n - this_n,
                             "avoided_share": round((none_n - this_n) / none_n, 4) if none_n else None,
                             "brakes": len(brakes), "false_brakes": false,
                             "false_brakes_per_hour": round(false / hours, 2) if hours > 0 else None,
                             "braked_colliders": len(leads),
                             "median_brake_lead_s": round(statistics.median(leads), 3) if leads else None})
                outcomes: dict[str, Any] = dict.fromkeys(OUTCOME_COLUMNS, 0)
                known = all(isinstance(r.get("contacts"), list) for r, _ in pairs)  # rows before contacts: None
                kinds: dict[str, int] | None = {} if known else None
                partner_braked: int | None = 0 if known else None
                for r, base in pairs:
                    got = collider_outcomes(base, found[traffic_key(r)][0][truth], brake_starts_of(r),
                                            contacts=r.get("contacts") if known else None)
                    outcomes = {k: outcomes[k] + got[k] for k in OUTCOME_COLUMNS}
                    if known:
                        for kind, n in got["made_kinds"].items():
                            kinds[kind] = kinds.get(kind, 0) + n
                        partner_braked += got["made_partner_braked"]
                line.update(outcomes, made_kinds=kinds, made_partner_braked=partner_braked,
                            first_brakes_only=any(not isinstance(r.get("brake_starts"), dict) for r, _ in pairs))
            table.append({c: line[c] for c in columns})
    return table


def closed_loop_markdown(table: Sequence[dict[str, Any]]) -> str:
    heads = ("variant", "threshold", "truth", "runs", "equipped h", "collisions", "without reaction", "avoided",
             "avoided share", "brakes", "false brakes", "false brakes/h", "braked colliders", "median brake lead s")
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join(_cell(t[c]) for c in CLOSED_LOOP_COLUMNS) + " |" for t in table]
    return "\n".join(lines) + "\n"


def outcomes_markdown(table: Sequence[dict[str, Any]]) -> str:
    """Where the collisions without reaction went, per braking variant and truth (``collider_outcomes``);
    empty when no line has a ``none`` run to compare with."""
    judged = [t for t in table if t.get("avoided_braked") is not None]
    if not judged:
        return ""
    heads = ("variant", "threshold", "truth", "without reaction", "avoided: braked", "avoided: not braked",
             f"hit > {HORIZON_S:g} s later", "still: not braked", f"still: braked < {LATE_BRAKE_S:g} s before", f"still: braked ≥ {LATE_BRAKE_S:g} s before",
             "made: braked", "made: not braked", "made: into a braking vehicle", "made: kinds", "collisions", "avoided")
    cols = ("variant", "flag_threshold", "truth", "none_collisions", *OUTCOME_COLUMNS, "made_partner_braked")

    def kinds(t: dict[str, Any]) -> str:
        if t["made_kinds"] is None:
            return "–"
        return ", ".join(f"{k} {n}" for k, n in sorted(t["made_kinds"].items(), key=lambda kv: (-kv[1], kv[0]))) or "–"

    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join([*(_cell(t[c]) for c in cols), kinds(t), _cell(t["collisions"]),
                                 _cell(t["collisions_avoided"])]) + " |" for t in judged]
    note = (" Rows written before `brake_starts` know each vehicle's first brake only: a vehicle braked earlier for "
            "another conflict counts as not braked for its collision." if any(t["first_brakes_only"] for t in judged) else "")
    return ("\n\nWhere the collisions without reaction went (a brake counts for a collision when it starts within "
            f"{HORIZON_S:g} s before it; *hit later*: it collided more than {HORIZON_S:g} s after its collision without "
            "reaction, in another conflict; *made*: a collision the reaction made, of a vehicle that had none without "
            f"reaction).{note}\n\n" + "\n".join(lines) + "\n")


def runs_without_reaction(folder: str | Path, *, like: TrafficSweepConfig, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ``none`` runs of another traffic sweep ``folder``, their logs' paths resolved, for judging a sweep
    ``like`` that has none of its own (a braking variant run apart: ``report --without-reaction``). Nothing
    reacts in them, so they are the same traffic when the nets, seeds, demand, equipped shares, end and
    equipped classes are; refused in one line otherwise, or when ``rows`` have ``none`` runs themselves."""
    folder = Path(folder)
    if not is_sweep_dir(folder):
        raise UserError(f"--without-reaction {folder}: not a sweep folder (it has no sweep.json)")
    other, _ = read_sweep(folder)
    if not isinstance(other, TrafficSweepConfig):
        raise UserError(f"--without-reaction {folder}: a scenario sweep, not a --sumocfg sweep")
    if any(r["variant"] == "none" for r in rows):
        raise UserError("--without-reaction: the sweep has runs without reaction of its own")
    for name, what in (("end_s", "end"), ("equip_vclasses", "equipped classes")):
        if getattr(other, name) != getattr(like, name):
            raise UserError(f"--without-reaction {folder}: its {what} ({getattr(other, name)}) is not the sweep's "
                            f"({getattr(like, name)}): not the same traffic")
    wanted = {traffic_key({**r, "variant": "none", "flag_threshold": None}) for r in rows}
    none = [r for r in rows_with_logs(folder) if r["variant"] == "none" and traffic_key(r) in wanted]
    if not none:
        raise UserError(f"--without-reaction {folder}: no run without reaction of the sweep's nets, seeds, demand "
                        "and equipped shares")
    return none


def sweep_report(folder: str | Path, *, out: str | Path | None = None, figures: bool = True,
                 truth: str | None = None, without_reaction: str | Path | None = None) -> dict[str, Any]:
    """A sweep folder: its results table (the traffic table, or the scenario sweep's summary), the
    warning trade-off of its runs without reaction against ``truth`` and its figures (into ``out``,
    default the folder). ``without_reaction``: another traffic sweep whose ``none`` runs of the same
    points stand in for this one's (:func:`runs_without_reaction`)."""
    folder = Path(folder)
    config, rows = read_sweep(folder)
    traffic = isinstance(config, TrafficSweepConfig)
    if without_reaction is not None:
        if not traffic:
            raise UserError("--without-reaction judges a --sumocfg sweep; this is a scenario sweep")
        rows = rows + runs_without_reaction(without_reaction, like=config, rows=rows)
    grid_size = len(dict.fromkeys(key_of(config)(p) for p in config.grid()))
    if traffic:
        table = results_table(rows)
        md = results_markdown(table)
    else:
        table = summary_table(rows)
        md = markdown(table)
    result: dict[str, Any] = {"kind": "sumocfg sweep" if traffic else "scenario sweep", "folder": str(folder),
                              "runs": len(rows), "missing_runs": grid_size - len(rows), "table": table,
                              "markdown": md, "figures": [], "notes": []}
    if traffic and rows:
        loop = closed_loop_table(folder, rows, FRAME_PERIOD_S * config.plugin.every)
        if loop:
            result["closed_loop"] = loop
            result["markdown"] += ("\n\nThe closed loop by truth, pooled (brake lead: how long before the collision it "
                                   "had without reaction a collider was first braked).\n\n" + closed_loop_markdown(loop)
                                   + outcomes_markdown(loop))
    base = [p for r in rows if r["variant"] == "none" and (p := _log_path(folder, r)) is not None]
    decision = decision_of([(load_log(p), FRAME_PERIOD_S * config.plugin.every) for p in base], truth)
    if decision is not None:
        from risk_plugin.judge.decision import decision_markdown

        result["decision"] = decision
        result["markdown"] += "\nRuns without reaction, pooled. " + decision_markdown(decision)
    if figures and rows:
        result["figures"], result["notes"] = _sweep_figures(config, rows, table, folder,
                                                            Path(out) if out is not None else folder)
    return result


def _sweep_figures(config: SweepConfig | TrafficSweepConfig, rows: list[dict[str, Any]],
                   table: list[dict[str, Any]], folder: Path, out: Path) -> tuple[list[str], list[str]]:
    from risk_plugin.judge.figures import collisions_figure, tradeoff_figure

    figures, notes = [], []
    base = [r for r in rows if r["variant"] == "none"]
    paths = [_log_path(folder, r) for r in base]
    found = [p for p in paths if p is not None]
    if len(found) < len(paths):
        notes.append(f"{len(paths) - len(found)} risk log(s) of runs without reaction are missing")
    if found:
        every = config.plugin.every
        logs = [(load_log(p), FRAME_PERIOD_S * every) for p in found]
        marked = config.flag_thresholds if isinstance(config, TrafficSweepConfig) else (config.plugin.flag_threshold,)
        curves = tradeoff(logs, dpm_marked=marked,
                          ttc_threshold_s=config.plugin.ttc_threshold_s if config.plugin.ttc_baseline else None)
        figures.append(str(tradeoff_figure(curves, out / "tradeoff.png",
                                           title=f"warning trade-off, {len(found)} run(s) without reaction")))
    elif not base:
        notes.append("no run without reaction (variant none): no trade-off figure")
    figures.append(str(collisions_figure(_collision_groups(config, table), out / "collisions_by_variant.png",
                                         title="collisions by reaction variant (summed over seeds)")))
    return figures, notes


def _collision_groups(config: SweepConfig | TrafficSweepConfig,
                      table: list[dict[str, Any]]) -> list[tuple[str, list[tuple[str, str, float]]]]:
    if not isinstance(config, TrafficSweepConfig):
        return [(t["scenario"], [(v, v, float(t[f"collisions_{v}"])) for v in VARIANTS if f"collisions_{v}" in t])
                for t in table if t["scenario"] != "all"]
    stems = config.log_names()
    groups: dict[tuple[Any, ...], list[tuple[str, str, float]]] = {}
    first = min((t["flag_threshold"] for t in table), default=None)
    for t in table:
        label = f"{stems.get(t['sumocfg'], t['sumocfg'])} x{t['scale']:g} p{t['equip_probability']:g}"
        bars = groups.setdefault((label,), [])
        if t["variant"] == "dpm":
            bars.append((f"dpm {t['flag_threshold']:g}", "dpm", float(t["collisions"])))
        elif t["flag_threshold"] == first:  # none and ttc runs do not depend on the threshold
            bars.append((t["variant"], t["variant"], float(t["collisions"])))
    order = {"none": 0, "dpm": 1, "ttc": 2}
    return [(k[0], sorted(v, key=lambda b: order[b[1]])) for k, v in groups.items()]


def report(path: str | Path, *, out: str | Path | None = None, ttc_threshold_s: float | None = None,
           truth: str | None = None, without_reaction: str | Path | None = None) -> dict[str, Any]:
    """``risk-plugin report PATH``: a risk log (.parquet/.csv) or a sweep folder; else one line."""
    path = Path(path)
    if classify(path) == "sweep":
        return sweep_report(path, out=out, truth=truth, without_reaction=without_reaction)
    if without_reaction is not None:
        raise UserError("--without-reaction judges a sweep folder, not a risk log")
    return log_report(path, out=out, ttc_threshold_s=ttc_threshold_s, truth=truth)


def classify(path: str | Path) -> str:
    """What ``path`` is: ``"sweep"`` (a folder with a sweep.json) or ``"log"`` (a .parquet/.csv
    name); anything else is refused in one line."""
    path = Path(path)
    if path.is_dir():
        if not is_sweep_dir(path):
            raise UserError(f"{path} is neither a risk log nor a sweep folder (it has no sweep.json)")
        return "sweep"
    if path.suffix not in (".parquet", ".csv"):
        if not path.exists():
            raise UserError(f"{path} not found (expected a risk log or a sweep folder)")
        raise UserError(f"{path} is neither a risk log (.parquet or .csv) nor a sweep folder")
    return "log"
