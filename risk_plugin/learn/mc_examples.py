"""MC-dropout samples behind the study's histogram figures: an episode's series and the three uncertainty modes.

``episode_series`` draws, at several times before an episode's event, independent sets of stochastic
passes (200 and 1000 by default, the paper's figures) of the window ending there;
``find_mode_examples`` searches held-out windows for the most certain, most uncertain and most
conflicting one. Both return, per column, the camera frames, the pass probabilities and their
``RiskEstimate``: what ``figures.histogram_grid`` draws and what ``report.md`` tabulates.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from risk_plugin.learn.episode_windows import episode_window

HIST_SAMPLES = (200, 1000)
HIST_TTE_S = (4.0, 3.0, 2.0, 1.0, 0.0)


def _frames_image(images: Any) -> np.ndarray:
    """Last frame of each camera side by side: uint8 [K, T, 3, H, W] tensor/array -> H x K*W x 3."""
    a = np.asarray(images)
    return np.concatenate([a[k, -1].transpose(1, 2, 0) for k in range(a.shape[0])], axis=1)


def _mc(model: Any, batch: Mapping[str, Any], n: int, seed: int, bf16: bool) -> np.ndarray:
    """Probabilities [n, windows] of ``n`` stochastic passes over ``batch``."""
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
