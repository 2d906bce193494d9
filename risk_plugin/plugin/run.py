"""``risk-plugin run``: the plugin on a user's .sumocfg or on a built-in scenario.

Everything that can be refused is refused before SUMO starts (model files, camera/rig mismatch,
log path, equip options) or as SUMO starts (a config SUMO rejects); a failure mid-run closes SUMO
and still writes the risk log gathered so far.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from risk_plugin.errors import FieldError, UserError
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import RiskPlugin
from risk_plugin.plugin.risklog import RiskLog, read_log, score_log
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

    def __post_init__(self) -> None:
        if (self.sumocfg is None) == (self.scenario is None):
            raise FieldError("RunConfig", "sumocfg", "give a .sumocfg ({sumocfg}) or {scenario}, not both and not neither",
                             also=("scenario",))
        if self.end_s is not None and not self.end_s > 0:
            raise FieldError("RunConfig", "end_s", f"must be > 0 s, got {self.end_s}")
        if not (isinstance(self.scale, int | float) and math.isfinite(self.scale) and self.scale > 0):
            raise FieldError("RunConfig", "scale", f"must be a finite number > 0, got {self.scale}")
        if self.log is not None and Path(self.log).suffix not in (".parquet", ".csv"):
            raise FieldError("RunConfig", "log", f"must end in .parquet or .csv, got {self.log}")


def load_model_for_run(model_dir: str | None, cameras: tuple[str, ...] | None) -> tuple[Any, dict[str, Any]]:
    from risk_plugin.model.checkpoint import check_compatible, load
    from risk_plugin.model.shipped import resolve_model_dir

    model, meta = load(resolve_model_dir(model_dir))
    if cameras is not None:
        check_compatible(meta, cameras=tuple(cameras))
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
        bridge: Any = None, on_frame: Any = None) -> RunResult:
    """Run the plugin to the end (``end_s``, the scenario's end, or no vehicles left)."""
    import tempfile

    from risk_plugin.sim.episode import scenario_action
    from risk_plugin.sim.frames import RecordConfig, open_bridge
    from risk_plugin.sim.scenarios import EGO_ID, ScenarioDriver, default_net_file, sample_params
    from risk_plugin.sim.session import SessionConfig, SumoSession

    if model is None:
        model, model_meta = load_model_for_run(config.model, config.cameras)
    assert model_meta is not None
    pc = config.plugin
    tmpdir = tempfile.TemporaryDirectory(prefix="risk-plugin-run-")
    extra: tuple[str, ...] = ()
    if pc.ttc_baseline:  # SUMO's SSM output goes where asked, else into the temporary folder
        ssm_file = config.ssm_file or str(Path(tmpdir.name) / "ssm.xml")
        extra = (*SSM_ARGS, "--device.ssm.file", ssm_file)
    if config.scale != 1.0:
        extra = (*extra, "--scale", repr(float(config.scale)))
    driver = None
    equip = config.equip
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
        from risk_plugin.sim.sumocfg import read_sumocfg

        net = read_sumocfg(config.sumocfg).net_file
        session_cfg = SessionConfig(sumocfg=config.sumocfg, step_length_s=config.step_length_s, seed=config.seed,
                                    backend="traci" if config.gui else "libsumo", gui=config.gui,
                                    extra_args=extra)
        if equip.empty:
            raise UserError("nothing to equip: give --equip-ids, --equip-vtype or --equip-probability")
        end_s = config.end_s
    rec = RecordConfig(cameras=tuple(model.config.cameras), image_size=int(model.config.image_size))
    own_bridge = bridge is None
    if own_bridge:
        bridge = open_bridge(net, rec)
    log_path = Path(config.log) if config.log else None
    log_path_eff = log_path if log_path is not None else Path(tmpdir.name) / "risk.parquet"
    log = RiskLog(log_path_eff)
    plugin = None
    t_wall = time.perf_counter()
    clock = [0.0]  # simulated seconds so far, also when the loop fails
    error: BaseException | None = None
    try:
        with SumoSession(session_cfg) as session:
            sim = session.sim
            dt = session.step_length_s
            frame_every_steps(dt)
            action_fn = scenario_action(driver) if driver is not None else None
            kwargs: dict[str, Any] = {"action_fn": action_fn} if action_fn is not None else {}
            if on_frame is not None:
                kwargs["on_frame"] = on_frame
            plugin = RiskPlugin(sim, model=model, model_meta=model_meta, bridge=bridge, config=pc, equip=equip,
                                log=log, step_length_s=dt, **kwargs)
            # libsumo keeps listeners across simulations in one process: always remove ours.
            listener_id = sim.addStepListener(plugin)
            try:
                _loop(session, driver, end_s, clock, plugin)
            finally:
                sim.removeStepListener(listener_id)
    except BaseException as exc:  # keep the log of what ran, then report
        error = exc
    finally:
        if own_bridge:
            bridge.close()
        if plugin is not None:
            plugin.close()  # the ground truth of vehicles still driving joins the collisions
        collisions = plugin.collisions if plugin is not None else {}
        written = log.close(collisions)
    wall = time.perf_counter() - t_wall
    sim_s = clock[0]
    if error is not None:
        if isinstance(error, UserError | KeyboardInterrupt):
            raise error
        kept = f"the risk log so far is in {written}" if log_path else "no --log was asked for"
        raise UserError(f"run failed at t={sim_s:.2f} s ({type(error).__name__}: {error}); {kept}") from error
    scores = [s.as_dict() for s in score_log(read_log(written), eval_interval_s=0.05 * pc.every)]
    result = RunResult(log_path=log_path, simulated_s=sim_s, wall_s=wall,
                       evaluations=plugin.evaluations if plugin else 0,
                       equipped=len(set(read_log(written).column("vehicle_id").to_pylist())),
                       collisions=dict(collisions), scores=scores,
                       extra={"brakes": dict(plugin.brakes) if plugin else {},
                              "first_flag": _first_flags(written)})
    tmpdir.cleanup()
    return result


def _loop(session: Any, driver: Any, end_s: float | None, clock: list[float], plugin: RiskPlugin) -> None:
    """Step SUMO to the end, keeping ``clock[0]`` at the simulated seconds.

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


def _first_flags(log_path: Path) -> dict[str, float]:
    t = read_log(log_path)
    d = {c: t.column(c).to_pylist() for c in ("time_s", "vehicle_id", "method", "flagged")}
    out: dict[str, float] = {}
    for time_s, vid, method, flagged in zip(d["time_s"], d["vehicle_id"], d["method"], d["flagged"], strict=True):
        if method == "dpm" and flagged and vid not in out:
            out[vid] = float(time_s)
    return out
