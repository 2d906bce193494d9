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

Frames are recorded at 20 Hz.  A sumocfg with another step length is run at 0.05 s (override,
the default), or with ``resample=True`` kept at its own step when that divides 0.05 s exactly,
recording every k-th step (labels use every step).  Anything else is refused: frames are never
recorded at the wrong rate silently.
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

from render.camera import mount_vector
from render.poses import VehicleState
from risk_plugin.data.episode_io import EpisodeRecord
from risk_plugin.data.record_scenario import RecordConfig, open_bridge, state_columns
from risk_plugin.errors import UserError
from risk_plugin.sim.episode import state_box
from risk_plugin.sim.geometry import box_distance
from risk_plugin.sim.sensors import Sensors

TARGET_STEP_S = 0.05
SUMO_DEFAULT_STEP_S = 1.0
CARELESS_SPEED_MODE = 0b110111  # bits 0,1,2,4,5: right of way (bit 3) off, disregard in junction on
CARELESS_PARAMS: tuple[tuple[str, str], ...] = (
    ("junctionModel.jmIgnoreFoeProb", "1"),
    ("junctionModel.jmIgnoreFoeSpeed", "1000"),
)
TRAFFIC_ACTION_COLUMNS = ("commanded_speed_mps", "accelerator")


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
        for name in ("equip_probability", "careless_share"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise UserError(f"{name.replace('_', '-')} must be within [0, 1], got {v}")
        if self.equip_probability == 0 and not self.equip_ids and not self.equip_vtype:
            raise UserError("nothing is equipped: give --equip-probability > 0, --equip-ids or --equip-vtype")
        if not (math.isfinite(self.end_s) and self.end_s > 0):
            raise UserError(f"--end must be a positive number of seconds, got {self.end_s}")
        if self.max_episodes < 1 or self.runs < 1:
            raise UserError("--episodes and --runs must be >= 1")
        if self.margin_s < 0 or self.max_episode_s <= 0:
            raise UserError("margin_s must be >= 0 and max_episode_s > 0")


@dataclass(frozen=True)
class SumocfgInfo:
    """The parts of a sumocfg that decide how we run it."""

    path: Path
    net_file: Path
    step_length_s: float
    begin_s: float


def _cfg_value(root: ET.Element, option: str) -> str | None:
    for el in root.iter(option):  # SUMO ignores the section an option sits in
        if el.get("value") is not None:
            return el.get("value")
    return None


def read_sumocfg(path: str | Path) -> SumocfgInfo:
    """Parse ``path`` for its net file, step length (SUMO's default 1 s) and begin time."""
    from risk_plugin.sim.session import check_xml_file

    p = check_xml_file(path, kind="sumocfg", root_tag="configuration").resolve()
    root = ET.parse(p).getroot()
    net = _cfg_value(root, "net-file")
    if not net:
        raise UserError(f"sumocfg {path} names no net-file")
    net_path = (p.parent / net.split(",")[0].strip()).resolve()
    if not net_path.is_file():
        raise UserError(f"sumocfg {path}: net file {net_path} not found")
    try:
        step = float(_cfg_value(root, "step-length") or SUMO_DEFAULT_STEP_S)
        begin = float(_cfg_value(root, "begin") or 0.0)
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
    if math.isclose(cfg_step_s, TARGET_STEP_S, rel_tol=0, abs_tol=1e-12):
        return StepPlan(TARGET_STEP_S, 1, "native", cfg_step_s)
    if not resample:
        return StepPlan(TARGET_STEP_S, 1, "override", cfg_step_s)
    ratio = TARGET_STEP_S / cfg_step_s
    k = round(ratio)
    if k < 2 or abs(ratio - k) > 1e-9 * k:
        raise UserError(f"cannot resample a {cfg_step_s:g} s step to 20 Hz frames: it must divide 0.05 s "
                        f"exactly (e.g. 0.01, 0.025); drop --resample to run it at 0.05 s instead")
    return StepPlan(cfg_step_s, k, "resample", cfg_step_s)


def _unit(seed: int, salt: str, vehicle_id: str) -> float:
    """A uniform [0, 1) number fixed by (seed, salt, vehicle id): order-independent decisions."""
    h = hashlib.sha256(f"{int(seed)}\x00{salt}\x00{vehicle_id}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64


def is_equipped(vehicle_id: str, vtype: str, *, seed: int, config: TrafficConfig) -> bool:
    """Listed id or vType, else a draw fixed by (seed, id) — the same hash as the plugin's
    ``EquipPolicy``, so ``run`` and ``generate --sumocfg`` with one seed equip the same vehicles."""
    from risk_plugin.plugin.listener import EquipPolicy

    policy = EquipPolicy(ids=tuple(config.equip_ids), vtype=config.equip_vtype,
                         probability=config.equip_probability, seed=int(seed))
    return policy.equips(vehicle_id, vtype)


def is_careless(vehicle_id: str, *, seed: int, config: TrafficConfig) -> bool:
    return _unit(seed, "careless", vehicle_id) < config.careless_share


def episode_seed(run_seed: int, vehicle_id: str) -> int:
    """The per-episode sensor seed (31 bits, like the scenario episodes')."""
    return int(_unit(run_seed, "sensors", vehicle_id) * 2**31)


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


def _radius(s: VehicleState) -> float:
    return 0.5 * math.hypot(s.length_m, s.width_m)


def nearest_other(ego: VehicleState, others: list[VehicleState]) -> tuple[float, str | None]:
    """Exact box distance to the nearest other vehicle (0 when overlapping) and its id.

    Candidates are visited by a lower bound (centre distance minus both bounding radii), so
    only the few nearby vehicles get the exact separating-axis computation.
    """
    if not others:
        return math.inf, None
    ex, ey = ego.centre_xy
    c = np.array([o.centre_xy for o in others], dtype=np.float64)
    radii = np.array([_radius(o) for o in others])
    lb = np.hypot(c[:, 0] - ex, c[:, 1] - ey) - radii - _radius(ego)
    best, who = math.inf, None
    eb = state_box(ego)
    for i in np.argsort(lb, kind="stable"):
        if lb[i] > best:
            break
        d = box_distance(eb, state_box(others[i]))
        if d < best:
            best, who = d, others[i].vehicle_id
    return best, who


@dataclass
class _Ego:
    vehicle_id: str
    index: int
    seed: int
    vtype: str
    careless: bool
    depart_s: float
    max_accel_mps2: float
    sensors: Sensors
    times: list[float] = field(default_factory=list)
    est: list[np.ndarray] = field(default_factory=list)
    true: list[np.ndarray] = field(default_factory=list)
    actions: list[tuple[float, float]] = field(default_factory=list)
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)
    mounts: np.ndarray | None = None
    best_d: float = math.inf
    best_t: float | None = None
    best_with: str | None = None
    geo_hit_t: float | None = None
    sumo_hit_t: float | None = None
    hit_with: str | None = None

    @property
    def hit_t(self) -> float | None:
        hits = [t for t in (self.geo_hit_t, self.sumo_hit_t) if t is not None]
        return min(hits) if hits else None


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
        active: dict[str, _Ego] = {}
        try:
            with SumoSession(session_cfg) as session:
                sim = session.sim
                step_i = 0
                while session.time_s < t_cfg.end_s - 1e-9 and sim.simulation.getMinExpectedNumber() > 0:
                    session.step()
                    step_i += 1
                    t = session.time_s
                    for vid in sim.simulation.getDepartedIDList():
                        self._on_depart(sim, vid, t, active)
                    if not active:
                        continue
                    for collider, victim in session.collisions():
                        for a, b in ((collider, victim), (victim, collider)):
                            ego = active.get(a)
                            if ego is not None and ego.sumo_hit_t is None:
                                ego.sumo_hit_t = t
                                ego.hit_with = ego.hit_with or b
                    states = session.snapshot()
                    by_id = {s.vehicle_id: s for s in states}
                    for vid in [v for v in active if v not in by_id]:  # left the network
                        done = self._finish(active.pop(vid))
                        if done is not None:
                            yield done
                    for ego in active.values():
                        s = by_id[ego.vehicle_id]
                        d, who = nearest_other(s, [o for o in states if o.vehicle_id != ego.vehicle_id])
                        if d < ego.best_d:
                            ego.best_d, ego.best_t, ego.best_with = d, t, who
                        if d == 0.0 and ego.geo_hit_t is None:
                            ego.geo_hit_t = t
                            ego.hit_with = ego.hit_with or who
                    if step_i % plan.substeps == 0:
                        self._record_frames(bridge, states, by_id, active, t)
                    for vid in list(active):
                        ego = active[vid]
                        hit = ego.hit_t
                        if (hit is not None and t >= hit + t_cfg.margin_s - 1e-9) or \
                                t - ego.depart_s >= t_cfg.max_episode_s - 1e-9:
                            done = self._finish(active.pop(vid))
                            if done is not None:
                                yield done
                self.stats.sim_end_s = session.time_s
                self.stats.dropped_unfinished = len(active)
        finally:
            if own_bridge and bridge is not None:
                bridge.close()

    # -- internals ------------------------------------------------------------------------------
    def _on_depart(self, sim: Any, vid: str, t: float, active: dict[str, _Ego]) -> None:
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
        ep_seed = episode_seed(seed, vid)
        active[vid] = _Ego(vehicle_id=vid, index=self.stats.equipped, seed=ep_seed, vtype=vtype, careless=careless,
                           depart_s=t, max_accel_mps2=float(sim.vehicle.getAccel(vid)),
                           sensors=Sensors(self.record.sensors, seed=ep_seed),
                           frames={c: [] for c in self.record.cameras})
        self.stats.equipped += 1

    def _record_frames(self, bridge: Any, states: list[VehicleState], by_id: dict[str, VehicleState],
                       active: dict[str, _Ego], t: float) -> None:
        mirrored = bridge.sync(states, list(active))
        for ego in active.values():
            if ego.hit_t is not None and ego.times and ego.times[-1] >= ego.hit_t + self.traffic.margin_s - 1e-9:
                continue
            s = by_id[ego.vehicle_id]
            if ego.vehicle_id not in mirrored:  # cannot happen: equipped vehicles sort first
                raise RuntimeError(f"equipped vehicle {ego.vehicle_id} was not mirrored")
            dt = t - ego.times[-1] if ego.times else TARGET_STEP_S
            est, true = ego.sensors.read(s, dt)
            for cam, img in bridge.render(ego.vehicle_id).items():
                ego.frames[cam].append(img)
            if ego.mounts is None:
                ego.mounts = mount_vector(bridge.camera_mounts(ego.vehicle_id))
            accel_share = min(max(s.accel_mps2 / ego.max_accel_mps2, 0.0), 1.0) if ego.max_accel_mps2 > 0 else 0.0
            ego.times.append(t)
            ego.est.append(est)
            ego.true.append(true)
            ego.actions.append((s.speed_mps, accel_share))

    def _finish(self, ego: _Ego) -> EpisodeRecord | None:
        if not ego.times:
            return None
        collided = ego.hit_t is not None
        event = ego.hit_t if collided else (ego.best_t if ego.best_t is not None else ego.times[0])
        times = np.asarray(ego.times, dtype=np.float64)
        n = int((times <= event + self.traffic.margin_s + 1e-9).sum())
        n = max(n, 1)
        mounts = np.repeat(ego.mounts[None, :], n, axis=0)
        cols = state_columns(self.record.cameras)
        self.stats.episodes += 1
        params = {
            "sumocfg": self.cfg.path.name, "run": self.spec.run, "sumo_seed": self.spec.seed,
            "vehicle_id": ego.vehicle_id, "vtype": ego.vtype, "careless": ego.careless,
            "depart_s": round(ego.depart_s, 6), "collided_with": ego.hit_with if collided else None,
            "closest_vehicle": ego.best_with, "sumo_collision_time_s": ego.sumo_hit_t,
            "geometric_collision_time_s": ego.geo_hit_t, "step_mode": self.plan.mode,
            "sumo_step_length_s": self.plan.session_step_s,
        }
        return EpisodeRecord(
            episode_id=f"{self.spec.task_id}-{ego.index:05d}", collided=collided, event_time_s=float(event),
            step_length_s=TARGET_STEP_S, time_s=times[:n],
            images={c: np.stack(v[:n]) for c, v in ego.frames.items()},
            state=np.concatenate([np.asarray(ego.est[:n]), mounts], axis=1).astype(np.float32), state_columns=cols,
            state_true=np.concatenate([np.asarray(ego.true[:n]), mounts], axis=1).astype(np.float32),
            state_true_columns=cols,
            action=np.asarray(ego.actions[:n], dtype=np.float32), action_columns=TRAFFIC_ACTION_COLUMNS,
            time_to_event_s=(event - times[:n]).astype(np.float32),
            meta={"source": "sumocfg", "scenario": self.spec.id_prefix, "seed": ego.seed, "parameters": params,
                  "min_distance_m": ego.best_d, "sumo_collision_time_s": ego.sumo_hit_t},
        )


def describe(config: TrafficConfig) -> dict[str, Any]:
    """What dataset.json records about the traffic source besides the config (checked on resume)."""
    info = read_sumocfg(config.sumocfg)
    plan = step_plan(info.step_length_s, resample=config.resample)
    root = ET.parse(info.path).getroot()
    inputs = [info.path, info.net_file]
    for option in ("route-files", "additional-files"):
        for name in (_cfg_value(root, option) or "").split(","):
            if name.strip() and (info.path.parent / name.strip()).is_file():
                inputs.append((info.path.parent / name.strip()).resolve())
    h = hashlib.sha256()
    for p in inputs:  # the sumocfg and the files it names: a changed route file changes the data
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return {"sumocfg": str(info.path), "sumocfg_sha256": h.hexdigest(), "inputs": [str(p) for p in inputs],
            "net_file": str(info.net_file), "step": asdict(plan) | {"frame_step_s": TARGET_STEP_S}}
