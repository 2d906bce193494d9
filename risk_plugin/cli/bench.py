"""``risk-plugin bench NAME``: the benchmarks (``sim``, ``render``, ``mc``, ``generate``, ``step``,
``uncertainty``: timed figures, ``--repeats``), the plugin's memory soak (``soak``) and the renderer's (``render-soak``).
Each prints one JSON object per figure (the soak: per memory sample, then a summary)."""
from __future__ import annotations

import argparse

from risk_plugin.cli.args import add_command, default_of, int_at_least, option, print_json
from risk_plugin.errors import UserError

BENCHES: dict[str, tuple[str, str, str]] = {
    # name: (module, function, what it measures) — imported only when that bench runs
    "sim": ("risk_plugin.bench.sim", "bench_sim", "SUMO steps per second, libsumo vs traci"),
    "render": ("risk_plugin.bench.render", "bench_render", "camera frames per second and the bridge's overhead"),
    "mc": ("risk_plugin.bench.mc", "bench_mc", "MC-dropout passes: seconds for 1 to 1000 passes"),
    "generate": ("risk_plugin.bench.generate", "bench_generate", "dataset generation: episodes per second by workers"),
    "step": ("risk_plugin.bench.step", "bench_step", "the plugin's realtime factor and idle overhead"),
    "uncertainty": ("risk_plugin.bench.uncertainty", "bench_uncertainty",
                    "what the uncertainty signals cost: per prediction of 16 vehicles, and the RTF with risk.ood"),
}
RENDER_SOAK = "risk_plugin.bench.render:soak"


def add_bench(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "bench", help="benchmarks and soaks; one JSON object per figure",
                    description="Benchmarks and soaks; each prints one JSON object per figure. "
                                "`risk-plugin bench NAME --help` lists NAME's options.")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name, (_, _, what) in BENCHES.items():
        b = add_command(bsub, name, help=what)
        b.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median is reported)")
        if name == "step":
            option(b, "--model", default=None, default_text="the shipped model",
                   help="model directory or shipped name (traffic, paper) to time")
            option(b, "--traffic-sumocfg", default=None,
                   default_text="SUMO's own signalised crossing example (tools/game/cross.sumocfg of its wheel)",
                   help="the traffic of the realtime_factor_traffic figure")
            option(b, "--traffic-sim-s", type=float, default=90.0, help="simulated seconds of that figure")
            option(b, "--threads", type=int, field="RunConfig.torch_threads",
                   help="torch threads while timing (run's default)")
        if name == "uncertainty":
            option(b, "--model", required=True, help="a model with a familiarity fit (risk-plugin familiarity)")
            option(b, "--threads", type=int, field="RunConfig.torch_threads", help="torch threads while timing")
            option(b, "--gal-samples", type=int, default=8, help="passes of the gal_std signal")
            option(b, "--sim-s", type=float, default=10.0, help="simulated seconds per realtime-factor run")
        b.set_defaults(func=_cmd_bench)
    _add_soak(bsub)
    _add_render_soak(bsub)


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    if args.repeats < 1:
        raise UserError("--repeats must be >= 1")
    module, func, _ = BENCHES[args.bench]
    extra = {}
    if args.bench == "step":
        if not args.traffic_sim_s > 0:
            raise UserError(f"--traffic-sim-s must be > 0, got {args.traffic_sim_s}")
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        extra = {"model_dir": args.model, "traffic_sumocfg": args.traffic_sumocfg, "traffic_sim_s": args.traffic_sim_s,
                 "threads": args.threads}
    if args.bench == "uncertainty":
        if args.threads < 1 or args.gal_samples < 2 or not args.sim_s > 0:
            raise UserError("--threads must be >= 1, --gal-samples >= 2 and --sim-s > 0")
        extra = {"model_dir": args.model, "threads": args.threads, "gal_samples": args.gal_samples,
                 "sim_s": args.sim_s}
    for row in getattr(importlib.import_module(module), func)(repeats=args.repeats, **extra):
        print_json(row)
    return 0


# -- soak -------------------------------------------------------------------------------------
def _add_soak(bsub: argparse._SubParsersAction) -> None:
    p = add_command(bsub, "soak", help="the plugin's memory over a long run with traffic",
                    description="A long plugin run on intersection_traffic.sumocfg (about 1,100 vehicles/h, "
                                "a share of them equipped): one JSON line per --every-s simulated seconds with "
                                "the resident memory, the Python heap and the equipped vehicles, then a summary. "
                                "A leak shows as Python objects or RSS that keep growing after start-up.")
    option(p, "--sim-s", type=float, field=("SoakConfig.sim_s", "RunConfig.end_s"), help="simulated seconds")
    option(p, "--every-s", type=float, field="SoakConfig.every_s", help="memory sample period, simulated s")
    option(p, "--equip-probability", type=float, field=("SoakConfig.equip_probability", "EquipPolicy.probability"),
           help="share of the vehicles equipped (seeded)")
    option(p, "--samples", type=int, field=("SoakConfig.samples", "PluginConfig.samples"),
           help="MC-dropout passes per prediction")
    option(p, "--every", type=int, field=("SoakConfig.every", "PluginConfig.every"),
           help="predict every k-th 20 Hz frame")
    option(p, "--log", field=("SoakConfig.log", "RunConfig.log"), help="keep the risk log here (.parquet or .csv)")
    option(p, "--model", field=("SoakConfig.model", "RunConfig.model"), default_text="the shipped model",
           help="model directory")
    p.add_argument("--no-ttc", action="store_true",
                   help="without SUMO's SSM device (the TTC baseline), whose encounter records are SUMO's own memory")
    g = p.add_mutually_exclusive_group()
    option(g, "--sumocfg", field=("SoakConfig.sumocfg", "RunConfig.sumocfg"), default_text="intersection_traffic.sumocfg",
           help="the traffic to soak in")
    option(g, "--grid", type=int, default=None, field="GridTrafficConfig.grid", default_text="no grid",
           help="instead, a netgenerate grid of N×N junctions with randomTrips.py demand (over 1,000 vehicles at "
                "once at the defaults below), written to --grid-dir")
    option(p, "--grid-period", type=float, field="GridTrafficConfig.period_s", help="grid: one departure every s")
    option(p, "--grid-insert-until", type=float, field="GridTrafficConfig.insert_until_s",
           help="grid: departures stop at this time, s")
    option(p, "--grid-seed", type=int, field="GridTrafficConfig.seed", help="grid: seeds the net and the trips")
    option(p, "--grid-dir", default=None, default_text="a temporary folder", help="grid: where its files go")
    p.set_defaults(func=_cmd_soak)


def _cmd_soak(args: argparse.Namespace) -> int:
    import tempfile

    from risk_plugin.bench.soak import SoakConfig, run_soak

    with tempfile.TemporaryDirectory(prefix="risk-plugin-grid-") as tmp:
        sumocfg = args.sumocfg
        if args.grid is not None:
            from risk_plugin.bench.grid_traffic import GridTrafficConfig, build_grid_traffic

            grid = GridTrafficConfig(grid=args.grid, period_s=args.grid_period, insert_until_s=args.grid_insert_until,
                                     seed=args.grid_seed)
            sumocfg = str(build_grid_traffic(args.grid_dir or tmp, grid))
        cfg = SoakConfig(sim_s=args.sim_s, every_s=args.every_s, equip_probability=args.equip_probability,
                         samples=args.samples, every=args.every, log=args.log, model=args.model, sumocfg=sumocfg,
                         ttc_baseline=not args.no_ttc)
        print_json(run_soak(cfg, emit=print_json))
    return 0


# -- render-soak ------------------------------------------------------------------------------
def _add_render_soak(bsub: argparse._SubParsersAction) -> None:
    p = add_command(bsub, "render-soak", help="the renderer's bodies and memory over many steps of churning traffic",
                    description="Syncs the pybullet bridge with synthetic traffic that keeps entering and leaving "
                                "(no SUMO) and renders the ego's cameras; prints one JSON object with the body "
                                "counts (bounded: the pool reuses bodies) and RSS at the start, after 10 % and at "
                                "the end.")
    p.add_argument("--steps", type=int_at_least(1), default=20000, help="bridge syncs (0.05 s each)")
    option(p, "--vehicles", type=int_at_least(1), default=default_of(f"{RENDER_SOAK}.vehicles"),
           help="vehicles at any time")
    option(p, "--render-every", type=int_at_least(0), default=default_of(f"{RENDER_SOAK}.render_every"),
           help="render the ego's cameras every N steps (0: never)")
    option(p, "--image-size", type=int_at_least(8), default=default_of(f"{RENDER_SOAK}.image_size"),
           help="square image size in pixels")
    option(p, "--seed", type=int_at_least(0), default=default_of(f"{RENDER_SOAK}.seed"), help="seeds the traffic")
    p.set_defaults(func=_cmd_render_soak)


def _cmd_render_soak(args: argparse.Namespace) -> int:
    from risk_plugin.bench.render import soak

    print_json(soak(args.steps, vehicles=args.vehicles, render_every=args.render_every, image_size=args.image_size,
                    seed=args.seed))
    return 0
