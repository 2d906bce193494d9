"""``risk-plugin delay-sweep`` (the scenarios' collision share by delay, docs/scenarios.md) and
``risk-plugin plugin-eval`` (models inside SUMO on whole scenario runs: flags by episode part, lead time)."""
from __future__ import annotations

import argparse

from risk_plugin.cli.args import add_command, csv_list, float_list, int_range, option, print_json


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
    from risk_plugin.plugin.evaluation import PluginEvalConfig, run_evaluation

    cfg = PluginEvalConfig(models=tuple(args.models), seeds=tuple(args.seeds), samples=args.samples,
                           scenarios=tuple(args.scenarios))
    run_evaluation(cfg, emit=print_json)
    return 0
