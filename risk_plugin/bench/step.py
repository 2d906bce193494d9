"""``risk-plugin bench step``: the plugin's speed inside SUMO.

* ``realtime_factor`` — simulated seconds per wall second with 1, 4 and 16 equipped vehicles,
  3 cameras, 100 MC passes, on the built-in intersection with traffic
  (``intersection_traffic.sumocfg``, demand scaled so 16 vehicles are on the road), with one torch
  thread (``--threads``, as ``run`` has by default); once with a prediction every 20 Hz frame
  (``every`` 1, the most work a run can ask) and once at the model's own interval (model.json
  ``serving.every``, what ``run`` serves by default: the shipped traffic model predicts every 10th
  frame, and only the 5 frames of each window are drawn);
* ``realtime_factor_beside_busy`` — the same, with one busy process (a Python loop, one core)
  running beside it, as a user's editor, a second run or a sweep worker would; timed alternately
  with the alone runs, and ``ratio_to_alone`` the median of the side-by-side ratios;
* each of these twice (``render``): the cameras drawn by a render worker (``worker``,
  :mod:`render.worker`, what ``run`` does by default when it does not predict every frame) and in the
  run's own process (``in_process``), interleaved, with ``ratio_to_in_process`` the median of
  side-by-side ratios;
* ``realtime_factor_traffic`` — a whole ``risk-plugin run`` (the same path a user runs: SUMO,
  bridge, Kalman sensors, MC batch, TTC baseline, risk log) on a traffic sumocfg, by default SUMO's
  own signalised crossing example (``tools/game/cross.sumocfg`` of the eclipse-sumo wheel), with
  30 % of the vehicles equipped, 100 passes, at the model's own interval (as ``run`` by default);
* ``idle_overhead_ratio`` — wall time with the plugin loaded but nothing equipped over wall time
  without it, same traffic, interleaved runs in rotated order, the median of the side-by-side ratios;
  once with an equip rule that can equip nobody, and once (``idle_overhead_ratio_waiting``) with one
  that is asked about every departure but matches none (a vType absent from the traffic): the case of
  a big scenario with rare equipped vehicles.

The traffic is warmed up for 60 s before timing; the plugin is attached after the warm-up and
equips vehicles already driving (up to the count asked for), so every timed step has them all.
"""
from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

from risk_plugin.plugin.config import PluginConfig
from risk_plugin.plugin.listener import RiskPlugin
from risk_plugin.sim.equip import EquipPolicy


class _NullLog:
    def append(self, **row: Any) -> None:
        pass


def _traffic_cfg() -> Path:
    return Path(str(resources.files("sumo_nets") / "intersection_traffic.sumocfg"))


def _timed(model: Any, bridge: Any, *, equipped: int | None, samples: int, sim_s: float, seed: int,
           equip: EquipPolicy | None = None, model_meta: dict | None = None, every: int = 1) -> dict:
    from risk_plugin.sim.session import SessionConfig, SumoSession

    cfg = SessionConfig(sumocfg=str(_traffic_cfg()), step_length_s=0.05, seed=seed,
                        extra_args=("--scale", "3", "--end", "100000"))
    with SumoSession(cfg) as s:
        for _ in range(int(60 / 0.05)):
            s.step()
        plugin = None
        lid = None
        if equipped is not None:
            equip = equip or EquipPolicy(probability=1.0 if equipped else 0.0, seed=seed, max_equipped=equipped)
            from risk_plugin.sim.sumocfg import read_sumocfg

            plugin = RiskPlugin(s.sim, model=model, model_meta=model_meta or {}, bridge=bridge, equip=equip, log=_NullLog(),
                                config=PluginConfig(samples=samples, every=every, ttc_baseline=False, seed=seed),
                                step_length_s=0.05, net_file=str(read_sumocfg(_traffic_cfg()).net_file))
            lid = s.sim.addStepListener(plugin)
        n = int(round(sim_s / 0.05))
        counts = []
        t0 = time.perf_counter()
        for _ in range(n):
            s.step()
            if plugin is not None:
                counts.append(sum(1 for v in plugin.tracks if len(plugin.tracks[v].frames)))
        wall = time.perf_counter() - t0
        if lid is not None:
            s.sim.removeStepListener(lid)
    return {"wall_s": wall, "sim_s": n * 0.05, "mean_equipped": statistics.mean(counts) if counts else 0.0}


@contextlib.contextmanager
def busy_process() -> Iterator[None]:
    """One process keeping one core busy (a Python loop) while the block runs."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # let it start spinning before anything is timed
        yield
    finally:
        proc.kill()
        proc.wait()


def sumo_crossing_example() -> Path:
    """SUMO's own signalised crossing example, shipped in the eclipse-sumo wheel."""
    from risk_plugin.data.factory import sumo_tool

    return sumo_tool("tools/game/cross.sumocfg")


def traffic_rtf(*, model_dir: str | None, sumocfg: str | None, sim_s: float, equip_probability: float = 0.3,
                samples: int = 100, seed: int = 0, threads: int = 1, every: int = 1,
                render_worker: bool | None = None) -> dict:
    """One ``run`` on a traffic sumocfg: its real-time factor, equipped vehicles and evaluations."""
    import tempfile

    from risk_plugin.plugin.run import RunConfig, run

    cfg_path = str(sumocfg or sumo_crossing_example())
    with tempfile.TemporaryDirectory(prefix="risk-plugin-bench-") as tmp:
        config = RunConfig(sumocfg=cfg_path, end_s=sim_s, model=model_dir, log=str(Path(tmp) / "risk.parquet"),
                           plugin=PluginConfig(samples=samples, every=every, seed=seed),
                           equip=EquipPolicy(probability=equip_probability, seed=seed), torch_threads=threads,
                           render_worker=render_worker)
        res = run(config)
    return {"bench": "step", "figure": "realtime_factor_traffic", "unit": "sim_s/wall_s",
            "value": round(res.simulated_s / res.wall_s, 3), "sumocfg": cfg_path, "sim_s": res.simulated_s,
            "wall_s": round(res.wall_s, 1), "equip_probability": equip_probability, "equipped": res.equipped,
            "evaluations": res.evaluations, "n_samples": samples, "every": every,
            "render": "worker" if config.uses_render_worker else "in_process"}


def bench_step(*, repeats: int = 3, model_dir: str | None = None, sim_s: float = 10.0,
               traffic_sumocfg: str | None = None, traffic_sim_s: float = 90.0, threads: int = 1) -> list[dict]:
    import torch

    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _bench_step(repeats=repeats, model_dir=model_dir, sim_s=sim_s, traffic_sumocfg=traffic_sumocfg,
                           traffic_sim_s=traffic_sim_s, threads=threads)
    finally:
        torch.set_num_threads(old_threads)


def _bench_step(*, repeats: int, model_dir: str | None, sim_s: float, traffic_sumocfg: str | None,
                traffic_sim_s: float, threads: int) -> list[dict]:
    from risk_plugin.learn.provenance import hardware_info
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.config import model_every
    from risk_plugin.sim.frames import RecordConfig, open_bridge

    machine = {"cpu": hardware_info()["cpu"], "torch_threads": threads}

    model, meta = load(resolve_model_dir(model_dir))  # the meta says what it reads (a radar) and how it flags
    cams = tuple(model.config.cameras)
    net = Path(str(resources.files("sumo_nets") / "intersection.net.xml"))
    rows: list[dict] = []
    record = RecordConfig(cameras=cams, image_size=int(model.config.image_size))
    with open_bridge(net, record) as bridge, open_bridge(net, record, worker=True) as worker:
        bridges = {"in_process": bridge, "worker": worker}
        for b in bridges.values():
            _timed(model, b, equipped=1, samples=100, sim_s=1.0, seed=0, model_meta=meta)  # warm-up
        served = model_every(meta)
        for n, every in [(n, k) for k in dict.fromkeys((1, served)) for n in (1, 4, 16)]:
            runs: dict[tuple[str, bool], list[dict]] = {(m, b): [] for m in bridges for b in (False, True)}
            for r in range(repeats):  # interleaved, so a slow spell of the machine hits every kind alike
                for (render, beside_busy), out in runs.items():
                    with busy_process() if beside_busy else contextlib.nullcontext():
                        out.append(_timed(model, bridges[render], equipped=n, samples=100, sim_s=sim_s, seed=r,
                                          model_meta=meta, every=every))
            common = {"unit": "sim_s/wall_s", "equipped": n, "n_samples": 100, "cameras": len(cams),
                      "image_size": model.config.image_size, "mc_scope": model.config.mc_scope, "every": every,
                      "model_every": served, "sim_s": sim_s, "repeats": repeats, **machine}
            for (render, beside_busy), timed in runs.items():
                rtf = statistics.median(t["sim_s"] / t["wall_s"] for t in timed)
                row = {"bench": "step", "figure": "realtime_factor_beside_busy" if beside_busy else "realtime_factor",
                       "value": round(rtf, 3), "render": render, **common,
                       "mean_equipped_measured": round(statistics.mean(t["mean_equipped"] for t in timed), 2)}
                # medians of side-by-side ratios (the same seed, seconds apart)
                if beside_busy:
                    row["ratio_to_alone"] = round(statistics.median(
                        a["wall_s"] / b["wall_s"] for a, b in zip(runs[render, False], timed, strict=True)), 3)
                if render == "worker":
                    row["ratio_to_in_process"] = round(statistics.median(
                        a["wall_s"] / b["wall_s"] for a, b in zip(runs["in_process", beside_busy], timed, strict=True)), 3)
                rows.append(row)
        rows.append({**traffic_rtf(model_dir=model_dir, sumocfg=traffic_sumocfg, sim_s=traffic_sim_s, threads=threads,
                                   every=served),
                     **machine})
        idle_sim_s = 600.0  # long enough that the plugin's listener call, not timer noise, is measured
        absent = EquipPolicy(vtype="no-such-vtype")
        kinds = {"idle": {"equipped": 0}, "waiting": {"equipped": 0, "equip": absent}, "bare": {"equipped": None}}
        walls: dict[str, list[float]] = {k: [] for k in kinds}
        n_idle = max(repeats, 5)
        order = list(kinds)
        for r in range(n_idle):  # interleaved, order rotated: a slow spell hits each kind alike
            for kind in order[r % len(order):] + order[:r % len(order)]:
                walls[kind].append(_timed(model, bridge, samples=100, sim_s=idle_sim_s, seed=r, model_meta=meta,
                                          **kinds[kind])["wall_s"])
        for figure, kind in (("idle_overhead_ratio", "idle"), ("idle_overhead_ratio_waiting", "waiting")):
            # median of the ratios of runs taken side by side (same seed, seconds apart), not the ratio
            # of medians: the machine's drift over the minutes of the loop cancels within a pair
            ratios = [w / b for w, b in zip(walls[kind], walls["bare"], strict=True)]
            rows.append({"bench": "step", "figure": figure, "unit": "ratio", "equipped": 0, "n_samples": 100,
                         "value": round(statistics.median(ratios), 4),
                         "ratio_of_medians": round(statistics.median(walls[kind]) / statistics.median(walls["bare"]), 4),
                         "ratios": [round(x, 4) for x in ratios],
                         "idle_wall_s": round(statistics.median(walls[kind]), 4),
                         "bare_wall_s": round(statistics.median(walls["bare"]), 4),
                         "sim_s": idle_sim_s, "repeats": n_idle})
    return rows
