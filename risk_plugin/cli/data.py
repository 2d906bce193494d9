"""CLI entry points for ``risk-plugin generate`` and ``risk-plugin dataset check|stats``.

``add_generate(sub)`` / ``add_dataset(sub)`` each add one subparser to the main CLI's
subparsers; their ``func(args) -> int`` raises :class:`UserError` on bad input (one line, exit 2).
Heavy modules load only when a command runs.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from risk_plugin.cli.args import Lazy, add_command, csv_list, default_of, field_default, option, print_json
from risk_plugin.errors import UserError

TRAFFIC_ONLY = ("equip_probability", "equip_ids", "equip_vtype", "careless_share", "end", "runs", "resample",
                "select", "calm_probability", "before", "near_miss", "label_truth")
# the own-net and demand-mix flags: (argparse dest, FactoryConfig field, conversion)
USER_NET_FLAGS = (("factory_net", "net_file", None), ("factory_osm", "osm_file", None),
                  ("vehicle_mix", "vehicle_mix", "mix"), ("pedestrian_period", "pedestrian_period_s", None),
                  ("careless_style", "careless_style", None))
FACTORY_FLAGS = ("factory_seed", "kinds", "junction_types", "insert_until", "factory_careless_share",
                 *(dest for dest, _, _ in USER_NET_FLAGS))


def _traffic_default(name: str) -> Any:
    return default_of(f"TrafficConfig.{name}")


# -- generate ---------------------------------------------------------------------------------
def add_generate(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "generate", help="generate a labelled dataset (episodes/*.h5 + manifest.parquet)",
                    description="Generate a labelled dataset from the built-in scenarios or from any "
                                ".sumocfg. Same --seed gives the same dataset whatever --workers.")
    p.add_argument("--out", required=True, help="dataset directory (must be empty or absent unless --resume)")
    option(p, "--episodes", type=int, default=None, field=("GenerateConfig.episodes", "TrafficConfig.max_episodes"),
           default_text=Lazy(lambda: f"{field_default('GenerateConfig.episodes')}; with --sumocfg: "
                                     f"{field_default('TrafficConfig.max_episodes')} per run", text=str),
           help="scenario episodes; with --sumocfg: the most episodes per run")
    option(p, "--seed", type=int, field="GenerateConfig.seed", help="seeds the plan, SUMO, sensors (>= 0)")
    option(p, "--workers", type=int, default=default_of("risk_plugin.data.generate:generate.workers"),
           help="1: in-process; more: a local Ray instance")
    option(p, "--address", default=None, default_text="none: a local Ray",
           help="an existing Ray cluster (DATA must be on a shared filesystem)")
    p.add_argument("--resume", action="store_true",
                   help="complete a killed or stopped run in --out (same config); files in episodes/ it did not "
                        "write are moved to episodes/.unlisted/, never deleted")
    option(p, "--cameras", field="RecordConfig.cameras", convert=",".join, help="comma list of left,dash,right")
    option(p, "--image-size", type=int, field="RecordConfig.image_size", help="square image size in pixels")
    p.add_argument("--radar", action="store_true",
                   help="also record a radar of the other vehicles (range, closing speed, closest approach: "
                        "RADAR_COLUMNS in docs/architecture.md) in each frame's state")
    p.add_argument("--road", action="store_true",
                   help="also record the right of way at the junction ahead (distance, priority / yield / stop / "
                        "red, foes, open: ROAD_COLUMNS in docs/architecture.md) in each frame's state")
    p.add_argument("--conflict", action="store_true",
                   help="also record where the vehicle's path crosses other vehicles' at the junction ahead "
                        "(time gap, both times and distances, who yields: CONFLICT_COLUMNS in docs/architecture.md)")
    option(p, "--scenarios", default=None, field="GenerateConfig.scenarios",
           default_text=default_of("GenerateConfig.scenarios"), help="comma list of built-in scenarios")
    g = p.add_argument_group("any SUMO traffic (--sumocfg)")
    option(g, "--sumocfg", default=None, field="TrafficConfig.sumocfg", default_text="none: the built-in scenarios",
           help="record equipped vehicles of this SUMO scenario instead")
    option(g, "--equip-probability", type=float, default=None, field="TrafficConfig.equip_probability",
           default_text=_traffic_default("equip_probability"), help="share of vehicles equipped (seeded)")
    option(g, "--equip-ids", default=None, field="TrafficConfig.equip_ids", default_text=_traffic_default("equip_ids"),
           help="comma list of vehicle ids always equipped")
    option(g, "--equip-vtype", default=None, field="TrafficConfig.equip_vtype",
           default_text=_traffic_default("equip_vtype"), help="vehicle type whose vehicles are always equipped")
    option(g, "--careless-share", type=float, default=None, field="TrafficConfig.careless_share",
           default_text=_traffic_default("careless_share"),
           help="share of drivers ignoring right of way (SUMO junction model), so collisions occur")
    option(g, "--end", type=float, default=None, field="TrafficConfig.end_s", default_text=_traffic_default("end_s"),
           help="stop each SUMO run at this time, s")
    option(g, "--runs", type=int, default=None, field="TrafficConfig.runs", default_text=_traffic_default("runs"),
           help="independent SUMO runs (seeds), one task each")
    option(g, "--resample", action="store_true", default=None, field="TrafficConfig.resample",
           help="keep the cfg's step length when it divides 0.05 s and record every k-th step "
                "(default: run SUMO at 0.05 s)")
    option(g, "--select", default=None, field="TrafficConfig.select", default_text=_traffic_default("select"),
           help="all: every equipped vehicle from departure; events: a SUMO-only pre-pass picks every collision "
                "and near miss (the seconds before it) plus a sample of calm driving")
    option(g, "--calm-probability", type=float, default=None, field="TrafficConfig.calm_probability",
           default_text=_traffic_default("calm_probability"), help="events: share of other vehicles kept as calm")
    option(g, "--before", type=float, default=None, field="TrafficConfig.before_s",
           default_text=_traffic_default("before_s"), help="events: seconds kept before each event, s")
    option(g, "--near-miss", type=float, default=None, field="TrafficConfig.near_miss_m",
           default_text=_traffic_default("near_miss_m"), help="events: closest approach under this is a near miss, m")
    option(g, "--label-truth", default=None, field="TrafficConfig.label_truth", choices=("rule", "sumo", "any"),
           default_text=_traffic_default("label_truth"),
           help="which contacts label an episode collided: rule (the truth rule), sumo (SUMO's list), any contact")
    f = p.add_argument_group("the net-and-demand factory (--factory-nets: traffic over many generated nets, "
                             "plus --episodes scenario episodes)")
    option(f, "--factory-nets", type=int, default=None, field="FactoryConfig.nets", default_text="none",
           help="build this many nets into OUT/nets and record their traffic (use --select events)")
    _factory_options(f, prefix="factory-")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_generate)


def _factory_options(g: Any, *, prefix: str = "") -> None:
    """The factory's flags (``--factory-seed`` etc. under generate; ``--seed`` etc. under factory)."""
    option(g, f"--{prefix}seed", type=int, default=None, field="FactoryConfig.seed",
           default_text=default_of("FactoryConfig.seed"), dest="factory_seed", help="seeds every net's parameters")
    option(g, "--kinds", default=None, field="FactoryConfig.kinds", default_text=default_of("FactoryConfig.kinds"),
           help="comma list of net kinds: grid, spider, random, junction")
    option(g, "--junction-types", default=None, field="FactoryConfig.junction_types",
           default_text=default_of("FactoryConfig.junction_types"), help="comma list of junction types drawn from")
    option(g, "--insert-until", type=float, default=None, field="FactoryConfig.insert_until_s",
           default_text=default_of("FactoryConfig.insert_until_s"), help="departures stop here, s")
    option(g, f"--{prefix}careless-share", type=float, default=None,
           field="FactoryConfig.careless_share", dest="factory_careless_share",
           default_text=default_of("FactoryConfig.careless_share"),
           help="share of drivers of the careless vType (ignore foes, run reds, close following)")
    user_net_options(g, prefix=prefix)


def user_net_options(g: Any, *, prefix: str = "") -> None:
    """The factory's own-net and demand-mix flags (``factory``, ``generate --factory-nets``, ``traffic-eval``)."""
    option(g, f"--{prefix}net", default=None, metavar="FILE.net.xml", field="FactoryConfig.net_file",
           dest="factory_net", default_text="none: generated nets",
           help="your own SUMO net (.net.xml or .net.xml.gz): every net is demand drawn over it")
    option(g, f"--{prefix}osm", default=None, metavar="FILE.osm", field="FactoryConfig.osm_file", dest="factory_osm",
           default_text="none: generated nets",
           help="your own OpenStreetMap extract, imported with netconvert (signals, sidewalks, bicycle lanes)")
    option(g, "--vehicle-mix", default=None, metavar="CLASS:SHARE,...", field="FactoryConfig.vehicle_mix",
           default_text="passenger cars only",
           help="shares of departures by vClass beside passenger cars, e.g. bus:0.05,truck:0.1,bicycle:0.1 "
                "(bus, coach, truck, trailer, delivery, taxi, emergency, motorcycle, moped, bicycle)")
    option(g, "--pedestrian-period", type=float, default=None, field="FactoryConfig.pedestrian_period_s",
           default_text="no pedestrians", help="a person trip (walking) departs every this many seconds")
    option(g, "--careless-style", default=None, field="FactoryConfig.careless_style",
           default_text=default_of("FactoryConfig.careless_style"),
           help="how the careless drivers are careless: ignore_foes (ignore right of way, run reds), tailgate "
                "(quarter-second headway, 30 %% over the limit), or both comma-joined (the share split evenly)")


def user_net_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The FactoryConfig fields the own-net flags of ``args`` set."""
    from risk_plugin.data.factory import parse_vehicle_mix

    out: dict[str, Any] = {}
    for flag, name, conv in USER_NET_FLAGS:
        v = getattr(args, flag, None)
        if v is not None:
            out[name] = parse_vehicle_mix(v) if conv == "mix" else v
    return out


def factory_config_from_args(args: argparse.Namespace, nets: int) -> Any:
    from risk_plugin.data.factory import FactoryConfig

    given: dict[str, Any] = {"nets": nets}
    for flag, name, conv in (("factory_seed", "seed", None), ("kinds", "kinds", csv_list),
                             ("junction_types", "junction_types", csv_list), ("insert_until", "insert_until_s", None),
                             ("factory_careless_share", "careless_share", None)):
        v = getattr(args, flag)
        if v is not None:
            given[name] = conv(v) if conv else v
    return FactoryConfig(**given, **user_net_fields(args))


def add_factory(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "factory", help="build varied SUMO scenarios (nets + careless demand) from a seed",
                    description="Build --nets SUMO scenarios into OUT/<net_id>/ (net, vTypes, trips, "
                                "scenario.sumocfg, spec.json) with netgenerate/netconvert and randomTrips.py; "
                                "with --net or --osm, demand over your own net (one scenario per --nets). "
                                "Resumable: nets already built are kept; nets SUMO rejects are named in "
                                "OUT/factory.json.")
    p.add_argument("out", help="output directory")
    option(p, "--nets", type=int, field="FactoryConfig.nets", help="how many nets")
    _factory_options(p)
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_factory)


def cmd_factory(args: argparse.Namespace) -> int:
    from risk_plugin.data.factory import build_factory
    from risk_plugin.files import check_output_dir

    config = factory_config_from_args(args, args.nets)
    out = check_output_dir(args.out, what="factory OUT")
    result = build_factory(out, config, log=lambda m: print(m, file=sys.stderr))
    doc = {"out": str(out), "built": len(result.built), "rejected": result.rejected,
           "sumocfgs": [str(p) for p in result.sumocfgs()]}
    if args.json:
        print_json(doc)
    else:
        print(f"{out}: {len(result.built)} nets built, {len(result.rejected)} rejected")
        for p in result.sumocfgs():
            print(f"  {p}")
    return 0 if result.built else 1


def config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`GenerateConfig` an argparse namespace asks for (UserError on bad input)."""
    from risk_plugin.data.generate import GenerateConfig
    from risk_plugin.sim.frames import RecordConfig
    from risk_plugin.sim.radar import RadarConfig

    record = RecordConfig(cameras=csv_list(args.cameras), image_size=args.image_size,
                          radar=RadarConfig() if args.radar else None, road=bool(args.road),
                          conflict=bool(args.conflict))
    if args.factory_nets is None:
        given = [f"--{n.replace('_', '-')}" for n in FACTORY_FLAGS if getattr(args, n) is not None]
        if given:
            raise UserError(f"{', '.join(given)} need(s) --factory-nets")
    else:
        if args.sumocfg is not None:
            raise UserError("--factory-nets and --sumocfg exclude each other")
        return _factory_generate_config(args, record)
    if args.sumocfg is None:
        given = [f"--{n.replace('_', '-')}" for n in TRAFFIC_ONLY if getattr(args, n) is not None]
        if given:
            raise UserError(f"{', '.join(given)} need(s) --sumocfg")
        scenarios = csv_list(args.scenarios) if args.scenarios is not None else field_default("GenerateConfig.scenarios")
        episodes = field_default("GenerateConfig.episodes") if args.episodes is None else args.episodes
        return GenerateConfig(episodes=episodes, seed=args.seed, scenarios=scenarios, record=record)
    from risk_plugin.data.record_traffic import TrafficConfig
    from risk_plugin.sim.sumocfg import read_sumocfg

    if args.scenarios is not None:
        raise UserError("--scenarios and --sumocfg exclude each other")
    cfg = read_sumocfg(args.sumocfg)  # fails early, in one line

    def given_or_default(value: Any, name: str) -> Any:
        return field_default(f"TrafficConfig.{name}") if value is None else value

    traffic = TrafficConfig(
        sumocfg=str(cfg.path),
        equip_probability=args.equip_probability or field_default("TrafficConfig.equip_probability"),
        equip_ids=csv_list(args.equip_ids) if args.equip_ids else field_default("TrafficConfig.equip_ids"),
        equip_vtype=args.equip_vtype,
        careless_share=args.careless_share or field_default("TrafficConfig.careless_share"),
        end_s=given_or_default(args.end, "end_s"),
        max_episodes=given_or_default(args.episodes, "max_episodes"),
        runs=given_or_default(args.runs, "runs"),
        resample=bool(args.resample),
    )
    from risk_plugin.sim.sumocfg import step_plan

    step_plan(cfg.step_length_s, resample=traffic.resample)  # refuses an impossible resample now
    traffic = _with_select(traffic, args)
    return GenerateConfig(episodes=traffic.max_episodes, seed=args.seed, scenarios=(), record=record,
                          traffic=traffic)


def _with_select(traffic: Any, args: argparse.Namespace) -> Any:
    from dataclasses import replace

    given = {name: getattr(args, flag) for flag, name in (("select", "select"), ("calm_probability", "calm_probability"),
                                                          ("before", "before_s"), ("near_miss", "near_miss_m"),
                                                          ("label_truth", "label_truth"))
             if getattr(args, flag) is not None}
    return replace(traffic, **given) if given else traffic


def _factory_generate_config(args: argparse.Namespace, record: Any) -> Any:
    """A factory dataset: --factory-nets nets recorded with the traffic flags (select events by
    default), plus --episodes scenario episodes (default 0) over --scenarios."""
    from risk_plugin.data.generate import GenerateConfig
    from risk_plugin.data.record_traffic import TrafficConfig

    factory = factory_config_from_args(args, args.factory_nets)
    for flag in ("equip_ids", "equip_vtype", "resample"):
        if getattr(args, flag):
            raise UserError(f"--{flag.replace('_', '-')} does not apply to --factory-nets")
    traffic = TrafficConfig(
        sumocfg="", select=args.select or "events",
        equip_probability=args.equip_probability or field_default("TrafficConfig.equip_probability"),
        careless_share=args.careless_share or 0.0,  # the factory's demand has its own careless drivers
        end_s=args.end if args.end is not None else factory.insert_until_s + 60.0,
        max_episodes=500,  # per run: the events selection decides, this only bounds a pathological net
        runs=args.runs if args.runs is not None else 1)
    traffic = _with_select(traffic, args)
    scenarios = csv_list(args.scenarios) if args.scenarios is not None else field_default("GenerateConfig.scenarios")
    return GenerateConfig(episodes=args.episodes or 0, seed=args.seed, scenarios=scenarios, record=record,
                          traffic=traffic, factory=factory)


def cmd_generate(args: argparse.Namespace) -> int:
    from risk_plugin.data.generate import format_summary, generate

    config = config_from_args(args)
    summary = generate(config, out=Path(args.out), workers=args.workers, address=args.address, resume=args.resume,
                       progress=not args.no_progress)
    if args.json:
        print_json(summary)
    else:
        print(format_summary(summary))
    return 0


# -- dataset ----------------------------------------------------------------------------------
def add_dataset(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "dataset", help="check or summarise a generated dataset")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    c = add_command(dsub, "check", help="verify every episode file against the manifest; exit 1 if any is bad")
    c.add_argument("data", help="dataset directory")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    c.set_defaults(func=cmd_dataset_check)
    s = add_command(dsub, "stats", help="counts per scenario, class balance, sizes")
    s.add_argument("data", help="dataset directory")
    s.add_argument("--json", action="store_true", help="print the stats as one JSON object")
    s.set_defaults(func=cmd_dataset_stats)


def cmd_dataset_check(args: argparse.Namespace) -> int:
    from risk_plugin.data.dataset import check_dataset

    report = check_dataset(args.data)
    if args.json:
        print_json({"data_dir": args.data, "ok": report.ok, "episodes": report.n_rows, "episodes_ok": report.n_ok,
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
        print_json(stats)
    else:
        print(format_stats(stats))
    return 0
