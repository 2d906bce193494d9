"""The decision a user acts on: warnings, scored event by event, for the DPM and every baseline.

A user does not act on a ranking but on a warning at one operating point. For each method of a
risk log (the DPM and the baselines of :mod:`risk_plugin.plugin.baselines`) the warning is drawn
from one score per row (the DPM's ``p_mean``, exponentially averaged as served when the model has
a flag time constant; a baseline's raw ``measure``, oriented so that larger is more critical) at
every threshold, and scored as events (:class:`~risk_plugin.plugin.risklog.FlagTimeline`):

* a *warning onset* is a rising edge of the flag of one vehicle; it is *false* when no collision
  of that vehicle follows within the horizon (5 s); false onsets are counted per hour of equipped
  driving;
* a collision is *warned* when its vehicle is flagged within the horizon before it; its *lead* is
  the collision time less the first such flag; warned at least 1 s and at least 2 s ahead are
  counted apart, since a brake needs time.

:func:`decision_table` gives, per method, the curve over thresholds and one *operating point* per
false-onset budget (1 to 100 per equipped hour: the threshold that warns the most collisions at
least 1 s ahead within the budget), the point as logged (the served flags), and the headline:
at the false-onset rate of SUMO's TTC as served, how many collisions the DPM warns and how much
earlier. The collisions are those of one truth (:mod:`risk_plugin.sim.contacts`); vehicles whose
only contacts that truth does not count are left out (neither collisions nor calm).

Where the log holds both the DPM and SUMO's TTC, a further method, ``dpm_or_ttc``, warns on either:
the DPM's flag score at a threshold, or TTC at or below one of :data:`UNION_TTC_S` (each operating
point is such a pair, chosen on the judged runs as every method's points are; the pair has one more
degree of freedom than a single method's threshold), with its own headline (``headline_union``).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from risk_plugin.errors import UserError
from risk_plugin.plugin.risklog import HORIZON_S, FlagTimeline, flag_scores, with_truth

BUDGETS_PER_HOUR = (1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 70, 100)
LEADS_S = (1.0, 2.0)
CURVE_POINTS = 400  # thresholds tried per method (quantiles of its score)


def check_baselines(names: Sequence[str]) -> tuple[str, ...]:
    """The names if each is a known baseline, else a one-line error naming the known ones."""
    from risk_plugin.plugin.baselines import BASELINES

    for n in names:
        if n not in BASELINES:
            raise UserError(f"unknown baseline {n!r}: one of {', '.join(BASELINES)}")
    return tuple(names)


def truth_rows(table: Any, truth: str) -> Any:
    """``table`` scored against ``truth``, without the vehicles that touched another only in ways the
    truth does not count (their warnings are neither false alarms nor warned collisions)."""
    import pyarrow.compute as pc

    scored = with_truth(table, truth)
    if truth == "any":
        return scored
    any_ahead = np.isfinite(table.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(np.float64))
    truth_ahead = np.isfinite(scored.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(np.float64))
    vids = np.asarray(table.column("vehicle_id").to_pylist(), dtype=object)
    other = set(vids[any_ahead].tolist()) - set(vids[truth_ahead].tolist())
    if not other:
        return scored
    import pyarrow as pa

    return scored.filter(pc.invert(pc.is_in(scored.column("vehicle_id"), value_set=pa.array(sorted(other)))))


def method_score(rows: Any, method: str, *, time_constant_s: float = 0.0) -> np.ndarray:
    """What a method's warning is drawn on, larger = more critical, one value per row of ``rows``
    (one method's rows): the DPM's flag score as served; a baseline's measure, oriented."""
    if method == "dpm":
        return flag_scores(rows, time_constant_s)
    from risk_plugin.plugin.baselines import BASELINES

    if method in BASELINES and "measure" in rows.column_names:
        measure = rows.column("measure").to_numpy(zero_copy_only=False).astype(np.float64)
        if np.isfinite(measure).any() or np.isinf(measure).any():
            return BASELINES[method].critical_score(measure)
    return rows.column("p_mean").to_numpy(zero_copy_only=False).astype(np.float64)  # a log older than measure


def warning_outcome(timeline: FlagTimeline, flagged: np.ndarray, hours: float) -> dict[str, Any]:
    """What a flag per row (the rows' order) does: false onsets per equipped hour, collisions warned, leads."""
    leads = timeline.leads_s(flagged)
    n = timeline.collisions
    out: dict[str, Any] = {"false_onsets_per_hour": float(timeline.false_flags(flagged).sum()) / hours,
                           "collisions": n, "warned": int(len(leads))}
    for lead in LEADS_S:
        k = int((leads >= lead - 1e-9).sum())
        out[f"warned_{lead:g}s"] = k
        out[f"share_warned_{lead:g}s"] = k / n if n else None
    out["mean_lead_s"] = float(np.mean(leads)) if len(leads) else None
    out["median_lead_s"] = float(np.median(leads)) if len(leads) else None
    return out


def thresholds_of(score: np.ndarray) -> np.ndarray:
    """The thresholds a trade-off curve tries on ``score``: every finite value when there are few, else
    quantiles dense in the upper tail (the budgets flag a small share of rows) and the top value
    (``method="lower"`` quantiles never reach it: flagging only the highest row is a point too)."""
    finite = np.unique(score[np.isfinite(score)])
    if len(finite) <= CURVE_POINTS:
        return finite
    levels = 1.0 - np.geomspace(1e-5, 0.5, CURVE_POINTS)
    return np.unique(np.append(np.quantile(score[np.isfinite(score)], levels, method="lower"),
                               finite[-1]))


def method_tradeoff(rows: Any, method: str, *, eval_interval_s: float, time_constant_s: float = 0.0,
                    horizon_s: float = HORIZON_S, budgets: Sequence[float] = BUDGETS_PER_HOUR,
                    flag_at: Callable[[np.ndarray, float], np.ndarray] | None = None) -> dict[str, Any]:
    """One method's curve, its operating point per false-onset budget, and its point as logged.
    ``flag_at(score, threshold)``: the flag per row at a threshold (default ``score >= threshold``),
    e.g. a rule that hands some rows to another method; the curve then also has the threshold inf."""
    timeline = FlagTimeline.of(rows, horizon_s=horizon_s)
    hours = max(rows.num_rows * eval_interval_s / 3600.0, 1e-12)
    score = method_score(rows, method, time_constant_s=time_constant_s)
    thresholds = thresholds_of(score) if flag_at is None else [*thresholds_of(score), math.inf]
    flag = flag_at or (lambda s, t: s >= t)
    curve = [{"threshold": float(t), **warning_outcome(timeline, flag(score, t), hours)} for t in thresholds]
    nothing = {"threshold": None, **warning_outcome(timeline, score > np.inf, hours)}
    logged = warning_outcome(timeline, rows.column("flagged").to_numpy(zero_copy_only=False).astype(bool), hours)
    return {"method": method, "rows": rows.num_rows, "hours": hours, "curve": curve,
            "operating_points": operating_points(curve, budgets, nothing), "as_logged": logged}


def operating_points(curve: Sequence[dict[str, Any]], budgets: Sequence[float],
                     nothing: dict[str, Any]) -> list[dict[str, Any]]:
    """Per false-onset budget, the curve point that warns the most collisions at least 1 s ahead within
    it (ties: more warned, a longer mean lead, then the fewest false onsets); ``nothing`` where none is."""
    points = []
    for budget in budgets:
        within = [c for c in curve if c["false_onsets_per_hour"] <= budget + 1e-9]
        best = max(within, key=lambda c: (c["warned_1s"], c["warned"], c["mean_lead_s"] or 0.0,
                                          -c["false_onsets_per_hour"]), default=None)
        points.append({"budget_per_hour": float(budget), **(best or nothing)})
    return points


def decision_table(table: Any, *, eval_interval_s: float, truth: str = "rule", time_constant_s: float = 0.0,
                   horizon_s: float = HORIZON_S, methods: Sequence[str] | None = None,
                   union_ttc_s: float | None = None) -> dict[str, Any]:
    """Every method's :func:`method_tradeoff` against ``truth``, and the headline (module docstring)."""
    import pyarrow.compute as pc

    scored = truth_rows(table, truth)
    present = sorted(set(scored.column("method").to_pylist()), key=lambda m: (m != "dpm", m))
    out: dict[str, Any] = {"truth": truth, "horizon_s": horizon_s, "methods": {}}
    for method in present if methods is None else [m for m in present if m in methods]:
        rows = scored.filter(pc.equal(scored.column("method"), method))
        out["methods"][method] = method_tradeoff(rows, method, eval_interval_s=eval_interval_s,
                                                 time_constant_s=time_constant_s if method == "dpm" else 0.0,
                                                 horizon_s=horizon_s)
    if "dpm" in out["methods"] and "ttc" in out["methods"] and (methods is None or UNION in methods):
        out["methods"][UNION] = union_tradeoff(scored.filter(pc.equal(scored.column("method"), "dpm")),
                                               scored.filter(pc.equal(scored.column("method"), "ttc")),
                                               eval_interval_s=eval_interval_s, time_constant_s=time_constant_s,
                                               horizon_s=horizon_s, served_ttc_s=union_ttc_s)
        out["headline_union"] = headline(out["methods"], method=UNION)
    out["headline"] = headline(out["methods"])
    if "warning" in out["methods"]:  # the served warning of a model with a warning head (model/warning.py)
        out["headline_warning"] = headline(out["methods"], method="warning")
    return out


# The DPM's flag or SUMO's TTC warning: the two see different collisions coming (the DPM crossings
# seconds ahead, TTC the conflicts SUMO's own model knows, rear-ends among them), so a warning on either
# can warn more of them than each alone at the same false-onset rate. Its curve sweeps the DPM's
# threshold at each of these TTC thresholds (and at infinity: the DPM alone); each point is a pair.
UNION = "dpm_or_ttc"
UNION_TTC_S = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)


def union_rows(dpm: Any, ttc: Any, *, served_ttc_s: float | None = None) -> tuple[Any, np.ndarray]:
    """The DPM's rows with ``flagged`` the union as served: the DPM's logged flag or TTC's (with
    ``served_ttc_s``: or TTC at or below it, what ``run --brake-or-ttc`` brakes on); and TTC's measure
    per DPM row (s; inf: no encounter, or no TTC row of the same vehicle and time). Both methods are
    logged at every prediction."""
    import pyarrow as pa

    def keys(rows: Any) -> list[tuple[str, float]]:
        times = np.round(rows.column("time_s").to_numpy(zero_copy_only=False).astype(np.float64), 6)
        return list(zip(rows.column("vehicle_id").to_pylist(), times.tolist(), strict=True))

    measure = (ttc.column("measure").to_numpy(zero_copy_only=False).astype(np.float64)
               if "measure" in ttc.column_names else np.full(ttc.num_rows, np.inf))
    at = {k: i for i, k in enumerate(keys(ttc))}
    index = np.array([at.get(k, -1) for k in keys(dpm)], dtype=np.int64)
    found, row = index >= 0, np.maximum(index, 0)
    ttc_s = np.where(found, measure[row], np.inf)
    ttc_s = np.where(np.isnan(ttc_s), np.inf, ttc_s)
    ttc_warns = (found & ttc.column("flagged").to_numpy(zero_copy_only=False).astype(bool)[row]
                 if served_ttc_s is None else ttc_s <= served_ttc_s)
    own = dpm.column("flagged").to_numpy(zero_copy_only=False).astype(bool)
    union = dpm.set_column(dpm.schema.get_field_index("flagged"), "flagged", pa.array(own | ttc_warns))
    return union, ttc_s


def union_tradeoff(dpm: Any, ttc: Any, *, eval_interval_s: float, time_constant_s: float = 0.0,
                   horizon_s: float = HORIZON_S, ttc_thresholds_s: Sequence[float] = UNION_TTC_S,
                   budgets: Sequence[float] = BUDGETS_PER_HOUR, served_ttc_s: float | None = None) -> dict[str, Any]:
    """:func:`method_tradeoff` of the DPM's flag or ``TTC <= s``: the DPM's thresholds (and inf) at each
    ``s`` of ``ttc_thresholds_s`` and at inf (the DPM alone), each curve point carrying its ``ttc_s``
    (None: the DPM alone); as logged, :func:`union_rows`'s union as served."""
    union, ttc_s = union_rows(dpm, ttc, served_ttc_s=served_ttc_s)
    timeline = FlagTimeline.of(union, horizon_s=horizon_s)
    hours = max(union.num_rows * eval_interval_s / 3600.0, 1e-12)
    score = method_score(union, "dpm", time_constant_s=time_constant_s)
    thresholds = [*thresholds_of(score), math.inf]
    curve = []
    for s in (*ttc_thresholds_s, math.inf):
        warn = ttc_s <= s
        curve += [{"threshold": float(t), **warning_outcome(timeline, (score >= t) | warn, hours),
                   "ttc_s": None if math.isinf(s) else float(s)} for t in thresholds]
    nothing = {"threshold": None, "ttc_s": None, **warning_outcome(timeline, score > np.inf, hours)}
    logged = warning_outcome(timeline, union.column("flagged").to_numpy(zero_copy_only=False).astype(bool), hours)
    return {"method": UNION, "rows": union.num_rows, "hours": hours, "curve": curve,
            "operating_points": operating_points(curve, budgets, nothing), "as_logged": logged,
            "served_ttc_s": served_ttc_s}


def headline(methods: dict[str, Any], *, reference: str = "ttc", method: str = "dpm") -> dict[str, Any] | None:
    """At the false-onset rate of ``reference`` as served: ``method``'s best point within that rate
    beside the reference's own (warned, at least 1 s ahead, mean lead). The point is under the key
    ``dpm`` whichever method it is (the headline's shape is one)."""
    if method not in methods or reference not in methods:
        return None
    ref = methods[reference]["as_logged"]
    rate = ref["false_onsets_per_hour"]
    dpm = methods[method]
    within = [c for c in dpm["curve"] if c["false_onsets_per_hour"] <= rate + 1e-9]
    best = max(within, key=lambda c: (c["warned"], c["warned_1s"], c["mean_lead_s"] or 0.0,
                                      -c["false_onsets_per_hour"]), default=None)
    out = {"method": method, "reference": reference, "false_onsets_per_hour": rate, "collisions": ref["collisions"],
           "reference_warned": ref["warned"], "reference_warned_1s": ref["warned_1s"],
           "reference_mean_lead_s": ref["mean_lead_s"], "dpm": best}
    if best is not None:
        out["warned_ratio"] = best["warned"] / ref["warned"] if ref["warned"] else None
        out["lead_gain_s"] = (best["mean_lead_s"] - ref["mean_lead_s"]) \
            if best["mean_lead_s"] is not None and ref["mean_lead_s"] is not None else None
    return out


def threshold_text(method: str, threshold: float | None, ttc_s: float | None = None) -> str:
    """A method's threshold in its own terms: ``p ≥ 0.087`` for the DPM, ``≤ 2.9 s`` for a time."""
    if method == UNION and ttc_s is not None and (threshold is None or not math.isfinite(threshold)):
        return f"TTC ≤ {ttc_s:g} s"
    if threshold is None or not math.isfinite(threshold):
        return "–"
    if method == "dpm":
        return f"p ≥ {threshold:.4g}"
    if method == UNION:
        return f"p ≥ {threshold:.4g}" + (f" or TTC ≤ {ttc_s:g} s" if ttc_s is not None else "")
    from risk_plugin.plugin.baselines import BASELINES

    b = BASELINES.get(method)
    if b is None:
        return f"score ≥ {threshold:.4g}"
    return f"≤ {-threshold:.3g} {b.unit}" if b.critical == "low" else f"≥ {threshold:.3g} {b.unit}"


def _f(v: Any, fmt: str) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def headline_sentence(decision: dict[str, Any], key: str = "headline") -> str:
    h = decision.get(key)
    if not h:
        return "no headline: the DPM or SUMO's TTC is not in the log"
    d = h["dpm"]
    who = {"warning": "the warning head", UNION: "the DPM's flag or TTC's warning"}.get(h.get("method"), "the DPM")
    if d is None:
        return (f"at TTC's {h['false_onsets_per_hour']:.1f} false onsets per equipped hour {who} has no "
                f"threshold that stays within it ({decision['truth']} collisions)")
    gain = h.get("lead_gain_s")
    return (f"at TTC's false-alarm rate ({h['false_onsets_per_hour']:.1f} false "
            f"onsets per equipped hour) {who} warns {d['warned']} of {h['collisions']} "
            f"({d['warned_1s']} at least 1 s ahead), TTC {h['reference_warned']} ({h['reference_warned_1s']}); "
            f"mean lead {_f(d['mean_lead_s'], '.2f')} s vs {_f(h['reference_mean_lead_s'], '.2f')} s"
            + (f" ({gain:+.2f} s)" if gain is not None else ""))


def decision_markdown(decision: dict[str, Any], *, budgets: Sequence[float] = (1, 2, 5, 10, 20, 50, 100)) -> str:
    """The operating points as a table: one row per method and false-onset budget, then as logged."""
    warning = "".join(f" And {headline_sentence(decision, key)}." for key in ("headline_warning", "headline_union")
                      if decision.get(key))
    lines = [f"Warnings against {decision['truth']} collisions (horizon {decision['horizon_s']:g} s): "
             + headline_sentence(decision) + "." + warning, "",
             "| method | false onsets / h (budget) | threshold | warned | ≥ 1 s | ≥ 2 s | mean lead s | median lead s |",
             "|---|---|---|---|---|---|---|---|"]
    for method, m in decision["methods"].items():
        served = m.get("served_ttc_s")
        rows = [("as logged" if served is None else f"as served, TTC ≤ {served:g} s", {**m["as_logged"], "threshold": None})]
        rows += [(f"≤ {p['budget_per_hour']:g}", p) for p in m["operating_points"] if p["budget_per_hour"] in budgets]
        for label, p in rows:
            n = p["collisions"]
            lines.append(f"| {method} | {_f(p['false_onsets_per_hour'], '.1f')} ({label}) | "
                         f"{threshold_text(method, p['threshold'], p.get('ttc_s'))} | {p['warned']} / {n} | {p['warned_1s']} | {p['warned_2s']} | "
                         f"{_f(p['mean_lead_s'], '.2f')} | {_f(p['median_lead_s'], '.2f')} |")
    return "\n".join(lines) + "\n"


def strip_curves(decision: dict[str, Any]) -> dict[str, Any]:
    """The decision without the full curves (for summaries printed as one JSON line)."""
    return {**decision, "methods": {m: {k: v for k, v in d.items() if k != "curve"}
                                    for m, d in decision["methods"].items()}}


# -- the brake rule ---------------------------------------------------------------------------------
BRAKE_STATISTICS = ("p_q05", "p_mean")
BRAKE_THRESHOLDS = (0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.087276, 0.1, 0.12, 0.15, 0.2, 0.3, 0.5)


def brake_candidates(table: Any, *, eval_interval_s: float, truth: str = "rule", lead_s: float = 1.0,
                     statistics: Sequence[str] = BRAKE_STATISTICS, thresholds: Sequence[float] = BRAKE_THRESHOLDS,
                     false_brake_margin: float = 0.10, horizon_s: float = HORIZON_S) -> dict[str, Any]:
    """Which DPM brake rule (``statistic >= threshold``) would brake in time, read from runs *without*
    reaction (an open-loop estimate for picking a rule; the closed loop then judges it).

    A rule brakes a vehicle at its first prediction that meets it; a colliding vehicle (by ``truth``)
    is braked in time when that happens at least ``lead_s`` before the collision, within the horizon;
    a *false brake* is a vehicle the rule brakes that does not collide. The reference is SUMO's TTC
    as served (its logged flag), the brake of ``--react-source ttc``. The chosen rule brakes the most
    colliding vehicles in time with at most ``1 + false_brake_margin`` times TTC's false brakes
    (ties: the fewest false brakes); None when no rule within that budget brakes any in time.

    Besides the thresholds, the DPM's served flag as logged (``--react-on flag``; statistic ``flag``) and,
    where TTC is logged, that flag or TTC at or below each of :data:`UNION_TTC_S` (``--react-on flag
    --brake-or-ttc S``; ``ttc_s``), as :func:`union_rows` serves it."""
    import pyarrow.compute as pc

    scored = truth_rows(table, truth)

    def of(method: str) -> Any:
        return scored.filter(pc.equal(scored.column("method"), method))

    def outcome(rows: Any, trigger: np.ndarray) -> dict[str, Any]:
        timeline = FlagTimeline.of(rows, horizon_s=horizon_s)
        leads = timeline.leads_s(trigger)
        fired = timeline.sorted_flags(trigger)
        braked = np.unique(timeline.vehicle[fired])
        false = int(np.isnan(timeline.collision_time[braked]).sum())
        hours = rows.num_rows * eval_interval_s / 3600.0
        return {"collisions": timeline.collisions, "braked_in_time": int((leads >= lead_s - 1e-9).sum()),
                "braked_before": len(leads), "median_lead_s": round(float(np.median(leads)), 3) if len(leads) else None,
                "false_brakes": false, "false_brakes_per_hour": round(false / hours, 2) if hours > 0 else None}

    dpm = of("dpm")
    if dpm.num_rows == 0:
        raise UserError("no DPM rows in these runs: nothing to pick a brake rule from")
    ttc = of("ttc")
    reference = ({"rule": "ttc flag", **outcome(ttc, ttc.column("flagged").to_numpy(zero_copy_only=False).astype(bool))}
                 if ttc.num_rows else None)
    rows = []
    for stat in statistics:
        values = dpm.column(stat).to_numpy(zero_copy_only=False).astype(np.float64)
        for t in thresholds:
            rows.append({"rule": f"{stat} >= {t:g}", "statistic": stat, "threshold": float(t), "ttc_s": None,
                         **outcome(dpm, values >= t)})
    flag = dpm.column("flagged").to_numpy(zero_copy_only=False).astype(bool)
    rows.append({"rule": "flag", "statistic": "flag", "threshold": None, "ttc_s": None, **outcome(dpm, flag)})
    if ttc.num_rows:
        _, ttc_s = union_rows(dpm, ttc)  # TTC per DPM row, matched once; the union at S is what --brake-or-ttc S serves
        for s in UNION_TTC_S:
            rows.append({"rule": f"flag or ttc <= {s:g} s", "statistic": "flag", "threshold": None, "ttc_s": float(s),
                         **outcome(dpm, flag | (ttc_s <= s))})
    budget = None if reference is None else reference["false_brakes"] * (1 + false_brake_margin)
    allowed = [r for r in rows if (budget is None or r["false_brakes"] <= budget + 1e-9) and r["braked_in_time"]]
    chosen = max(allowed, key=lambda r: (r["braked_in_time"], -r["false_brakes"]), default=None)
    return {"truth": truth, "lead_s": lead_s, "false_brake_margin": false_brake_margin, "reference": reference,
            "candidates": rows, "chosen": chosen}


def brake_candidates_markdown(result: dict[str, Any]) -> str:
    heads = ("rule", "collisions", f"braked ≥ {result['lead_s']:g} s ahead", "braked before", "median lead s",
             "false brakes", "false brakes/h")
    lines = [f"Brake rules on runs without reaction ({result['truth']} collisions; a false brake: a braked vehicle "
             f"that does not collide):", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in ([result["reference"]] if result["reference"] else []) + result["candidates"]:
        mark = " (chosen)" if r is result["chosen"] else ""
        lines.append(f"| {r['rule']}{mark} | {r['collisions']} | {r['braked_in_time']} | {r['braked_before']} | "
                     f"{'–' if r['median_lead_s'] is None else r['median_lead_s']} | {r['false_brakes']} | "
                     f"{'–' if r['false_brakes_per_hour'] is None else r['false_brakes_per_hour']} |")
    return "\n".join(lines) + "\n"
