"""``risk-plugin train``: one model from a dataset to a checkpoint directory with its model card.

The steps: check ``--out`` (writable, no model there unless ``force``), open the windows
(``window_data``; every episode's content checksum verified against the manifest), fit the ModelConfig to the data, optionally start
from another checkpoint's weights, hold out a share of the *episodes* per class
(``splits.hold_out_episodes``) for early stopping and the reported validation metrics, train,
evaluate (with online labels, also on the same held-out episodes cut and labelled as the paper
does), and write ``model.safetensors`` + ``model.json`` (provenance, metrics, history) +
``MODEL_CARD.md``.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from risk_plugin.errors import FieldError, UserError
from risk_plugin.learn.model_card import model_card_markdown
from risk_plugin.learn.provenance import dataset_facts, hardware_info
from risk_plugin.learn.splits import SPLIT_FILE, grow_split, hold_out_episodes, read_split, split_of
from risk_plugin.learn.window_data import model_for, open_windows, verify_data

if TYPE_CHECKING:
    from risk_plugin.learn.train import TrainConfig, TrainHistory
    from risk_plugin.model.dpm import ModelConfig



@dataclass(frozen=True)
class TrainRequest:
    """What to train on, how, and where the checkpoint goes.

    ``model`` is the base ModelConfig: its cameras and inputs choose the windows, and the image size
    and state/action widths are replaced by the data's. ``seed`` seeds the ``max_windows`` subset,
    the validation hold-out, the initialisation, the dropout masks and the MC passes of the metrics.
    ``init_dir``: start from that model directory's weights. ``split_from``: continue that model's
    validation split (its ``split.json``; ``splits.grow_split``) instead of drawing one, for a corpus
    grown since it was trained. ``command`` is recorded in the checkpoint.
    ``force``: replace a model already in ``out`` (without it, one is refused before any work).
    """

    data_dir: str
    out: str
    model: ModelConfig
    train: TrainConfig
    seed: int = 0
    stride: int = 1
    horizon_s: float = 5.0
    max_windows: int | None = None
    label_rule: str = "episode"
    mc_samples: int = 100
    init_dir: str | None = None
    split_from: str | None = None
    command: str = ""
    force: bool = False  # overwrite a model already in ``out`` (else refused before any work)
    resume: bool = False  # continue the interrupted training in ``out`` from its last finished epoch
    state_columns: tuple[str, ...] = ()  # the state columns the net reads (names; empty: the base config's)
    # serve the trained weights with another MC scope (e.g. trained "gal", served "head": the same
    # weights, MC masks on the branch outputs and head only); the metrics are the served model's
    serve_mc_scope: str | None = None
    # recorded in model.json "serving": the plugin then flags on an exponential average of p_mean with
    # this time constant unless told otherwise (PluginConfig.flag_time_constant_s None); None: not set
    serve_flag_time_constant_s: float | None = None

    def __post_init__(self) -> None:
        tau = self.serve_flag_time_constant_s
        if tau is not None and not (math.isfinite(tau) and tau >= 0):
            raise FieldError("TrainRequest", "serve_flag_time_constant_s",
                             f"must be a finite number of seconds >= 0, got {tau}")


@dataclass(frozen=True)
class TrainResult:
    """What ``train_model`` wrote and measured."""

    out: Path
    model_config: ModelConfig  # as trained: with the data's image size and state/action widths
    label_rule: str
    windows: int
    train_windows: int
    val_windows: int
    train_episodes: int
    val_episodes: int
    history: TrainHistory
    metrics: dict[str, Any] | None  # validation; None without a validation split
    paper_metrics: dict[str, Any] | None  # the validation episodes under the paper's windows (online labels only)
    train_s: float
    wall_s: float
    parameters: int
    weights_bytes: int

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` summary (metrics without their reliability bins)."""
        from risk_plugin.model import checkpoint

        hist = self.history
        return {
            "out": str(self.out),
            "files": [str(self.out / checkpoint.WEIGHTS), str(self.out / checkpoint.META), str(self.out / checkpoint.CARD)],
            "cameras": list(self.model_config.cameras), "inputs": self.model_config.inputs,
            "image_size": self.model_config.image_size,
            "windows": self.windows, "train_windows": self.train_windows, "val_windows": self.val_windows,
            "train_episodes": self.train_episodes, "val_episodes": self.val_episodes,
            "epochs_run": len(hist.epochs), "best_epoch": hist.best_epoch, "stopped_early": hist.stopped_early,
            "seconds_per_epoch": (sum(r["seconds"] for r in hist.epochs) / len(hist.epochs)) if hist.epochs else None,
            "train_s": self.train_s, "wall_s": self.wall_s, "parameters": self.parameters,
            "weights_bytes": self.weights_bytes, "training_data_fingerprint": hist.fingerprint,
            "metrics": {k: v for k, v in (self.metrics or {}).items() if k != "reliability"} or None,
            "label_rule": self.label_rule,
            **({"metrics_paper_windows": {k: v for k, v in self.paper_metrics.items() if k != "reliability"}}
               if self.paper_metrics else {}),
        }


def init_weights_from(path: str, mcfg: Any, ds: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state_dict, provenance) of ``--init``; a one-line error when it cannot start this training.

    The weights may also start a net that reads *more* state columns than they were trained on (a
    corpus re-recorded with a new sensor): every column they read keeps its weights, by name, and
    each new one starts at zero weight, so the widened net first predicts exactly what they did; the
    new columns' normalisation is left NaN for :func:`~risk_plugin.learn.train.train` to compute
    from the training data."""
    from dataclasses import asdict

    from risk_plugin.model import checkpoint

    model, meta = checkpoint.load(path)
    theirs, ours = asdict(meta["model_config"]), asdict(mcfg)
    new_columns = _widened_columns(meta, mcfg, ds)
    # mc_scope says where the MC masks sit, not what the weights are: a model trained "gal" and saved
    # to be served "head" (train --serve-mc-scope) continues as a "gal" training of the same weights
    same_anyway = {"mc_scope", *(("state_dim", "state_used") if new_columns else ())}
    diff = [f"{k} {theirs[k]!r} (this run: {ours[k]!r})" for k in ours if theirs.get(k) != ours[k] and k not in same_anyway]
    if diff:
        raise UserError(f"--init {path}: its model config differs: {'; '.join(diff[:4])}")
    for key in ("action_columns", *(() if new_columns else ("state_columns",))):
        if list(meta.get(key) or []) != list(getattr(ds, key, ()) or []) and meta.get(key) is not None:
            raise UserError(f"--init {path}: its {key.replace('_', ' ')} differ from the dataset's")
    # the directory as given, like `command` (an absolute path would name this machine)
    prov = {"dir": str(path), "command": meta.get("command"),
            "data_command": meta.get("data_command"), "training_data_fingerprint": meta.get("training_data_fingerprint"),
            "init_from": (meta.get("init_from") or {}).get("dir"),
            **({"new_state_columns": new_columns} if new_columns else {})}
    state = model.state_dict()
    return (_widen(state, meta, mcfg, list(ds.state_columns)) if new_columns else state), prov


def _used_names(columns: list[str], used: tuple[int, ...]) -> list[str]:
    return [columns[i] for i in used] if used else list(columns)


def _widened_columns(meta: dict[str, Any], mcfg: Any, ds: Any) -> list[str]:
    """The state columns this run reads that ``--init``'s weights never did, when those read a strict
    subset of this run's (by name, from a dataset with all their columns); [] otherwise."""
    old_cols, new_cols = list(meta.get("state_columns") or []), list(getattr(ds, "state_columns", ()) or [])
    old_cfg = meta["model_config"]
    if not (mcfg.uses_state and old_cfg.uses_state and old_cols and new_cols):
        return []
    old_used, new_used = _used_names(old_cols, old_cfg.state_used), _used_names(new_cols, mcfg.state_used)
    if not set(old_used) < set(new_used) or not set(old_cols) <= set(new_cols):
        return []
    return [c for c in new_used if c not in old_used]


def _widen(state: dict[str, Any], meta: dict[str, Any], mcfg: Any, new_cols: list[str]) -> dict[str, Any]:
    import torch

    old_cols, old_cfg = list(meta["state_columns"]), meta["model_config"]
    old_used, new_used = _used_names(old_cols, old_cfg.state_used), _used_names(new_cols, mcfg.state_used)
    out = dict(state)
    w = state["state_branch.ih.weight"]  # [4 hidden, used state columns + action columns]
    wide = torch.zeros(w.shape[0], len(new_used) + w.shape[1] - len(old_used), dtype=w.dtype)
    for k, name in enumerate(old_used):
        wide[:, new_used.index(name)] = w[:, k]
    wide[:, len(new_used):] = w[:, len(old_used):]  # the action columns follow the state's
    out["state_branch.ih.weight"] = wide
    for key in ("state_mean", "state_std"):
        full = torch.full((len(new_cols),), float("nan"), dtype=state[key].dtype)
        for k, name in enumerate(old_cols):
            full[new_cols.index(name)] = state[key][k]
        out[key] = full
    return out


def finished_model(path: str | Path) -> bool:
    """``path`` holds a model a training finished (its weights and model.json, nothing left to resume)."""
    from risk_plugin.learn.train import RESUME_FILE
    from risk_plugin.model import checkpoint

    out = Path(path)
    return all((out / name).is_file() for name in (checkpoint.META, checkpoint.WEIGHTS)) and \
        not (out / RESUME_FILE).exists()


def check_model_out(path: str | Path, *, force: bool) -> Path:
    """``--out`` of a training, checked before any work: a directory that can be made and written,
    and no model already in it unless ``force`` (a finished model is hours of work)."""
    from risk_plugin.files import check_output_dir
    from risk_plugin.model import checkpoint

    out = check_output_dir(path, what="--out")
    if out.is_dir() and not force:
        held = [name for name in (checkpoint.META, checkpoint.WEIGHTS) if (out / name).exists()]
        if held:
            raise UserError(f"--out {out} already holds a model ({', '.join(held)}); pass --force to replace it, "
                            f"or choose another --out")
    return out


def train_model(req: TrainRequest, *, progress: bool = True) -> TrainResult:
    """Train, evaluate and save one model as ``req`` says; UserError (nothing written) on bad input."""
    from torch.utils.data import Subset

    from risk_plugin.config import to_dict
    from risk_plugin.learn.evaluate import evaluate, jsonable
    from risk_plugin.learn.train import train
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import count_parameters

    t0 = time.perf_counter()
    from risk_plugin.learn.train import RESUME_FILE

    # --resume may replace only a model an interrupted training left behind, never a finished one
    resuming = req.resume and (Path(req.out) / RESUME_FILE).is_file()
    out = check_model_out(req.out, force=req.force or resuming)
    if (out / RESUME_FILE).exists() and not req.resume:
        if not req.force:
            raise UserError(f"--out {out} holds an interrupted training ({RESUME_FILE}); pass --resume to continue "
                            "it, or --force to start over")
        (out / RESUME_FILE).unlink()
    base_split = read_split(req.split_from) if req.split_from is not None else None  # a bad file fails at once
    cameras, inputs = req.model.cameras, req.model.inputs
    ds = open_windows(req.data_dir, cameras, inputs, seq_len=req.model.seq_len, stride=req.stride,
                      horizon_s=req.horizon_s, max_windows=req.max_windows, seed=req.seed, label_rule=req.label_rule)
    mcfg = model_for(req.model, ds, cameras, inputs, req.state_columns)
    init_state, init_prov = init_weights_from(req.init_dir, mcfg, ds) if req.init_dir else (None, None)
    facts = dataset_facts(ds, req.data_dir, stride=req.stride, horizon_s=req.horizon_s, max_windows=req.max_windows)
    if base_split is not None:
        tr, va = grow_split(ds.episode_ids, req.train.val_fraction, seed=req.seed, base=base_split,
                            labels=ds.labels)
    elif req.train.val_fraction > 0:
        tr, va = hold_out_episodes(ds.episode_ids, req.train.val_fraction, seed=req.seed, labels=ds.labels)
    else:
        tr, va = list(range(len(ds))), []
    split = split_of(ds.episode_ids, tr, va)
    verify_data(req.data_dir, progress=progress)  # after the cheap checks, before any training
    from risk_plugin.files import atomic_write_text

    split_from = str(req.split_from) if req.split_from is not None else None  # as given (see init_weights_from)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / SPLIT_FILE, json.dumps(split.to_dict(seed=req.seed, val_fraction=req.train.val_fraction,
                                                                 split_from=split_from)) + "\n")
    val_ds = Subset(ds, list(map(int, va))) if len(va) else None
    fit_cfg = req.train if val_ds is not None else replace(req.train, val_fraction=0.0)
    model, hist = train(mcfg, Subset(ds, list(map(int, tr))), val_ds, fit_cfg, seed=req.seed,
                        progress=progress, init_state=init_state, resume_dir=out)
    t_train = time.perf_counter() - t0
    served_as: dict[str, str] = {}
    if req.serve_mc_scope is not None and req.serve_mc_scope != model.config.mc_scope:
        from risk_plugin.model.dpm import DPM

        served = DPM(replace(model.config, mc_scope=req.serve_mc_scope))  # ModelConfig checks the name
        served.load_state_dict(model.state_dict())
        served_as = {"trained_mc_scope": model.config.mc_scope, "served_mc_scope": req.serve_mc_scope}
        model = served.eval()
    metrics = paper_metrics = None
    if val_ds is not None:
        metrics = evaluate(model, val_ds, n_samples=req.mc_samples, seed=req.seed, bf16=req.train.bf16,
                           num_workers=req.train.num_workers)
        if req.label_rule != "episode":  # the same held-out episodes, cut and labelled as the paper does
            from risk_plugin.data.dataset import read_manifest
            from risk_plugin.data.windows import WindowDataset

            val_ids = list(split.validation)
            # in a dataset of traffic and the paper's scenarios, the paper's windows are the scenarios'
            scenario_ids = {r["episode_id"] for r in read_manifest(req.data_dir) if r["source"] == "scenario"}
            paper_ids = [e for e in val_ids if e in scenario_ids] if len(scenario_ids) < len(ds.episodes) else val_ids
            paper_val = WindowDataset(req.data_dir, cameras=cameras, inputs=inputs, seq_len=req.model.seq_len,
                                      stride=req.stride, horizon_s=req.horizon_s, label_rule="episode",
                                      episode_ids=paper_ids or val_ids)
            paper_metrics = evaluate(model, paper_val, n_samples=req.mc_samples, seed=req.seed,
                                     bf16=req.train.bf16, num_workers=req.train.num_workers)
    facts.update({"train_windows": len(tr), "val_windows": len(va),
                  "train_episodes": len(split.training), "val_episodes": len(split.validation)})
    meta = {
        "training_data_fingerprint": hist.fingerprint, "dataset_fingerprint": str(ds.fingerprint),
        "dataset_dir": facts["dir"], "dataset": facts, "state_columns": facts["state_columns"],
        **({"radar": facts["radar"]} if facts.get("radar") else {}),  # what the plugin must sense to serve it
        **({"road": True} if facts.get("road") else {}),
        **({"conflict": True} if facts.get("conflict") else {}),
        # the classes the plugin equips by default (--equip-vclass): those whose windows it learned from
        **({"trained_vclasses": facts["vclasses"]} if facts.get("vclasses") else {}),
        "action_columns": facts["action_columns"], "train_config": to_dict(req.train), "seed": req.seed,
        "command": req.command, "data_command": facts["data_command"],
        "metrics": {"validation": metrics, "mc_samples": req.mc_samples,
                    **({"validation_paper_windows": paper_metrics} if paper_metrics else {})},
        "history": hist.to_dict(), **({"init_from": init_prov} if init_prov else {}),
        "split": {"file": SPLIT_FILE, "training_episodes": len(split.training),
                  "validation_episodes": len(split.validation), "from": split_from},
        "hardware": hardware_info(), "trained_s": round(t_train, 1),
        **({"served_as": served_as} if served_as else {}),
        **({"serving": {"flag_time_constant_s": float(req.serve_flag_time_constant_s)}}
           if req.serve_flag_time_constant_s is not None else {}),
    }
    checkpoint.save(out, model, jsonable(meta))
    (out / RESUME_FILE).unlink(missing_ok=True)  # the model is saved: nothing left to resume
    weights_bytes = (out / checkpoint.WEIGHTS).stat().st_size
    n_params = count_parameters(model)
    # the card is written from model.json as saved, so it shows exactly what the checkpoint records
    (out / checkpoint.CARD).write_text(model_card_markdown(checkpoint.read_meta(out), n_params=n_params,
                                                      weights_bytes=weights_bytes))
    return TrainResult(
        out=out, model_config=model.config, label_rule=req.label_rule, windows=len(ds), train_windows=len(tr),
        val_windows=len(va), train_episodes=facts["train_episodes"], val_episodes=facts["val_episodes"],
        history=hist, metrics=metrics, paper_metrics=paper_metrics, train_s=t_train,
        wall_s=time.perf_counter() - t0, parameters=n_params, weights_bytes=weights_bytes)
