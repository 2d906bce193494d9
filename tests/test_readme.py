"""The README's dataset and model commands, run in order as written, with only their sizes made tiny.

A user copies these blocks; each must run on what the one before it wrote. The commands are read
from README.md itself (not copied here), so a README edit that breaks the flow fails this test.
"""
from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
# sizes only: what the README asks for, made small enough for a test; nothing else is changed
TINY = (("--episodes 600", "--episodes {episodes}"), ("--epochs 20", "--epochs 1"), ("--epochs 8", "--epochs 1"),
        ("--samples 1000", "--samples 5"), ("--samples 30", "--samples 2"), ("--workers 2", "--workers 1"),
        ("--k 10", "--k 2"), ("--seeds 101-104", "--seeds 101"))
# the lines that give no size of their own get the tiny ones appended (defaults: 10 folds, 20 epochs)
TINY_DEFAULTS = {"experiment ": "--k 2 --epochs 1 --stride 6"}


def readme_block(heading: str) -> list[str]:
    """The commands of the first ```sh block under ``## heading``, comments dropped."""
    text = README.read_text()
    section = text.split(f"\n## {heading}\n", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, flags=re.S)
    assert block is not None, f"no sh block under ## {heading}"
    lines = [ln.split("  #")[0].strip() for ln in block.group(1).splitlines()]
    return [ln for ln in lines if ln]


def as_test_command(line: str, *, episodes: int, episode_id: str | None) -> list[str]:
    for big, small in TINY:
        line = line.replace(big, small.format(episodes=episodes))
    line = line.replace(" [MODEL ...]", "")  # usage notation: one or more models
    if episode_id is not None:
        line = line.replace("<id>", episode_id)
    for sub, sizes in TINY_DEFAULTS.items():
        if line.startswith(f".venv/bin/risk-plugin {sub}"):
            line = f"{line} {sizes}"
    words = shlex.split(line)
    assert words[0] == ".venv/bin/risk-plugin", line
    return [sys.executable, "-m", "risk_plugin.cli", *words[1:]]


def run_flow(tmp_path: Path, *, episodes: int, keep: tuple[str, ...]) -> dict[str, subprocess.CompletedProcess]:
    """Run the Datasets then The model blocks in ``tmp_path``; a line runs when it starts with one of
    ``keep`` (the risk-plugin subcommand and its first words). Lines on the user's own sumocfg are left
    out (no such file here)."""
    done: dict[str, subprocess.CompletedProcess] = {}
    episode_id = None
    for line in [*readme_block("Datasets"), *readme_block("The model")]:
        sub = line.removeprefix(".venv/bin/risk-plugin ")
        if "my.sumocfg" in line or not sub.startswith(keep):
            continue
        cmd = as_test_command(line, episodes=episodes, episode_id=episode_id)
        proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"README line failed: {line}\n{proc.stderr[-2000:]}"
        done[sub] = proc
        if episode_id is None and (tmp_path / "DATA" / "episodes").is_dir():
            episode_id = sorted(p.stem for p in (tmp_path / "DATA" / "episodes").glob("*.h5"))[0]
    return done


def test_readme_dataset_and_model_commands_run_in_order(tmp_path):
    keep = ("generate --out DATA ", "dataset ", "train ", "predict ")
    done = run_flow(tmp_path, episodes=2, keep=keep)
    ran = [sub.split()[0] for sub in done]
    assert ran.count("generate") == 2 and ran.count("dataset") == 2 and ran.count("train") == 2 and "predict" in ran
    manifest = json.loads((tmp_path / "DATA" / "dataset.json").read_text())
    assert manifest["config"]["episodes"] == 2
    assert len(list((tmp_path / "DATA" / "episodes").glob("*.h5"))) == 2
    assert (tmp_path / "MODEL" / "model.safetensors").is_file() and (tmp_path / "MODEL2" / "model.json").is_file()
    pred = json.loads(next(p.stdout for sub, p in done.items() if sub.startswith("predict")))
    assert 0.0 <= pred["p_q05"] <= pred["p_mean"] <= pred["p_q95"] <= 1.0
    assert pred["model"] == "MODEL" and Path(tmp_path, pred["histogram"]).is_file()


@pytest.mark.slow
def test_readme_model_studies_run_in_order(tmp_path):
    """The rest of the block: CV, the camera study and the plugin evaluation (2 folds of 8 episodes)."""
    keep = ("generate --out DATA ", "train --data DATA --out MODEL ", "cv ", "experiment ", "plugin-eval ")
    done = run_flow(tmp_path, episodes=8, keep=keep)
    assert {sub.split()[0] for sub in done} == {"generate", "train", "cv", "experiment", "plugin-eval"}
