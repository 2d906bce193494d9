"""``risk-plugin`` command line.  Every command has --help; bad input is one line and exit code 2."""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from risk_plugin.errors import UserError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, sort_keys=False, default=str), flush=True)


def _nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


# -- simulate ---------------------------------------------------------------------------------
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.sim.scenarios import SCENARIOS

    p = sub.add_parser("simulate", help="run one built-in scenario episode and label it")
    p.add_argument("--scenario", required=True, help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--delay", type=_nonneg_float, required=True, help="ego start delay in seconds (>= 0)")
    p.add_argument("--seed", type=int, default=0, help="seeds the sampled parameters and SUMO")
    p.add_argument("--render", dest="render", action="store_true", default=True,
                   help="render the ego cameras with pybullet and write the episode HDF5 to --out (default)")
    p.add_argument("--no-render", dest="render", action="store_false",
                   help="SUMO and labels only; --out gets CSV trajectories")
    p.add_argument("--cameras", default="left,dash,right", help="comma-separated subset of left,dash,right")
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels")
    p.add_argument("--renderer", default="tiny", choices=("tiny", "egl"),
                   help="pybullet TinyRenderer (CPU, default) or the EGL plugin (GPU)")
    p.add_argument("--preview", action="store_true", help="also write a contact sheet PNG and an MP4 (with --render)")
    p.add_argument("--net", default=None, help="alternative .net.xml with the same edge ids")
    p.add_argument("--backend", default="libsumo", choices=("libsumo", "traci"))
    p.add_argument("--out", default=None, help="directory for the episode's trajectories")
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
        _print_json(summary)
    else:
        print(f"{summary['scenario']}: collided={summary['collided']} event_time_s={summary['event_time_s']} "
              f"min_distance_m={summary['min_distance_m']} n_steps={summary['n_steps']}")
    return 0


def _simulate_rendered(args: argparse.Namespace, params: Any) -> dict[str, Any]:
    from pathlib import Path

    from risk_plugin.data.episode_io import write_episode
    from risk_plugin.data.record_scenario import record_scenario_episode
    from risk_plugin.sim.frames import RecordConfig

    config = RecordConfig(cameras=tuple(c.strip() for c in args.cameras.split(",") if c.strip()),
                          image_size=args.image_size, renderer=args.renderer)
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
    p.add_argument("--equip-ids", default="", help="comma-separated vehicle ids to equip")
    p.add_argument("--equip-vtype", default=None, help="equip every vehicle of this vType")
    p.add_argument("--equip-probability", type=float, default=0.0, help="equip each departing vehicle with P")


def _add_plugin_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="model directory (model.safetensors + model.json); "
                   "default: the shipped model")
    p.add_argument("--samples", type=int, default=100, help="MC-dropout passes per prediction")
    p.add_argument("--every", type=int, default=1, help="predict every K-th 20 Hz frame")
    p.add_argument("--flag-threshold", type=float, default=0.5, help="risk.flag = 1 when p_mean >= this")
    p.add_argument("--react", default="none", choices=("none", "brake"), help="reaction to a confident flag")
    p.add_argument("--react-source", default="dpm", choices=("dpm", "ttc"), help="which warning brakes")
    p.add_argument("--react-quantile", type=float, default=0.5, help="brake when p_q05 >= this")
    p.add_argument("--brake-decel", type=float, default=6.0, help="braking deceleration m/s^2")
    p.add_argument("--brake-release", type=float, default=2.0,
                   help="s a braked vehicle waits after its warning clears before it drives on")
    p.add_argument("--ttc-threshold", type=float, default=1.5, help="SSM TTC warning threshold, s")
    p.add_argument("--no-ttc", action="store_true", help="no SSM device baseline")
    p.add_argument("--no-color", action="store_true", help="do not colour vehicles by risk")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the model")


def _plugin_config(args: argparse.Namespace) -> Any:
    from risk_plugin.plugin.config import PluginConfig

    return PluginConfig(samples=args.samples, every=args.every, flag_threshold=args.flag_threshold,
                        react=args.react, react_source=args.react_source,
                        react_quantile_threshold=args.react_quantile, brake_decel_mps2=args.brake_decel,
                        brake_release_s=args.brake_release,
                        ttc_threshold_s=args.ttc_threshold, ttc_baseline=not args.no_ttc,
                        color_by_risk=not args.no_color, seed=args.seed, bf16=args.bf16)


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the risk plugin on a .sumocfg or a built-in scenario")
    p.add_argument("sumocfg", nargs="?", default=None, help="the user's .sumocfg")
    p.add_argument("--scenario", default=None, help="a built-in scenario instead of a .sumocfg")
    p.add_argument("--delay", type=_nonneg_float, default=1.0, help="ego delay for --scenario")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--end", type=float, default=None, help="stop after this many simulated seconds")
    p.add_argument("--keep-step-length", action="store_true",
                   help="keep the sumocfg's step length (must divide 0.05 s) instead of forcing 0.05 s")
    p.add_argument("--cameras", default=None, help="the rig; must match the model's cameras")
    p.add_argument("--log", default=None, help="risk log, .parquet or .csv")
    p.add_argument("--ssm-file", default=None, help="also keep SUMO's own SSM output here")
    p.add_argument("--gui", action="store_true", help="sumo-gui through traci, to watch the colours")
    p.add_argument("--json", action="store_true")
    _add_equip_args(p)
    _add_plugin_args(p)
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from risk_plugin.plugin.run import RunConfig, run
    from risk_plugin.sim.equip import EquipPolicy

    if args.scenario is not None:
        from risk_plugin.sim.scenarios import validate_scenario

        validate_scenario(args.scenario)
    equip = EquipPolicy(ids=tuple(x for x in args.equip_ids.split(",") if x), vtype=args.equip_vtype,
                        probability=args.equip_probability, seed=args.seed)
    cameras = tuple(c.strip() for c in args.cameras.split(",")) if args.cameras else None
    cfg = RunConfig(sumocfg=args.sumocfg, scenario=args.scenario, delay_s=args.delay, seed=args.seed,
                    model=args.model, cameras=cameras, end_s=args.end,
                    step_length_s=None if args.keep_step_length else 0.05, log=args.log, gui=args.gui,
                    plugin=_plugin_config(args), equip=equip, ssm_file=args.ssm_file)
    result = run(cfg)
    summary = result.summary()
    if args.json:
        _print_json(summary)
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
def _float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None


def _int_range(text: str) -> tuple[int, ...]:
    """'0-9' or '0,3,5'."""
    try:
        if "-" in text and "," not in text:
            lo, hi = (int(x) for x in text.split("-", 1))
            return tuple(range(lo, hi + 1))
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must look like 0-9 or 0,3,5, got {text!r}") from None


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.sim.scenarios import SCENARIOS

    p = sub.add_parser("sweep", help="closed-loop runs of the built-in scenarios x delays x seeds (Ray)")
    p.add_argument("--out", required=True, help="folder for runs.jsonl, logs and the summary")
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--delays", type=_float_list, default=(0.0, 0.5, 1.0, 1.5, 2.0, 3.0), help="e.g. 0,0.5,1")
    p.add_argument("--seeds", type=_int_range, default=(0,), help="e.g. 0-9")
    p.add_argument("--variants", default="none,dpm,ttc", help="which reactions to compare")
    p.add_argument("--workers", type=int, default=1, help="Ray workers (1: in-process, no Ray)")
    p.add_argument("--address", default=None, help="an existing Ray cluster")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    _add_plugin_args(p)
    p.set_defaults(func=_cmd_sweep, seed=0)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from risk_plugin.plugin.sweep import SweepConfig, markdown, summary_table, sweep

    cfg = SweepConfig(scenarios=tuple(s.strip() for s in args.scenarios.split(",") if s.strip()),
                      delays_s=args.delays, seeds=args.seeds, model=args.model, plugin=_plugin_config(args),
                      variants=tuple(v.strip() for v in args.variants.split(",") if v.strip()))
    if cfg.model is None:
        from risk_plugin.model.shipped import shipped_model_dir

        shipped_model_dir()  # fail before any run when the package lacks its model
    else:
        from risk_plugin.model.shipped import resolve_model_dir

        resolve_model_dir(cfg.model)
    rows = sweep(cfg, out=args.out, workers=args.workers, address=args.address, progress=not args.no_progress)
    table = summary_table(rows)
    md = markdown(table)
    Path(args.out, "summary.md").write_text(md + "\n")
    if args.json:
        _print_json({"summary": table, "runs": len(rows), "out": args.out})
    else:
        print(md)
        print(f"runs: {Path(args.out) / 'runs.jsonl'}; summary: {Path(args.out) / 'summary.md'}")
    return 0


# -- bench ------------------------------------------------------------------------------------
BENCHES: dict[str, tuple[str, str]] = {
    # name: (module, function) — imported only when that bench runs
    "sim": ("risk_plugin.bench.sim", "bench_sim"),
    "render": ("risk_plugin.bench.render", "bench_render"),
    "mc": ("risk_plugin.bench.mc", "bench_mc"),
    "generate": ("risk_plugin.bench.generate", "bench_generate"),
    "step": ("risk_plugin.bench.step", "bench_step"),
}


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks; one JSON object per figure")
    p.add_argument("name", choices=sorted(BENCHES), help="which benchmark")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median is reported)")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    if args.repeats < 1:
        raise UserError("--repeats must be >= 1")
    module, func = BENCHES[args.name]
    for row in getattr(importlib.import_module(module), func)(repeats=args.repeats):
        _print_json(row)
    return 0


# -- demo -------------------------------------------------------------------------------------
def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: the built-in intersection sweep with the shipped model, "
                       "risk logs, summary table, risk plot and birds-eye video")
    p.add_argument("--out", default="demo_out", help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="Ray workers for the sweep (1: in-process)")
    p.add_argument("--samples", type=int, default=100, help="MC-dropout passes per prediction")
    p.add_argument("--model", default=None, help="model directory (default: the shipped model)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.demo import run_demo

    resolve_model_dir(args.model)  # fail in one line before anything runs
    res = run_demo(out=args.out, seed=args.seed, workers=args.workers, samples=args.samples, model=args.model,
                   progress=not args.no_progress)
    print(res["markdown"])
    print("\nwritten:")
    for key in ("summary_table", "risk_logs", "risk_over_time", "birdseye_video", "birdseye_risk_log"):
        print(f"  {key:<18} {res[key]}")
    return 0


from risk_plugin.cli.data import add_dataset, add_generate  # noqa: E402
from risk_plugin.cli.model import add_cv, add_experiment, add_predict, add_train  # noqa: E402

COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (_add_simulate, _add_run, _add_sweep, _add_bench, _add_demo,
                                                                     add_generate, add_dataset, add_train, add_cv,
                                                                     add_experiment, add_predict)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="risk-plugin", description=__doc__)
    from risk_plugin import __version__

    parser.add_argument("--version", action="version", version=f"risk-plugin {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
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
        print("risk-plugin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
