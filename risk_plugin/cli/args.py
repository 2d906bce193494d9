"""What every ``risk-plugin`` command shares: the parser, help, argument types, defaults, JSON output.

* :class:`Parser`: bad arguments are one line and exit code 2; a lazy default (:class:`Lazy`) is
  resolved when the command line is parsed. :class:`HelpFormatter` shows every option's default.
* :func:`option`: ``add_argument`` for an option that sets a config field (``field="PluginConfig.samples"``):
  its default is that field's default, read only when parsing or printing help (so building the
  parser imports no config module), and a :class:`~risk_plugin.errors.FieldError` about the field
  names the option (:func:`field_namer`).
* :func:`default_of` / :func:`field_default`: a dataclass field's (or a function keyword's) default.
* Argument types: :func:`nonneg_float`, :func:`float_list`, :func:`int_range`, :func:`csv_list`.
* :func:`print_json`: one JSON object per line (NaN/inf as null, numpy and torch scalars as numbers).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import inspect
import json
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

EXIT_USAGE = 2

# Where each config class lives (a field reference "Owner.field" names one of these, or
# "module:function.keyword" for a function's keyword default).
OWNERS: dict[str, str] = {
    "PluginConfig": "risk_plugin.plugin.config",
    "RunConfig": "risk_plugin.plugin.run",
    "SweepConfig": "risk_plugin.plugin.sweep",
    "TrafficSweepConfig": "risk_plugin.plugin.sweep",
    "EquipPolicy": "risk_plugin.sim.equip",
    "RecordConfig": "risk_plugin.sim.frames",
    "TrafficConfig": "risk_plugin.data.record_traffic",
    "GenerateConfig": "risk_plugin.data.generate",
    "FactoryConfig": "risk_plugin.data.factory",
    "TrafficEvalConfig": "risk_plugin.judge.traffic_eval",
    "SoakConfig": "risk_plugin.bench.soak",
    "GridTrafficConfig": "risk_plugin.bench.grid_traffic",
    "DelaySweepConfig": "risk_plugin.sim.delay_sweep",
    "PluginEvalConfig": "risk_plugin.judge.plugin_eval",
    "CalibrateConfig": "risk_plugin.judge.calibrate",
    "TrafficPoolConfig": "risk_plugin.judge.traffic_pool",
}


# -- defaults ---------------------------------------------------------------------------------
def _split_ref(ref: str) -> tuple[str, str]:
    owner, _, name = ref.rpartition(".")
    if not owner or not name:
        raise ValueError(f"a field reference looks like Owner.field, got {ref!r}")
    return owner, name


def _resolve_owner(owner: str) -> Any:
    module, sep, attr = owner.partition(":")
    if not sep:
        module, attr = OWNERS[owner], owner
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def field_default(ref: str) -> Any:
    """The default of ``ref``: ``"PluginConfig.samples"`` (a dataclass field, default_factory
    called) or ``"risk_plugin.judge.demo:run_demo.workers"`` (a function's keyword default)."""
    owner_name, name = _split_ref(ref)
    owner = _resolve_owner(owner_name)
    if dataclasses.is_dataclass(owner):
        for f in dataclasses.fields(owner):
            if f.name == name:
                if f.default is not dataclasses.MISSING:
                    return f.default
                if f.default_factory is not dataclasses.MISSING:
                    return f.default_factory()
                raise ValueError(f"{ref} has no default")
        raise ValueError(f"{owner_name} has no field {name!r}")
    param = inspect.signature(owner).parameters[name]
    if param.default is inspect.Parameter.empty:
        raise ValueError(f"{ref} has no default")
    return param.default


def show(value: Any) -> str:
    """A default as a user types it: tuples comma-separated; None and empty as 'none'."""
    if value is None or value == "" or value == ():
        return "none"
    if isinstance(value, tuple | list):
        return ",".join(show(v) for v in value)
    return str(value)


class Lazy:
    """A value computed on first use: ``.value`` when parsing, ``str()`` in ``--help``."""

    def __init__(self, compute: Callable[[], Any], text: Callable[[Any], str] = show) -> None:
        self._compute, self._text = compute, text

    @functools.cached_property
    def value(self) -> Any:
        return self._compute()

    def __str__(self) -> str:
        return self._text(self.value)

    def __repr__(self) -> str:
        return f"Lazy({self})"


def default_of(ref: str, *, convert: Callable[[Any], Any] | None = None) -> Lazy:
    """:func:`field_default` of ``ref``, read when first needed; ``convert`` turns it into what the
    option holds (e.g. ``",".join`` for an option that takes a comma list as text)."""
    return Lazy(lambda: field_default(ref) if convert is None else convert(field_default(ref)))


# -- parser and help --------------------------------------------------------------------------
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option with a value shows its default (an action's ``default_text`` words it; on/off
    flags and required options show none); descriptions keep their paragraphs."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or action.default is argparse.SUPPRESS or action.required or action.nargs == 0:
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        shown = getattr(action, "default_text", None)
        if shown is None:
            shown = action.default
        shown = str(shown) if isinstance(shown, Lazy | str) and shown != "" else show(shown)
        return f"{text} (default: {shown.replace('%', '%%')})".lstrip()

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "\n\n".join(super(HelpFormatter, self)._fill_text(p, width, indent) for p in text.split("\n\n"))


class Parser(argparse.ArgumentParser):
    """Bad arguments are one line (``prog: error: ...``) and exit code 2; lazy defaults resolve at parse."""

    def error(self, message: str) -> NoReturn:  # one line, not usage + message
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")

    def parse_known_args(self, args: Sequence[str] | None = None,
                         namespace: argparse.Namespace | None = None) -> tuple[argparse.Namespace, list[str]]:
        ns, rest = super().parse_known_args(args, namespace)
        for key, value in vars(ns).items():
            if isinstance(value, Lazy):
                setattr(ns, key, value.value)
        return ns, rest


def add_command(sub: argparse._SubParsersAction, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand's parser with :class:`HelpFormatter`; ``args._parser`` is it when it runs
    (what :func:`field_namer` reads)."""
    kwargs.setdefault("formatter_class", HelpFormatter)
    p = sub.add_parser(name, **kwargs)
    p.set_defaults(_parser=p)
    return p


def option(p: argparse.ArgumentParser | Any, *flags: str, field: str | Sequence[str] | None = None,
           convert: Callable[[Any], Any] | None = None, default_text: Any = None, **kwargs: Any) -> argparse.Action:
    """``p.add_argument(*flags, **kwargs)`` for an option that sets the config field(s) ``field``
    (``"PluginConfig.samples"``, or several when one option sets several): its default, unless given,
    is the first field's (``convert`` applied), and errors about any of them name this option.
    ``default_text`` words the default in ``--help`` (any object; ``str()`` is called then)."""
    fields = (field,) if isinstance(field, str) else tuple(field or ())
    if fields and "default" not in kwargs and kwargs.get("action") not in ("store_true", "store_false"):
        kwargs["default"] = default_of(fields[0], convert=convert)
    action = p.add_argument(*flags, **kwargs)
    action.config_fields = tuple(_split_ref(f) for f in fields)
    if default_text is not None:
        action.default_text = default_text
    return action


def flags_of(parser: argparse.ArgumentParser | None) -> dict[tuple[str, str], str]:
    """(config class, field) -> the option of ``parser`` that sets it (a positional by its metavar)."""
    out: dict[tuple[str, str], str] = {}
    for action in parser._actions if parser is not None else ():
        longs = [s for s in action.option_strings if s.startswith("--")]
        label = (longs or action.option_strings or [str(action.metavar or action.dest).upper()])[0]
        for key in getattr(action, "config_fields", ()):
            out.setdefault(key, label)
    return out


def field_namer(args: argparse.Namespace) -> Callable[[str, str], str | None]:
    """For :meth:`FieldError.message`: a field by the flag of the command that ran (None: no flag)."""
    flags = flags_of(getattr(args, "_parser", None))
    return lambda owner, field: flags.get((owner, field))


# -- argument types ---------------------------------------------------------------------------
def nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None


def int_range(text: str) -> tuple[int, ...]:
    """'0-9' (both ends included) or '0,3,5'; an empty range ('5-1', '') is refused: it would run nothing."""
    try:
        if "-" in text and "," not in text:
            lo, hi = (int(x) for x in text.split("-", 1))
            if hi < lo:
                raise argparse.ArgumentTypeError(
                    f"{text!r} is an empty range (it ends below its start, so nothing would run); "
                    f"write it low-high, e.g. {hi}-{lo}")
            return tuple(range(lo, hi + 1))
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must look like 0-9 or 0,3,5, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"{text!r} is an empty range: give at least one seed, e.g. 0-9 or 0,3,5")
    return values


def csv_list(text: str) -> tuple[str, ...]:
    """'a, b,,c' -> ('a', 'b', 'c')."""
    return tuple(p.strip() for p in text.split(",") if p.strip())


# -- output -----------------------------------------------------------------------------------
def _plain(obj: Any) -> str:
    if type(obj).__module__.partition(".")[0] in ("numpy", "torch"):
        raise TypeError("needs jsonable")  # a numpy/torch scalar: a number, not its str()
    return str(obj)


def print_json(obj: Any) -> None:
    """``obj`` as one line of valid JSON: paths and other objects as strings; NaN/inf as null and numpy
    or torch scalars as numbers (through :func:`risk_plugin.learn.evaluate.jsonable`, imported only
    when the object holds one, since it imports torch)."""
    try:
        text = json.dumps(obj, default=_plain, allow_nan=False)
    except (TypeError, ValueError):
        from risk_plugin.learn.evaluate import jsonable

        text = json.dumps(jsonable(obj), default=str)
    print(text, flush=True)


def vclasses_text(vclasses: tuple[str, ...] | None) -> str:
    """An ``--equip-vclass`` value: the classes, or ``all`` for None."""
    return "all" if vclasses is None else ",".join(vclasses)


def vclasses_of(text: str) -> tuple[str, ...] | None:
    """``--equip-vclass``'s value as EquipPolicy.vclasses: ``all`` is None (every class)."""
    return None if text.strip() == "all" else tuple(csv_list(text))


MODEL_VCLASSES_TEXT = "the classes the model was trained on (model.json trained_vclasses; passenger without it)"


def equip_vclasses(text: str | None, model: str | None) -> tuple[str, ...] | None:
    """``--equip-vclass`` as EquipPolicy.vclasses; not given (None): the classes ``model`` was trained
    on, so that a model of every road user equips every road user and one of cars equips cars."""
    if text is not None:
        return vclasses_of(text)
    from risk_plugin.plugin.config import served_vclasses

    return served_vclasses(model)
