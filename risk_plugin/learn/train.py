"""Training the DPM on any torch ``Dataset`` of window dicts (the WindowDataset item contract).

Item contract: ``images`` uint8 [K, T, 3, H, W] (cameras in config order), ``state`` float32 [T, S],
``action`` float32 [T, A], ``label`` float32 scalar (1 = the episode collides), ``time_to_event_s``
float32 scalar, ``episode_id`` str. Default collation.

Choices, and why:

* Adam + ``BCEWithLogitsLoss(pos_weight = n_negative / n_positive)`` of the training windows: the
  scenario mix is not balanced and accuracy/MCC should not reward the majority class.
* Training passes are stochastic (``n_samples=1``: fresh Gal masks per sequence, from a seeded
  generator); validation uses the deterministic net, so the early-stopping signal is not noisy.
* Early stopping on validation loss with ``patience``; the best epoch's weights are returned.
* Normalisation statistics (state/action mean and std over all frames) come from the training
  windows only, never from validation/test windows.
* Deterministic on CPU for a given seed and thread count: ``torch.manual_seed`` inside a forked RNG
  state (the caller's global RNG is left as it was), a seeded DataLoader generator and seeded
  workers, ``torch.use_deterministic_algorithms`` for the duration of the call.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F
from torch.utils.data import DataLoader, Dataset, Subset

from risk_plugin.config import to_dict
from risk_plugin.errors import UserError
from risk_plugin.learn.splits import hold_out_episodes
from risk_plugin.model.dpm import DPM, ModelConfig


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; saved into the checkpoint's ``model.json`` as ``train_config``.

    ``val_fraction`` is used only when ``train`` gets no validation set: that fraction of the
    training *episodes* (never single windows) is held out. ``grad_clip`` 0 disables clipping;
    ``threads`` 0 keeps torch's default.
    """

    epochs: int = 30
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    patience: int = 5
    min_delta: float = 1e-4
    val_fraction: float = 0.1
    grad_clip: float = 5.0
    bf16: bool = False
    num_workers: int = 0
    threads: int = 0
    class_balanced: bool = True
    # weight each window by its ``weight`` (a calm traffic segment stands for all the calm driving not
    # kept), no class balancing: the net then learns traffic's true odds, so p is calibrated there
    sample_weights: bool = False
    # the event, not the frame: a positive window whose last frame lies early_window_s before the
    # collision (early enough to act on) weighs early_weight times a positive just before it, so the
    # loss pays most for a risk that rises in time (1: every window alike, as before)
    early_weight: float = 1.0
    early_window_s: tuple[float, float] = (1.0, 3.0)
    # added after models were saved: left out of to_dict at their defaults
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("early_weight", "early_window_s")

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("patience", "num_workers", "threads"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {getattr(self, name)!r}")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0 or self.min_delta < 0:
            raise ValueError("lr must be > 0; weight_decay, grad_clip and min_delta >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if not (isinstance(self.early_weight, int | float) and math.isfinite(self.early_weight)
                and self.early_weight >= 1.0):
            raise ValueError(f"early_weight must be a number >= 1, got {self.early_weight!r}")
        window = tuple(self.early_window_s) if isinstance(self.early_window_s, list | tuple) else ()
        object.__setattr__(self, "early_window_s", window)
        if len(window) != 2 or not all(isinstance(v, int | float) and math.isfinite(v) for v in window) \
                or not 0.0 <= window[0] < window[1]:
            raise ValueError(f"early_window_s must be (low, high) s with 0 <= low < high, got {self.early_window_s!r}")


@dataclass
class TrainHistory:
    """What happened during ``train``: per-epoch losses, the chosen epoch, data facts for the checkpoint.

    ``fingerprint`` hashes the training windows actually used (episode ids + labels, after the
    validation hold-out); ``dataset_fingerprint`` is the source dataset's own ``fingerprint``
    attribute when it has one (WindowDataset does).
    """

    epochs: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = 0
    best_val_loss: float = math.nan
    stopped_early: bool = False
    pos_weight: float = 1.0
    n_train: int = 0
    n_val: int = 0
    train_episodes: int = 0
    fingerprint: str = ""
    dataset_fingerprint: str = ""
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- dataset helpers -------------------------------------------------------------------------------
def make_loader(ds: Dataset, batch_size: int, *, num_workers: int, shuffle: bool = False,
            seed: int = 0) -> DataLoader:
    gen = torch.Generator().manual_seed(seed)
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers, generator=gen,
                      worker_init_fn=_seed_worker if num_workers else None, drop_last=False)


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)


def check_finite(batch: dict[str, Any], where: str) -> None:
    """Refuse NaN/inf inputs with a message naming the field and the episodes involved."""
    for key in ("state", "action", "label", "time_to_event_s", "images"):
        value = batch.get(key)
        if not isinstance(value, Tensor) or not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value.reshape(value.shape[0], -1)).all(dim=1) if value.dim() else None
        if bad is not None and bool(bad.any()):
            ids = batch.get("episode_id")
            eps = sorted({str(ids[i]) for i in torch.nonzero(bad).flatten().tolist()}) if ids is not None else []
            raise UserError(f"{where}: non-finite values (NaN/inf) in '{key}'"
                            f"{' of episode(s) ' + ', '.join(eps[:5]) if eps else ''}; fix or drop those windows")


@dataclass
class _Scan:
    labels: np.ndarray
    episode_ids: list[str]
    state_sum: np.ndarray | None  # per-window sums over frames [N, S] (float64), then sums of squares
    state_sq: np.ndarray | None
    action_sum: np.ndarray | None
    action_sq: np.ndarray | None
    frames: int


def scan_dataset(ds: Dataset, *, batch_size: int = 64, num_workers: int = 0, progress: bool = False,
                 where: str = "training data") -> _Scan:
    """One pass over ``ds``: labels, episode ids, per-window state/action sums, NaN check."""
    from tqdm.auto import tqdm

    labels: list[np.ndarray] = []
    ids: list[str] = []
    sums: dict[str, list[np.ndarray]] = {"state": [], "state_sq": [], "action": [], "action_sq": []}
    frames = 0
    loader = make_loader(_without_images(ds), batch_size, num_workers=num_workers)
    for batch in tqdm(loader, desc="scan", disable=not progress, leave=False):
        check_finite(batch, where)
        labels.append(batch["label"].double().numpy().reshape(-1))
        ids.extend(str(e) for e in batch["episode_id"])
        for key in ("state", "action"):
            value = batch.get(key)
            if isinstance(value, Tensor):
                v = value.double()
                frames = v.shape[1]
                sums[key].append(v.sum(dim=1).numpy())
                sums[key + "_sq"].append((v * v).sum(dim=1).numpy())
    if not labels:
        raise UserError(f"{where} is empty")

    def cat(key: str) -> np.ndarray | None:
        return np.concatenate(sums[key]) if sums[key] else None

    return _Scan(np.concatenate(labels), ids, cat("state"), cat("state_sq"), cat("action"), cat("action_sq"),
                 frames)


def _without_images(ds: Dataset) -> Dataset:
    """``ds`` (or a Subset chain over it) reading no images when it can (``with_inputs``).

    Images are uint8, so they can hold no NaN; the scan needs labels, ids, state and action only,
    and decoding every image doubled the first epoch's cost.
    """
    if isinstance(ds, Subset):
        inner = _without_images(ds.dataset)
        return ds if inner is ds.dataset else Subset(inner, ds.indices)
    with_inputs = getattr(ds, "with_inputs", None)
    inputs = getattr(ds, "inputs", None)
    if callable(with_inputs) and inputs is not None and "images" in inputs:
        return with_inputs(k for k in inputs if k != "images")
    return ds


def _mean_std(s: np.ndarray | None, sq: np.ndarray | None, idx: np.ndarray, frames: int) -> tuple[Tensor, Tensor]:
    assert s is not None and sq is not None
    count = len(idx) * frames
    mean = s[idx].sum(axis=0) / count
    var = np.maximum(sq[idx].sum(axis=0) / count - mean ** 2, 0.0)
    return torch.tensor(mean, dtype=torch.float32), torch.tensor(np.sqrt(var), dtype=torch.float32)


def fingerprint(episode_ids: Sequence[str], labels: np.ndarray) -> str:
    """Short hash of which windows of which episodes (with their labels) a model was trained on."""
    h = hashlib.sha256()
    for eid, lab in sorted(zip(episode_ids, np.asarray(labels).round(6).tolist(), strict=True)):
        h.update(f"{eid}\t{lab}\n".encode())
    return h.hexdigest()[:16]


@contextlib.contextmanager
def _deterministic(seed: int, threads: int) -> Iterator[None]:
    """Seeded, deterministic torch for the duration; the caller's RNG and settings are restored."""
    was_det = torch.are_deterministic_algorithms_enabled()
    was_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    old_threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True, warn_only=True)
        if threads:
            torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(was_det, warn_only=was_warn)
            torch.set_num_threads(old_threads)


def _autocast(enabled: bool) -> contextlib.AbstractContextManager:
    return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


class _WeightedBCE(torch.nn.Module):
    """BCE with logits, class-balanced by ``pos_weight``; ``weighted``: each window by its ``weight``;
    ``early_weight``: a positive window ``early_window_s`` before its collision that many times."""

    def __init__(self, pos_weight: float, *, weighted: bool, early_weight: float = 1.0,
                 early_window_s: tuple[float, float] = (1.0, 3.0)) -> None:
        super().__init__()
        self.register_buffer("pos_weight", torch.tensor(pos_weight))
        self.weighted = weighted
        self.early_weight = float(early_weight)
        self.early_window_s = (float(early_window_s[0]), float(early_window_s[1]))

    def window_weights(self, batch: dict[str, Any], y: Tensor) -> Tensor | None:
        """Each window's weight in the loss (None: all alike)."""
        w = batch["weight"].float() if self.weighted and "weight" in batch else None
        if self.early_weight != 1.0 and "time_to_event_s" in batch:
            tte = batch["time_to_event_s"].float()
            lo, hi = self.early_window_s
            early = (y > 0.5) & (tte >= lo) & (tte <= hi)
            e = torch.where(early, self.early_weight, 1.0)
            w = e if w is None else w * e
        return w

    def forward(self, logits: Tensor, y: Tensor, weight: Tensor | None = None) -> Tensor:
        loss = F.binary_cross_entropy_with_logits(logits, y, pos_weight=self.pos_weight, reduction="none")
        if weight is not None:
            w = weight.float()
            return (loss * w).sum() / w.sum().clamp_min(1e-12)
        return loss.mean()


def _inputs(batch: dict[str, Any], cfg: ModelConfig) -> tuple[Tensor, Tensor | None, Tensor | None]:
    return (batch["images"], batch.get("state") if cfg.uses_state else None,
            batch.get("action") if cfg.uses_action else None)


def _evaluate_loss(model: DPM, loader: DataLoader, loss_fn: _WeightedBCE, bf16: bool) -> tuple[float, float]:
    """Mean loss and accuracy (threshold 0.5) of the deterministic net."""
    total, correct, n, wsum = 0.0, 0, 0, 0.0
    model.eval()
    with torch.no_grad():
        for batch in loader:
            check_finite(batch, "validation data")
            with _autocast(bf16):
                logits = model(*_inputs(batch, model.config), n_samples=0)[0].float()
            y = batch["label"].float()
            w = loss_fn.window_weights(batch, y)
            bw = float(w.sum()) if w is not None else float(len(y))
            total += float(loss_fn(logits, y, w)) * bw
            wsum += bw
            correct += int(((logits > 0).float() == y).sum())
            n += len(y)
    return total / max(wsum, 1e-12), correct / max(n, 1)


RESUME_FILE = "train_state.pt"


def _resume_signature(model_config: ModelConfig, cfg: TrainConfig, seed: int, fp: str,
                      init_state: dict[str, Tensor] | None) -> dict[str, Any]:
    # what must be equal for a resumed run to be the run that was interrupted
    init = None
    if init_state is not None:
        h = hashlib.sha256()
        for k in sorted(init_state):
            h.update(k.encode())
            h.update(init_state[k].detach().cpu().contiguous().numpy().tobytes())
        init = h.hexdigest()[:16]
    # to_dict: a field added at its default leaves older signatures equal
    return {"model_config": asdict(model_config), "train_config": to_dict(cfg), "seed": seed, "fingerprint": fp,
            "init_weights": init}


def _load_resume(path: Path, signature: dict[str, Any]) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)  # tensors and plain data only
        saved = state["signature"]
    except Exception as exc:  # a torn or foreign file: refuse rather than silently restart
        raise UserError(f"--resume: {path} is not a readable training state ({type(exc).__name__}); "
                        "delete it to start over") from None
    if saved != signature:
        diff = sorted(k for k in signature if saved.get(k) != signature[k])
        raise UserError(f"--resume: {path} belongs to another training run (differs in {', '.join(diff)})")
    return state


def _save_resume(path: Path, state: dict[str, Any]) -> None:
    import io

    from risk_plugin.files import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(state, buf)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def train(model_config: ModelConfig, train_ds: Dataset, val_ds: Dataset | None = None,
          cfg: TrainConfig | None = None, *, seed: int, progress: bool = True,
          init_state: dict[str, Tensor] | None = None,
          resume_dir: str | Path | None = None) -> tuple[DPM, TrainHistory]:
    """Train a DPM; returns ``(model with the best validation epoch's weights, history)``.

    ``resume_dir``: after every epoch the whole training state (weights, optimiser, best epoch,
    every random generator) is written atomically to ``resume_dir/train_state.pt``; a later call
    with the same data, configs and seed continues from the last finished epoch and gives the same
    result as an uninterrupted run (a state of another run is refused).

    ``val_ds=None``: ``cfg.val_fraction`` of the training episodes are held out for early stopping
    (0 = no validation: all epochs run and the last weights are kept). ``init_state``: start from
    these weights (a ``DPM.state_dict()`` of the same config) instead of a fresh initialisation;
    its normalisation statistics are kept, because the weights were learned on inputs scaled by them.
    """
    from tqdm.auto import tqdm

    cfg = cfg or TrainConfig()
    t0 = time.perf_counter()
    hist = TrainHistory()
    with _deterministic(seed, cfg.threads):
        scan = scan_dataset(train_ds, batch_size=max(cfg.batch_size, 64), num_workers=cfg.num_workers,
                            progress=progress)
        all_idx = np.arange(len(scan.labels))
        if val_ds is None and cfg.val_fraction > 0:
            tr_idx, va_idx = hold_out_episodes(scan.episode_ids, cfg.val_fraction, seed=seed)
            fit_ds: Dataset = Subset(train_ds, tr_idx.tolist())
            val_part: Dataset | None = Subset(train_ds, va_idx.tolist())
        else:
            tr_idx, fit_ds, val_part = all_idx, train_ds, val_ds
        labels = scan.labels[tr_idx]
        if not np.isin(labels, (0.0, 1.0)).all():
            raise UserError("training labels must be 0 or 1")
        n_pos, n_neg = float(labels.sum()), float(len(labels) - labels.sum())
        balanced = cfg.class_balanced and not cfg.sample_weights
        hist.pos_weight = (n_neg / n_pos) if (balanced and n_pos > 0 and n_neg > 0) else 1.0
        hist.n_train, hist.n_val = len(tr_idx), (len(val_part) if val_part is not None else 0)  # type: ignore[arg-type]
        tr_ids = [scan.episode_ids[i] for i in tr_idx]
        hist.train_episodes = len(set(tr_ids))
        hist.fingerprint = fingerprint(tr_ids, labels)
        base = train_ds
        while isinstance(base, Subset):
            base = base.dataset
        hist.dataset_fingerprint = str(getattr(base, "fingerprint", "") or "")

        model = DPM(model_config)
        if init_state is not None:
            model.load_state_dict(init_state)
            # weights widened to new state columns (train_pipeline.init_weights_from) leave their
            # normalisation NaN: those columns' statistics come from this training data
            unknown = ~torch.isfinite(model.state_mean) if model_config.uses_state else None
            if unknown is not None and bool(unknown.any()):
                mean, std = _mean_std(scan.state_sum, scan.state_sq, tr_idx, scan.frames)
                model.set_normalization(state_mean=torch.where(unknown, mean, model.state_mean),
                                        state_std=torch.where(unknown, std, model.state_std))
        else:
            norm: dict[str, Tensor] = {}
            if model_config.uses_state:
                norm["state_mean"], norm["state_std"] = _mean_std(scan.state_sum, scan.state_sq, tr_idx,
                                                                  scan.frames)
            if model_config.uses_action:
                norm["action_mean"], norm["action_std"] = _mean_std(scan.action_sum, scan.action_sq, tr_idx,
                                                                    scan.frames)
            model.set_normalization(**norm)

        loss_fn = _WeightedBCE(hist.pos_weight, weighted=cfg.sample_weights, early_weight=cfg.early_weight,
                               early_window_s=cfg.early_window_s)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        mask_gen = torch.Generator().manual_seed(seed + 1)
        train_loader = make_loader(fit_ds, cfg.batch_size, num_workers=cfg.num_workers, shuffle=True, seed=seed)
        val_loader = (make_loader(val_part, max(cfg.batch_size, 64), num_workers=cfg.num_workers)
                      if val_part is not None else None)
        best_state = copy.deepcopy(model.state_dict())
        best, bad_epochs, first_epoch = math.inf, 0, 1
        resume_path = Path(resume_dir) / RESUME_FILE if resume_dir is not None else None
        signature = _resume_signature(model_config, cfg, seed, hist.fingerprint, init_state)
        saved = _load_resume(resume_path, signature) if resume_path is not None else None
        if saved is not None:
            model.load_state_dict(saved["model"])
            opt.load_state_dict(saved["optimizer"])
            best_state, best, bad_epochs = saved["best_state"], saved["best"], saved["bad_epochs"]
            hist.epochs, hist.best_epoch = saved["epochs"], saved["best_epoch"]
            hist.stopped_early = saved["stopped_early"]
            mask_gen.set_state(saved["mask_gen"])
            assert train_loader.generator is not None
            train_loader.generator.set_state(saved["loader_gen"])
            torch.set_rng_state(saved["torch_rng"])
            first_epoch = len(hist.epochs) + 1
            if progress:
                print(f"resume: {len(hist.epochs)} epoch(s) done, continuing at epoch {first_epoch}", file=sys.stderr)
        for epoch in range(first_epoch, cfg.epochs + 1):
            if hist.stopped_early:
                break
            te = time.perf_counter()
            model.train()
            total, n = 0.0, 0
            bar = tqdm(train_loader, desc=f"epoch {epoch}/{cfg.epochs}", disable=not progress, leave=False)
            for batch in bar:
                check_finite(batch, "training data")
                y = batch["label"].float()
                with _autocast(cfg.bf16):
                    logits = model(*_inputs(batch, model_config), n_samples=1, generator=mask_gen)[0].float()
                w = loss_fn.window_weights(batch, y)
                loss = loss_fn(logits, y, w)
                if not torch.isfinite(loss.detach()):
                    raise UserError(f"training diverged at epoch {epoch} (loss {loss.item()}); lower lr")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                bw = float(w.sum()) if w is not None else float(len(y))
                total += loss.item() * bw
                n += bw
                bar.set_postfix(loss=f"{total / n:.4f}")
            row = {"epoch": epoch, "train_loss": total / max(n, 1)}
            if val_loader is not None:
                row["val_loss"], row["val_accuracy"] = _evaluate_loss(model, val_loader, loss_fn, cfg.bf16)
                score = row["val_loss"]
            else:
                score = -epoch  # no validation: the latest epoch is the best
            row["seconds"] = time.perf_counter() - te
            hist.epochs.append(row)
            if progress:
                tqdm.write("  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()),
                           file=sys.stderr)  # stdout may be the --json summary
            if score < best - (cfg.min_delta if val_loader is not None else 0.0):
                best, bad_epochs, hist.best_epoch = score, 0, epoch
                best_state = copy.deepcopy(model.state_dict())
            else:
                bad_epochs += 1
                if val_loader is not None and bad_epochs >= cfg.patience:
                    hist.stopped_early = epoch < cfg.epochs
            if resume_path is not None:
                assert train_loader.generator is not None
                _save_resume(resume_path, {
                    "signature": signature, "model": model.state_dict(), "optimizer": opt.state_dict(),
                    "best_state": best_state, "best": best, "bad_epochs": bad_epochs, "epochs": hist.epochs,
                    "best_epoch": hist.best_epoch, "stopped_early": hist.stopped_early,
                    "mask_gen": mask_gen.get_state(), "loader_gen": train_loader.generator.get_state(),
                    "torch_rng": torch.get_rng_state()})
            if hist.stopped_early:
                break
        model.load_state_dict(best_state)
        hist.best_val_loss = best if val_loader is not None else math.nan
    model.eval()
    hist.seconds = time.perf_counter() - t0
    return model, hist
