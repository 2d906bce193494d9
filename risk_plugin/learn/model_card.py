"""``MODEL_CARD.md`` of a trained checkpoint, written from its ``model.json``.

What the model is, what data it saw (and the command that recreates that data), how it was
trained, its validation metrics and where it breaks. ``risk-plugin train`` writes it next to the
checkpoint; the shipped model's card is this text with a measured section appended by hand.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from risk_plugin.learn.markdown_format import fmt_number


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
        + f", fused into a collision probability for a window of {cfg.seq_len} frames at 20 Hz. "
        + _dropout_text(cfg, meta.get("served_as") or {}) +
        " Run it with many stochastic passes (`mc_predict`, e.g. 100-1000) and read the mean, spread and mode "
        "(certain / uncertain / conflicting)." + _serving_text(meta.get("serving") or {}), "",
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
        "metrics below."
        + (f" The split continues `{(meta.get('split') or {}).get('from')}`'s (`train --split-from`): its training "
           "episodes stay training, its held-out episodes stay held out, only episodes it did not name were drawn."
           if (meta.get("split") or {}).get("from") else ""), "",
        "## Training", "",
        f"- Command: `{meta.get('command')}`",
        *([f"- Started from the weights of `{meta['init_from']['dir']}`, which was trained by "
           f"`{meta['init_from'].get('command')}`" + (f" (itself started from `{meta['init_from']['init_from']}`)"
                                                      if meta["init_from"].get("init_from") else "") + "."]
          if meta.get("init_from") else []),
        f"- Adam lr {tc.get('lr')}, batch {tc.get('batch_size')}, "
        + ("BCE weighted per window by its episode's sample_weight (a calm traffic segment stands for the calm "
           "driving not kept; no class balancing, so p is calibrated to the traffic's own odds)"
           if tc.get("sample_weights") else f"class-balanced BCE (pos_weight {fmt_number(hist.get('pos_weight'))})")
        + ("; a positive window {:g}-{:g} s ".format(*tc.get("early_window_s", (1.0, 3.0)))
           + f"before its collision weighs {tc.get('early_weight', 1.0):g} times one just before it (`--early-weight`)"
           if tc.get("early_weight", 1.0) != 1.0 else "")
        + f", up to {tc.get('epochs')} epochs with patience {tc.get('patience')}: "
        f"{len(hist.get('epochs', []))} run, best epoch {hist.get('best_epoch')}, {meta.get('trained_s')} s on "
        f"{hw.get('cpu') or hw.get('platform')} ({hw.get('torch_threads')} torch threads), seed {meta.get('seed')}.",
        "",
        f"## Validation metrics (held-out episodes, MC mean of {n_mc} passes, threshold 0.5)", "",
    ]
    def metric_table(metrics: Mapping[str, Any]) -> list[str]:
        return ["| metric | value |", "|---|---:|"] + [f"| {label} | {fmt_number(metrics.get(key), nd)} |"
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
        *([f"- Road users: its windows are those of {', '.join(meta['trained_vclasses'])} (`trained_vclasses` in "
           "model.json); `run`, `sweep` and `traffic-eval` equip these classes by default (`--equip-vclass`)."]
          if meta.get("trained_vclasses") else []),
        f"- Inputs must match: cameras {','.join(cfg.cameras)} in this order at {cfg.image_size}x{cfg.image_size}, "
        f"{cfg.seq_len} frames at 20 Hz"
        + (f", state columns {','.join(meta.get('state_columns') or [])}" if cfg.uses_state else "")
        + (f" (the net reads only {','.join((meta.get('state_columns') or [])[i] for i in cfg.state_used)})"
           if cfg.uses_state and cfg.state_used and meta.get("state_columns") else "")
        + (f", action columns {','.join(meta.get('action_columns') or [])}" if cfg.uses_action else "")
        + " (normalisation statistics are stored in the checkpoint). `predict`/`run` refuse anything else.",
        *([f"- Its state includes a radar of the other vehicles (`radar` in model.json: {_radar_text(meta['radar'])}): "
           "the plugin senses it from SUMO's exact positions and speeds plus that noise. A real radar's missed "
           "targets, clutter and occlusion were never trained on."] if meta.get("radar") else []),
        *(["- Its state includes the right of way at the junction ahead (`road` in model.json: distance, priority / "
           "yield / stop / red, foes, SUMO's `isOpen`, distance to the next signal), read exact from SUMO, as an HD "
           "map and the signal's phase (V2X) would give it. A map that is wrong or a phase that is not received "
           "were never trained on."] if meta.get("road") else []),
        *(["- Its state includes where its path crosses other vehicles' at the junction ahead (`conflict` in "
           "model.json: the most pressing foe's time gap, both times and distances to the conflict point, who must "
           "yield), worked out from the map and every foe's exact lane position, speed and next turn, as V2X "
           "cooperative awareness would give them. Foes that send nothing were never trained on."]
          if meta.get("conflict") else []),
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


def _serving_text(serving: dict[str, Any]) -> str:
    """The plugin defaults the model asks for (``model.json`` ``serving``), in words."""
    tau = serving.get("flag_time_constant_s")
    if not tau:
        return ""
    return (f" The plugin flags it on an exponential average of each vehicle's p_mean with a {tau:g}-s time "
            "constant (`serving.flag_time_constant_s`; `run --flag-time-constant 0` flags each prediction alone).")


def _dropout_text(cfg: Any, served_as: dict[str, str]) -> str:
    """Where the dropout masks sat in training and where the MC passes put them."""
    gal = (f"Gal dropout (rate {cfg.dropout}) on inputs, recurrent connections and outputs, fixed over the "
           "time steps of a pass")
    head = (f"MC dropout (rate {cfg.dropout}) on the branch outputs and the fusion head only (`mc_scope` head: "
            "the ConvLSTM and LSTM branches are deterministic and run once for all passes)")
    if served_as.get("trained_mc_scope") == "gal" and cfg.mc_scope == "head":
        return f"Trained with {gal}; served with {head}, the same weights."
    return (gal if cfg.mc_scope == "gal" else head) + "."


def _radar_text(radar: dict) -> str:
    return (f"range {radar.get('range_m')} m, look-ahead {radar.get('horizon_s')} s, noise {radar.get('position_std_m')} m "
            f"and {radar.get('velocity_std_mps')} m/s per target")
