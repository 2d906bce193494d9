"""What each input adds: traffic-evaluations of one model on the same nets, each with some inputs
withheld (``traffic-eval --ablate``, :mod:`risk_plugin.plugin.ablation`), side by side.

Every evaluation must have run the same model on the same nets and traffic (factory, equipment,
seed, duration, passes): SUMO is deterministic and a traffic-eval run has no reaction, so the
traffic is the same in each and only what the model was shown differs. Scored as everything else
is (:mod:`risk_plugin.judge.decision`): ranking (AUROC, AP), the warning at SUMO's TTC's false-onset
rate and at most 10 false onsets per equipped hour, calm frames flagged at the served threshold,
per truth.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from risk_plugin.errors import UserError

SAME = ("model", "factory", "equip_probability", "end_s", "seed")  # config keys every evaluation shares
PLUGIN_SAME = ("samples", "every", "seed", "flag_threshold", "flag_time_constant_s")
TRUTHS = ("rule", "sumo")
BUDGET_PER_HOUR = 10.0


def label(report: dict[str, Any]) -> str:
    ablate = (report.get("config") or {}).get("plugin", {}).get("ablate") or []
    return "all inputs" if not ablate else "without " + " + ".join(ablate)


def _row(report: dict[str, Any], truth: str) -> dict[str, Any]:
    decision = (report.get("decision") or {}).get(truth)
    if decision is None:
        raise UserError(f"the evaluation has no decision for the {truth} truth (an older traffic-eval): rerun it")
    dpm = decision["methods"]["dpm"]
    at_budget = next((p for p in dpm["operating_points"] if p["budget_per_hour"] == BUDGET_PER_HOUR), None)
    head = decision.get("headline") or {}
    at_ttc = head.get("dpm") or {}
    pooled = report["pooled"]["dpm"]
    return {"collisions": dpm["as_logged"]["collisions"], "auroc": pooled.get("auroc"), "ap": pooled.get("average_precision"),
            "calm_flagged_share": pooled.get("calm_flagged_share"),
            "ttc_false_onsets_per_hour": head.get("false_onsets_per_hour"),
            "at_ttc_rate_warned": at_ttc.get("warned"), "at_ttc_rate_warned_1s": at_ttc.get("warned_1s"),
            "at_ttc_rate_mean_lead_s": at_ttc.get("mean_lead_s"),
            "ttc_warned": head.get("reference_warned"), "ttc_warned_1s": head.get("reference_warned_1s"),
            "ttc_mean_lead_s": head.get("reference_mean_lead_s"),
            "budget_warned_1s": None if at_budget is None else at_budget["warned_1s"],
            "as_served_warned": dpm["as_logged"]["warned"], "as_served_false_onsets_per_hour":
                dpm["as_logged"]["false_onsets_per_hour"]}


def ablation_table(directories: Sequence[str | Path]) -> dict[str, Any]:
    """The rows of each evaluation (its label from its ``--ablate``) per truth; one line naming the
    first difference when the evaluations did not run the same model on the same traffic."""
    if not directories:
        raise UserError("no evaluations given")
    from risk_plugin.judge.calibrate import read_eval_report

    reports = [(str(d), read_eval_report(d)) for d in directories]
    first_dir, first = reports[0]
    for d, r in reports[1:]:
        for key in SAME:
            if r["config"].get(key) != first["config"].get(key):
                raise UserError(f"{d} and {first_dir} differ in {key}: an ablation compares one model on the same traffic")
        for key in PLUGIN_SAME:
            if r["config"]["plugin"].get(key) != first["config"]["plugin"].get(key):
                raise UserError(f"{d} and {first_dir} differ in plugin.{key}: an ablation compares one served model")
        if r.get("model_weights_sha256") != first.get("model_weights_sha256"):
            raise UserError(f"{d} and {first_dir} judged different weights")
    labels = [label(r) for _, r in reports]
    dup = next((x for x in labels if labels.count(x) > 1), None)
    if dup is not None:
        raise UserError(f"two evaluations are both {dup!r}")
    rows = [{"label": lab, "dir": d, **{t: _row(r, t) for t in TRUTHS}} for lab, (d, r) in zip(labels, reports, strict=True)]
    factory = first["config"]["factory"]
    return {"model": first["config"].get("model"), "nets": len(first.get("nets") or ()), "factory_seed": factory.get("seed"),
            "junction_types": factory.get("junction_types"), "end_s": first["config"].get("end_s"),
            "equip_probability": first["config"].get("equip_probability"), "budget_per_hour": BUDGET_PER_HOUR,
            "rows": rows}


def _f(v: Any, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def ablation_markdown(res: dict[str, Any]) -> str:
    lines = [f"What each input adds (mean ablation: the model is not retrained; each withheld input is replaced by its "
             f"training average at every prediction): {res['nets']} held-out nets of factory seed {res['factory_seed']} "
             f"({', '.join(res['junction_types'] or ())}), {res['end_s']:g} s each, {100 * res['equip_probability']:.0f} % "
             f"equipped, the same traffic in every row. AUROC and AP rank every prediction against any contact within "
             f"5 s (the evaluation's pooled table), the same in both truths' tables.", ""]
    for truth in TRUTHS:
        ref = res["rows"][0][truth]
        lines += [f"{'Rule' if truth == 'rule' else 'SUMO-reported'} collisions ({ref['collisions']}); SUMO's TTC as served "
                  f"warns {_f(ref['ttc_warned'], 'd')} ({_f(ref['ttc_warned_1s'], 'd')} ≥ 1 s ahead) at "
                  f"{_f(ref['ttc_false_onsets_per_hour'], '.1f')} false onsets / h, mean lead {_f(ref['ttc_mean_lead_s'], '.2f')} s:",
                  "", "| inputs | AUROC | AP | at TTC's rate: warned (≥ 1 s) | mean lead s | ≥ 1 s ahead at ≤ "
                  f"{res['budget_per_hour']:g} / h | as served: warned, false onsets / h | calm frames flagged |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in res["rows"]:
            r = row[truth]
            lines.append(f"| {row['label']} | {_f(r['auroc'], '.3f')} | {_f(r['ap'], '.3f')} | "
                         f"{_f(r['at_ttc_rate_warned'], 'd')} ({_f(r['at_ttc_rate_warned_1s'], 'd')}) | "
                         f"{_f(r['at_ttc_rate_mean_lead_s'], '.2f')} | {_f(r['budget_warned_1s'], 'd')} | "
                         f"{r['as_served_warned']}, {r['as_served_false_onsets_per_hour']:.1f} | "
                         f"{_f(None if r['calm_flagged_share'] is None else 100 * r['calm_flagged_share'], '.2f')} % |")
        lines.append("")
    return "\n".join(lines)
