"""CLI entry points ``risk-plugin train``, ``cv``, ``experiment cameras|inputs`` and ``predict``.

``add_train(sub)``, ``add_cv(sub)``, ``add_experiment(sub)`` and ``add_predict(sub)`` each add one
subparser to the main CLI; their ``func(args) -> int`` raises :class:`UserError` on bad input (one
line, exit code 2). torch and everything heavy load only when a command runs, so ``--help`` is fast.

Configuration precedence: ModelConfig/TrainConfig defaults < ``--config FILE.toml`` (tables
``[model]`` and ``[train]``, unknown keys are an error) < command-line flags. The image size and the
state/action widths always come from the data.
"""
from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from risk_plugin.cli.args import add_command, csv_list, default_of, int_at_least, option, print_json
from risk_plugin.errors import UserError

DEFAULT_CAMERAS = ("left", "dash", "right")
FROM_DATA = ("image_size", "state_dim", "action_dim")
MODEL_FLAGS: tuple[tuple[str, type, str], ...] = (
    ("filters", int, "ConvLSTM filters per camera"),
    ("stem_stride", int, "patchify stem down-sampling (image size must be divisible by it)"),
    ("stem_channels", int, "stem output channels per camera"),
    ("layers", int, "stacked ConvLSTM layers"),
    ("kernel", int, "ConvLSTM kernel size (odd)"),
    ("dropout", float, "Gal dropout rate (inputs, recurrent, outputs)"),
    ("lstm_hidden", int, "state/action LSTM width"),
    ("head_hidden", int, "fusion head width"),
    ("mc_scope", str, "where the MC-dropout masks sit: gal (the paper's: every connection, each pass reruns "
                      "the ConvLSTM) or head (branch outputs and head only: the branches run once for all passes)"),
)


# -- argument types ---------------------------------------------------------------------------
def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}") from None
    if not values or min(values) < 2:
        raise argparse.ArgumentTypeError(f"need pass counts >= 2, got {text!r}")
    return values


def _guarded(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn a broken episode file into a one-line UserError (exit 2) instead of a traceback."""
    @functools.wraps(func)
    def run(args: argparse.Namespace) -> int:
        from risk_plugin.data.episode_io import EpisodeFileError

        try:
            return func(args)
        except EpisodeFileError as exc:
            raise UserError(str(exc)) from None

    return run


def command_line(args: argparse.Namespace, head: list[str]) -> str:
    """The command as typed (from ``sys.argv`` when this process is that command), else rebuilt from ``args``.

    Rebuilt: ``head`` + every option whose value differs from its default, so the string reproduces
    the run (this is what in-process callers such as tests get).
    """
    if sys.argv[1:1 + len(head) - 1] == head[1:]:
        return shlex.join(["risk-plugin", *sys.argv[1:]])
    argv = list(head)
    parser: argparse.ArgumentParser | None = getattr(args, "_parser", None)
    for action in parser._actions if parser is not None else ():
        if not action.option_strings or action.dest in ("help", "_parser"):
            continue
        value = getattr(args, action.dest, None)
        if value is None or value == action.default:
            continue
        flag = action.option_strings[-1]
        if action.nargs == 0:
            argv.append(flag)
        else:
            argv += [flag, ",".join(map(str, value)) if isinstance(value, tuple | list) else str(value)]
    return shlex.join(argv)


# -- shared options ---------------------------------------------------------------------------
def _add_data_args(p: argparse.ArgumentParser, *, inputs_help: str | None,
                   inputs_default: str | None = None) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--data", required=True, help="dataset directory made by `risk-plugin generate`")
    option(g, "--cameras", default=None, default_text="left,dash,right, or the --config file's model.cameras",
           help="comma list, model camera order (each must be in the dataset)")
    if inputs_help is not None:
        option(g, "--inputs", default=None, default_text=f"{inputs_default}, or the --config file's model.inputs",
               help=inputs_help)
    g.add_argument("--stride", type=int_at_least(1), default=1,
                   help="a window every S frames (1: every frame; larger is cheaper, windows overlap less)")
    g.add_argument("--horizon", type=_positive_float, default=5.0, help="seconds before the event that are used")
    option(g, "--max-windows", type=int_at_least(1), default=None, default_text="all windows",
           help="use a seeded random subset of at most N windows")
    g.add_argument("--seed", type=int_at_least(0), default=0, help="seeds splits, initialisation, dropout masks")


def _add_model_train_args(p: argparse.ArgumentParser, *, mc_default: int) -> None:
    option(p, "--config", default=None, default_text="no file",
           help="TOML (or JSON) with [model] and [train] tables; flags win")
    m = p.add_argument_group("model (default: ModelConfig)")
    for name, typ, text in MODEL_FLAGS:
        option(m, f"--{name.replace('_', '-')}", type=typ, default=None, help=text,
               default_text=default_of(f"risk_plugin.model.dpm:ModelConfig.{name}"))
    t = p.add_argument_group("training (default: TrainConfig)")
    option(t, "--epochs", default_text=default_of("risk_plugin.learn.train:TrainConfig.epochs"), type=int_at_least(1), default=None, help="most epochs (early stopping on validation)")
    option(t, "--batch-size", default_text=default_of("risk_plugin.learn.train:TrainConfig.batch_size"), type=int_at_least(1), default=None,
           help="windows per batch")
    option(t, "--lr", default_text=default_of("risk_plugin.learn.train:TrainConfig.lr"), type=_positive_float, default=None, help="Adam learning rate")
    option(t, "--patience", default_text=default_of("risk_plugin.learn.train:TrainConfig.patience"), type=int_at_least(0), default=None, help="early-stopping patience in epochs")
    option(t, "--val-fraction", default_text=default_of("risk_plugin.learn.train:TrainConfig.val_fraction"), type=float, default=None,
                   help="share of the training episodes held out for early stopping (0: none)")
    t.add_argument("--bf16", action="store_true", default=None, help="bfloat16 autocast (fast with AMX)")
    t.add_argument("--sample-weights", action="store_true", default=None,
                   help="weight each window by its episode's sample_weight (a calm traffic segment stands for the "
                        "calm driving not kept) instead of balancing classes: p calibrated to traffic's odds")
    option(t, "--early-weight", default_text=default_of("risk_plugin.learn.train:TrainConfig.early_weight"),
           type=float, default=None,
           help="a positive window 1-3 s before its collision (TrainConfig.early_window_s: early enough to act on) "
                "weighs this many times one just before it, so the loss pays for a risk that rises in time")
    option(t, "--threads", default_text=default_of("risk_plugin.learn.train:TrainConfig.threads"), type=int_at_least(0), default=None,
                   help="torch CPU threads (0: torch's default, all cores; 1 on a busy shared machine)")
    option(t, "--workers", default_text=default_of("risk_plugin.learn.train:TrainConfig.num_workers"), type=int_at_least(0), default=None, help="DataLoader worker processes")
    p.add_argument("--mc-samples", type=int_at_least(0), default=mc_default,
                   help="MC-dropout passes for the reported metrics (0: deterministic net)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


@dataclass(frozen=True)
class _Resolved:
    cameras: tuple[str, ...]
    inputs: str
    model: Any
    train: Any


def _read_config(path: str) -> tuple[dict[str, Any], dict[str, Any]]:
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise UserError(f"config file not found: {p}")
    try:
        doc = tomllib.loads(p.read_text()) if p.suffix != ".json" else json.loads(p.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"config file {p} is malformed: {exc}") from None
    if not isinstance(doc, dict):
        raise UserError(f"config file {p} must hold [model] and/or [train] tables")
    unknown = sorted(set(doc) - {"model", "train"})
    if unknown or not all(isinstance(doc.get(k, {}), dict) for k in ("model", "train")):
        raise UserError(f"config file {p}: unknown or malformed table(s) {', '.join(unknown) or 'model/train'}; "
                        f"allowed: [model], [train]")
    model, train = dict(doc.get("model", {})), dict(doc.get("train", {}))
    given = [k for k in FROM_DATA if k in model]
    if given:
        raise UserError(f"config file {p}: model.{', model.'.join(given)} come(s) from the data; remove it")
    return model, train


def _resolve(args: argparse.Namespace, *, default_inputs: str, fixed_inputs: str | None = None) -> _Resolved:
    """Cameras, inputs, base ModelConfig and TrainConfig from defaults < --config < flags."""
    from risk_plugin.config import from_mapping
    from risk_plugin.learn.train import TrainConfig
    from risk_plugin.model.dpm import INPUTS, ModelConfig

    mfile, tfile = _read_config(args.config) if args.config else ({}, {})
    file_cams, file_inputs = mfile.pop("cameras", None), mfile.pop("inputs", None)
    cameras = csv_list(args.cameras) if args.cameras else tuple(file_cams or DEFAULT_CAMERAS)
    if not cameras or len(set(cameras)) != len(cameras):
        raise UserError(f"--cameras must be a non-empty comma list of distinct names, got {args.cameras!r}")
    inputs = fixed_inputs or getattr(args, "inputs", None) or file_inputs or default_inputs
    if inputs not in INPUTS:
        raise UserError(f"--inputs must be one of {', '.join(INPUTS)}, got {inputs!r}")
    for name, _, _ in MODEL_FLAGS:
        if getattr(args, name) is not None:
            mfile[name] = getattr(args, name)
    model = from_mapping(ModelConfig, {**mfile, "cameras": list(cameras), "inputs": inputs}, where="model config")
    for dest, key in (("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"), ("patience", "patience"),
                      ("val_fraction", "val_fraction"), ("bf16", "bf16"), ("threads", "threads"),
                      ("sample_weights", "sample_weights"), ("early_weight", "early_weight"),
                      ("workers", "num_workers")):
        if getattr(args, dest) is not None:
            tfile[key] = getattr(args, dest)
    train = from_mapping(TrainConfig, tfile, where="train config")
    return _Resolved(cameras, inputs, model, train)


def _apply_threads(train: Any) -> None:
    import torch

    if train.threads:
        torch.set_num_threads(train.threads)


def _log(args: argparse.Namespace) -> Callable[[str], None]:
    def log(msg: str) -> None:
        if not args.no_progress or not args.json:
            print(msg, file=sys.stderr, flush=True)

    return log


# -- train ------------------------------------------------------------------------------------
def add_train(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.data.dataset import LABEL_RULES

    p = add_command(sub, "train", help="train one DPM; writes model.safetensors + model.json + MODEL_CARD.md",
                       description="Train one Deep Predictive Model on a dataset. A share of the *episodes* "
                                   "(never single windows) is held out for early stopping and the reported "
                                   "validation metrics.")
    _add_data_args(p, inputs_help="images | images+state | images+state+action", inputs_default="images+state+action")
    p.add_argument("--out", required=True, help="model directory to write (refused if it holds a model, unless --force)")
    p.add_argument("--force", action="store_true", help="replace a model already in --out")
    p.add_argument("--resume", action="store_true",
                   help="continue the training interrupted in --out from its last finished epoch (same data, "
                        "config and seed: the same model as an uninterrupted run)")
    p.add_argument("--state-columns", default=None, metavar="COLS",
                   help="comma list of the state columns the net reads (default: all), e.g. speed_mps,accel_mps2 "
                        "for a model that works on any net (no absolute position or heading)")
    p.add_argument("--serve-mc-scope", default=None, choices=("gal", "head"),
                   help="save the trained weights to be served with this MC scope (e.g. trained with --mc-scope gal, "
                        "served head: the ConvLSTM runs once for all passes); the metrics are the served model's "
                        "(default: as trained)")
    p.add_argument("--serve-flag-time-constant", type=float, default=None, metavar="S",
                   help="record in model.json that the plugin should flag on an exponential average of each "
                        "vehicle's p_mean with this time constant, s (run --flag-time-constant overrides it; "
                        "default: not recorded, i.e. flag on each prediction)")
    p.add_argument("--labels", default="episode", choices=LABEL_RULES,
                   help="episode: the paper's (the last --horizon s of each episode, labelled with its outcome); "
                        "online: every window, labelled 1 when a collision follows within --horizon s "
                        "(what the plugin asks every step)")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="start from this model directory's weights (same model config, cameras and inputs)")
    p.add_argument("--split-from", default=None, metavar="SPLIT",
                   help="continue this model directory's (or split.json file's) validation split on a corpus "
                        "grown since: its training episodes stay training, its validation episodes stay held "
                        "out, only the new episodes are drawn (use with --init on the grown corpus)")
    _add_model_train_args(p, mc_default=100)
    p.set_defaults(func=cmd_train)


@_guarded
def cmd_train(args: argparse.Namespace) -> int:
    from risk_plugin.learn.train_pipeline import TrainRequest, finished_model, train_model

    if args.resume and not args.force and finished_model(args.out):
        # as generate --resume on a finished dataset: nothing is left to do, and that is no error
        said = f"{args.out} already holds a finished model: nothing to resume (--force trains it again)"
        if args.json:
            print_json({"out": str(args.out), "resumed": False, "finished": True, "note": said})
        else:
            print(said)
        return 0
    res = _resolve(args, default_inputs="images+state+action")
    _apply_threads(res.train)
    req = TrainRequest(data_dir=args.data, out=args.out, model=res.model, train=res.train, seed=args.seed,
                       stride=args.stride, horizon_s=args.horizon, max_windows=args.max_windows,
                       label_rule=args.labels, mc_samples=args.mc_samples, init_dir=args.init,
                       split_from=args.split_from,
                       command=command_line(args, ["risk-plugin", "train"]), force=args.force,
                       resume=args.resume, state_columns=csv_list(args.state_columns) if args.state_columns else (),
                       serve_mc_scope=args.serve_mc_scope, serve_flag_time_constant_s=args.serve_flag_time_constant)
    result = train_model(req, progress=not args.no_progress)
    if args.json:
        print_json(result.to_dict())
    else:
        m = result.metrics or {}
        print(f"model written to {result.out}: {len(result.history.epochs)} epochs (best {result.history.best_epoch}), "
              f"{result.train_windows} training windows, {result.train_s:.0f} s")
        if m:
            print(f"validation ({result.val_episodes} episodes, {args.mc_samples} MC passes): "
                  f"accuracy {m['accuracy']:.4f} MCC {m['mcc']:.4f} AUROC {m['auroc'] or float('nan'):.4f} "
                  f"ECE {m['ece']:.4f}")
        if result.paper_metrics:
            m = result.paper_metrics
            print(f"  the same episodes, paper windows (last {args.horizon:g} s, episode outcome): "
                  f"accuracy {m['accuracy']:.4f} MCC {m['mcc']:.4f} AUROC {m['auroc'] or float('nan'):.4f} "
                  f"ECE {m['ece']:.4f}")
    return 0


# -- cv ---------------------------------------------------------------------------------------
def add_cv(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.learn.splits import SPLITS

    p = add_command(sub, "cv", help="k-fold cross-validation: per-fold and mean ± std tables (Markdown + JSON)",
                       description="k-fold cross-validation of one configuration, resumable: finished folds in "
                                   "--out are kept and skipped on a rerun with the same settings.")
    _add_data_args(p, inputs_help="images | images+state | images+state+action", inputs_default="images+state+action")
    p.add_argument("--k", type=int_at_least(2), default=10, help="folds")
    p.add_argument("--split", default="episodes", choices=SPLITS,
                   help="episodes: grouped by episode; random-windows: the paper's leaky split")
    p.add_argument("--out", required=True, help="directory for fold results, cv.json and cv.md")
    _add_model_train_args(p, mc_default=100)
    p.set_defaults(func=cmd_cv)


@_guarded
def cmd_cv(args: argparse.Namespace) -> int:
    from risk_plugin.learn.cv import run_cv

    res = _resolve(args, default_inputs="images+state+action")
    _apply_threads(res.train)
    result = run_cv(data_dir=args.data, cameras=res.cameras, inputs=res.inputs, model=res.model, train=res.train,
                       k=args.k, split=args.split, seed=args.seed, n_samples=args.mc_samples, stride=args.stride,
                       horizon_s=args.horizon, max_windows=args.max_windows, out=args.out,
                       command=command_line(args, ["risk-plugin", "cv"]), progress=not args.no_progress,
                       log=_log(args))
    if args.json:
        print_json({"out": args.out, "markdown": str(Path(args.out) / "cv.md"), "json": str(Path(args.out) / "cv.json"),
                     "split": result["split"], "k": result["k"], "summary": result["summary"],
                     "folds": result["folds"], "folds_run": result["folds_run"],
                     "folds_skipped": result["folds_skipped"], "wall_s": result["wall_s"]})
    else:
        print((Path(args.out) / "cv.md").read_text())
    return 0


# -- experiment -------------------------------------------------------------------------------
def add_experiment(sub: argparse._SubParsersAction) -> None:
    from risk_plugin.learn.splits import SPLIT_CHOICES
    from risk_plugin.learn.studies import STUDIES

    p = add_command(sub, "experiment", help="the paper's camera / input studies: k-fold, ANOVA, report.md",
                       description="cameras: one model per camera + one on all of them (images only by "
                                   "default, as the paper); inputs: images, images+state, images+state+action "
                                   "on all cameras. Resumable per fold.")
    p.add_argument("study", choices=STUDIES, help="which study")
    _add_data_args(p, inputs_help="cameras study only: inputs of every model (as the paper)", inputs_default="images")
    p.add_argument("--k", type=int_at_least(2), default=10, help="folds per configuration")
    p.add_argument("--split", default="episodes", choices=SPLIT_CHOICES,
                   help="episodes (grouped by episode), random-windows (the paper's leaky split), or both side by side")
    p.add_argument("--out", required=True, help="directory for fold results, figures, results.json, report.md")
    p.add_argument("--hist-samples", type=_int_list, default=(200, 1000),
                   help="MC pass counts of the histogram figures")
    p.add_argument("--mode-search-windows", type=int_at_least(1), default=1000,
                   help="held-out windows searched for the uncertainty-mode examples")
    p.add_argument("--no-figures", action="store_true", help="tables only (no PNGs, no histograms)")
    _add_model_train_args(p, mc_default=100)
    p.set_defaults(func=cmd_experiment)


@_guarded
def cmd_experiment(args: argparse.Namespace) -> int:
    from risk_plugin.learn.splits import SPLITS
    from risk_plugin.learn.studies import ExperimentConfig, run_experiment

    if args.study == "inputs" and args.inputs is not None:
        raise UserError("--inputs is what the inputs study varies; leave it out")
    res = _resolve(args, default_inputs="images", fixed_inputs="images+state+action" if args.study == "inputs" else None)
    if args.study == "cameras" and len(res.cameras) < 2:
        raise UserError(f"the camera study compares cameras: give at least 2 (got {','.join(res.cameras)})")
    _apply_threads(res.train)
    splits = SPLITS if args.split == "both" else (args.split,)
    cfg = ExperimentConfig(study=args.study, data_dir=args.data, cameras=res.cameras, inputs=res.inputs,
                              model=res.model, train=res.train, splits=splits, k=args.k, seed=args.seed,
                              n_samples=args.mc_samples, stride=args.stride, horizon_s=args.horizon,
                              max_windows=args.max_windows, hist_samples=tuple(args.hist_samples),
                              mode_search_windows=args.mode_search_windows, figures=not args.no_figures)
    r = run_experiment(cfg, args.out, command=command_line(args, ["risk-plugin", "experiment", args.study]),
                          progress=not args.no_progress, log=_log(args))
    brief = {split: {"anova": e["anova"],
                     "groups": {g: {m: v["summary"].get(m) for m in ("accuracy", "mcc", "auroc", "average_precision",
                                                                     "ece", "mtta_s")}
                                for g, v in e["groups"].items()}}
             for split, e in r["splits"].items()}
    if args.json:
        print_json({"study": args.study, "out": args.out, "report": str(Path(args.out) / "report.md"),
                     "results": str(Path(args.out) / "results.json"), "splits": brief,
                     "folds_run": r["folds_run"], "folds_skipped": r["folds_skipped"], "wall_s": r["wall_s"]})
    else:
        for split, e in brief.items():
            print(f"split {split}:")
            for g, s in e["groups"].items():
                acc, mcc = s["accuracy"], s["mcc"]
                print(f"  {g:<24} accuracy {acc['mean']:.4f} ± {acc['std']:.4f}  MCC {mcc['mean']:.4f} ± {mcc['std']:.4f}")
            a = e["anova"]["accuracy"]
            print(f"  ANOVA accuracy: F={a.get('F')} p={a.get('p')}")
        print(f"report: {Path(args.out) / 'report.md'}")
    return 0


# -- predict ----------------------------------------------------------------------------------
def add_predict(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "predict", help="MC-dropout prediction for the window ending at a time of an episode",
                       description="Runs --samples stochastic passes on the 5-frame window that ends at the frame "
                                   "nearest --time; prints the summary and writes the histogram PNG into --out.")
    p.add_argument("--episode", required=True, help="episode file (DATA/episodes/<id>.h5)")
    p.add_argument("--time", type=float, required=True, help="simulation time in s of the window's last frame")
    p.add_argument("--samples", type=int_at_least(0), default=1000,
                   help="MC-dropout passes (0: the deterministic net, one p without spread, as run --samples 0); "
                        "refused when the model's passes would not fit in the memory available")
    option(p, "--model", default=None, default_text="the shipped model",
           help="model directory (model.safetensors + model.json)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seeds the dropout masks")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    p.add_argument("--out", default=None, help="directory for the histogram PNG (none written without it)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_predict)


@_guarded
def cmd_predict(args: argparse.Namespace) -> int:
    from risk_plugin.errors import UserError
    from risk_plugin.learn.episode_predict import predict_episode_window

    try:
        pred = predict_episode_window(args.episode, args.time, model=args.model, samples=args.samples, seed=args.seed,
                                      bf16=args.bf16, out=args.out)
    except UserError as exc:
        if args.model is None and ("the model" in str(exc)):  # the shipped traffic model refused the episode
            raise UserError(f"{exc} (the shipped traffic model reads 32-px factory traffic with radar, road and "
                            "conflicts; give --model MODEL trained on this data, or --model paper)") from None
        raise
    if args.json:
        print_json(pred.to_dict())
    else:
        est = pred.estimate
        print(f"{pred.episode_id} t={pred.time_s:.2f} s: p_mean {est.p_mean:.4f} p_std {est.p_std:.4f} "
              f"[q05 {est.p_q05:.4f}, q95 {est.p_q95:.4f}] mode {est.mode} "
              f"({f'{est.n_samples} passes' if args.samples else 'the deterministic net'})"
              + (f"; histogram {pred.histogram}" if pred.histogram is not None else ""))
    return 0
