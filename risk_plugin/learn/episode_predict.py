"""``risk-plugin predict``: MC-dropout prediction for the window that ends at a given time of an episode file.

Checks that the episode provides what the checkpoint needs before loading the weights, runs the
stochastic passes, and summarises them as a ``RiskEstimate`` (mean, spread, fitted Gaussian, mode);
with an output directory it also draws the pass histogram.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from risk_plugin.errors import UserError
from risk_plugin.learn.episode_windows import check_episode, episode_window, frame_at

if TYPE_CHECKING:
    from risk_plugin.model.uncertainty import RiskEstimate


@dataclass(frozen=True)
class WindowPrediction:
    """The estimate for one window of an episode, where it sits in the episode, and what it cost."""

    episode: str  # the episode file as given
    requested_time_s: float
    episode_id: str
    frame: int  # index of the window's last frame
    time_s: float  # of that frame
    time_to_event_s: float
    collided: bool
    in_horizon: bool  # the window lies in the last horizon_s seconds the model was trained on
    estimate: RiskEstimate
    model_dir: Path
    seconds: float  # of the MC passes alone
    histogram: Path | None
    samples: int | None = None  # passes asked for (0: the deterministic net); None: len of the estimate

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` summary."""
        est = self.estimate
        return {
            "episode": self.episode, "episode_id": self.episode_id, "requested_time_s": self.requested_time_s,
            "time_s": round(self.time_s, 4), "frame": self.frame,
            "n_samples": est.n_samples if self.samples is None else self.samples,
            "p_mean": est.p_mean, "p_std": est.p_std, "p_q05": est.p_q05, "p_q95": est.p_q95,
            "mu": est.mu, "sigma": est.sigma, "mode": est.mode, "ashman_d": est.ashman_d,
            "label": int(self.collided), "collided": self.collided, "time_to_event_s": round(self.time_to_event_s, 4),
            "in_horizon": self.in_horizon, "model": str(self.model_dir), "seconds": round(self.seconds, 4),
            "histogram": str(self.histogram) if self.histogram is not None else None,
        }


PREDICT_MAX_ROWS = 8192  # rows per MC chunk: bounds the activations (the masks of all passes are drawn at once)
MEMORY_SHARE = 0.8  # of the memory available now that one prediction may plan to use


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def check_samples_fit(cfg: Any, samples: int, *, available: int | None = None) -> None:
    """UserError unless ``samples`` passes of ``cfg`` fit in :data:`MEMORY_SHARE` of the memory available.

    The bound is :func:`risk_plugin.model.dpm.mc_memory_bytes` with ``predict``'s chunking: the
    masks of all passes (drawn up front) plus one chunk of activations. ``available``: bytes, by
    default ``psutil.virtual_memory().available``.
    """
    from risk_plugin.model.dpm import mc_memory_bytes

    if available is None:
        import psutil

        available = int(psutil.virtual_memory().available)
    budget = MEMORY_SHARE * available
    need = mc_memory_bytes(cfg, samples, max_rows=PREDICT_MAX_ROWS)
    if need <= budget:
        return
    lo, hi = 0, samples  # the most passes that fit (need grows with the passes)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if mc_memory_bytes(cfg, mid, max_rows=PREDICT_MAX_ROWS) <= budget else (lo, mid - 1)
    raise UserError(f"--samples {samples} needs ~{_gb(need)} for this model ({len(cfg.cameras)} camera(s), "
                    f"{cfg.image_size}x{cfg.image_size}), more than {MEMORY_SHARE:.0%} of the {_gb(available)} "
                    f"of memory available; use --samples {lo} or fewer")


def check_window_finite(record: Any, frame: int, cfg: Any) -> None:
    """UserError naming the episode, the array, the frame (and column) of a NaN/inf the model would read."""
    import numpy as np

    lo, hi = frame - cfg.seq_len + 1, frame + 1
    for name, used, columns in (("state", cfg.uses_state, record.state_columns),
                                ("action", cfg.uses_action, record.action_columns)):
        if not used:
            continue
        window = np.asarray(getattr(record, name)[lo:hi], dtype=np.float64)
        bad = np.argwhere(~np.isfinite(window))
        if len(bad):
            f, c = (int(v) for v in bad[0])
            value = window[f, c]
            col = columns[c] if c < len(columns) else f"column {c}"
            raise UserError(f"episode {record.episode_id}: {name} holds {value} at frame {lo + f} "
                            f"(t={float(record.time_s[lo + f]):.2f} s, {col}), in the window ending at frame "
                            f"{frame}; the model cannot predict on it (pick another --time or regenerate the episode)")


def predict_episode_window(episode: str | Path, time_s: float, *, model: str | Path | None = None,
                           samples: int = 1000, seed: int = 0, bf16: bool = False,
                           out: str | Path | None = None) -> WindowPrediction:
    """``samples`` stochastic passes on the window ending at the frame nearest ``time_s`` of ``episode``.

    ``samples=0``: the deterministic net (no dropout; one p, no spread), as ``PluginConfig.samples``.
    ``model``: a model directory, default the shipped model. ``out``: directory for the histogram PNG
    (none drawn without it). Bad input (an unwritable ``out``, more passes than memory holds, an
    episode the model cannot read, NaN in the window) is a one-line UserError before any pass runs.
    """
    from risk_plugin.data.episode_io import read_episode
    from risk_plugin.files import check_output_dir
    from risk_plugin.model import checkpoint
    from risk_plugin.model.dpm import mc_predict
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.model.uncertainty import RiskEstimate

    if samples < 0:
        raise UserError(f"--samples must be >= 0 (0: the deterministic net), got {samples}")
    if out is not None:
        out = check_output_dir(out, what="--out")
    model_dir = resolve_model_dir(model)
    meta = checkpoint.read_meta(model_dir)
    cfg = meta["model_config"]
    check_samples_fit(cfg, samples)
    record = read_episode(episode)
    check_episode(meta, record)  # a one-line error before the weights are loaded
    frame = frame_at(record, time_s, cfg.seq_len)
    check_window_finite(record, frame, cfg)
    net, meta = checkpoint.load(model_dir)
    t0 = time.perf_counter()
    probs = mc_predict(net, episode_window(record, frame, cfg), samples, seed=seed, bf16=bf16,
                       max_rows=PREDICT_MAX_ROWS)[:, 0].numpy()
    latency = time.perf_counter() - t0
    est = RiskEstimate.from_samples(probs)
    tte = float(record.time_to_event_s[frame])
    t = float(record.time_s[frame])
    horizon_s = float((meta.get("dataset") or {}).get("horizon_s") or 5.0)
    histogram = None
    if out is not None:
        from risk_plugin.learn.figures import histogram_png

        what = "collision" if record.collided else "no collision"
        histogram = histogram_png(probs, out / f"{record.episode_id}_t{t:.2f}_n{samples}.png",
                                  title=f"{record.episode_id} at t={t:.2f} s ({tte:.2f} s before the event; {what})",
                                  note=f"p_mean {est.p_mean:.3f}  p_std {est.p_std:.3f}  mode {est.mode}")
    return WindowPrediction(
        episode=str(episode), requested_time_s=time_s, episode_id=record.episode_id, frame=frame, time_s=t,
        time_to_event_s=tte, collided=bool(record.collided), in_horizon=bool(0.0 <= tte <= horizon_s + 1e-4),
        estimate=est, model_dir=model_dir, seconds=latency, histogram=histogram, samples=samples)
