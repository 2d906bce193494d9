"""Every entry point is a ``risk-plugin`` subcommand: --help shows the defaults (the config classes'),
bad input is one line naming the flag, and the new commands run for real on tiny settings."""
from __future__ import annotations

import argparse
import ast
import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.cli.args import HelpFormatter, field_default, flags_of, print_json
from risk_plugin.cli.main import build_parser
from risk_plugin.errors import FieldError, UserError
from tests.helpers import one_line_error, run_cli

ROOT = Path(__file__).resolve().parents[2]
TRAFFIC_CFG = ROOT / "sumo_nets" / "intersection_traffic.sumocfg"


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(argv path, parser) of every subcommand, nested ones (bench NAME, dataset check) included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


MINE = ("simulate", "run", "sweep", "bench", "demo", "generate", "dataset", "delay-sweep", "plugin-eval")


# -- help -------------------------------------------------------------------------------------
def test_every_subcommand_has_help_and_the_new_ones_exist():
    paths = [path for path, _ in _commands(build_parser())]
    for new in (("bench", "soak"), ("bench", "render-soak"), ("delay-sweep",), ("plugin-eval",)):
        assert new in paths
    for path in paths:
        rc, out, err = run_cli([*path, "--help"])
        assert rc == 0 and out.startswith(f"usage: risk-plugin {' '.join(path)}"), (path, err)
    rc, out, _ = run_cli(["--help"])
    assert rc == 0 and "delay-sweep" in out and "plugin-eval" in out


def test_help_shows_every_default():
    formatter = HelpFormatter("risk-plugin")
    missing = []
    for path, parser in _commands(build_parser()):
        if path[0] not in MINE:
            continue
        for action in parser._actions:
            takes_value = action.nargs != 0 and not isinstance(action, argparse._SubParsersAction)
            if takes_value and not action.required and (action.option_strings or action.nargs in ("?", "*")):
                if "(default: " not in formatter._get_help_string(action):
                    missing.append(f"{' '.join(path)} {action.dest}")
    assert not missing
    _, out, _ = run_cli(["run", "--help"])
    text = " ".join(out.split("options:", 1)[1].split())  # the option list, not the usage line
    for flag, shown in (("--samples SAMPLES", "100"), ("--brake-decel BRAKE_DECEL", "6.0"),
                        ("--brake-release BRAKE_RELEASE", "2.0"), ("--delay DELAY", "1.0")):
        assert text.split(flag, 1)[1].split("(default: ", 1)[1].startswith(f"{shown})"), flag
    _, out, _ = run_cli(["generate", "--help"])
    assert "(default: 100; with --sumocfg: 50 per run)" in " ".join(out.split())


def test_building_the_parser_imports_no_config_module():
    code = ("import sys; from risk_plugin.cli.main import build_parser; build_parser(); "
            "heavy = [m for m in ('risk_plugin.plugin.config', 'risk_plugin.plugin.run', 'risk_plugin.data.generate', "
            "'risk_plugin.sim.frames', 'torch') if m in sys.modules]; assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


# -- defaults ---------------------------------------------------------------------------------
def test_cli_defaults_are_the_config_classes_defaults():
    from risk_plugin.cli.data import config_from_args
    from risk_plugin.data.generate import GenerateConfig
    from risk_plugin.data.record_traffic import TrafficConfig
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.run import RunConfig
    from risk_plugin.plugin.sweep import SweepConfig
    from risk_plugin.sim.equip import EquipPolicy

    parser = build_parser()
    run = parser.parse_args(["run", "--scenario", "from_right"])
    pc, rc = PluginConfig(), RunConfig(scenario="x")
    assert (run.samples, run.flag_threshold, run.react, run.react_source, run.react_quantile,
            run.brake_decel, run.brake_release, run.ttc_threshold) == (
        pc.samples, pc.flag_threshold, pc.react, pc.react_source, pc.react_quantile_threshold,
        pc.brake_decel_mps2, pc.brake_release_s, pc.ttc_threshold_s)
    assert run.every is None  # the model's own interval (model.json serving.every), like --flag-threshold
    assert (run.delay, run.seed, run.end, run.model, run.log) == (rc.delay_s, rc.seed, rc.end_s, rc.model, rc.log)
    assert run.equip_probability == EquipPolicy().probability and run.equip_ids == ""
    sweep = parser.parse_args(["sweep", "--out", "o"])
    sc = SweepConfig()
    assert (sweep.delays, sweep.seeds, sweep.scenarios, sweep.variants) == (
        sc.delays_s, sc.seeds, ",".join(sc.scenarios), ",".join(sc.variants))
    assert config_from_args(parser.parse_args(["generate", "--out", "o"])) == GenerateConfig()
    traffic = config_from_args(parser.parse_args(["generate", "--out", "o", "--sumocfg", str(TRAFFIC_CFG),
                                                  "--equip-ids", "a"])).traffic
    assert traffic == TrafficConfig(sumocfg=traffic.sumocfg, equip_ids=("a",))
    demo = parser.parse_args(["demo"])
    assert (demo.workers, demo.samples) == (field_default("risk_plugin.judge.demo:run_demo.workers"), 100)
    soak = parser.parse_args(["bench", "soak"])
    assert (soak.sim_s, soak.every_s, soak.samples, soak.every) == (3600.0, 300.0, 20, 10)


# -- errors: the library names the field, the CLI the flag ------------------------------------
def test_field_error_words():
    e = FieldError("PluginConfig", "samples", "must be >= 0, got -1")
    assert isinstance(e, UserError) and str(e) == "PluginConfig.samples must be >= 0, got -1"
    assert e.message(lambda owner, field: "--samples") == "--samples must be >= 0, got -1"
    assert e.message(lambda owner, field: None) == str(e)
    two = FieldError("T", "a", "give {a} or {b}", also=("b",))
    assert str(two) == "give T.a or T.b" and two.message(lambda o, f: {"a": "--a"}.get(f)) == "give --a or T.b"
    back = pickle.loads(pickle.dumps(two))
    assert (back.owner, back.field, back.also, str(back)) == ("T", "a", ("b",), str(two))


def test_library_errors_name_the_config_field():
    from risk_plugin.data.generate import GenerateConfig
    from risk_plugin.data.record_traffic import TrafficConfig
    from risk_plugin.plugin.config import PluginConfig
    from risk_plugin.plugin.run import RunConfig
    from risk_plugin.sim.equip import EquipPolicy
    from risk_plugin.sim.frames import RecordConfig

    for make, text in (
        (lambda: PluginConfig(samples=-1), "PluginConfig.samples must be >= 0, got -1"),
        (lambda: PluginConfig(react_quantile_threshold=1.5), "PluginConfig.react_quantile_threshold must be in [0, 1]"),
        (lambda: PluginConfig(flag_threshold=-0.1), "PluginConfig.flag_threshold must be in [0, 1]"),
        (lambda: PluginConfig(brake_release_s=-1.0), "PluginConfig.brake_release_s must be >= 0 s"),
        (lambda: RunConfig(scenario="from_right", end_s=0.0), "RunConfig.end_s must be > 0 s, got 0.0"),
        (lambda: EquipPolicy(probability=2.0), "EquipPolicy.probability must be in [0, 1], got 2.0"),
        (lambda: TrafficConfig(sumocfg="x", equip_ids=("a",), end_s=-1.0), "TrafficConfig.end_s must be"),
        (lambda: GenerateConfig(seed=-1), "GenerateConfig.seed must be an integer >= 0, got -1"),
        (lambda: RecordConfig(image_size=4), "RecordConfig.image_size must be"),
    ):
        with pytest.raises(FieldError) as info:
            make()
        assert str(info.value).startswith(text), str(info.value)
        assert "--" not in str(info.value)


@pytest.mark.parametrize("argv, line", [
    (["run", "--scenario", "from_right", "--samples", "-1"], "--samples must be >= 0, got -1"),
    (["run", "--scenario", "from_right", "--react-quantile", "1.5"], "--react-quantile must be in [0, 1], got 1.5"),
    (["run", "--scenario", "from_right", "--flag-threshold", "2"], "--flag-threshold must be in [0, 1], got 2.0"),
    (["run", "--scenario", "from_right", "--end", "0"], "--end must be > 0 s, got 0.0"),
    (["run", "--scenario", "from_right", "--equip-probability", "2"], "--equip-probability must be in [0, 1]"),
    (["run", "--scenario", "from_right", "--brake-release", "-1"], "--brake-release must be >= 0 s"),
    (["generate", "--out", "OUT", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["generate", "--out", "OUT", "--image-size", "4"], "--image-size must be"),
    (["generate", "--out", "OUT", "--sumocfg", str(TRAFFIC_CFG), "--equip-probability", "2"],
     "--equip-probability must be within [0, 1], got 2.0"),
    (["generate", "--out", "OUT", "--sumocfg", str(TRAFFIC_CFG), "--equip-ids", "a", "--end", "0"],
     "--end must be a positive number of seconds, got 0.0"),
    (["sweep", "--out", "OUT", "--samples", "-1"], "--samples must be >= 0, got -1"),
    (["bench", "soak", "--sim-s", "0"], "--sim-s must be"),
    (["bench", "soak", "--every", "0"], "--every must be >= 1, got 0"),
    (["delay-sweep", "--seeds", "0"], "--seeds must be an integer >= 1, got 0"),
    (["delay-sweep", "--delays", "-1"], "--delays must be"),
    (["plugin-eval", "--samples", "-1"], "--samples must be"),
    (["plugin-eval", "--scenarios", "sideways"], "--scenarios must name scenarios"),
    (["bench", "sim", "--repeats", "0"], "--repeats must be >= 1"),
    (["bench", "render-soak", "--steps", "0"], "--steps"),
    (["familiarity", "--evals", "OUT", "--out", "OUT", "--domain-tolerance", "0"], "--domain-tolerance must be > 0"),
    (["familiarity", "--evals", "OUT", "--out", "OUT", "--domain-radius", "-5"], "--domain-radius must be >= 0 m"),
])
def test_cli_error_names_the_flag(argv, line, tmp_path):
    rc, out, err = run_cli([str(tmp_path / "o") if a == "OUT" else a for a in argv])
    got = one_line_error(rc, err)
    assert line in got and "Config." not in got, got


def test_each_config_field_option_is_known_to_the_error_mapping():
    flags = {}
    for path, parser in _commands(build_parser()):
        flags[path] = flags_of(parser)
    assert flags[("run",)][("PluginConfig", "react_quantile_threshold")] == "--react-quantile"
    assert flags[("run",)][("RunConfig", "end_s")] == "--end" and flags[("run",)][("RunConfig", "sumocfg")] == "SUMOCFG"
    assert flags[("generate",)][("TrafficConfig", "end_s")] == "--end"
    assert flags[("generate",)][("TrafficConfig", "max_episodes")] == "--episodes"
    assert flags[("bench", "soak")][("PluginConfig", "samples")] == "--samples"


# -- print_json -------------------------------------------------------------------------------
def test_print_json_is_valid_json_for_every_caller(capsys):
    print_json({"path": Path("a/b"), "nan": math.nan, "f32": np.float32(0.5), "i64": np.int64(3), "ok": [1, None]})
    assert json.loads(capsys.readouterr().out) == {"path": "a/b", "nan": None, "f32": 0.5, "i64": 3, "ok": [1, None]}
    code = ("import sys; from pathlib import Path; from risk_plugin.cli.args import print_json; "
            "print_json({'a': 1, 'p': Path('x')}); assert 'torch' not in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and json.loads(r.stdout) == {"a": 1, "p": "x"}, r.stderr


# -- the old scripts are library modules now --------------------------------------------------
@pytest.mark.parametrize("module", ["risk_plugin/bench/soak.py", "risk_plugin/sim/delay_sweep.py",
                                    "risk_plugin/judge/plugin_eval.py"])
def test_former_scripts_have_no_parser_and_no_main(module):
    tree = ast.parse((ROOT / module).read_text())
    imports = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imports |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "argparse" not in imports and not any(i.startswith("risk_plugin.cli") for i in imports)
    assert "__main__" not in (ROOT / module).read_text()


# -- the new commands, for real on tiny settings ----------------------------------------------
def test_bench_timing_commands_parse_as_before(monkeypatch):
    import risk_plugin.bench.mc as mc

    monkeypatch.setattr(mc, "bench_mc", lambda repeats: [{"bench": "mc", "repeats": repeats}])
    rc, out, err = run_cli(["bench", "mc", "--repeats", "2"])
    assert rc == 0 and [json.loads(x) for x in out.splitlines()] == [{"bench": "mc", "repeats": 2}], err
    rc, out, _ = run_cli(["bench", "mc"])
    assert json.loads(out) == {"bench": "mc", "repeats": 5}


def test_bench_soak_runs(tiny_model_dir, tmp_path):
    log = tmp_path / "risk.parquet"
    rc, out, err = run_cli(["bench", "soak", "--sim-s", "20", "--every-s", "10", "--equip-probability", "0.3",
                            "--samples", "2", "--every", "20", "--model", str(tiny_model_dir), "--log", str(log)])
    assert rc == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    summary = rows[-1]
    assert summary["summary"] is True and summary["sim_s"] == pytest.approx(20.0)
    assert summary["equipped_vehicles"] >= 1 and summary["evaluations"] >= 1 and log.is_file()
    assert len(rows) >= 3 and all({"sim_s", "rss_mb", "py_objects", "modules"} <= set(r) for r in rows[:-1])


def test_bench_render_soak_runs():
    rc, out, err = run_cli(["bench", "render-soak", "--steps", "40", "--vehicles", "4", "--render-every", "20"])
    assert rc == 0, err
    row = json.loads(out)
    assert row["steps"] == 40 and row["renders"] == 2 and row["bodies_end"] == row["bodies_max"]


def test_delay_sweep_runs():
    rc, out, err = run_cli(["delay-sweep", "--seeds", "1", "--delays", "0,1.5"])
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == "Collision share over 1 seeds per delay (s):"
    assert lines[2] == "| scenario | 0 | 1.5 |"
    assert lines[7] == "| `headon_collision` | 1.00 | 1.00 |" and lines[6] == "| `headon_miss` | 0.00 | 0.00 |"
    assert out.count("every seed has both outcomes") == 2


def test_plugin_eval_runs_and_compares_models(tiny_model_dir):
    rc, out, err = run_cli(["plugin-eval", str(tiny_model_dir), str(tiny_model_dir), "--seeds", "3",
                            "--samples", "2", "--scenarios", "headon_collision"])
    assert rc == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    runs, summary = rows[:2], rows[2:]
    assert [(r["scenario"], r["seed"], r["delay_s"]) for r in runs] == [("headon_collision", 3, 1.0)] * 2
    assert all(r["collided"] and r["frames"] > 0 and "sustained_lead_s" in r for r in runs)
    assert len(summary) == 1 and summary[0]["summary"] and summary[0]["runs"] == 2  # one model path, twice
    rc, _, err = run_cli(["plugin-eval", str(tiny_model_dir / "missing"), "--scenarios", "headon_collision"])
    assert "model directory" in one_line_error(rc, err)
