"""Pool several ``traffic-eval`` directories of one model into one table: the judgement over all
their held-out nets.

One factory seed's 8 nets hold a few dozen collisions; a model's figures move by a third from one
seed to another (docs/traffic.md §4). ``pool_traffic_evals`` reads the risk logs of evaluations of
the same served model (weights, calibration and flag rule) on nets of other factory seeds and scores
them as one set, exactly as ``traffic-eval`` scores one (:func:`~risk_plugin.judge.traffic_eval.score_rows`
on the concatenated rows, vehicles qualified by evaluation and net): per evaluation, pooled over all
nets, on nets of junction types seen and unseen in training, the warning trade-off of all of them
(per truth, the DPM beside every baseline and the DPM's flag or TTC's warning), the net-bootstrap
interval of the false flags and calm share, the collisions SUMO reported apart from those only the boxes' contact saw
(when every evaluation recorded it), the calibration table and the DPM at other thresholds. It runs
nothing.

Refused, in one line: an evaluation that is not finished, of other weights or another calibration
or flag rule, predicting at another interval, or on a factory seed another evaluation already holds
(the same nets twice).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from risk_plugin.config import is_positive_seconds
from risk_plugin.errors import FieldError, UserError

# what must agree between the evaluations pooled: the served model and how it was run
SERVED_KEYS = ("flag_threshold", "flag_time_constant_s", "samples", "every", "ttc_threshold_s")


@dataclass(frozen=True, kw_only=True)
class TrafficPoolConfig:
    evals: tuple[str, ...]  # traffic-eval output directories of one model
    seed: int = 0  # the net bootstrap's draws
    # the DPM's flag or SUMO's TTC at or below this (s) as served, what `run --brake-or-ttc` brakes on
    # (the decision's dpm_or_ttc as logged); None: TTC's own warning
    union_ttc_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.evals, str) or not self.evals:
            raise FieldError("TrafficPoolConfig", "evals", "must name at least one traffic-eval directory")
        object.__setattr__(self, "evals", tuple(str(e) for e in self.evals))
        dup = sorted({e for e in self.evals if self.evals.count(e) > 1})
        if dup:
            raise FieldError("TrafficPoolConfig", "evals", f"names {dup[0]} twice")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise FieldError("TrafficPoolConfig", "seed", f"must be an integer, got {self.seed!r}")
        if self.union_ttc_s is not None and not is_positive_seconds(self.union_ttc_s):
            raise FieldError("TrafficPoolConfig", "union_ttc_s",
                             f"must be a finite number of seconds > 0, got {self.union_ttc_s!r}")


def _served(report: dict[str, Any]) -> dict[str, Any]:
    plugin = (report.get("config") or {}).get("plugin") or {}
    return {k: plugin.get(k) for k in SERVED_KEYS}


def pool_traffic_evals(config: TrafficPoolConfig, *, out: str | Path) -> dict[str, Any]:
    """See the module docstring; returns the pooled report (also written to ``out``)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.judge.calibrate import eval_log_rows, read_eval_report
    from risk_plugin.judge.traffic_eval import (
        _by_threshold,
        collision_sources,
        judged_decisions,
        net_bootstrap_interval,
        score_by_source,
        score_rows,
    )

    out = check_output_dir(out, what="--out")
    reports = [read_eval_report(e) for e in config.evals]
    first, name0 = reports[0], config.evals[0]
    trained = (first.get("config") or {}).get("trained_junction_types") or []
    seeds: dict[str, str] = {}
    for e, r in zip(config.evals, reports, strict=True):
        if r["model_weights_sha256"] != first["model_weights_sha256"]:
            raise UserError(f"{e} evaluated other weights than {name0} (sha256 {r['model_weights_sha256'][:12]}…, "
                            f"{first['model_weights_sha256'][:12]}…)")
        if r.get("model_calibration") != first.get("model_calibration"):
            raise UserError(f"{e} evaluated the weights with another calibration than {name0}")
        if _served(r) != _served(first):
            diff = [k for k in SERVED_KEYS if _served(r)[k] != _served(first)[k]]
            raise UserError(f"{e} ran the model with another {diff[0]} than {name0} "
                            f"({_served(r)[diff[0]]} vs {_served(first)[diff[0]]})")
        if ((r.get("config") or {}).get("trained_junction_types") or []) != trained:
            raise UserError(f"{e} splits seen and unseen junction types otherwise than {name0}")
        factory = (r.get("config") or {}).get("factory") or {}
        # a net is drawn from the seed, its index and the factory's other fields (junction types, kinds,
        # demand): two evaluations of one seed and otherwise the same factory hold the same first nets
        drawn = json.dumps({k: v for k, v in factory.items() if k != "nets"}, sort_keys=True, default=str)
        if drawn in seeds:
            raise UserError(f"{e} and {seeds[drawn]} both hold nets of factory seed {factory.get('seed')} drawn "
                            "alike (the same nets twice)")
        seeds[drawn] = e
    every = int(_served(first)["every"] or 1)
    evals, tables = [], {"all": [], "in": [], "out": []}
    for i, (e, r) in enumerate(zip(config.evals, reports, strict=True)):
        table = eval_log_rows(e, r, methods=("dpm", "ttc"), qualifier=f"{i}")  # weights checked above
        factory = (r.get("config") or {}).get("factory") or {}
        evals.append({"dir": e, "factory_seed": factory.get("seed"), "nets": len(r["nets"]),
                      "junction_types": factory.get("junction_types"), "scores": score_rows(table, every=every)})
        tables["all"].append(table)
        prefixes = [str(v).split("/", 2)[1] for v in table.column("vehicle_id").to_pylist()]
        seen = pa.array([(r["nets"].get(n) or {}).get("junction_type") in trained for n in prefixes], pa.bool_())
        tables["in"].append(table.filter(seen))
        tables["out"].append(table.filter(pc.invert(seen)))
    pooled = {k: score_rows(pa.concat_tables(ts, promote_options="default"), every=every) for k, ts in tables.items()}
    everything = pa.concat_tables(tables["all"], promote_options="default")
    served = _served(first)
    report = {
        "evals": evals, "model": first.get("model"), "model_weights_sha256": first["model_weights_sha256"],
        "model_calibration": first.get("model_calibration"), "horizon_s": first.get("horizon_s"),
        "served": served, "trained_junction_types": trained,
        "nets": sum(e["nets"] for e in evals),
        "pooled": pooled["all"], "in_distribution": pooled["in"], "out_of_distribution": pooled["out"],
        "pooled_interval": {m: net_bootstrap_interval(everything.filter(pc.equal(everything.column("method"), m)),
                                                      every=every, seed=config.seed)
                            for m in ("dpm", "ttc") if m in pooled["all"]},
        "dpm_by_threshold": _by_threshold(everything, every=every,
                                          time_constant_s=served["flag_time_constant_s"] or 0.0,
                                          served=served["flag_threshold"]),
        "by_collision_source": score_by_source(  # vehicles qualified as eval_log_rows does: evaluation/net/id
            everything, collision_sources({f"{i}/{n}": s for i, r in enumerate(reports) for n, s in r["nets"].items()}),
            every=every),
        "config": {"evals": list(config.evals), "seed": config.seed, "union_ttc_s": config.union_ttc_s,
                   "plugin": {"flag_time_constant_s": served["flag_time_constant_s"]}},
        # the warning trade-off of every net as one set, per truth (as traffic-eval scores one evaluation)
        "decision": judged_decisions(everything, {}, every=every,
                                     time_constant_s=served["flag_time_constant_s"] or 0.0,
                                     union_ttc_s=config.union_ttc_s)["decision"],
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "traffic_pool.json", json.dumps(report, indent=2, default=str) + "\n")
    atomic_write_text(out / "traffic_pool.md", format_pool(report))
    return report


def format_pool(report: dict[str, Any]) -> str:
    from risk_plugin.judge.traffic_eval import format_table

    named = [(f"factory seed {e['factory_seed']}", f"{e['nets']} nets", "", e["scores"]) for e in report["evals"]]
    return format_table(named, report, first_column="evaluation", pooled_name=f"**all {report['nets']} nets**")


CARD_BEGIN = "<!-- traffic-pool: begin -->"
CARD_END = "<!-- traffic-pool: end -->"


def write_pool_card_section(model_dir: str | Path, report: dict[str, Any], command: str) -> Path:
    """Put the pooled table into the model's MODEL_CARD.md (between markers: a rerun replaces it),
    after checking that the evaluations judged this very model (weights and calibration)."""
    from risk_plugin.judge.traffic_eval import put_card_section
    from risk_plugin.model.calibration import from_meta
    from risk_plugin.model.checkpoint import read_meta, weights_sha256
    from risk_plugin.model.shipped import resolve_model_dir

    model_dir = resolve_model_dir(str(model_dir))
    if weights_sha256(model_dir) != report["model_weights_sha256"]:
        raise UserError(f"--card {model_dir}: the evaluations judged other weights")
    cal = from_meta(read_meta(model_dir))
    if (report.get("model_calibration") or None) != (None if cal.is_identity else {"scale": cal.scale, "bias": cal.bias}):
        raise UserError(f"--card {model_dir}: the evaluations judged the weights with another calibration")
    s = report["served"]
    tau = s.get("flag_time_constant_s") or 0.0
    flag_on = f"p_mean's exponential average (time constant {tau:g} s)" if tau else "p_mean"
    seeds = ", ".join(str(e["factory_seed"]) for e in report["evals"])
    section = (f"## Pooled: every held-out evaluation of this model, DPM vs SUMO's TTC on the same runs\n\n"
               f"`{command}`\n\n{report['nets']} nets of factory seeds {seeds} (never trained on; trained junction "
               f"types: {', '.join(report['trained_junction_types'])}), scored as one set; flag at {flag_on} >= "
               f"{s['flag_threshold']}, {s['samples']} MC passes; TTC flags at TTC <= {s['ttc_threshold_s']} s.\n\n"
               f"{format_pool(report)}")
    return put_card_section(model_dir, CARD_BEGIN, CARD_END, section)
