"""Where a result came from: the data used, the command that made the data, the hardware, a run's signature.

Reports, model cards, checkpoints and fold files all carry these, so a number can be traced back
to the dataset (and the ``risk-plugin generate`` command that recreates it) and to the machine it
was measured on. ``run_signature`` lists what decides a fold's results; a resumed fold must have been
made under the same one (``check_signature``), so results of different settings are never mixed.
"""
from __future__ import annotations

import json
import os
import platform
import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.config import differing_keys
from risk_plugin.errors import UserError


def dataset_facts(ds: Any, data_dir: str | Path, *, stride: int, horizon_s: float,
                  max_windows: int | None) -> dict[str, Any]:
    """Size and provenance of the windows used (for reports, model cards and checkpoints)."""
    from risk_plugin.data.dataset import read_dataset_json, read_manifest

    rows = read_manifest(data_dir)
    eps = set(ds.episode_ids)
    per: dict[str, dict[str, int]] = {}
    for r in rows:
        if r["episode_id"] in eps:
            d = per.setdefault(str(r["scenario"] or r["source"]), {"episodes": 0, "collided": 0})
            d["episodes"] += 1
            d["collided"] += int(bool(r["collided"]))
    info = read_dataset_json(data_dir)
    labels = np.asarray(ds.labels, dtype=np.float64)
    return {
        "dir": str(data_dir), "episodes": len(eps), "manifest_episodes": len(rows),
        "windows": len(ds), "collision_windows": int(labels.sum()),
        "collision_window_share": round(float(labels.mean()), 4) if len(labels) else None,
        "per_scenario": dict(sorted(per.items())), "image_size": int(ds.image_size),
        "cameras_recorded": list(info.get("config", {}).get("record", {}).get("cameras", [])),
        "stride": stride, "horizon_s": horizon_s, "max_windows": max_windows,
        "label_rule": str(getattr(ds, "label_rule", "episode")),
        "collided_episode_windows": int(np.asarray(getattr(ds, "episode_collided", labels)).sum()),
        "fingerprint": str(ds.fingerprint), "state_columns": list(getattr(ds, "state_columns", ())),
        "action_columns": list(getattr(ds, "action_columns", ())), "data_command": data_command(data_dir, info),
        "radar": info.get("config", {}).get("record", {}).get("radar"),  # the RadarConfig it was recorded with
        "road": bool(info.get("config", {}).get("record", {}).get("road")),  # ROAD_COLUMNS recorded
        "conflict": bool(info.get("config", {}).get("record", {}).get("conflict")),  # CONFLICT_COLUMNS recorded
        "vclasses": dataset_vclasses(info),
    }


def dataset_vclasses(info: Mapping[str, Any]) -> list[str] | None:
    """The vClasses of the dataset's ego vehicles, from its ``dataset.json``: the paper's scenarios and a
    factory's nets record every road user the factory drove (passenger cars and its ``vehicle_mix``);
    None where the dataset cannot say (traffic recorded from a user's own sumocfg, of any class)."""
    cfg = info.get("config", {})
    factory, traffic = cfg.get("factory"), cfg.get("traffic")
    if traffic and not factory:
        return None
    return ["passenger", *[str(c) for c, _ in (factory or {}).get("vehicle_mix") or ()]]


def data_command(data_dir: str | Path, info: Mapping[str, Any] | None = None) -> str:
    """The ``risk-plugin generate`` command that makes this dataset (from its ``dataset.json``)."""
    from risk_plugin.data.dataset import read_dataset_json

    info = info if info is not None else read_dataset_json(data_dir)
    cfg = info.get("config", {})
    rec = cfg.get("record", {})
    argv = ["risk-plugin", "generate", "--out", str(data_dir), "--episodes", str(cfg.get("episodes")),
            "--seed", str(cfg.get("seed")), "--image-size", str(rec.get("image_size")),
            "--cameras", ",".join(rec.get("cameras", []))]
    if rec.get("radar"):
        argv.append("--radar")
    if rec.get("road"):
        argv.append("--road")
    if rec.get("conflict"):
        argv.append("--conflict")
    traffic = cfg.get("traffic")
    factory = cfg.get("factory")
    if factory and traffic:
        from risk_plugin.data.factory import FactoryConfig

        d = FactoryConfig()
        argv += ["--factory-nets", str(factory.get("nets")), "--factory-seed", str(factory.get("seed"))]
        for key, flag in (("kinds", "--kinds"), ("junction_types", "--junction-types")):
            if tuple(factory.get(key) or ()) != tuple(getattr(d, key)):
                argv += [flag, ",".join(factory[key])]
        if factory.get("insert_until_s") != d.insert_until_s:
            argv += ["--insert-until", f"{factory['insert_until_s']:g}"]
        if factory.get("careless_share") != d.careless_share:
            argv += ["--factory-careless-share", f"{factory['careless_share']:g}"]
        if factory.get("careless_style", d.careless_style) != d.careless_style:
            argv += ["--careless-style", str(factory["careless_style"])]
        for key, flag in (("net_file", "--factory-net"), ("osm_file", "--factory-osm")):
            if factory.get(key):
                argv += [flag, str(factory[key])]
        if factory.get("vehicle_mix"):
            argv += ["--vehicle-mix", ",".join(f"{c}:{v:g}" for c, v in factory["vehicle_mix"])]
        if factory.get("pedestrian_period_s"):
            argv += ["--pedestrian-period", f"{factory['pedestrian_period_s']:g}"]
        argv += ["--end", f"{traffic.get('end_s'):g}", "--runs", str(traffic.get("runs"))]
    elif traffic:
        argv += ["--sumocfg", str(traffic.get("sumocfg"))]
        for key, flag in (("equip_probability", "--equip-probability"), ("equip_vtype", "--equip-vtype"),
                          ("careless_share", "--careless-share"), ("end_s", "--end"), ("runs", "--runs")):
            if traffic.get(key) not in (None, 0, 0.0, ""):
                argv += [flag, str(traffic[key])]
        if traffic.get("equip_ids"):
            argv += ["--equip-ids", ",".join(traffic["equip_ids"])]
        if traffic.get("resample"):
            argv.append("--resample")
    if traffic and (factory or traffic.get("select", "all") != "all"):  # a factory's --select defaults to events
        argv += ["--select", str(traffic.get("select"))]
        if traffic.get("select") == "events":
            argv += ["--before", f"{traffic.get('before_s'):g}", "--calm-probability",
                     f"{traffic.get('calm_probability'):g}", "--near-miss", f"{traffic.get('near_miss_m'):g}"]
    if traffic:  # which contacts labelled it collided; a corpus recorded before the rule: every contact
        argv += ["--label-truth", str(traffic.get("label_truth", "any"))]
    if factory or not traffic:
        from risk_plugin.sim.scenarios import SCENARIOS

        scen = list(cfg.get("scenarios") or [])
        if scen and tuple(scen) != tuple(SCENARIOS):
            argv += ["--scenarios", ",".join(scen)]
    return shlex.join(argv)


def hardware_info() -> dict[str, Any]:
    """Where the numbers were measured: platform, CPU model, cores, torch threads."""
    import torch

    cpu, flags = platform.processor() or "", ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu in ("", platform.machine()):
                cpu = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = line
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "amx": "amx_bf16" in flags,
            "python": platform.python_version()}


def run_signature(model_cfg: Any, train_cfg: Any, ds: Any, *, k: int, split: str, seed: int,
                  n_samples: int) -> dict[str, Any]:
    """What decides a fold's results; a resumed fold must have been made under the same signature."""
    from risk_plugin.config import to_dict

    train = {key: v for key, v in to_dict(train_cfg).items() if key not in ("threads", "num_workers")}
    return {"model_config": to_dict(model_cfg), "train_config": train, "k": k, "split": split, "seed": seed,
            "n_samples": n_samples, "dataset_fingerprint": str(ds.fingerprint), "windows": len(ds)}


def check_signature(path: Path, got: Any, want: Mapping[str, Any]) -> None:
    """UserError naming the differing settings unless fold file ``path``'s signature ``got`` is ``want``."""
    want = json.loads(json.dumps(want))
    if got == want:
        return
    got = got if isinstance(got, dict) else {}
    keys = differing_keys(got, want)
    detail = []
    for key in keys:
        a, b = got.get(key), want.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            sub = sorted(s for s in set(a) | set(b) if a.get(s) != b.get(s))
            detail.append(f"{key}.{','.join(sub)}")
        else:
            detail.append(key)
    raise UserError(f"{path} was made by a run with other settings ({'; '.join(detail)} differ); "
                    f"use another --out or delete {path.parent}")
