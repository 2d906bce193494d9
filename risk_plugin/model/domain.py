"""The driving domain: which junction types, vehicle classes and driver parameters a model was fitted on.

A density of the model's own features (:mod:`risk_plugin.model.familiarity`) sees what the cameras and
sensors show in one window. It cannot see *who* drives around the vehicle, nor what kind of junction
it is entering, until a window happens to look different: tailgaters look like ordinary traffic for
most of a window, and an all-way stop looks like a right-before-left junction (docs/traffic.md §8:
AUROC 0.50 and 0.63 for the density alone). The simulator knows both. This is the monitor of an
*operational design domain* (ODD) in the sense of SAE J3016 and ISO 21448 (SOTIF): the conditions a
function was designed and validated for, checked at run time, and the function said not to be
trusted outside them.

What is checked, per prediction window of an equipped vehicle:

* the type of the junction it is in or driving towards (the net file's ``<junction type=...>``);
* the vehicle class and the driver parameters of every vehicle within ``radius_m`` (the radar's
  reach) and of the vehicle itself: car following (``tau``, ``minGap``, ``accel``, ``decel``,
  ``sigma``, ``speedFactor``, ``speedDev``), size, the junction model's ``jm*`` and the lane-change
  model's ``lc*`` parameters, each as SUMO resolves it for the vehicle's type (defaults included).

The fit is the set of junction types and classes, and the range of each parameter, over the vehicles
that drove in the fitted nets (replayed in SUMO: :func:`risk_plugin.plugin.domain.fit_domain`; the served
check is :class:`risk_plugin.plugin.domain.DomainMonitor`). Which way is critical: **higher
is less familiar**. A window's score is the largest over those checks: an unseen junction type or
class scores :data:`UNSEEN`; a parameter scores its distance outside the fitted range in units of
``tolerance`` times the range's magnitude (``max(|lo|, |hi|, 0.1)``), so 1 is "a tenth outside".
It is a check of the scenario against the model's domain, with the simulator's ground truth: a car
on the road cannot read its neighbours' ``tau``. Here it tells a user which of *their* vehicles and
junctions the model was never shown.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from risk_plugin.errors import UserError

UNSEEN = 2.0  # the score of a junction type or vehicle class the fit never saw
DEFAULT_TOLERANCE = 0.1
DEFAULT_RADIUS_M = 60.0  # the radar's reach (sim/radar.py RadarConfig.range_m)
_FLOOR = 0.1  # a range's magnitude is at least this (a parameter fitted at 0 alone is not infinitely strict)

# (name, the vehicletype getter) of the car-following parameters SUMO resolves per type
TYPE_PARAMETERS = (("tau", "getTau"), ("minGap", "getMinGap"), ("accel", "getAccel"), ("decel", "getDecel"),
                   ("sigma", "getImperfection"), ("speedFactor", "getSpeedFactor"),
                   ("speedDev", "getSpeedDeviation"), ("length", "getLength"), ("width", "getWidth"))
# (vehicle.getParameter key, SUMO's default where the type leaves it unset: the getter answers "")
MODEL_PARAMETERS = (("junctionModel.jmIgnoreFoeProb", 0.0), ("junctionModel.jmIgnoreJunctionFoeProb", 0.0),
                    ("junctionModel.jmDriveAfterRedTime", -1.0), ("junctionModel.jmDriveAfterYellowTime", -1.0),
                    ("junctionModel.jmTimegapMinor", 1.0), ("laneChangeModel.lcStrategic", 1.0),
                    ("laneChangeModel.lcCooperative", 1.0), ("laneChangeModel.lcSpeedGain", 1.0),
                    ("laneChangeModel.lcKeepRight", 1.0), ("laneChangeModel.lcAssertive", 1.0))
PARAMETERS = tuple(n for n, _ in TYPE_PARAMETERS) + tuple(k.split(".", 1)[1] for k, _ in MODEL_PARAMETERS)


def check_scale(tolerance: float, radius_m: float) -> None:
    """A domain's tolerance (> 0) and radius (>= 0 m), finite; else one UserError."""
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise UserError(f"the driving domain's tolerance must be > 0, got {tolerance}")
    if not (radius_m >= 0 and math.isfinite(radius_m)):
        raise UserError(f"the driving domain's radius_m must be >= 0, got {radius_m}")


@dataclass(frozen=True)
class DrivingDomain:
    """The fitted domain (see the module doc); ``ranges``: {parameter: (lo, hi)}."""

    junction_types: tuple[str, ...]
    vclasses: tuple[str, ...]
    ranges: dict[str, tuple[float, float]]
    tolerance: float = DEFAULT_TOLERANCE
    radius_m: float = DEFAULT_RADIUS_M

    def __post_init__(self) -> None:
        check_scale(self.tolerance, self.radius_m)
        for name, (lo, hi) in self.ranges.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise UserError(f"the driving domain's range of {name} must be finite with lo <= hi, got {[lo, hi]}")

    def score_vehicle(self, vclass: str, params: dict[str, float]) -> float:
        """How far one vehicle's class and parameters lie outside the domain (0: inside)."""
        score = 0.0 if vclass in self.vclasses else UNSEEN
        for name, (lo, hi) in self.ranges.items():
            x = params.get(name, math.nan)
            if not math.isfinite(x):
                continue
            excess = max(lo - x, x - hi, 0.0)
            if excess > 0:
                score = max(score, excess / (self.tolerance * max(abs(lo), abs(hi), _FLOOR)))
        return score

    def score_junction(self, junction_type: str | None) -> float:
        return 0.0 if junction_type is None or junction_type in self.junction_types else UNSEEN

    def to_block(self) -> dict[str, Any]:
        return {"junction_types": list(self.junction_types), "vclasses": list(self.vclasses),
                "ranges": {k: [lo, hi] for k, (lo, hi) in self.ranges.items()}, "tolerance": self.tolerance,
                "radius_m": self.radius_m}

    @classmethod
    def from_block(cls, block: Any) -> DrivingDomain:
        """The model.json ``familiarity.domain`` block; a malformed one is one UserError."""
        def bad(what: str) -> UserError:
            return UserError(f"model.json: familiarity.domain.{what}")

        if not isinstance(block, dict):
            raise UserError(f"model.json: familiarity.domain must be an object, got {block!r}")
        unknown = sorted(set(block) - {"junction_types", "vclasses", "ranges", "tolerance", "radius_m"})
        if unknown:
            raise bad(f"{unknown[0]} is not a field")
        names = {}
        for key in ("junction_types", "vclasses"):
            v = block.get(key)
            if not isinstance(v, list) or not all(isinstance(s, str) and s for s in v):
                raise bad(f"{key} must be a list of names, got {v!r}")
            names[key] = tuple(v)
        ranges = block.get("ranges")
        if not isinstance(ranges, dict):
            raise bad(f"ranges must be an object, got {ranges!r}")
        parsed = {}
        for k, v in ranges.items():
            if k not in PARAMETERS:
                raise bad(f"ranges.{k} is not a parameter the domain reads ({', '.join(PARAMETERS)})")
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v)):
                raise bad(f"ranges.{k} must be [lo, hi], got {v!r}")
            parsed[k] = (float(v[0]), float(v[1]))
        for key in ("tolerance", "radius_m"):
            if not isinstance(block.get(key), int | float) or isinstance(block.get(key), bool):
                raise bad(f"{key} must be a number, got {block.get(key)!r}")
        return cls(names["junction_types"], names["vclasses"], parsed, float(block["tolerance"]),
                   float(block["radius_m"]))


def domain_of(types: Iterable[tuple[str, dict[str, float]]], junctions: Iterable[str], *,
              tolerance: float = DEFAULT_TOLERANCE, radius_m: float = DEFAULT_RADIUS_M) -> DrivingDomain:
    """The domain spanned by the vehicles' (class, parameters) and the junction types."""
    types = list(types)
    if not types:
        raise UserError("no vehicles to fit a driving domain on")
    ranges: dict[str, tuple[float, float]] = {}
    for name in PARAMETERS:
        vals = [p[name] for _, p in types if math.isfinite(p.get(name, math.nan))]
        if vals:
            ranges[name] = (float(min(vals)), float(max(vals)))
    return DrivingDomain(tuple(sorted(set(junctions))), tuple(sorted({c for c, _ in types})), ranges,
                         tolerance, radius_m)
