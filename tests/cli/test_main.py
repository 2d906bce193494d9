"""The command line as a user meets it: JSON out, one-line errors with exit code 2."""
from __future__ import annotations

import json
import subprocess


def _run(cmd, env, *args):
    return subprocess.run([*cmd, *args], capture_output=True, text=True, env=env, timeout=120)


def test_simulate_json_summary(cli_cmd, cli_env, tmp_path):
    r = _run(cli_cmd, cli_env, "simulate", "--scenario", "headon_collision", "--delay", "0.5", "--seed", "2",
             "--no-render", "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["scenario"] == "headon_collision" and out["collided"] is True
    assert {"parameters", "event_time_s", "min_distance_m", "n_steps"} <= set(out)
    assert out["parameters"]["delay_s"] == 0.5
    ego_csv = next(tmp_path.glob("*.ego.csv")).read_text().splitlines()
    assert len(ego_csv) == out["n_steps"] + 1


def test_bad_input_one_line_exit_2(cli_cmd, cli_env, tmp_path):
    bad_net = tmp_path / "bad.net.xml"
    bad_net.write_text("<net>")
    cases = [
        (["--scenario", "sideways", "--delay", "1"], "unknown scenario"),
        (["--scenario", "from_left", "--delay", "-1"], "delay"),
        (["--scenario", "from_left", "--delay", "1", "--net", str(tmp_path / "missing.net.xml")], "not found"),
        (["--scenario", "from_left", "--delay", "1", "--net", str(bad_net)], "malformed"),
    ]
    for args, needle in cases:
        r = _run(cli_cmd, cli_env, "simulate", *args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], r.stderr
        assert "Traceback" not in r.stderr
