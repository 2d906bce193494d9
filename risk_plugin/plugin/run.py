"""``risk-plugin run``: the plugin on a user's .sumocfg or on a built-in scenario.

Everything that can be refused is refused before SUMO starts (output paths, a log another run is
writing, model files, camera/rig mismatch, equip options, an ``--equip-vtype`` the sumocfg does not
declare) or as SUMO starts (a config SUMO rejects); a failure mid-run (a full disk included), Ctrl-C
or SIGTERM closes SUMO and still writes the risk log gathered so far, or leaves its rows readable in
the log's parts when even that cannot be written. An equip rule that matched no vehicle is a warning
of the result (``warnings``).
"""
from __future__ import annotations

import gzip
import math
import re
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from risk_plugin.errors import FieldError, UserError
from risk_plugin.plugin.config import PluginConfig, resolve_for_model, served_state_index
from risk_plugin.plugin.listener import RiskPlugin
from risk_plugin.plugin.risklog import RiskLog, parts_dir, read_log, score_log
from risk_plugin.sim.equip import EquipPolicy
from risk_plugin.sim.frames import frame_every_steps

SSM_ARGS = ("--device.ssm.probability", "1", "--device.ssm.measures", "TTC DRAC PET",
            "--device.ssm.range", "60", "--device.ssm.thresholds", "4.0 3.0 2.0")


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    sumocfg: str | None = None
    scenario: str | None = None
    delay_s: float = 1.0
    seed: int = 0
    model: str | None = None  # a directory with model.safetensors + model.json; None: the shipped model
    cameras: tuple[str, ...] | None = None  # the rig; must match the model's when given
    end_s: float | None = None
    step_length_s: float | None = 0.05  # None keeps the sumocfg's own (must divide 0.05 s)
    log: str | None = None
    gui: bool = False
    plugin: PluginConfig = field(default_factory=PluginConfig)
    equip: EquipPolicy = field(default_factory=EquipPolicy)
    ssm_file: str | None = None
    scale: float = 1.0  # SUMO's --scale: the demand of the sumocfg's routes times this
    # torch threads while the run lasts. One: the model's batches are small, a second thread buys
    # nothing alone and halves the speed as soon as anything else runs (a second run, a sweep worker)
    torch_threads: int = 1
    # draw the cameras in a second process (render/worker.py: the same pixels) while this one steps SUMO,
    # reads the sensors and runs the model; False: in this process. None: a worker when predictions
    # are not every frame (PluginConfig.every > 1, as the traffic model serves): then the windows'
    # frames are drawn while SUMO steps on (bench step: 1.8x with 16 equipped); at every frame each
    # picture is needed at once and a worker only costs its messages
    render_worker: bool | None = None

    @property
    def uses_render_worker(self) -> bool:
        """Whether the run draws in a render worker (``render_worker``, or its default)."""
        return self.render_worker if self.render_worker is not None else self.plugin.every > 1

    def __post_init__(self) -> None:
        if (self.sumocfg is None) == (self.scenario is None):
            raise FieldError("RunConfig", "sumocfg", "give a .sumocfg ({sumocfg}) or {scenario}, not both and not neither",
                             also=("scenario",))
        if self.end_s is not None and not self.end_s > 0:
            raise FieldError("RunConfig", "end_s", f"must be > 0 s, got {self.end_s}")
        if not (isinstance(self.scale, int | float) and math.isfinite(self.scale) and self.scale > 0):
            raise FieldError("RunConfig", "scale", f"must be a finite number > 0, got {self.scale}")
        if self.scenario is not None and self.scale != 1.0:  # SUMO scales loaded demand, not TraCI's vehicles
            raise FieldError("RunConfig", "scale", "scales a .sumocfg's demand; {scenario} adds its vehicles itself",
                             also=("scenario",))
        if self.render_worker not in (None, True, False):
            raise FieldError("RunConfig", "render_worker", f"must be True, False or None (auto), got {self.render_worker!r}")
        if not (isinstance(self.torch_threads, int) and self.torch_threads >= 1):
            raise FieldError("RunConfig", "torch_threads", f"must be an integer >= 1, got {self.torch_threads!r}")
        if self.log is not None and Path(self.log).suffix not in (".parquet", ".csv"):
            raise FieldError("RunConfig", "log", f"must end in .parquet or .csv, got {self.log}")


def load_model_for_run(model_dir: str | None, cameras: tuple[str, ...] | None) -> tuple[Any, dict[str, Any]]:
    from risk_plugin.model.checkpoint import check_compatible, load
    from risk_plugin.model.shipped import resolve_model_dir

    model, meta = load(resolve_model_dir(model_dir))
    if cameras is not None:
        check_compatible(meta, cameras=tuple(cameras))
    resolve_for_model(PluginConfig(), meta)  # a bad serving block is refused here, before SUMO starts
    served_state_index(meta, tuple(model.config.cameras))  # and state columns the plugin cannot sense
    model.eval()
    return model, meta


@dataclass
class RunResult:
    log_path: Path | None
    simulated_s: float
    wall_s: float
    evaluations: int
    equipped: int
    collisions: dict[str, float]
    scores: list[dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {
            "log": str(self.log_path) if self.log_path else None,
            "simulated_s": round(self.simulated_s, 3), "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(self.simulated_s / self.wall_s, 3) if self.wall_s > 0 else None,
            "evaluations": self.evaluations, "equipped_vehicles": self.equipped,
            "collisions": self.collisions, "scores": self.scores, **self.extra,
        }


def run(config: RunConfig, *, model: Any = None, model_meta: dict[str, Any] | None = None,
        bridge: Any = None, on_frame: Any = None, progress: bool = False, feature_sink: Any = None) -> RunResult:
    """Run the plugin to the end (``end_s``, the scenario's end, or no vehicles left); ``progress``:
    a bar on stderr (:class:`RunProgress`); ``feature_sink``: given every prediction's fused features
    (:data:`~risk_plugin.plugin.listener.FeatureSink`, what ``traffic-eval --features`` keeps)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _run(config, model=model, model_meta=model_meta, bridge=bridge, on_frame=on_frame, progress=progress,
                    feature_sink=feature_sink)
    finally:
        torch.set_num_threads(threads)


class RunProgress:
    """A tqdm bar on stderr: simulated seconds against the end (with the ETA tqdm draws from them), the
    realtime factor, equipped vehicles and vehicles flagged so far; redrawn once per simulated second."""

    def __init__(self, end_s: float | None, watch: Any) -> None:
        import sys

        from tqdm import tqdm

        self.bar = tqdm(total=end_s, unit="sim s", file=sys.stderr, dynamic_ncols=True, desc="run",
                        bar_format="{desc}: {n:.0f}/{total:.0f} sim s |{bar}| {elapsed}<{remaining}{postfix}"
                        if end_s else "{desc}: {n:.0f} sim s, {elapsed}{postfix}")
        self.watch = watch
        self.shown_s = 0.0
        self.t0 = time.perf_counter()

    def update(self, sim_s: float, plugin: Any) -> None:
        if sim_s - self.shown_s < 1.0 - 1e-9:
            return
        self.bar.update(sim_s - self.shown_s)
        self.shown_s = sim_s
        wall = time.perf_counter() - self.t0
        self.bar.set_postfix_str(f"RTF {sim_s / wall:.2f}, {self.watch.equipped} equipped, "
                                 f"{len(plugin.flagged_ids)} flagged" if wall > 0 else "", refresh=True)

    def close(self) -> None:
        self.bar.close()


def _run(config: RunConfig, *, model: Any, model_meta: dict[str, Any] | None, bridge: Any, on_frame: Any,
         progress: bool, feature_sink: Any = None) -> RunResult:
    import tempfile

    from risk_plugin.sim.contacts import collision_times
    from risk_plugin.sim.episode import scenario_action
    from risk_plugin.sim.frames import RecordConfig, open_bridge
    from risk_plugin.sim.scenarios import EGO_ID, ScenarioDriver, default_net_file, sample_params
    from risk_plugin.sim.session import SessionConfig, SumoSession

    check_outputs(config)
    pc = config.plugin
    equip = config.equip
    if config.sumocfg is not None:
        from risk_plugin.sim.sumocfg import read_sumocfg

        net = read_sumocfg(config.sumocfg).net_file
        if equip.empty:
            raise UserError("nothing to equip: give --equip-ids, --equip-vtype or --equip-probability")
        if equip.vtype is not None:
            check_equip_vtype(config.sumocfg, equip.vtype)
    tmpdir = tempfile.TemporaryDirectory(prefix="risk-plugin-run-")
    log_path = Path(config.log) if config.log else None
    log_path_eff = log_path if log_path is not None else Path(tmpdir.name) / "risk.parquet"
    log = RiskLog(log_path_eff)  # takes the log's lock: a second run on this path stops here
    try:
        if model is None:
            model, model_meta = load_model_for_run(config.model, config.cameras)
        assert model_meta is not None
        extra: tuple[str, ...] = ()
        if pc.ttc_baseline:  # SUMO's SSM output goes where asked, else into the temporary folder
            ssm_file = config.ssm_file or str(Path(tmpdir.name) / "ssm.xml")
            extra = (*SSM_ARGS, "--device.ssm.file", ssm_file)
        if config.scale != 1.0:
            extra = (*extra, "--scale", repr(float(config.scale)))
        driver = None
        if config.scenario is not None:
            params = sample_params(config.scenario, delay_s=config.delay_s, seed=config.seed)
            driver = ScenarioDriver(params)
            net = default_net_file()
            session_cfg = SessionConfig(net_file=str(net), step_length_s=0.05, seed=config.seed,
                                        backend="traci" if config.gui else "libsumo", gui=config.gui,
                                        extra_args=extra)
            if equip.empty:
                equip = EquipPolicy(ids=(EGO_ID,))
            end_s = config.end_s if config.end_s is not None else params.max_duration_s
        else:
            session_cfg = SessionConfig(sumocfg=config.sumocfg, step_length_s=config.step_length_s, seed=config.seed,
                                        backend="traci" if config.gui else "libsumo", gui=config.gui,
                                        extra_args=extra)
            end_s = config.end_s
        rec = RecordConfig(cameras=tuple(model.config.cameras), image_size=int(model.config.image_size))
        own_bridge = bridge is None
        if own_bridge:
            bridge = open_bridge(net, rec, worker=config.uses_render_worker)
    except BaseException:
        log.abandon()  # refused before SUMO started: no log written, an older one stays
        raise
    watch = EquipWatch(equip)
    plugin = None
    t_wall = time.perf_counter()
    clock = [0.0]  # simulated seconds so far, also when the loop fails
    error: BaseException | None = None
    written: Path | None = None
    try:
        with SumoSession(session_cfg) as session:
            sim = session.sim
            dt = session.step_length_s
            frame_every_steps(dt)
            action_fn = scenario_action(driver) if driver is not None else None
            kwargs: dict[str, Any] = {"action_fn": action_fn} if action_fn is not None else {}
            if on_frame is not None:
                kwargs["on_frame"] = on_frame
            if feature_sink is not None:
                kwargs["feature_sink"] = feature_sink
            plugin = RiskPlugin(sim, model=model, model_meta=model_meta, bridge=bridge, config=pc,
                                equip=watch,  # type: ignore[arg-type]  # an EquipPolicy that counts
                                log=log, step_length_s=dt, net_file=str(net), **kwargs)
            # libsumo keeps listeners across simulations in one process: always remove ours.
            listener_id = sim.addStepListener(plugin)
            bar = RunProgress(end_s, watch) if progress else None
            try:
                _loop(session, driver, end_s, clock, plugin, log, bar)
            finally:
                sim.removeStepListener(listener_id)
                if bar is not None:
                    bar.close()
    except BaseException as exc:  # keep the log of what ran, then report
        error = exc
    finally:
        try:
            if own_bridge:
                bridge.close()
        finally:
            if plugin is not None:
                plugin.close()  # the ground truth of vehicles still driving joins the collisions
            collisions = plugin.collisions if plugin is not None else {}
            contacts = [e.as_dict() for events in plugin.contact_events.values() for e in events] \
                if plugin is not None else []
            contacts.sort(key=lambda e: (e["time_s"], e["vehicle_id"], e["source"]))
            truths = collision_times(contacts)
            truths["sumo"] = dict(plugin.sumo_collisions) if plugin is not None else {}  # also an unplaced report
            if plugin is None:  # SUMO refused to start: nothing ran, nothing to log
                log.abandon()
            else:
                try:
                    written = log.close(collisions, truths=truths)
                except UserError as exc:  # the disk is full: the rows written before stay in the parts
                    if error is None:
                        error = exc
    wall = time.perf_counter() - t_wall
    sim_s = clock[0]
    if error is not None:
        if isinstance(error, UserError | KeyboardInterrupt):
            raise error
        if not log_path:
            kept = "no --log was asked for"
        elif written is not None:
            kept = f"the risk log so far is in {written}"
        else:
            kept = f"the risk log so far is in {parts_dir(log_path)} (read_log reads it)"
        raise UserError(f"run failed at t={sim_s:.2f} s ({type(error).__name__}: {error}); {kept}") from error
    assert written is not None
    scores = [s.as_dict() for s in score_log(read_log(written), eval_interval_s=0.05 * pc.every)]
    equipped = len(set(read_log(written).column("vehicle_id").to_pylist()))
    result = RunResult(log_path=log_path, simulated_s=sim_s, wall_s=wall,
                       evaluations=plugin.evaluations if plugin else 0,
                       equipped=equipped,
                       collisions=dict(collisions), scores=scores,
                       extra={"brakes": dict(plugin.brakes) if plugin else {},
                              "brake_starts": {v: list(ts) for v, ts in plugin.brake_starts.items()} if plugin else {},
                              "sumo_collisions": dict(plugin.sumo_collisions) if plugin else {},
                              "rule_collisions": truths["rule"], "contacts": contacts,
                              "first_flag": _first_flags(written),
                              "warnings": watch.warnings(evaluated=equipped) + (plugin.warnings if plugin else [])})
    tmpdir.cleanup()
    return result


def check_outputs(config: RunConfig) -> None:
    """Refuse, before any work, an output that cannot be written (a read-only folder, a file where
    a folder should be, a folder at the path)."""
    from risk_plugin.files import check_output_file

    if config.log is not None:
        check_output_file(config.log, what="--log")
    if config.ssm_file is not None:
        check_output_file(config.ssm_file, what="--ssm-file")


# Types SUMO defines itself: a vehicle that names no type is a DEFAULT_VEHTYPE.
SUMO_DEFAULT_VTYPES = ("DEFAULT_VEHTYPE", "DEFAULT_PEDTYPE", "DEFAULT_BIKETYPE", "DEFAULT_CONTAINERTYPE",
                       "DEFAULT_TAXITYPE", "DEFAULT_RAILTYPE")


def sumocfg_vtypes(sumocfg: str | Path) -> tuple[set[str], dict[str, set[str]]] | None:
    """The vType ids and the vTypeDistributions (id → member vType ids) that the route and
    additional files of ``sumocfg`` declare; None when one of them cannot be read (SUMO then says
    what is wrong with it as it starts)."""
    from risk_plugin.sim.sumocfg import cfg_value

    cfg = Path(sumocfg).resolve()
    root = ET.parse(cfg).getroot()
    types: set[str] = set()
    dists: dict[str, set[str]] = {}
    for option_name in ("route-files", "additional-files"):
        for name in re.split(r"[,\s]+", cfg_value(root, option_name) or ""):
            if not name:
                continue
            f = cfg.parent / name
            if not f.is_file():
                return None
            try:
                with (gzip.open(f, "rb") if f.suffix == ".gz" else open(f, "rb")) as fh:
                    inside: list[str] = []
                    for event, el in ET.iterparse(fh, events=("start", "end")):
                        tag = el.tag
                        if event == "start":
                            if tag == "vTypeDistribution" and el.get("id"):
                                inside.append(el.get("id", ""))
                                members = dists.setdefault(inside[-1], set())
                                members.update(t for t in re.split(r"[,\s]+", el.get("vTypes") or "") if t)
                            elif tag == "vType" and el.get("id"):
                                types.add(el.get("id", ""))
                                if inside:
                                    dists[inside[-1]].add(el.get("id", ""))
                        else:
                            if tag == "vTypeDistribution" and inside:
                                inside.pop()
                            if tag != "vType":
                                el.clear()  # route files can be large: keep memory flat
            except (ET.ParseError, OSError, EOFError):
                return None
    return types, dists


def check_equip_vtype(sumocfg: str | Path, vtype: str) -> None:
    """Refuse an ``--equip-vtype`` no vehicle of ``sumocfg`` can have: SUMO gives every vehicle one
    vType (a vTypeDistribution's vehicle one of its members), and equipment goes by it."""
    found = sumocfg_vtypes(sumocfg)
    if found is None or vtype in SUMO_DEFAULT_VTYPES:
        return
    types, dists = found
    if vtype in dists and vtype not in types:
        members = ", ".join(sorted(dists[vtype])) or "none"
        raise UserError(f"--equip-vtype {vtype} is a vTypeDistribution of {sumocfg}: SUMO gives each of its "
                        f"vehicles one of its vTypes ({members}) and equipment goes by that type; name one of them")
    if vtype not in types:
        shown = sorted(types)
        listed = ", ".join(shown[:12]) + (f" and {len(shown) - 12} more" if len(shown) > 12 else "")
        declared = f"declare {listed}" if shown else "declare no vType"
        raise UserError(f"--equip-vtype {vtype} is not a vType of {sumocfg}: its route and additional files "
                        f"{declared} (and SUMO's own DEFAULT_VEHTYPE for vehicles that name none)")


class EquipWatch:
    """An :class:`EquipPolicy` that also counts what each of its rules matched, for the warnings
    about a rule that equipped nobody. Counters only (the listed ids at most): flat over hours."""

    def __init__(self, policy: EquipPolicy) -> None:
        self.policy = policy
        self.max_equipped = policy.max_equipped
        self.empty = policy.empty
        self.considered = 0  # vehicles asked about (departures, and those driving when attached)
        self.equipped = 0
        self.ids_seen: set[str] = set()
        self.by_vtype = 0
        self.by_probability = 0
        self.needs_vclass = policy.needs_vclass
        self.other_class: dict[str, int] = {}  # vClass -> departures the class filter left unequipped
        # the probability rule alone (ids and vtype always equip): which vehicles it would equip
        self._by_chance = EquipPolicy(probability=policy.probability, seed=policy.seed, vclasses=policy.vclasses)

    def equips(self, vehicle_id: str, type_id: str, vclass: str | None = None) -> bool:
        p = self.policy
        self.considered += 1
        if vehicle_id in p.ids:
            self.ids_seen.add(vehicle_id)
        if p.vtype is not None and type_id == p.vtype:
            self.by_vtype += 1
        if p.probability > 0 and self._by_chance.equips(vehicle_id, type_id, vclass):
            self.by_probability += 1
        if vclass is not None and p.vclasses is not None and vclass not in p.vclasses:
            self.other_class[vclass] = self.other_class.get(vclass, 0) + 1
        hit = p.equips(vehicle_id, type_id, vclass)
        self.equipped += hit
        return hit

    def warnings(self, *, evaluated: int) -> list[str]:
        """One line per rule that matched no vehicle (``evaluated``: vehicles with a risk in the log)."""
        p, out = self.policy, []
        capped = " (or the cap on equipped vehicles was reached)" if p.max_equipped is not None else ""
        missing = [v for v in p.ids if v not in self.ids_seen]
        if missing:
            shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
            out.append(f"--equip-ids: {len(missing)} of {len(p.ids)} listed vehicles never departed before "
                       f"the run ended{capped}: {shown}")
        if p.vtype is not None and self.by_vtype == 0:
            out.append(f"--equip-vtype {p.vtype}: no vehicle of this type departed before the run ended{capped}")
        if p.probability > 0 and self.by_probability == 0:
            out.append(f"--equip-probability {p.probability:g} equipped none of the {self.considered} vehicles "
                       f"that departed{capped}")
        if p.probability > 0 and self.other_class:
            left = ", ".join(f"{n} {c}" for c, n in sorted(self.other_class.items(), key=lambda kv: -kv[1]))
            out.append(f"--equip-probability left {left} unequipped: it draws from {', '.join(p.vclasses or ())} "
                       "only (--equip-vclass; by default the classes the model was trained on; all equips every class)")
        if not out and evaluated == 0:
            out.append(f"no vehicle got a risk: the {self.equipped} equipped vehicles all left before the "
                       "model had 5 frames of them" if self.equipped else "no vehicle was equipped")
        return out


def _loop(session: Any, driver: Any, end_s: float | None, clock: list[float], plugin: RiskPlugin,
          log: RiskLog, bar: RunProgress | None = None) -> None:
    """Step SUMO to the end, keeping ``clock[0]`` at the simulated seconds and the log's rows on
    disk within its flush time.

    A built-in scenario ends when its outcome is known: 1 s after the ego's collision, or once the
    ego is 30 m past the junction centre (nothing can hit it any more), or when it leaves.
    """
    from risk_plugin.sim.scenarios import EGO_ID, JUNCTION_XY

    sim, dt = session.sim, session.step_length_s
    if driver is not None:
        driver.setup(sim)
    t0 = session.time_s
    while True:
        t = session.time_s
        clock[0] = t - t0
        if bar is not None:
            bar.update(clock[0], plugin)
        if end_s is not None and t - t0 >= end_s - 1e-9:
            break
        if driver is not None:
            if t > 0 and EGO_ID not in sim.vehicle.getIDList():
                break
            hit = plugin.collisions.get(EGO_ID)
            if hit is not None and t >= hit + 1.0:
                break
            if hit is None and t > 0 and sim.vehicle.getPosition(EGO_ID)[0] > JUNCTION_XY[0] + 30.0:
                break
            driver.before_step(sim, t + dt)
        elif sim.simulation.getMinExpectedNumber() <= 0:
            break
        session.step()
        log.poll()


def _first_flags(log_path: Path) -> dict[str, float]:
    t = read_log(log_path)
    d = {c: t.column(c).to_pylist() for c in ("time_s", "vehicle_id", "method", "flagged")}
    out: dict[str, float] = {}
    for time_s, vid, method, flagged in zip(d["time_s"], d["vehicle_id"], d["method"], d["flagged"], strict=True):
        if method == "dpm" and flagged and vid not in out:
            out[vid] = float(time_s)
    return out
