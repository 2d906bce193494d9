"""The Markdown reports of studies and cv runs: ``report.md`` (``experiment_markdown``) and ``cv.md`` (``cv_markdown``).

Both are written from the saved ``results.json`` / ``cv.json`` content alone, so a report can be
regenerated without rerunning anything. The study report puts the paper's own numbers (its V-REP
data, its random-window k-fold: mean, std) beside ours: ``PAPER`` and ``PAPER_ANOVA``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from risk_plugin.learn.markdown_format import fmt_mean_std, fmt_number, fmt_p_value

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
            lines.append(f"| {g} | {d['fold']} | {d['n_test']} | {d['test_episodes']} | {fmt_number(m.get('accuracy'), 4)} | "
                         f"{fmt_number(m.get('mcc'), 4)} | {fmt_number(m.get('auroc'))} | {fmt_number(m.get('average_precision'))} | "
                         f"{fmt_number(m.get('ece'))} | {fmt_number(m.get('mtta_s'), 2)} | {d.get('best_epoch')}/{d.get('epochs_run')} | "
                         f"{fmt_number(d.get('train_seconds'), 0)} |")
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
        cells = [fmt_mean_std(s.get(key), 2 if key == "mtta_s" else 4 if key in ("accuracy", "mcc") else 3)
                 for key, _ in TABLE_METRICS]
        if study:
            pk = (paper_keys or {}).get(g, g)
            cells += [_paper_cell(study, pk, "accuracy"), _paper_cell(study, pk, "mcc")]
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    return lines


def _anova_line(study: str, metric: str, a: Mapping[str, Any]) -> str:
    paper = PAPER_ANOVA.get(study, {}).get(metric)
    ours = (f"F = {fmt_number(a.get('F'))}, p = {fmt_p_value(a.get('p'))} (df {a.get('df_between')}, {a.get('df_within')})"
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
             f"{ds['collision_windows']} collision windows ({fmt_number(ds['collision_window_share'])}), {ds['image_size']}x{ds['image_size']} images, "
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
            lines += [f"| {g} | " + " | ".join(fmt_number(v.get(s)) for s in names) + " |" for g, v in scen.items()]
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
