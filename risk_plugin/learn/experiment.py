"""The paper's camera and input studies, resumable k-fold runs, and their Markdown reports.

``risk-plugin experiment cameras`` compares one model per camera (left, dash, right) with one on
all of them; ``experiment inputs`` compares images / images+state / images+state+action on all
cameras (design.md §1; the paper's camera study feeds images only, so that is the default there).
Each configuration gets k-fold CV under the grouped split (by episode, the default) and/or the
paper's leaky random-window split, a one-way ANOVA across configurations of the per-fold accuracy
and MCC, and ``report.md`` with the tables beside the paper's numbers and figures (ROC,
reliability, per-fold values, MC-dropout histograms of 200 and 1000 passes with fitted Gaussians
at several times of a ``from_right`` and a ``headon_miss`` episode, one example per uncertainty mode).

Why resumable per fold: on 2 CPU cores a study runs for hours. Every finished fold leaves
``fold_XX.json`` (metrics, timings, episode ids, the run's *signature*), ``fold_XX.npz`` (test
predictions) and ``fold_XX/`` (its checkpoint) under ``OUT/<split>/<configuration>/``; the JSON is
written last and atomically, so it marks a complete fold. A rerun skips those folds and refuses
a directory whose signature (model/train config, k, split, seed, MC passes, data fingerprint)
differs, so results of different settings are never mixed.

Folds are computed exactly as ``risk_plugin.learn.cv.cross_validate`` does (same folds, validation
hold-out, seeds ``seed + fold`` and metrics), but fold by fold with the results kept on disk.

Histograms and mode examples use a fold model on episodes/windows of *its own test part* (the
grouped split when it was run), so the figures show held-out data.
"""
from __future__ import annotations

import json
import math
import os
import platform
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

STUDIES = ("cameras", "inputs")
SPLITS = ("episodes", "random-windows")
SPLIT_CHOICES = (*SPLITS, "both")
CAMERA_NAMES = {"left": "L mirror", "dash": "Dashcam", "right": "R mirror"}
HIST_SAMPLES = (200, 1000)
HIST_TTE_S = (4.0, 3.0, 2.0, 1.0, 0.0)
HIST_SCENARIOS = ("from_right", "headon_miss")
TABLE_METRICS = (("accuracy", "accuracy"), ("mcc", "MCC"), ("auroc", "AUROC"), ("average_precision", "AP"),
                 ("ece", "ECE"), ("mtta_s", "mTTA (s)"))

# The paper's own numbers (its V-REP data, its random-window k-fold): mean, std.
PAPER: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "cameras": {
        "left": {"accuracy": (0.7471, 0.075), "mcc": (0.5035, 0.140)},
        "dash": {"accuracy": (0.7089, 0.068), "mcc": (0.4311, 0.129)},
        "right": {"accuracy": (0.6870, 0.053), "mcc": (0.3875, 0.101)},
        "all": {"accuracy": (0.8195, 0.045), "mcc": (0.6421, 0.089)},
    },
    "inputs": {
        "images": {"accuracy": (0.8195, 0.045), "mcc": (0.6421, 0.089)},
        "images+state": {"accuracy": (0.7701, 0.045), "mcc": (0.5581, 0.084)},
        "images+state+action": {"accuracy": (0.8219, 0.079), "mcc": (0.6484, 0.152)},
    },
}
PAPER_ANOVA = {"cameras": {"accuracy": (8.039, 0.0003), "mcc": (8.262, 0.0003)},
               "inputs": {"accuracy": (2.238, 0.126), "mcc": (1.799, 0.185)}}

Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# -- configurations ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Group:
    """One configuration of a study: its name (also its directory), cameras and inputs."""

    name: str
    cameras: tuple[str, ...]
    inputs: str
    paper_key: str


def study_groups(study: str, cameras: Sequence[str], inputs: str) -> list[Group]:
    """cameras: each camera alone + all together (when more than one); inputs: the three input sets."""
    from risk_plugin.model.dpm import INPUTS

    cameras = tuple(cameras)
    if study == "cameras":
        groups = [Group(c, (c,), inputs, c) for c in cameras]
        if len(cameras) > 1:
            groups.append(Group("+".join(cameras), cameras, inputs, "all" if len(cameras) == 3 else ""))
        return groups
    if study == "inputs":
        return [Group(i, cameras, i, i) for i in INPUTS]
    raise UserError(f"unknown study {study!r}; use one of {', '.join(STUDIES)}")


def model_for(base: Any, ds: Any, cameras: Sequence[str], inputs: str) -> Any:
    """``base`` ModelConfig with cameras/inputs and the data's image size and state/action widths."""
    try:
        return replace(base, cameras=tuple(cameras), inputs=inputs, image_size=int(ds.image_size),
                       state_dim=int(ds.state_dim), action_dim=int(ds.action_dim))
    except ValueError as exc:
        raise UserError(f"model config: {exc}") from None


# -- data -------------------------------------------------------------------------------------------
def _subset_class() -> type:
    from torch.utils.data import Subset

    class WindowSubset(Subset):
        """A seeded subset of a WindowDataset's windows that keeps the attributes folds and figures read."""

        def __init__(self, dataset: Any, indices: Sequence[int], tag: str) -> None:
            super().__init__(dataset, list(indices))
            self.episode_ids = [dataset.episode_ids[i] for i in self.indices]
            self.labels = np.asarray(dataset.labels, dtype=np.float32)[self.indices]
            self.episode_collided = np.asarray(getattr(dataset, "episode_collided", dataset.labels),
                                               dtype=np.float32)[self.indices]
            self.label_rule = getattr(dataset, "label_rule", "episode")
            self.image_size, self.state_dim, self.action_dim = dataset.image_size, dataset.state_dim, dataset.action_dim
            self.fingerprint = f"{dataset.fingerprint}:{tag}"
            for name in ("state_columns", "action_columns", "data_dir", "cameras"):
                if hasattr(dataset, name):
                    setattr(self, name, getattr(dataset, name))

    return WindowSubset


def open_windows(data_dir: str | Path, cameras: Sequence[str], inputs: str, *, seq_len: int = 5, stride: int = 1,
                 horizon_s: float = 5.0, max_windows: int | None = None, seed: int = 0,
                 label_rule: str = "episode") -> Any:
    """The WindowDataset of a study configuration (UserError for a missing/empty dataset).

    ``max_windows`` keeps a seeded random subset of that many windows (the same subset for every
    configuration, since windows do not depend on cameras/inputs): a lever to make runs affordable.
    """
    import hashlib

    from risk_plugin.data.episode_io import EpisodeFileError
    from risk_plugin.data.windows import WindowDataset

    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UserError(f"data directory not found: {data_dir}")
    try:
        ds = WindowDataset(data_dir, cameras=tuple(cameras), inputs=inputs, seq_len=seq_len, stride=stride,
                           horizon_s=horizon_s, label_rule=label_rule)
    except EpisodeFileError as exc:
        raise UserError(str(exc)) from None
    if len(ds) == 0:
        n_eps = len(set(getattr(ds, "episodes", []) or []))
        raise UserError(f"dataset {data_dir} has no {seq_len}-frame windows"
                        + (f" ({n_eps} episodes)" if n_eps else " (no finished episodes in its manifest)"))
    if max_windows is not None and len(ds) > max_windows:
        idx = np.sort(np.random.default_rng(seed).permutation(len(ds))[:max_windows])
        tag = hashlib.sha256(idx.tobytes()).hexdigest()[:12]
        ds = _subset_class()(ds, idx.tolist(), f"max{max_windows}-{tag}")
    return ds


def stratified_episode_split(episode_ids: Sequence[str], labels: Sequence[float], fraction: float, *,
                             seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, holdout) window indices holding out ``fraction`` of the episodes *of each class*.

    Why not ``train.split_by_episode``: with few episodes a plain draw can hold out one class only,
    and then the validation AUROC/MCC a model card reports are undefined. Each class with at least
    two episodes gives at least one; at least one episode always stays for training.
    """
    ids = [str(e) for e in episode_ids]
    lab: dict[str, float] = {}
    for e, y in zip(ids, np.asarray(labels, dtype=np.float64).tolist(), strict=True):
        lab[e] = max(lab.get(e, 0.0), y)
    uniq = sorted(lab)
    if len(uniq) < 2:
        raise UserError(f"need at least 2 episodes to hold out a validation split, got {len(uniq)}")
    rng = np.random.default_rng(seed)
    held: set[str] = set()
    for cls in (0.0, 1.0):
        eps = [e for e in uniq if (lab[e] >= 0.5) == bool(cls)]
        if len(eps) >= 2:
            n = min(max(1, round(fraction * len(eps))), len(eps) - 1)
            held.update(rng.permutation(eps)[:n].tolist())
    if not held:  # every class has a single episode: hold out one at random
        held = {str(rng.choice(uniq))}
    if len(held) == len(uniq):
        held.discard(sorted(held)[0])
    mask = np.array([e in held for e in ids])
    return np.flatnonzero(~mask), np.flatnonzero(mask)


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
        "dir": str(Path(data_dir).resolve()), "episodes": len(eps), "manifest_episodes": len(rows),
        "windows": len(ds), "collision_windows": int(labels.sum()),
        "collision_window_share": round(float(labels.mean()), 4) if len(labels) else None,
        "per_scenario": dict(sorted(per.items())), "image_size": int(ds.image_size),
        "cameras_recorded": list(info.get("config", {}).get("record", {}).get("cameras", [])),
        "stride": stride, "horizon_s": horizon_s, "max_windows": max_windows,
        "label_rule": str(getattr(ds, "label_rule", "episode")),
        "collided_episode_windows": int(np.asarray(getattr(ds, "episode_collided", labels)).sum()),
        "fingerprint": str(ds.fingerprint), "state_columns": list(getattr(ds, "state_columns", ())),
        "action_columns": list(getattr(ds, "action_columns", ())), "data_command": data_command(data_dir, info),
    }


def data_command(data_dir: str | Path, info: Mapping[str, Any] | None = None) -> str:
    """The ``risk-plugin generate`` command that makes this dataset (from its ``dataset.json``)."""
    from risk_plugin.data.dataset import read_dataset_json

    info = info if info is not None else read_dataset_json(data_dir)
    cfg = info.get("config", {})
    rec = cfg.get("record", {})
    argv = ["risk-plugin", "generate", "--out", str(data_dir), "--episodes", str(cfg.get("episodes")),
            "--seed", str(cfg.get("seed")), "--image-size", str(rec.get("image_size")),
            "--cameras", ",".join(rec.get("cameras", []))]
    traffic = cfg.get("traffic")
    if traffic:
        argv += ["--sumocfg", str(traffic.get("sumocfg"))]
        for key, flag in (("equip_probability", "--equip-probability"), ("equip_vtype", "--equip-vtype"),
                          ("careless_share", "--careless-share"), ("end_s", "--end"), ("runs", "--runs")):
            if traffic.get(key) not in (None, 0, 0.0, ""):
                argv += [flag, str(traffic[key])]
        if traffic.get("equip_ids"):
            argv += ["--equip-ids", ",".join(traffic["equip_ids"])]
        if traffic.get("resample"):
            argv.append("--resample")
    else:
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


# -- resumable folds --------------------------------------------------------------------------------
def _write_json(path: Path, obj: Any) -> None:
    from risk_plugin.learn.evaluate import jsonable

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(jsonable(obj), indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{path} is unreadable ({exc}); delete it to redo that fold") from None


def run_signature(model_cfg: Any, train_cfg: Any, ds: Any, *, k: int, split: str, seed: int,
                  n_samples: int) -> dict[str, Any]:
    """What decides a fold's results; a resumed fold must have been made under the same signature."""
    from risk_plugin.config import to_dict

    train = {key: v for key, v in to_dict(train_cfg).items() if key not in ("threads", "num_workers")}
    return {"model_config": to_dict(model_cfg), "train_config": train, "k": k, "split": split, "seed": seed,
            "n_samples": n_samples, "dataset_fingerprint": str(ds.fingerprint), "windows": len(ds)}


def _check_signature(path: Path, got: Any, want: Mapping[str, Any]) -> None:
    want = json.loads(json.dumps(want))
    if got == want:
        return
    got = got if isinstance(got, dict) else {}
    keys = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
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


@dataclass
class FoldRun:
    """The fold documents of one configuration and how many were computed now vs read from disk."""

    docs: list[dict[str, Any]] = field(default_factory=list)
    ran: int = 0
    skipped: int = 0


def fold_name(f: int) -> str:
    return f"fold_{f:02d}"


def run_folds(out_dir: str | Path, model_cfg: Any, ds: Any, train_cfg: Any, *, k: int, split: str, seed: int,
              n_samples: int, progress: bool = False, label: str = "", log: Log | None = None,
              extra_meta: Mapping[str, Any] | None = None) -> FoldRun:
    """k-fold CV of one configuration, resumable: finished folds (``fold_XX.json``) are read, not rerun."""
    from torch.utils.data import Subset

    from risk_plugin.config import to_dict
    from risk_plugin.learn.cv import fold_indices, val_split
    from risk_plugin.learn.evaluate import compute_metrics, jsonable, predict
    from risk_plugin.learn.train import train
    from risk_plugin.model import checkpoint

    log = log or _stderr
    out_dir = Path(out_dir)
    folds = fold_indices(ds, k=k, split=split, seed=seed)  # bad k/split fail before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    sig = run_signature(model_cfg, train_cfg, ds, k=k, split=split, seed=seed, n_samples=n_samples)
    ids = [str(e) for e in ds.episode_ids]
    run = FoldRun()
    for f, (train_idx, test_idx) in enumerate(folds):
        name = fold_name(f)
        path = out_dir / f"{name}.json"
        if path.is_file():
            doc = _read_json(path)
            _check_signature(path, doc.get("signature"), sig)
            run.docs.append(doc)
            run.skipped += 1
            log(f"[{label}] fold {f + 1}/{k}: done before, skipped")
            continue
        t0 = time.perf_counter()
        tr, va = val_split(ids, train_idx, train_cfg.val_fraction, split, seed + f)
        val_ds = Subset(ds, va.tolist()) if len(va) else None
        fold_cfg = train_cfg if val_ds is not None else replace(train_cfg, val_fraction=0.0)
        model, hist = train(model_cfg, Subset(ds, tr.tolist()), val_ds, fold_cfg, seed=seed + f, progress=progress)
        t1 = time.perf_counter()
        pred = predict(model, Subset(ds, test_idx.tolist()), n_samples=n_samples, seed=seed + f,
                       bf16=train_cfg.bf16, num_workers=train_cfg.num_workers)
        metrics = compute_metrics(pred.labels, pred.p, time_to_event_s=pred.time_to_event_s,
                                  episode_ids=pred.episode_ids)
        metrics["n_samples"] = n_samples
        metrics["mean_p_std"] = float(pred.p_std.mean())
        t2 = time.perf_counter()
        epoch_s = [row["seconds"] for row in hist.epochs]
        checkpoint.save(out_dir / name, model, meta=jsonable({
            "training_data_fingerprint": hist.fingerprint, "dataset_fingerprint": str(ds.fingerprint),
            "train_config": to_dict(train_cfg), "fold": f, "k": k, "split": split, "seed": seed + f,
            "metrics": {"test": metrics}, **(extra_meta or {})}))
        np.savez_compressed(out_dir / f"{name}.npz", index=np.asarray(test_idx, dtype=np.int64), p=pred.p,
                            p_std=pred.p_std, labels=pred.labels, time_to_event_s=pred.time_to_event_s,
                            episode_ids=np.asarray(pred.episode_ids, dtype=str))
        doc = {
            "fold": f, "k": k, "split": split, "label": label, "signature": sig,
            "n_train": len(tr), "n_val": len(va), "n_test": len(test_idx),
            "train_episodes": len({ids[i] for i in tr}), "test_episodes": len({ids[i] for i in test_idx}),
            "train_episode_ids": sorted({ids[i] for i in train_idx}),
            "test_episode_ids": sorted({ids[i] for i in test_idx}),
            "best_epoch": hist.best_epoch, "epochs_run": len(hist.epochs), "stopped_early": hist.stopped_early,
            "train_seconds": t1 - t0, "eval_seconds": t2 - t1,
            "seconds_per_epoch": float(np.mean(epoch_s)) if epoch_s else None,
            "train_windows_per_second": (len(tr) / float(np.mean(epoch_s))) if epoch_s else None,
            "history": hist.epochs, "metrics": metrics, "checkpoint": name, "predictions": f"{name}.npz",
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        _write_json(path, doc)  # last: its presence marks the fold complete
        run.docs.append(json.loads(path.read_text()))
        run.ran += 1
        log(f"[{label}] fold {f + 1}/{k}: accuracy {metrics['accuracy']:.4f} MCC {metrics['mcc']:.4f} "
            f"({t1 - t0:.0f} s training, {len(hist.epochs)} epochs, {t2 - t1:.0f} s evaluation)")
    return run


def load_predictions(out_dir: str | Path, docs: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """The test predictions of all folds of one configuration, concatenated (plus a ``fold`` column)."""
    parts: dict[str, list[np.ndarray]] = {}
    for doc in docs:
        with np.load(Path(out_dir) / doc["predictions"], allow_pickle=False) as z:
            for key in z.files:
                parts.setdefault(key, []).append(z[key])
            parts.setdefault("fold", []).append(np.full(len(z["p"]), doc["fold"]))
    return {key: np.concatenate(v) for key, v in parts.items()}


def summary_of(docs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    from risk_plugin.learn.cv import summarize_folds

    # fold JSON stores NaN (e.g. AUROC of a one-class fold) as null; summarize_folds skips NaN
    return summarize_folds([{k: math.nan if v is None else v for k, v in d["metrics"].items()} for d in docs])


def anova_of(per_group: Mapping[str, Sequence[Mapping[str, Any]]], metric: str) -> dict[str, Any]:
    """One-way ANOVA of a metric's per-fold values across configurations (None F/p when undefined)."""
    from risk_plugin.learn.cv import anova

    groups = {g: [float(d["metrics"][metric]) for d in docs if d["metrics"].get(metric) is not None]
              for g, docs in per_group.items()}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # constant groups: scipy warns and returns NaN
            out = anova(groups)
    except UserError as exc:
        return {"F": None, "p": None, "error": str(exc), "groups": list(groups)}
    out["metric"] = metric
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


# -- windows of an episode file (predict, histograms) ----------------------------------------------
def frame_at(record: Any, time_s: float, seq_len: int = 5) -> int:
    """Index of the frame nearest ``time_s``; UserError outside the episode or with < seq_len frames up to it."""
    t = np.asarray(record.time_s, dtype=np.float64)
    if not len(t):
        raise UserError(f"episode {record.episode_id} has no frames")
    half = 0.5 * float(record.step_length_s)
    if not (t[0] - half <= time_s <= t[-1] + half):
        raise UserError(f"--time {time_s:g} s is outside episode {record.episode_id} "
                        f"({t[0]:.2f} .. {t[-1]:.2f} s)")
    i = int(np.argmin(np.abs(t - time_s)))
    if i + 1 < seq_len:
        raise UserError(f"--time {time_s:g} s: only {i + 1} frame(s) up to t={t[i]:.2f} s, a window needs "
                        f"{seq_len}; the earliest time is {t[seq_len - 1]:.2f} s")
    return i


def episode_window(record: Any, frame: int, cfg: Any) -> dict[str, Any]:
    """The ``seq_len``-frame window ending at ``frame`` as a batch of one, in the model's camera order."""
    import torch

    lo, hi = frame - cfg.seq_len + 1, frame + 1
    imgs = np.stack([record.images[c][lo:hi] for c in cfg.cameras])  # K, T, H, W, 3
    batch: dict[str, Any] = {"images": torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 1, 4, 2, 3)))[None]}
    batch["state"] = torch.from_numpy(np.asarray(record.state[lo:hi], dtype=np.float32))[None]
    batch["action"] = torch.from_numpy(np.asarray(record.action[lo:hi], dtype=np.float32))[None]
    return batch


def check_episode(meta: Mapping[str, Any], record: Any) -> None:
    """UserError (one line) unless the episode provides what the checkpoint needs."""
    from risk_plugin.model.checkpoint import check_compatible

    cfg = meta["model_config"]
    if not record.images:
        raise UserError(f"episode {record.episode_id} has no camera images (recorded without rendering)")
    if any(c not in record.images for c in cfg.cameras):
        check_compatible(meta, cameras=tuple(record.images))
    size = int(next(iter(record.images.values())).shape[1])
    check_compatible(meta, image_size=size)
    for kind, dim, have in (("state", cfg.state_dim, record.state_columns),
                            ("action", cfg.action_dim, record.action_columns)):
        want = meta.get(f"{kind}_columns")
        if want is not None and list(want) != list(have):
            raise UserError(f"the model was trained on {kind} columns {','.join(want)} but the episode has "
                            f"{','.join(have)}")
        if len(have) != dim and (cfg.uses_state if kind == "state" else cfg.uses_action):
            raise UserError(f"the model expects {dim} {kind} columns, the episode has {len(have)}")


def _frames_image(images: Any) -> np.ndarray:
    """Last frame of each camera side by side: uint8 [K, T, 3, H, W] tensor/array -> H x K*W x 3."""
    a = np.asarray(images)
    return np.concatenate([a[k, -1].transpose(1, 2, 0) for k in range(a.shape[0])], axis=1)


def _mc(model: Any, batch: Mapping[str, Any], n: int, seed: int, bf16: bool) -> np.ndarray:
    from risk_plugin.model.dpm import mc_predict

    return mc_predict(model, batch, n, seed=seed, bf16=bf16, max_rows=8192).numpy()


def episode_series(model: Any, meta: Mapping[str, Any], record: Any, *, tte_s: Sequence[float] = HIST_TTE_S,
                   counts: Sequence[int] = HIST_SAMPLES, seed: int = 0, bf16: bool = False) -> list[dict[str, Any]]:
    """MC histograms (``counts`` passes, independent draws) at the frames nearest ``tte_s`` before the event."""
    from risk_plugin.model.uncertainty import RiskEstimate

    cfg = meta["model_config"]
    tte = np.asarray(record.time_to_event_s, dtype=np.float64)
    cols, used = [], set()
    for target in tte_s:
        frame = int(np.argmin(np.abs(tte - target)))
        if frame + 1 < cfg.seq_len or frame in used:
            continue
        used.add(frame)
        batch = episode_window(record, frame, cfg)
        probs = {n: _mc(model, batch, n, seed + 7919 * n + frame, bf16)[:, 0] for n in counts}
        est = {n: RiskEstimate.from_samples(p) for n, p in probs.items()}
        what = "collision" if record.collided else "closest approach"
        cols.append({"title": f"t={float(record.time_s[frame]):.2f} s ({tte[frame]:.2f} s before {what})",
                     "image": _frames_image(batch["images"][0]), "probs": probs,
                     "notes": {n: f"mode {e.mode}" for n, e in est.items()},
                     "time_s": float(record.time_s[frame]), "time_to_event_s": float(tte[frame]),
                     "estimates": {str(n): e.to_dict() for n, e in est.items()}})
    return cols


def find_mode_examples(model: Any, ds: Any, indices: Sequence[int], *, n_search: int = 200,
                       counts: Sequence[int] = HIST_SAMPLES, max_windows: int = 1000, seed: int = 0,
                       bf16: bool = False) -> list[dict[str, Any]]:
    """The most certain, most uncertain and most conflicting window among ``indices`` (MC, ``n_search`` passes).

    certain: smallest pass std among windows the rule calls certain; uncertain: largest pass std
    among "uncertain" ones; conflicting: largest Ashman D among "conflicting" ones. When no window
    meets a mode's rule the closest one is shown and marked so (largest std / largest D).
    """
    import torch
    from torch.utils.data import Subset

    from risk_plugin.learn.train import make_loader
    from risk_plugin.model.uncertainty import RiskEstimate, summarize_arrays

    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) > max_windows:
        idx = idx[np.linspace(0, len(idx) - 1, max_windows).round().astype(int)]
    probs = []
    for i, batch in enumerate(make_loader(Subset(ds, idx.tolist()), 16, num_workers=0)):
        probs.append(_mc(model, batch, n_search, seed + i, bf16))
    p = np.concatenate(probs, axis=1)  # [n_search, V]
    a = summarize_arrays(p)
    modes, std, d = a["mode"], a["p_std"], a["ashman_d"]
    picks: list[tuple[str, int, bool]] = []
    for mode, score in (("certain", -std), ("uncertain", std), ("conflicting", d)):
        sel = np.flatnonzero(modes == mode)
        met = len(sel) > 0
        pool = sel if met else np.arange(len(idx))
        picks.append((mode, int(pool[np.argmax(score[pool])]), met))
    out = []
    for mode, j, met in picks:
        item = ds[int(idx[j])]
        batch = {k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v]) for k, v in item.items()}
        shown = {n_search: p[:, j]}
        for n in counts:
            if n != n_search:
                shown[n] = _mc(model, batch, n, seed + 104729 + j, bf16)[:, 0]
        est = {n: RiskEstimate.from_samples(v) for n, v in shown.items()}
        tte, label = float(item["time_to_event_s"]), int(float(item["label"]) >= 0.5)
        title = f"{mode}{'' if met else ' (none met the rule: closest)'}\n{item['episode_id']}, {tte:.2f} s before, label {label}"
        out.append({"mode": mode, "rule_met": met, "window": int(idx[j]), "episode_id": str(item["episode_id"]),
                    "time_to_event_s": tte, "label": label, "title": title, "image": _frames_image(item["images"]),
                    "probs": shown, "notes": {n: f"mode {e.mode}" for n, e in est.items()},
                    "estimates": {str(n): e.to_dict() for n, e in est.items()},
                    "searched": int(len(idx)), "counts": {m: int((modes == m).sum()) for m in ("certain", "uncertain", "conflicting")}})
    return out


# -- the study --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExperimentConfig:
    """Everything ``run_experiment`` needs; ``model``/``train`` are the base ModelConfig/TrainConfig."""

    study: str
    data_dir: str
    cameras: tuple[str, ...]
    inputs: str
    model: Any
    train: Any
    splits: tuple[str, ...] = ("episodes",)
    k: int = 10
    seed: int = 0
    n_samples: int = 100
    stride: int = 1
    horizon_s: float = 5.0
    max_windows: int | None = None
    hist_samples: tuple[int, ...] = HIST_SAMPLES
    hist_tte_s: tuple[float, ...] = HIST_TTE_S
    mode_search_windows: int = 1000
    figures: bool = True


def _hist_group(study: str, groups: Sequence[Group]) -> Group:
    if study == "cameras":
        return max(groups, key=lambda g: len(g.cameras))
    return next(g for g in groups if g.inputs == "images+state+action")


def _pooled_curves(out: Path, split: str, groups: Sequence[Group], runs: Mapping[str, FoldRun]) -> dict[str, Any]:
    return {g.name: load_predictions(out / split / g.name, runs[g.name].docs) for g in groups}


def _per_scenario_accuracy(pooled: Mapping[str, Mapping[str, np.ndarray]],
                           scenario_of: Mapping[str, str]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for g, pr in pooled.items():
        scen = np.array([scenario_of.get(str(e), "?") for e in pr["episode_ids"]])
        correct = (pr["p"] >= 0.5) == (pr["labels"] >= 0.5)
        out[g] = {s: float(correct[scen == s].mean()) for s in sorted(set(scen.tolist()))}
    return out


def run_experiment(cfg: ExperimentConfig, out: str | Path, *, command: str, progress: bool = False,
                   log: Log | None = None) -> dict[str, Any]:
    """Run (or resume) a study into ``out``; writes ``results.json`` and ``report.md``; returns a summary."""
    from risk_plugin.config import to_dict
    from risk_plugin.data.dataset import read_manifest
    from risk_plugin.data.episode_io import EpisodeFileError, read_episode
    from risk_plugin.learn.cv import fold_indices
    from risk_plugin.model import checkpoint

    log = log or _stderr
    t_start = time.perf_counter()
    started = datetime.now(UTC).isoformat(timespec="seconds")
    out = Path(out)
    groups = study_groups(cfg.study, cfg.cameras, cfg.inputs)
    # everything that can fail on bad input fails here, before hours of training
    datasets = {g.name: open_windows(cfg.data_dir, g.cameras, g.inputs, seq_len=cfg.model.seq_len,
                                     stride=cfg.stride, horizon_s=cfg.horizon_s, max_windows=cfg.max_windows,
                                     seed=cfg.seed) for g in groups}
    models = {g.name: model_for(cfg.model, datasets[g.name], g.cameras, g.inputs) for g in groups}
    first = datasets[groups[0].name]
    for split in cfg.splits:
        fold_indices(first, k=cfg.k, split=split, seed=cfg.seed)
    facts = dataset_facts(first, cfg.data_dir, stride=cfg.stride, horizon_s=cfg.horizon_s,
                          max_windows=cfg.max_windows)
    facts.pop("fingerprint")  # differs per configuration (cameras/inputs are part of it)
    marker = out / "study.json"
    if marker.is_file() and _read_json(marker).get("study") != cfg.study:
        raise UserError(f"{out} holds the {_read_json(marker).get('study')} study; use another --out")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(marker, {"study": cfg.study, "groups": [g.name for g in groups]})

    runs: dict[str, dict[str, FoldRun]] = {}
    for split in cfg.splits:
        runs[split] = {}
        for g in groups:
            ds = datasets[g.name]
            runs[split][g.name] = run_folds(
                out / split / g.name, models[g.name], ds, cfg.train, k=cfg.k, split=split, seed=cfg.seed,
                n_samples=cfg.n_samples, progress=progress, label=f"{cfg.study}/{split}/{g.name}", log=log,
                extra_meta={"dataset_dir": facts["dir"], "state_columns": facts["state_columns"],
                            "action_columns": facts["action_columns"], "study": cfg.study, "group": g.name})
    rows = read_manifest(cfg.data_dir)
    scenario_of = {r["episode_id"]: str(r["scenario"] or r["source"]) for r in rows}
    file_of = {r["episode_id"]: Path(cfg.data_dir) / r["file"] for r in rows}

    results: dict[str, Any] = {"splits": {}}
    fig_dir = out / "figures"
    for split in cfg.splits:
        per_group = {g: r.docs for g, r in runs[split].items()}
        pooled = _pooled_curves(out, split, groups, runs[split])
        entry: dict[str, Any] = {
            "groups": {g.name: {"cameras": list(g.cameras), "inputs": g.inputs, "summary": summary_of(per_group[g.name]),
                                "folds": [_fold_row(d) for d in per_group[g.name]]} for g in groups},
            "anova": {m: anova_of(per_group, m) for m in ("accuracy", "mcc")},
            "per_scenario_accuracy": _per_scenario_accuracy(pooled, scenario_of),
            "figures": {},
        }
        if cfg.figures:
            from risk_plugin.learn import figures as rf

            curves = {g: (pr["labels"], pr["p"]) for g, pr in pooled.items()}
            entry["figures"] = {
                "roc": str(rf.roc_figure(curves, fig_dir / f"roc_{split}.png",
                                         title=f"ROC, {cfg.study} study, split {split} (pooled test folds)")
                           .relative_to(out)),
                "reliability": str(rf.reliability_figure(curves, fig_dir / f"reliability_{split}.png",
                                                         title=f"Reliability, split {split}").relative_to(out)),
                "per_fold": str(rf.per_fold_figure(
                    {g: {m: [d["metrics"].get(m) for d in docs] for m in ("accuracy", "mcc", "auroc", "ece")}
                     for g, docs in per_group.items()}, fig_dir / f"per_fold_{split}.png",
                    title=f"per-fold test metrics, split {split}").relative_to(out)),
            }
        results["splits"][split] = entry

    # MC histograms and uncertainty modes: held-out data of the all-camera (full-input) configuration
    hg = _hist_group(cfg.study, groups)
    hsplit = "episodes" if "episodes" in cfg.splits else cfg.splits[0]
    hdocs = runs[hsplit][hg.name].docs
    hdir = out / hsplit / hg.name
    histograms: list[dict[str, Any]] = []
    modes: list[dict[str, Any]] = []
    if cfg.figures:
        from risk_plugin.learn import figures as rf

        for scenario in HIST_SCENARIOS:
            pick = next(((d, e) for d in hdocs for e in d["test_episode_ids"] if scenario_of.get(e) == scenario), None)
            if pick is None:
                histograms.append({"scenario": scenario, "missing": f"no {scenario} episode in the data"})
                continue
            doc, eid = pick
            model, meta = checkpoint.load(hdir / doc["checkpoint"])
            try:
                record = read_episode(file_of[eid])
            except EpisodeFileError as exc:
                raise UserError(str(exc)) from None
            cols = episode_series(model, meta, record, tte_s=cfg.hist_tte_s, counts=cfg.hist_samples,
                                  seed=cfg.seed + 1000, bf16=cfg.train.bf16)
            path = rf.histogram_grid(cols, fig_dir / f"histograms_{scenario}.png",
                                     title=f"{scenario} episode {eid} ({'collision' if record.collided else 'no collision'}), "
                                           f"model {hg.name} fold {doc['fold']} (held out), MC passes "
                                           f"{' and '.join(map(str, cfg.hist_samples))}")
            histograms.append({"scenario": scenario, "episode_id": eid, "collided": bool(record.collided),
                               "fold": doc["fold"], "figure": str(path.relative_to(out)),
                               "times": [{k: c[k] for k in ("time_s", "time_to_event_s", "estimates")} for c in cols]})
        doc0 = hdocs[0]
        with np.load(hdir / doc0["predictions"], allow_pickle=False) as z:
            test_idx = z["index"]
        model, meta = checkpoint.load(hdir / doc0["checkpoint"])
        modes = find_mode_examples(model, datasets[hg.name], test_idx, n_search=min(cfg.hist_samples),
                                   counts=cfg.hist_samples, max_windows=cfg.mode_search_windows,
                                   seed=cfg.seed + 2000, bf16=cfg.train.bf16)
        path = rf.histogram_grid(modes, fig_dir / "uncertainty_modes.png",
                                 title=f"the three kinds of output, model {hg.name} fold {doc0['fold']} "
                                       f"(held-out windows, split {hsplit})")
        modes = [{k: v for k, v in m.items() if k not in ("image", "probs", "notes", "title")} | {"fold": doc0["fold"]}
                 for m in modes]
        results["uncertainty_modes_figure"] = str(path.relative_to(out))
    results["histograms"] = histograms
    results["uncertainty_modes"] = modes

    ran = sum(r.ran for s in runs.values() for r in s.values())
    skipped = sum(r.skipped for s in runs.values() for r in s.values())
    wall = time.perf_counter() - t_start
    log_path = out / "invocations.json"
    invocations = _read_json(log_path) if log_path.is_file() else []
    invocations.append({"started": started, "command": command, "wall_s": round(wall, 1), "folds_run": ran,
                        "folds_skipped": skipped})
    _write_json(log_path, invocations)
    compute_s = sum(d["train_seconds"] + d["eval_seconds"] for s in runs.values() for r in s.values() for d in r.docs)
    results.update({
        "study": cfg.study, "command": command, "dataset": facts, "hardware": hardware_info(),
        "settings": {"k": cfg.k, "splits": list(cfg.splits), "seed": cfg.seed, "mc_samples_eval": cfg.n_samples,
                     "stride": cfg.stride, "horizon_s": cfg.horizon_s, "max_windows": cfg.max_windows,
                     "hist_samples": list(cfg.hist_samples), "hist_tte_s": list(cfg.hist_tte_s),
                     "model_config": to_dict(cfg.model), "train_config": to_dict(cfg.train),
                     "groups": [{"name": g.name, "cameras": list(g.cameras), "inputs": g.inputs, "paper_key": g.paper_key}
                                for g in groups]},
        "wall_s": wall, "wall_s_all_invocations": sum(i["wall_s"] for i in invocations[:-1]) + wall,
        "invocations": len(invocations), "fold_compute_s": compute_s, "folds_run": ran, "folds_skipped": skipped,
        "histogram_model": {"group": hg.name, "split": hsplit},
    })
    _write_json(out / "results.json", results)
    (out / "report.md").write_text(experiment_markdown(results))
    return results


def _fold_row(doc: Mapping[str, Any]) -> dict[str, Any]:
    keep = ("fold", "n_train", "n_val", "n_test", "test_episodes", "best_epoch", "epochs_run", "train_seconds",
            "eval_seconds", "seconds_per_epoch", "train_windows_per_second")
    return {**{k: doc.get(k) for k in keep}, "metrics": doc["metrics"]}


# -- Markdown ---------------------------------------------------------------------------------------
def _f(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _pm(s: Mapping[str, Any] | None, nd: int = 3) -> str:
    if not s or s.get("mean") is None or not math.isfinite(s["mean"]):
        return "n/a"
    return f"{s['mean']:.{nd}f} ± {s['std']:.{nd}f}"


def _p_value(p: Any) -> str:
    if p is None:
        return "n/a"
    return f"{p:.2e}" if p < 1e-3 else f"{p:.4f}"


def _paper_cell(study: str, group: str, metric: str) -> str:
    v = PAPER.get(study, {}).get(group, {}).get(metric)
    return f"{v[0]:.4f} ± {v[1]:.3f}" if v else "—"


def fold_table(groups: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Markdown per-fold table (one row per configuration and fold)."""
    lines = ["| configuration | fold | test windows | test episodes | accuracy | MCC | AUROC | AP | ECE | mTTA (s) "
             "| best/run epochs | train s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for g, folds in groups.items():
        for d in folds:
            m = d["metrics"]
            lines.append(f"| {g} | {d['fold']} | {d['n_test']} | {d['test_episodes']} | {_f(m.get('accuracy'), 4)} | "
                         f"{_f(m.get('mcc'), 4)} | {_f(m.get('auroc'))} | {_f(m.get('average_precision'))} | "
                         f"{_f(m.get('ece'))} | {_f(m.get('mtta_s'), 2)} | {d.get('best_epoch')}/{d.get('epochs_run')} | "
                         f"{_f(d.get('train_seconds'), 0)} |")
    return lines


def summary_table(groups: Mapping[str, Mapping[str, Any]], study: str | None = None,
                  paper_keys: Mapping[str, str] | None = None) -> list[str]:
    """Markdown mean ± std table; with ``study``, the paper's accuracy and MCC beside ours."""
    head = "| configuration | " + " | ".join(label for _, label in TABLE_METRICS)
    sep = "|---|" + "---:|" * len(TABLE_METRICS)
    if study:
        head += " | paper accuracy | paper MCC"
        sep += "---:|---:|"
    lines = [head + " |", sep]
    for g, entry in groups.items():
        s = entry["summary"]
        cells = [_pm(s.get(key), 2 if key == "mtta_s" else 4 if key in ("accuracy", "mcc") else 3)
                 for key, _ in TABLE_METRICS]
        if study:
            pk = (paper_keys or {}).get(g, g)
            cells += [_paper_cell(study, pk, "accuracy"), _paper_cell(study, pk, "mcc")]
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    return lines


def _anova_line(study: str, metric: str, a: Mapping[str, Any]) -> str:
    paper = PAPER_ANOVA.get(study, {}).get(metric)
    ours = (f"F = {_f(a.get('F'))}, p = {_p_value(a.get('p'))} (df {a.get('df_between')}, {a.get('df_within')})"
            if a.get("F") is not None else f"not defined ({a.get('error') or 'constant per-fold values'})")
    ref = f"; paper: F = {paper[0]}, p = {paper[1]}" if paper else ""
    return f"- ANOVA (one-way, per-fold {metric}): {ours}{ref}"


def experiment_markdown(r: Mapping[str, Any]) -> str:
    """``report.md`` of a study from its ``results.json`` content."""
    study, ds, hw, st = r["study"], r["dataset"], r["hardware"], r["settings"]
    paper_keys = {g["name"]: g["paper_key"] for g in st["groups"]}
    title = {"cameras": "Camera study", "inputs": "Input study"}[study]
    per_scenario = ", ".join(f"{name}: {v['episodes']} ({v['collided']} collided)"
                             for name, v in ds["per_scenario"].items())
    mc = st["model_config"]
    tc = st["train_config"]
    lines = [f"# {title}: DPM k-fold cross-validation", "",
             f"Command: `{r['command']}`", "",
             f"- Dataset: `{ds['dir']}`, {ds['episodes']} episodes ({per_scenario}), "
             f"{ds['windows']} windows of 5 frames (stride {ds['stride']}, last {ds['horizon_s']:g} s before the event"
             f"{', at most ' + str(ds['max_windows']) + ' windows' if ds['max_windows'] else ''}), "
             f"{ds['collision_windows']} collision windows ({_f(ds['collision_window_share'])}), {ds['image_size']}x{ds['image_size']} images, "
             f"cameras recorded {','.join(ds['cameras_recorded'])}.",
             f"- Data made by: `{ds['data_command']}`",
             f"- Hardware: {hw['platform']}, {hw['cpu']}, os.cpu_count() = {hw['cpu_count']}, torch threads "
             f"{hw['torch_threads']}, torch {hw['torch']} ({hw['cpu_capability']}, AMX {'yes' if hw['amx'] else 'no'}), "
             f"Python {hw['python']}.",
             f"- Wall time: {r['wall_s']:.0f} s this invocation ({r['folds_run']} folds trained, {r['folds_skipped']} "
             f"read from earlier runs); {r['wall_s_all_invocations']:.0f} s over {r['invocations']} invocation(s); "
             f"training + evaluation summed over all folds {r['fold_compute_s']:.0f} s.",
             f"- Settings: k = {st['k']}, seed {st['seed']}, up to {tc['epochs']} epochs (patience {tc['patience']}, "
             f"batch {tc['batch_size']}, lr {tc['lr']}, validation {tc['val_fraction']:g} of each fold's training part), "
             f"test metrics from the MC mean of {st['mc_samples_eval']} passes (0 = deterministic net), bf16 {tc['bf16']}; "
             f"model: stem stride {mc['stem_stride']}, {mc['stem_channels']} stem channels, {mc['filters']} ConvLSTM filters x "
             f"{mc['layers']} layer(s), kernel {mc['kernel']}, dropout {mc['dropout']}, LSTM {mc['lstm_hidden']}, head {mc['head_hidden']}.",
             "- Configurations: " + "; ".join(f"**{g['name']}** = cameras {','.join(g['cameras'])}, inputs {g['inputs']}"
                                               for g in st["groups"]) + ".",
             "",
             "The paper's numbers are from its own V-REP data and its random-window split, so they are a reference "
             "point, not a like-for-like comparison. Our default split groups windows by episode (no episode is on "
             "both sides of a fold); `random-windows` is the paper's split, which lets near-identical neighbouring "
             "windows of one episode sit in training and test. Std is over folds (population std, as the paper).",
             ""]
    for split, e in r["splits"].items():
        name = "grouped by episode" if split == "episodes" else "random windows (the paper's leaky split)"
        lines += [f"## Split: {split} — {name}", ""]
        lines += summary_table(e["groups"], study, paper_keys)
        lines.append("")
        lines += [_anova_line(study, m, e["anova"][m]) for m in ("accuracy", "mcc")]
        lines.append("")
        if e.get("figures"):
            f = e["figures"]
            lines += [f"![ROC]({f['roc']}) ![reliability]({f['reliability']})", "",
                      f"![per-fold metrics]({f['per_fold']})", ""]
        scen = e.get("per_scenario_accuracy") or {}
        names = sorted({s for v in scen.values() for s in v})
        if names:
            lines += ["Accuracy per scenario (test windows pooled over folds):", "",
                      "| configuration | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
            lines += [f"| {g} | " + " | ".join(_f(v.get(s)) for s in names) + " |" for g, v in scen.items()]
            lines.append("")
        lines += ["### Per fold", ""]
        lines += fold_table({g: v["folds"] for g, v in e["groups"].items()})
        lines.append("")
    hm = r.get("histogram_model", {})
    if r.get("histograms"):
        lines += ["## MC-dropout histograms (the paper's figures)", "",
                  f"Model: configuration **{hm.get('group')}**, split {hm.get('split')}, the fold whose test part holds "
                  f"the episode (so the episode was not trained on). Independent draws of "
                  f"{' and '.join(str(n) for n in st['hist_samples'])} stochastic passes per time; black: the fitted "
                  f"Gaussian (maximum likelihood).", ""]
        for h in r["histograms"]:
            if "missing" in h:
                lines += [f"- {h['scenario']}: {h['missing']}", ""]
                continue
            lines += [f"### {h['scenario']}: episode {h['episode_id']} ({'collision' if h['collided'] else 'no collision'}), "
                      f"fold {h['fold']}", "", f"![{h['scenario']}]({h['figure']})", "",
                      "| t (s) | before event (s) | " + _estimate_header(st["hist_samples"]),
                      "|---:|---:|" + "---:|---|" * len(st["hist_samples"])]
            for t in h["times"]:
                lines.append(f"| {t['time_s']:.2f} | {t['time_to_event_s']:.2f} | "
                             + _estimate_cells(t["estimates"], st["hist_samples"]))
            lines.append("")
    if r.get("uncertainty_modes"):
        m0 = r["uncertainty_modes"][0]
        lines += ["## The three kinds of output", "",
                  f"Searched {m0['searched']} held-out windows (fold {m0['fold']}) with {min(st['hist_samples'])} passes each "
                  f"(modes found: {', '.join(f'{k} {v}' for k, v in m0['counts'].items())}); shown: the most certain "
                  "(smallest pass std), the most uncertain (largest std) and the most conflicting (largest Ashman D) "
                  "window, each with a fresh draw of the larger pass count.", "",
                  f"![uncertainty modes]({r['uncertainty_modes_figure']})", "",
                  "| mode | rule met | episode | before event (s) | label | " + _estimate_header(st["hist_samples"]),
                  "|---|---|---|---:|---:|" + "---:|---|" * len(st["hist_samples"])]
        for m in r["uncertainty_modes"]:
            lines.append(f"| {m['mode']} | {'yes' if m['rule_met'] else 'no'} | {m['episode_id']} | "
                         f"{m['time_to_event_s']:.2f} | {m['label']} | "
                         + _estimate_cells(m["estimates"], st["hist_samples"]))
        lines.append("")
    return "\n".join(lines) + "\n"


def _estimate_header(hist_samples: Sequence[int]) -> str:
    """The right-hand header cells of a table with one (p_mean ± p_std, mode) pair per pass count."""
    return " | ".join(f"p_mean ± p_std ({n}) | mode ({n})" for n in hist_samples) + " |"


def _estimate_cells(estimates: Mapping[str, Mapping[str, Any]], hist_samples: Sequence[int]) -> str:
    """The matching row cells, from ``estimates`` keyed by the pass count as a string."""
    cells: list[str] = []
    for n in hist_samples:
        e = estimates[str(n)]
        cells += [f"{e['p_mean']:.3f} ± {e['p_std']:.3f}", e["mode"]]
    return " | ".join(cells) + " |"


# -- cv -----------------------------------------------------------------------------------------------
def cv_markdown(result: Mapping[str, Any]) -> str:
    """``cv.md``: per-fold table and the mean ± std row."""
    tc, mc = result["train_config"], result["model_config"]
    lines = [f"# {result['k']}-fold cross-validation, split {result['split']}", "",
             f"Command: `{result['command']}`", "",
             f"- Dataset: `{result['dataset']['dir']}`, {result['dataset']['episodes']} episodes, "
             f"{result['dataset']['windows']} windows; cameras {','.join(result['cameras'])}, inputs {result['inputs']}.",
             f"- Hardware: {result['hardware']['platform']}, {result['hardware']['cpu']}, os.cpu_count() = "
             f"{result['hardware']['cpu_count']}, torch threads {result['hardware']['torch_threads']}; wall time "
             f"{result['wall_s']:.0f} s ({result['folds_run']} folds trained now, {result['folds_skipped']} resumed).",
             f"- Settings: up to {tc['epochs']} epochs (patience {tc['patience']}, batch {tc['batch_size']}, lr {tc['lr']}), "
             f"test metrics from the MC mean of {result['mc_samples_eval']} passes; model: stem stride {mc['stem_stride']}, "
             f"{mc['filters']} filters x {mc['layers']} layer(s), dropout {mc['dropout']}.", ""]
    lines += fold_table({"model": result["folds"]})
    lines += ["", "Mean ± std over folds:", ""]
    lines += summary_table({"model": {"summary": result["summary"]}})
    return "\n".join(lines) + "\n"


def run_cv(*, data_dir: str, cameras: Sequence[str], inputs: str, model: Any, train: Any, k: int, split: str,
           seed: int, n_samples: int, stride: int, horizon_s: float, max_windows: int | None, out: str | Path,
           command: str, progress: bool = False, figures: bool = True, log: Log | None = None) -> dict[str, Any]:
    """``risk-plugin cv``: resumable folds into ``out`` + ``cv.json``/``cv.md`` (+ ROC/reliability PNGs)."""
    t0 = time.perf_counter()
    out = Path(out)
    ds = open_windows(data_dir, cameras, inputs, seq_len=model.seq_len, stride=stride, horizon_s=horizon_s,
                      max_windows=max_windows, seed=seed)
    mcfg = model_for(model, ds, cameras, inputs)
    facts = dataset_facts(ds, data_dir, stride=stride, horizon_s=horizon_s, max_windows=max_windows)
    run = run_folds(out, mcfg, ds, train, k=k, split=split, seed=seed, n_samples=n_samples, progress=progress,
                    label=f"cv/{split}", log=log,
                    extra_meta={"dataset_dir": facts["dir"], "state_columns": facts["state_columns"],
                                "action_columns": facts["action_columns"]})
    from risk_plugin.config import to_dict

    result: dict[str, Any] = {
        "split": split, "k": k, "seed": seed, "cameras": list(cameras), "inputs": inputs, "command": command,
        "folds": [_fold_row(d) for d in run.docs], "summary": summary_of(run.docs), "dataset": facts,
        "model_config": to_dict(mcfg), "train_config": to_dict(train), "mc_samples_eval": n_samples,
        "hardware": hardware_info(), "folds_run": run.ran, "folds_skipped": run.skipped,
    }
    if figures:
        from risk_plugin.learn import figures as rf

        pr = load_predictions(out, run.docs)
        curves = {f"{k}-fold {split}": (pr["labels"], pr["p"])}
        result["figures"] = {"roc": str(rf.roc_figure(curves, out / "roc.png", title="ROC (pooled test folds)").name),
                             "reliability": str(rf.reliability_figure(curves, out / "reliability.png",
                                                                      title="Reliability (pooled test folds)").name)}
    result["wall_s"] = time.perf_counter() - t0
    _write_json(out / "cv.json", result)
    (out / "cv.md").write_text(cv_markdown(result))
    return result


# -- model card -------------------------------------------------------------------------------------
def model_card_markdown(meta: Mapping[str, Any], *, n_params: int, weights_bytes: int) -> str:
    """``MODEL_CARD.md`` of a trained checkpoint: what it is, what it saw, how good, where it breaks."""
    cfg = meta["model_config"]
    ds = meta.get("dataset", {})
    tc = meta.get("train_config", {})
    hist = meta.get("history", {})
    m = (meta.get("metrics") or {}).get("validation") or {}
    n_mc = (meta.get("metrics") or {}).get("mc_samples")
    hw = meta.get("hardware", {})
    per = ", ".join(f"{s}: {v['episodes']} ({v['collided']} collided)" for s, v in ds.get("per_scenario", {}).items())
    rows = [("accuracy", "accuracy", 4), ("mcc", "MCC", 4), ("auroc", "AUROC", 4), ("average_precision", "AP", 4),
            ("brier", "Brier", 4), ("ece", "ECE (15 bins)", 4), ("mtta_s", "mTTA (s)", 2),
            ("tta_r80_s", "TTA at 80 % episode recall (s)", 2), ("episode_recall", "collision episodes detected", 3),
            ("mean_p_std", "mean MC std", 4)]
    lines = [
        f"# Model card: DPM ({','.join(cfg.cameras)}; {cfg.inputs})", "",
        f"risk-plugin {meta.get('project_version')} (torch {meta.get('torch_version')}). Files: `model.safetensors` "
        f"({weights_bytes / 1024:.0f} KiB, {n_params} parameters) + `model.json`.", "",
        "## What it is", "",
        "The Deep Predictive Model of Strickland et al. (2018): one peephole ConvLSTM branch per camera "
        f"({', '.join(cfg.cameras)}, {cfg.image_size}x{cfg.image_size} RGB, patchify stem stride {cfg.stem_stride}, "
        f"{cfg.filters} filters x {cfg.layers} layer(s))"
        + (f", an LSTM branch for {'state and action' if cfg.uses_action else 'state'} ({cfg.lstm_hidden} units)"
           if cfg.uses_state else "")
        + f", fused into a collision probability for a window of {cfg.seq_len} frames at 20 Hz. Gal dropout "
        f"(rate {cfg.dropout}) on inputs, recurrent connections and outputs, fixed over the time steps of a pass: "
        "run it with many stochastic passes (`mc_predict`, e.g. 100-1000) and read the mean, spread and mode "
        "(certain / uncertain / conflicting).", "",
        "## Training data", "",
        f"- Dataset `{ds.get('dir')}` ({ds.get('manifest_episodes')} episodes; fingerprint of the windows used "
        f"`{meta.get('dataset_fingerprint')}`, training windows `{meta.get('training_data_fingerprint')}`).",
        f"- Made by: `{meta.get('data_command') or ds.get('data_command')}`",
        (f"- {ds.get('episodes')} episodes ({per}); {ds.get('windows')} windows (stride {ds.get('stride')}, the last "
         f"{ds.get('horizon_s')} s before each episode's event"
         + (f", at most {ds['max_windows']} windows" if ds.get("max_windows") else "") + "), "
         f"{ds.get('collision_windows')} of them from collision episodes."
         if ds.get("label_rule", "episode") == "episode" else
         f"- {ds.get('episodes')} episodes ({per}); {ds.get('windows')} windows (stride {ds.get('stride')}) from the "
         "whole of each episode, labelled by the *online* rule: 1 when a collision follows within "
         f"{ds.get('horizon_s')} s of the window's last frame (windows after a collision dropped)"
         + (f", at most {ds['max_windows']} windows" if ds.get("max_windows") else "") + "; "
         f"{ds.get('collision_windows')} windows labelled 1, {ds.get('collided_episode_windows')} from collision "
         "episodes."),
        f"- Split by episode: {ds.get('train_episodes')} episodes ({ds.get('train_windows')} windows) for training, "
        f"{ds.get('val_episodes')} episodes ({ds.get('val_windows')} windows) held out for early stopping and the "
        "metrics below.", "",
        "## Training", "",
        f"- Command: `{meta.get('command')}`",
        *([f"- Started from the weights of `{meta['init_from']['dir']}`, which was trained by "
           f"`{meta['init_from'].get('command')}`" + (f" (itself started from `{meta['init_from']['init_from']}`)"
                                                      if meta["init_from"].get("init_from") else "") + "."]
          if meta.get("init_from") else []),
        f"- Adam lr {tc.get('lr')}, batch {tc.get('batch_size')}, class-balanced BCE (pos_weight "
        f"{_f(hist.get('pos_weight'))}), up to {tc.get('epochs')} epochs with patience {tc.get('patience')}: "
        f"{len(hist.get('epochs', []))} run, best epoch {hist.get('best_epoch')}, {meta.get('trained_s')} s on "
        f"{hw.get('cpu') or hw.get('platform')} ({hw.get('torch_threads')} torch threads), seed {meta.get('seed')}.",
        "",
        f"## Validation metrics (held-out episodes, MC mean of {n_mc} passes, threshold 0.5)", "",
    ]
    def metric_table(metrics: Mapping[str, Any]) -> list[str]:
        return ["| metric | value |", "|---|---:|"] + [f"| {label} | {_f(metrics.get(key), nd)} |"
                                                     for key, label, nd in rows]

    if m:
        lines += metric_table(m)
        lines += ["", f"{m.get('n')} windows, {m.get('positives')} from collision episodes. A single held-out split of "
                      "few episodes has a wide error; `risk-plugin cv` gives mean ± std over folds."]
    else:
        lines.append("None: trained without a validation split (`--val-fraction 0`).")
    pm = (meta.get("metrics") or {}).get("validation_paper_windows") or {}
    if m and pm:
        lines += ["", "The table above uses this model's own (online) windows and labels. The same held-out "
                      f"episodes cut and labelled as the paper does (the last {ds.get('horizon_s')} s, labelled with "
                      "the episode outcome), for comparison with models trained that way:", ""] + metric_table(pm)
        lines += ["", f"{pm.get('n')} windows, {pm.get('positives')} from collision episodes."]
    lines += [
        "", "## Limits", "",
        "- Trained on simulation only: SUMO traffic rendered by pybullet's TinyRenderer (flat-shaded boxes, no "
        "textures, weather or lighting changes). Real camera images are out of distribution.",
        "- It has seen only what the dataset holds"
        + (" — the four two-car intersection scenarios (foe from the right, from the left, head-on miss, head-on "
           "collision)" if ds.get("per_scenario") and set(ds["per_scenario"]) <= {"from_right", "from_left",
                                                                                 "headon_miss", "headon_collision"}
           else "") + "; other geometries, more vehicles, pedestrians or other speeds are extrapolation.",
        f"- Inputs must match: cameras {','.join(cfg.cameras)} in this order at {cfg.image_size}x{cfg.image_size}, "
        f"{cfg.seq_len} frames at 20 Hz"
        + (f", state columns {','.join(meta.get('state_columns') or [])}" if cfg.uses_state else "")
        + (f", action columns {','.join(meta.get('action_columns') or [])}" if cfg.uses_action else "")
        + " (normalisation statistics are stored in the checkpoint). `predict`/`run` refuse anything else.",
        ("- The label is the episode outcome, given to every window of its last 5 s; early windows of a collision "
         "episode can be genuinely ambiguous, and a window from more than 5 s before an event was never trained on."
         if ds.get("label_rule", "episode") == "episode" else
         f"- The label is 'a collision within {ds.get('horizon_s')} s': windows just outside the horizon of a "
         "collision episode look like those just inside it, so risk rises gradually, not as a step, towards the "
         "horizon; scenes the dataset does not hold (long waits, many cars) were never trained on."),
        "- Probabilities are as calibrated as the ECE above says, on data like the training data; MC spread "
        "measures model uncertainty, not sensor noise or scenario novelty it was never shown.",
    ]
    return "\n".join(lines) + "\n"
