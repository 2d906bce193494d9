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
    from risk_plugin.scenarios import SCENARIOS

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
    from risk_plugin.scenarios import sample_params, validate_scenario

    validate_scenario(args.scenario)
    params = sample_params(args.scenario, delay_s=args.delay, seed=args.seed)
    if args.preview and not (args.render and args.out):
        raise UserError("--preview needs --render and --out DIR")
    if args.render and args.out is not None:
        summary = _simulate_rendered(args, params)
    else:
        from risk_plugin.episode import run_episode

        result = run_episode(params, seed=args.seed, backend=args.backend, net_file=args.net,
                             keep_trajectories=args.out is not None)
        summary = result.summary()
        if args.out is not None:
            from risk_plugin.trajectories import write_trajectories

            summary["files"] = [str(p) for p in write_trajectories(result, args.out)]
    if args.json:
        _print_json(summary)
    else:
        print(f"{summary['scenario']}: collided={summary['collided']} event_time_s={summary['event_time_s']} "
              f"min_distance_m={summary['min_distance_m']} n_steps={summary['n_steps']}")
    return 0


def _simulate_rendered(args: argparse.Namespace, params: Any) -> dict[str, Any]:
    from pathlib import Path

    from risk_plugin.cosim import RecordConfig, record_scenario_episode
    from risk_plugin.episode_io import write_episode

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
        from risk_plugin.preview import contact_sheet, episode_video

        files.append(str(contact_sheet(record, out / f"{episode_id}.contact.png")))
        files.append(str(episode_video(record, out / f"{episode_id}.mp4")))
    return {
        "scenario": params.scenario, "seed": args.seed, "parameters": record.meta["parameters"],
        "collided": record.collided, "event_time_s": round(record.event_time_s, 4),
        "min_distance_m": round(record.meta["min_distance_m"], 4), "n_steps": record.n_frames,
        "step_length_s": record.step_length_s, "sha256": info["sha256"], "files": files,
    }


# -- bench ------------------------------------------------------------------------------------
BENCHES: dict[str, tuple[str, str]] = {
    # name: (module, function) — imported only when that bench runs
    "sim": ("risk_plugin.bench_sim", "bench_sim"),
    "render": ("risk_plugin.bench_render", "bench_render"),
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
    p = sub.add_parser("demo", help="the main job: the built-in scenarios end to end")
    p.add_argument("--out", default="demo_out", help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from risk_plugin.episode import run_episode
    from risk_plugin.scenarios import SCENARIOS, sample_params

    print(f"{'scenario':<18}{'delay_s':>8}{'collided':>10}{'event_s':>9}{'min_dist_m':>12}")
    for scenario in SCENARIOS:
        for delay in (0.0, 1.0, 2.0, 3.0):
            r = run_episode(sample_params(scenario, delay_s=delay, seed=args.seed), seed=args.seed)
            print(f"{scenario:<18}{delay:>8.1f}{r.collided!s:>10}{r.event_time_s:>9.2f}{r.min_distance_m:>12.2f}")
    return 0


COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (_add_simulate, _add_bench, _add_demo)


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
    except KeyboardInterrupt:
        print("risk-plugin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
