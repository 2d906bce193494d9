from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# A model small enough to train in a second on 32x32 images (CLI tests of train/cv/experiment).
TINY_MODEL_TOML = """
[model]
stem_stride = 8
stem_channels = 4
filters = 4
lstm_hidden = 8
head_hidden = 8

[train]
epochs = 1
batch_size = 32
"""


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """The CLI in-process (no interpreter start-up per call): exit code, stdout, stderr."""
    import contextlib
    import io

    from risk_plugin.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse errors
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def one_line_error(rc: int, err: str) -> str:
    """Assert the bad-input contract (exit 2, one line naming the problem) and return the line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("risk-plugin"), err
    return lines[0]


@pytest.fixture
def cli_env() -> dict[str, str]:
    """Environment for running the installed ``risk-plugin`` script in a subprocess."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


@pytest.fixture
def cli_cmd() -> list[str]:
    return [sys.executable, "-m", "risk_plugin.cli.main"]


def build_tiny_net(directory: Path, *, step_length_s: float = 0.05, flows: str | None = None) -> Path:
    """A T-junction the project has never seen (skewed arms, two lanes on the main road) and a
    .sumocfg with a little traffic; returns the .sumocfg path."""
    import subprocess

    from risk_plugin.sim.session import sumo_binary

    directory.mkdir(parents=True, exist_ok=True)
    (directory / "t.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="j" x="80" y="10" type="priority"/>'
        '<node id="b" x="170" y="0"/><node id="c" x="95" y="-90"/></nodes>')
    (directory / "t.edg.xml").write_text(
        '<edges><edge id="aj" from="a" to="j" numLanes="2" speed="13.9"/><edge id="ja" from="j" to="a" numLanes="2" speed="13.9"/>'
        '<edge id="jb" from="j" to="b" numLanes="2" speed="13.9"/><edge id="bj" from="b" to="j" numLanes="2" speed="13.9"/>'
        '<edge id="cj" from="c" to="j" numLanes="1" speed="10"/><edge id="jc" from="j" to="c" numLanes="1" speed="10"/></edges>')
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-n", "t.nod.xml", "-e", "t.edg.xml", "-o", "t.net.xml", "--no-turnarounds"],
                   cwd=directory, check=True, capture_output=True)
    flows = flows or (
        '<flow id="ab" begin="0" end="600" period="4" from="aj" to="jb" departSpeed="max"/>'
        '<flow id="ba" begin="1" end="600" period="5" from="bj" to="ja" departSpeed="max"/>'
        '<flow id="cb" begin="2" end="600" period="7" from="cj" to="jb" departSpeed="max"/>')
    (directory / "t.rou.xml").write_text(f"<routes>{flows}</routes>")
    (directory / "t.sumocfg").write_text(
        '<configuration><input><net-file value="t.net.xml"/><route-files value="t.rou.xml"/></input>'
        f'<time><step-length value="{step_length_s}"/></time></configuration>')
    return directory / "t.sumocfg"


@pytest.fixture
def tiny_model_dir(tmp_path: Path) -> Path:
    """An untrained, tiny DPM checkpoint (dash camera, 32x32) for plumbing tests of the plugin."""
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import DPM, ModelConfig

    cfg = ModelConfig(cameras=("dash",), image_size=32, state_dim=5 + 5, action_dim=2, stem_stride=8,
                      filters=4, stem_channels=4, lstm_hidden=8, head_hidden=8)
    out = tmp_path / "tiny_model"
    checkpoint.save(out, DPM(cfg), {"note": "untrained, for tests"})
    return out
