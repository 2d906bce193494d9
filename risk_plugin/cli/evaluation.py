"""``risk-plugin delay-sweep`` (the scenarios' collision share by delay, docs/scenarios.md) and
``risk-plugin plugin-eval`` (models inside SUMO on whole scenario runs: flags by episode part, lead time)."""
from __future__ import annotations

import argparse
from typing import Any

from risk_plugin.cli.args import (
    MODEL_VCLASSES_TEXT,
    add_command,
    csv_list,
    default_of,
    equip_vclasses,
    float_list,
    int_range,
    option,
    print_json,
)


# -- delay-sweep ------------------------------------------------------------------------------
def add_delay_sweep(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "delay-sweep", help="collision share of the four scenarios by ego delay (Markdown)",
                    description="Runs every built-in scenario (SUMO only, no rendering) for seeds 0..N-1 at "
                                "each delay and prints a Markdown report: the collision share per delay, then "
                                "the crossing scenarios by delay relative to each seed's conflict delay "
                                "(the tables of docs/scenarios.md).")
    option(p, "--seeds", type=int, field="DelaySweepConfig.seeds", help="seeds per delay (0..N-1)")
    option(p, "--delays", type=float_list, field="DelaySweepConfig.delays_s", help="ego delays in s, comma list")
    p.set_defaults(func=_cmd_delay_sweep)


def _cmd_delay_sweep(args: argparse.Namespace) -> int:
    from risk_plugin.sim.delay_sweep import DelaySweepConfig, report

    print(report(DelaySweepConfig(seeds=args.seeds, delays_s=args.delays)), flush=True)
    return 0


# -- plugin-eval ------------------------------------------------------------------------------
def add_plugin_eval(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "plugin-eval", help="models inside SUMO on whole scenario runs: flags by episode part, "
                    "lead time; compares models",
                    description="For each model and seed, runs the plugin (the ego equipped) on each crossing "
                                "scenario at its sampled conflict delay (a collision) and 1.5 s later (a miss), "
                                "headon_miss at delays 0, 1 and 2 s and headon_collision at 1 s. Prints one JSON "
                                "line per run, then one summary line per (model, scenario, outcome): the share of "
                                "20 Hz frames flagged (p_mean >= 0.5) over the whole run, more than 5 s before "
                                "the event, in the last 5 s and after it, and for collisions the sustained lead "
                                "(how long before the collision the flag went up and stayed up).\n\n"
                                "The event is the collision, or the closest approach of the unperturbed episode "
                                "for a miss.")
    option(p, "models", nargs="*", field="PluginEvalConfig.models", default_text="the shipped model",
           metavar="MODEL", help="model directories")
    option(p, "--seeds", type=int_range, field="PluginEvalConfig.seeds", help="e.g. 101-104 or 1,5,9")
    option(p, "--samples", type=int, field=("PluginEvalConfig.samples", "PluginConfig.samples"),
           help="MC passes per prediction")
    option(p, "--scenarios", type=csv_list, field="PluginEvalConfig.scenarios",
           help="comma list: only these scenarios' cases")
    p.set_defaults(func=_cmd_plugin_eval)


def _cmd_plugin_eval(args: argparse.Namespace) -> int:
    from risk_plugin.judge.plugin_eval import PluginEvalConfig, run_evaluation

    cfg = PluginEvalConfig(models=tuple(args.models), seeds=tuple(args.seeds), samples=args.samples,
                           scenarios=tuple(args.scenarios))
    run_evaluation(cfg, emit=print_json)
    return 0


# -- the uncertainty options of run / sweep / traffic-eval ----------------------------------------
def uncertainty_options(p: Any) -> None:
    option(p, "--signals", field="PluginConfig.signals", convert=",".join, default_text="none",
           help="extra uncertainty signals logged as columns of their own: gal_std (the spread of --gal-samples "
                "passes with Gal-scope masks), ood_hidden (the familiarity of the head's hidden layer)")
    option(p, "--gal-samples", type=int, field="PluginConfig.gal_samples", help="passes of the gal_std signal")
    option(p, "--image-fault", field="PluginConfig.image_fault",
           help="a camera fault put on the images before the model sees them: none, dark, blur, noise, drop:CAMERA")
    option(p, "--ablate", field="PluginConfig.ablate", convert=",".join, default_text="none",
           help="inputs withheld from the model, each replaced by its training average (what each input adds): "
                "cameras or one camera's name, ego, radar, road, conflict, comma-separated")


def uncertainty_fields(args: Any) -> dict[str, Any]:
    """The fields of PluginConfig that :func:`uncertainty_options` sets (also --ablate: what the model is shown)."""
    return {"signals": csv_list(args.signals), "gal_samples": args.gal_samples, "image_fault": args.image_fault,
            "ablate": csv_list(args.ablate)}


# -- traffic-eval -----------------------------------------------------------------------------
def add_traffic_eval(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "traffic-eval", help="judge a model by net: the plugin on held-out factory nets, DPM vs TTC",
                    description="Builds --nets factory nets with --factory-seed (none of them a training net), "
                                "runs the plugin on each with --equip-probability equipped and scores the DPM and "
                                "SUMO's TTC on the same runs: AUROC, AP, warned collisions, mean lead, false flags "
                                "per equipped hour, calm frames flagged and mean p_std, per net and pooled (seen vs "
                                "unseen junction types). Writes OUT/traffic_eval.md and .json; a killed evaluation "
                                "resumes (finished nets are kept).")
    p.add_argument("--out", required=True, help="evaluation directory")
    option(p, "--model", default=None, field="TrafficEvalConfig.model", default_text="the shipped model",
           help="model directory or name")
    def factory_default(name: str, convert: Any = None) -> Any:  # the held-out factory's defaults
        return default_of("TrafficEvalConfig.factory",
                          convert=lambda f: getattr(f, name) if convert is None else convert(getattr(f, name)))

    def plugin_default(name: str) -> Any:
        return default_of("TrafficEvalConfig.plugin", convert=lambda c: getattr(c, name))

    option(p, "--nets", type=int, default=factory_default("nets"), field="FactoryConfig.nets", help="held-out nets")
    option(p, "--factory-seed", type=int, default=factory_default("seed"), field="FactoryConfig.seed",
           help="the held-out nets' factory seed (training used another)")
    option(p, "--junction-types", default=factory_default("junction_types", ",".join), field="FactoryConfig.junction_types",
           help="junction types the held-out nets draw from")
    option(p, "--kinds", default=factory_default("kinds", ",".join), field="FactoryConfig.kinds",
           help="net kinds the held-out nets draw from, round-robin (grid, spider, random, junction)")
    option(p, "--trained-junction-types", field="TrafficEvalConfig.trained_junction_types", convert=",".join,
           help="junction types the model was trained on (the rest count as out of distribution)")
    option(p, "--insert-until", type=float, default=factory_default("insert_until_s"), field="FactoryConfig.insert_until_s", help="departures stop here, s")
    from risk_plugin.cli.data import user_net_options

    user_net_options(p)
    option(p, "--end", type=float, field="TrafficEvalConfig.end_s", help="each run ends here, s")
    option(p, "--equip-probability", type=float, field="TrafficEvalConfig.equip_probability",
           help="share of vehicles equipped (seeded per vehicle)")
    option(p, "--equip-vclass", field="TrafficEvalConfig.equip_vclasses", default=None,
           default_text=MODEL_VCLASSES_TEXT, help="the vClasses --equip-probability draws from, or all")
    option(p, "--samples", type=int, default=plugin_default("samples"), help="MC passes per prediction")
    option(p, "--every", type=int, default=None,
           default_text="the model's (model.json serving.every: the interval it was judged at), else 1",
           help="predict every k-th 20 Hz frame")
    option(p, "--flag-time-constant", type=float, default=plugin_default("flag_time_constant_s"),
           default_text="the model's (model.json serving.flag_time_constant_s), else 0",
           help="s: flag on an exponential average of each vehicle's p_mean (0: on each prediction)")
    option(p, "--seed", type=int, field="TrafficEvalConfig.seed", help="SUMO, equipment and MC seed")
    option(p, "--baselines", default=default_of("TrafficEvalConfig.plugin", convert=lambda c: ",".join(c.baselines)),
           help="comma list of the baselines run beside the DPM: ttc, drac, pet (SUMO's SSM device), ttc2d")
    uncertainty_options(p)
    p.add_argument("--features", action="store_true",
                   help="also keep every prediction's fused features (OUT/runs/<net>.features.npz), what "
                        "`risk-plugin familiarity` fits a model's familiarity on")
    p.add_argument("--truth", default="rule", metavar="TRUTH",
                   help="the collisions the warning trade-off's headline counts: rule, sumo or any (every truth "
                        "is scored in the JSON) (default: rule)")
    p.add_argument("--card", action="store_true",
                   help="also write the by-net table into --model's MODEL_CARD.md (replacing an earlier one)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_cmd_traffic_eval)


def _cmd_traffic_eval(args: argparse.Namespace) -> int:
    import sys

    from risk_plugin.cli.data import user_net_fields
    from risk_plugin.data.factory import FactoryConfig
    from risk_plugin.judge.traffic_eval import TrafficEvalConfig, run_traffic_eval
    from risk_plugin.plugin.config import PluginConfig, served_every

    every = args.every if args.every is not None else served_every(args.model)
    cfg = TrafficEvalConfig(
        model=args.model, factory=FactoryConfig(nets=args.nets, seed=args.factory_seed,
                                                junction_types=csv_list(args.junction_types), kinds=csv_list(args.kinds),
                                                insert_until_s=args.insert_until, **user_net_fields(args)),
        trained_junction_types=csv_list(args.trained_junction_types), equip_probability=args.equip_probability,
        equip_vclasses=equip_vclasses(args.equip_vclass, args.model),
        end_s=args.end, seed=args.seed, plugin=PluginConfig(samples=args.samples, every=every,
                                                            flag_time_constant_s=args.flag_time_constant,
                                                            baselines=csv_list(args.baselines),
                                                            **uncertainty_fields(args)))
    from risk_plugin.sim.contacts import check_truth

    check_truth(args.truth)
    if args.card and args.model is None:
        from risk_plugin.errors import UserError

        raise UserError("--card needs --model DIR (the shipped model's card is package data)")
    report = run_traffic_eval(cfg, out=args.out, log=lambda m: print(m, file=sys.stderr, flush=True), truth=args.truth,
                              features=args.features)
    if args.card:
        from risk_plugin.cli.model import command_line
        from risk_plugin.judge.traffic_eval import write_card_section

        write_card_section(args.model, report, command_line(args, ["risk-plugin", "traffic-eval"]))
    if args.json:
        print_json(report)
    else:
        from risk_plugin.judge.traffic_eval import format_report

        print(format_report(report), end="")
    return 0


# -- traffic-pool -------------------------------------------------------------------------------
def add_traffic_pool(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "traffic-pool", help="pool several traffic-eval directories of one model into one table",
                    description="Reads the risk logs of traffic-eval directories of one served model (the same "
                                "weights, calibration and flag rule) on nets of other factory seeds and scores "
                                "them as one set: per evaluation, pooled over all their nets, on seen and unseen "
                                "junction types, DPM vs SUMO's TTC. Runs nothing. Writes OUT/traffic_pool.md and "
                                ".json.")
    option(p, "--evals", required=True, type=csv_list, default=None, field="TrafficPoolConfig.evals",
           help="comma list of traffic-eval directories of one model")
    p.add_argument("--out", required=True, help="the pooled report's directory")
    option(p, "--seed", type=int, field="TrafficPoolConfig.seed", help="the net bootstrap's seed")
    option(p, "--union-ttc", type=float, field="TrafficPoolConfig.union_ttc_s", metavar="S",
           default_text="none: TTC's own warning",
           help="score dpm_or_ttc as served as the DPM's flag or TTC <= S s (what run --brake-or-ttc S brakes on)")
    p.add_argument("--card", default=None, metavar="MODEL_DIR",
                   help="also write the pooled table into MODEL_DIR's MODEL_CARD.md (replacing an earlier one); "
                        "MODEL_DIR must hold the weights and calibration the evaluations judged")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_cmd_traffic_pool)


def _cmd_traffic_pool(args: argparse.Namespace) -> int:
    from risk_plugin.judge.traffic_pool import (
        TrafficPoolConfig,
        format_pool,
        pool_traffic_evals,
        write_pool_card_section,
    )

    if args.card is not None:  # refused before anything is written
        from risk_plugin.model.shipped import resolve_model_dir

        resolve_model_dir(args.card)
    report = pool_traffic_evals(TrafficPoolConfig(evals=tuple(args.evals), seed=args.seed, union_ttc_s=args.union_ttc), out=args.out)
    if args.card is not None:
        from risk_plugin.cli.model import command_line

        write_pool_card_section(args.card, report, command_line(args, ["risk-plugin", "traffic-pool"]))
    if args.json:
        print_json(report)
    else:
        print(format_pool(report), end="")
    return 0


# -- calibrate ----------------------------------------------------------------------------------
def add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "calibrate", help="fit a model's risk to whole traffic runs and choose its flag threshold",
                    description="Reads the risk logs of one or more traffic-eval directories of --model (whole runs: "
                                "every equipped vehicle's predictions and the collisions that followed) and fits Platt "
                                "scaling of each MC pass's logit, so that p_mean is the chance of a collision within "
                                "the horizon on those runs. Then picks the flag rule: on each prediction, or on the "
                                "model's own average of them, the lowest threshold whose false flags per equipped-"
                                "vehicle hour and share of calm frames flagged stay within --max-false-flags-per-hour "
                                "and --max-calm-flagged-share with --confidence over nets like those (a bootstrap "
                                "of the nets); of the two, the one that warns of more "
                                "collisions. Writes a new model directory: the same weights, model.json calibration "
                                "and serving, and its card. Fit on nets you will not judge it on: traffic-eval "
                                "refuses the factory seed it was calibrated with.")
    option(p, "--model", default=None, field="CalibrateConfig.model", default_text="the shipped model",
           help="model directory or name")
    option(p, "--evals", required=True, type=csv_list, default=None, field="CalibrateConfig.evals",
           help="comma list of traffic-eval directories of --model")
    p.add_argument("--out", required=True, help="the calibrated model's directory")
    option(p, "--max-false-flags-per-hour", type=float, field="CalibrateConfig.max_false_flags_per_hour",
           help="the operating point: false flags per equipped-vehicle hour on those runs")
    option(p, "--max-calm-flagged-share", type=float, field="CalibrateConfig.max_calm_flagged_share",
           help="the operating point: share of calm vehicles' frames flagged on those runs")
    option(p, "--confidence", type=float, field="CalibrateConfig.confidence",
           help="both bounds must hold with this confidence over nets like those (the quantile of the pooled "
                "rates over a bootstrap of the nets); 0: on the runs' point estimates")
    option(p, "--bootstrap-resamples", type=int, field="CalibrateConfig.bootstrap_resamples",
           help="draws of the nets for --confidence")
    option(p, "--seed", type=int, field="CalibrateConfig.seed", help="the bootstrap's seed")
    option(p, "--react-on", field="CalibrateConfig.react_on", choices=("p_q05", "p_mean", "flag"),
           default_text="the model's serving.react_on, else p_q05",
           help="what `run --react brake` with the calibrated model brakes on: p_q05 or p_mean at the chosen "
                "threshold, or the flag itself (model.json serving.react_on)")
    p.add_argument("--json", action="store_true", help="print what was written as one JSON object")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import sys

    from risk_plugin.cli.model import command_line
    from risk_plugin.judge.calibrate import CalibrateConfig, calibrate

    cfg = CalibrateConfig(model=args.model, evals=tuple(args.evals),
                          max_false_flags_per_hour=args.max_false_flags_per_hour,
                          max_calm_flagged_share=args.max_calm_flagged_share, confidence=args.confidence,
                          bootstrap_resamples=args.bootstrap_resamples, seed=args.seed, react_on=args.react_on)
    written = calibrate(cfg, out=args.out, command=command_line(args, ["risk-plugin", "calibrate"]),
                        log=lambda m: print(m, file=sys.stderr, flush=True))
    if args.json:
        print_json(written)
    else:
        from risk_plugin.judge.traffic_eval import fmt_value as fmt

        c, choice = written["calibration"], written["calibration"]["flag_threshold_choice"]
        print(f"calibration scale {c['scale']:.4f} bias {c['bias']:.4f}: mean p {c['mean_p_before']:.4f} -> "
              f"{c['mean_p_after']:.4f} (collision within {c['horizon_s']:g} s: {c['positive_share']:.4f} of "
              f"{c['rows']} rows)")
        tau = choice["time_constant_s"]
        print(f"flag on {f'the {tau:g}-s average of p_mean' if tau else 'each p_mean'} >= {choice['threshold']:g}: "
              f"{choice['warned_collisions']} / {choice['collisions']} "
              f"collisions warned, lead {fmt(choice['mean_lead_time_s'], '.2f')} s, "
              f"{choice['false_flags_per_hour']:.1f} false flags / h, {fmt(choice['calm_flagged_share'], '.4f')} of "
              f"calm frames flagged" + (f" (at {choice['confidence']:g} over the {choice['nets']} nets: "
                                         f"{choice['false_flags_per_hour_bound']:.1f} / h, "
                                         f"{choice['calm_flagged_share_bound']:.4f})" if choice["confidence"] else ""))
    return 0


# -- contacts ---------------------------------------------------------------------------------
def add_contacts(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "contacts", help="the contacts of traffic-eval runs by kind, with bird's-eye contact sheets",
                    description="Reads the contacts traffic-eval recorded (each vehicle's first contact: kind, "
                                "vehicle classes, relative speed, overlap, who saw it), writes OUT/contacts.md with "
                                "the kinds table, and replays each net's SUMO run to draw --per-kind of each kind "
                                "from above (OUT/contacts_<kind>.png).")
    p.add_argument("evals", help="comma list of traffic-eval directories")
    p.add_argument("--out", required=True, help="folder for contacts.md and the sheets")
    p.add_argument("--per-kind", type=int, default=4, help="contacts drawn per kind (default: 4)")
    p.add_argument("--seed", type=int, default=0, help="which contacts are drawn (default: 0)")
    p.add_argument("--json", action="store_true", help="print the kinds table as one JSON object")
    p.set_defaults(func=_cmd_contacts)


def _cmd_contacts(args: argparse.Namespace) -> int:
    import sys

    from risk_plugin.judge.contact_sheets import contact_sheets
    from risk_plugin.sim.contacts import contact_kinds_markdown

    res = contact_sheets(list(csv_list(args.evals)), out=args.out, per_kind=args.per_kind, seed=args.seed,
                         log=lambda m: print(m, file=sys.stderr, flush=True))
    if args.json:
        print_json(res)
    else:
        print(contact_kinds_markdown(res["kinds"]), end="")
        print(f"sheets: {', '.join(res['sheets'])}")
    return 0


# -- warning-fit -----------------------------------------------------------------------------
def add_warning_fit(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.judge.warning_fit import (
        DEFAULT_BUDGET_PER_HOUR,
        DEFAULT_LEAD_S,
        DEFAULT_TARGET_HORIZON_S,
    )

    p = add_command(sub, "warning-fit", help="fit the warning head (when to warn, learned for the event) on traffic-eval runs",
                    description="Reads the risk logs of --evals (traffic-eval runs of --model, without reaction) and "
                                "fits the warning head: a small net over the DPM's risk and SUMO's readings of the same "
                                "vehicle (TTC, DRAC, PET, 2-D TTC), each with its change and recent maximum, trained to "
                                "rise --lead to --target-horizon seconds before a collision of --truth. Its threshold "
                                "warns the most collisions at least --lead ahead within --budget false onsets per "
                                "equipped hour on those runs. Writes a copy of the model with it (warning.safetensors, "
                                "model.json warning): served, risk.flag is the head's. --judge scores it on other "
                                "traffic-evals, offline exactly as served, beside the DPM and SUMO's TTC.")
    p.add_argument("--model", default=None, help="model directory or name (default: the shipped model)")
    p.add_argument("--evals", required=True, type=csv_list, help="comma list of traffic-eval directories to fit on")
    p.add_argument("--out", required=True, help="the fitted model's directory")
    p.add_argument("--judge", type=csv_list, default=(), help="comma list of traffic-eval directories to judge it on")
    p.add_argument("--truth", default="rule", help="the collisions it learns: rule, sumo or any (default: rule)")
    p.add_argument("--lead", type=float, default=DEFAULT_LEAD_S,
                   help=f"s: a warning later than this before the collision is too late (default: {DEFAULT_LEAD_S:g})")
    p.add_argument("--target-horizon", type=float, default=DEFAULT_TARGET_HORIZON_S,
                   help=f"s: the earliest the head is taught to rise (default: {DEFAULT_TARGET_HORIZON_S:g})")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET_PER_HOUR,
                   help=f"false warning onsets per equipped hour the threshold may cost (default: {DEFAULT_BUDGET_PER_HOUR:g})")
    p.add_argument("--seed", type=int, default=0, help="the head's initialisation and batch order (default: 0)")
    p.add_argument("--sensors", type=csv_list, default=(),
                   help="comma list of the model's sensors the head reads as well, from the runs' dpm rows: "
                        "conflict, radar, road (default: none)")
    p.add_argument("--cv", action="store_true",
                   help="also judge the fit out of sample: each of --evals by a head fitted on the others, pooled "
                        "(as many fits again as --evals)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_cmd_warning_fit)


def _cmd_warning_fit(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from risk_plugin.cli.model import command_line
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.judge.warning_fit import judge_head, judge_markdown, write_warning_model
    from risk_plugin.sim.contacts import check_truth
    from risk_plugin.sim.frames import sensor_group_columns

    check_truth(args.truth)
    sensor_group_columns(args.sensors)  # an unknown sensor group: one line before anything is read
    out = check_output_dir(args.out, what="--out")
    for d in args.judge:  # before the fit: a judge set that is not there fails now, not after it
        if not (Path(d) / "traffic_eval.json").is_file():
            from risk_plugin.errors import UserError

            raise UserError(f"--judge {d}: no traffic_eval.json (not a traffic-eval directory, or unfinished)")
    if args.cv:  # before the fit, not after it
        from risk_plugin.judge.warning_fit import require_folds

        require_folds(args.evals)
    command = command_line(args, ["risk-plugin", "warning-fit"])
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    fit = {"truth": args.truth, "lead_s": args.lead, "target_horizon_s": args.target_horizon,
           "budget_per_hour": args.budget, "seed": args.seed, "sensors": args.sensors}
    head = write_warning_model(args.model, args.evals, out, command=command, log=say, **fit)
    point = head.block["in_sample"]
    res: dict = {"command": command, "threshold": head.threshold, "in_sample": point}
    reads = "the DPM's risk, SUMO's TTC, DRAC, PET and 2-D TTC" + \
        "".join(f" and the {g} sensor" for g in head.sensors)
    text = (f"`{command}`\n\nThe warning head (it reads {reads}): fitted on {head.block['nets']} nets "
            f"({head.block['rows']} predictions); "
            f"risk.flag = warning >= {head.threshold:.4g}, chosen there: {point['warned']} of {point['collisions']} "
            f"collisions warned, {point['warned_in_time']} at least {args.lead:g} s ahead, "
            f"{point['false_onsets_per_hour']:.1f} false onsets per equipped hour (in sample).\n\n")
    if args.cv:
        from risk_plugin.judge.warning_fit import cross_validate

        res["cv"] = cross_validate(args.evals, log=say, **fit)
        text += judge_markdown(res["cv"]) + "\n"
    if args.judge:
        res["judged"] = judge_head(args.judge, head)
        text += judge_markdown(res["judged"])
    atomic_write_text(Path(out) / "warning_fit.json", json.dumps(res, indent=2) + "\n")
    atomic_write_text(Path(out) / "warning_fit.md", text)
    from risk_plugin.judge.traffic_eval import put_card_section

    if (Path(out) / "MODEL_CARD.md").is_file():
        put_card_section(out, "<!-- warning: begin -->", "<!-- warning: end -->", "## The warning head\n\n" + text)
    print_json(res) if args.json else print(text, end="")
    return 0


# -- ablation --------------------------------------------------------------------------------
def add_ablation(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "ablation", help="what each input adds: traffic-evals of one model with inputs withheld, side by side",
                    description="Reads traffic-eval directories of one model on the same nets and traffic, each run "
                                "with its own --ablate (one without: all inputs), and scores them side by side per "
                                "truth: AUROC, AP, the warning at SUMO's TTC's false-onset rate and at most 10 per "
                                "equipped hour, calm frames flagged. Writes OUT/ablation.md and .json.")
    p.add_argument("evals", nargs="+", help="traffic-eval directories (the first is the reference row)")
    p.add_argument("--out", required=True, help="where ablation.md and .json go")
    p.add_argument("--card", default=None, metavar="MODEL_DIR", help="also put the table into this model's MODEL_CARD.md")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_cmd_ablation)


def _cmd_ablation(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from risk_plugin.cli.model import command_line
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.judge.ablation import ablation_markdown, ablation_table

    out = check_output_dir(args.out, what="--out")
    res = ablation_table(args.evals)
    res["command"] = command_line(args, ["risk-plugin", "ablation"])
    text = f"`{res['command']}`\n\n" + ablation_markdown(res)
    if args.card:
        from risk_plugin.judge.traffic_eval import put_card_section

        put_card_section(args.card, "<!-- ablation: begin -->", "<!-- ablation: end -->", "## What each input adds\n\n" + text)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(out) / "ablation.json", json.dumps(res, indent=2) + "\n")
    atomic_write_text(Path(out) / "ablation.md", text)
    print_json(res) if args.json else print(text, end="")
    return 0


# -- familiarity / uncertainty -------------------------------------------------------------------
def add_familiarity(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.model.domain import DEFAULT_RADIUS_M, DEFAULT_TOLERANCE
    from risk_plugin.model.familiarity import DEFAULT_COMPONENTS, DEFAULT_QUANTILE

    p = add_command(sub, "familiarity", help="fit a model's familiarity (risk.ood) on the features of traffic-eval runs",
                    description="Reads the fused features every prediction of --evals kept (traffic-eval --features, "
                                "run with --model), fits a probabilistic-PCA Gaussian to them and writes a copy of the "
                                "model with it (familiarity.safetensors, model.json familiarity). Served, each "
                                "window gets risk.ood: its Mahalanobis distance over the --quantile of the fitted "
                                "windows' own (>= 1: less familiar than that share of them). Fit on familiar "
                                "traffic you will not judge it on.")
    p.add_argument("--model", default=None, help="model directory or name (default: the shipped model)")
    p.add_argument("--evals", required=True, type=csv_list, help="comma list of traffic-eval --features directories")
    p.add_argument("--out", required=True, help="the fitted model's directory")
    p.add_argument("--components", type=int, default=DEFAULT_COMPONENTS,
                   help=f"leading components the Gaussian keeps (default: {DEFAULT_COMPONENTS})")
    p.add_argument("--quantile", type=float, default=DEFAULT_QUANTILE,
                   help=f"the fitted windows' quantile where ood is 1 (default: {DEFAULT_QUANTILE})")
    p.add_argument("--per-class", action="store_true",
                   help="one Gaussian for the windows a collision follows within the horizon and one for the rest "
                        "(a window scores under the class it is nearer): rare dangerous windows are not unfamiliar")
    p.add_argument("--per-camera", action="store_true",
                   help="one Gaussian per camera (its columns of the ConvLSTM output); a window scores by its least "
                        "familiar camera, so one dead or unlike camera is not averaged away")
    p.add_argument("--no-domain", dest="domain", action="store_false",
                   help="leave out the driving domain: the junction types, vehicle classes and driver parameters of "
                        "the --evals nets (each replayed in SUMO), which risk.ood otherwise also checks around each "
                        "vehicle")
    p.add_argument("--domain-tolerance", type=float, default=DEFAULT_TOLERANCE,
                   help="how far outside a fitted parameter range counts as 1, as a share of the range's magnitude")
    p.add_argument("--domain-radius", type=float, default=DEFAULT_RADIUS_M,
                   help="m around a vehicle whose other vehicles the domain checks (the radar's reach)")
    p.set_defaults(func=_cmd_familiarity)


def _cmd_familiarity(args: argparse.Namespace) -> int:
    import sys

    from risk_plugin.cli.model import command_line
    from risk_plugin.errors import UserError
    from risk_plugin.judge.uncertainty import write_fitted_model

    if args.components < 1:
        raise UserError(f"--components must be >= 1, got {args.components}")
    if not 0.5 <= args.quantile < 1.0:  # before any features are read
        raise UserError(f"--quantile must be in [0.5, 1), got {args.quantile}")
    import math

    if not (args.domain_tolerance > 0 and math.isfinite(args.domain_tolerance)):
        raise UserError(f"--domain-tolerance must be > 0, got {args.domain_tolerance}")
    if not (args.domain_radius >= 0 and math.isfinite(args.domain_radius)):
        raise UserError(f"--domain-radius must be >= 0 m, got {args.domain_radius}")
    block = write_fitted_model(args.model, args.evals, args.out, components=args.components, quantile=args.quantile,
                               command=command_line(args, ["risk-plugin", "familiarity"]), per_class=args.per_class,
                               per_camera=args.per_camera, domain=args.domain,
                               domain_tolerance=args.domain_tolerance, domain_radius_m=args.domain_radius,
                               log=lambda m: print(m, file=sys.stderr, flush=True))
    print(f"familiarity of {block['rows']} windows ({block['nets']} nets) written to {args.out}")
    return 0


def _kind_dirs(text: str) -> dict[str, str]:
    """``--unfamiliar``'s KIND=DIR list (an argparse type: a bad item is argparse's one-line error)."""
    out: dict[str, str] = {}
    for item in csv_list(text):
        kind, sep, d = item.partition("=")
        if not sep or not kind or not d:
            raise argparse.ArgumentTypeError(f"takes KIND=DIR items, got {item!r}")
        if kind in out:
            raise argparse.ArgumentTypeError(f"names kind {kind!r} twice")
        out[kind] = d
    return out


def add_uncertainty(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.judge.uncertainty import SIGNALS

    p = add_command(sub, "uncertainty", help="judge uncertainty signals: detector of the unfamiliar, guard on the risk",
                    description="Scores each uncertainty signal (p_std, mode, gal_std, ood, ood_hidden) on traffic-eval "
                                "runs of --model: as a detector (AUROC, the --familiar windows against each "
                                "--unfamiliar kind's) and as a guard (the DPM's warning trade-off on the windows "
                                "the signal calls certain against all, and with SUMO's TTC deciding where it "
                                "calls them uncertain). ood needs the runs' --features and a model with a "
                                "familiarity fit. Writes OUT/uncertainty.md and .json.")
    p.add_argument("--model", default=None, help="a model with a familiarity fit (risk-plugin familiarity)")
    p.add_argument("--familiar", required=True, help="traffic-eval directory of familiar held-out traffic")
    p.add_argument("--unfamiliar", required=True, type=_kind_dirs, metavar="KIND=DIR,...",
                   help="the unfamiliar kinds, each a traffic-eval directory, e.g. allway=runs/a,osm=runs/o")
    p.add_argument("--signals", type=csv_list, default=",".join(SIGNALS), help="signals to score (default: all)")
    p.add_argument("--truth", default="rule", help="the collisions the trade-off counts: rule, sumo or any")
    p.add_argument("--score", default="served",
                   help="what the guard judges: served (the warning head's score where the model has one) or p_mean")
    p.add_argument("--fallback-hold", type=float, default=None,
                   help="s a vehicle stays on TTC after an uncertain window in the offline fallback (default: run's, 2)")
    p.add_argument("--out", required=True, help="where uncertainty.md and .json go")
    p.add_argument("--card", action="store_true", help="also put the tables into --model's MODEL_CARD.md")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_cmd_uncertainty)


def _cmd_uncertainty(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from risk_plugin.errors import UserError
    from risk_plugin.files import atomic_write_text, check_output_dir
    from risk_plugin.judge.uncertainty import SCORES, SIGNALS, judge_uncertainty, uncertainty_markdown
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.config import model_vclasses
    from risk_plugin.sim.contacts import check_truth

    unknown = [s for s in args.signals if s not in SIGNALS]
    if unknown:
        raise UserError(f"unknown signal(s) {', '.join(unknown)}: choose from {', '.join(SIGNALS)}")
    if args.score not in SCORES:
        raise UserError(f"unknown --score {args.score!r}: one of {', '.join(SCORES)}")
    if args.fallback_hold is not None and not 0.0 <= args.fallback_hold <= 3600.0:
        raise UserError(f"--fallback-hold must be seconds in [0, 3600], got {args.fallback_hold}")
    check_truth(args.truth)
    out = check_output_dir(args.out, what="--out")
    model_dir = resolve_model_dir(args.model)
    model, meta = load(model_dir)
    if model.familiarity is None and {"ood", "ood_hidden"} & set(args.signals):
        print(f"uncertainty: {model_dir} has no familiarity fit: ood and ood_hidden are not scored", file=sys.stderr)
    res = judge_uncertainty(args.familiar, args.unfamiliar, familiarity=model.familiarity, truth=args.truth,
                            signals=args.signals, log=lambda m: print(m, file=sys.stderr, flush=True),
                            fallback_hold_s=args.fallback_hold, score=args.score,
                            trained_vclasses=model_vclasses(meta))
    from risk_plugin.cli.model import command_line

    res["command"] = command_line(args, ["risk-plugin", "uncertainty"])
    text = f"`{res['command']}`\n\n" + uncertainty_markdown(res)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(out) / "uncertainty.json", json.dumps(res, indent=2) + "\n")
    atomic_write_text(Path(out) / "uncertainty.md", text)
    if args.card:
        if args.model is None:
            raise UserError("--card needs --model DIR (the shipped model's card is package data)")
        from risk_plugin.judge.traffic_eval import put_card_section

        put_card_section(model_dir, "<!-- uncertainty: begin -->", "<!-- uncertainty: end -->", text)
    print_json(res) if args.json else print(text, end="")
    return 0
