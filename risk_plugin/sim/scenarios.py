"""The paper's four two-car intersection scenarios on ``sumo_nets/intersection.net.xml``.

The ego drives west→east (W2C, C2E).  The foe starts at rest like the ego and, at t=0,
accelerates at its full acceleration to its top speed; the ego is commanded to go after
``delay_s``.  Both vehicles ignore right of way (speed mode 38: only max accel/decel are kept)
so collisions really happen; SUMO is run with ``--collision.action warn`` so that a collision
is reported and both cars drive on (labels need only the first overlap).

* ``from_right``        foe S→N (S2C, C2N), crossing from the ego's right.
* ``from_left``         foe N→S (N2C, C2S), crossing from the ego's left.
* ``headon_miss``       foe E→W in its own lane (E2C, C2W): never collides.
* ``headon_collision``  foe E→W *in the ego's lane*.  SUMO has no route against the lane
  direction, so the foe is inserted on E2C and then *pose-driven*: every step it is placed with
  ``moveToXY(keepRoute=2)`` on the ego lane's centre line, heading west, at the position its own
  kinematics (full acceleration to top speed) give.  It always collides.

Parameter ranges (sampled with the episode seed; the delay is given):

===========================  ==============  ===================================================
parameter                    range           note
===========================  ==============  ===================================================
foe_max_speed_mps            8 – 14          top speed (≈ 29–50 km/h)
foe_accel_mps2               2.5 – 4.0       "full torque"
ego_target_speed_mps         8 – 14
ego_accel_mps2               2.0 – 3.5
ego_length_m, foe_length_m   4.0 – 5.0       width 1.8 m, height 1.5 m
foe_start_m                  35 – 70         foe front bumper to the conflict point
conflict_delay_s             0.5 – 2.5       crossing scenarios: the delay at which both centres
                                             reach the conflict point together; it fixes
                                             ``ego_start_m``.  Delays within ≈ ±0.6 s of it
                                             collide, delays further away miss.
ego_start_m                  15 – 140        ego front bumper to the conflict point (head-on:
                                             sampled 35 – 70 directly)
===========================  ==============  ===================================================
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

SCENARIOS = ("from_right", "from_left", "headon_miss", "headon_collision")
CROSSING = ("from_right", "from_left")

LANE_WIDTH_M = 3.5
JUNCTION_XY = (150.0, 150.0)  # centre node C in net coordinates (netOffset 150,150)
EGO_LANE_Y = JUNCTION_XY[1] - LANE_WIDTH_M / 2  # eastbound lane centre line
WIDTH_M = 1.8
HEIGHT_M = 1.5
EGO_COLOR = (235, 235, 235, 255)
FOE_COLOR = (220, 30, 30, 255)
EGO_ID = "ego"
FOE_ID = "foe"
# Speed mode 38 = bit1 (max accel) + bit2 (max decel) + bit5 (disregard right of way inside the
# junction); bit0 (safe speed), bit3 (right of way) and bit4 (red light) are off.
IGNORE_RIGHT_OF_WAY_SPEED_MODE = 38

ROUTES = {
    "ego": ("W2C", "C2E"),
    "from_right": ("S2C", "C2N"),
    "from_left": ("N2C", "C2S"),
    "headon_miss": ("E2C", "C2W"),
    "headon_collision": ("E2C", "C2W"),
}
_RANGES: dict[str, tuple[float, float]] = {
    "foe_max_speed_mps": (8.0, 14.0),
    "foe_accel_mps2": (2.5, 4.0),
    "ego_target_speed_mps": (8.0, 14.0),
    "ego_accel_mps2": (2.0, 3.5),
    "ego_length_m": (4.0, 5.0),
    "foe_length_m": (4.0, 5.0),
    "foe_start_m": (35.0, 70.0),
    "conflict_delay_s": (0.5, 2.5),
    "headon_ego_start_m": (35.0, 70.0),
}
EGO_START_LIMITS_M = (15.0, 140.0)


def default_net_file() -> Path:
    return Path(str(resources.files("sumo_nets") / "intersection.net.xml"))


@dataclass(frozen=True)
class ScenarioParams:
    """Everything that defines one scenario episode (the resolved parameters are saved with it)."""

    scenario: str
    delay_s: float
    foe_max_speed_mps: float
    foe_accel_mps2: float
    ego_target_speed_mps: float
    ego_accel_mps2: float
    ego_length_m: float
    foe_length_m: float
    ego_start_m: float
    foe_start_m: float
    conflict_delay_s: float | None = None
    max_duration_s: float = 20.0
    margin_s: float = 1.0

    def __post_init__(self) -> None:
        validate_scenario(self.scenario)
        validate_delay(self.delay_s)
        for name in ("foe_max_speed_mps", "foe_accel_mps2", "ego_target_speed_mps", "ego_accel_mps2",
                     "ego_length_m", "foe_length_m", "ego_start_m", "foe_start_m", "max_duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UserError(f"scenario parameter {name} must be a positive number, got {value}")


def validate_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return name


def validate_delay(delay_s: float) -> float:
    if not (isinstance(delay_s, int | float) and math.isfinite(delay_s) and delay_s >= 0):
        raise UserError(f"delay must be a finite number of seconds >= 0, got {delay_s}")
    return float(delay_s)


def distance_after(t_s: float, *, accel: float, vmax: float) -> float:
    """Distance covered from rest in ``t_s`` at constant ``accel`` capped at ``vmax``."""
    if t_s <= 0:
        return 0.0
    t_ramp = vmax / accel
    if t_s <= t_ramp:
        return 0.5 * accel * t_s * t_s
    return 0.5 * vmax * t_ramp + vmax * (t_s - t_ramp)


def time_to_cover(s_m: float, *, accel: float, vmax: float) -> float:
    """Inverse of :func:`distance_after`."""
    s_ramp = 0.5 * vmax * vmax / accel
    if s_m <= s_ramp:
        return math.sqrt(2.0 * s_m / accel)
    return vmax / accel + (s_m - s_ramp) / vmax


def sample_params(scenario: str, *, delay_s: float, seed: int) -> ScenarioParams:
    """Draw one episode's parameters from the documented ranges with ``numpy.random.default_rng(seed)``."""
    validate_scenario(scenario)
    validate_delay(delay_s)
    rng = np.random.default_rng([int(seed), SCENARIOS.index(scenario)])
    for _ in range(1000):
        p = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in _RANGES.items()}
        if scenario in CROSSING:
            foe_centre = p["foe_start_m"] + p["foe_length_m"] / 2
            t_foe = time_to_cover(foe_centre, accel=p["foe_accel_mps2"], vmax=p["foe_max_speed_mps"])
            t_ego = t_foe - p["conflict_delay_s"]
            ego_centre = distance_after(t_ego, accel=p["ego_accel_mps2"], vmax=p["ego_target_speed_mps"])
            ego_start = ego_centre - p["ego_length_m"] / 2
            conflict_delay: float | None = p["conflict_delay_s"]
        else:
            ego_start = p["headon_ego_start_m"]
            conflict_delay = None
        if EGO_START_LIMITS_M[0] <= ego_start <= EGO_START_LIMITS_M[1]:
            return ScenarioParams(
                scenario=scenario, delay_s=float(delay_s),
                foe_max_speed_mps=p["foe_max_speed_mps"], foe_accel_mps2=p["foe_accel_mps2"],
                ego_target_speed_mps=p["ego_target_speed_mps"], ego_accel_mps2=p["ego_accel_mps2"],
                ego_length_m=p["ego_length_m"], foe_length_m=p["foe_length_m"],
                ego_start_m=ego_start, foe_start_m=p["foe_start_m"], conflict_delay_s=conflict_delay,
            )
    raise RuntimeError("could not sample scenario parameters within limits")  # pragma: no cover


def conflict_point(scenario: str) -> tuple[float, float]:
    """Where the foe's path crosses the ego lane's centre line (net coordinates)."""
    jx, jy = JUNCTION_XY
    half = LANE_WIDTH_M / 2
    if scenario == "from_right":  # northbound lane: x = jx + half
        return (jx + half, EGO_LANE_Y)
    if scenario == "from_left":  # southbound lane: x = jx - half
        return (jx - half, EGO_LANE_Y)
    return (jx, EGO_LANE_Y)  # head-on: distances measured to the junction centre line


class ScenarioDriver:
    """Puts the two cars into a running SUMO and commands them every step."""

    def __init__(self, params: ScenarioParams) -> None:
        self.p = params
        self._ego_going = False

    # -- set-up ------------------------------------------------------------------------------
    def setup(self, sim: Any) -> None:
        p = self.p
        for role, length, accel, vmax, color in (
            ("ego", p.ego_length_m, p.ego_accel_mps2, p.ego_target_speed_mps, EGO_COLOR),
            ("foe", p.foe_length_m, p.foe_accel_mps2, p.foe_max_speed_mps, FOE_COLOR),
        ):
            vt = f"{role}_type"
            sim.vehicletype.copy("DEFAULT_VEHTYPE", vt)
            sim.vehicletype.setLength(vt, length)
            sim.vehicletype.setWidth(vt, WIDTH_M)
            sim.vehicletype.setHeight(vt, HEIGHT_M)
            sim.vehicletype.setAccel(vt, accel)
            sim.vehicletype.setDecel(vt, 7.5)
            sim.vehicletype.setEmergencyDecel(vt, 9.0)
            sim.vehicletype.setMaxSpeed(vt, vmax)
            sim.vehicletype.setMinGap(vt, 0.5)
            sim.vehicletype.setImperfection(vt, 0.0)
            sim.vehicletype.setSpeedDeviation(vt, 0.0)
            sim.vehicletype.setColor(vt, color)
        sim.route.add("route_ego", list(ROUTES["ego"]))
        sim.route.add("route_foe", list(ROUTES[p.scenario]))

        cx, cy = conflict_point(p.scenario)
        ego_lane_len = sim.lane.getLength(f"{ROUTES['ego'][0]}_0")
        ego_lane_end_x = sim.lane.getShape(f"{ROUTES['ego'][0]}_0")[-1][0]
        ego_depart = ego_lane_len - (p.ego_start_m - (cx - ego_lane_end_x))
        if not (p.ego_length_m <= ego_depart <= ego_lane_len):
            raise UserError(f"ego start {p.ego_start_m:.1f} m does not fit on the approach lane")
        sim.vehicle.add(EGO_ID, "route_ego", typeID="ego_type", depart="now",
                        departPos=f"{ego_depart:.3f}", departSpeed="0", departLane="0")

        foe_edge = ROUTES[p.scenario][0]
        foe_lane_len = sim.lane.getLength(f"{foe_edge}_0")
        foe_lane_end = sim.lane.getShape(f"{foe_edge}_0")[-1]
        if p.scenario in CROSSING:
            past_stop = abs(cy - foe_lane_end[1])
        else:
            past_stop = abs(foe_lane_end[0] - cx)
        foe_depart = foe_lane_len - (p.foe_start_m - past_stop)
        if not (p.foe_length_m <= foe_depart <= foe_lane_len):
            raise UserError(f"foe start {p.foe_start_m:.1f} m does not fit on the approach lane")
        sim.vehicle.add(FOE_ID, "route_foe", typeID="foe_type", depart="now",
                        departPos=f"{foe_depart:.3f}", departSpeed="0", departLane="0")
        sim.vehicle.setColor(EGO_ID, EGO_COLOR)  # a vehicle's own colour wins over its type's
        sim.vehicle.setColor(FOE_ID, FOE_COLOR)
        for vid in (EGO_ID, FOE_ID):
            sim.vehicle.setSpeedMode(vid, IGNORE_RIGHT_OF_WAY_SPEED_MODE)
            sim.vehicle.setLaneChangeMode(vid, 0)
        sim.vehicle.setSpeed(EGO_ID, 0.0)
        sim.vehicle.setSpeed(FOE_ID, p.foe_max_speed_mps)
        self._foe_start_x = cx + p.foe_start_m  # head-on: front bumper x at t=0

    # -- per step ----------------------------------------------------------------------------
    def before_step(self, sim: Any, t_next_s: float) -> None:
        """Commands for the step that ends at ``t_next_s``."""
        p = self.p
        if not self._ego_going and t_next_s > p.delay_s + 1e-9:
            sim.vehicle.setSpeed(EGO_ID, p.ego_target_speed_mps)
            self._ego_going = True
        if p.scenario == "headon_collision":
            s = distance_after(t_next_s, accel=p.foe_accel_mps2, vmax=p.foe_max_speed_mps)
            sim.vehicle.moveToXY(FOE_ID, "", -1, self._foe_start_x - s, EGO_LANE_Y, angle=270.0, keepRoute=2)

    def action(self, t_s: float, ego_speed_mps: float) -> tuple[float, float]:
        """The ego's commanded (speed m/s, accelerator 0..1) in force at ``t_s``."""
        if t_s < self.p.delay_s - 1e-9:
            return 0.0, 0.0
        target = self.p.ego_target_speed_mps
        return target, 1.0 if ego_speed_mps < target - 1e-3 else 0.0
