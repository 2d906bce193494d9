"""``risk-plugin sweep``: closed-loop runs on Ray, resumable, of two kinds of grid.

* :class:`SweepConfig`: the built-in scenarios × delays × seeds (``make demo``);
* :class:`TrafficSweepConfig`: the user's own ``.sumocfg`` files × seeds × demand scales (SUMO's
  ``--scale``) × equipped shares × flag thresholds.

Every grid point runs under the reaction variants: no reaction (``none``), braking on the DPM's
confident flag (``dpm``), braking on SUMO's TTC warning (``ttc``).  One JSON line per finished run
is appended (and fsync'ed) to ``OUT/runs.jsonl``, so a killed sweep loses only the runs in flight
and a rerun into the same folder does only what is missing; a line cut by a kill is dropped (that
run is redone) and a key is never written twice.  ``OUT/sweep.json`` holds the resolved config: a
folder refuses a sweep with another one.  One process at a time writes into a folder (a lock on
it, released by the kernel when that process dies, however it dies).

In a traffic sweep the flag threshold changes nothing in a ``none`` or ``ttc`` run (no reaction
reads the DPM's flag), so those run once per (sumocfg, scale, equipped share, seed) and their rows
carry the DPM's scores at every swept threshold, recomputed from the run's risk log
(``dpm_by_threshold``); a ``dpm`` run is one per threshold.  The results table and the figures are
in :mod:`risk_plugin.judge.report`; the scenario sweep's table in :mod:`risk_plugin.judge.sweep_tables`.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

from risk_plugin.config import to_dict
from risk_plugin.errors import FieldError, UserError
from risk_plugin.files import atomic_write_text
from risk_plugin.plugin.config import PluginConfig
from risk_plugin.sim.equip import TRAINED_VCLASSES, EquipPolicy, checked_vclasses
from risk_plugin.sim.scenarios import SCENARIOS

VARIANTS = ("none", "dpm", "ttc")
FRAME_PERIOD_S = 0.05  # the plugin's 20 Hz frames: a log's rows are every*0.05 s apart


def variant_plugin(base: PluginConfig, variant: str, **changes: Any) -> PluginConfig:
    """The plugin config of one reaction variant (colours off: nobody watches a sweep)."""
    return replace(base, react="none" if variant == "none" else "brake",
                   react_source="ttc" if variant == "ttc" else "dpm", color_by_risk=False, **changes)


def _check_variants(owner: str, variants: tuple[str, ...], plugin: PluginConfig) -> None:
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise FieldError(owner, "variants", (f"has unknown sweep variant(s) {bad}" if bad else
                                             "must name at least one sweep variant")
                         + f"; choose from {', '.join(VARIANTS)}")
    if "ttc" in variants and not plugin.ttc_baseline:
        raise FieldError(owner, "variants", "names ttc, which brakes on SUMO's TTC warning: it needs the TTC "
                                            "baseline (the SSM device)")


# -- the built-in scenarios ---------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    scenarios: tuple[str, ...] = SCENARIOS
    delays_s: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
    seeds: tuple[int, ...] = (0,)
    model: str | None = None
    plugin: PluginConfig = field(default_factory=PluginConfig)
    variants: tuple[str, ...] = VARIANTS

    def __post_init__(self) -> None:
        if self.plugin.flag_threshold is None:  # resolved here, so the sweep's saved config names it
            object.__setattr__(self, "plugin", replace(self.plugin, flag_threshold=_model_threshold(self.model)))
        if not self.scenarios:
            raise FieldError("SweepConfig", "scenarios", "must name at least one scenario")
        for s in self.scenarios:
            if s not in SCENARIOS:
                raise FieldError("SweepConfig", "scenarios",
                                 f"names an unknown scenario {s!r}; choose from {', '.join(SCENARIOS)}")
        if not self.delays_s:
            raise FieldError("SweepConfig", "delays_s", "must name at least one delay")
        for d in self.delays_s:
            if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
                raise FieldError("SweepConfig", "delays_s", f"must be finite numbers of seconds >= 0, got {d}")
        if not self.seeds:
            raise FieldError("SweepConfig", "seeds", "must name at least one seed")
        _check_variants("SweepConfig", self.variants, self.plugin)

    def grid(self) -> list[dict[str, Any]]:
        return [{"scenario": s, "delay_s": float(d), "seed": int(seed), "variant": v}
                for s in self.scenarios for d in self.delays_s for seed in self.seeds for v in self.variants]


def run_key(point: dict[str, Any]) -> str:
    return f"{point['scenario']}|{point['delay_s']:.3f}|{point['seed']}|{point['variant']}"


def run_point(point: dict[str, Any], config: SweepConfig, log_dir: str | None = None) -> dict[str, Any]:
    """One closed-loop run (in whatever process calls it: one libsumo per process)."""
    from risk_plugin.plugin.run import RunConfig, run

    v = point["variant"]
    plugin = variant_plugin(config.plugin, v, seed=point["seed"])
    log = None
    if log_dir is not None:
        log = str(Path(log_dir) / f"{point['scenario']}_d{point['delay_s']:.2f}_s{point['seed']}_{v}.parquet")
    result = run(RunConfig(scenario=point["scenario"], delay_s=point["delay_s"], seed=point["seed"],
                           model=config.model, plugin=plugin, log=log))
    return {**point, "collided": "ego" in result.collisions, "collision_time_s": result.collisions.get("ego"),
            "braked": bool(result.extra.get("brakes")), "brake_time_s": (result.extra.get("brakes") or {}).get("ego"),
            "first_flag_time_s": result.extra.get("first_flag", {}).get("ego"),
            "realtime_factor": result.summary()["realtime_factor"], "log": log}


# -- the user's sumocfgs ------------------------------------------------------------------------
def _model_threshold(model: str | None) -> float:
    """The flag threshold ``model`` (a directory or name) asks to be served with."""
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.config import model_flag_threshold

    return model_flag_threshold(read_meta(resolve_model_dir(model)))


@dataclass(frozen=True, kw_only=True)
class TrafficSweepConfig:
    """A sweep over the user's ``.sumocfg`` files: every list is swept (a grid, no value twice).

    ``scales`` multiply the sumocfg's demand (SUMO's ``--scale``); ``equip_probabilities`` are the
    shares of departing vehicles that carry the plugin (seeded per vehicle, the same vehicles in
    every variant); ``flag_thresholds`` are the DPM's flag threshold (``risk.flag``, and how long a
    ``dpm`` brake holds; None: the model's own operating point); ``end_s`` ends each run (None: when the sumocfg's traffic is over).
    ``plugin`` holds everything else (samples, reaction quantile, TTC threshold, ...); its own
    ``flag_threshold``, ``react``, ``react_source`` and ``seed`` are set per run.
    """

    sumocfgs: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    scales: tuple[float, ...] = (1.0,)
    equip_probabilities: tuple[float, ...] = (0.5,)
    flag_thresholds: tuple[float, ...] | None = None  # None: the model's own (model.json serving.flag_threshold)
    variants: tuple[str, ...] = VARIANTS
    end_s: float | None = None
    model: str | None = None
    plugin: PluginConfig = field(default_factory=PluginConfig)
    equip_vclasses: tuple[str, ...] | None = TRAINED_VCLASSES  # the classes equipped by chance (None: all)
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("equip_vclasses",)  # saved sweeps predate it

    def __post_init__(self) -> None:
        def bad(name: str, problem: str) -> FieldError:
            return FieldError("TrafficSweepConfig", name, problem)

        object.__setattr__(self, "equip_vclasses", checked_vclasses(self.equip_vclasses, owner="TrafficSweepConfig"))

        def number(x: Any) -> bool:
            return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

        if self.flag_thresholds is None:
            object.__setattr__(self, "flag_thresholds", (_model_threshold(self.model),))
        lists = {"sumocfgs": "sumocfg", "seeds": "seed", "scales": "demand scale",
                 "equip_probabilities": "equipped share", "flag_thresholds": "flag threshold", "variants": "variant"}
        for name, what in lists.items():
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, Sequence):
                raise bad(name, f"must be a list, got {value!r}")
            object.__setattr__(self, name, tuple(value))
            if not value:
                raise bad(name, f"must name at least one {what}")
            if len(set(value)) != len(value):
                twice = next(v for i, v in enumerate(value) if v in value[:i])
                raise bad(name, f"names {twice} twice")
        for s in self.sumocfgs:
            if not isinstance(s, str) or not s:
                raise bad("sumocfgs", f"must be paths, got {s!r}")
        for s in self.seeds:
            if not (isinstance(s, int) and not isinstance(s, bool) and s >= 0):
                raise bad("seeds", f"must be integers >= 0, got {s!r}")
        for name, ok, rule in (("scales", lambda x: x > 0, "finite numbers > 0"),
                               ("equip_probabilities", lambda x: 0 < x <= 1, "in (0, 1]"),
                               ("flag_thresholds", lambda x: 0 <= x <= 1, "in [0, 1]")):
            for x in getattr(self, name):
                if not (number(x) and ok(x)):
                    raise bad(name, f"must be {rule}, got {x!r}")
            object.__setattr__(self, name, tuple(float(x) for x in getattr(self, name)))
        if self.end_s is not None and not (number(self.end_s) and self.end_s > 0):
            raise bad("end_s", f"must be > 0 s, got {self.end_s}")
        _check_variants("TrafficSweepConfig", self.variants, self.plugin)

    def grid(self) -> list[dict[str, Any]]:
        """Every run: per (sumocfg, scale, share, seed) one ``none`` and one ``ttc`` run (the flag
        threshold cannot change them: ``flag_threshold`` None) and one ``dpm`` run per threshold."""
        out = []
        for s in self.sumocfgs:
            for scale in self.scales:
                for p in self.equip_probabilities:
                    for seed in self.seeds:
                        for v in self.variants:
                            for t in (self.flag_thresholds if v == "dpm" else (None,)):
                                out.append({"sumocfg": s, "scale": scale, "equip_probability": p,
                                            "flag_threshold": t, "seed": int(seed), "variant": v})
        return out

    def check_files(self) -> dict[str, str]:
        """Each sumocfg as given -> its absolute path; refuses, in one line, a missing or malformed
        sumocfg (or net file) and two names of one file."""
        from risk_plugin.sim.sumocfg import read_sumocfg

        paths: dict[str, str] = {}
        for s in self.sumocfgs:
            path = str(read_sumocfg(s).path)
            if path in paths.values():
                raise FieldError("TrafficSweepConfig", "sumocfgs", f"names {path} twice")
            paths[s] = path
        return paths

    def log_names(self) -> dict[str, str]:
        """Each sumocfg -> the stem its risk logs are named by (numbered where two share a stem)."""
        stems = [Path(s).name.removesuffix(".sumocfg") for s in self.sumocfgs]
        return {s: (stem if stems.count(stem) == 1 else f"{i}-{stem}")
                for i, (s, stem) in enumerate(zip(self.sumocfgs, stems, strict=True))}


def traffic_key(point: dict[str, Any]) -> str:
    t = point["flag_threshold"]
    return (f"{point['sumocfg']}|x{float(point['scale'])!r}|p{float(point['equip_probability'])!r}|"
            f"t{'-' if t is None else repr(float(t))}|s{int(point['seed'])}|{point['variant']}")


def traffic_log_name(point: dict[str, Any], stem: str) -> str:
    t = point["flag_threshold"]
    thr = "" if t is None else f"_t{float(t):g}"
    return (f"{stem}_x{float(point['scale']):g}_p{float(point['equip_probability']):g}{thr}"
            f"_s{int(point['seed'])}_{point['variant']}.parquet")


def method_scores(table: Any, method: str, *, eval_interval_s: float,
                  flagged: Callable[[Any], Any] | None = None) -> dict[str, Any] | None:
    """:func:`~risk_plugin.plugin.risklog.score_log` of one method's rows of a risk log (None when it
    has none), its flags replaced by ``flagged(p_mean)`` when given: the scores the method would have
    had at another threshold (a flag changes no risk, so the rest of the log holds)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc

    from risk_plugin.plugin.risklog import score_log

    rows = table.filter(pc.equal(table.column("method"), method))
    if rows.num_rows == 0:
        return None
    if flagged is not None:
        p = rows.column("p_mean").to_numpy(zero_copy_only=False)
        flags = pa.array(np.asarray(flagged(p), dtype=bool), pa.bool_())
        rows = rows.set_column(rows.schema.get_field_index("flagged"), "flagged", flags)
    (score,) = score_log(rows, eval_interval_s=eval_interval_s)
    return score.as_dict()


# what a traffic row keeps of each contact (the run's sim/contacts.ContactEvent): enough to say who hit whom,
# and how, for report.closed_loop_table's collisions the reaction made
ROW_CONTACT_FIELDS = ("vehicle_id", "other_id", "time_s", "source", "kind")


def run_traffic_point(point: dict[str, Any], config: TrafficSweepConfig, sumocfg_path: str,
                      log: str | None, log_name: str | None) -> dict[str, Any]:
    """One closed-loop run of a traffic sweep (in whatever process calls it). ``log``: where the
    risk log goes (None: a temporary file); ``log_name``: what the row calls it (relative to the
    sweep folder, so the folder can move)."""
    import tempfile

    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import RunConfig, run

    v, seed, own = point["variant"], int(point["seed"]), point["flag_threshold"]
    plugin = variant_plugin(config.plugin, v, seed=seed,
                            flag_threshold=config.flag_thresholds[0] if own is None else own)
    eval_s = FRAME_PERIOD_S * plugin.every
    with tempfile.TemporaryDirectory(prefix="risk-plugin-sweep-") as tmp:
        path = log if log is not None else str(Path(tmp) / "risk.parquet")
        result = run(RunConfig(sumocfg=sumocfg_path, seed=seed, end_s=config.end_s, model=config.model,
                               plugin=plugin, log=path, scale=point["scale"],
                               equip=EquipPolicy(probability=point["equip_probability"], seed=seed,
                                                 vclasses=config.equip_vclasses)))
        scores = {s["method"]: s for s in result.scores}
        table = read_log(path)
        by_threshold: dict[str, Any] = {}
        for t in (config.flag_thresholds if own is None else (own,)):
            if t == plugin.flag_threshold:  # the run's own flags
                by_threshold[repr(t)] = scores.get("dpm")
            else:
                by_threshold[repr(t)] = method_scores(table, "dpm", eval_interval_s=eval_s,
                                                      flagged=lambda p, t=t: p >= t)
    return {**point, "collisions": dict(result.collisions), "brakes": dict(result.extra.get("brakes") or {}),
            "brake_starts": dict(result.extra.get("brake_starts") or {}),
            "contacts": [{k: e[k] for k in ROW_CONTACT_FIELDS} for e in result.extra.get("contacts") or ()],
            "equipped": result.equipped, "evaluations": result.evaluations,
            "simulated_s": round(result.simulated_s, 3), "wall_s": round(result.wall_s, 3),
            "realtime_factor": result.summary()["realtime_factor"], "eval_interval_s": eval_s,
            "scores": scores, "dpm_by_threshold": by_threshold, "log": log_name}


# -- the engine ---------------------------------------------------------------------------------
def key_of(config: SweepConfig | TrafficSweepConfig) -> Callable[[dict[str, Any]], str]:
    return traffic_key if isinstance(config, TrafficSweepConfig) else run_key


def read_rows(path: Path, key: Callable[[dict[str, Any]], str]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The finished runs of a ``runs.jsonl`` (key -> row, the first of a key) and their lines; a line
    that is not a whole row (cut by a kill) is left out."""
    done: dict[str, dict[str, Any]] = {}
    good: list[str] = []
    if not path.is_file():
        return done, good
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
            k = key(row)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue
        if k not in done:
            done[k] = row
            good.append(line)
    return done, good


def _done(path: Path, key: Callable[[dict[str, Any]], str] = run_key) -> dict[str, dict[str, Any]]:
    """Finished runs; a line cut by a kill (or a key seen before) is dropped from the file (that run
    is redone), so the next append starts on a fresh line."""
    done, good = read_rows(path, key)
    if path.is_file():
        atomic_write_text(path, "".join(g + "\n" for g in good))
    return done


@contextlib.contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    """One sweep at a time writes into ``out``: two would run (and write) the same runs twice."""
    import fcntl

    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"another sweep is writing into {out}; wait for it or use a new --out folder") from None
        yield
    finally:
        os.close(fd)  # releases the lock


def sweep(config: SweepConfig | TrafficSweepConfig, *, out: str | Path, workers: int = 1,
          address: str | None = None, progress: bool = True, keep_logs: bool = True) -> list[dict[str, Any]]:
    """Run the grid (skipping runs already in ``out/runs.jsonl``); returns all rows, in grid order.

    ``workers`` 1 (and no ``address``): in this process, no Ray; else Ray tasks, one CPU each, on a
    local Ray with ``workers`` CPUs or the cluster at ``address`` (the sumocfgs and ``out`` must then
    be at the same paths on every node). Risk logs go to ``out/logs/`` unless ``keep_logs`` is False."""
    from tqdm import tqdm

    if workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    key = key_of(config)
    traffic = isinstance(config, TrafficSweepConfig)
    paths = config.check_files() if traffic else {}  # before anything is written
    out.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out):
        cfg_path = out / "sweep.json"
        resolved = json.dumps(to_dict(config), sort_keys=True)
        if cfg_path.exists() and cfg_path.read_text() != resolved:
            raise UserError(f"{out} holds a sweep with another configuration; use a new --out folder")
        cfg_path.write_text(resolved)
        runs_path = out / "runs.jsonl"
        done = _done(runs_path, key)
        grid = config.grid()
        todo: dict[str, tuple[Any, ...]] = {}
        if traffic:
            assert isinstance(config, TrafficSweepConfig)
            fn: Callable[..., dict[str, Any]] = run_traffic_point
            stems = config.log_names()
            logs = out.absolute() / "logs"
            for p in grid:
                name = f"logs/{traffic_log_name(p, stems[p['sumocfg']])}" if keep_logs else None
                todo.setdefault(key(p), (p, config, paths[p["sumocfg"]],
                                         str(logs / Path(name).name) if name else None, name))
        else:
            fn = run_point
            log_dir = str(out / "logs") if keep_logs else None
            for p in grid:
                todo.setdefault(key(p), (p, config, log_dir))
        todo = {k: a for k, a in todo.items() if k not in done}
        _execute(fn, todo, runs_path=runs_path, done=done, key=key, workers=workers, address=address,
                 bar=tqdm(total=len(todo), desc="sweep", unit="run", disable=not progress))
    return [done[key(p)] for p in grid]


def _execute(fn: Callable[..., dict[str, Any]], todo: dict[str, tuple[Any, ...]], *, runs_path: Path,
             done: dict[str, dict[str, Any]], key: Callable[[dict[str, Any]], str], workers: int,
             address: str | None, bar: Any) -> None:
    """Run ``fn(*args)`` for every task; each row is one fsync'ed line of ``runs_path`` the moment it
    is back, so a kill loses only the runs in flight."""
    with runs_path.open("a") as fh:
        def record(row: dict[str, Any]) -> None:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            done[key(row)] = row
            bar.update(1)

        if workers == 1 and address is None:
            for args in todo.values():
                record(fn(*args))
        elif todo:
            import ray

            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                     log_to_driver=False, configure_logging=False, ignore_reinit_error=True)
            try:
                remote = ray.remote(num_cpus=1)(fn)
                pending = [remote.remote(*args) for args in todo.values()]
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    try:
                        row = ray.get(ready[0])
                    except ray.exceptions.RayTaskError as exc:  # the run's own one-line error, not Ray's
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, UserError):
                            raise cause from None
                        raise
                    record(row)
            finally:
                ray.shutdown()
    bar.close()
