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
    return [sys.executable, "-m", "risk_plugin.cli"]
