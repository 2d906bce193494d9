"""`risk-plugin run` under faults: kill -9, SIGTERM, two runs on one log, unwritable outputs, a full
disk, equip rules that match nobody; and what SUMO users expect (risk in SUMO's own outputs, --scale).

Real SUMO, real pybullet, the tiny untrained model: these test the plumbing, not the risk.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from risk_plugin.plugin.risklog import (
    COLUMNS,
    TRUTH_COLUMNS,
    TRUTH_TIME_COLUMNS,
    lock_path,
    parts_dir,
    read_log,
)
from tests.helpers import build_tiny_net, one_line_error, run_cli

FAST = ("--samples", "2", "--seed", "1")
# Every vehicle of the tiny net's 600 s of flows: a run that logs until it is stopped.
ALL = ("--equip-vtype", "DEFAULT_VEHTYPE", "--end", "600")

# The real CLI in a subprocess, with every appended row also noted (wall clock, rows so far) in the
# file argv[1]: what "rows logged before the kill" is measured against.
NOTED_CLI = """
import os, sys, time
from risk_plugin.plugin import risklog
fd = os.open(sys.argv[1], os.O_WRONLY | os.O_CREAT | os.O_APPEND)
append = risklog.RiskLog.append
def noted(self, **row):
    append(self, **row)
    os.write(fd, f"{time.monotonic():.4f} {self.n_rows}\\n".encode())
risklog.RiskLog.append = noted
from risk_plugin.cli.main import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.fixture
def no_sumo(monkeypatch):
    """Records whether SUMO was started (it must not be, for a refusal up front)."""
    import risk_plugin.sim.session as session

    started = []

    class Refuse:
        def __init__(self, *a, **k):
            started.append(True)
            raise AssertionError("SUMO started")

    monkeypatch.setattr(session, "SumoSession", Refuse)
    return started


def _wait_for(cond, *, timeout_s, proc=None, what=""):
    t0 = time.monotonic()
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended early ({what}): {proc.communicate()}")
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _parts(log):
    d = parts_dir(log)
    return sorted(p.name for p in d.iterdir() if p.name.startswith("part-")) if d.is_dir() else []


def _contiguous(times):
    t = np.array(sorted(times))
    return len(t) > 1 and np.allclose(np.diff(t), 0.05)


def _no_gaps(rows, *, at_least=1):
    """Each vehicle's dpm rows are one unbroken 20 Hz run (a lost part would leave a gap)."""
    by_vehicle: dict[str, list[float]] = {}
    for r in rows:
        if r["method"] == "dpm":
            by_vehicle.setdefault(r["vehicle_id"], []).append(r["time_s"])
    long = [ts for ts in by_vehicle.values() if len(ts) > 1]
    return len(long) >= at_least and all(_contiguous(ts) for ts in long)


def test_kill_9_keeps_every_row_older_than_a_second(tmp_path, tiny_model_dir, cli_env):
    import pyarrow.parquet as pq

    cfg = build_tiny_net(tmp_path / "net")
    log, noted = tmp_path / "risk.parquet", tmp_path / "noted.txt"
    proc = subprocess.Popen([sys.executable, "-c", NOTED_CLI, str(noted), "run", str(cfg), "--model", str(tiny_model_dir),
                             *ALL, "--log", str(log), *FAST],
                            env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def notes():
            return [tuple(map(float, line.split())) for line in noted.read_text().splitlines()] if noted.exists() else []

        _wait_for(lambda: len(n := notes()) > 0 and n[-1][0] - n[0][0] >= 4.0, timeout_s=90, proc=proc,
                  what="4 s of logging")
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    n = notes()
    logged_before = max((rows for t, rows in n if t <= t_kill - 1.0), default=0)
    logged = int(n[-1][1])
    assert not log.exists() and _parts(log)  # no final file: the rows are in the parts
    table = read_log(log)  # an unfinished log: read from its parts
    readable = table.num_rows
    print(f"kill -9: {logged} rows logged, {logged_before} of them over 1 s before the kill, {readable} readable")
    assert readable >= 0.95 * logged_before and readable <= logged
    assert table.column_names == list(COLUMNS)
    assert pq.read_table(parts_dir(log)).num_rows == readable  # any Parquet reader takes the folder
    assert _no_gaps(table.to_pylist())  # every evaluation up to the last one on disk
    # the dead run's lock file is still there, but its lock died with it: a new run may write here
    assert lock_path(log).exists()
    from risk_plugin.plugin.risklog import RiskLog

    RiskLog(log).abandon()
    assert read_log(log).num_rows == readable  # and a run refused at start keeps the parts


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path, tiny_model_dir, cli_env):
    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.csv"
    proc = subprocess.Popen([sys.executable, "-m", "risk_plugin.cli", "run", str(cfg), "--model", str(tiny_model_dir),
                             *ALL, "--log", str(log), *FAST],
                            env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(_parts(log)) >= 2, timeout_s=90, proc=proc, what="two parts")
        on_disk = read_log(log).num_rows
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines == ["risk-plugin: terminated (SIGTERM)"], err
    assert log.exists() and not parts_dir(log).exists() and not lock_path(log).exists()
    table = read_log(log)  # the final log, with the ground truth known when it stopped
    truths = [TRUTH_TIME_COLUMNS["rule"], TRUTH_TIME_COLUMNS["sumo"]]
    assert table.column_names == [*COLUMNS, *TRUTH_COLUMNS, *truths] and table.num_rows >= on_disk
    assert _no_gaps(table.to_pylist())


def test_second_run_on_one_log_is_refused_and_the_first_goes_on(tmp_path, tiny_model_dir, cli_env, no_sumo):
    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.parquet"
    args = ["run", str(cfg), "--model", str(tiny_model_dir), *ALL, "--log", str(log), *FAST]
    first = subprocess.Popen([sys.executable, "-m", "risk_plugin.cli", *args],
                             env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(_parts(log)) >= 1, timeout_s=90, proc=first, what="the first part")
        part1 = (parts_dir(log) / "part-000001.parquet").read_bytes()
        rc, _, err = run_cli(args)
        line = one_line_error(rc, err)
        assert f"is being written by another run (pid {first.pid})" in line and str(log) in line
        assert not no_sumo  # refused before SUMO started
        assert (parts_dir(log) / "part-000001.parquet").read_bytes() == part1  # untouched
        assert lock_path(log).read_text().strip() == str(first.pid)
        n_before = read_log(log).num_rows
        _wait_for(lambda: len(_parts(log)) >= 3, timeout_s=90, proc=first, what="more parts")
        first.send_signal(signal.SIGTERM)  # the first run went on logging; end it
        out, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 143, err
    rows = read_log(log).to_pylist()
    assert len(rows) > n_before and _no_gaps(rows)
    assert not parts_dir(log).exists() and not lock_path(log).exists()


def test_every_output_path_is_checked_before_sumo_starts(tmp_path, tiny_model_dir, no_sumo):
    cfg = build_tiny_net(tmp_path / "net")
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_folder.parquet").mkdir()
    base = ["run", str(cfg), "--model", str(tiny_model_dir), "--equip-ids", "ab.0"]
    cases = [
        (["--log", "/proc/nope/r.parquet"], "--log's folder /proc/nope cannot be written"),  # read-only even for root
        (["--log", str(tmp_path / "a_file" / "r.parquet")], "a_file exists and is not a directory"),
        (["--log", str(tmp_path / "a_file" / "deeper" / "r.csv")], "a_file, which is a file"),
        (["--log", str(tmp_path / "a_folder.parquet")], "a_folder.parquet is a directory"),
        (["--log", str(tmp_path / "ok.parquet"), "--ssm-file", str(tmp_path / "a_file" / "ssm.xml")], "--ssm-file"),
    ]
    for extra, needle in cases:
        rc, _, err = run_cli([*base, *extra])
        assert needle in one_line_error(rc, err), (extra, err)
    assert not no_sumo
    assert not (tmp_path / "ok.parquet").exists() and not parts_dir(tmp_path / "ok.parquet").exists()
    assert not lock_path(tmp_path / "ok.parquet").exists()


def test_a_full_disk_mid_run_ends_in_one_line_and_keeps_the_rows(tmp_path, tiny_model_dir, monkeypatch):
    import pyarrow.parquet as pq

    real, writes = pq.write_table, []

    def disk_fills_up(table, where, *a, **k):  # two parts fit, then the disk is full
        writes.append(table.num_rows)
        if len(writes) > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(table, where, *a, **k)

    monkeypatch.setattr(pq, "write_table", disk_fills_up)
    # A part every 5 rows, not every second of wall time: the disk fills after 10 rows on any machine.
    from risk_plugin.plugin.risklog import RiskLog

    monkeypatch.setitem(RiskLog.__init__.__kwdefaults__, "flush_rows", 5)
    cfg = build_tiny_net(tmp_path / "net")
    log = tmp_path / "risk.parquet"
    rc, _, err = run_cli(["run", str(cfg), "--model", str(tiny_model_dir), "--equip-ids", "ab.0", "--end", "60",
                          "--log", str(log), *FAST])
    line = one_line_error(rc, err)
    assert "No space left on device" in line and str(log) in line
    assert f"the {sum(writes[:2])} rows written before are in {parts_dir(log)}" in line
    assert not log.exists() and not lock_path(log).exists()
    rows = read_log(log).to_pylist()  # the two parts that fitted
    assert len(rows) == sum(writes[:2]) > 0
    assert _contiguous([r["time_s"] for r in rows if r["method"] == "dpm"])
    import libsumo

    assert not libsumo.isLoaded()  # the run ended there, SUMO closed


def test_equip_vtype_the_sumocfg_does_not_declare_is_refused(tmp_path, tiny_model_dir, no_sumo):
    from risk_plugin.plugin.run import check_equip_vtype

    flows = ('<vType id="car"/><vTypeDistribution id="mix"><vType id="m1" probability="0.5"/>'
             '<vType id="m2" probability="0.5"/></vTypeDistribution><route id="r1" edges="aj jb"/>'
             '<flow id="f" type="car" route="r1" begin="0" end="60" period="3"/>'
             '<flow id="g" route="r1" begin="1" end="60" period="5"/>')
    cfg = build_tiny_net(tmp_path / "net", flows=flows)
    (tmp_path / "net" / "more.add.xml").write_text('<additional><vType id="bus" length="12"/></additional>')
    cfg.write_text(cfg.read_text().replace("</input>", '<additional-files value="more.add.xml"/></input>'))
    base = ["run", str(cfg), "--model", str(tiny_model_dir)]
    rc, _, err = run_cli([*base, "--equip-vtype", "truck"])
    line = one_line_error(rc, err)
    assert "--equip-vtype truck is not a vType of" in line and "declare bus, car, m1, m2" in line
    assert "DEFAULT_VEHTYPE" in line
    rc, _, err = run_cli([*base, "--equip-vtype", "mix"])  # SUMO types each of its vehicles m1 or m2
    assert "mix is a vTypeDistribution" in one_line_error(rc, err) and "(m1, m2)" in err
    assert not no_sumo
    for ok in ("car", "m1", "bus", "DEFAULT_VEHTYPE"):  # flow g names no type: SUMO's default
        check_equip_vtype(cfg, ok)


def test_equip_rule_that_matched_nobody_is_a_warning(tmp_path, tiny_model_dir):
    cfg = build_tiny_net(tmp_path / "net")
    base = ["run", str(cfg), "--model", str(tiny_model_dir), "--end", "4", "--json", *FAST]
    rc, out, err = run_cli([*base, "--equip-ids", "nope,ab.0,nada"])
    s = json.loads(out)
    assert rc == 0 and s["equipped_vehicles"] == 1
    assert s["warnings"] == ["--equip-ids: 2 of 3 listed vehicles never departed before the run ended: nope, nada"]
    assert err.splitlines() == [f"risk-plugin: warning: {s['warnings'][0]}"]
    rc, out, err = run_cli([*base, "--equip-probability", "0.000001"])
    s = json.loads(out)
    assert rc == 0 and s["equipped_vehicles"] == 0 and s["evaluations"] == 0
    (w,) = s["warnings"]
    assert w.startswith("--equip-probability 1e-06 equipped none of the ") and w.endswith(" vehicles that departed")
    assert err.splitlines() == [f"risk-plugin: warning: {w}"]


def test_risk_parameters_show_in_sumos_fcd_output(tmp_path, tiny_model_dir):
    """SUMO users read the risk where they read everything else: ``fcd-output.params``.

    The order: SUMO writes the FCD row labelled t at the end of its step from t to t+dt, the step
    after which TraCI (and the risk log) says time t+dt. The plugin sets the parameters in its step
    listener after TraCI's step to t, so the row labelled t holds the risk the log has at time_s t
    (between evaluations the last one before), worked out from the positions of the row labelled
    t-dt: one step behind the row's own positions. The run's last step has no FCD row (SUMO would
    write it during the step that never runs)."""
    cfg = build_tiny_net(tmp_path / "net")
    cfg.write_text(cfg.read_text().replace("</configuration>", '<output><fcd-output value="fcd.xml"/>'
                                           '<fcd-output.params value="risk.p,risk.flag"/></output></configuration>'))
    log = tmp_path / "risk.parquet"
    rc, _, err = run_cli(["run", str(cfg), "--model", str(tiny_model_dir), "--equip-ids", "ab.0", "--end", "4",
                          "--no-ttc", "--every", "2", "--log", str(log), *FAST])
    assert rc == 0, err
    fcd: dict[tuple[str, float], dict[str, str]] = {}
    for step in ET.parse(cfg.with_name("fcd.xml")).getroot().iter("timestep"):
        for v in step.iter("vehicle"):
            fcd[(v.get("id"), round(float(step.get("time")), 2))] = dict(v.attrib)
    logged = {round(r["time_s"], 2): r for r in read_log(log).to_pylist()}
    assert len(logged) > 20 and max(logged) == pytest.approx(4.0)
    assert ("ab.0", 4.0) not in fcd and ("ab.0", 3.95) in fcd
    del logged[4.0]
    for t, r in logged.items():
        row = fcd[("ab.0", t)]
        assert float(row["risk.p"]) == pytest.approx(r["p_mean"], abs=6e-5)
        assert row["risk.flag"] == ("1" if r["flagged"] else "0")
        held = fcd.get(("ab.0", round(t + 0.05, 2)))  # every 2nd frame: the value holds in between
        if held is not None:
            assert held["risk.p"] == row["risk.p"]
    first = min(logged)
    assert all("risk.p" not in a for (vid, t), a in fcd.items() if vid == "ab.0" and t < first)
    assert all("risk.p" not in a for (vid, _), a in fcd.items() if vid != "ab.0")  # not equipped


def test_scale_multiplies_the_demand(tmp_path, tiny_model_dir):
    flows = '<flow id="f" begin="0" end="20" number="5" from="aj" to="jb" departSpeed="max"/>'
    departed = {}
    for scale in ("1", "2"):
        cfg = build_tiny_net(tmp_path / f"net{scale}", flows=flows)
        cfg.write_text(cfg.read_text().replace("</configuration>",
                                               '<output><summary-output value="summary.xml"/></output></configuration>'))
        rc, out, err = run_cli(["run", str(cfg), "--model", str(tiny_model_dir), "--equip-vtype", "DEFAULT_VEHTYPE",
                                "--end", "21", "--scale", scale, "--no-ttc",
                                "--every", "20", "--json", *FAST])
        assert rc == 0, err
        steps = list(ET.parse(cfg.with_name("summary.xml")).getroot().iter("step"))
        departed[scale] = (int(steps[-1].get("inserted")), json.loads(out)["equipped_vehicles"])
    assert departed == {"1": (5, 5), "2": (10, 10)}
    rc, _, err = run_cli(["run", str(cfg), "--model", str(tiny_model_dir), "--equip-ids", "x", "--scale", "0"])
    assert "--scale must be a finite number > 0, got 0.0" in one_line_error(rc, err)
    rc, _, err = run_cli(["run", "--scenario", "from_right", "--scale", "2"])  # its vehicles come from TraCI
    assert "--scale scales a .sumocfg's demand; --scenario adds its vehicles itself" in one_line_error(rc, err)
