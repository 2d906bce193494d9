"""What the plugin does with a prediction: passes, thresholds, the reaction, the TTC baseline.

``samples``: MC-dropout passes per prediction, 0 to ``MAX_SAMPLES``. 0 means the deterministic
net (no dropout, one pass: a p without spread, so its mode is always "certain"), as ``predict
--samples 0`` and ``--mc-samples 0`` of train/cv do; it is the fast choice when the uncertainty is
not wanted. The ceiling exists because the plugin runs the passes of every vehicle due for a
prediction in one batch: memory grows with passes x vehicles (the shipped model needs ~176 KB per
pass and vehicle, so 10000 passes are ~1.7 GB per vehicle), while p_mean's Monte-Carlo error is
already below 0.005 at 10000 passes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar

from risk_plugin.config import is_positive_seconds
from risk_plugin.errors import FieldError, UserError
from risk_plugin.sim.conflict import CONFLICT_COLUMNS
from risk_plugin.sim.radar import RADAR_COLUMNS, RadarConfig
from risk_plugin.sim.road import ROAD_COLUMNS
from risk_plugin.sim.sensors import SensorConfig

REACTIONS = ("none", "brake")
# brake_until_clear_s: the longest a vehicle is kept stopped for crossing traffic after its warning cleared
# (a foe that never moves out of the conflict must not park it for the rest of the run)
CLEAR_HOLD_MAX_S = 15.0
# what a DPM brake is triggered on: the 5 % quantile of the MC passes >= react_quantile_threshold
# ("flagged with confidence", the paper model's rule), p_mean >= it, or the served flag itself
# (p_mean, or its exponential average, >= flag_threshold): the flag comes seconds earlier
REACT_STATISTICS = ("p_q05", "p_mean", "flag")
DEFAULT_REACT_ON = "p_q05"  # a model whose model.json names no serving.react_on
DEFAULT_FLAG_THRESHOLD = 0.5  # a model that names no operating point of its own
MAX_SAMPLES = 10_000  # see the module docstring: memory per vehicle grows with it, accuracy does not need more
SOURCES = ("dpm", "ttc")
# uncertainty signals the plugin can log beside p_std, each as a risk-log column of its name, for
# `risk-plugin uncertainty` (docs/architecture.md §3): "gal_std" the spread of gal_samples passes with the
# paper's Gal-scope masks (branches included); "ood_hidden" the familiarity of the head's hidden layer
SIGNALS = ("gal_std", "ood_hidden")
FALLBACKS = ("none", "ttc", "either")


@dataclass(frozen=True, kw_only=True)
class PluginConfig:
    samples: int = 100
    # predict every k-th 20 Hz frame. The CLI's default is the model's own (model.json serving.every,
    # :func:`model_every`: the interval it was judged at and its warning head fitted at)
    every: int = 1
    # risk.flag = p_mean (or its average, below) >= this. None: the model's own operating point
    # (model.json "serving": {"flag_threshold": ...}, chosen on traffic by `risk-plugin calibrate`),
    # DEFAULT_FLAG_THRESHOLD where it names none (see resolve_for_model)
    flag_threshold: float | None = None
    # > 0: the flag is drawn on an exponential average of each vehicle's p_mean over its predictions
    # with this time constant, not on one prediction alone (most false flags in traffic are p_mean
    # crossing the threshold for a single prediction: docs/traffic.md §3). 0: off. None: the model's
    # own serving default (model.json "serving": {"flag_time_constant_s": ...}), 0 where it names none
    # (see resolve_for_model). risk.p and the log's p_mean stay the prediction's own mean.
    flag_time_constant_s: float | None = None
    react: str = "none"
    react_source: str = "dpm"  # which warning triggers the reaction: the DPM or SUMO's TTC
    # brake when p_q05 >= this ("flagged with confidence"), then hold the brake while risk.flag stays
    # up. None: the model's own (model.json serving.react_quantile_threshold; a calibrated model's is
    # its flag threshold), DEFAULT_FLAG_THRESHOLD where it names none
    react_quantile_threshold: float | None = None
    # which statistic triggers a DPM brake (REACT_STATISTICS). None: the model's own
    # (model.json serving.react_on), p_q05 where it names none
    react_on: str | None = None
    # what a brake asks SUMO for. SUMO's default speed mode caps every slow-down at the vehicle type's own
    # `decel` (4.5 m/s^2 for a passenger car), so without brake_hard a brake gets at most that, whatever
    # this says (measured: tests/plugin/test_brake_hard.py)
    brake_decel_mps2: float = 6.0
    # True: while it brakes, the vehicle's speed mode drops "regard maximum deceleration" (restored on
    # release), so the brake is brake_decel_mps2 up to the vehicle's emergencyDecel: an emergency brake,
    # not a driver's. False (the default, what every judged loop ran): capped at the type's decel
    brake_hard: bool = False
    brake_release_s: float = 2.0  # a braked vehicle moves again once its warning has been clear this long
    # False: a vehicle already inside a junction (on an internal lane) does not start a brake, it drives
    # on and clears the junction: a car stopped inside it stands in the crossing traffic's path (docs/traffic.md
    # §5 judges it; not the default). A brake begun before still holds
    brake_in_junction: bool = True
    # a braked vehicle whose warning has cleared (and brake_release_s passed) stays stopped while a foe
    # that shares a conflict with it at the junction ahead (the conflict sensor, sim/conflict.py) would be in it
    # within this margin (s) of the time the vehicle needs to drive through it from where it stands: the
    # careless drivers the brake stops for would otherwise drive on into the crossing traffic (docs/traffic.md
    # §5, "hit more than 5 s later"). At most CLEAR_HOLD_MAX_S after the warning cleared. None: release on time
    brake_until_clear_s: float | None = None
    color_by_risk: bool = True
    ttc_baseline: bool = True  # False: no baseline at all (nor the SSM device)
    ttc_threshold_s: float = 1.5
    # the baselines logged beside the DPM when ttc_baseline is on (plugin/baselines.py BASELINES)
    baselines: tuple[str, ...] = ("ttc", "drac", "pet", "ttc2d")
    seed: int = 0
    bf16: bool = False
    # True: new MC-dropout masks for every vehicle and prediction (the paper's protocol). False: one
    # bank of masks per run (drawn from ``seed``), shared by every vehicle and frame: each prediction is
    # still an MC estimate over ``samples`` independent masks, a frame draws no random numbers, and
    # p_mean does not jitter with MC noise from frame to frame. None: fresh for a Gal-scope model (its
    # passes rerun the ConvLSTM, the draw is a small share; its reaction rule was tuned that way), a
    # bank for a head-scope model (where the draw is a third of the MC batch)
    fresh_masks: bool | None = None
    sensors: SensorConfig = field(default_factory=SensorConfig)
    # extra uncertainty signals (SIGNALS) logged as columns of their own; the served familiarity
    # (`ood`, risk_plugin.model.familiarity) needs none: it is logged whenever the model carries a fit
    signals: tuple[str, ...] = ()
    gal_samples: int = 10  # passes of the "gal_std" signal
    # a camera fault put on the rendered images before the model sees them (sim/image_faults.py)
    image_fault: str = "none"
    # "ttc": a vehicle whose window the model calls unfamiliar (ood >= 1) brakes on SUMO's TTC instead
    # of the DPM (--react brake with the DPM as its source); "either": there it brakes on the DPM or on
    # TTC (a model whose risk holds on the unfamiliar keeps its warnings, TTC adds its own); "none": the
    # DPM whatever its familiarity
    fallback: str = "none"
    # once a window is unfamiliar, the vehicle stays on TTC this long (s) after its last unfamiliar window:
    # a score that flickers around 1 would otherwise switch the brake's rule every prediction, and each
    # switch can release a held brake or raise a new one (docs/traffic.md §8)
    fallback_hold_s: float = 2.0
    # with --react brake on the DPM: brake also when SUMO's TTC of the vehicle is at or below this (s),
    # whatever the DPM says, and hold while either warns: the DPM sees crossings seconds ahead, TTC the
    # conflicts SUMO's own model knows (the decision tables' dpm_or_ttc). None: the DPM alone
    brake_or_ttc_s: float | None = None
    # inputs withheld from the model, each replaced by its training average (risk_plugin/plugin/ablation.py:
    # cameras or one camera's name, ego, radar, road, conflict): what each input adds, for the ablation
    # table of the model card. Checked against the model's inputs by resolve_for_model
    ablate: tuple[str, ...] = ()
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("signals", "gal_samples", "image_fault", "fallback",
                                                    "fallback_hold_s", "ablate", "brake_or_ttc_s",
                                                    "brake_in_junction", "brake_hard", "brake_until_clear_s")

    def __post_init__(self) -> None:
        def bad(name: str, problem: str) -> FieldError:
            return FieldError("PluginConfig", name, problem)

        object.__setattr__(self, "signals", tuple(dict.fromkeys(self.signals)))
        object.__setattr__(self, "ablate", tuple(dict.fromkeys(self.ablate)))
        if any(not isinstance(a, str) or not a for a in self.ablate):
            raise bad("ablate", f"must name input groups (cameras, a camera, ego, radar, road, conflict), got {self.ablate!r}")
        unknown_signal = [s for s in self.signals if s not in SIGNALS]
        if unknown_signal:
            raise bad("signals", f"names an unknown signal {unknown_signal[0]!r}: one of {', '.join(SIGNALS)}")
        if isinstance(self.gal_samples, bool) or not isinstance(self.gal_samples, int) or not 2 <= self.gal_samples <= 1000:
            raise bad("gal_samples", f"must be an integer in [2, 1000], got {self.gal_samples!r}")
        if self.fallback not in FALLBACKS:
            raise bad("fallback", f"must be one of {', '.join(FALLBACKS)}, got {self.fallback!r}")
        if isinstance(self.fallback_hold_s, bool) or not isinstance(self.fallback_hold_s, (int, float)) \
                or not 0.0 <= self.fallback_hold_s <= 3600.0:
            raise bad("fallback_hold_s", f"must be seconds in [0, 3600], got {self.fallback_hold_s!r}")
        if self.fallback != "none" and not (self.ttc_baseline and "ttc" in self.baselines):
            raise bad("fallback", f"{self.fallback} needs the TTC baseline (SSM device)")
        if self.brake_or_ttc_s is not None:
            if not is_positive_seconds(self.brake_or_ttc_s):
                raise bad("brake_or_ttc_s", f"must be a finite number of seconds > 0, got {self.brake_or_ttc_s!r}")
            if not (self.ttc_baseline and "ttc" in self.baselines):
                raise bad("brake_or_ttc_s", "needs the TTC baseline (SSM device)")
        from risk_plugin.sim.image_faults import parse_fault

        try:
            parse_fault(self.image_fault)
        except UserError as exc:
            raise bad("image_fault", str(exc)) from None

        if self.samples < 0:
            raise bad("samples", f"must be >= 0, got {self.samples}")
        if self.samples > MAX_SAMPLES:
            raise bad("samples", f"must be <= {MAX_SAMPLES}, got {self.samples}: the plugin runs every vehicle's "
                                 f"passes in one batch{_memory_note(self.samples)}, and {MAX_SAMPLES} passes "
                                 f"already pin p_mean to +-0.005")
        if self.every < 1:
            raise bad("every", f"must be >= 1, got {self.every}")
        if self.react not in REACTIONS:
            raise bad("react", f"must be one of {', '.join(REACTIONS)}, got {self.react!r}")
        if self.react_on is not None and self.react_on not in REACT_STATISTICS:
            raise bad("react_on", f"must be one of {', '.join(REACT_STATISTICS)}, got {self.react_on!r}")
        if self.react_source not in SOURCES:
            raise bad("react_source", f"must be one of {', '.join(SOURCES)}, got {self.react_source!r}")
        from risk_plugin.plugin.baselines import BASELINES

        object.__setattr__(self, "baselines", tuple(dict.fromkeys(self.baselines)))
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise bad("baselines", f"names an unknown baseline {unknown[0]!r}: one of {', '.join(BASELINES)}")
        if self.react_source == "ttc" and not (self.ttc_baseline and "ttc" in self.baselines):
            raise bad("react_source", "ttc needs the TTC baseline (SSM device)")
        tau = self.flag_time_constant_s
        if tau is not None and not (isinstance(tau, int | float) and math.isfinite(tau) and tau >= 0):
            raise bad("flag_time_constant_s", f"must be a finite number of seconds >= 0 (0: no smoothing; "
                                              f"not given: the model's own), got {tau}")
        for name in ("flag_threshold", "react_quantile_threshold"):
            value = getattr(self, name)
            if value is None:  # the model's own (resolve_for_model)
                continue
            if isinstance(value, bool) or not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise bad(name, f"must be in [0, 1], got {value}")
        if not self.brake_decel_mps2 > 0:
            raise bad("brake_decel_mps2", f"must be > 0 m/s^2 (brake deceleration), got {self.brake_decel_mps2}")
        if not isinstance(self.brake_in_junction, bool):
            raise bad("brake_in_junction", f"must be true or false, got {self.brake_in_junction!r}")
        if not isinstance(self.brake_hard, bool):
            raise bad("brake_hard", f"must be true or false, got {self.brake_hard!r}")
        if self.brake_until_clear_s is not None and not (
                not isinstance(self.brake_until_clear_s, bool) and isinstance(self.brake_until_clear_s, (int, float))
                and math.isfinite(self.brake_until_clear_s) and self.brake_until_clear_s >= 0):
            raise bad("brake_until_clear_s", f"must be a finite margin >= 0 s, got {self.brake_until_clear_s!r}")
        if not self.brake_release_s >= 0:
            raise bad("brake_release_s", f"must be >= 0 s (brake release time), got {self.brake_release_s}")
        if not (self.ttc_threshold_s > 0 and math.isfinite(self.ttc_threshold_s)):
            raise bad("ttc_threshold_s", f"must be a finite number of seconds > 0 (a warning when the time to "
                                         f"collision falls below it), got {self.ttc_threshold_s}")


def _serving(meta: dict) -> dict:
    serving = meta.get("serving") or {}
    if not isinstance(serving, dict):
        raise UserError(f"model.json: serving must be an object, got {serving!r}")
    return serving


def model_flag_threshold(meta: dict, key: str = "flag_threshold") -> float:
    """The flag threshold (or ``key``: ``react_quantile_threshold``) a model's ``model.json`` asks
    to be served with (``serving``), else ``DEFAULT_FLAG_THRESHOLD``."""
    t = _serving(meta).get(key, DEFAULT_FLAG_THRESHOLD)
    if isinstance(t, bool) or not (isinstance(t, int | float) and 0.0 <= t <= 1.0):
        raise UserError(f"model.json: serving.{key} must be a number in [0, 1], got {t!r}")
    return float(t)


def model_flag_time_constant(meta: dict) -> float:
    """The flag time constant a model's ``model.json`` asks to be served with (``serving``), 0 if none."""
    tau = _serving(meta).get("flag_time_constant_s", 0.0)
    if isinstance(tau, bool) or not (isinstance(tau, int | float) and math.isfinite(tau) and tau >= 0):
        raise UserError(f"model.json: serving.flag_time_constant_s must be a finite number of seconds >= 0, got {tau!r}")
    return float(tau)


def model_every(meta: dict) -> int:
    """The prediction interval a model's ``model.json`` asks to be served at (``serving.every``: every
    K-th 20 Hz frame, the interval its figures were judged and its warning head fitted at), else 1."""
    k = _serving(meta).get("every", 1)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise UserError(f"model.json: serving.every must be an integer >= 1 (frames), got {k!r}")
    return k


def served_every(model: str | None) -> int:
    """:func:`model_every` of a model directory or shipped name (None: the default model): the CLI's
    ``--every`` when none is given."""
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import resolve_model_dir

    return model_every(read_meta(resolve_model_dir(model)))


def model_vclasses(meta: dict) -> tuple[str, ...]:
    """The vClasses a model was trained on (``model.json`` ``trained_vclasses``, written by ``train`` from
    its dataset); a model without the key (trained before it, or on a user's sumocfg) was trained on
    passenger cars (:data:`~risk_plugin.sim.equip.TRAINED_VCLASSES`). A bad list is one UserError."""
    from risk_plugin.sim.equip import SUMO_VCLASSES, TRAINED_VCLASSES

    block = meta.get("trained_vclasses")
    if block is None:
        return TRAINED_VCLASSES
    if (not isinstance(block, list) or not block or not all(isinstance(c, str) for c in block)
            or any(c not in SUMO_VCLASSES for c in block)):
        raise UserError(f"model.json: trained_vclasses must be a non-empty list of SUMO vClasses, got {block!r}")
    return tuple(dict.fromkeys(block))


def served_vclasses(model: str | None) -> tuple[str, ...]:
    """:func:`model_vclasses` of a model directory or shipped name (None: the default model): the
    classes ``--equip-probability`` draws from when no ``--equip-vclass`` is given."""
    from risk_plugin.model.checkpoint import read_meta
    from risk_plugin.model.shipped import resolve_model_dir

    return model_vclasses(read_meta(resolve_model_dir(model)))


def model_radar(meta: dict) -> RadarConfig | None:
    """The radar a model must be served with: its ``model.json`` ``radar`` block (the dataset's
    :class:`RadarConfig`), the default one for a model that reads radar columns without a block,
    None for a model that reads none (the paper's inputs)."""
    from risk_plugin.config import from_mapping

    block = meta.get("radar")
    if block is None:
        return RadarConfig() if set(meta.get("state_columns") or ()) & set(RADAR_COLUMNS) else None
    if not isinstance(block, dict):
        raise UserError(f"model.json: radar must be an object, got {block!r}")
    return from_mapping(RadarConfig, block, where="model.json radar")  # a bad field: one UserError naming it


def _reads_sensor(meta: dict, key: str, columns: tuple[str, ...]) -> bool:
    flag = meta.get(key, False)
    if not isinstance(flag, bool):
        raise UserError(f"model.json: {key} must be true or false, got {flag!r}")
    return flag or bool(set(meta.get("state_columns") or ()) & set(columns))


def model_road(meta: dict) -> bool:
    """Whether a model must be served the road's columns (:mod:`risk_plugin.sim.road`): its
    ``model.json`` says ``"road": true`` or its state columns include them."""
    return _reads_sensor(meta, "road", ROAD_COLUMNS)


def model_conflict(meta: dict) -> bool:
    """Whether a model must be served the conflicts' columns (:mod:`risk_plugin.sim.conflict`): its
    ``model.json`` says ``"conflict": true`` or its state columns include them."""
    return _reads_sensor(meta, "conflict", CONFLICT_COLUMNS)


def served_state_index(meta: dict, cameras: tuple[str, ...]) -> list[int] | None:
    """Where the model's state columns (``model.json`` ``state_columns``, the dataset's) sit in the
    row the frame loop serves (:func:`~risk_plugin.sim.frames.state_columns`); None when they are that
    row. A column the plugin does not sense is refused in one line."""
    from risk_plugin.sim.frames import state_columns

    wanted = meta.get("state_columns")
    served = list(state_columns(tuple(cameras), radar=model_radar(meta) is not None, road=model_road(meta),
                                conflict=model_conflict(meta)))
    if not wanted or list(wanted) == served:
        return None
    missing = [c for c in wanted if c not in served]
    if missing:
        raise UserError(f"the model reads state column(s) {', '.join(missing)} that the plugin does not sense "
                        f"(it serves {', '.join(served)})")
    return [served.index(c) for c in wanted]


def resolve_for_model(config: PluginConfig, meta: dict) -> PluginConfig:
    """``config`` with every model-dependent default (None) replaced by the model's own value; its
    ``ablate`` checked against the inputs the model reads (one line naming a group it does not)."""
    if config.ablate:
        from risk_plugin.plugin.ablation import check_ablation

        check_ablation(config.ablate, meta)
    model_every(meta)  # a bad serving.every is refused with the rest of the block, before SUMO starts
    if config.flag_time_constant_s is None:
        config = replace(config, flag_time_constant_s=model_flag_time_constant(meta))
    for key in ("flag_threshold", "react_quantile_threshold"):
        if getattr(config, key) is None:
            config = replace(config, **{key: model_flag_threshold(meta, key)})
    if config.react_on is None:
        react_on = _serving(meta).get("react_on", DEFAULT_REACT_ON)
        if react_on not in REACT_STATISTICS:
            raise UserError(f"model.json: serving.react_on must be one of {', '.join(REACT_STATISTICS)}, got {react_on!r}")
        config = replace(config, react_on=react_on)
    return config


def _memory_note(samples: int) -> str:
    """", so N passes need ~X GB per vehicle with the shipped model" (empty when that model is unreadable)."""
    try:
        from risk_plugin.model import checkpoint
        from risk_plugin.model.dpm import mc_memory_bytes
        from risk_plugin.model.shipped import shipped_model_dir

        cfg = checkpoint.read_meta(shipped_model_dir())["model_config"]
        return f" ({samples} passes need ~{mc_memory_bytes(cfg, samples) / 1e9:.1f} GB per vehicle with the shipped model)"
    except Exception:  # only wording: the limit holds without the figure
        return ""


def smoothed_risk(previous: tuple[float, float] | None, p: float, t_s: float, time_constant_s: float | None) -> float:
    """Exponential average of a vehicle's risk: ``previous`` = (its average, at time) or None.

    The weight of the new prediction is ``1 - exp(-dt / time_constant_s)``, so the average forgets
    at the same rate whatever the prediction interval (0.5 s apart and a 0.7213-s constant: 0.5).
    ``time_constant_s`` 0 (or None: a config not yet resolved for its model) returns ``p``.
    """
    if not time_constant_s or time_constant_s <= 0 or previous is None or t_s <= previous[1]:
        return p
    a = 1.0 - math.exp(-(t_s - previous[1]) / time_constant_s)
    return a * p + (1.0 - a) * previous[0]
