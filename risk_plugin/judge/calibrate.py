"""``risk-plugin calibrate``: fit a model's risk to whole traffic runs and choose its operating point.

Input: a model and one or more ``traffic-eval`` directories of that model (its risk logs of whole
runs on factory nets: every equipped vehicle, every prediction, the collisions that followed).
Output: a new model directory, the same weights with

* ``model.json`` ``calibration``: Platt scaling of each pass's logit
  (:mod:`risk_plugin.model.calibration`), fitted so that ``p_mean`` is the chance of a collision
  within the horizon on those runs, and where it was fitted (the nets' factory, rows, collisions);
* ``serving``: the flag rule (``flag_threshold`` on the calibrated ``p_mean``, or on its average with
  ``flag_time_constant_s``: the model's own or 0) that warns of the most collisions on those runs
  while its false flags per equipped-vehicle hour and its share of calm frames flagged stay within
  bounds with a confidence over nets like those (a bootstrap of the nets, so that the bounds are not
  met on these nets alone: :func:`choose_operating_point`); ``react_quantile_threshold`` the same
  threshold. What it warns of there is recorded beside it.

Fit on nets the model will not be judged on: ``traffic-eval`` refuses to judge a model on the
factory seed it was calibrated with.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import FieldError, UserError
from risk_plugin.plugin.risklog import HORIZON_S

THRESHOLD_GRID = tuple(float(t) for t in np.round(np.geomspace(1e-3, 0.999, 120), 6))


@dataclass(frozen=True, kw_only=True)
class CalibrateConfig:
    model: str | None = None  # directory or name (None: the shipped model)
    evals: tuple[str, ...]  # traffic-eval output directories of that model
    # the operating point's bounds on the runs: false flags per equipped-vehicle hour, and the share
    # of calm vehicles' frames flagged (the issue's targets)
    max_false_flags_per_hour: float = 20.0
    max_calm_flagged_share: float = 0.005
    # the bounds must hold with this confidence over nets like the calibration nets (a bootstrap over
    # the nets: see choose_operating_point); 0: on the point estimates of these runs
    confidence: float = 0.9
    bootstrap_resamples: int = 2000
    seed: int = 0  # the bootstrap's draws
    # what `run --react brake` brakes on, written into serving.react_on (None: the model's own, else the
    # plugin's p_q05): the closed loop of issue 31 found p_q05 at the operating point too late
    react_on: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.evals, str) or not self.evals:
            raise FieldError("CalibrateConfig", "evals", "must name at least one traffic-eval directory")
        object.__setattr__(self, "evals", tuple(self.evals))
        f = self.max_false_flags_per_hour
        if isinstance(f, bool) or not (isinstance(f, int | float) and math.isfinite(f) and f >= 0):
            raise FieldError("CalibrateConfig", "max_false_flags_per_hour", f"must be a finite number >= 0, got {f!r}")
        c = self.max_calm_flagged_share
        if isinstance(c, bool) or not (isinstance(c, int | float) and 0 <= c <= 1):
            raise FieldError("CalibrateConfig", "max_calm_flagged_share", f"must be in [0, 1], got {c!r}")
        q = self.confidence
        if isinstance(q, bool) or not (isinstance(q, int | float) and 0 <= q < 1):
            raise FieldError("CalibrateConfig", "confidence", f"must be in [0, 1) (0: the point estimates), got {q!r}")
        n = self.bootstrap_resamples
        if isinstance(n, bool) or not isinstance(n, int) or n < 100:
            raise FieldError("CalibrateConfig", "bootstrap_resamples", f"must be an integer >= 100, got {n!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise FieldError("CalibrateConfig", "seed", f"must be an integer, got {self.seed!r}")
        from risk_plugin.plugin.config import REACT_STATISTICS

        if self.react_on is not None and self.react_on not in REACT_STATISTICS:
            raise FieldError("CalibrateConfig", "react_on", f"must be one of {', '.join(REACT_STATISTICS)}, "
                             f"got {self.react_on!r}")


def read_eval_report(eval_dir: str | Path) -> dict[str, Any]:
    """A finished traffic-eval directory's report (``traffic_eval.json``), refused in one line when it
    is missing, not JSON, holds no nets or does not name the weights it evaluated."""
    report_path = Path(eval_dir) / "traffic_eval.json"
    if not report_path.is_file():
        raise UserError(f"{eval_dir}: no traffic_eval.json (not a finished `risk-plugin traffic-eval` directory)")
    try:
        report = json.loads(report_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{report_path} is not valid JSON: {exc}") from None
    if not isinstance(report, dict) or not isinstance(report.get("nets"), dict):
        raise UserError(f"{report_path} is not a traffic-eval report (no nets)")
    if report.get("model_weights_sha256") is None:
        raise UserError(f"{report_path} does not name the weights it evaluated (an evaluation older than "
                        f"`calibrate`: rerun the same traffic-eval command; finished nets are kept)")
    return report


def read_eval_logs(eval_dir: str | Path, weights_sha256: str, *, methods: tuple[str, ...] = ("dpm",),
                   qualifier: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The ``methods``' rows of a traffic-eval directory's risk logs (:func:`eval_log_rows`) and its
    report (:func:`read_eval_report`). Refuses, in one line, a directory that is not a finished
    traffic-eval of these weights."""
    report = read_eval_report(eval_dir)
    got = report["model_weights_sha256"]
    if got != weights_sha256:
        raise UserError(f"{eval_dir} evaluated other weights (sha256 {got[:12]}…, this model {weights_sha256[:12]}…)")
    return eval_log_rows(eval_dir, report, methods=methods, qualifier=qualifier), report


def eval_log_rows(eval_dir: str | Path, report: dict[str, Any], *, methods: tuple[str, ...] = ("dpm",),
                  qualifier: str | None = None) -> Any:
    """The ``methods``' rows of the risk logs of ``report``'s nets (vehicle ids qualified by
    ``qualifier``, default the directory's name, and net); a missing or unfinished log is refused."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import read_log

    eval_dir = Path(eval_dir)
    tables = []
    for net_id in sorted(report.get("nets") or {}):
        log = eval_dir / "runs" / f"{net_id}.parquet"
        if not log.is_file():
            raise UserError(f"{eval_dir}: the risk log of net {net_id} is missing ({log})")
        t = read_log(log)
        if "time_to_collision_s" not in t.column_names:
            raise UserError(f"{log} has no ground truth (its run did not finish)")
        t = t.filter(pc.is_in(t.column("method"), value_set=pa.array(list(methods), pa.string())))
        ids = pa.array([f"{qualifier or eval_dir.name}/{net_id}/{v}" for v in t.column("vehicle_id").to_pylist()], pa.string())
        tables.append(t.set_column(t.column_names.index("vehicle_id"), "vehicle_id", ids))
    if not tables:
        raise UserError(f"{eval_dir}: the evaluation holds no net")
    return pa.concat_tables(tables, promote_options="default")


def choose_operating_point(table: Any, p: np.ndarray, *, every: int, time_constants_s: tuple[float, ...],
                           max_false_flags_per_hour: float, max_calm_flagged_share: float,
                           confidence: float = 0.0, bootstrap_resamples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """The flag rule to serve: for each time constant (the flag on ``p``'s exponential average, 0 on
    each prediction, as the plugin draws it), the lowest threshold of ``THRESHOLD_GRID`` whose flags
    stay within both bounds on ``table``'s runs; of those, the one that warns of the most collisions,
    then the one that warns earliest. Returns it with what it warns of there and every candidate.

    With ``confidence`` > 0 a threshold must keep within the bounds with that confidence over nets
    like these, not only on these: the ``confidence`` quantile of the pooled rates over
    ``bootstrap_resamples`` draws of the nets with replacement (the same draws for every threshold,
    from ``seed``). A threshold chosen on the point estimates sits at the edge of the bounds, where
    about half the draws of new nets exceed them; nets differ far more than the counts within one."""
    import pyarrow as pa

    from risk_plugin.judge.traffic_eval import (
        NetFlagCounts,
        flag_outcome,
        flag_scores,
        net_draws,
        pooled_rates,
    )

    rows = table.set_column(table.column_names.index("p_mean"), "p_mean", pa.array(p.astype(np.float64)))
    counts = NetFlagCounts(rows)
    n_nets = len(counts.net_names)
    draws = net_draws(n_nets, resamples=bootstrap_resamples, seed=seed) if confidence else None
    candidates = []
    for tau in time_constants_s:
        score = flag_scores(rows, tau)
        for t in THRESHOLD_GRID:  # upwards: the first that meets both bounds is the lowest
            flagged = score >= t
            ff, calm = counts.counts(flagged)
            ff_rate, calm_share = (float(x[0]) for x in pooled_rates(counts, ff, calm, every=every))
            bound = {}
            if draws is not None:
                ff_b, calm_b = pooled_rates(counts, ff, calm, every=every, weights=draws)
                bound = {"false_flags_per_hour_bound": float(np.quantile(ff_b, confidence)),
                         "calm_flagged_share_bound": float(np.quantile(calm_b, confidence))}
                # the bound and the runs' own figures must both hold (a quantile can fall below the latter)
                ff_rate = max(ff_rate, bound["false_flags_per_hour_bound"])
                calm_share = max(calm_share, bound["calm_flagged_share_bound"])
            if ff_rate <= max_false_flags_per_hour and calm_share <= max_calm_flagged_share:
                s = flag_outcome(rows, pa.array(flagged, pa.bool_()), every=every)
                candidates.append({"threshold": t, "time_constant_s": tau, **s, **bound})
                break
    if not candidates:
        on = f"the {confidence:g} bound of " if confidence else ""
        raise UserError(f"calibrate: even at threshold {THRESHOLD_GRID[-1]} {on}the model's flags exceed "
                        f"{max_false_flags_per_hour:g} false flags per hour or {max_calm_flagged_share:g} of calm "
                        f"frames on these runs")
    best = max(candidates, key=lambda c: (c["warned_collisions"], c["mean_lead_time_s"] or 0.0))
    return {**best, "max_false_flags_per_hour": max_false_flags_per_hour,
            "max_calm_flagged_share": max_calm_flagged_share, "confidence": confidence,
            "bootstrap_resamples": bootstrap_resamples if confidence else 0, "nets": n_nets,
            "candidates": candidates}


def calibrate(config: CalibrateConfig, *, out: str | Path, command: str | None = None,
              log: Any = None) -> dict[str, Any]:
    """See the module docstring. Returns what was written into ``out``'s ``model.json``."""
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.judge.traffic_eval import FRAME_S, put_card_section
    from risk_plugin.model import checkpoint
    from risk_plugin.model.calibration import Calibration, fit_platt, from_meta
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.config import model_flag_time_constant

    say = log or (lambda m: None)
    src = resolve_model_dir(config.model)
    out = check_output_dir(out, what="--out")
    if out.resolve() == src.resolve():
        raise UserError(f"--out {out} is the model's own directory: write the calibrated model elsewhere")
    model, meta = checkpoint.load(src)
    sha = checkpoint.weights_sha256(src)
    tables, factories = [], []
    evaluated_with: Calibration | None = None
    every = None
    for e in config.evals:
        table, report = read_eval_logs(e, sha)
        cal = from_meta({"calibration": report.get("model_calibration")})
        if evaluated_with is not None and cal != evaluated_with:
            raise UserError(f"{e} evaluated the weights with another calibration than {config.evals[0]}")
        evaluated_with = cal
        ev = int(((report.get("config") or {}).get("plugin") or {}).get("every", 1))
        if every is not None and ev != every:
            raise UserError(f"{e} predicted every {ev} frames, {config.evals[0]} every {every}: calibrate on one kind")
        every = ev
        tables.append(table)
        factories.append({"dir": str(e), **((report.get("config") or {}).get("factory") or {})})
        say(f"calibrate: {e}: {table.num_rows} DPM rows")
    import pyarrow as pa

    rows = pa.concat_tables(tables, promote_options="default")
    p = rows.column("p_mean").to_numpy(zero_copy_only=False).astype(np.float64)
    ttc = np.nan_to_num(rows.column("time_to_collision_s").to_numpy(zero_copy_only=False).astype(float), nan=np.inf)
    y = ttc <= HORIZON_S
    fit = fit_platt(p, y)
    assert evaluated_with is not None and every is not None
    total = fit.after(evaluated_with)  # the logs' p already went through the calibration they were run with
    p_cal = fit.apply(p)
    tau = model_flag_time_constant(meta)
    choice = choose_operating_point(rows, p_cal, every=every, time_constants_s=(0.0, tau) if tau else (0.0,),
                                    max_false_flags_per_hour=config.max_false_flags_per_hour,
                                    max_calm_flagged_share=config.max_calm_flagged_share,
                                    confidence=config.confidence, bootstrap_resamples=config.bootstrap_resamples,
                                    seed=config.seed)
    fitted = {
        "fitted_on": factories, "rows": int(len(p)), "positive_rows": int(y.sum()),
        "horizon_s": HORIZON_S, "prediction_interval_s": every * FRAME_S,
        "mean_p_before": float(p.mean()), "mean_p_after": float(p_cal.mean()),
        "positive_share": float(y.mean()), "command": command,
        "flag_threshold_choice": choice,
    }
    before = meta.get("calibration")
    if before and before.get("fitted_on"):
        # this fit is composed onto the source's: keep where that one was fitted, so that a judgement
        # on those nets is refused too (traffic_eval.calibration_nets)
        fitted["composed_onto"] = {k: before[k] for k in ("scale", "bias", "fitted_on", "rows", "command",
                                                          "composed_onto") if k in before}
    say(f"calibrate: scale {total.scale:.4f}, bias {total.bias:.4f}; mean p {p.mean():.4f} -> {p_cal.mean():.4f} "
        f"(collision within {HORIZON_S:g} s: {y.mean():.4f}); threshold {choice['threshold']}")
    model.calibration = total
    keep = {k: v for k, v in meta.items() if k not in checkpoint.RESERVED}
    # brake on "p_q05 above the operating point", as the uncalibrated default brakes on p_q05 >= 0.5
    keep["serving"] = {**(meta.get("serving") or {}), "flag_threshold": choice["threshold"],
                       "flag_time_constant_s": choice["time_constant_s"],
                       "react_quantile_threshold": choice["threshold"],
                       "every": every}  # the operating point holds at the interval it was chosen at
    if config.react_on is not None:
        keep["serving"]["react_on"] = config.react_on
    keep["calibrated_from"] = {"dir": str(src), "command": meta.get("command")}
    if getattr(model, "warning", None) is not None:  # it reads the calibrated risk: fitted on the old one
        say("calibrate: the source's warning head read the risk of the old calibration and is left out; "
            "refit it on runs of the calibrated model (risk-plugin warning-fit)")
    checkpoint.save(out, model, keep, calibration_provenance=fitted, warning=None)
    written = checkpoint.read_meta(out)
    split = src / checkpoint.SPLIT
    if split.is_file():  # the same weights: a fine-tune of the calibrated model can keep their split
        atomic_write_text(out / checkpoint.SPLIT, split.read_text())
    card = src / checkpoint.CARD
    if card.is_file():  # the source's card, with what the calibration did appended (a rerun replaces it)
        atomic_write_text(out / checkpoint.CARD, card.read_text())
        put_card_section(out, CARD_BEGIN, CARD_END, card_section(written["calibration"], written["serving"]))
    return {"calibration": written["calibration"], "serving": written["serving"]}


CARD_BEGIN = "<!-- calibrate: begin -->"
CARD_END = "<!-- calibrate: end -->"


def _rule_name(time_constant_s: float) -> str:
    return f"the {time_constant_s:g}-s average" if time_constant_s else "each prediction"


def _brake_name(serving: dict[str, Any]) -> str:
    from risk_plugin.plugin.config import DEFAULT_REACT_ON

    on = serving.get("react_on") or DEFAULT_REACT_ON
    return "the served flag" if on == "flag" else f"`{on} >= {serving['react_quantile_threshold']:g}`"


def card_section(cal: dict[str, Any], serving: dict[str, Any]) -> str:
    """The model card's account of its calibration: where it was fitted, what it changed, what the
    chosen threshold warns of on those runs."""
    from risk_plugin.judge.traffic_eval import fmt_value

    c = cal["flag_threshold_choice"]
    tau = c["time_constant_s"]
    on = f"'s {tau:g}-s exponential average" if tau else " of each prediction"
    tried = "; ".join(f"{_rule_name(k['time_constant_s'])}: threshold {k['threshold']:g}, "
                      f"{k['warned_collisions']} of {k['collisions']} warned" for k in c.get("candidates", []))
    held = ""
    if c.get("confidence"):  # the bounds held with that confidence over draws of the nets, not only on them
        held = (f" with {c['confidence']:g} confidence over nets like those ({c['bootstrap_resamples']} bootstrap "
                f"draws of the {c['nets']} nets: at most {c['false_flags_per_hour_bound']:.1f} per hour and "
                f"{c['calm_flagged_share_bound']:.4f} of calm frames)")
    def affine(block: dict[str, Any]) -> str:
        return f"`{block['scale']:.4f} * logit {'-' if block['bias'] < 0 else '+'} {abs(block['bias']):.4f}`"

    def where(fitted_on: list[dict[str, Any]]) -> str:
        return "; ".join(f"{f.get('nets')} nets of factory seed {f.get('seed')} ({', '.join(f.get('junction_types') or [])})"
                         for f in fitted_on)

    nets = where(cal["fitted_on"])
    earlier, block = [], cal.get("composed_onto")
    while block:  # calibrate run on a calibrated model: this fit is composed onto that one
        earlier.append(f"{affine(block)}, fitted on {where(block.get('fitted_on') or [])}")
        block = block.get("composed_onto")
    if earlier:
        nets += f"; composed onto the calibration the runs were made with: {'; onto '.join(earlier)}"
    return (f"## Calibration to traffic\n\n`{cal.get('command')}`\n\n"
            f"Each MC pass's logit goes through {affine(cal)} (Platt scaling, "
            f"fitted on {cal['rows']} predictions of whole runs on {nets}), so that `p` is the chance of a collision "
            f"within {cal['horizon_s']:g} s in traffic like that: there {cal['positive_share']:.4f} of predictions "
            f"were followed by one; the mean `p` went from {cal['mean_p_before']:.4f} to {cal['mean_p_after']:.4f}. "
            f"The map is monotone: it keeps the order of one pass's risks (`p_mean` averages mapped passes, so "
            f"its order, and AUROC, can move a little).\n\n"
            f"Served flag: `p_mean`{on} >= {serving['flag_threshold']:g}, the rule that warned of the most "
            f"collisions on those runs with at most {c['max_false_flags_per_hour']:g} false flags per equipped-vehicle "
            f"hour and {c['max_calm_flagged_share']:g} of calm frames flagged{held} ({tried}): there it warned of "
            f"{c['warned_collisions']} of "
            f"{c['collisions']} collisions, {fmt_value(c['mean_lead_time_s'], '.2f')} s ahead on average, with "
            f"{c['false_flags_per_hour']:.1f} false flags per hour and {fmt_value(c['calm_flagged_share'], '.4f')} of calm "
            f"frames flagged, at one prediction every {cal['prediction_interval_s']:g} s (a flag on each of more "
            f"frequent predictions can rise more often). These are fitted figures; judge the model on other nets "
            f"(`traffic-eval`). `run --react brake` brakes on {_brake_name(serving)}.\n\n"
            f"The validation metrics above are the uncalibrated model's (written by `train`, at 0.5), and the "
            f"serving that 'What it is' describes is the uncalibrated model's: this section replaces both "
            f"for what is served.\n")
