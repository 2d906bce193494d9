"""The one frame loop: what every equipped vehicle senses, and the ground truth, from SUMO.

Recording a scenario episode, recording traffic and serving the plugin all drive SUMO their own
way (a scenario driver, a sumocfg to its end, a step listener), but each calls
:meth:`FrameLoop.tick` once after every SUMO step, so what the model is trained on and what it is
served are computed by the same code:

* every tick: SUMO's collision list and one snapshot of all vehicles; for each tracked
  (equipped) vehicle its nearest other vehicle by box distance (:class:`~risk_plugin.sim.geometry.NearestSearch`,
  the one pair search) and its :class:`Contact` (closest approach, first overlap, first SUMO
  collision);
* every 20 Hz frame (every ``frame_every``-th SUMO step, counted from t = 0): each tracked
  vehicle's Kalman sensors are read; when the caller asks to *observe*, the pybullet bridge is
  synced and each tracked vehicle's cameras rendered, and its action is computed by the
  ``action_fn`` (:func:`sumo_action` for an ordinary SUMO driver).

A loop with nothing tracked asks SUMO nothing (the plugin's idle overhead). Which vehicles are
tracked is the caller's decision (``spawn`` / ``remove``), through :class:`~risk_plugin.sim.equip.EquipPolicy`.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from render.bridge import Bridge, BridgeConfig
from render.camera import CAMERA_NAMES, CameraConfig, camera_mounts, mount_columns, mount_vector
from render.errors import RenderError
from render.poses import VehicleState
from risk_plugin.errors import FieldError, UserError
from risk_plugin.sim.conflict import CONFLICT_COLUMNS, ConflictMap
from risk_plugin.sim.contacts import ContactEvent, describe_contact
from risk_plugin.sim.geometry import NearestSearch
from risk_plugin.sim.radar import RADAR_COLUMNS, Radar, RadarConfig, kinematics
from risk_plugin.sim.road import ROAD_COLUMNS, Road
from risk_plugin.sim.sensors import STATE_COLUMNS, SensorConfig, Sensors
from risk_plugin.sim.session import snapshot, snapshot_persons

FRAME_PERIOD_S = 0.05  # the model's 20 Hz
ACTION_COLUMNS = ("commanded_speed_mps", "accelerator")

# (sim, vehicle id, its state now, frame time) -> (commanded speed m/s, accelerator 0..1)
ActionFn = Callable[[Any, str, VehicleState, float], tuple[float, float]]


@dataclass(frozen=True, kw_only=True)
class RecordConfig:
    """What an equipped vehicle senses: cameras, image size, sensor noise, render range, and
    optionally a radar of the other vehicles (:mod:`risk_plugin.sim.radar`; None: the paper's inputs)
    and the right of way at the junction ahead (:mod:`risk_plugin.sim.road`) and where its path there
    crosses the other vehicles' (:mod:`risk_plugin.sim.conflict`)."""

    cameras: tuple[str, ...] = CAMERA_NAMES
    image_size: int = 64
    sensors: SensorConfig = field(default_factory=SensorConfig)
    range_m: float = 100.0
    renderer: str = "tiny"
    radar: RadarConfig | None = None
    road: bool = False
    conflict: bool = False

    def __post_init__(self) -> None:
        unknown = [c for c in self.cameras if c not in CAMERA_NAMES]
        if unknown or not self.cameras:
            raise FieldError("RecordConfig", "cameras", f"has unknown camera(s) {unknown or '(none)'}; "
                             f"choose from {', '.join(CAMERA_NAMES)}")
        if not (8 <= self.image_size <= 512):
            raise FieldError("RecordConfig", "image_size",
                             f"must be an image size of 8 to 512 pixels, got {self.image_size}")

    def camera_config(self) -> CameraConfig:
        return CameraConfig(cameras=tuple(self.cameras), width_px=self.image_size, height_px=self.image_size,
                            renderer=self.renderer)

    def bridge_config(self) -> BridgeConfig:
        return BridgeConfig(camera=self.camera_config(), range_m=self.range_m)


def state_columns(cameras: tuple[str, ...], *, radar: bool = False, road: bool = False,
                  conflict: bool = False) -> tuple[str, ...]:
    """The recorded/served state: the Kalman estimate, each camera's mount in the vehicle frame,
    then the radar's columns when the vehicle has one, then the road's, then the conflicts'."""
    return (*STATE_COLUMNS, *mount_columns(tuple(cameras)), *(RADAR_COLUMNS if radar else ()),
            *(ROAD_COLUMNS if road else ()), *(CONFLICT_COLUMNS if conflict else ()))


# the sensors a warning head may read besides the risk (model/warning.py), by group
SENSOR_GROUPS: dict[str, tuple[str, ...]] = {"conflict": CONFLICT_COLUMNS, "radar": RADAR_COLUMNS, "road": ROAD_COLUMNS}
# columns where a smaller value is the more pressing one (a time, a distance): negated for the warning
# head (pressing), so that its running maximum keeps the most pressing reading of the last few predictions
LOW_IS_PRESSING = frozenset({"conflict_gap_s", "conflict_ego_time_s", "conflict_foe_time_s", "conflict_ego_dist_m",
                             "conflict_foe_dist_m", "radar_range_m", "cpa_time_s", "cpa_miss_m", "junction_dist_m",
                             "signal_dist_m"})


def sensor_group_columns(groups: Iterable[str]) -> tuple[str, ...]:
    """The state columns of the sensor groups ``groups`` (:data:`SENSOR_GROUPS`), in the order asked;
    an unknown group is one UserError."""
    groups = tuple(groups)
    unknown = [g for g in groups if g not in SENSOR_GROUPS]
    if unknown:
        raise UserError(f"unknown sensor group {unknown[0]!r} for the warning head: one of {', '.join(SENSOR_GROUPS)}")
    return tuple(c for g in groups for c in SENSOR_GROUPS[g])


def pressing(columns: tuple[str, ...], values: Any) -> np.ndarray:
    """Sensor readings ``values`` (one per column, or rows of them) signed so that larger is more
    pressing (:data:`LOW_IS_PRESSING` negated); a NaN or inf reading is one UserError (a sensor always reads)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[-1:] != (len(columns),):
        raise ValueError(f"{v.shape[-1:]} readings for {len(columns)} columns")
    if not np.isfinite(v).all():
        at = tuple(np.argwhere(~np.isfinite(v))[0])
        raise UserError(f"the warning head's sensor column {columns[at[-1]]} reads {v[at]}")
    return v * np.where([c in LOW_IS_PRESSING for c in columns], -1.0, 1.0)


def sensor_state_columns(columns: tuple[str, ...]) -> tuple[str, ...]:
    """The sensors' columns (radar, road, conflicts) of a state row's ``columns``: the rest is the
    Kalman estimate and the camera mounts."""
    sensed = {c for group in SENSOR_GROUPS.values() for c in group}
    return tuple(c for c in columns if c in sensed)


def record_state_columns(record: RecordConfig) -> tuple[str, ...]:
    """:func:`state_columns` of what ``record`` senses."""
    return state_columns(record.cameras, radar=record.radar is not None, road=record.road, conflict=record.conflict)


def open_bridge(net_file: str | Path, config: RecordConfig, *, worker: bool = False) -> Bridge:
    """The bridge of a net; ``worker``: in its own process (:mod:`render.worker`: the same pixels,
    drawn while the frame loop reads the sensors)."""
    from risk_plugin.sim.net import read_net_layout

    layout = read_net_layout(net_file)
    try:
        if worker:
            from render.worker import BridgeWorker

            return BridgeWorker(layout, config.bridge_config())  # type: ignore[return-value]
        return Bridge(layout, config.bridge_config())
    except RenderError as exc:
        raise UserError(str(exc)) from None


def frame_every_steps(step_length_s: float) -> int:
    """SUMO steps per 20 Hz frame; a step that does not divide 0.05 s is refused."""
    ratio = FRAME_PERIOD_S / step_length_s
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6:
        raise UserError(f"SUMO step length {step_length_s:g} s does not divide the model's {FRAME_PERIOD_S} s "
                        "frame period; drop --keep-step-length to run SUMO at 0.05 s, or give the sumocfg a "
                        "step-length that divides 0.05 s (e.g. 0.01, 0.025)")
    return k


def sumo_action(sim: Any, vehicle_id: str, state: VehicleState, t_s: float) -> tuple[float, float]:
    """(commanded speed, accelerator 0..1) of an ordinary SUMO driver: its desired speed on this
    lane, and its acceleration as a share of its maximum (SUMO has no pedal)."""
    desired = float(sim.vehicle.getAllowedSpeed(vehicle_id)) * float(sim.vehicle.getSpeedFactor(vehicle_id))
    amax = float(sim.vehicle.getAccel(vehicle_id))
    return desired, min(max(state.accel_mps2 / amax, 0.0), 1.0) if amax > 0 else 0.0


@dataclass
class Contact:
    """Ground truth of one tracked vehicle so far (box geometry beside SUMO's collision list)."""

    distance_m: float = math.inf  # to the nearest other vehicle at the last tick
    nearest_with: str | None = None  # which vehicle that was
    closest_m: float = math.inf
    closest_t: float | None = None
    closest_with: str | None = None
    overlap_t: float | None = None  # first box overlap
    sumo_hit_t: float | None = None  # first collision SUMO reported
    hit_with: str | None = None
    # every contact as first seen by each account and with each other vehicle (at most
    # MAX_CONTACT_EVENTS: with collisions warned, vehicles drive on through each other)
    events: list[ContactEvent] = field(default_factory=list)

    @property
    def hit_t(self) -> float | None:
        """The first collision by either account (SUMO misses grazes and wrong-way cars)."""
        hits = [t for t in (self.overlap_t, self.sumo_hit_t) if t is not None]
        return min(hits) if hits else None


MAX_CONTACT_EVENTS = 8


@dataclass(frozen=True)
class VehicleFrame:
    """What one tracked vehicle senses in one 20 Hz frame."""

    vehicle_id: str
    time_s: float
    state: VehicleState  # SUMO's exact state (with the colour it is rendered in)
    estimate: np.ndarray  # Kalman estimate, STATE_COLUMNS
    truth: np.ndarray  # the exact values, STATE_COLUMNS
    mounts: np.ndarray  # camera mounts in the vehicle frame (mount_columns order)
    images: dict[str, np.ndarray] | None = None  # camera -> H×W×3 uint8, when observed with a bridge
    action: tuple[float, float] | None = None  # when observed
    radar: np.ndarray | None = None  # RADAR_COLUMNS as measured, when the vehicle has a radar
    radar_true: np.ndarray | None = None  # the same without noise
    road: np.ndarray | None = None  # ROAD_COLUMNS (map facts: exact), when the vehicle reads the road
    conflict: np.ndarray | None = None  # CONFLICT_COLUMNS (map and V2X: exact), when it reads the conflicts

    @property
    def state_row(self) -> np.ndarray:
        """The model's state input (:func:`state_columns`): estimate, mounts, radar, road, conflicts; float32."""
        return self._row(self.estimate, self.radar)

    @property
    def true_row(self) -> np.ndarray:
        """:attr:`state_row` with the exact values (the dataset's ``state_true``)."""
        return self._row(self.truth, self.radar_true)

    def _row(self, kalman: np.ndarray, radar: np.ndarray | None) -> np.ndarray:
        parts = [kalman, self.mounts, *(() if radar is None else (radar,)), *(() if self.road is None else (self.road,)),
                 *(() if self.conflict is None else (self.conflict,))]
        return np.concatenate(parts).astype(np.float32)


@dataclass
class Tick:
    """One SUMO step as the loop saw it."""

    time_s: float
    states: list[VehicleState]  # every vehicle, tracked ones in the colour they are rendered in
    frame: int | None  # 20 Hz frame index (t / 0.05) when this step is a frame, else None
    vehicles: dict[str, VehicleFrame] = field(default_factory=dict)  # tracked and present, on frames
    # tick(defer_images=True) with a render worker: (ticket, vehicles, urgent) of what is still being
    # drawn (FrameLoop.collect), the urgent vehicles' first; their VehicleFrame.images stay None
    pending: tuple[tuple[int, tuple[str, ...], bool], ...] = ()


@dataclass
class _Tracked:
    sensors: Sensors | None
    radar: Radar | None = None
    road: Road | None = None
    contact: Contact = field(default_factory=Contact)
    render_color: tuple[int, int, int, int] | None = None
    mounts: np.ndarray | None = None
    last_read_t: float | None = None


class FrameLoop:
    """See the module docstring. ``bridge=None`` senses without rendering (images stay None);
    ``record=None`` tracks ground truth only (no sensors, no frames: labels without recording)."""

    def __init__(self, sim: Any, *, record: RecordConfig | None, step_length_s: float,
                 action_fn: ActionFn = sumo_action, bridge: Bridge | None = None,
                 cameras: tuple[str, ...] | None = None) -> None:
        self.sim = sim
        self.record = record
        self.bridge = bridge
        self.cameras = tuple(cameras or (record.cameras if record is not None else ()))
        self.action_fn = action_fn
        self.step_length_s = float(step_length_s)
        self.frame_every = frame_every_steps(self.step_length_s)
        self._camera_config = record.camera_config() if record is not None else None
        self._tracked: dict[str, _Tracked] = {}
        # the junctions' crossings are worked out once per junction and shared by every tracked vehicle
        self._conflicts = ConflictMap(sim) if record is not None and record.conflict else None

    @property
    def conflicts(self) -> ConflictMap | None:
        """The conflict sensor's map of this simulation (None when the recording senses no conflicts)."""
        return self._conflicts

    # -- who is tracked ------------------------------------------------------------------------
    def spawn(self, vehicle_id: str, *, sensor_seed: int = 0) -> None:
        sensors = Sensors(self.record.sensors, seed=sensor_seed) if self.record is not None else None
        radar = Radar(self.record.radar, seed=sensor_seed) \
            if self.record is not None and self.record.radar is not None else None
        road = Road() if self.record is not None and self.record.road else None
        self._tracked[vehicle_id] = _Tracked(sensors=sensors, radar=radar, road=road)

    def remove(self, vehicle_id: str) -> Contact | None:
        tr = self._tracked.pop(vehicle_id, None)
        return tr.contact if tr is not None else None

    def __contains__(self, vehicle_id: object) -> bool:
        return vehicle_id in self._tracked

    def __len__(self) -> int:
        return len(self._tracked)

    @property
    def tracked(self) -> list[str]:
        return list(self._tracked)

    def contact(self, vehicle_id: str) -> Contact:
        return self._tracked[vehicle_id].contact

    # -- one SUMO step -------------------------------------------------------------------------
    def tick(self, *, observe: bool | Iterable[str] = True, defer_images: bool = False,
             urgent: Iterable[str] = ()) -> Tick | None:
        """Call after every SUMO step. ``observe``: render and compute the action on this frame
        for all tracked vehicles (True), none (False) or the listed ones. None when nothing is tracked.
        ``defer_images`` with a render worker (:mod:`render.worker`): return without waiting for the
        pictures (``Tick.pending``, fetched by :meth:`collect`), so they are drawn while SUMO steps on;
        the ``urgent`` vehicles' are drawn first, in a ticket of their own."""
        if not self._tracked:
            return None
        sim = self.sim
        t = float(sim.simulation.getTime())
        reported: list[tuple[str, str, str]] = []  # (tracked vehicle, other, SUMO's collision type)
        for c in sim.simulation.getCollisions():
            for me, other in ((c.collider, c.victim), (c.victim, c.collider)):
                tr = self._tracked.get(me)
                if tr is not None:
                    reported.append((me, other, str(getattr(c, "type", ""))))
                    if tr.contact.sumo_hit_t is None:
                        tr.contact.sumo_hit_t = t
                        tr.contact.hit_with = tr.contact.hit_with or other
        states = snapshot(sim)
        for i, s in enumerate(states):
            tr = self._tracked.get(s.vehicle_id)
            if tr is not None:
                if tr.render_color is None:  # remember the colour before anyone paints it by risk
                    tr.render_color = s.color
                states[i] = replace(s, color=tr.render_color)
        by_id = {s.vehicle_id: s for s in states}
        present = [v for v in self._tracked if v in by_id]
        for me, other, sumo_type in reported:
            self._note_event(me, other, t, by_id, source="sumo", sumo_type=sumo_type)
        self._update_contacts(t, states, present, by_id)
        step = int(round(t / self.step_length_s))
        tick = Tick(time_s=t, states=states, frame=step // self.frame_every if step % self.frame_every == 0 else None)
        if tick.frame is None or not present or self.record is None:
            return tick
        watch = set(present) if observe is True else (set() if observe is False else set(observe) & set(present))
        # (ticket, vehicles, urgent) a render worker draws while the sensors below are read
        drawing: tuple[tuple[int, tuple[str, ...], bool], ...] = ()
        if watch and self.bridge is not None:  # persons are drawn too: the cameras could see them
            everyone, egos = [*states, *snapshot_persons(self.sim)], [v for v in present if v in watch]
            if hasattr(self.bridge, "submit_groups"):  # a render worker: one sync, the urgent drawn first
                first = set(urgent) if defer_images else set()
                groups = [(g, u) for g, u in ((tuple(v for v in egos if v in first), True),
                                              (tuple(v for v in egos if v not in first), False)) if g]
                tickets = self.bridge.submit_groups(everyone, [list(g) for g, _ in groups])
                drawing = tuple((t, g, u) for t, (g, u) in zip(tickets, groups, strict=True))
            else:
                self.bridge.sync(everyone, egos)
        radar = None
        if self.record.radar is not None:  # every vehicle's kinematics once a frame, for every radar
            index = {s.vehicle_id: i for i, s in enumerate(states)}
            radar = (index, *kinematics(states))
        for vid in present:
            tick.vehicles[vid] = self._sense(vid, by_id[vid], t, observe=vid in watch, radar=radar,
                                             render=not drawing)
        if defer_images:
            tick.pending = drawing
        else:
            for ticket, _, _ in drawing:
                for vid, images in self.collect(ticket).items():
                    tick.vehicles[vid] = replace(tick.vehicles[vid], images=images)
        return tick

    def collect(self, ticket: int) -> dict[str, dict[str, np.ndarray]]:
        """{vehicle: {camera: image}} of a frame a render worker drew (``Tick.pending``)."""
        assert self.bridge is not None and hasattr(self.bridge, "collect")
        return self.bridge.collect(ticket)

    def _update_contacts(self, t: float, states: list[VehicleState], present: list[str],
                         by_id: dict[str, VehicleState]) -> None:
        if not present:
            return
        nearest = NearestSearch(states).nearest_many(present)
        for vid in present:
            c = self._tracked[vid].contact
            d, who = nearest[vid]
            c.distance_m, c.nearest_with = d, who
            if d < c.closest_m:
                c.closest_m, c.closest_t, c.closest_with = d, t, who
            if d == 0.0:
                if c.overlap_t is None:
                    c.overlap_t = t
                    c.hit_with = c.hit_with or who
                if who is not None:
                    self._note_event(vid, who, t, by_id, source="boxes")

    def _note_event(self, vid: str, other: str, t: float, by_id: dict[str, VehicleState], *, source: str,
                    sumo_type: str = "") -> None:
        """Describe the contact of ``vid`` with ``other`` the first time ``source`` sees it (contacts are
        rare: the few TraCI calls for classes and lanes are made only then)."""
        c = self._tracked[vid].contact
        if len(c.events) >= MAX_CONTACT_EVENTS or any(e.other_id == other and e.source == source for e in c.events):
            return
        me, them = by_id.get(vid), by_id.get(other)
        if me is None or them is None:  # one of them left the net in this step (SUMO removed it)
            return
        v = self.sim.vehicle
        c.events.append(describe_contact(
            me, them, time_s=t, source=source, vclass=str(v.getVehicleClass(vid)),
            other_vclass=str(v.getVehicleClass(other)), lane=str(v.getLaneID(vid)), other_lane=str(v.getLaneID(other)),
            sumo_type=sumo_type))

    def _sense(self, vid: str, s: VehicleState, t: float, *, observe: bool, radar: tuple | None,
               render: bool = True) -> VehicleFrame:
        tr = self._tracked[vid]
        assert tr.sensors is not None and self._camera_config is not None
        # Frames are 20 Hz by construction: the filter advances whole frame periods (more than one
        # only when the vehicle was out of the network, e.g. teleporting).
        dt = FRAME_PERIOD_S if tr.last_read_t is None else \
            FRAME_PERIOD_S * max(1, round((t - tr.last_read_t) / FRAME_PERIOD_S))
        estimate, truth = tr.sensors.read(s, dt)
        tr.last_read_t = t
        if tr.mounts is None:  # the rig is fixed to the vehicle: its mounts never change
            m = camera_mounts(s.length_m, s.width_m, s.height_m, self._camera_config)
            tr.mounts = mount_vector({c: m[c] for c in self.cameras})
        reading = reading_true = None
        if radar is not None and tr.radar is not None:
            index, centres, velocities, yaws = radar
            near = index.get(tr.contact.nearest_with) if tr.contact.nearest_with is not None else None
            reading, reading_true = tr.radar.read(index[vid], centres, velocities, yaws, near, tr.contact.distance_m)
        road = tr.road.read(self.sim, vid) if tr.road is not None else None
        conflict = self._conflicts.read(vid) if self._conflicts is not None else None
        images = action = None
        if observe:
            if self.bridge is not None and render:  # else a render worker draws it (tick collects)
                images = self.bridge.render(vid)
            action = self.action_fn(self.sim, vid, s, t)
        return VehicleFrame(vehicle_id=vid, time_s=t, state=s, estimate=estimate, truth=truth, mounts=tr.mounts,
                            images=images, action=action, radar=reading, radar_true=reading_true,
                            road=road, conflict=conflict)
