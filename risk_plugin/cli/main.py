"""``risk-plugin`` command line.  Every command has --help; bad input is one line and exit code 2."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from risk_plugin.cli.args import (
    EXIT_USAGE,
    MODEL_VCLASSES_TEXT,
    Parser,
    add_command,
    csv_list,
    default_of,
    equip_vclasses,
    field_namer,
    float_list,
    int_range,
    nonneg_float,
    option,
    print_json,
)
from risk_plugin.errors import FieldError, UserError


# -- simulate ---------------------------------------------------------------------------------
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.sim.scenarios import SCENARIOS

    p = add_command(sub, "simulate", help="run one built-in scenario episode and label it")
    p.add_argument("--scenario", required=True, help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--delay", type=nonneg_float, required=True, help="ego start delay in seconds (>= 0)")
    p.add_argument("--seed", type=int, default=0, help="seeds the sampled parameters and SUMO")
    p.add_argument("--render", dest="render", action="store_true", default=True,
                   help="render the ego cameras with pybullet and write the episode HDF5 to --out (default)")
    p.add_argument("--no-render", dest="render", action="store_false",
                   help="SUMO and labels only; --out gets CSV trajectories")
    option(p, "--cameras", field="RecordConfig.cameras", convert=",".join,
           help="comma-separated subset of left,dash,right")
    option(p, "--image-size", type=int, field="RecordConfig.image_size", help="square image size in pixels")
    option(p, "--renderer", field="RecordConfig.renderer", choices=("tiny", "egl"),
           help="pybullet TinyRenderer (CPU) or the EGL plugin (GPU)")
    p.add_argument("--preview", action="store_true", help="also write a contact sheet PNG and an MP4 (with --render)")
    option(p, "--net", default=None, default_text="the built-in intersection",
           help="alternative .net.xml with the same edge ids")
    option(p, "--backend", default=default_of("risk_plugin.sim.episode:run_episode.backend"),
           choices=("libsumo", "traci"), help="SUMO through libsumo (in-process) or traci")
    option(p, "--out", default=None, default_text="none: print the summary only",
           help="directory for the episode's trajectories")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from risk_plugin.sim.scenarios import sample_params, validate_scenario

    validate_scenario(args.scenario)
    params = sample_params(args.scenario, delay_s=args.delay, seed=args.seed)
    if args.preview and not (args.render and args.out):
        raise UserError("--preview needs --render and --out DIR")
    if args.render and args.out is not None:
        summary = _simulate_rendered(args, params)
    else:
        from risk_plugin.sim.episode import run_episode

        result = run_episode(params, seed=args.seed, backend=args.backend, net_file=args.net,
                             keep_trajectories=args.out is not None)
        summary = result.summary()
        if args.out is not None:
            from risk_plugin.sim.trajectories import write_trajectories

            summary["files"] = [str(p) for p in write_trajectories(result, args.out)]
    if args.json:
        print_json(summary)
    else:
        print(f"{summary['scenario']}: collided={summary['collided']} event_time_s={summary['event_time_s']} "
              f"min_distance_m={summary['min_distance_m']} n_steps={summary['n_steps']}")
    return 0


def _simulate_rendered(args: argparse.Namespace, params: Any) -> dict[str, Any]:
    from pathlib import Path

    from risk_plugin.data.episode_io import write_episode
    from risk_plugin.data.record_scenario import record_scenario_episode
    from risk_plugin.sim.frames import RecordConfig

    config = RecordConfig(cameras=csv_list(args.cameras), image_size=args.image_size, renderer=args.renderer)
    episode_id = f"{params.scenario}-d{params.delay_s:.2f}-s{args.seed}"
    record = record_scenario_episode(params, seed=args.seed, episode_id=episode_id, config=config,
                                     net_file=args.net)
    out = Path(args.out)
    h5 = out / f"{episode_id}.h5"
    info = write_episode(h5, record)
    files = [str(h5)]
    if args.preview:
        from risk_plugin.data.preview import contact_sheet, episode_video

        files.append(str(contact_sheet(record, out / f"{episode_id}.contact.png")))
        files.append(str(episode_video(record, out / f"{episode_id}.mp4")))
    return {
        "scenario": params.scenario, "seed": args.seed, "parameters": record.meta["parameters"],
        "collided": record.collided, "event_time_s": round(record.event_time_s, 4),
        "min_distance_m": round(record.meta["min_distance_m"], 4), "n_steps": record.n_frames,
        "step_length_s": record.step_length_s, "sha256": info["sha256"], "files": files,
    }


# -- run --------------------------------------------------------------------------------------
def _add_equip_args(p: argparse.ArgumentParser) -> None:
    option(p, "--equip-ids", field="EquipPolicy.ids", convert=",".join, help="comma-separated vehicle ids to equip")
    option(p, "--equip-vtype", field="EquipPolicy.vtype", help="equip every vehicle of this vType")
    option(p, "--equip-probability", type=float, field="EquipPolicy.probability",
           help="equip each departing vehicle with P")
    option(p, "--equip-vclass", field="EquipPolicy.vclasses", default=None, default_text=MODEL_VCLASSES_TEXT,
           help="comma list of the SUMO vClasses --equip-probability draws from, or all (--equip-ids and "
                "--equip-vtype equip whatever the class)")


def _add_plugin_args(p: argparse.ArgumentParser, *, model_field: str) -> None:
    """The plugin's options; every default is PluginConfig's."""
    option(p, "--model", field=model_field, default_text="the shipped model",
           help="model directory (model.safetensors + model.json)")
    option(p, "--samples", type=int, field="PluginConfig.samples", help="MC-dropout passes per prediction (0: the deterministic net; at most 10,000)")
    option(p, "--every", type=int, field="PluginConfig.every", default=None,
           default_text="the model's (model.json serving.every: the interval it was judged at), else 1",
           help="predict every K-th 20 Hz frame")
    option(p, "--flag-threshold", type=float, field="PluginConfig.flag_threshold",
           default_text="the model's (model.json serving.flag_threshold), else 0.5",
           help="risk.flag = 1 when p_mean >= this")
    option(p, "--flag-time-constant", type=float, field="PluginConfig.flag_time_constant_s",
           default_text="the model's (model.json serving.flag_time_constant_s), else 0",
           help="s: draw the flag on an exponential average of each vehicle's p_mean with this time constant "
                "(0: on each prediction alone)")
    option(p, "--react", field="PluginConfig.react", choices=("none", "brake"), help="reaction to a confident flag")
    option(p, "--react-source", field="PluginConfig.react_source", choices=("dpm", "ttc"), help="which warning brakes")
    option(p, "--fallback", field="PluginConfig.fallback", choices=("none", "ttc", "either"),
           help="ttc: a vehicle whose window the model calls unfamiliar (risk.ood >= 1; needs a model with a "
                "familiarity fit) brakes on SUMO's TTC instead of the DPM; either: there it brakes on the DPM or "
                "on TTC")
    option(p, "--fallback-hold", type=float, field="PluginConfig.fallback_hold_s",
           help="s: with --fallback, a vehicle stays on the fallback this long after its last unfamiliar window")
    option(p, "--brake-or-ttc", type=float, field="PluginConfig.brake_or_ttc_s", metavar="S",
           default_text="none: the DPM alone",
           help="with --react brake on the DPM: brake also when SUMO's TTC is at or below S seconds, and hold "
                "while either warns (the decision tables' dpm_or_ttc)")
    uncertainty_options(p)
    option(p, "--react-quantile", type=float, field="PluginConfig.react_quantile_threshold",
           default_text="the model's (model.json serving.react_quantile_threshold), else 0.5",
           help="brake when p_q05 >= this")
    option(p, "--react-on", field="PluginConfig.react_on", choices=("p_q05", "p_mean", "flag"),
           default_text="the model's (model.json serving.react_on), else p_q05",
           help="what triggers a DPM brake: p_q05 or p_mean >= --react-quantile, or the flag itself")
    option(p, "--brake-decel", type=float, field="PluginConfig.brake_decel_mps2",
           help="braking deceleration m/s^2 a brake asks for; SUMO caps it at the vehicle type's decel (4.5 for a "
                "passenger car) unless --brake-hard")
    option(p, "--brake-hard", action="store_true", field="PluginConfig.brake_hard",
           help="brake at --brake-decel even beyond the vehicle type's decel, up to its emergencyDecel (the brake "
                "lifts SUMO's speed-mode cap while it lasts): an emergency brake, not a driver's")
    option(p, "--brake-release", type=float, field="PluginConfig.brake_release_s",
           help="s a braked vehicle waits after its warning clears before it drives on")
    option(p, "--brake-until-clear", type=float, field="PluginConfig.brake_until_clear_s", metavar="MARGIN_S",
           default_text="none: drive on once --brake-release has passed",
           help="after --brake-release, keep a braked vehicle stopped while a foe at the junction ahead (the conflict "
                "sensor's crossing points) would be in their shared conflict area within MARGIN_S of the time the "
                "vehicle needs to drive through it (at most 15 s more)")
    option(p, "--no-brake-in-junction", action="store_true", field="PluginConfig.brake_in_junction",
           help="a vehicle already inside a junction does not start a brake: it drives on and clears the junction "
                "(a brake begun before still holds)")
    option(p, "--ttc-threshold", type=float, field="PluginConfig.ttc_threshold_s", help="SSM TTC warning threshold, s")
    option(p, "--no-ttc", action="store_true", field="PluginConfig.ttc_baseline", help="no SSM device baseline")
    option(p, "--baselines", field="PluginConfig.baselines", convert=",".join,
           help="comma list of the baselines logged beside the DPM: ttc, drac, pet (SUMO's SSM device), "
                "ttc2d (2-D TTC of the footprints)")
    option(p, "--no-color", action="store_true", field="PluginConfig.color_by_risk",
           help="do not colour vehicles by risk")
    option(p, "--bf16", action="store_true", field="PluginConfig.bf16", help="bfloat16 autocast for the model")
    masks = p.add_mutually_exclusive_group()
    masks.add_argument("--fresh-masks", dest="fresh_masks", action="store_const", const=True, default=None,
                       help="draw new MC-dropout masks for every vehicle and prediction (default: so for a Gal-scope "
                            "model such as --model paper)")
    masks.add_argument("--mask-bank", dest="fresh_masks", action="store_const", const=False,
                       help="one bank of --samples MC-dropout masks per run, shared by every vehicle and frame: no "
                            "random numbers per frame (default: so for a head-scope model such as --model traffic)")


def _plugin_config(args: argparse.Namespace) -> Any:
    from risk_plugin.plugin.config import PluginConfig, served_every

    every = args.every if args.every is not None else served_every(args.model)
    return PluginConfig(samples=args.samples, every=every, flag_threshold=args.flag_threshold,
                        flag_time_constant_s=args.flag_time_constant, react=args.react, react_source=args.react_source,
                        react_quantile_threshold=args.react_quantile, react_on=args.react_on, brake_decel_mps2=args.brake_decel,
                        brake_release_s=args.brake_release, brake_in_junction=not args.no_brake_in_junction, brake_hard=args.brake_hard,
                        brake_until_clear_s=args.brake_until_clear,
                        ttc_threshold_s=args.ttc_threshold, ttc_baseline=not args.no_ttc,
                        baselines=csv_list(args.baselines), color_by_risk=not args.no_color, seed=args.seed, bf16=args.bf16,
                        fresh_masks=args.fresh_masks, fallback=args.fallback, fallback_hold_s=args.fallback_hold,
                        brake_or_ttc_s=args.brake_or_ttc, **uncertainty_fields(args))


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "run", help="the risk plugin on a .sumocfg or a built-in scenario")
    option(p, "sumocfg", nargs="?", field="RunConfig.sumocfg", default_text="none: --scenario",
           help="the user's .sumocfg")
    option(p, "--scenario", field="RunConfig.scenario", help="a built-in scenario instead of a .sumocfg")
    option(p, "--delay", type=nonneg_float, field="RunConfig.delay_s", help="ego delay for --scenario")
    option(p, "--seed", type=int, field=("RunConfig.seed", "PluginConfig.seed", "EquipPolicy.seed"),
           help="seeds SUMO, the sensors, the equipped vehicles and the dropout masks")
    option(p, "--end", type=float, field="RunConfig.end_s",
           default_text="the scenario's end, or when no vehicle is left", help="stop after this many simulated seconds")
    option(p, "--keep-step-length", action="store_true", field="RunConfig.step_length_s",
           help="keep the sumocfg's step length (must divide 0.05 s) instead of forcing 0.05 s")
    option(p, "--cameras", field="RunConfig.cameras", default_text="the model's",
           help="the rig; must match the model's cameras")
    option(p, "--log", field="RunConfig.log", help="risk log, .parquet or .csv")
    option(p, "--ssm-file", field="RunConfig.ssm_file", help="also keep SUMO's own SSM output here")
    option(p, "--gui", action="store_true", field="RunConfig.gui", help="sumo-gui through traci, to watch the colours")
    option(p, "--scale", type=float, field="RunConfig.scale",
           help="SUMO's --scale: the sumocfg's traffic demand times this (2 doubles every flow)")
    option(p, "--threads", type=int, field="RunConfig.torch_threads",
           help="torch threads for the model (one is fastest beside anything else that runs)")
    workers = p.add_mutually_exclusive_group()
    workers.add_argument("--render-worker", dest="render_worker", action="store_const", const=True, default=None,
                         help="draw the cameras in a second process, the same pixels (default: so when --every > 1)")
    workers.add_argument("--no-render-worker", dest="render_worker", action="store_const", const=False,
                         help="draw the cameras in this process")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (there is none either when stderr is not a terminal)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_equip_args(p)
    _add_plugin_args(p, model_field="RunConfig.model")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy

    if args.scenario is not None:
        from risk_plugin.sim.scenarios import validate_scenario

        validate_scenario(args.scenario)
    equip = EquipPolicy(ids=csv_list(args.equip_ids), vtype=args.equip_vtype,
                        probability=args.equip_probability, seed=args.seed,
                        vclasses=equip_vclasses(args.equip_vclass, args.model))
    cameras = csv_list(args.cameras) if args.cameras else None
    cfg = RunConfig(sumocfg=args.sumocfg, scenario=args.scenario, delay_s=args.delay, seed=args.seed,
                    model=args.model, cameras=cameras, end_s=args.end,
                    step_length_s=None if args.keep_step_length else 0.05, log=args.log, gui=args.gui,
                    plugin=_plugin_config(args), equip=equip, ssm_file=args.ssm_file, scale=args.scale,
                    render_worker=args.render_worker,
                    torch_threads=args.threads)
    result = run(cfg, progress=not args.no_progress and sys.stderr.isatty())
    summary = result.summary()
    for warning in summary.get("warnings", ()):  # an equip rule that matched no vehicle
        print(f"risk-plugin: warning: {warning}", file=sys.stderr)
    if args.json:
        print_json(summary)
    else:
        print(f"simulated {summary['simulated_s']} s in {summary['wall_s']} s "
              f"(realtime factor {summary['realtime_factor']}), {summary['evaluations']} evaluations, "
              f"{summary['equipped_vehicles']} equipped vehicles, collisions: {summary['collisions'] or 'none'}")
        for s in summary["scores"]:
            print(f"  {s['method']:>4}: AP={s['average_precision']} AUROC={s['auroc']} "
                  f"warned {s['warned_collisions']}/{s['collisions']} collisions, "
                  f"lead {s['mean_lead_time_s']} s, false flags/h {s['false_flags_per_hour']:.1f}")
        if summary["log"]:
            print(f"risk log: {summary['log']}")
    return 0


# -- sweep ------------------------------------------------------------------------------------
TRAFFIC_SWEEP = "risk_plugin.plugin.sweep:TrafficSweepConfig"


class _Given(argparse._StoreAction):
    """Stores the value like ``store`` and notes that the flag was given (its default stays the
    config's): ``sweep`` tells a --sumocfg sweep's flags from the scenario sweep's this way."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, values)
        namespace.given_flags = {*getattr(namespace, "given_flags", ()), self.option_strings[0]}


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "sweep", conflict_handler="resolve",
                    help="closed-loop runs of the built-in scenarios x delays x seeds, or of your own "
                         ".sumocfg files x seeds x demand x equipped shares x flag thresholds (Ray)",
                    description="Closed-loop runs, each under the reaction variants none (no reaction), dpm "
                                "(brake on the DPM's confident flag) and ttc (brake on SUMO's TTC warning). "
                                "One fsync'ed JSON line per finished run in OUT/runs.jsonl: rerunning into the "
                                "same folder after a kill runs only what is missing.\n\n"
                                "Built-in scenarios: --scenarios x --delays x --seeds. Your own traffic: "
                                "--sumocfg FILE ... x --seeds x --scale x --equip-probability x --flag-threshold, "
                                "--end s per run; a risk log per run in OUT/logs/, the results table in "
                                "OUT/summary.md and the figures in OUT (see `risk-plugin report`).")
    p.add_argument("--out", required=True, help="folder for runs.jsonl, logs and the summary")
    option(p, "--sumocfg", nargs="+", metavar="FILE", field="TrafficSweepConfig.sumocfgs", default=None,
           default_text="none: the built-in scenarios", help="sweep these .sumocfg files")
    option(p, "--scenarios", action=_Given, field="SweepConfig.scenarios", convert=",".join,
           help="comma list of built-in scenarios")
    option(p, "--delays", action=_Given, type=float_list, field="SweepConfig.delays_s",
           help="ego delays in s, e.g. 0,0.5,1")
    option(p, "--seeds", type=int_range, field=("SweepConfig.seeds", "TrafficSweepConfig.seeds"),
           help="e.g. 0-9 or 0,3,5")
    option(p, "--scale", action=_Given, type=float_list, field="TrafficSweepConfig.scales",
           default=default_of(f"{TRAFFIC_SWEEP}.scales"), help="with --sumocfg: demand factors (SUMO's --scale), e.g. 0.5,1,2")
    option(p, "--equip-probability", action=_Given, type=float_list, field="TrafficSweepConfig.equip_probabilities",
           default=default_of(f"{TRAFFIC_SWEEP}.equip_probabilities"),
           help="with --sumocfg: shares of departing vehicles that carry the plugin, e.g. 0.25,1")
    option(p, "--equip-vclass", action=_Given, field="TrafficSweepConfig.equip_vclasses", default=None,
           default_text=MODEL_VCLASSES_TEXT, help="with --sumocfg: the vClasses --equip-probability draws from, or all")
    option(p, "--end", action=_Given, type=float, field="TrafficSweepConfig.end_s",
           default=default_of(f"{TRAFFIC_SWEEP}.end_s"), default_text="when the sumocfg's traffic is over",
           help="with --sumocfg: simulated seconds per run")
    option(p, "--variants", field=("SweepConfig.variants", "TrafficSweepConfig.variants"), convert=",".join,
           help="which reactions to compare (none, dpm, ttc)")
    option(p, "--workers", type=int, default=default_of("risk_plugin.plugin.sweep:sweep.workers"),
           help="Ray workers (1: in-process, no Ray)")
    option(p, "--address", default=None, default_text="none: a local Ray", help="an existing Ray cluster")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_plugin_args(p, model_field="SweepConfig.model")
    # A list here (swept with --sumocfg): replaces the plugin's single --flag-threshold.
    option(p, "--flag-threshold", dest="flag_thresholds", type=float_list,
           field=("TrafficSweepConfig.flag_thresholds", "PluginConfig.flag_threshold"),
           default=None, default_text="the model's (model.json serving.flag_threshold), else 0.5",
           help="risk.flag = 1 when p_mean >= this; with --sumocfg a list to sweep, e.g. 0.3,0.5,0.7")
    p.set_defaults(func=_cmd_sweep, seed=default_of("PluginConfig.seed"),
                   flag_threshold=default_of("PluginConfig.flag_threshold"))


def _sweep_config(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from risk_plugin.plugin.sweep import SweepConfig, TrafficSweepConfig

    given = getattr(args, "given_flags", set())
    plugin = _plugin_config(args)
    if args.sumocfg is not None:
        mixed = sorted(given & {"--scenarios", "--delays"})
        if mixed:
            raise UserError(f"--sumocfg sweeps your own traffic and {'/'.join(mixed)} the built-in scenarios: "
                            "give one or the other")
        return TrafficSweepConfig(sumocfgs=tuple(args.sumocfg), seeds=args.seeds, scales=args.scale,
                                  equip_probabilities=args.equip_probability,
                                  equip_vclasses=equip_vclasses(args.equip_vclass, args.model),
                                  flag_thresholds=None if args.flag_thresholds is None else tuple(args.flag_thresholds),
                                  variants=csv_list(args.variants), end_s=args.end, model=args.model, plugin=plugin)
    only = [f for f in ("--scale", "--equip-probability", "--equip-vclass", "--end") if f in given]
    if only:
        raise UserError(f"{only[0]} needs --sumocfg (the built-in scenarios bring their own traffic)")
    if args.flag_thresholds is not None and len(args.flag_thresholds) != 1:
        raise UserError("--flag-threshold takes one value for the built-in scenarios (a list needs --sumocfg), "
                        f"got {len(args.flag_thresholds)}")
    threshold = None if args.flag_thresholds is None else args.flag_thresholds[0]  # None: the model's own
    return SweepConfig(scenarios=csv_list(args.scenarios), delays_s=args.delays, seeds=args.seeds, model=args.model,
                       plugin=replace(plugin, flag_threshold=threshold),
                       variants=csv_list(args.variants))


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from risk_plugin.files import check_output_dir
    from risk_plugin.judge.sweep_tables import markdown, summary_table
    from risk_plugin.plugin.sweep import TrafficSweepConfig, sweep

    cfg = _sweep_config(args)
    traffic = isinstance(cfg, TrafficSweepConfig)
    check_output_dir(args.out, what="--out")
    if traffic:
        cfg.check_files()  # a missing or malformed sumocfg, before any run
    if cfg.model is None:
        from risk_plugin.model.shipped import shipped_model_dir

        shipped_model_dir()  # fail before any run when the package lacks its model
    else:
        from risk_plugin.model.shipped import resolve_model_dir

        resolve_model_dir(cfg.model)
    rows = sweep(cfg, out=args.out, workers=args.workers, address=args.address, progress=not args.no_progress)
    figures: list[str] = []
    if traffic:
        from risk_plugin.judge.report import sweep_report

        rep = sweep_report(args.out)
        table, md, figures = rep["table"], rep["markdown"], rep["figures"]
    else:
        table = summary_table(rows)
        md = markdown(table)
    from risk_plugin.files import atomic_write_text

    atomic_write_text(Path(args.out, "summary.md"), md + "\n")
    if args.json:
        print_json({"summary": table, "runs": len(rows), "out": args.out, **({"figures": figures} if traffic else {})})
    else:
        print(md)
        print(f"runs: {Path(args.out) / 'runs.jsonl'}; summary: {Path(args.out) / 'summary.md'}")
        if figures:
            print(f"figures: {', '.join(figures)}")
    return 0


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "report", help="the scores and trade-off figure of a risk log, or the results table and "
                                        "figures of a sweep folder")
    p.add_argument("path", metavar="LOG_OR_SWEEP_DIR", help="a risk log (.parquet or .csv) or a sweep's --out folder")
    option(p, "--out", default=None, default_text="the sweep folder, or the log's folder", help="folder for the figures")
    option(p, "--ttc-threshold", type=float, field="PluginConfig.ttc_threshold_s",
           help="the SSM TTC threshold, s, a risk log was written with: its TTC score then gives the trade-off "
                "over TTC thresholds (a sweep folder's own is read from its sweep.json)")
    p.add_argument("--truth", default=None, metavar="TRUTH",
                   help="which contacts count as collisions: rule (the truth rule: no walking-pace touches, no "
                        "cyclists merging), sumo (SUMO's own collision list) or any (every contact) (default: rule, "
                        "or any for a log written before the truth rule)")
    p.add_argument("--without-reaction", default=None, metavar="SWEEP_DIR",
                   help="a sweep folder whose runs without reaction (variant none) of the same nets, seeds, demand "
                        "and equipped shares judge this sweep's braking runs, when it has none of its own")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_cmd_report)


def _check_truth(truth: str | None) -> None:
    """``--truth``, when given, is a known truth (one line otherwise), before any work."""
    if truth is not None:
        from risk_plugin.sim.contacts import check_truth

        check_truth(truth)


def add_brake_rule(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "brake-rule", help="which DPM brake rule a traffic sweep's runs without reaction support",
                    description="Reads the risk logs of a --sumocfg sweep's runs without reaction (variant none) and "
                                "scores each DPM brake rule (p_q05 or p_mean >= threshold): the colliding vehicles it "
                                "would brake at least --lead s ahead, and its false brakes (braked vehicles that do not "
                                "collide) per equipped hour, beside SUMO's TTC. The chosen rule brakes the most in time "
                                "within TTC's false brakes plus --false-brake-margin. Run it on calibration nets; judge the "
                                "rule in the closed loop (sweep --react brake --react-on ... --react-quantile ...) on others.")
    p.add_argument("folder", help="a sweep folder (sweep --sumocfg ... --variants none[,...])")
    p.add_argument("--truth", default=None, help="which collisions count: rule, sumo or any (default: rule)")
    p.add_argument("--lead", type=float, default=1.0, help="a brake in time comes at least this long ahead, s")
    p.add_argument("--false-brake-margin", type=float, default=0.10,
                   help="false brakes allowed above TTC's, as a share")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=_cmd_brake_rule)


def _cmd_brake_rule(args: argparse.Namespace) -> int:
    from risk_plugin.judge.report import brake_rule_report

    _check_truth(args.truth)
    res = brake_rule_report(args.folder, truth=args.truth, lead_s=args.lead, false_brake_margin=args.false_brake_margin)
    if args.json:
        print_json({k: v for k, v in res.items() if k != "markdown"})
        return 0
    print(f"{res['folder']}: {res['runs']} run(s) without reaction")
    print(res["markdown"], end="")
    c = res["chosen"]
    if c is None:
        choice = "none: no rule stays within the false-brake budget"
    elif c["statistic"] == "flag":
        choice = "--react-on flag" + (f" --brake-or-ttc {c['ttc_s']:g}" if c["ttc_s"] is not None else "")
    else:
        choice = f"--react-on {c['statistic']} --react-quantile {c['threshold']:g}"
    print("chosen: " + choice)
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from risk_plugin.files import check_output_dir
    from risk_plugin.judge.report import classify, report

    kind = classify(args.path)
    if args.out is not None:
        check_output_dir(args.out, what="--out")
    else:
        check_output_dir(Path(args.path) if kind == "sweep" else Path(args.path).parent, what="the figures' folder")
    _check_truth(args.truth)
    res = report(args.path, out=args.out, ttc_threshold_s=args.ttc_threshold, truth=args.truth,
                 without_reaction=args.without_reaction)
    if args.json:
        print_json({k: v for k, v in res.items() if k != "markdown"})
        return 0
    if res["kind"] == "log":
        print(f"{res['log']}: {res['equipped_vehicles']} equipped vehicles, evaluated every {res['eval_interval_s']:g} s")
    else:
        print(f"{res['folder']}: {res['kind']}, {res['runs']} runs"
              + (f" ({res['missing_runs']} not finished)" if res["missing_runs"] else ""))
    print(res["markdown"])
    for note in res.get("notes", []):
        print(f"note: {note}")
    if res["figures"]:
        print(f"figures: {', '.join(res['figures'])}")
    return 0


# -- demo -------------------------------------------------------------------------------------
DEMO = "risk_plugin.judge.demo:run_demo"


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "demo", help="the main job: the built-in intersection sweep with the paper model, "
                    "risk logs, summary table, risk plot and birds-eye video")
    p.add_argument("--out", default="demo_out", help="output directory")
    option(p, "--seed", type=int, field=(f"{DEMO}.seed", "PluginConfig.seed"), help="seeds the runs")
    option(p, "--workers", type=int, field=f"{DEMO}.workers", help="Ray workers for the sweep (1: in-process)")
    option(p, "--samples", type=int, field=(f"{DEMO}.samples", "PluginConfig.samples"),
           help="MC-dropout passes per prediction")
    option(p, "--model", field=(f"{DEMO}.model", "SweepConfig.model"),
           help="model directory or shipped name (traffic, paper); the sweep is the paper's four scenarios")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from risk_plugin.judge.demo import run_demo
    from risk_plugin.model.shipped import resolve_model_dir

    resolve_model_dir(args.model)  # fail in one line before anything runs
    res = run_demo(out=args.out, seed=args.seed, workers=args.workers, samples=args.samples, model=args.model,
                   progress=not args.no_progress)
    print(res["markdown"])
    print("\nwritten:")
    for key in ("summary_table", "risk_logs", "risk_over_time", "birdseye_video", "birdseye_risk_log"):
        print(f"  {key:<18} {res[key]}")
    return 0


from risk_plugin.cli.bench import add_bench  # noqa: E402
from risk_plugin.cli.data import add_dataset, add_factory, add_generate  # noqa: E402
from risk_plugin.cli.evaluation import (  # noqa: E402
    add_ablation,
    add_calibrate,
    add_contacts,
    add_delay_sweep,
    add_familiarity,
    add_plugin_eval,
    add_traffic_eval,
    add_traffic_pool,
    add_uncertainty,
    add_warning_fit,
    uncertainty_fields,
    uncertainty_options,
)
from risk_plugin.cli.model import add_cv, add_experiment, add_predict, add_train  # noqa: E402

COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    _add_simulate, _add_run, _add_sweep, _add_report, add_brake_rule, add_bench, _add_demo, add_factory, add_generate, add_dataset, add_train,
    add_cv, add_experiment, add_predict, add_delay_sweep, add_plugin_eval, add_traffic_eval,
    add_traffic_pool, add_calibrate, add_contacts, add_familiarity, add_uncertainty, add_ablation, add_warning_fit)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="risk-plugin", description=__doc__)
    from risk_plugin import __version__

    parser.add_argument("--version", action="version", version=f"risk-plugin {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def _sigterm_as_interrupt(seen: list[int]) -> Callable[[], None]:
    """SIGTERM (``kill``, systemd, docker stop) ends a command like Ctrl-C: a KeyboardInterrupt, so
    ``run`` closes its risk log and SUMO. A second SIGTERM ends the process at once. Returns the
    function that puts the previous handler back (nothing to do outside the main thread)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def on_sigterm(signum: int, frame: Any) -> None:
        seen.append(signum)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    return lambda: signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    terminated: list[int] = []
    restore = _sigterm_as_interrupt(terminated)
    try:
        return int(args.func(args) or 0)
    except FieldError as exc:  # worded with the flag that sets the field
        print(f"risk-plugin: error: {exc.message(field_namer(args))}", file=sys.stderr)
        return EXIT_USAGE
    except UserError as exc:
        print(f"risk-plugin: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:  # EpisodeFileError and RenderError name the bad file
        from render.errors import RenderError
        from risk_plugin.data.episode_io import EpisodeFileError

        if isinstance(exc, EpisodeFileError | RenderError):
            print(f"risk-plugin: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        raise
    except KeyboardInterrupt:
        if terminated:
            print("risk-plugin: terminated (SIGTERM)", file=sys.stderr)
            return 143  # 128 + SIGTERM, as a shell reports a process SIGTERM ended
        print("risk-plugin: interrupted", file=sys.stderr)
        return 130
    finally:
        restore()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
