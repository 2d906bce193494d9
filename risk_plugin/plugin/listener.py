"""The SUMO risk plugin: a TraCI step listener that gives every equipped vehicle a Bayesian risk.

Each step (libsumo or traci alike, registered with ``sim.addStepListener``):

1. new departures are equipped like a SUMO device (ids, vType, or a seeded probability);
2. every ``frame_every`` SUMO steps (so frames are 20 Hz whatever the step length) each equipped
   vehicle's sensors are read and, when a prediction is due within the next five frames, its
   cameras are rendered into its 5-frame buffer;
3. every ``every``-th frame, all vehicles with a full, consecutive buffer go through
   ``mc_predict`` in one batch;
4. the verdict goes back into SUMO (``risk.p``, ``risk.std``, ``risk.mode``, ``risk.flag``, colour,
   optional braking) and into the risk log.

Ground truth (SUMO collisions plus the box check) is collected on the way for the log.
"""
from __future__ import annotations

import hashlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from traci.step import StepListener

from render.poses import VehicleState
from risk_plugin.errors import UserError
from risk_plugin.sim.geometry import boxes_overlap
from risk_plugin.sim.sensors import SensorConfig, Sensors
from risk_plugin.sim.session import snapshot

MODEL_STEP_S = 0.05
REACTIONS = ("none", "brake")
SOURCES = ("dpm", "ttc")


@dataclass(frozen=True, kw_only=True)
class EquipPolicy:
    """Which vehicles carry the plugin: listed ids, a vType, or each with ``probability`` (seeded)."""

    ids: tuple[str, ...] = ()
    vtype: str | None = None
    probability: float = 0.0
    seed: int = 0
    max_equipped: int | None = None  # at most this many equipped vehicles at once

    def __post_init__(self) -> None:
        if not (0.0 <= self.probability <= 1.0):
            raise UserError(f"equip probability must be in [0, 1], got {self.probability}")
        if self.max_equipped is not None and self.max_equipped < 0:
            raise UserError(f"max equipped must be >= 0, got {self.max_equipped}")

    def equips(self, vehicle_id: str, type_id: str) -> bool:
        if vehicle_id in self.ids or (self.vtype is not None and type_id == self.vtype):
            return True
        if self.probability <= 0.0:
            return False
        # A hash of (seed, id), not a shared RNG stream: the decision for one vehicle does not
        # depend on which vehicles departed before it.
        digest = hashlib.sha256(f"{self.seed}:{vehicle_id}".encode()).digest()
        return int.from_bytes(digest[:8], "little") / 2.0**64 < self.probability

    @property
    def empty(self) -> bool:
        return not self.ids and self.vtype is None and self.probability <= 0.0


@dataclass(frozen=True, kw_only=True)
class PluginConfig:
    samples: int = 100
    every: int = 1  # predict every k-th 20 Hz frame
    flag_threshold: float = 0.5  # risk.flag = p_mean >= this
    react: str = "none"
    react_source: str = "dpm"  # which warning triggers the reaction: the DPM or SUMO's TTC
    react_quantile_threshold: float = 0.5  # brake when p_q05 >= this ("flagged with confidence"),
    # then hold the brake while risk.flag stays up (p_mean >= flag_threshold)
    brake_decel_mps2: float = 6.0
    brake_release_s: float = 2.0  # a braked vehicle moves again once its warning has been clear this long
    color_by_risk: bool = True
    ttc_baseline: bool = True
    ttc_threshold_s: float = 1.5
    seed: int = 0
    bf16: bool = False
    sensors: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        if self.samples < 0:
            raise UserError(f"--samples must be >= 0, got {self.samples}")
        if self.every < 1:
            raise UserError(f"--every must be >= 1, got {self.every}")
        if self.react not in REACTIONS:
            raise UserError(f"--react must be one of {', '.join(REACTIONS)}, got {self.react!r}")
        if self.react_source not in SOURCES:
            raise UserError(f"--react-source must be one of {', '.join(SOURCES)}")
        if self.react_source == "ttc" and not self.ttc_baseline:
            raise UserError("--react-source ttc needs the TTC baseline (SSM device)")
        for name in ("flag_threshold", "react_quantile_threshold"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise UserError(f"{name} must be in [0, 1]")
        if not self.brake_decel_mps2 > 0:
            raise UserError("brake deceleration must be > 0")
        if not self.brake_release_s >= 0:
            raise UserError("brake release time must be >= 0 s")


def frame_every_steps(step_length_s: float) -> int:
    """SUMO steps per 20 Hz model frame; a step that does not divide 0.05 s is refused."""
    ratio = MODEL_STEP_S / step_length_s
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6:
        raise UserError(f"SUMO step length {step_length_s:g} s does not divide the model's {MODEL_STEP_S} s "
                        "frame period; run with --step-length 0.05 (the default) or a divisor of it")
    return k


def risk_color(p: float) -> tuple[int, int, int, int]:
    """Green (0) → yellow (0.5) → red (1)."""
    p = min(max(p, 0.0), 1.0)
    return (int(255 * min(1.0, 2 * p)), int(255 * min(1.0, 2 * (1 - p))), 0, 255)


@dataclass
class _Track:
    sensors: Sensors
    frames: deque = field(default_factory=lambda: deque(maxlen=5))
    render_color: tuple[int, int, int, int] | None = None
    last_xy: tuple[float, float] | None = None
    flagged: bool = False
    holding: bool = False  # braked by the reaction and held until the warning clears
    clear_since: float | None = None  # when a held vehicle's warning last cleared


ActionFn = Callable[[Any, str, VehicleState], tuple[float, float]]
# (time, all vehicle states, {equipped id: camera images}, {equipped id: RiskEstimate}) per frame
FrameHook = Callable[[float, list[VehicleState], dict[str, dict[str, np.ndarray]], dict[str, Any]], None]


def sumo_action(sim: Any, vid: str, s: VehicleState) -> tuple[float, float]:
    """(commanded speed, accelerator 0..1) of an ordinary SUMO driver: its desired speed on this
    lane, and its acceleration as a share of its maximum (SUMO has no pedal)."""
    desired = float(sim.vehicle.getAllowedSpeed(vid)) * float(sim.vehicle.getSpeedFactor(vid))
    amax = float(sim.vehicle.getAccel(vid))
    return desired, min(max(s.accel_mps2 / amax, 0.0), 1.0) if amax > 0 else 0.0


class RiskPlugin(StepListener):
    """See the module docstring; a ``traci.StepListener`` (libsumo accepts the same class)."""

    def __init__(self, sim: Any, *, model: Any, model_meta: dict[str, Any], bridge: Any,
                 config: PluginConfig, equip: EquipPolicy, log: Any, step_length_s: float,
                 action_fn: ActionFn = sumo_action, summarize: Callable | None = None,
                 on_frame: FrameHook | None = None) -> None:
        self.sim = sim
        self.model = model
        self.meta = model_meta
        self.bridge = bridge
        self.cfg = config
        self.equip = equip
        self.log = log
        self.action_fn = action_fn
        self.frame_every = frame_every_steps(step_length_s)
        self.cameras = tuple(model.config.cameras)
        self.seq_len = int(model.config.seq_len)
        self.tracks: dict[str, _Track] = {}
        self.collisions: dict[str, float] = {}
        self._step = 0
        self._frame = 0
        self._attached = False
        self.evaluations = 0
        self.predict_s = 0.0
        self.brakes: dict[str, float] = {}  # vehicle id -> first time a reaction braked it
        self.on_frame = on_frame
        if summarize is None:
            from risk_plugin.model.uncertainty import summarize
        self._summarize = summarize

    # -- traci.StepListener ----------------------------------------------------------------
    def step(self, t: float = 0) -> bool:
        sim = self.sim
        cap = self.equip.max_equipped
        # Every TraCI call costs, even in libsumo: a plugin that can equip nobody asks nothing, and
        # one with nobody equipped asks only who departed (the idle-overhead figure of bench step).
        if not self.equip.empty and (cap is None or len(self.tracks) < cap):
            departed = sim.simulation.getDepartedIDList()
            if not self._attached:  # attached mid-run: vehicles already driving are candidates too
                self._attached = True
                departed = list(dict.fromkeys([*sim.vehicle.getIDList(), *departed]))
            for vid in departed:
                if cap is not None and len(self.tracks) >= cap:
                    break
                if self.equip.equips(vid, sim.vehicle.getTypeID(vid)):
                    self.tracks[vid] = _Track(sensors=Sensors(self.cfg.sensors,
                                                              seed=_vehicle_seed(self.cfg.seed, vid)))
        if not self.tracks:
            return True  # idle: nothing equipped, nothing else to do
        for vid in sim.simulation.getArrivedIDList():
            self.tracks.pop(vid, None)
        for vid in sim.simulation.getStartingTeleportIDList():
            if vid in self.tracks:  # a teleport breaks the frame sequence: start afresh
                self.tracks[vid].frames.clear()
                self.tracks[vid].last_xy = None
        if not self.tracks:
            return True
        now = float(sim.simulation.getTime())
        for c in sim.simulation.getCollisions():
            for vid in (c.collider, c.victim):
                if vid in self.tracks:
                    self.collisions.setdefault(vid, now)
        self._step += 1
        if (self._step - 1) % self.frame_every:
            return True
        self._on_frame(now)
        return True

    # -- one 20 Hz frame -------------------------------------------------------------------
    def _on_frame(self, now: float) -> None:
        frame = self._frame
        self._frame += 1
        states = snapshot(self.sim)
        by_id = {s.vehicle_id: s for s in states}
        present = [v for v in self.tracks if v in by_id]
        for vid in present:
            tr = self.tracks[vid]
            if tr.render_color is None:  # remember the colour before the plugin paints it
                tr.render_color = by_id[vid].color
        render_states = [replace(s, color=self.tracks[s.vehicle_id].render_color) if s.vehicle_id in self.tracks
                         else s for s in states]
        self._check_geometry(now, present, by_id, states)
        phase = frame % self.cfg.every
        due = phase == self.cfg.every - 1 if self.cfg.every > 1 else True
        frames_until_due = (self.cfg.every - 1 - phase) % self.cfg.every
        need_render = frames_until_due < self.seq_len
        if need_render and present:
            self.bridge.sync(render_states, present)
        dt = MODEL_STEP_S
        rendered: dict[str, dict[str, np.ndarray]] = {}
        for vid in present:
            tr, s = self.tracks[vid], by_id[vid]
            est, _ = tr.sensors.read(s, dt)
            if need_render:
                imgs = rendered[vid] = self.bridge.render(vid)
                mounts = _mount_row(self.bridge, vid, self.cameras)
                stacked = np.stack([imgs[c].transpose(2, 0, 1) for c in self.cameras])  # K,3,H,W
                action = self.action_fn(self.sim, vid, s)
                tr.frames.append((frame, stacked, np.concatenate([est, mounts]).astype(np.float32),
                                  np.asarray(action, dtype=np.float32)))
        verdicts = self._predict(now, present, frame, by_id) if due else {}
        if self.on_frame is not None:
            self.on_frame(now, render_states, rendered, verdicts)

    def _predict(self, now: float, present: list[str], frame: int,
                 by_id: dict[str, VehicleState]) -> dict[str, Any]:
        import torch

        from risk_plugin.model.dpm import mc_predict

        ready = [v for v in present if len(self.tracks[v].frames) == self.seq_len
                 and self.tracks[v].frames[-1][0] == frame
                 and self.tracks[v].frames[0][0] == frame - self.seq_len + 1]
        if not ready:
            return {}
        t0 = time.perf_counter()
        images = torch.from_numpy(np.stack([np.stack([f[1] for f in self.tracks[v].frames], axis=1)
                                            for v in ready]))  # B,K,T,3,H,W
        state = torch.from_numpy(np.stack([np.stack([f[2] for f in self.tracks[v].frames]) for v in ready]))
        action = torch.from_numpy(np.stack([np.stack([f[3] for f in self.tracks[v].frames]) for v in ready]))
        probs = mc_predict(self.model, {"images": images, "state": state, "action": action}, self.cfg.samples,
                           seed=self.cfg.seed * 1_000_003 + frame, bf16=self.cfg.bf16)
        estimates = self._summarize(probs.numpy())
        latency_ms = (time.perf_counter() - t0) * 1000.0
        self.predict_s += latency_ms / 1000.0
        self.evaluations += 1
        sim = self.sim
        for vid, est in zip(ready, estimates, strict=True):
            flagged = bool(est.p_mean >= self.cfg.flag_threshold)
            self.tracks[vid].flagged = flagged
            sim.vehicle.setParameter(vid, "risk.p", f"{est.p_mean:.4f}")
            sim.vehicle.setParameter(vid, "risk.std", f"{est.p_std:.4f}")
            sim.vehicle.setParameter(vid, "risk.mode", est.mode)
            sim.vehicle.setParameter(vid, "risk.flag", "1" if flagged else "0")
            if self.cfg.color_by_risk:
                sim.vehicle.setColor(vid, risk_color(est.p_mean))
            self.log.append(time_s=now, vehicle_id=vid, method="dpm", p_mean=est.p_mean, p_std=est.p_std,
                            p_q05=est.p_q05, p_q95=est.p_q95, mode=est.mode, flagged=flagged,
                            n_samples=self.cfg.samples, latency_ms=latency_ms)
            ttc_flag = False
            if self.cfg.ttc_baseline:
                ttc_flag = self._log_ttc(now, vid)
            if self.cfg.react_source == "dpm":
                # Hysteresis: brake on a confident flag, hold while the vehicle is still flagged.
                # Releasing as soon as p_q05 dips (it flickers while a crossing car is in front)
                # would drive the vehicle into the very car it stopped for.
                trigger, hold = est.p_q05 >= self.cfg.react_quantile_threshold, flagged
            else:
                trigger = hold = ttc_flag
            if self.cfg.react == "brake":
                self._react(vid, trigger, hold, by_id[vid].speed_mps, now)
        return dict(zip(ready, estimates, strict=True))

    def _react(self, vid: str, trigger: bool, hold: bool, speed_mps: float, now: float) -> None:
        """Brake to a stop on ``trigger``; keep braking while ``hold`` lasts and ``brake_release_s``
        after it, then hand the speed back to SUMO's driver.

        Why the release delay: a stopped vehicle's risk drops at once (a car at rest does not hit
        anything), while the car it stopped for is still crossing; letting it go at that moment
        drives it back into the conflict it avoided.
        """
        tr = self.tracks[vid]
        if trigger or (tr.holding and hold):
            tr.clear_since = None
        elif tr.holding:
            if tr.clear_since is None:
                tr.clear_since = now
            if now - tr.clear_since >= self.cfg.brake_release_s - 1e-9:
                self.sim.vehicle.setSpeed(vid, -1.0)
                tr.holding, tr.clear_since = False, None
                return
        else:
            return
        if speed_mps > 0.1:
            self.sim.vehicle.slowDown(vid, 0.0, speed_mps / self.cfg.brake_decel_mps2)
            self.brakes.setdefault(vid, now)
            tr.holding = True
        elif tr.holding:
            self.sim.vehicle.setSpeed(vid, 0.0)

    def _log_ttc(self, now: float, vid: str) -> bool:
        """SUMO's SSM device on the same vehicle, logged as a method of its own."""
        raw = self.sim.vehicle.getParameter(vid, "device.ssm.minTTC")
        ttc = float(raw) if raw not in ("", None) else math.inf
        score = float(min(max(1.0 - ttc / (2 * self.cfg.ttc_threshold_s), 0.0), 1.0)) if math.isfinite(ttc) else 0.0
        flagged = ttc <= self.cfg.ttc_threshold_s
        self.log.append(time_s=now, vehicle_id=vid, method="ttc", p_mean=score, p_std=0.0, p_q05=score, p_q95=score,
                        mode="certain", flagged=flagged, n_samples=0, latency_ms=0.0)
        return flagged

    def _check_geometry(self, now: float, present: list[str], by_id: dict[str, VehicleState],
                        states: list[VehicleState]) -> None:
        """The box check beside SUMO's collision list (SUMO misses grazes and wrong-way cars)."""
        if not present:
            return
        xy = np.array([s.centre_xy for s in states])
        for vid in present:
            if vid in self.collisions:
                continue
            e = by_id[vid]
            near = np.flatnonzero(np.linalg.norm(xy - np.array(e.centre_xy), axis=1) < 12.0)
            eb = _box(e)
            for i in near:
                o = states[i]
                if o.vehicle_id != vid and boxes_overlap(eb, _box(o)):
                    self.collisions[vid] = now
                    break

    def close(self) -> None:
        pass


def _box(s: VehicleState) -> tuple[float, float, float, float, float]:
    cx, cy = s.centre_xy
    return (cx, cy, s.yaw_rad, s.length_m, s.width_m)


def _mount_row(bridge: Any, vid: str, cameras: tuple[str, ...]) -> np.ndarray:
    from render.camera import mount_vector

    mounts = bridge.camera_mounts(vid)
    return mount_vector({c: mounts[c] for c in cameras})


def _vehicle_seed(seed: int, vid: str) -> int:
    return int.from_bytes(hashlib.sha256(f"sensors:{seed}:{vid}".encode()).digest()[:8], "little")


