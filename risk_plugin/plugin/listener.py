"""The SUMO risk plugin: a TraCI step listener that gives every equipped vehicle a Bayesian risk.

Each step (libsumo or traci alike, registered with ``sim.addStepListener``):

1. new departures are equipped like a SUMO device (:class:`~risk_plugin.sim.equip.EquipPolicy`);
2. the one frame loop (:class:`~risk_plugin.sim.frames.FrameLoop`, the code that records the
   training data) ticks: ground truth every step; every 20 Hz frame each equipped vehicle's
   sensors are read and, when a prediction is due within the next five frames, its cameras are
   rendered and its action computed into its 5-frame buffer;
3. every ``every``-th frame, all vehicles with a full, consecutive buffer go through
   ``mc_predict`` in one batch;
4. the verdict goes back into SUMO (``risk.p``, ``risk.std``, ``risk.mode``, ``risk.flag``, colour,
   optional braking) and into the risk log.

Uncertainty beyond the MC spread: a model that carries a familiarity fit
(:mod:`risk_plugin.model.familiarity`) gets ``risk.ood`` and an ``ood`` log column (``>= 1``: the
window is less familiar than 99 % of the windows it was fitted on); ``PluginConfig.signals`` adds
further signals as log columns (for ``risk-plugin uncertainty``); with ``fallback="ttc"`` a vehicle
whose window is unfamiliar brakes on SUMO's TTC instead of the DPM.

Ground truth (SUMO collisions plus the box check) is the frame loop's, for the log.
"""
from __future__ import annotations

import math
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from traci.step import StepListener

from render.poses import VehicleState
from risk_plugin.plugin.config import (
    CLEAR_HOLD_MAX_S,
    PluginConfig,
    model_conflict,
    model_radar,
    model_road,
    resolve_for_model,
    served_state_index,
    smoothed_risk,
)
from risk_plugin.sim.conflict import time_to_reach_s
from risk_plugin.sim.equip import EquipPolicy, sensor_seed
from risk_plugin.sim.frames import FRAME_PERIOD_S, ActionFn, FrameLoop, RecordConfig, sumo_action

# SUMO's speed-mode bit "regard maximum deceleration": set, every slow-down is capped at the type's decel
REGARD_MAX_DECEL = 4


def risk_color(p: float) -> tuple[int, int, int, int]:
    """Green (0) → yellow (0.5) → red (1)."""
    p = min(max(p, 0.0), 1.0)
    return (int(255 * min(1.0, 2 * p)), int(255 * min(1.0, 2 * (1 - p))), 0, 255)


@dataclass
class _Track:
    """The plugin's own state of an equipped vehicle: its window of frames and its reaction."""

    frames: deque = field(default_factory=lambda: deque(maxlen=5))
    flagged: bool = False
    holding: bool = False  # braked by the reaction and held until the warning clears
    clear_since: float | None = None  # when a held vehicle's warning last cleared
    smoothed: tuple[float, float] | None = None  # (flag_time_constant_s average of p_mean, at time)
    warn_history: list = field(default_factory=list)  # the warning head's base rows of the last predictions
    unfamiliar_until: float = -math.inf  # --fallback ttc: on TTC until then (unfamiliar_until)
    speed_mode: int | None = None  # --brake-hard: the vehicle's own speed mode, restored when the brake ends
    # its phase of --every: predicted on the frames f with (f + phase) % every == every - 1. Drawn from
    # its id, so the vehicles' predictions (and the drawing of their windows) spread over the frames
    # instead of all falling on one: a render worker then draws at an even pace
    phase: int = 0


# (time, all vehicle states, {equipped id: camera images}, {equipped id: RiskEstimate}) per frame. A hook
# with an attribute ``needs_images = False`` gets None for the pictures a render worker is still
# drawing (the keys still say who was drawn), so the run need not wait for them (hook_needs_images)
FrameHook = Callable[[float, list[VehicleState], dict[str, dict[str, np.ndarray] | None], dict[str, Any]], None]


def hook_needs_images(hook: FrameHook | None) -> bool:
    return hook is not None and bool(getattr(hook, "needs_images", True))


# (time, vehicle ids, {"fused": [B, D], "hidden": [B, H]} numpy) per prediction: traffic-eval --features
FeatureSink = Callable[[float, list[str], dict[str, np.ndarray]], None]


def brake_signals(cfg: PluginConfig, est: Any, *, flagged: bool, ttc_flag: bool, unfamiliar: bool,
                  ttc_s: float = math.inf) -> tuple[bool, bool]:
    """(trigger, hold) of the brake for one vehicle's prediction: what ``--react-source`` says, and with
    ``--fallback ttc`` SUMO's TTC flag where the model calls the vehicle's window unfamiliar (``ood >= 1``
    now or within the last ``fallback_hold_s``: :func:`unfamiliar_until`), with ``--fallback either``
    there the DPM's or TTC's; with ``--brake-or-ttc S`` also SUMO's TTC (``ttc_s``, the vehicle's
    reading; NaN or inf: no encounter) at or below S."""
    also = cfg.brake_or_ttc_s is not None and ttc_s <= cfg.brake_or_ttc_s  # NaN compares False
    if cfg.react_source != "dpm":
        return ttc_flag, ttc_flag
    if cfg.fallback == "ttc" and unfamiliar:
        return ttc_flag or also, ttc_flag or also  # the model does not know this window: SUMO's TTC decides
    # Hysteresis: brake on a confident flag, hold while the vehicle is still flagged.
    # Releasing as soon as p_q05 dips (it flickers while a crossing car is in front)
    # would drive the vehicle into the very car it stopped for.
    on = cfg.react_on
    trigger = flagged if on == "flag" else (est.p_mean if on == "p_mean" else est.p_q05) >= cfg.react_quantile_threshold
    trigger, hold = bool(trigger) or also, flagged or also
    if cfg.fallback == "either" and unfamiliar:
        return trigger or ttc_flag, hold or ttc_flag  # TTC adds its warnings; the DPM's stay
    return trigger, hold


def may_start_brake(cfg: PluginConfig, lane_id: str) -> bool:
    """Whether a vehicle on ``lane_id`` may start a brake now: always, unless ``brake_in_junction`` is
    off and the lane is one of SUMO's internal lanes (``:``-prefixed: the vehicle is inside a junction)."""
    return cfg.brake_in_junction or not lane_id.startswith(":")


def time_to_travel_s(dist_m: float, speed_mps: float, accel_mps2: float) -> float:
    """Seconds to cover ``dist_m`` (<= 0: now) from ``speed_mps`` at a constant ``accel_mps2`` (> 0)."""
    if dist_m <= 0:
        return 0.0
    v = max(speed_mps, 0.0)
    return (math.sqrt(v * v + 2 * accel_mps2 * dist_m) - v) / accel_mps2


def conflict_clear(foes: list[tuple[float, ...]], *, ego_dist_m: Any, ego_exit_m: Any,
                   ego_speed_mps: float, ego_accel_mps2: float, margin_s: float) -> bool:
    """Whether a stopped vehicle may drive on through its junction conflicts: gap acceptance.

    ``foes`` are (foe's distance to the conflict's entry, to its exit, foe's speed, ...), one per foe of the
    junction ahead (:meth:`risk_plugin.sim.conflict.ConflictMap.foes_ahead`), with the ego vehicle's distances
    to the same conflict's entry and exit in ``ego_dist_m`` / ``ego_exit_m`` (negative: passed). The ego vehicle would occupy the conflict from
    the time it needs to reach its entry to the time it needs to pass its exit, accelerating at
    ``ego_accel_mps2`` from ``ego_speed_mps``; the foe, at its own constant speed, from ``dist / speed`` to
    ``exit / speed`` (a foe at rest outside the conflict never enters it; at rest inside, never leaves). Not
    clear when the two intervals, each widened by ``margin_s``, overlap."""
    for (foe_dist, foe_exit, foe_speed, *_), e_dist, e_exit in zip(foes, ego_dist_m, ego_exit_m, strict=True):
        if foe_exit <= 0 or e_exit <= 0:
            continue  # one of the two has left this conflict
        foe_in, foe_out = time_to_reach_s(foe_dist, foe_speed), time_to_reach_s(foe_exit, foe_speed)
        ego_in = time_to_travel_s(e_dist, ego_speed_mps, ego_accel_mps2)
        ego_out = time_to_travel_s(e_exit, ego_speed_mps, ego_accel_mps2)
        if foe_in < ego_out + margin_s and foe_out > ego_in - margin_s:
            return False
    return True


def unfamiliar_until(until: float, now: float, ood: float, hold_s: float) -> tuple[bool, float]:
    """(is the vehicle unfamiliar now, until when it stays so): a window with ``ood >= 1`` makes it
    unfamiliar for ``hold_s`` more seconds; NaN (no fit) never does."""
    if ood >= 1.0:
        until = max(until, now + hold_s)
    return bool(ood >= 1.0 or now < until), until


class RiskPlugin(StepListener):
    """See the module docstring; a ``traci.StepListener`` (libsumo accepts the same class)."""

    def __init__(self, sim: Any, *, model: Any, model_meta: dict[str, Any], bridge: Any,
                 config: PluginConfig, equip: EquipPolicy, log: Any, step_length_s: float,
                 action_fn: ActionFn = sumo_action, summarize: Callable | None = None,
                 on_frame: FrameHook | None = None, feature_sink: FeatureSink | None = None,
                 net_file: str | None = None) -> None:
        self.sim = sim
        self._clear_map: Any = None  # brake_until_clear_s: the conflict sensor it asks (sim/conflict.py)
        self.model = model
        self.meta = model_meta
        self.cfg = config = resolve_for_model(config, model_meta)  # e.g. the model's flag time constant
        self.equip = equip
        self._may_equip = not equip.empty  # asked every step: the policy is frozen, so decide once
        self.log = log
        self.cameras = tuple(model.config.cameras)
        self.seq_len = int(model.config.seq_len)
        record = RecordConfig(cameras=self.cameras, image_size=int(model.config.image_size), sensors=config.sensors,
                              radar=model_radar(model_meta), road=model_road(model_meta),
                              conflict=model_conflict(model_meta))
        self._state_index = served_state_index(model_meta, self.cameras)  # the model's columns of the served row
        self.frames = FrameLoop(sim, record=record, step_length_s=step_length_s, action_fn=action_fn,
                                bridge=bridge, cameras=self.cameras)
        self.tracks: dict[str, _Track] = {}
        self.collisions: dict[str, float] = {}  # vehicle id -> first collision (SUMO or boxes)
        # vehicle id -> first collision SUMO itself reported (its junction model misses some contacts,
        # and SUMO's TTC can only foresee what that model calls a conflict: traffic-eval splits by it)
        self.sumo_collisions: dict[str, float] = {}
        self.contact_events: dict[str, list[Any]] = {}  # vehicle id -> its ContactEvents (sim/contacts.py)
        # PluginConfig.fresh_masks None: fresh for a Gal-scope model, one bank per run for a head-scope one
        self._fresh_masks = self.cfg.fresh_masks if self.cfg.fresh_masks is not None \
            else self.model.config.mc_scope == "gal"
        self._mask_bank: Any = None  # the run's MC-dropout masks when not fresh, drawn at the first prediction
        self._frame = 0  # frames served since the plugin started: the phase of --every, the MC seed
        # (render ticket, frame, holds due vehicles) drawn by a render worker and not yet fetched
        self._inflight: list[tuple[int, int, bool]] = []
        self._attached = False
        self.evaluations = 0
        self.predict_s = 0.0
        # vehicle id -> every time a reaction started braking it (a vehicle released and braked again for a
        # later conflict has several: report.collider_outcomes asks which brake was for which collision)
        self.brake_starts: dict[str, list[float]] = {}
        self.flagged_ids: set[str] = set()  # vehicles the DPM has flagged at least once (run's progress bar)
        self.on_frame = on_frame
        self.feature_sink = feature_sink
        from risk_plugin.sim.image_faults import parse_fault

        self._fault = parse_fault(self.cfg.image_fault, self.cameras)
        self._familiarity = getattr(model, "familiarity", None)
        from risk_plugin.plugin.ablation import build_ablation

        self._ablation = build_ablation(self.cfg.ablate, model, model_meta)  # inputs withheld (--ablate)
        # the model's sensor readings (radar, road, conflicts) at each prediction, as served, on its dpm
        # row: what a warning head fitted offline reads (model/warning.py), and what a user looks at
        # when asking why a vehicle was flagged
        from risk_plugin.sim.frames import record_state_columns, sensor_group_columns, sensor_state_columns

        served = record_state_columns(record)
        self.sensor_columns = sensor_state_columns(served)
        self._sensor_index = np.asarray([served.index(c) for c in self.sensor_columns], dtype=np.int64)
        self._warning = getattr(model, "warning", None)  # the warning head: risk.flag is its (model/warning.py)
        self.warnings: list[str] = []  # what the run's result says besides its figures
        if self._warning is not None:
            from risk_plugin.model.warning import MEASURES

            missing = [m for m, _ in MEASURES if not (self.cfg.ttc_baseline and m in self.cfg.baselines)]
            if missing:  # a run without SUMO's readings still runs: its flag is the DPM's own
                self._warning = None
                self.warnings.append(f"the model's warning head reads SUMO's {', '.join(m for m, _ in MEASURES)}; "
                                     f"without {', '.join(missing)} (--baselines, --no-ttc) risk.flag is the DPM's own "
                                     f"(p >= {self.cfg.flag_threshold:g})")
            elif any(c not in self.sensor_columns for c in self._warning.columns) \
                    or self._warning.columns != sensor_group_columns(self._warning.sensors):
                from risk_plugin.errors import UserError

                raise UserError(f"the model's warning head reads the {', '.join(self._warning.sensors)} sensor(s), which "
                                f"the model does not sense (model.json warning.sensors)")
            elif config.flag_threshold is not None and config.flag_threshold != resolve_for_model(
                    PluginConfig(), model_meta).flag_threshold:
                self.warnings.append(f"risk.flag is the model's warning head's (risk.warn >= {self._warning.threshold:.4g}): "
                                     f"--flag-threshold {config.flag_threshold:g} sets only the DPM's own flag "
                                     f"(the log's dpm rows)")
        fam_sensors = self._familiarity.sensor_columns if self._familiarity is not None else ()
        unsensed = [c for c in fam_sensors if c not in self.sensor_columns]
        if unsensed:
            from risk_plugin.errors import UserError

            raise UserError(f"the model's familiarity fit reads sensor column {unsensed[0]}, which the model does "
                            f"not sense (model.json familiarity.sensor_columns)")
        self._fam_sensor_index = np.asarray([served.index(c) for c in fam_sensors], dtype=np.int64)
        self._domain: Any = None  # the driving-domain check (model/domain.py), where the fit has a domain
        if self._familiarity is not None and self._familiarity.domain is not None:
            from risk_plugin.plugin.domain import DomainMonitor
            from risk_plugin.sim.net import junction_types

            # without the net file (a bench's bare session) the junction types go unchecked
            self._domain = DomainMonitor(self._familiarity.domain, sim,
                                         junction_types(net_file) if net_file is not None else {})
        if self._warning is not None:  # where the head's sensor columns sit in the served row
            self._warn_sensor_index = np.asarray([served.index(c) for c in self._warning.columns], dtype=np.int64)
        fitted_s = (self._warning.block.get("eval_interval_s") if self._warning is not None else None)
        if isinstance(fitted_s, int | float) and abs(self.cfg.every * FRAME_PERIOD_S - fitted_s) > 1e-6:
            # its features are per prediction (the change since the last one, the maximum over the last
            # few): at another interval they mean other times, and its threshold was never judged there
            self.warnings.append(f"the model's warning head was fitted on a prediction every {fitted_s:g} s; this run "
                                 f"predicts every {self.cfg.every * FRAME_PERIOD_S:g} s (--every {self.cfg.every}): "
                                 f"its risk.flag is not the one judged (--every {round(fitted_s / FRAME_PERIOD_S)} is)")
        self._gal_model: Any = None  # the same weights with Gal-scope masks, for the "gal_std" signal
        if self.cfg.fallback != "none" and self._familiarity is None:
            from risk_plugin.errors import UserError

            raise UserError(f"--fallback {self.cfg.fallback} needs a model with a familiarity fit (model.json "
                            "familiarity; risk-plugin familiarity fits one)")
        # the log's uncertainty columns, named before the first row (RiskLog.add_columns)
        self.uncertainty_columns = (("ood",) if self._familiarity is not None else ()) \
            + (("ood_domain",) if self._domain is not None else ()) + tuple(self.cfg.signals)
        if (self.uncertainty_columns or self.sensor_columns) and hasattr(log, "add_columns"):
            log.add_columns(self.uncertainty_columns + self.sensor_columns)
        if summarize is None:  # the log keeps the modes, not the mixture: fit it only where it decides one
            import functools

            from risk_plugin.model.uncertainty import summarize as full
            summarize = functools.partial(full, fit_all=False)
        self._summarize = summarize

    @property
    def brakes(self) -> dict[str, float]:
        """Vehicle id -> the first time a reaction braked it (the first of its ``brake_starts``)."""
        return {vid: starts[0] for vid, starts in self.brake_starts.items()}

    # -- traci.StepListener ----------------------------------------------------------------
    def step(self, t: float = 0) -> bool:
        sim = self.sim
        cap = self.equip.max_equipped
        # Every TraCI call costs, even in libsumo: a plugin that can equip nobody asks nothing, and
        # one with nobody equipped asks only who departed (the idle-overhead figure of bench step).
        if self._may_equip and (cap is None or len(self.tracks) < cap):
            departed = sim.simulation.getDepartedIDList()
            if not self._attached:  # attached mid-run: vehicles already driving are candidates too
                self._attached = True
                departed = list(dict.fromkeys([*sim.vehicle.getIDList(), *departed]))
            for vid in departed:
                if cap is not None and len(self.tracks) >= cap:
                    break
                # the class is asked only when the policy filters by it (every TraCI call costs)
                vclass = sim.vehicle.getVehicleClass(vid) if self.equip.needs_vclass else None
                if self.equip.equips(vid, sim.vehicle.getTypeID(vid), vclass):
                    self.tracks[vid] = _Track(phase=zlib.crc32(vid.encode()) % self.cfg.every)
                    self.frames.spawn(vid, sensor_seed=sensor_seed(self.cfg.seed, vid))
        if not self.tracks:
            return True  # idle: nothing equipped, nothing else to do
        for vid in sim.simulation.getArrivedIDList():
            if self.tracks.pop(vid, None) is not None:
                self._note_collision(vid, self.frames.remove(vid))
        for vid in sim.simulation.getStartingTeleportIDList():
            if vid in self.tracks:  # a teleport breaks the frame sequence: start afresh
                self.tracks[vid].frames.clear()
                self.tracks[vid].smoothed = None
        if not self.tracks:
            return True
        frame = self._frame
        every = self.cfg.every
        until_due = {vid: (every - 1 - (frame + tr.phase) % every) % every for vid, tr in self.tracks.items()}
        due_ids = [vid for vid, k in until_due.items() if k == 0]
        # only the frames of a coming window are drawn; with a render worker they are drawn while SUMO
        # steps on, the due vehicles' first, and fetched when a prediction needs them (a frame hook
        # wants them at once)
        observe = True if every <= self.seq_len else [vid for vid, k in until_due.items() if k < self.seq_len]
        tick = self.frames.tick(observe=observe, defer_images=not hook_needs_images(self.on_frame), urgent=due_ids)
        assert tick is not None
        for vid in self.tracks:
            self._note_collision(vid, self.frames.contact(vid))
        if tick.frame is None:
            return True
        self._frame += 1
        self._inflight.extend((ticket, frame, urgent) for ticket, _, urgent in tick.pending)
        drawn = {vid for _, vids, _ in tick.pending for vid in vids}
        for vid, vf in tick.vehicles.items():
            if vf.images is not None:
                self.tracks[vid].frames.append((frame, self._seen(vid, frame, vf.images), vf.state_row,
                                                np.asarray(vf.action, dtype=np.float32)))
            elif vid in drawn:  # its pictures come with the frame's ticket (_collect_images)
                self.tracks[vid].frames.append((frame, None, vf.state_row, np.asarray(vf.action, dtype=np.float32)))
        due = [vid for vid in tick.vehicles if until_due.get(vid) == 0]
        by_id = {s.vehicle_id: s for s in tick.states}
        verdicts = self._predict(tick.time_s, due, frame, by_id, tick.states) if due else {}
        if self._inflight and self._inflight[0][1] < frame - every:  # no prediction fetched them for a cycle
            self._collect_images(frame)  # (every equipped vehicle left or restarted): do not let them pile up
        if self.on_frame is not None:
            rendered = {vid: vf.images for vid, vf in tick.vehicles.items() if vf.images is not None or vid in drawn}
            self.on_frame(tick.time_s, tick.states, rendered, verdicts)
        return True

    def _seen(self, vid: str, frame: int, images: dict[str, np.ndarray]) -> np.ndarray:
        """The model's K,3,H,W stack of a vehicle's pictures, after any --image-fault (its noise drawn
        from the run's seed, the vehicle and the frame: the same whatever order frames are fetched in)."""
        if self._fault.active:
            rng = np.random.default_rng([self.cfg.seed, zlib.crc32(vid.encode()), frame, 17])
            images = self._fault.apply(images, rng)
        return np.stack([images[c].transpose(2, 0, 1) for c in self.cameras])

    def _collect_images(self, frame_now: int) -> None:
        """Put into the tracks' windows the pictures the render worker has drawn, oldest first, up to
        the ones this frame's prediction needs (the due vehicles' of ``frame_now``, sent first); the
        rest of this frame stays in flight, drawn while SUMO steps on."""
        while self._inflight:
            ticket, frame, urgent = self._inflight[0]
            if frame == frame_now and not urgent:
                break
            self._inflight.pop(0)
            for vid, images in self.frames.collect(ticket).items():
                stacked = self._seen(vid, frame, images)
                track = self.tracks.get(vid)
                window = track.frames if track is not None else ()
                for i, entry in enumerate(window):
                    if entry[0] == frame:
                        window[i] = (frame, stacked, *entry[2:])

    def _note_collision(self, vid: str, contact: Any) -> None:
        if contact is not None and contact.events:
            self.contact_events[vid] = contact.events  # the frame loop's own list: it grows in place
        if contact is not None and contact.hit_t is not None:
            self.collisions.setdefault(vid, contact.hit_t)
            if contact.sumo_hit_t is not None:
                self.sumo_collisions.setdefault(vid, contact.sumo_hit_t)

    def _predict(self, now: float, present: list[str], frame: int,
                 by_id: dict[str, VehicleState], states: list[VehicleState]) -> dict[str, Any]:
        import torch

        from risk_plugin.model.dpm import mc_predict

        self._collect_images(frame)
        ready = [v for v in present if len(self.tracks[v].frames) == self.seq_len
                 and self.tracks[v].frames[-1][0] == frame
                 and self.tracks[v].frames[0][0] == frame - self.seq_len + 1]
        if not ready:
            return {}
        t0 = time.perf_counter()
        images = torch.from_numpy(np.stack([np.stack([f[1] for f in self.tracks[v].frames], axis=1)
                                            for v in ready]))  # B,K,T,3,H,W
        state = np.stack([np.stack([f[2] for f in self.tracks[v].frames]) for v in ready])
        state = state if self._state_index is None else state[..., self._state_index]
        action = np.stack([np.stack([f[3] for f in self.tracks[v].frames]) for v in ready])
        if self._ablation.active:
            state, action = self._ablation.apply_inputs(state, action)
        state, action = torch.from_numpy(state), torch.from_numpy(action)
        if self.cfg.samples and not self._fresh_masks and self._mask_bank is None:
            gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003)
            self._mask_bank = self.model.sample_masks(self.cfg.samples, 1, generator=gen,
                                                      device=self.model.head_out.weight.device)
        batch = {"images": images, "state": state, "action": action}
        wants_features = self._familiarity is not None or self.feature_sink is not None
        features: dict[str, Any] | None = {} if wants_features else None
        probs = mc_predict(self.model, batch, self.cfg.samples,
                           seed=self.cfg.seed * 1_000_003 + frame, bf16=self.cfg.bf16,
                           masks=None if self._fresh_masks else self._mask_bank, features_out=features,
                           conv_fill=self._ablation.conv_fill)
        estimates = self._summarize(probs.numpy())
        fam = self._familiarity
        if self.feature_sink is not None or (fam is not None and fam.has("image")):
            # what the pictures look like (a dark, blurred or dead camera), as the model saw them: only where the
            # fit scores them or a sink keeps them (a prediction pays a fifth more for them)
            from risk_plugin.model.familiarity import image_statistics

            features["image"] = torch.from_numpy(image_statistics(images))
        if len(self._fam_sensor_index):  # the prediction frame's readings the fit scores, as the log has them
            features["sensors"] = torch.from_numpy(np.stack([self.tracks[v].frames[-1][2][self._fam_sensor_index]
                                                             for v in ready]))
        if self._domain is not None:  # who drives around each vehicle, and the junction ahead
            features["domain"] = torch.from_numpy(self._domain.scores(ready, states))
        extra = self._uncertainty(batch, features, frame, len(ready))
        latency_ms = (time.perf_counter() - t0) * 1000.0
        if self.feature_sink is not None and features:
            self.feature_sink(now, ready, {k: v.numpy() for k, v in features.items()})
        self.predict_s += latency_ms / 1000.0
        self.evaluations += 1
        sim = self.sim
        readings_of = {vid: self._read_baselines(vid, by_id[vid], states) if self.cfg.ttc_baseline else {}
                       for vid in ready}
        warnings = self._warn(ready, estimates, readings_of) if self._warning is not None else None
        for i, (vid, est) in enumerate(zip(ready, estimates, strict=True)):
            track = self.tracks[vid]
            risk = smoothed_risk(track.smoothed, est.p_mean, now, self.cfg.flag_time_constant_s)  # p_mean when off
            track.smoothed = (risk, now)
            dpm_flagged = bool(risk >= self.cfg.flag_threshold)
            readings = readings_of[vid]
            warning = None if warnings is None else float(warnings[i])
            # the served flag: the warning head's where the model has one, else the DPM's own
            flagged = dpm_flagged if warning is None else bool(warning >= self._warning.threshold)
            track.flagged = flagged
            if flagged:
                self.flagged_ids.add(vid)
            sim.vehicle.setParameter(vid, "risk.p", f"{est.p_mean:.4f}")
            sim.vehicle.setParameter(vid, "risk.std", f"{est.p_std:.4f}")
            sim.vehicle.setParameter(vid, "risk.mode", est.mode)
            ood = float(extra["ood"][i]) if "ood" in extra else math.nan
            if "ood" in extra:
                sim.vehicle.setParameter(vid, "risk.ood", f"{ood:.3f}")
            if warning is not None:
                sim.vehicle.setParameter(vid, "risk.warn", f"{warning:.4f}")
            sim.vehicle.setParameter(vid, "risk.flag", "1" if flagged else "0")
            if self.cfg.color_by_risk:
                sim.vehicle.setColor(vid, risk_color(est.p_mean))
            sensed = track.frames[-1][2][self._sensor_index]  # the prediction frame's readings
            self.log.append(time_s=now, vehicle_id=vid, method="dpm", p_mean=est.p_mean, p_std=est.p_std,
                            p_q05=est.p_q05, p_q95=est.p_q95, mode=est.mode, flagged=dpm_flagged,
                            n_samples=self.cfg.samples, latency_ms=latency_ms,
                            **{k: float(v[i]) for k, v in extra.items()},
                            **dict(zip(self.sensor_columns, sensed.tolist(), strict=True)))
            ttc_flag = self._log_baselines(now, vid, readings) if self.cfg.ttc_baseline else False
            if warning is not None:
                self.log.append(time_s=now, vehicle_id=vid, method="warning", p_mean=warning, p_std=0.0, p_q05=warning,
                                p_q95=warning, mode="certain", flagged=flagged, n_samples=0, latency_ms=0.0)
            unfamiliar, track.unfamiliar_until = unfamiliar_until(track.unfamiliar_until, now, ood,
                                                                  self.cfg.fallback_hold_s)
            trigger, hold = brake_signals(self.cfg, est, flagged=flagged, ttc_flag=ttc_flag, unfamiliar=unfamiliar,
                                          ttc_s=readings.get("ttc", math.inf))
            if self.cfg.react == "brake":
                self._react(vid, trigger, hold, by_id[vid].speed_mps, now)
        return dict(zip(ready, estimates, strict=True))

    def _uncertainty(self, batch: dict[str, Any], features: dict[str, Any] | None, frame: int,
                     n: int) -> dict[str, np.ndarray]:
        """The uncertainty columns of this prediction's rows: ``ood`` and each of ``cfg.signals``."""
        out: dict[str, np.ndarray] = {}
        fam = self._familiarity
        if fam is not None and features:
            out["ood"] = fam.ood(features)
            if "domain" in features:
                out["ood_domain"] = features["domain"].numpy()
        for name in self.cfg.signals:
            if name == "ood_hidden":
                out[name] = fam.score(features, "hidden") if fam is not None and features and fam.has("hidden") \
                    else np.full(n, np.nan)
            elif name == "gal_std":
                from risk_plugin.model.dpm import mc_predict

                probs = mc_predict(self._gal(), batch, self.cfg.gal_samples, seed=self.cfg.seed * 1_000_003 + frame + 1,
                                   bf16=self.cfg.bf16, conv_fill=self._ablation.conv_fill)
                out[name] = probs.numpy().std(axis=0, ddof=1)
        return out

    def _gal(self) -> Any:
        """The served model's weights with the paper's Gal-scope masks (built once)."""
        if self._gal_model is None:
            from risk_plugin.model.dpm import gal_scope_copy

            self._gal_model = gal_scope_copy(self.model)
        return self._gal_model

    def _react(self, vid: str, trigger: bool, hold: bool, speed_mps: float, now: float) -> None:
        """Brake to a stop on ``trigger``; keep braking while ``hold`` lasts and ``brake_release_s``
        after it, then hand the speed back to SUMO's driver.

        Why the release delay: a stopped vehicle's risk drops at once (a car at rest does not hit
        anything), while the car it stopped for is still crossing; letting it go at that moment
        drives it back into the conflict it avoided.
        """
        tr = self.tracks[vid]
        if trigger and not tr.holding and not self.cfg.brake_in_junction \
                and not may_start_brake(self.cfg, self.sim.vehicle.getLaneID(vid)):
            return  # inside a junction: drive on and clear it (the default asks SUMO nothing)
        if trigger or (tr.holding and hold):
            tr.clear_since = None
        elif tr.holding:
            if tr.clear_since is None:
                tr.clear_since = now
            if now - tr.clear_since >= self.cfg.brake_release_s - 1e-9 and (
                    self.cfg.brake_until_clear_s is None or self._may_drive_on(vid, tr, speed_mps, now)):
                self.sim.vehicle.setSpeed(vid, -1.0)
                if tr.speed_mode is not None:
                    self.sim.vehicle.setSpeedMode(vid, tr.speed_mode)
                    tr.speed_mode = None
                tr.holding, tr.clear_since = False, None
                return
        else:
            return
        if speed_mps > 0.1:
            decel = self.cfg.brake_decel_mps2
            if self.cfg.brake_hard:
                if tr.speed_mode is None:  # lift SUMO's cap at the type's decel while the brake lasts
                    tr.speed_mode = int(self.sim.vehicle.getSpeedMode(vid))
                    self.sim.vehicle.setSpeedMode(vid, tr.speed_mode & ~REGARD_MAX_DECEL)
                decel = min(decel, float(self.sim.vehicle.getEmergencyDecel(vid)))
            self.sim.vehicle.slowDown(vid, 0.0, speed_mps / decel)
            if not tr.holding:  # a new brake (a held one is renewed every prediction)
                self.brake_starts.setdefault(vid, []).append(now)
            tr.holding = True
        elif tr.holding:
            self.sim.vehicle.setSpeed(vid, 0.0)

    def _may_drive_on(self, vid: str, tr: _Track, speed_mps: float, now: float) -> bool:
        """With ``brake_until_clear_s`` set: whether the crossing traffic at the junction ahead lets a held vehicle
        go (``conflict_clear`` on the conflict sensor's foes, sim/conflict.py: the crossing points of the
        junction's connections, worked out from the lane shapes), or it has waited CLEAR_HOLD_MAX_S since its
        warning cleared. (SUMO's own ``vehicle.getJunctionFoes`` crashes the process at
        unregulated junctions: sim/conflict.py says why it is not used.)"""
        margin = self.cfg.brake_until_clear_s
        if now - tr.clear_since >= CLEAR_HOLD_MAX_S - 1e-9:
            return True
        if self._clear_map is None:  # the frame loop's own when the model senses conflicts, else one of ours
            from risk_plugin.sim.conflict import ConflictMap

            self._clear_map = self.frames.conflicts or ConflictMap(self.sim)
        ego_d, ego_x, _, foes = self._clear_map.foes_ahead(vid)
        return not foes or conflict_clear(foes, ego_dist_m=ego_d, ego_exit_m=ego_x, ego_speed_mps=speed_mps,
                                          ego_accel_mps2=float(self.sim.vehicle.getAccel(vid)), margin_s=margin)

    def _read_baselines(self, vid: str, state: VehicleState, states: list[VehicleState]) -> dict[str, float]:
        """Each baseline's raw measure of the vehicle now (SUMO's SSM device, the 2-D TTC: plugin/baselines.py)."""
        from risk_plugin.plugin.baselines import BASELINES

        return {name: BASELINES[name].read(self.sim, vid, state, states) for name in self.cfg.baselines}

    def _warn(self, ready: list[str], estimates: list[Any], readings_of: dict[str, dict[str, float]]) -> np.ndarray:
        """The warning head's score of this prediction of each vehicle, each from its earlier ones
        (model/warning.py), scored in one batch."""
        from risk_plugin.model.warning import HISTORY, MEASURES, base_row, row_features
        from risk_plugin.sim.frames import pressing

        rows = []
        for vid, est in zip(ready, estimates, strict=True):
            track = self.tracks[vid]
            readings = readings_of[vid]
            sensed = pressing(self._warning.columns, track.frames[-1][2][self._warn_sensor_index])
            base = base_row(est.p_mean, est.p_q05, est.p_q95, est.p_std, [readings[m] for m, _ in MEASURES], sensed)
            rows.append(row_features(track.warn_history, base))
            track.warn_history = [*track.warn_history[-(HISTORY - 2):], base] if HISTORY > 1 else []
        return self._warning.score(np.stack(rows))

    def _log_baselines(self, now: float, vid: str, readings: dict[str, float]) -> bool:
        """The baselines' readings, each logged as a method of its own with its raw measure; whether
        SUMO's TTC warns."""
        from risk_plugin.plugin.baselines import BASELINES, baseline_threshold

        ttc_flag = False
        for name, value in readings.items():
            b = BASELINES[name]
            threshold = baseline_threshold(name, ttc_threshold_s=self.cfg.ttc_threshold_s)
            flagged = b.warns(value, threshold)
            if name == "ttc":  # the encoding report.ttc_encoded reads TTC thresholds back from
                ttc = value if math.isfinite(value) else math.inf
                score = float(min(max(1.0 - ttc / (2 * threshold), 0.0), 1.0)) if math.isfinite(ttc) else 0.0
                ttc_flag = flagged
            else:
                score = b.risk_score(value, threshold)
            self.log.append(time_s=now, vehicle_id=vid, method=name, p_mean=score, p_std=0.0, p_q05=score,
                            p_q95=score, mode="certain", flagged=flagged, n_samples=0, latency_ms=0.0,
                            measure=float(value))
        return ttc_flag

    def close(self) -> None:
        """Stop tracking everyone; the ground truth gathered so far stays in ``collisions``."""
        for vid in list(self.tracks):
            self.tracks.pop(vid)
            self._note_collision(vid, self.frames.remove(vid))
