"""Reading a user's ``.sumocfg``: the parts that decide how we run it, and how SUMO is stepped.

Frames are recorded and served at 20 Hz. A sumocfg with another step length is run at 0.05 s
(override, the default), or with ``resample=True`` kept at its own step when that divides 0.05 s
exactly, taking every k-th step as a frame (labels use every step). Anything else is refused:
frames are never taken at the wrong rate silently.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from risk_plugin.errors import UserError
from risk_plugin.sim.frames import FRAME_PERIOD_S
from risk_plugin.sim.session import SUMOCFG_ROOTS, check_xml_file

SUMO_DEFAULT_STEP_S = 1.0


@dataclass(frozen=True)
class SumocfgInfo:
    """The parts of a sumocfg that decide how we run it."""

    path: Path
    net_file: Path
    step_length_s: float
    begin_s: float


def cfg_value(root: ET.Element, option: str) -> str | None:
    for el in root.iter(option):  # SUMO ignores the section an option sits in
        if el.get("value") is not None:
            return el.get("value")
    return None


def read_sumocfg(path: str | Path) -> SumocfgInfo:
    """Parse ``path`` for its net file, step length (SUMO's default 1 s) and begin time.

    The root element may be ``<configuration>`` or ``<sumoConfiguration>`` (SUMO's examples)."""
    p = check_xml_file(path, kind="sumocfg", root_tag=SUMOCFG_ROOTS).resolve()
    root = ET.parse(p).getroot()
    net = cfg_value(root, "net-file")
    if not net:
        raise UserError(f"sumocfg {path} names no net-file")
    net_path = (p.parent / net.split(",")[0].strip()).resolve()
    if not net_path.is_file():
        raise UserError(f"sumocfg {path}: net file {net_path} not found")
    try:
        step = float(cfg_value(root, "step-length") or SUMO_DEFAULT_STEP_S)
        begin = float(cfg_value(root, "begin") or 0.0)
    except ValueError as exc:
        raise UserError(f"sumocfg {path}: {exc}") from None
    return SumocfgInfo(path=p, net_file=net_path, step_length_s=step, begin_s=begin)


@dataclass(frozen=True)
class StepPlan:
    """How SUMO is stepped and which steps become frames."""

    session_step_s: float
    substeps: int  # SUMO steps per recorded frame
    mode: str  # "native" | "override" | "resample"
    cfg_step_s: float


def step_plan(cfg_step_s: float, *, resample: bool) -> StepPlan:
    """0.05 s steps, or the cfg's own when ``resample`` and it divides 0.05 s exactly; else a UserError."""
    if math.isclose(cfg_step_s, FRAME_PERIOD_S, rel_tol=0, abs_tol=1e-12):
        return StepPlan(FRAME_PERIOD_S, 1, "native", cfg_step_s)
    if not resample:
        return StepPlan(FRAME_PERIOD_S, 1, "override", cfg_step_s)
    ratio = FRAME_PERIOD_S / cfg_step_s
    k = round(ratio)
    if k < 2 or abs(ratio - k) > 1e-9 * k:
        raise UserError(f"cannot resample a {cfg_step_s:g} s step to 20 Hz frames: it must divide 0.05 s "
                        f"exactly (e.g. 0.01, 0.025); drop --resample to run it at 0.05 s instead")
    return StepPlan(cfg_step_s, k, "resample", cfg_step_s)
