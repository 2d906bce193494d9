"""``risk-plugin bench uncertainty``: what each uncertainty signal costs beside what it buys.

* ``prediction_ms`` — one prediction of 16 vehicles (the served model, its served MC passes),
  timed alternately: ``served`` (``mc_predict`` as the plugin calls it without a familiarity fit),
  ``with_ood`` (the same call filling the fused features, plus the familiarity score: what a model
  with a fit serves), ``gal_std`` (the extra ``--gal-samples`` passes with Gal-scope masks that
  the ``gal_std`` signal runs), ``warning_head`` (a model with a warning head: its score for each of
  the 16 vehicles as the plugin computes it, each row from its vehicle's history, scored in one batch); each with its ratio to ``served`` (median of side-by-side ratios);
* ``realtime_factor_16`` — the plugin in SUMO with 16 equipped vehicles (``bench step``'s setting),
  the model with and without its familiarity fit, alternately; ``ratio`` the median of the
  side-by-side wall-time ratios (the issue's target: RTF drops by at most 15 %, ratio <= 1/0.85).

Needs a model with a familiarity fit (``risk-plugin familiarity``).
"""
from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

VEHICLES = 16


def bench_uncertainty(*, repeats: int = 5, model_dir: str | None = None, threads: int = 1,
                      gal_samples: int = 8, sim_s: float = 10.0) -> list[dict]:
    import torch

    from risk_plugin.errors import UserError
    from risk_plugin.learn.provenance import hardware_info
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import resolve_model_dir

    model, meta = load(resolve_model_dir(model_dir))
    fam = model.familiarity
    if fam is None:
        raise UserError("bench uncertainty needs --model with a familiarity fit (risk-plugin familiarity)")
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        from risk_plugin.plugin.config import PluginConfig

        samples = PluginConfig().samples
        machine = {"cpu": hardware_info()["cpu"], "torch_threads": threads, "n_samples": samples,
                   "vehicles": VEHICLES, "repeats": repeats}
        rows = _prediction_ms(model, fam, samples=samples, gal_samples=gal_samples, repeats=repeats, machine=machine)
        from risk_plugin.plugin.config import model_every

        # at a prediction every frame (the most the familiarity can cost) and at the model's own interval (as served)
        for every in dict.fromkeys((1, model_every(meta))):
            rows.append(_rtf(model, meta, fam, samples=samples, sim_s=sim_s, repeats=repeats, machine=machine,
                             every=every))
        return rows
    finally:
        torch.set_num_threads(old)
        model.familiarity = fam


def _prediction_ms(model: Any, fam: Any, *, samples: int, gal_samples: int, repeats: int,
                   machine: dict[str, Any]) -> list[dict]:
    import torch

    from risk_plugin.model.dpm import gal_scope_copy, mc_predict

    cfg = model.config
    g = torch.Generator().manual_seed(0)
    k, s, t = len(cfg.cameras), cfg.image_size, cfg.seq_len
    batch = {"images": torch.randint(0, 256, (VEHICLES, k, t, 3, s, s), generator=g, dtype=torch.uint8),
             "state": torch.randn(VEHICLES, t, cfg.state_dim, generator=g),
             "action": torch.randn(VEHICLES, t, cfg.action_dim, generator=g)}
    gal = gal_scope_copy(model)
    bank = model.sample_masks(samples, 1, generator=torch.Generator().manual_seed(0),
                              device=model.head_out.weight.device)

    def served() -> None:
        mc_predict(model, batch, samples, seed=0, masks=bank)

    from risk_plugin.model.familiarity import image_statistics

    sensed = np.zeros((VEHICLES, len(fam.sensor_columns)))  # a sensor part's readings (their values cost nothing)

    def with_ood() -> None:  # what the listener does for risk.ood: the features, the pictures' statistics, the score
        feats: dict[str, Any] = {}
        mc_predict(model, batch, samples, seed=0, masks=bank, features_out=feats)
        feats["image"] = image_statistics(batch["images"])
        if len(fam.sensor_columns):
            feats["sensors"] = sensed
        if fam.domain is not None:  # its TraCI reads are timed in SUMO, by realtime_factor_16
            feats["domain"] = np.zeros(VEHICLES)
        fam.ood(feats)

    def gal_std() -> None:
        mc_predict(gal, batch, gal_samples, seed=1).std(dim=0)

    calls = {"served": served, "with_ood": with_ood, "gal_std": gal_std}
    head = getattr(model, "warning", None)
    if head is not None:
        from risk_plugin.model.warning import HISTORY, base_row, row_features

        histories: list[list[Any]] = [[] for _ in range(VEHICLES)]

        def warning_head() -> None:
            rows = []
            for v in range(VEHICLES):  # each vehicle's row from its own history, one batch: as the listener
                base = base_row(0.01, 0.005, 0.02, 0.003, [1.2, 2.5, float("nan"), 3.0], [0.0] * len(head.columns))
                rows.append(row_features(histories[v], base))
                histories[v] = [*histories[v][-(HISTORY - 2):], base]
            head.score(np.stack(rows))

        calls["warning_head"] = warning_head
    for f in calls.values():  # warm-up
        f()
    times: dict[str, list[float]] = {n: [] for n in calls}
    for _ in range(repeats):
        for name, f in calls.items():
            t0 = time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t0)
    rows = []
    for name in calls:
        ratio = statistics.median(a / b for a, b in zip(times[name], times["served"], strict=True))
        rows.append({"bench": "uncertainty", "figure": "prediction_ms", "signal": name, "unit": "ms",
                     "value": round(statistics.median(times[name]) * 1000, 2), "ratio_to_served": round(ratio, 3),
                     **({"gal_samples": gal_samples} if name == "gal_std" else {}), **machine})
    return rows


def _rtf(model: Any, meta: dict[str, Any], fam: Any, *, samples: int, sim_s: float, repeats: int,
         machine: dict[str, Any], every: int = 1) -> dict:
    from importlib import resources
    from pathlib import Path

    from risk_plugin.bench.step import _timed
    from risk_plugin.sim.frames import RecordConfig, open_bridge

    net = Path(str(resources.files("sumo_nets") / "intersection.net.xml"))
    walls: dict[str, list[float]] = {"without": [], "with": []}
    runs: dict[str, list[dict]] = {"without": [], "with": []}
    with open_bridge(net, RecordConfig(cameras=tuple(model.config.cameras),
                                       image_size=int(model.config.image_size))) as bridge:
        _timed(model, bridge, equipped=1, samples=samples, sim_s=1.0, seed=0, model_meta=meta)  # warm-up
        for r in range(repeats):
            order = ("without", "with") if r % 2 == 0 else ("with", "without")
            for kind in order:
                model.familiarity = fam if kind == "with" else None
                res = _timed(model, bridge, equipped=VEHICLES, samples=samples, sim_s=sim_s, seed=r, model_meta=meta,
                             every=every)
                walls[kind].append(res["wall_s"])
                runs[kind].append(res)
    model.familiarity = fam
    rtf = {k: statistics.median(r["sim_s"] / r["wall_s"] for r in v) for k, v in runs.items()}
    ratio = statistics.median(w / o for w, o in zip(walls["with"], walls["without"], strict=True))
    return {"bench": "uncertainty", "figure": "realtime_factor_16", "unit": "sim_s/wall_s",
            "value": round(rtf["with"], 3), "without_familiarity": round(rtf["without"], 3),
            "wall_ratio_with_over_without": round(ratio, 4), "rtf_drop": round(1 - 1 / ratio, 4), "sim_s": sim_s,
            "every": every,
            "mean_equipped_measured": round(statistics.mean(r["mean_equipped"] for r in runs["with"]), 2), **machine}
