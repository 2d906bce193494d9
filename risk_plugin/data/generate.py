"""Labelled dataset generation: a deterministic plan, one task per episode, Ray when parallel.

The plan (:func:`plan_episodes`) fixes every episode's scenario, delay and seed from the run's
seed alone, so the dataset is the same whatever the number of workers, the finishing order or
how often the run was killed and resumed.  Each task runs one co-simulated episode (its own
libsumo — one per process — and a pybullet bridge reused within the worker process), writes
``episodes/<id>.h5`` itself (tmp + rename) and returns only the small manifest row; the main
process appends rows as tasks finish and rewrites the manifest atomically every
``flush_interval_s``, so a kill loses the episodes in flight plus at most that interval's rows
(their files are deleted and redone by ``--resume``).

``workers=1`` runs in-process without Ray; ``workers>1`` starts a local Ray instance;
``address`` joins an existing cluster (``DATA`` must then be on a filesystem all nodes share).
"""
from __future__ import annotations

import json
import os
import re
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.config import differing_fields, to_dict
from risk_plugin.data.dataset import (
    DATASET_JSON,
    EPISODES_DIR,
    MANIFEST,
    TMP_MARK,
    UNLISTED_DIR,
    Expectation,
    episode_file,
    episode_problem,
    read_dataset_json,
    read_manifest,
    software_versions,
    write_dataset_json,
    write_manifest,
)
from risk_plugin.data.factory import SUMOCFG, FactoryConfig, grows_only_nets
from risk_plugin.data.record_traffic import TrafficConfig, TrafficRunSpec
from risk_plugin.errors import FieldError, UserError
from risk_plugin.sim.frames import RecordConfig
from risk_plugin.sim.scenarios import CROSSING, SCENARIOS, validate_scenario

STEP_LENGTH_S = 0.05
NEAR_HALF_WIDTH_S = 0.4  # crossing: "near" delays within conflict_delay ± this collide (docs/scenarios.md)
FAR_MIN_S, FAR_MAX_S = 0.9, 2.0  # crossing: "far" delays this far from the conflict delay miss
HEADON_DELAY_S = (0.0, 3.0)


@dataclass(frozen=True, kw_only=True)
class GenerateConfig:
    """Everything that decides a dataset's content (saved in dataset.json, compared on --resume).

    Worker count and cluster address are deliberately absent: they change speed, not content.
    """

    episodes: int = 100
    seed: int = 0
    scenarios: tuple[str, ...] = SCENARIOS
    record: RecordConfig = field(default_factory=RecordConfig)
    traffic: TrafficConfig | None = None  # set: record a user's sumocfg instead of the scenarios
    # set (with traffic, whose sumocfg is then ""): record every net the factory builds into
    # DATA/nets/, plus ``episodes`` scenario episodes (0: none) — traffic and the paper's scenarios in one dataset
    factory: FactoryConfig | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise FieldError("GenerateConfig", "seed", f"must be an integer >= 0, got {self.seed}")
        if self.factory is not None:
            if self.traffic is None:
                raise FieldError("GenerateConfig", "traffic", "must say how to record the factory's nets")
            if self.episodes < 0:
                raise FieldError("GenerateConfig", "episodes", f"must be >= 0, got {self.episodes}")
            for s in self.scenarios:
                validate_scenario(s)
        elif self.traffic is None:
            if self.episodes < 1:
                raise FieldError("GenerateConfig", "episodes", f"must be >= 1, got {self.episodes}")
            if not self.scenarios or len(set(self.scenarios)) != len(self.scenarios):
                raise FieldError("GenerateConfig", "scenarios",
                                 f"must name distinct scenarios, got {','.join(self.scenarios) or 'none'}")
            for s in self.scenarios:
                if s not in SCENARIOS:
                    raise FieldError("GenerateConfig", "scenarios",
                                     f"names an unknown scenario {s!r}; choose from {', '.join(SCENARIOS)}")


@dataclass(frozen=True)
class EpisodeSpec:
    """One planned scenario episode: a picklable task."""

    episode_id: str
    index: int
    scenario: str
    delay_s: float
    seed: int
    near_conflict: bool | None  # crossing scenarios: delay drawn near the conflict delay

    @property
    def task_id(self) -> str:
        return self.episode_id


Task = EpisodeSpec | TrafficRunSpec


def plan_episodes(n: int, *, seed: int, scenarios: Iterable[str] = SCENARIOS) -> list[EpisodeSpec]:
    """The deterministic plan: scenarios round-robin, per-episode seed and delay from (seed, index).

    Crossing scenarios: half the delays uniform within the conflict delay ± 0.4 s (collide), half
    0.9–2.0 s away from it (miss; mirrored to the late side where the early side would be < 0).
    The conflict delay comes from :func:`sample_params` with the episode seed (deterministic).
    Head-on scenarios: any delay in [0, 3] s (their outcome does not depend on it).
    """
    from risk_plugin.sim.scenarios import sample_params

    names = tuple(scenarios)
    if n < 0 or not names:
        raise UserError("need n >= 0 episodes over at least one scenario")
    specs = []
    for i in range(n):
        scenario = validate_scenario(names[i % len(names)])
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(i,)))
        ep_seed = int(rng.integers(0, 2**31 - 1))
        near: bool | None = None
        if scenario in CROSSING:
            cd = sample_params(scenario, delay_s=0.0, seed=ep_seed).conflict_delay_s
            assert cd is not None
            near = bool(rng.random() < 0.5)
            if near:
                delay = cd + rng.uniform(-NEAR_HALF_WIDTH_S, NEAR_HALF_WIDTH_S)
            else:
                off = rng.uniform(FAR_MIN_S, FAR_MAX_S)
                delay = cd - off if rng.random() < 0.5 else cd + off
                if delay < 0:
                    delay = cd + off
            delay = max(delay, 0.0)
        else:
            delay = rng.uniform(*HEADON_DELAY_S)
        specs.append(EpisodeSpec(episode_id=f"{scenario}-{i:06d}", index=i, scenario=scenario,
                                 delay_s=round(float(delay), 4), seed=ep_seed, near_conflict=near))
    return specs


def plan_balance(specs: Iterable[EpisodeSpec]) -> dict[str, Any]:
    """Expected outcome counts of a plan (near crossing and head-on collision are expected to collide)."""
    per: dict[str, dict[str, int]] = {}
    for s in specs:
        d = per.setdefault(s.scenario, {"episodes": 0, "expected_collisions": 0})
        d["episodes"] += 1
        d["expected_collisions"] += int(s.scenario == "headon_collision" or bool(s.near_conflict))
    n = sum(d["episodes"] for d in per.values())
    hits = sum(d["expected_collisions"] for d in per.values())
    return {"episodes": n, "expected_collided_share": round(hits / n, 4) if n else None, "per_scenario": per}


NETS_DIR = "nets"  # the factory's nets inside a factory dataset


def plan_tasks(config: GenerateConfig, *, nets: Iterable[str] = ()) -> list[Task]:
    """Every task of the plan. A factory dataset: the scenario episodes, then ``traffic.runs`` runs of
    every built net (``nets``: their ids, in plan order), SUMO seeds from (seed, net index, run)."""
    from risk_plugin.data.record_traffic import plan_runs

    if config.factory is not None:
        from risk_plugin.data.factory import plan_nets

        assert config.traffic is not None
        tasks: list[Task] = list(plan_episodes(config.episodes, seed=config.seed, scenarios=config.scenarios))
        index = {spec.net_id: spec.index for spec in plan_nets(config.factory)}
        for net_id in nets:
            tasks += plan_runs(config.traffic, seed=config.seed, sumocfg=f"{NETS_DIR}/{net_id}/{SUMOCFG}",
                               prefix=net_id, key=(1_000_000 + index[net_id],))
        return tasks
    if config.traffic is not None:
        return list(plan_runs(config.traffic, seed=config.seed))
    return list(plan_episodes(config.episodes, seed=config.seed, scenarios=config.scenarios))


# -- the worker side --------------------------------------------------------------------------
_WORKER_BRIDGES: dict[tuple[str, RecordConfig], Any] = {}  # per worker process: one pybullet world per net


def _worker_bridge(net_file: str | Path, record: RecordConfig) -> Any:
    """This process's bridge for ``net_file`` (created on first use; reuse is byte-identical)."""
    from risk_plugin.sim.frames import open_bridge

    key = (str(net_file), record)
    if key not in _WORKER_BRIDGES:
        _WORKER_BRIDGES[key] = open_bridge(net_file, record)
    return _WORKER_BRIDGES[key]


def close_worker_bridges() -> None:
    while _WORKER_BRIDGES:
        _, br = _WORKER_BRIDGES.popitem()
        br.close()


def _row(record: Any, written: dict[str, Any], *, delay_s: float | None) -> dict[str, Any]:
    meta = record.meta
    return {
        "episode_id": record.episode_id,
        "file": episode_file(record.episode_id),
        "source": meta["source"],
        "scenario": meta["scenario"],
        "seed": int(meta["seed"]),
        "parameters": json.dumps(meta["parameters"], sort_keys=True, default=str),
        "delay_s": delay_s,
        "collided": bool(record.collided),
        "event_time_s": float(record.event_time_s),
        "min_distance_m": float(meta["min_distance_m"]),
        "n_frames": record.n_frames,
        "sha256": written["sha256"],
        "bytes": int(written["bytes"]),
    }


class WriteFailed(UserError):
    """Writing a file of the dataset failed (disk full, quota, I/O error); the message names the file
    and the OS's reason. A plain one-argument exception, so it pickles back from a Ray worker."""


def write_reason(exc: OSError) -> str:
    """``No space left on device`` (+ errno name): the OS's words, one printable line."""
    import errno as errno_names

    from risk_plugin.data.episode_io import one_line

    name = errno_names.errorcode.get(exc.errno or -1)
    text = exc.strerror or str(exc) or type(exc).__name__
    return one_line(f"{text} ({name})" if name else text)


def _write_episode(path: Path, record: Any) -> dict[str, Any]:
    """:func:`~risk_plugin.data.episode_io.write_episode`; an OSError (disk full, ...) becomes
    :class:`WriteFailed` naming the file (its temporary file is already removed)."""
    from risk_plugin.data import episode_io

    try:
        return episode_io.write_episode(path, record)
    except OSError as exc:
        raise WriteFailed(f"writing {path} failed: {write_reason(exc)}") from None


def run_task(task: Task, config: GenerateConfig, out_dir: str) -> dict[str, Any]:
    """Run one task in this process, write its episode file(s), return the manifest rows."""
    t0 = time.perf_counter()
    ep_dir = Path(out_dir) / EPISODES_DIR
    rows: list[dict[str, Any]] = []
    info: dict[str, Any] = {}
    if isinstance(task, EpisodeSpec):
        from risk_plugin.data.record_scenario import record_scenario_episode
        from risk_plugin.sim.scenarios import default_net_file, sample_params

        params = sample_params(task.scenario, delay_s=task.delay_s, seed=task.seed)
        rec = record_scenario_episode(params, seed=task.seed, episode_id=task.episode_id, config=config.record,
                                      bridge=_worker_bridge(default_net_file(), config.record))
        rows.append(_row(rec, _write_episode(ep_dir / f"{rec.episode_id}.h5", rec), delay_s=task.delay_s))
    else:
        from risk_plugin.data.record_traffic import TrafficRun
        from risk_plugin.sim.sumocfg import read_sumocfg

        assert config.traffic is not None
        if task.sumocfg is not None:  # a factory net, relative to the dataset
            task = replace(task, sumocfg=str(Path(out_dir) / task.sumocfg))
        net = read_sumocfg(task.sumocfg or config.traffic.sumocfg).net_file
        run = TrafficRun(config.traffic, config.record, task, bridge=_worker_bridge(net, config.record))
        for rec in run:
            rows.append(_row(rec, _write_episode(ep_dir / f"{rec.episode_id}.h5", rec), delay_s=None))
        for r in rows:  # lets --resume tell a complete run from a partial one
            p = json.loads(r["parameters"])
            p["run_episodes"] = len(rows)
            r["parameters"] = json.dumps(p, sort_keys=True)
        info = {"run": task.run, "stats": vars(run.stats)}
    return {"task_id": task.task_id, "rows": rows, "frames": sum(r["n_frames"] for r in rows),
            "wall_s": time.perf_counter() - t0, "info": info}


# -- the driver side --------------------------------------------------------------------------
def dataset_info(config: GenerateConfig, *, nets_dir: Path | None = None) -> dict[str, Any]:
    """dataset.json body: resolved config, versions, camera rig, columns, step length."""
    from render.camera import CAMERA_NAMES
    from risk_plugin.sim.frames import ACTION_COLUMNS, record_state_columns

    info: dict[str, Any] = {
        "config": to_dict(config),
        "versions": software_versions(),
        "camera_rig": {"cameras": list(config.record.cameras), "all_cameras": list(CAMERA_NAMES),
                       "camera": to_dict(config.record.bridge_config().camera)},
        "step_length_s": STEP_LENGTH_S,
        "state_columns": list(record_state_columns(config.record)),
        "action_columns": list(ACTION_COLUMNS),
        "source": "sumocfg" if config.traffic is not None else "scenario",
    }
    if config.factory is not None:
        from risk_plugin.data.factory import read_factory

        assert nets_dir is not None
        info["source"] = "factory"
        built = read_factory(nets_dir)
        info["factory"] = {"nets": built.built, "rejected": built.rejected}
        if config.episodes:
            info["plan"] = plan_balance(plan_episodes(config.episodes, seed=config.seed, scenarios=config.scenarios))
    elif config.traffic is not None:
        from risk_plugin.data.record_traffic import describe

        info["traffic"] = describe(config.traffic)
    else:
        info["plan"] = plan_balance(plan_episodes(config.episodes, seed=config.seed, scenarios=config.scenarios))
    return info


def _task_done(task: Task, kept: dict[str, dict[str, Any]]) -> bool:
    if isinstance(task, EpisodeSpec):
        return task.episode_id in kept
    mine = [r for eid, r in kept.items() if eid.startswith(task.task_id + "-")]
    return bool(mine) and all(json.loads(r["parameters"]).get("run_episodes") == len(mine) for r in mine)


def _task_rows(task: Task, kept: dict[str, dict[str, Any]]) -> list[str]:
    if isinstance(task, EpisodeSpec):
        return [task.episode_id] if task.episode_id in kept else []
    return [eid for eid in kept if eid.startswith(task.task_id + "-")]


_OUR_TMP = re.compile(re.escape(TMP_MARK) + r"\d+$")  # <name>.tmp-<pid> of risk_plugin.files


def _our_temporary(name: str) -> bool:
    return bool(_OUR_TMP.search(name))


def _task_of_file(name: str, tasks: list[Task]) -> Task | None:
    """The planned task whose episode file ``name`` would be (None: no task of this plan writes it)."""
    if not name.endswith(".h5"):
        return None
    stem = name.removesuffix(".h5")
    for task in tasks:
        if stem == task.task_id if isinstance(task, EpisodeSpec) else stem.startswith(task.task_id + "-"):
            return task
    return None


def _written_by_plan(path: Path, tasks: list[Task]) -> bool:
    """Whether ``path`` (an unlisted file) is an episode this very plan wrote: its name, its episode_id
    attribute, its source and seed all those of a planned task. Such files are ours, finished after
    the manifest was last written by a killed run; deleting them loses nothing (they are redone
    identically). Anything else is not ours."""
    import h5py

    task = _task_of_file(path.name, tasks)
    if task is None or not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            episode_id, meta = str(f.attrs["episode_id"]), json.loads(f.attrs.get("meta", "{}"))
    except Exception:  # unreadable: we never leave a damaged file under a final name
        return False
    source = "scenario" if isinstance(task, EpisodeSpec) else "sumocfg"
    return (episode_id == path.name.removesuffix(".h5") and meta.get("source") == source
            and meta.get("seed") == task.seed)


def _move_aside(path: Path, ep_dir: Path) -> Path:
    """Move ``path`` into ``episodes/.unlisted/`` (never over a file already there)."""
    aside = ep_dir / UNLISTED_DIR
    aside.mkdir(exist_ok=True)
    target = aside / path.name
    n = 1
    while target.exists():
        target = aside / f"{path.name}.{n}"
        n += 1
    path.rename(target)
    return target


def _check_same_config(out: Path, saved: dict[str, Any], new: dict[str, Any]) -> None:
    """Refuse to resume ``out`` under another config; a factory dataset may grow its ``--factory-nets``
    (the plan's first nets and their runs are the same, so the kept episodes stay valid)."""
    record = saved.get("record")
    if isinstance(record, dict):  # written before the radar / the road / the conflicts existed: it had none
        saved = {**saved, "record": {"radar": None, "road": False, "conflict": False, **record}}
    if saved == new:
        return
    old_f, new_f = saved.get("factory"), new.get("factory")
    if old_f and new_f and {**saved, "factory": new_f} == new and grows_only_nets(old_f, new_f):
        return
    raise UserError(f"--resume: {out} was generated with a different config "
                    f"(differs in {', '.join(differing_fields(saved, new))})")


def _prepare_resume(out: Path, config: GenerateConfig, info: dict[str, Any], tasks: list[Task],
                    log: Any) -> dict[str, dict[str, Any]]:
    """Keep verified finished episodes; delete what this dataset wrote and cannot keep (files its
    manifest lists that fail verification or belong to an unfinished traffic run, our temporary
    files, episodes of this plan finished after the manifest was last written); move anything else
    in episodes/ (a file this dataset did not write) aside into ``episodes/.unlisted/``, never
    deleting it. Returns the kept rows."""
    saved = read_dataset_json(out)  # its config was checked by generate() before the factory ran
    if saved.get("traffic", {}).get("sumocfg_sha256") != info.get("traffic", {}).get("sumocfg_sha256"):
        raise UserError(f"--resume: the sumocfg's inputs changed since {out} was generated")
    if saved.get("versions") != info["versions"]:
        log(f"warning: software versions differ from the run being resumed: {saved.get('versions')} "
            f"vs {info['versions']}")
    expect = Expectation.from_info(info)
    kept: dict[str, dict[str, Any]] = {}
    manifest = read_manifest(out)
    for row in manifest:
        if row["file"] == episode_file(row["episode_id"]) and episode_problem(out / row["file"], row, expect) is None:
            kept[row["episode_id"]] = row
    # a traffic run counts only when all its episodes survived; otherwise it is redone whole
    keep_ids: set[str] = set()
    for task in tasks:
        if _task_done(task, kept):
            keep_ids.update(_task_rows(task, kept))
    kept = {eid: r for eid, r in kept.items() if eid in keep_ids}
    keep_files = {r["file"] for r in kept.values()}
    listed = {r["file"] for r in manifest}
    removed = 0
    moved: list[str] = []
    ep_dir = out / EPISODES_DIR
    if ep_dir.is_dir():
        for p in sorted(ep_dir.iterdir()):
            rel = f"{EPISODES_DIR}/{p.name}"
            if rel in keep_files or (p.name == UNLISTED_DIR and p.is_dir()):
                continue
            ours = p.is_file() and (_our_temporary(p.name) or rel in listed or _written_by_plan(p, tasks))
            if ours:
                p.unlink()
                removed += 1
            else:
                moved.append(_move_aside(p, ep_dir).name)
    for p in out.iterdir():
        if _our_temporary(p.name) and p.is_file():
            p.unlink()
    log(f"resume: {len(kept)} finished episodes kept, {removed} partial or unfinished files of this dataset removed")
    if moved:
        log(f"resume: {len(moved)} file(s) in {ep_dir} that this dataset did not write moved aside, not deleted: "
            f"{', '.join(moved[:3])}{' ...' if len(moved) > 3 else ''} -> {ep_dir / UNLISTED_DIR} "
            f"(not part of the dataset; keep or delete them yourself)")
    return kept


def _one_line(exc: BaseException) -> str:
    from risk_plugin.data.episode_io import one_line

    cause = getattr(exc, "cause", None) or exc  # Ray wraps the worker's exception
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {one_line(text[0]) if text else ''}"


def _written(path: Path, write: Any, *args: Any) -> Any:
    """``write(*args)``; an OSError (disk full, ...) becomes :class:`WriteFailed` naming ``path``."""
    try:
        return write(*args)
    except OSError as exc:
        raise WriteFailed(f"writing {path} failed: {write_reason(exc)}") from None


def generate(
    config: GenerateConfig,
    *,
    out: str | os.PathLike[str],
    workers: int = 1,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
    flush_interval_s: float = 1.0,
    log: Any = None,
) -> dict[str, Any]:
    """Generate (or, with ``resume``, complete) the dataset in ``out``; returns a summary dict.

    A write that fails (disk full, quota, I/O error) stops the run with one :class:`WriteFailed`
    naming the file and the reason; the episodes finished before it stay, listed in a valid
    manifest (``dataset check`` passes on them), and ``--resume`` completes the run later.
    """
    from risk_plugin.files import check_output_dir

    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    out = check_output_dir(out, what="--out").resolve()  # writable, before any work
    if address is not None:
        _check_reachable(address)  # before anything is written
    t_start = time.perf_counter()
    nonempty = out.is_dir() and any(out.iterdir())
    if nonempty and not resume:
        raise UserError(f"{out} is not empty; pass --resume to complete the run there, or choose a new --out")
    if nonempty and (out / DATASET_JSON).is_file():  # before the factory below builds anything
        _check_same_config(out, read_dataset_json(out).get("config", {}), to_dict(config))
    nets: list[str] = []
    if config.factory is not None:  # deterministic from its seed; --resume keeps the nets already built
        from risk_plugin.data.factory import build_factory

        built = build_factory(out / NETS_DIR, config.factory, log=say)
        nets = built.built
        say(f"factory: {len(built.built)} nets in {out / NETS_DIR}, {len(built.rejected)} rejected by SUMO's tools"
            + (f" ({', '.join(built.rejected)})" if built.rejected else ""))
    info = dataset_info(config, nets_dir=out / NETS_DIR)
    tasks = plan_tasks(config, nets=nets)
    kept: dict[str, dict[str, Any]] = {}
    if nonempty:
        kept = _prepare_resume(out, config, info, tasks, say)
    _written(out / EPISODES_DIR, lambda: (out / EPISODES_DIR).mkdir(parents=True, exist_ok=True))
    _written(out / DATASET_JSON, write_dataset_json, out, info)
    _written(out / MANIFEST, write_manifest, out, kept.values())
    todo = [t for t in tasks if not _task_done(t, kept)]
    if "plan" in info and config.factory is None:
        b = info["plan"]
        say(f"plan: {b['episodes']} episodes over {', '.join(config.scenarios)}; expected collided share "
            f"{b['expected_collided_share']}; {len(todo)} to run")
    rows = dict(kept)
    listed = dict(kept)  # the rows the manifest on disk lists
    frames = 0
    task_infos: list[dict[str, Any]] = []
    pbar = _progress(total=len(tasks), initial=len(tasks) - len(todo), enabled=progress,
                     unit="ep" if config.traffic is None else "run")
    last_flush = [time.perf_counter()]

    def flush() -> None:
        nonlocal listed
        snapshot = dict(rows)
        _written(out / MANIFEST, write_manifest, out, snapshot.values())
        listed = snapshot
        last_flush[0] = time.perf_counter()

    def accept(result: dict[str, Any]) -> None:
        nonlocal frames
        for r in result["rows"]:
            rows[r["episode_id"]] = r
        frames += result["frames"]
        if result["info"]:
            task_infos.append(result["info"])
        pbar.update(1)
        if pbar.format_dict.get("elapsed"):
            pbar.set_postfix_str(f"{frames / pbar.format_dict['elapsed']:.0f} frames/s", refresh=False)
        if time.perf_counter() - last_flush[0] >= flush_interval_s:
            flush()

    t_run = time.perf_counter()
    startup_s = 0.0
    failed: WriteFailed | None = None
    try:
        if todo and workers == 1 and address is None:
            try:
                for task in todo:
                    accept(run_task(task, config, str(out)))
            finally:
                close_worker_bridges()
        elif todo:
            startup_s = _run_on_ray(todo, config, out, workers=workers, address=address, accept=accept)
    except WriteFailed as exc:
        failed = exc
    finally:
        try:
            flush()
        except WriteFailed as exc:  # the manifest on disk stays the last one written: still valid
            failed = failed or exc
        pbar.close()
        # files of ours the manifest does not list (temporary files; episodes finished but not listed,
        # e.g. in flight when the run stopped) would make the dataset fail `dataset check`
        _remove_unlisted_own(out, {r["file"] for r in listed.values()}, todo)
    if failed is not None:
        raise WriteFailed(f"{failed}; generation stopped: {len(listed)} finished episode(s) kept in {out}, listed in "
                          f"its manifest; make room (or fix the cause), then complete the run with the same "
                          f"command plus --resume") from None
    run_s = time.perf_counter() - t_run - startup_s  # episodes' time, without starting Ray
    final = read_manifest(out)
    n_new = len(final) - len(kept)
    collided = sum(int(bool(r["collided"])) for r in final)
    per: dict[str, dict[str, int]] = {}
    for r in final:
        d = per.setdefault(r["scenario"], {"episodes": 0, "collided": 0})
        d["episodes"] += 1
        d["collided"] += int(bool(r["collided"]))
    summary = {
        "out": str(out), "episodes": len(final), "new_episodes": n_new, "kept_episodes": len(kept),
        "collided": collided, "collided_share": round(collided / len(final), 4) if final else None,
        "per_scenario": per, "new_frames": frames, "run_s": round(run_s, 3), "ray_start_s": round(startup_s, 3),
        "total_s": round(time.perf_counter() - t_start, 3),
        "episodes_per_s": round(n_new / run_s, 4) if run_s > 0 and n_new else None,
        "frames_per_s": round(frames / run_s, 2) if run_s > 0 and frames else None,
        "workers": workers, "address": address,
    }
    if config.traffic is not None:
        summary["runs"] = sorted(task_infos, key=lambda i: i["run"])
    return summary


def _remove_unlisted_own(out: Path, listed: set[str], todo: list[Task]) -> None:
    """Delete what this run wrote under episodes/ that the manifest does not list: our temporary
    files and the planned episode files of ``todo`` (a resume moved anything else aside first)."""
    ep_dir = out / EPISODES_DIR
    if not ep_dir.is_dir():
        return
    for p in ep_dir.iterdir():
        if f"{EPISODES_DIR}/{p.name}" in listed or not p.is_file():
            continue
        if _our_temporary(p.name) or _task_of_file(p.name, todo) is not None:
            p.unlink(missing_ok=True)


def _progress(*, total: int, initial: int, enabled: bool, unit: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit=unit, file=sys.stderr, disable=not enabled,
                dynamic_ncols=True, smoothing=0.1)


def _check_reachable(address: str) -> None:
    """Fail in seconds, in one line, on a cluster address nobody listens at (Ray itself retries for minutes)."""
    import socket

    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and other forms Ray resolves itself
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=5).close()
    except OSError as exc:
        raise UserError(f"cannot reach the Ray cluster at {address}: {exc}") from None


def _run_on_ray(todo: list[Task], config: GenerateConfig, out: Path, *, workers: int, address: str | None,
                accept: Any) -> float:
    """Submit the tasks to Ray (at most 2 per CPU in flight), hand each result to ``accept``.

    Returns the seconds spent starting (or joining) and stopping Ray, not counted as episode time.
    """
    import ray

    t0 = time.perf_counter()
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:
            ray.init(address="local", num_cpus=workers, **kwargs)
        else:
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                raise UserError(f"cannot connect to the Ray cluster at {address}: {exc}") from None
        started = True
    startup_s = time.perf_counter() - t0
    try:
        remote = ray.remote(num_cpus=1, max_retries=2)(run_task)
        cfg_ref = ray.put(config)
        window = max(2, 2 * (workers if address is None else int(ray.cluster_resources().get("CPU", workers))))
        queue = list(todo)
        pending: dict[Any, Task] = {}
        try:
            while queue or pending:
                while queue and len(pending) < window:
                    task = queue.pop(0)
                    pending[remote.remote(task, cfg_ref, str(out))] = task
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    task = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, WriteFailed):  # a worker's full disk: the run stops cleanly
                            raise WriteFailed(str(cause)) from None
                        raise UserError(f"task {task.task_id} failed: {_one_line(exc)}") from None
                    accept(result)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        if started:
            t1 = time.perf_counter()
            ray.shutdown()
            startup_s += time.perf_counter() - t1
    return startup_s


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"{summary['out']}: {summary['episodes']} episodes ({summary['new_episodes']} new, "
             f"{summary['kept_episodes']} kept), collided share {summary['collided_share']}"]
    for name, d in sorted(summary["per_scenario"].items()):
        lines.append(f"  {name:<20} {d['episodes']:>6} episodes {d['collided']:>6} collided")
    if summary["episodes_per_s"]:
        lines.append(f"  {summary['episodes_per_s']} episodes/s, {summary['frames_per_s']} frames/s "
                     f"with {summary['workers']} worker(s)")
    return "\n".join(lines)

