"""Judge a model by net: the plugin on factory nets it never saw, DPM and SUMO's TTC side by side.

``run_traffic_eval`` builds the held-out nets (the factory with its own seed, so none is a
training net; junction types may include ones the training never drew), runs ``risk-plugin run``
on every one with the same equipped share, MC passes and seeds, keeps each net's risk log and
summary under ``out/runs/`` (a killed evaluation resumes: finished nets are kept), and pools them:

* per net and pooled, per method (``dpm``, ``ttc``): AUROC and AP of the risk against "collides
  within the horizon", collisions, warned collisions, mean lead, false flags per equipped hour;
* calm traffic: the share of equipped frames flagged among vehicles that never collide;
* uncertainty: the DPM's mean ``p_std`` on nets of junction types seen in training ("in
  distribution") and on the others ("out of distribution").
* collisions by who saw them: SUMO itself reported the collision (within ``SUMO_MATCH_S`` of the
  vehicle's first contact by either account), or only the boxes touched (SUMO's junction model missed it); each
  kind scored with the calm vehicles (:func:`score_by_source`). SUMO's TTC can only foresee what its
  own models call a conflict, so the DPM and TTC are compared on both.

Everything lands in ``out/traffic_eval.json`` and ``out/traffic_eval.md``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from risk_plugin.config import to_dict
from risk_plugin.data.factory import FactoryConfig, build_factory, plan_nets
from risk_plugin.errors import FieldError, UserError
from risk_plugin.files import atomic_write_text, check_output_dir
from risk_plugin.plugin.config import PluginConfig, resolve_for_model
from risk_plugin.plugin.risklog import HORIZON_S, flag_scores
from risk_plugin.sim.equip import TRAINED_VCLASSES, EquipPolicy, checked_vclasses

FRAME_S = 0.05


@dataclass(frozen=True, kw_only=True)
class TrafficEvalConfig:
    model: str | None = None  # None: the shipped model
    factory: FactoryConfig = field(default_factory=lambda: FactoryConfig(nets=8, seed=1, insert_until_s=180.0))
    trained_junction_types: tuple[str, ...] = ("priority", "traffic_light", "right_before_left")
    equip_probability: float = 0.3
    end_s: float = 200.0
    seed: int = 0
    plugin: PluginConfig = field(default_factory=lambda: PluginConfig(samples=30, every=1))
    equip_vclasses: tuple[str, ...] | None = TRAINED_VCLASSES  # the classes equipped by chance (None: all)
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("equip_vclasses",)  # saved evaluations predate it

    def __post_init__(self) -> None:
        object.__setattr__(self, "equip_vclasses", checked_vclasses(self.equip_vclasses, owner="TrafficEvalConfig"))
        if not (isinstance(self.equip_probability, int | float) and 0 < self.equip_probability <= 1):
            raise FieldError("TrafficEvalConfig", "equip_probability", f"must be within (0, 1], got {self.equip_probability}")
        if not (math.isfinite(self.end_s) and self.end_s > 0):
            raise FieldError("TrafficEvalConfig", "end_s", f"must be > 0 s, got {self.end_s}")
        object.__setattr__(self, "trained_junction_types", tuple(self.trained_junction_types))


def score_rows(table: Any, *, every: int) -> dict[str, Any]:
    """score_log per method, plus calm share flagged and mean p_std (DPM rows)."""
    from risk_plugin.plugin.risklog import score_log

    out: dict[str, Any] = {}
    if table.num_rows == 0:
        return out
    for s in score_log(table, eval_interval_s=every * FRAME_S):
        out[s.method] = s.as_dict()
    from risk_plugin.plugin.risklog import FlagTimeline

    d = {c: table.column(c).to_numpy(zero_copy_only=False) for c in ("method", "vehicle_id", "flagged", "p_std",
                                                                      "time_to_collision_s", "time_s")}
    for method in out:
        m = d["method"] == method
        timeline = FlagTimeline(d["vehicle_id"][m], d["time_s"][m], d["time_to_collision_s"][m])
        flagged = timeline.sorted_flags(d["flagged"][m])
        calm = timeline.calm
        out[method]["calm_rows"] = int(calm.sum())
        out[method]["calm_flagged_share"] = float(flagged[calm].mean()) if calm.any() else None
        out[method]["mean_p_std"] = float(np.mean(d["p_std"][m].astype(np.float64))) if m.any() else None
    if "dpm" in out:  # is p the chance it claims to be, in this traffic? (TTC's score is no probability)
        from risk_plugin.model.calibration import expected_calibration_error

        m = d["method"] == "dpm"
        p = table.column("p_mean").to_numpy(zero_copy_only=False)[m].astype(np.float64)
        y = (np.nan_to_num(d["time_to_collision_s"][m].astype(np.float64), nan=np.inf) <= HORIZON_S).astype(float)
        out["dpm"].update(mean_p=float(p.mean()), positive_share=float(y.mean()),
                          brier=float(np.mean((p - y) ** 2)), ece=float(expected_calibration_error(y, p)))
    return out


THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7)


def _by_threshold(table: Any, *, every: int, time_constant_s: float = 0.0,
                  served: float | None = None) -> list[dict[str, Any]]:
    """The DPM's flags re-drawn at other thresholds (``flagged = score >= t``, the score as the plugin
    drew its flag: :func:`flag_scores`; ``served``, the threshold the runs flagged at, among them)
    from the logged ``p_mean``: the trade-off between warned
    collisions and false flags, with no rerun. AUROC and AP do not depend on the threshold."""
    import pyarrow as pa
    import pyarrow.compute as pc

    dpm = table.filter(pc.equal(table.column("method"), "dpm"))
    if dpm.num_rows == 0:
        return []
    score = pa.array(flag_scores(dpm, time_constant_s).astype(np.float32))  # the log keeps p_mean in float32
    out = []
    for t in sorted({*THRESHOLDS, *((float(served),) if served is not None else ())}):
        out.append({"threshold": t, **flag_outcome(dpm, pc.greater_equal(score, pa.scalar(t, pa.float32())),
                                                   every=every)})
    return out


FLAG_OUTCOME = ("warned_collisions", "collisions", "mean_lead_time_s", "false_flags_per_hour", "calm_flagged_share")


def flag_outcome(dpm: Any, flagged: Any, *, every: int) -> dict[str, Any]:
    """What the DPM rows ``dpm`` warn of when their flags are ``flagged`` (one bool per row) instead
    of the logged ones: warned collisions, lead, false flags per hour, calm share flagged."""
    s = score_rows(dpm.set_column(dpm.column_names.index("flagged"), "flagged", flagged), every=every).get("dpm", {})
    return {k: s.get(k) for k in FLAG_OUTCOME}


class NetFlagCounts:
    """What a threshold's flags do on each net of some DPM rows, counted with no loop over vehicles,
    so that a threshold search and a bootstrap over nets stay cheap: per net, its rows, its false
    flags and its calm vehicles' rows and flagged rows, as ``score_log`` and ``score_rows`` count
    them (one :class:`~risk_plugin.plugin.risklog.FlagTimeline`). Nets are the vehicle ids' prefix
    before the last ``/`` (``read_eval_logs`` qualifies ids by directory and net)."""

    def __init__(self, table: Any) -> None:
        from risk_plugin.plugin.risklog import FlagTimeline

        self.timeline = FlagTimeline.of(table)
        names = [str(v).rsplit("/", 1)[0] for v in self.timeline.vehicle_names.tolist()]
        net_names, vehicle_net = np.unique(np.asarray(names, dtype=object), return_inverse=True)
        self.net_names = [str(n) for n in net_names]
        self.net = vehicle_net[self.timeline.vehicle]
        n = len(self.net_names)
        self.rows = np.bincount(self.net, minlength=n).astype(np.float64)
        self.calm_rows = np.bincount(self.net, weights=self.timeline.calm, minlength=n)

    def counts(self, flagged: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(false flags, calm rows flagged) per net, for one bool per row of the table (its order)."""
        t = self.timeline
        n = len(self.net_names)
        return (np.bincount(self.net, weights=t.false_flags(flagged), minlength=n),
                np.bincount(self.net, weights=t.sorted_flags(flagged) & t.calm, minlength=n))


def pooled_rates(counts: NetFlagCounts, false_flags: np.ndarray, calm_flagged: np.ndarray, *, every: int,
                 weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """False flags per equipped-vehicle hour and share of calm frames flagged, pooled over nets, for
    each row of ``weights`` (how often each net is drawn; None: each net once)."""
    w = np.ones((1, len(counts.rows))) if weights is None else np.atleast_2d(weights)
    hours = np.maximum(w @ counts.rows * every * FRAME_S / 3600.0, 1e-12)
    calm_rows = w @ counts.calm_rows
    calm = np.divide(w @ calm_flagged, calm_rows, out=np.zeros_like(calm_rows), where=calm_rows > 0)
    return (w @ false_flags) / hours, calm


def net_draws(nets: int, *, resamples: int, seed: int) -> np.ndarray:
    """``resamples`` bootstrap draws of ``nets`` nets with replacement: how often each is drawn, one
    row per draw (the weights of :func:`pooled_rates`)."""
    return np.random.default_rng(seed).multinomial(nets, np.full(nets, 1.0 / nets), size=resamples).astype(np.float64)


def net_bootstrap_interval(table: Any, *, every: int, level: float = 0.9, resamples: int = 2000,
                           seed: int = 0) -> dict[str, Any]:
    """How far the pooled false flags per hour and calm share flagged of ``table``'s logged flags
    (one method's rows) could move on another draw of nets like these: the central ``level``
    interval over ``resamples`` bootstrap draws of its nets (with replacement)."""
    counts = NetFlagCounts(table)
    n = len(counts.net_names)
    draws = net_draws(n, resamples=resamples, seed=seed)
    ff, calm = counts.counts(table.column("flagged").to_numpy(zero_copy_only=False).astype(bool))
    ff_b, calm_b = pooled_rates(counts, ff, calm, every=every, weights=draws)
    q = ((1 - level) / 2, (1 + level) / 2)
    return {"level": level, "resamples": resamples, "nets": n,
            "false_flags_per_hour": [float(x) for x in np.quantile(ff_b, q)],
            "calm_flagged_share": [float(x) for x in np.quantile(calm_b, q)]}


class FeatureKeeper:
    """The fused features of every prediction of one run, kept for ``risk-plugin familiarity``."""

    def __init__(self) -> None:
        from risk_plugin.model.familiarity import KEPT

        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in KEPT}
        self.time_s: list[np.ndarray] = []
        self.vehicle_id: list[str] = []

    def __call__(self, now: float, ids: list[str], features: dict[str, np.ndarray]) -> None:
        for k in self.parts:  # the wide features in half precision; the few image statistics in full (a colour
            # cast of 1e-4 with a spread of 1e-4 is lost in float16's steps)
            self.parts[k].append(features[k].astype(np.float32 if k == "image" else np.float16))
        self.time_s.append(np.full(len(ids), now))
        self.vehicle_id.extend(ids)

    def save(self, path: Path) -> None:
        """``path`` (.npz): fused and hidden [N, D] float16, image [N, 7 x cameras] float32, time_s,
        vehicle_id; written atomically."""
        import io

        from risk_plugin.files import atomic_write_bytes

        buf = io.BytesIO()
        arrays = {k: np.concatenate(v) if v else np.zeros((0, 0), np.float16) for k, v in self.parts.items()}
        np.savez(buf, **arrays, time_s=np.concatenate(self.time_s) if self.time_s else np.zeros(0),
                 vehicle_id=np.array(self.vehicle_id, dtype=str))
        atomic_write_bytes(path, buf.getvalue())


def features_path(runs_dir: Path, net_id: str) -> Path:
    return runs_dir / f"{net_id}.features.npz"


def _run_net(config: TrafficEvalConfig, sumocfg: Path, log: Path, model: Any, meta: Any,
             features: Path | None = None) -> dict[str, Any]:
    from risk_plugin.plugin.run import RunConfig, run

    rc = RunConfig(sumocfg=str(sumocfg), model=config.model, seed=config.seed, end_s=config.end_s, log=str(log),
                   plugin=replace(config.plugin, react="none", seed=config.seed),
                   equip=EquipPolicy(probability=config.equip_probability, seed=config.seed,
                                     vclasses=config.equip_vclasses))
    keeper = FeatureKeeper() if features is not None else None
    result = run(rc, model=model, model_meta=meta, feature_sink=keeper)
    if keeper is not None:
        keeper.save(features)
    s = result.summary()
    return {k: s[k] for k in ("simulated_s", "wall_s", "realtime_factor", "evaluations", "equipped_vehicles",
                              "collisions", "sumo_collisions", "rule_collisions", "contacts")}


SUMO_MATCH_S = 1.0  # a collision SUMO reports this soon after the boxes first touch is that contact
COLLISION_SOURCES = ("sumo", "contact")


def collision_sources(nets: dict[str, dict[str, Any]]) -> dict[str, str] | None:
    """Each collision of the run summaries ``nets`` (net key -> summary) by who saw it, keyed
    ``<net key>/<vehicle id>`` as the scored tables qualify vehicles: ``"sumo"`` when SUMO itself
    reported a collision of the vehicle within :data:`SUMO_MATCH_S` of its first contact, else
    ``"contact"`` (only the boxes touched: grazes and junction crossings SUMO's junction model misses).
    None when some run did not record SUMO's own (older than the split): no split of part of the nets."""
    if any(summary.get("sumo_collisions") is None for summary in nets.values()):
        return None
    return {f"{net}/{v}": "sumo" if v in (sumo := summary["sumo_collisions"])
            and float(sumo[v]) - float(t) <= SUMO_MATCH_S + 1e-9 else "contact"
            for net, summary in nets.items() for v, t in (summary.get("collisions") or {}).items()}


def score_by_source(table: Any, sources: dict[str, str] | None, *, every: int) -> dict[str, Any] | None:
    """Per collision source, :func:`score_rows` of the rows with the other source's colliders left out:
    the calm vehicles and this source's colliders (warned, lead; AUROC and AP of those rows). None when
    ``sources`` (keyed by the table's vehicle ids) is None."""
    if sources is None:
        return None
    import pyarrow as pa
    import pyarrow.compute as pc

    out: dict[str, Any] = {}
    for source in COLLISION_SOURCES:
        other = pa.array(sorted(v for v, s in sources.items() if s != source), pa.string())
        keep = pc.invert(pc.is_in(table.column("vehicle_id"), value_set=other))
        out[source] = score_rows(table.filter(keep), every=every)
    return out


def calibration_nets(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The nets (``fitted_on`` entries) a model's calibration was fitted on, with those of every
    calibration it was composed onto (``calibrate`` on an already calibrated model)."""
    out: list[dict[str, Any]] = []
    block = meta.get("calibration")
    while isinstance(block, dict):
        out += [f for f in (block.get("fitted_on") or []) if isinstance(f, dict)]
        block = block.get("composed_onto")
    return out


def _refuse_calibration_nets(meta: dict[str, Any], factory: Any) -> None:
    """A model calibrated on nets of this factory seed would be judged on what it was fitted to (a
    user's own net is not a factory net, whatever seed draws its demand)."""
    if factory.user_net:
        return
    for fitted in calibration_nets(meta):
        if fitted.get("seed") == factory.seed:
            raise UserError(f"the model was calibrated on nets of factory seed {factory.seed} ({fitted.get('dir')}): "
                            f"judge it on another --factory-seed")


def judged_decisions(table: Any, nets: dict[str, dict[str, Any]], *, every: int, time_constant_s: float,
                     truth: str = "rule", union_ttc_s: float | None = None) -> dict[str, Any]:
    """The warning trade-off of every method against every truth the logs carry
    (:func:`~risk_plugin.judge.decision.decision_table`, without its curves), ``truth`` first (the
    headline's), and the nets' contacts by kind (:mod:`risk_plugin.sim.contacts`)."""
    from risk_plugin.judge.decision import decision_table, strip_curves
    from risk_plugin.sim.contacts import TRUTHS, check_truth, contact_kinds_table, first_contacts

    decisions: dict[str, Any] = {}
    for t in [check_truth(truth), *(t for t in TRUTHS if t != truth)]:
        try:
            decisions[t] = strip_curves(decision_table(table, eval_interval_s=every * FRAME_S, truth=t,
                                                       time_constant_s=time_constant_s, union_ttc_s=union_ttc_s))
        except UserError:  # logs written before the truth columns: that truth is not there to score
            continue
    contacts = None
    if all(n.get("contacts") is not None for n in nets.values()):
        contacts = contact_kinds_table([{**c, "vehicle_id": f"{net}/{c['vehicle_id']}"}
                                        for net, n in nets.items() for c in first_contacts(n["contacts"])])
    return {"decision": decisions, "contact_kinds": contacts}


def run_traffic_eval(config: TrafficEvalConfig, *, out: str | Path, log: Any = None,
                     truth: str = "rule", features: bool = False) -> dict[str, Any]:
    """See the module docstring; returns the pooled report (also written to ``out``). ``truth``: the
    collisions the headline of the warning trade-off counts (every truth the logs carry is scored).
    ``features``: also keep every prediction's fused features as ``runs/<net>.features.npz`` (what
    ``risk-plugin familiarity`` fits on); a net run without them is run again."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from risk_plugin.model.checkpoint import weights_sha256
    from risk_plugin.model.shipped import resolve_model_dir
    from risk_plugin.plugin.risklog import read_log
    from risk_plugin.plugin.run import load_model_for_run

    say = log or (lambda m: None)
    out = check_output_dir(out, what="--out")
    model, meta = load_model_for_run(config.model, None)
    _refuse_calibration_nets(meta, config.factory)
    model_dir = resolve_model_dir(config.model)
    # the model's serving defaults (e.g. its flag time constant) are part of what is evaluated
    config = replace(config, plugin=resolve_for_model(config.plugin, meta))
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    signature = to_dict(config)
    sig_file = out / "config.json"
    if sig_file.is_file() and json.loads(sig_file.read_text()) != signature:
        raise UserError(f"{out} holds an evaluation with another config; use another --out")
    atomic_write_text(sig_file, json.dumps(signature, indent=2) + "\n")
    built = build_factory(out / "nets", config.factory, log=say)
    if not built.built:
        raise UserError(f"no net of the factory could be built ({len(built.rejected)} rejected)")
    specs = {s.net_id: s for s in plan_nets(config.factory)}
    per_net: dict[str, Any] = {}
    tables: dict[str, list[Any]] = {"all": [], "in": [], "out": []}
    for net_id in built.built:
        spec = specs[net_id]
        summary_path, log_path = runs_dir / f"{net_id}.json", runs_dir / f"{net_id}.parquet"
        feats = features_path(runs_dir, net_id) if features else None
        if summary_path.is_file() and log_path.is_file() and (feats is None or feats.is_file()):
            summary = json.loads(summary_path.read_text())
            say(f"traffic-eval: {net_id} kept")
        else:
            say(f"traffic-eval: {net_id} ({spec.kind}, {spec.junction_type}, {spec.lanes} lane(s)) ...")
            summary = _run_net(config, out / "nets" / net_id / "scenario.sumocfg", log_path, model, meta, feats)
            summary.update({"kind": spec.kind, "junction_type": spec.junction_type, "lanes": spec.lanes})
            atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
        table = read_log(log_path)
        ids = pa.array([f"{net_id}/{v}" for v in table.column("vehicle_id").to_pylist()], type=pa.string())
        table = table.set_column(table.column_names.index("vehicle_id"), "vehicle_id", ids)
        summary["scores"] = score_rows(table, every=config.plugin.every)
        per_net[net_id] = summary
        tables["all"].append(table)
        tables["in" if spec.junction_type in config.trained_junction_types else "out"].append(table)
    pooled = {name: score_rows(pa.concat_tables(ts, promote_options="default"), every=config.plugin.every) if ts else {}
              for name, ts in tables.items()}
    everything = pa.concat_tables(tables["all"], promote_options="default")
    by_threshold = _by_threshold(everything, every=config.plugin.every,
                                 time_constant_s=config.plugin.flag_time_constant_s or 0.0,
                                 served=config.plugin.flag_threshold)
    intervals = {m: net_bootstrap_interval(everything.filter(pc.equal(everything.column("method"), m)),
                                           every=config.plugin.every, seed=config.seed)
                 for m in ("dpm", "ttc") if m in pooled["all"]}
    report = {"config": signature, "model": str(meta.get("dir") or config.model or "shipped"),
              "model_weights_sha256": weights_sha256(model_dir),
              "model_calibration": ({"scale": model.calibration.scale, "bias": model.calibration.bias}
                                    if not model.calibration.is_identity else None),
              "horizon_s": HORIZON_S, "nets": per_net, "pooled": pooled["all"],
              "pooled_interval": intervals,
              "in_distribution": pooled["in"], "out_of_distribution": pooled["out"],
              "dpm_by_threshold": by_threshold,
              "by_collision_source": score_by_source(everything, collision_sources(per_net), every=config.plugin.every),
              **judged_decisions(everything, per_net, every=config.plugin.every,
                                 time_constant_s=config.plugin.flag_time_constant_s or 0.0, truth=truth),
              "rejected_nets": built.rejected}
    atomic_write_text(out / "traffic_eval.json", json.dumps(report, indent=2, default=str) + "\n")
    atomic_write_text(out / "traffic_eval.md", format_report(report))
    return report


def fmt_value(v: Any, fmt: str = ".3f") -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def format_report(report: dict[str, Any]) -> str:
    return format_table([(net_id, n["kind"], n["junction_type"], n["scores"]) for net_id, n in report["nets"].items()],
                        report)


def format_table(named: list[tuple[str, str, str, dict[str, Any]]], report: dict[str, Any], *,
                 first_column: str = "net", pooled_name: str = "**all held-out nets**") -> str:
    """The markdown of a report: its ``named`` rows (name, kind, junction type, scores), then the
    pooled, seen and unseen junction types' rows, the bootstrap interval, the calibration table and
    the DPM at other thresholds (``traffic-eval``'s nets, or ``traffic-pool``'s evaluations)."""
    lines = [f"| {first_column} | kind | junction | method | AUROC | AP | warned / collisions | mean lead s "
             "| false flags / h | calm flagged | mean p_std |", "|---|---|---|---|---|---|---|---|---|---|---|"]

    def rows(name: str, kind: str, jtype: str, scores: dict[str, Any]) -> None:
        for method in ("dpm", "ttc"):
            s = scores.get(method)
            if not s:
                continue
            lines.append(f"| {name} | {kind} | {jtype} | {method} | {fmt_value(s['auroc'])} | {fmt_value(s['average_precision'])} | "
                         f"{s['warned_collisions']} / {s['collisions']} | {fmt_value(s['mean_lead_time_s'], '.2f')} | "
                         f"{fmt_value(s['false_flags_per_hour'], '.1f')} | {fmt_value(s['calm_flagged_share'], '.4f')} | "
                         f"{fmt_value(s['mean_p_std'], '.4f')} |")

    for name, kind, jtype, scores in named:
        rows(name, kind, jtype, scores)
    rows(pooled_name, "", "", report["pooled"])
    rows("seen junction types", "", "", report["in_distribution"])
    rows("unseen junction types", "", "", report["out_of_distribution"])
    spans = [(m, i) for m, i in (report.get("pooled_interval") or {}).items() if i]
    if spans:
        lines += ["", "How far the pooled figures could move on other nets like these (central "
                      f"{spans[0][1]['level']:.0%} interval over {spans[0][1]['resamples']} bootstrap draws of the "
                      f"{spans[0][1]['nets']} nets):", ""]
        lines += [f"- {m}: false flags / h {i['false_flags_per_hour'][0]:.1f} – {i['false_flags_per_hour'][1]:.1f}; "
                  f"calm flagged {i['calm_flagged_share'][0]:.4f} – {i['calm_flagged_share'][1]:.4f}" for m, i in spans]
    lines += source_lines(report.get("by_collision_source"))
    lines += decision_lines(report)
    cal = [(name, (report.get(key) or {}).get("dpm") or {}) for name, key in (
        ("all held-out nets", "pooled"), ("seen junction types", "in_distribution"),
        ("unseen junction types", "out_of_distribution"))]
    cal = [(name, s) for name, s in cal if s.get("mean_p") is not None]
    if cal:
        lines += ["", f"Is the DPM's p_mean the chance it claims? Against a collision within "
                      f"{report.get('horizon_s', HORIZON_S):g} s, every logged prediction:", "",
                  "| rows | mean p_mean | share followed by a collision | Brier | ECE (15 bins) |", "|---|---|---|---|---|"]
        for name, s in cal:
            lines.append(f"| {name} | {s['mean_p']:.4f} | {s['positive_share']:.4f} | {s['brier']:.4f} | "
                         f"{s['ece']:.4f} |")
    if report.get("dpm_by_threshold"):
        tau = (report.get("config", {}).get("plugin", {}) or {}).get("flag_time_constant_s") or 0.0
        drawn = f"p_mean's {tau:g}-s exponential average, as the plugin drew them" if tau else "p_mean"
        lines += ["", f"The DPM at other flag thresholds (all held-out nets; flags re-drawn from the logged "
                      f"{drawn}):", "",
                  "| flag threshold | warned / collisions | mean lead s | false flags / h | calm flagged |",
                  "|---|---|---|---|---|"]
        for r in report["dpm_by_threshold"]:
            lines.append(f"| {r['threshold']:g} | {r['warned_collisions']} / {r['collisions']} | "
                         f"{fmt_value(r['mean_lead_time_s'], '.2f')} | {fmt_value(r['false_flags_per_hour'], '.1f')} | "
                         f"{fmt_value(r['calm_flagged_share'], '.4f')} |")
    return "\n".join(lines) + "\n"


def decision_lines(report: dict[str, Any]) -> list[str]:
    """The markdown of the contacts by kind and of the warning trade-off per truth."""
    from risk_plugin.judge.decision import decision_markdown
    from risk_plugin.sim.contacts import contact_kinds_markdown

    lines: list[str] = []
    if report.get("contact_kinds"):
        lines += ["", "Contacts by kind (each vehicle's first contact; the truth rule counts every kind but "
                      "`touch` and `cyclists_merging`: docs/architecture.md §3):", "",
                  contact_kinds_markdown(report["contact_kinds"]).rstrip()]
    for decision in (report.get("decision") or {}).values():
        lines += ["", decision_markdown(decision).rstrip()]
    return lines


def source_lines(by_source: dict[str, Any] | None) -> list[str]:
    """The markdown of :func:`score_by_source`'s split (nothing for evaluations that did not record it)."""
    if not by_source:
        return []
    n = {src: ((by_source.get(src) or {}).get("dpm") or (by_source.get(src) or {}).get("ttc") or {}).get("collisions", 0)
         for src in COLLISION_SOURCES}
    lines = ["", f"Collisions by who saw them: SUMO itself reported {n['sumo']} (within {SUMO_MATCH_S:g} s of the "
                 f"first contact); only the boxes' contact saw the other {n['contact']} (SUMO's junction model "
                 f"missed them, and SUMO's TTC foresees only what it calls a conflict). Each row scores the calm "
                 f"vehicles with one kind of collider:", "",
             "| collisions | method | warned / collisions | mean lead s | AUROC | AP |", "|---|---|---|---|---|---|"]
    names = {"sumo": "SUMO reported", "contact": "contact only"}
    for src in COLLISION_SOURCES:
        for method in ("dpm", "ttc"):
            s = (by_source.get(src) or {}).get(method)
            if s:
                lines.append(f"| {names[src]} | {method} | {s['warned_collisions']} / {s['collisions']} | "
                             f"{fmt_value(s['mean_lead_time_s'], '.2f')} | {fmt_value(s['auroc'])} | "
                             f"{fmt_value(s['average_precision'])} |")
    return lines


CARD_BEGIN = "<!-- traffic-eval: begin -->"
CARD_END = "<!-- traffic-eval: end -->"


def write_card_section(model_dir: str | Path, report: dict[str, Any], command: str) -> Path:
    """Put the by-net table into the model's MODEL_CARD.md (between markers: a rerun replaces it)."""
    c = report["config"]
    f = c["factory"]
    tau = c["plugin"].get("flag_time_constant_s") or 0.0
    flag_on = f"p_mean's exponential average (time constant {tau:g} s)" if tau else "p_mean"
    user_net = f.get("osm_file") or f.get("net_file")
    nets = (f"{f['nets']} demand draws (seed {f['seed']}) over the user's net {Path(user_net).name} "
            f"(its own junctions; never trained on)" if user_net else
            f"{f['nets']} nets of factory seed {f['seed']} (never trained on), kinds "
            f"{', '.join(f['kinds'])}, junction types {', '.join(f['junction_types'])}")
    mix = (f", vehicle mix {', '.join(f'{v:.0%} {k}' for k, v in f['vehicle_mix'])}" if f.get("vehicle_mix") else "")
    section = (f"## By net: held-out factory nets, DPM vs SUMO's TTC on the same runs\n\n"
               f"`{command}`\n\n{nets}{mix} (trained on: "
               f"{', '.join(c['trained_junction_types'])}); {c['equip_probability']:.0%} of vehicles equipped, "
               f"{c['plugin']['samples']} MC passes, horizon {report['horizon_s']:g} s, flag at {flag_on} >= "
               f"{c['plugin']['flag_threshold']}; TTC flags at TTC <= {c['plugin']['ttc_threshold_s']} s.\n\n"
               f"{format_report(report)}")
    return put_card_section(model_dir, CARD_BEGIN, CARD_END, section)


def put_card_section(model_dir: str | Path, begin: str, end: str, section: str) -> Path:
    """Put ``section`` between the markers ``begin``/``end`` at the end of the model's MODEL_CARD.md
    (an earlier section between them is replaced: a rerun leaves one)."""
    from risk_plugin.model.checkpoint import CARD

    card = Path(model_dir) / CARD
    if not card.is_file():
        raise UserError(f"{card} not found: needs a model directory with its card")
    text = card.read_text()
    if begin in text and end in text:
        text = text[:text.index(begin)].rstrip() + "\n" + text[text.index(end) + len(end):].lstrip("\n")
    atomic_write_text(card, text.rstrip() + f"\n\n{begin}\n{section.rstrip()}\n{end}\n")
    return card
