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
from dataclasses import asdict, dataclass, field, replace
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
    record_state_columns,
)
from risk_plugin.sim.sumocfg import cfg_value, read_sumocfg, step_plan

SELECT_MODES = ("all", "events")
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
    # "all": every equipped vehicle from its departure; "events": a SUMO-only pre-pass finds every
    # collision and near miss, and only those vehicles' last ``before_s`` seconds (plus a sample of
    # calm driving) are rendered and kept — a balanced corpus without hours of calm frames
    select: str = "all"
    near_miss_m: float = 1.0  # closest approach under this (no contact): a near miss
    before_s: float = 8.0  # events: seconds kept before the collision / closest approach
    calm_probability: float = 0.1  # events: share of the other vehicles recorded as a calm segment
    # which contacts label an episode collided (sim/contacts.py TRUTHS): "rule" the truth rule's
    # collisions (no walking-pace touches, no cyclists merging), "sumo" SUMO's list, "any" every
    # contact by either account (the labels of corpora recorded before the rule)
    label_truth: str = "rule"

    def __post_init__(self) -> None:
        def bad(name: str, problem: str, also: tuple[str, ...] = ()) -> FieldError:
            return FieldError("TrafficConfig", name, problem, also)

        for name in ("equip_probability", "careless_share"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise bad(name, f"must be within [0, 1], got {v}")
        from risk_plugin.sim.contacts import TRUTHS

        if self.label_truth not in TRUTHS:
            raise bad("label_truth", f"must be one of {', '.join(TRUTHS)}, got {self.label_truth!r}")
        if self.select not in SELECT_MODES:
            raise bad("select", f"must be one of {', '.join(SELECT_MODES)}, got {self.select!r}")
        if not (isinstance(self.calm_probability, int | float) and 0.0 <= self.calm_probability <= 1.0):
            raise bad("calm_probability", f"must be within [0, 1], got {self.calm_probability}")
        for name in ("near_miss_m", "before_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise bad(name, f"must be a finite number > 0, got {v}")
        if self.select == "all" and self.equip_probability == 0 and not self.equip_ids and not self.equip_vtype:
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
    sumocfg: str | None = None  # the file this run records (a factory net's); None: the config's

    @property
    def task_id(self) -> str:
        return f"{self.id_prefix}-r{self.run:03d}"


def id_prefix(sumocfg: str | Path) -> str:
    stem = Path(sumocfg).name.removesuffix(".sumocfg")
    return re.sub(r"[^A-Za-z0-9._]+", "_", stem) or "sumocfg"


def plan_runs(config: TrafficConfig, *, seed: int, sumocfg: str | None = None, prefix: str | None = None,
              key: tuple[int, ...] = ()) -> list[TrafficRunSpec]:
    """``config.runs`` runs of ``sumocfg`` (default: the config's), SUMO seeds from ``(seed, *key, run)``."""
    prefix = prefix or id_prefix(sumocfg or config.sumocfg)
    out = []
    for r in range(config.runs):
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(*key, r)))
        out.append(TrafficRunSpec(run=r, seed=int(rng.integers(0, 2**31 - 1)), id_prefix=prefix, sumocfg=sumocfg))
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
    window: tuple[float, float] | None = None  # events: the seconds rendered and kept
    kind: str | None = None  # events: collision / near_miss / calm


@dataclass(frozen=True)
class Fate:
    """What the SUMO-only pre-pass saw of one vehicle: its lifetime and its closest call."""

    depart_s: float
    leave_s: float
    hit_t: float | None
    closest_m: float
    closest_t: float | None


@dataclass
class TrafficRunStats:
    equipped: int = 0
    careless: int = 0
    vehicles: int = 0
    episodes: int = 0
    dropped_unfinished: int = 0
    sim_end_s: float = 0.0
    collisions: int = 0  # events: vehicles in a collision in the pre-pass
    near_misses: int = 0
    calm: int = 0


class TrafficRun:
    """One SUMO run of a sumocfg; iterate it for the finished episodes, then read ``stats``."""

    def __init__(self, traffic: TrafficConfig, record: RecordConfig, spec: TrafficRunSpec, *,
                 bridge: Any = None) -> None:
        if spec.sumocfg is not None:
            traffic = replace(traffic, sumocfg=spec.sumocfg)
        self.traffic = traffic
        self.record = record
        self.spec = spec
        self.cfg = read_sumocfg(traffic.sumocfg)
        self.plan = step_plan(self.cfg.step_length_s, resample=traffic.resample)
        self._bridge = bridge
        self.stats = TrafficRunStats()
        self._selected: dict[str, tuple[str, tuple[float, float]]] = {}
        self.calm_weight = 1.0

    def _session_config(self) -> Any:
        from risk_plugin.sim.session import SessionConfig

        return SessionConfig(sumocfg=str(self.cfg.path), step_length_s=self.plan.session_step_s,
                             seed=self.spec.seed, collision_action="warn", collision_check_junctions=True)

    def __iter__(self) -> Iterator[EpisodeRecord]:
        from risk_plugin.sim.session import SumoSession

        t_cfg, plan = self.traffic, self.plan
        if t_cfg.select == "events":
            self._selected = self.select(self.prepass())
        own_bridge = self._bridge is None
        bridge = open_bridge(self.cfg.net_file, self.record) if own_bridge else self._bridge
        egos: dict[str, _Ego] = {}
        try:
            with SumoSession(self._session_config()) as session:
                sim = session.sim
                loop = FrameLoop(sim, record=self.record, step_length_s=plan.session_step_s, bridge=bridge)
                while session.time_s < t_cfg.end_s - 1e-9 and sim.simulation.getMinExpectedNumber() > 0:
                    session.step()
                    t = session.time_s
                    for vid in sim.simulation.getDepartedIDList():
                        self._on_depart(sim, vid, t, loop, egos)
                    observe: bool | list[str] = True
                    if t_cfg.select == "events":  # render only inside each vehicle's kept window
                        observe = [v for v, e in egos.items() if e.window and e.window[0] - 1e-9 <= t <= e.window[1] + 1e-9]
                    tick = loop.tick(observe=observe)
                    if tick is None:
                        continue
                    here = {s.vehicle_id for s in tick.states}
                    for vid in [v for v in egos if v not in here]:  # left the network
                        done = self._finish(egos.pop(vid), loop)
                        if done is not None:
                            yield done
                    for vid, frame in tick.vehicles.items():
                        if observe is True or frame.action is not None:
                            egos[vid].frames.append(frame)
                    for vid in list(egos):
                        ego, hit = egos[vid], loop.contact(vid).hit_t
                        over = ego.window is not None and t >= ego.window[1] - 1e-9
                        too_long = ego.window is None and t - ego.depart_s >= t_cfg.max_episode_s - 1e-9
                        if over or too_long or (hit is not None and t >= hit + t_cfg.margin_s - 1e-9):
                            done = self._finish(egos.pop(vid), loop)
                            if done is not None:
                                yield done
                self.stats.sim_end_s = session.time_s
                self.stats.dropped_unfinished = len(egos)
        finally:
            if own_bridge and bridge is not None:
                bridge.close()

    # -- the events pre-pass ------------------------------------------------------------------------
    def prepass(self) -> dict[str, Fate]:
        """The same SUMO run (same seed, same careless drivers) without sensors or rendering: every
        vehicle's lifetime, first collision (SUMO's or a box overlap, as :class:`FrameLoop` counts
        it) and closest approach when under ``near_miss_m``. SUMO is deterministic for a seed and
        reading it changes nothing, so the recording run replays exactly this traffic (and its own
        frame loop labels the episodes)."""
        from risk_plugin.sim.geometry import NearestSearch
        from risk_plugin.sim.session import SumoSession, snapshot

        t_cfg = self.traffic
        depart: dict[str, float] = {}
        leave: dict[str, float] = {}
        hit: dict[str, float] = {}
        closest: dict[str, tuple[float, float]] = {}
        with SumoSession(self._session_config()) as session:
            sim = session.sim
            while session.time_s < t_cfg.end_s - 1e-9 and sim.simulation.getMinExpectedNumber() > 0:
                session.step()
                t = session.time_s
                for vid in sim.simulation.getDepartedIDList():
                    self._make_careless(sim, vid, count=False)
                    depart[vid] = t
                for vid in sim.simulation.getArrivedIDList():
                    leave.setdefault(vid, t)
                for c in sim.simulation.getCollisions():
                    for vid in (c.collider, c.victim):
                        hit.setdefault(vid, t)
                states = snapshot(sim)
                for a, b, d in NearestSearch(states).pairs_within(t_cfg.near_miss_m):
                    for vid in (a, b):
                        if d == 0.0:
                            hit.setdefault(vid, t)
                        if d < closest.get(vid, (math.inf, 0.0))[0]:
                            closest[vid] = (d, t)
            end = session.time_s
        # still driving at the end: their fate past end_s is unknown, recorded as seen so far
        return {vid: Fate(depart_s=t0, leave_s=leave.get(vid, end), hit_t=hit.get(vid),
                          closest_m=closest.get(vid, (math.inf, None))[0], closest_t=closest.get(vid, (math.inf, None))[1])
                for vid, t0 in depart.items()}

    def select(self, fates: dict[str, Fate]) -> dict[str, tuple[str, tuple[float, float]]]:
        """Which vehicles to record and which seconds: every collision and near miss (the last
        ``before_s`` before it, to ``margin_s`` after), then a ``calm_probability`` sample of the
        others (a ``before_s`` segment at a seeded place in their drive); at most ``max_episodes``."""
        c, seed = self.traffic, self.spec.seed
        events, calm = [], []
        for vid, f in fates.items():
            if f.hit_t is not None:
                events.append((f.hit_t, vid, "collision"))
            elif f.closest_m < c.near_miss_m and f.closest_t is not None:
                events.append((f.closest_t, vid, "near_miss"))
            elif f.leave_s - f.depart_s >= c.before_s + c.margin_s and \
                    vehicle_unit(seed, vid, salt="calm") < c.calm_probability:
                room = f.leave_s - f.depart_s - c.before_s - c.margin_s
                start = f.depart_s + room * vehicle_unit(seed, vid, salt="calm-start")
                calm.append((start + c.before_s, vid, "calm"))
        chosen: dict[str, tuple[str, tuple[float, float]]] = {}
        for t_event, vid, kind in sorted(events) + sorted(calm):
            if len(chosen) >= c.max_episodes:
                break
            f = fates[vid]
            # the run stops at end_s: a window reaching past it ends there (kept, not dropped unfinished)
            chosen[vid] = (kind, (max(f.depart_s, t_event - c.before_s), min(t_event + c.margin_s, c.end_s)))
        # Calm segments stand for all the driving that was not kept: each is weighted by that share, so
        # a model trained with these weights sees traffic's true odds of a collision (the weight is
        # recorded per episode as ``sample_weight``; events and scenario episodes weigh 1)
        driven = sum(f.leave_s - f.depart_s for f in fates.values())
        kept_events = sum(w[1] - w[0] for k, w in chosen.values() if k != "calm")
        kept_calm = sum(w[1] - w[0] for k, w in chosen.values() if k == "calm")
        self.calm_weight = max(1.0, (driven - kept_events) / kept_calm) if kept_calm > 0 else 1.0
        kinds = [k for k, _ in chosen.values()]
        self.stats.collisions, self.stats.near_misses, self.stats.calm = (
            kinds.count("collision"), kinds.count("near_miss"), kinds.count("calm"))
        return chosen

    # -- internals ------------------------------------------------------------------------------
    def _make_careless(self, sim: Any, vid: str, *, count: bool = True) -> bool:
        careless = is_careless(vid, seed=self.spec.seed, config=self.traffic)
        if careless:
            self.stats.careless += int(count)
            sim.vehicle.setSpeedMode(vid, CARELESS_SPEED_MODE)
            for key, value in CARELESS_PARAMS:
                try:
                    sim.vehicle.setParameter(vid, key, value)
                except Exception:  # an older SUMO without this junction-model parameter
                    pass
        return careless

    def _on_depart(self, sim: Any, vid: str, t: float, loop: FrameLoop, egos: dict[str, _Ego]) -> None:
        cfg, seed = self.traffic, self.spec.seed
        self.stats.vehicles += 1
        careless = self._make_careless(sim, vid)
        if self.stats.equipped >= cfg.max_episodes:
            return
        vtype = str(sim.vehicle.getTypeID(vid))
        if cfg.select == "events":
            if vid not in self._selected:
                return
            kind, window = self._selected[vid]
        else:
            if not is_equipped(vid, vtype, seed=seed, config=cfg):
                return
            kind, window = None, None
        egos[vid] = _Ego(vehicle_id=vid, index=self.stats.equipped, vtype=vtype, careless=careless, depart_s=t,
                         window=window, kind=kind)
        # The plugin's sensor seed for this vehicle: recorded and served vehicles are measured alike.
        loop.spawn(vid, sensor_seed=sensor_seed(seed, vid))
        self.stats.equipped += 1

    def _finish(self, ego: _Ego, loop: FrameLoop) -> EpisodeRecord | None:
        contact = loop.remove(ego.vehicle_id)
        assert contact is not None
        frames = ego.frames
        if not frames:
            return None
        labelled_at, first = label_time(contact, self.traffic.label_truth)
        collided = labelled_at is not None
        if collided:
            event = labelled_at
        elif ego.kind == "calm":  # a segment of ordinary driving: its end is its "event" (nothing happens)
            assert ego.window is not None
            event = ego.window[1] - self.traffic.margin_s
        else:
            event = contact.closest_t if contact.closest_t is not None else frames[0].time_s
        times = np.asarray([f.time_s for f in frames], dtype=np.float64)
        n = max(int((times <= event + self.traffic.margin_s + 1e-9).sum()), 1)
        frames = frames[:n]
        cols = record_state_columns(self.record)
        self.stats.episodes += 1
        params = {
            "sumocfg": self.cfg.path.name, "run": self.spec.run, "sumo_seed": self.spec.seed,
            "vehicle_id": ego.vehicle_id, "vtype": ego.vtype, "careless": ego.careless,
            "depart_s": round(ego.depart_s, 6), "collided_with": contact.hit_with if collided else None,
            "closest_vehicle": contact.closest_with, "sumo_collision_time_s": contact.sumo_hit_t,
            "geometric_collision_time_s": contact.overlap_t, "step_mode": self.plan.mode,
            "label_truth": self.traffic.label_truth,
            # the first contact by either account, whether or not the label truth counts it
            "contact_kind": first["kind"] if first else None, "contact_counts": first["counts"] if first else None,
            "sumo_step_length_s": self.plan.session_step_s,
        }
        if ego.kind is not None:
            params["kind"] = ego.kind
            params["sample_weight"] = round(self.calm_weight, 4) if ego.kind == "calm" else 1.0
        return EpisodeRecord(
            episode_id=f"{self.spec.task_id}-{ego.index:05d}", collided=collided, event_time_s=float(event),
            step_length_s=FRAME_PERIOD_S, time_s=times[:n],
            images={c: np.stack([f.images[c] for f in frames]) for c in self.record.cameras},
            state=np.stack([f.state_row for f in frames]),
            state_columns=cols,
            state_true=np.stack([f.true_row for f in frames]),
            state_true_columns=cols,
            action=np.asarray([f.action for f in frames], dtype=np.float32), action_columns=ACTION_COLUMNS,
            time_to_event_s=(event - times[:n]).astype(np.float32),
            # seed: the SUMO run's; the sensor noise is sim.equip.sensor_seed(seed, vehicle_id)
            meta={"source": "sumocfg", "scenario": self.spec.id_prefix, "seed": self.spec.seed, "parameters": params,
                  "min_distance_m": contact.closest_m, "sumo_collision_time_s": contact.sumo_hit_t},
        )


def label_time(contact: Any, truth: str) -> tuple[float | None, dict[str, Any] | None]:
    """When ``truth`` says the tracked vehicle of ``contact`` (a frame loop's
    :class:`~risk_plugin.sim.frames.Contact`) collided, None when it did not; and its first contact
    (:func:`~risk_plugin.sim.contacts.first_contacts`), None when it touched nobody. A collision
    SUMO reported with a vehicle already gone (no description) counts for every truth."""
    from risk_plugin.sim.contacts import collision_times, first_contacts

    firsts = first_contacts(contact.events)
    first = firsts[0] if firsts else None
    if truth == "any":
        return contact.hit_t, first
    if truth == "sumo":
        return contact.sumo_hit_t, first
    times = [t for t in collision_times(contact.events)["rule"].values()]
    if contact.sumo_hit_t is not None and not any(e.source == "sumo" for e in contact.events):
        times.append(contact.sumo_hit_t)
    return (min(times) if times else None), first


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
