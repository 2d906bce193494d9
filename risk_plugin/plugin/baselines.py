"""The baselines the DPM is judged against: criticality measures SUMO can give on the same vehicles.

One interface for all (:class:`Baseline`): a measure read for a vehicle at a prediction, which way
is critical, the warning threshold it is served with, and a risk score in [0, 1] that grows as
the measure becomes more critical (the log's ``p_mean`` for that method; the raw measure is its
``measure`` column, from which any other threshold can be drawn later: :mod:`risk_plugin.judge.decision`).

* ``ttc`` — SUMO's SSM device, ``device.ssm.minTTC``: time to collision of the encounters SUMO's
  own models know (leader/follower, crossing and merging at the lanes' conflict points). Critical
  when small. Hayward (1972); SUMO's SSM device documentation. Warns at ``ttc_threshold_s`` (1.5 s).
* ``drac`` — SUMO's SSM device, ``device.ssm.maxDRAC``: the deceleration needed to avoid the
  crash, m/s². Critical when large. Cooper and Ferguson (1976). Warns at 3 m/s² (SUMO's default).
* ``pet`` — SUMO's SSM device, ``device.ssm.minPET``: post-encroachment time, the time between the
  first vehicle leaving a conflict area and the second entering it. Critical when small. Allen et
  al. (1978). Known only once the second vehicle enters, so as a warning it comes late by design.
  Warns at 2 s (SUMO's default).
* ``ttc2d`` — :mod:`risk_plugin.sim.ttc2d`: the first meeting of the oriented footprints if both
  keep their velocity, from SUMO's states (no lanes: it sees what SUMO's encounter types miss).
  Critical when small. Warns at ``ttc_threshold_s``.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from render.poses import VehicleState

DRAC_THRESHOLD_MPS2 = 3.0  # SUMO's DEFAULT_THRESHOLD_DRAC
PET_THRESHOLD_S = 2.0  # SUMO's DEFAULT_THRESHOLD_PET


@dataclass(frozen=True)
class Baseline:
    name: str
    unit: str
    critical: str  # "low" (a time) or "high" (a deceleration)
    read: Callable[[Any, str, VehicleState, Sequence[VehicleState]], float]  # nan or inf: no encounter

    def risk_score(self, value: float, threshold: float) -> float:
        """A score in [0, 1], monotone in criticality, 0.5 at ``threshold`` (0 with no encounter)."""
        if not math.isfinite(value):
            return 0.0
        if self.critical == "low":
            return threshold / (threshold + max(value, 0.0))
        return max(value, 0.0) / (threshold + max(value, 0.0))

    def warns(self, value: float, threshold: float) -> bool:
        if not math.isfinite(value):
            return False
        return value <= threshold if self.critical == "low" else value >= threshold

    def critical_score(self, value: Any) -> Any:
        """The measure turned so that larger is more critical (for threshold sweeps): ``-value`` for a
        time, ``value`` for a deceleration; no encounter (nan, inf) is ``-inf``."""
        import numpy as np

        v = np.asarray(value, dtype=np.float64)
        score = -v if self.critical == "low" else v
        return np.where(np.isfinite(score), score, -np.inf)


def _ssm(key: str) -> Callable[[Any, str, VehicleState, Sequence[VehicleState]], float]:
    def read(sim: Any, vid: str, state: VehicleState, states: Sequence[VehicleState]) -> float:
        raw = sim.vehicle.getParameter(vid, f"device.ssm.{key}")
        try:
            return float(raw) if raw not in ("", None) else math.nan
        except ValueError:
            return math.nan
    return read


def _ttc2d(sim: Any, vid: str, state: VehicleState, states: Sequence[VehicleState]) -> float:
    from risk_plugin.sim.ttc2d import ttc_2d

    return ttc_2d(state, states)[0]


BASELINES: dict[str, Baseline] = {
    "ttc": Baseline("ttc", "s", "low", _ssm("minTTC")),
    "drac": Baseline("drac", "m/s^2", "high", _ssm("maxDRAC")),
    "pet": Baseline("pet", "s", "low", _ssm("minPET")),
    "ttc2d": Baseline("ttc2d", "s", "low", _ttc2d),
}
DEFAULT_BASELINES = tuple(BASELINES)


def baseline_threshold(name: str, *, ttc_threshold_s: float) -> float:
    """The threshold each baseline warns at as served."""
    return {"drac": DRAC_THRESHOLD_MPS2, "pet": PET_THRESHOLD_S}.get(name, ttc_threshold_s)
