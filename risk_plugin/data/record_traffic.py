"""Labelled episodes from any SUMO scenario (a user's ``.sumocfg``): each equipped vehicle is one episode.

Which vehicles are equipped is decided per vehicle id from the run's seed (a hash, not a
stream of random draws), so the same seed equips the same vehicles whatever the insertion order:
``equip_ids`` and ``equip_vtype`` always equip, ``equip_probability`` equips the others.

Collisions in everyday SUMO traffic are rare, so ``careless_share`` makes that share of drivers
(again decided per vehicle id) ignore right of way: speed mode 55 (safe following, max accel /
decel and red lights kept; right-of-way bit 3 off, bit 5 "disregard right of way inside the
junction" on) plus the junction-model parameters ``jmIgnoreFoeProb = 1`` and
``jmIgnoreFoeSpeed`` large, which SUMO accepts per vehicle (``jmTimegapMinor`` it does not).
SUMO runs with ``--collision.action warn --collision.check-junctions true``.

An episode runs from the vehicle's departure until it leaves the network, collides (+ margin) or
reaches ``max_episode_s``.  It is labelled collided if SUMO reports a collision involving it or
its box overlaps any other vehicle's box (:mod:`risk_plugin.sim.geometry`, ego vs every vehicle);
``event_time_s`` is the first such step, else the time of closest approach.  Frames are kept from
the departure to the event plus ``margin_s``.  Episodes still running at ``end_s`` are dropped
(their outcome is unknown) and counted.

Frames come from the one frame loop (:class:`~risk_plugin.sim.frames.FrameLoop`), the same code
the plugin serves with: Kalman estimate, camera images and the action of an ordinary SUMO driver
(:func:`~risk_plugin.sim.frames.sumo_action`: desired speed and accelerator share). Frames are
20 Hz; how SUMO is stepped for that is :func:`risk_plugin.sim.sumocfg.step_plan`.
"""
from __future__ import annotations

import hashlib
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.data.episode_io import EpisodeRecord
from risk_plugin.errors import FieldError
from risk_plugin.sim.equip import EquipPolicy, sensor_seed, vehicle_unit
from risk_plugin.sim.frames import (
    ACTION_COLUMNS,
    FRAME_PERIOD_S,
    FrameLoop,
    RecordConfig,
    VehicleFrame,
    open_bridge,
    state_columns,
)
from risk_plugin.sim.sumocfg import cfg_value, read_sumocfg, step_plan

CARELESS_SPEED_MODE = 0b110111  # bits 0,1,2,4,5: right of way (bit 3) off, disregard in junction on
CARELESS_PARAMS: tuple[tuple[str, str], ...] = (
    ("junctionModel.jmIgnoreFoeProb", "1"),
    ("junctionModel.jmIgnoreFoeSpeed", "1000"),
)


@dataclass(frozen=True, kw_only=True)
class TrafficConfig:
    """What to record from a user's SUMO scenario; bounded by ``end_s`` and ``max_episodes`` per run."""

    sumocfg: str
    equip_probability: float = 0.0
    equip_ids: tuple[str, ...] = ()
    equip_vtype: str | None = None
    careless_share: float = 0.0
    end_s: float = 300.0
    max_episodes: int = 50  # per run
    runs: int = 1  # independent SUMO runs (seeds), one task each
    resample: bool = False
    margin_s: float = 1.0
    max_episode_s: float = 60.0

    def __post_init__(self) -> None:
        def bad(name: str, problem: str, also: tuple[str, ...] = ()) -> FieldError:
            return FieldError("TrafficConfig", name, problem, also)

        for name in ("equip_probability", "careless_share"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise bad(name, f"must be within [0, 1], got {v}")
        if self.equip_probability == 0 and not self.equip_ids and not self.equip_vtype:
            raise bad("equip_probability", "nothing is equipped: give {equip_probability} > 0, {equip_ids} or "
                      "{equip_vtype}", ("equip_ids", "equip_vtype"))
        if not (math.isfinite(self.end_s) and self.end_s > 0):
            raise bad("end_s", f"must be a positive number of seconds, got {self.end_s}")
        if self.max_episodes < 1:
            raise bad("max_episodes", f"must be >= 1, got {self.max_episodes}")
        if self.runs < 1:
            raise bad("runs", f"must be >= 1, got {self.runs}")
        if self.margin_s < 0:
            raise bad("margin_s", f"must be >= 0 s, got {self.margin_s}")
        if self.max_episode_s <= 0:
            raise bad("max_episode_s", f"must be > 0 s, got {self.max_episode_s}")


def is_equipped(vehicle_id: str, vtype: str, *, seed: int, config: TrafficConfig) -> bool:
    """Listed id or vType, else a draw fixed by (seed, id) — the same hash as the plugin's
    ``EquipPolicy``, so ``run`` and ``generate --sumocfg`` with one seed equip the same vehicles."""
    policy = EquipPolicy(ids=tuple(config.equip_ids), vtype=config.equip_vtype,
                         probability=config.equip_probability, seed=int(seed))
    return policy.equips(vehicle_id, vtype)


def is_careless(vehicle_id: str, *, seed: int, config: TrafficConfig) -> bool:
    return vehicle_unit(seed, vehicle_id, salt="careless") < config.careless_share


@dataclass(frozen=True)
class TrafficRunSpec:
    """One SUMO run of the sumocfg: a picklable task."""

    run: int
    seed: int
    id_prefix: str

    @property
    def task_id(self) -> str:
        return f"{self.id_prefix}-r{self.run:03d}"


def id_prefix(sumocfg: str | Path) -> str:
    stem = Path(sumocfg).name.removesuffix(".sumocfg")
    return re.sub(r"[^A-Za-z0-9._]+", "_", stem) or "sumocfg"


def plan_runs(config: TrafficConfig, *, seed: int) -> list[TrafficRunSpec]:
    prefix = id_prefix(config.sumocfg)
    out = []
    for r in range(config.runs):
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(r,)))
        out.append(TrafficRunSpec(run=r, seed=int(rng.integers(0, 2**31 - 1)), id_prefix=prefix))
    return out


@dataclass
class _Ego:
    """An equipped vehicle being recorded: who it is and its frames so far (ground truth is the loop's)."""

    vehicle_id: str
    index: int
    vtype: str
    careless: bool
    depart_s: float
    frames: list[VehicleFrame] = field(default_factory=list)


@dataclass
class TrafficRunStats:
    equipped: int = 0
    careless: int = 0
    vehicles: int = 0
    episodes: int = 0
    dropped_unfinished: int = 0
    sim_end_s: float = 0.0


class TrafficRun:
    """One SUMO run of a sumocfg; iterate it for the finished episodes, then read ``stats``."""

    def __init__(self, traffic: TrafficConfig, record: RecordConfig, spec: TrafficRunSpec, *,
                 bridge: Any = None) -> None:
        self.traffic = traffic
        self.record = record
        self.spec = spec
        self.cfg = read_sumocfg(traffic.sumocfg)
        self.plan = step_plan(self.cfg.step_length_s, resample=traffic.resample)
        self._bridge = bridge
        self.stats = TrafficRunStats()

    def __iter__(self) -> Iterator[EpisodeRecord]:
        from risk_plugin.sim.session import SessionConfig, SumoSession

        t_cfg, plan = self.traffic, self.plan
        session_cfg = SessionConfig(sumocfg=str(self.cfg.path), step_length_s=plan.session_step_s,
                                    seed=self.spec.seed, collision_action="warn", collision_check_junctions=True)
        own_bridge = self._bridge is None
        bridge = open_bridge(self.cfg.net_file, self.record) if own_bridge else self._bridge
        egos: dict[str, _Ego] = {}
        try:
            with SumoSession(session_cfg) as session:
                sim = session.sim
                loop = FrameLoop(sim, record=self.record, step_length_s=plan.session_step_s, bridge=bridge)
                while session.time_s < t_cfg.end_s - 1e-9 and sim.simulation.getMinExpectedNumber() > 0:
                    session.step()
                    t = session.time_s
                    for vid in sim.simulation.getDepartedIDList():
                        self._on_depart(sim, vid, t, loop, egos)
                    tick = loop.tick()
                    if tick is None:
                        continue
                    here = {s.vehicle_id for s in tick.states}
                    for vid in [v for v in egos if v not in here]:  # left the network
                        done = self._finish(egos.pop(vid), loop)
                        if done is not None:
                            yield done
                    for vid, frame in tick.vehicles.items():
                        egos[vid].frames.append(frame)
                    for vid in list(egos):
                        ego, hit = egos[vid], loop.contact(vid).hit_t
                        if (hit is not None and t >= hit + t_cfg.margin_s - 1e-9) or \
                                t - ego.depart_s >= t_cfg.max_episode_s - 1e-9:
                            done = self._finish(egos.pop(vid), loop)
                            if done is not None:
                                yield done
                self.stats.sim_end_s = session.time_s
                self.stats.dropped_unfinished = len(egos)
        finally:
            if own_bridge and bridge is not None:
                bridge.close()

    # -- internals ------------------------------------------------------------------------------
    def _on_depart(self, sim: Any, vid: str, t: float, loop: FrameLoop, egos: dict[str, _Ego]) -> None:
        cfg, seed = self.traffic, self.spec.seed
        self.stats.vehicles += 1
        careless = is_careless(vid, seed=seed, config=cfg)
        if careless:
            self.stats.careless += 1
            sim.vehicle.setSpeedMode(vid, CARELESS_SPEED_MODE)
            for key, value in CARELESS_PARAMS:
                try:
                    sim.vehicle.setParameter(vid, key, value)
                except Exception:  # an older SUMO without this junction-model parameter
                    pass
        if self.stats.equipped >= cfg.max_episodes:
            return
        vtype = str(sim.vehicle.getTypeID(vid))
        if not is_equipped(vid, vtype, seed=seed, config=cfg):
            return
        egos[vid] = _Ego(vehicle_id=vid, index=self.stats.equipped, vtype=vtype, careless=careless, depart_s=t)
        # The plugin's sensor seed for this vehicle: recorded and served vehicles are measured alike.
        loop.spawn(vid, sensor_seed=sensor_seed(seed, vid))
        self.stats.equipped += 1

    def _finish(self, ego: _Ego, loop: FrameLoop) -> EpisodeRecord | None:
        contact = loop.remove(ego.vehicle_id)
        assert contact is not None
        frames = ego.frames
        if not frames:
            return None
        collided = contact.hit_t is not None
        event = contact.hit_t if collided else (contact.closest_t if contact.closest_t is not None
                                                else frames[0].time_s)
        times = np.asarray([f.time_s for f in frames], dtype=np.float64)
        n = max(int((times <= event + self.traffic.margin_s + 1e-9).sum()), 1)
        frames = frames[:n]
        mounts = np.stack([f.mounts for f in frames])
        cols = state_columns(self.record.cameras)
        self.stats.episodes += 1
        params = {
            "sumocfg": self.cfg.path.name, "run": self.spec.run, "sumo_seed": self.spec.seed,
            "vehicle_id": ego.vehicle_id, "vtype": ego.vtype, "careless": ego.careless,
            "depart_s": round(ego.depart_s, 6), "collided_with": contact.hit_with if collided else None,
            "closest_vehicle": contact.closest_with, "sumo_collision_time_s": contact.sumo_hit_t,
            "geometric_collision_time_s": contact.overlap_t, "step_mode": self.plan.mode,
            "sumo_step_length_s": self.plan.session_step_s,
        }
        return EpisodeRecord(
            episode_id=f"{self.spec.task_id}-{ego.index:05d}", collided=collided, event_time_s=float(event),
            step_length_s=FRAME_PERIOD_S, time_s=times[:n],
            images={c: np.stack([f.images[c] for f in frames]) for c in self.record.cameras},
            state=np.concatenate([np.stack([f.estimate for f in frames]), mounts], axis=1).astype(np.float32),
            state_columns=cols,
            state_true=np.concatenate([np.stack([f.truth for f in frames]), mounts], axis=1).astype(np.float32),
            state_true_columns=cols,
            action=np.asarray([f.action for f in frames], dtype=np.float32), action_columns=ACTION_COLUMNS,
            time_to_event_s=(event - times[:n]).astype(np.float32),
            # seed: the SUMO run's; the sensor noise is sim.equip.sensor_seed(seed, vehicle_id)
            meta={"source": "sumocfg", "scenario": self.spec.id_prefix, "seed": self.spec.seed, "parameters": params,
                  "min_distance_m": contact.closest_m, "sumo_collision_time_s": contact.sumo_hit_t},
        )


def describe(config: TrafficConfig) -> dict[str, Any]:
    """What dataset.json records about the traffic source besides the config (checked on resume)."""
    info = read_sumocfg(config.sumocfg)
    plan = step_plan(info.step_length_s, resample=config.resample)
    root = ET.parse(info.path).getroot()
    inputs = [info.path, info.net_file]
    for option in ("route-files", "additional-files"):
        for name in (cfg_value(root, option) or "").split(","):
            if name.strip() and (info.path.parent / name.strip()).is_file():
                inputs.append((info.path.parent / name.strip()).resolve())
    h = hashlib.sha256()
    for p in inputs:  # the sumocfg and the files it names: a changed route file changes the data
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return {"sumocfg": str(info.path), "sumocfg_sha256": h.hexdigest(), "inputs": [str(p) for p in inputs],
            "net_file": str(info.net_file), "step": asdict(plan) | {"frame_step_s": FRAME_PERIOD_S}}
