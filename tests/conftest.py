"""Fixtures shared by all tests. Plain helpers (the CLI runner, tiny nets, toy datasets) are in
``tests/helpers.py`` and imported by name."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def cli_env() -> dict[str, str]:
    """Environment for running the installed ``risk-plugin`` script in a subprocess."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


@pytest.fixture
def cli_cmd() -> list[str]:
    return [sys.executable, "-m", "risk_plugin.cli.main"]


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


@pytest.fixture
def one_torch_thread():
    """One intra-op thread, as in a Ray worker: on a tiny model threads only cost start-up, and the
    in-process and the Ray sweeps then compute the same numbers."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
