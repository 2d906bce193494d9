"""CLI entry points for ``risk-plugin generate`` and ``risk-plugin dataset check|stats``.

``add_generate(sub)`` / ``add_dataset(sub)`` each add one subparser to the main CLI's
subparsers; their ``func(args) -> int`` raises :class:`UserError` on bad input (one line, exit 2).
Heavy modules load only when a command runs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from risk_plugin.errors import UserError

TRAFFIC_ONLY = ("equip_probability", "equip_ids", "equip_vtype", "careless_share", "end", "runs", "resample")


def _csv(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, default=str), flush=True)


# -- generate ---------------------------------------------------------------------------------
def add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate a labelled dataset (episodes/*.h5 + manifest.parquet)",
                       description="Generate a labelled dataset from the built-in scenarios or from any "
                                   ".sumocfg. Same --seed gives the same dataset whatever --workers.")
    p.add_argument("--out", required=True, help="dataset directory (must be empty or absent unless --resume)")
    p.add_argument("--episodes", type=int, default=None,
                   help="scenario episodes (default 100); with --sumocfg: the most episodes per run (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seeds the plan, SUMO, sensors (>= 0)")
    p.add_argument("--workers", type=int, default=1, help="1: in-process; more: a local Ray instance")
    p.add_argument("--address", default=None, help="an existing Ray cluster (DATA must be on a shared filesystem)")
    p.add_argument("--resume", action="store_true", help="complete a killed run in --out (same config)")
    p.add_argument("--cameras", default="left,dash,right", help="comma list of left,dash,right")
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels")
    p.add_argument("--scenarios", default=None, help="comma list of built-in scenarios (default: all four)")
    g = p.add_argument_group("any SUMO traffic (--sumocfg)")
    g.add_argument("--sumocfg", default=None, help="record equipped vehicles of this SUMO scenario instead")
    g.add_argument("--equip-probability", type=float, default=None, help="share of vehicles equipped (seeded)")
    g.add_argument("--equip-ids", default=None, help="comma list of vehicle ids always equipped")
    g.add_argument("--equip-vtype", default=None, help="vehicle type whose vehicles are always equipped")
    g.add_argument("--careless-share", type=float, default=None,
                   help="share of drivers ignoring right of way (SUMO junction model), so collisions occur")
    g.add_argument("--end", type=float, default=None, help="stop each SUMO run at this time, s (default 300)")
    g.add_argument("--runs", type=int, default=None, help="independent SUMO runs (seeds), one task each (default 1)")
    g.add_argument("--resample", action="store_true", default=None,
                   help="keep the cfg's step length when it divides 0.05 s and record every k-th step "
                        "(default: run SUMO at 0.05 s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_generate)


def config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`GenerateConfig` an argparse namespace asks for (UserError on bad input)."""
    from risk_plugin.data.generate import GenerateConfig
    from risk_plugin.sim.frames import RecordConfig
    from risk_plugin.sim.scenarios import SCENARIOS

    record = RecordConfig(cameras=_csv(args.cameras), image_size=args.image_size)
    if args.sumocfg is None:
        given = [f"--{n.replace('_', '-')}" for n in TRAFFIC_ONLY if getattr(args, n) is not None]
        if given:
            raise UserError(f"{', '.join(given)} need(s) --sumocfg")
        scenarios = _csv(args.scenarios) if args.scenarios is not None else SCENARIOS
        return GenerateConfig(episodes=100 if args.episodes is None else args.episodes, seed=args.seed,
                              scenarios=scenarios, record=record)
    from risk_plugin.data.record_traffic import TrafficConfig
    from risk_plugin.sim.sumocfg import read_sumocfg

    if args.scenarios is not None:
        raise UserError("--scenarios and --sumocfg exclude each other")
    cfg = read_sumocfg(args.sumocfg)  # fails early, in one line
    traffic = TrafficConfig(
        sumocfg=str(cfg.path),
        equip_probability=args.equip_probability or 0.0,
        equip_ids=_csv(args.equip_ids) if args.equip_ids else (),
        equip_vtype=args.equip_vtype,
        careless_share=args.careless_share or 0.0,
        end_s=300.0 if args.end is None else args.end,
        max_episodes=50 if args.episodes is None else args.episodes,
        runs=1 if args.runs is None else args.runs,
        resample=bool(args.resample),
    )
    from risk_plugin.sim.sumocfg import step_plan

    step_plan(cfg.step_length_s, resample=traffic.resample)  # refuses an impossible resample now
    return GenerateConfig(episodes=traffic.max_episodes, seed=args.seed, scenarios=(), record=record,
                          traffic=traffic)


def cmd_generate(args: argparse.Namespace) -> int:
    from risk_plugin.data.generate import format_summary, generate

    config = config_from_args(args)
    summary = generate(config, out=Path(args.out), workers=args.workers, address=args.address, resume=args.resume,
                       progress=not args.no_progress)
    if args.json:
        _print_json(summary)
    else:
        print(format_summary(summary))
    return 0


# -- dataset ----------------------------------------------------------------------------------
def add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="check or summarise a generated dataset")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    c = dsub.add_parser("check", help="verify every episode file against the manifest; exit 1 if any is bad")
    c.add_argument("data", help="dataset directory")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    c.set_defaults(func=cmd_dataset_check)
    s = dsub.add_parser("stats", help="counts per scenario, class balance, sizes")
    s.add_argument("data", help="dataset directory")
    s.add_argument("--json", action="store_true", help="print the stats as one JSON object")
    s.set_defaults(func=cmd_dataset_stats)


def cmd_dataset_check(args: argparse.Namespace) -> int:
    from risk_plugin.data.dataset import check_dataset

    report = check_dataset(args.data)
    if args.json:
        _print_json({"data_dir": args.data, "ok": report.ok, "episodes": report.n_rows, "episodes_ok": report.n_ok,
                     "bad": [{"file": f, "reason": r} for f, r in report.bad]})
    else:
        for f, reason in report.bad:
            print(f"BAD {f}: {reason}")
        print(f"dataset check {args.data}: {report.n_ok} of {report.n_rows} episodes ok, "
              f"{len(report.bad)} bad file(s)")
    if not report.ok:
        sys.stdout.flush()
        return 1
    return 0


def cmd_dataset_stats(args: argparse.Namespace) -> int:
    from risk_plugin.data.dataset import dataset_stats, format_stats

    stats = dataset_stats(args.data)
    if args.json:
        _print_json(stats)
    else:
        print(format_stats(stats))
    return 0
