"""Import pybullet quietly: its C library prints "pybullet build time: ..." on import, which
would corrupt the JSON that our commands print on stdout (and clutter one-line errors on stderr)."""
from __future__ import annotations

import os
import sys
from types import ModuleType


def load() -> ModuleType:
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
    return pybullet
