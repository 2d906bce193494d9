"""The driving domain read from SUMO (:mod:`risk_plugin.model.domain` says what it is): each vehicle
type's class and parameters as SUMO resolves them, the replay of a fitted net, and the served check
around each equipped vehicle."""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.model.domain import (
    DEFAULT_RADIUS_M,
    DEFAULT_TOLERANCE,
    MODEL_PARAMETERS,
    TYPE_PARAMETERS,
    DrivingDomain,
    domain_of,
)


def read_vehicle_type(sim: Any, vehicle_id: str, type_id: str) -> tuple[str, dict[str, float]]:
    """(vehicle class, {parameter: value}) of a vehicle (or a person) of type ``type_id`` as SUMO resolves
    it. A parameter its models do not have (another lane-change model's, a person's) is NaN: not compared."""
    vt = sim.vehicletype
    params = {name: float(getattr(vt, getter)(type_id)) for name, getter in TYPE_PARAMETERS}
    for key, default in MODEL_PARAMETERS:
        try:  # the junction model's are the type's; the lane-change model's are asked of the vehicle
            raw = vt.getParameter(type_id, key) if key.startswith("junctionModel.") \
                else sim.vehicle.getParameter(vehicle_id, key)
        except Exception:  # noqa: BLE001 - traci's and libsumo's TraCIException differ; unsupported by its model
            params[key.split(".", 1)[1]] = math.nan
            continue
        try:
            params[key.split(".", 1)[1]] = float(raw) if raw != "" else default
        except ValueError:
            params[key.split(".", 1)[1]] = math.nan
    return str(vt.getVehicleClass(type_id)), params


def replay_types(sumocfg: str | Path, *, end_s: float, seed: int = 0) -> tuple[list[tuple[str, dict[str, float]]],
                                                                              list[str]]:
    """Run a scenario in SUMO alone (no plugin, no pictures; SUMO's ``seed``, as the run had) to ``end_s``:
    the (class, parameters) of each vehicle type that drove, and the net's junction types."""
    from risk_plugin.sim.net import junction_types
    from risk_plugin.sim.session import SessionConfig, SumoSession
    from risk_plugin.sim.sumocfg import read_sumocfg

    net = read_sumocfg(sumocfg).net_file
    seen: dict[str, tuple[str, dict[str, float]]] = {}
    with SumoSession(SessionConfig(sumocfg=str(sumocfg), seed=seed)) as session:
        sim = session.sim
        while sim.simulation.getTime() < end_s - 1e-9:
            sim.simulationStep()
            for vid in sim.simulation.getDepartedIDList():
                type_id = sim.vehicle.getTypeID(vid)
                if type_id not in seen:
                    seen[type_id] = read_vehicle_type(sim, vid, type_id)
            if sim.simulation.getMinExpectedNumber() <= 0:
                break
    return list(seen.values()), sorted(set(junction_types(net).values()))


def fit_domain(scenarios: Iterable[tuple[str | Path, float, int]], *, tolerance: float = DEFAULT_TOLERANCE,
               radius_m: float = DEFAULT_RADIUS_M) -> DrivingDomain:
    """The domain of ``scenarios`` ((sumocfg, end_s, SUMO seed) each), replayed (:func:`replay_types`)."""
    types: list[tuple[str, dict[str, float]]] = []
    junctions: list[str] = []
    for cfg, end_s, seed in scenarios:
        t, j = replay_types(cfg, end_s=end_s, seed=seed)
        types += t
        junctions += j
    return domain_of(types, junctions, tolerance=tolerance, radius_m=radius_m)


@dataclass
class DomainMonitor:
    """The served check (see the module doc): each vehicle type read once, each edge's junction once."""

    domain: DrivingDomain
    sim: Any
    junction_type_of: dict[str, str] = field(default_factory=dict)  # {junction id: type}; empty: not checked
    _type_score: dict[str, float] = field(default_factory=dict)
    _edge_junction: dict[str, str | None] = field(default_factory=dict)

    def vehicle_score(self, vehicle_id: str, type_id: str) -> float:
        score = self._type_score.get(type_id)
        if score is None:
            vclass, params = read_vehicle_type(self.sim, vehicle_id, type_id)
            score = self._type_score[type_id] = self.domain.score_vehicle(vclass, params)
        return score

    def junction_ahead(self, vehicle_id: str) -> str | None:
        """The junction a vehicle is in (an internal edge ``:J_i``) or drives towards (its edge's end)."""
        road = self.sim.vehicle.getRoadID(vehicle_id)
        if road.startswith(":"):
            return road[1:].rsplit("_", 1)[0]
        if road not in self._edge_junction:
            try:
                self._edge_junction[road] = self.sim.edge.getToJunction(road) if road else None
            except Exception:  # noqa: BLE001 - an edge TraCI cannot place (traci's and libsumo's errors differ)
                self._edge_junction[road] = None
        return self._edge_junction[road]

    def scores(self, vehicle_ids: list[str], states: list[Any]) -> np.ndarray:
        """[B] float64: each vehicle's window score, from the vehicle states of the prediction frame."""
        if not states:
            return np.zeros(len(vehicle_ids))
        xy = np.asarray([s.centre_xy for s in states], dtype=np.float64)
        type_scores = np.asarray([self.vehicle_score(s.vehicle_id, s.type_id) for s in states])
        where = {s.vehicle_id: i for i, s in enumerate(states)}
        out = np.zeros(len(vehicle_ids))
        r2 = self.domain.radius_m ** 2
        for b, vid in enumerate(vehicle_ids):
            i = where.get(vid)
            score = 0.0
            if i is not None:
                near = ((xy - xy[i]) ** 2).sum(axis=1) <= r2  # itself included
                score = float(type_scores[near].max())
            if self.junction_type_of:
                score = max(score, self.domain.score_junction(self.junction_type_of.get(self.junction_ahead(vid) or "")))
            out[b] = score
        return out
