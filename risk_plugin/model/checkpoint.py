"""Checkpoints: ``model.safetensors`` (weights, never a pickle) + ``model.json`` (everything else).

``model.json`` holds the resolved model config, cameras, inputs, image size, normalisation, the
training-data fingerprint, metrics and the project version, so a directory is self-describing and
``load`` can refuse anything inconsistent with a one-line ``UserError`` naming the mismatch.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from risk_plugin import __version__
from risk_plugin.config import from_mapping, to_dict
from risk_plugin.errors import UserError
from risk_plugin.files import atomic_write_bytes
from risk_plugin.model.dpm import DPM, ModelConfig

WEIGHTS = "model.safetensors"
META = "model.json"
CARD = "MODEL_CARD.md"  # written beside them by train (learn.model_card) and extended by calibrate / traffic-eval
SPLIT = "split.json"  # train's episode split (learn.splits); travels with the weights so `train --split-from` works
FORMAT = "risk-plugin-dpm"
FORMAT_VERSION = 1
RESERVED = ("format", "format_version", "project_version", "torch_version", "model_config", "cameras",
            "inputs", "image_size", "seq_len", "normalization", "tensors", "calibration", "familiarity", "warning")

# which config fields decide the shape of which weights (for messages that name the culprit)
_SHAPE_FIELDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("stem.", ("cameras", "stem_channels", "stem_stride")),
    ("convlstm.", ("cameras", "stem_channels", "filters", "kernel", "layers", "image_size", "stem_stride")),
    ("state_branch.ih.", ("inputs", "state_dim", "action_dim", "lstm_hidden")),
    ("state_branch.", ("lstm_hidden",)),
    ("state_", ("state_dim",)),
    ("action_", ("action_dim",)),
    ("head_fc.", ("cameras", "filters", "image_size", "stem_stride", "inputs", "lstm_hidden", "head_hidden")),
    ("head_out.", ("head_hidden",)),
)


def _fields_for(name: str, cfg: ModelConfig) -> str:
    for prefix, fields in _SHAPE_FIELDS:
        if name.startswith(prefix):
            return ", ".join(f"{f} {','.join(v) if isinstance(v := getattr(cfg, f), tuple) else v}"
                             for f in fields)
    return "the model config"


def save(directory: str | Path, model: DPM, meta: Mapping[str, Any] | None = None, *,
         calibration_provenance: Mapping[str, Any] | None = None, familiarity: Any = "model",
         warning: Any = "model") -> Path:
    """Write ``model.safetensors`` + ``model.json`` into ``directory`` (created if needed); returns it.

    ``meta`` adds JSON-able entries, e.g. ``training_data_fingerprint``, ``metrics``, ``train_config``;
    keys that the checkpoint itself defines (``RESERVED``) are refused. The model's calibration
    (:mod:`risk_plugin.model.calibration`) is written as ``calibration``, with
    ``calibration_provenance`` (where it was fitted) beside it. Both files are written to
    temporary names and renamed, so a crash never leaves a half-written checkpoint under the real names.
    ``familiarity`` (:mod:`risk_plugin.model.familiarity`): the fit written beside the weights as
    ``familiarity.safetensors`` and named in ``model.json``; ``"model"`` (the default) keeps the
    model's own (``model.familiarity``, so a recalibrated copy keeps it), None writes none.
    ``warning`` (:mod:`risk_plugin.model.warning`): the warning head, ``warning.safetensors``, the same way.
    """
    from safetensors.torch import save as st_save

    if isinstance(familiarity, str):
        if familiarity != "model":
            raise ValueError(f"familiarity must be a Familiarity, None or 'model', got {familiarity!r}")
        familiarity = getattr(model, "familiarity", None)
    if isinstance(warning, str):
        if warning != "model":
            raise ValueError(f"warning must be a WarningHead, None or 'model', got {warning!r}")
        warning = getattr(model, "warning", None)

    meta = dict(meta or {})
    clash = sorted(set(meta) & set(RESERVED))
    if clash:
        raise ValueError(f"meta may not set reserved key(s) {', '.join(clash)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    cfg = model.config
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "project_version": __version__,
        "torch_version": torch.__version__,
        "model_config": to_dict(cfg),
        "cameras": list(cfg.cameras),
        "inputs": cfg.inputs,
        "image_size": cfg.image_size,
        "seq_len": cfg.seq_len,
        "normalization": model.normalization(),
        "tensors": {k: list(v.shape) for k, v in tensors.items()},
        **meta,
    }
    if not model.calibration.is_identity:  # it travels with the weights it was fitted for
        doc["calibration"] = {"scale": model.calibration.scale, "bias": model.calibration.bias,
                              **(calibration_provenance or {})}
    try:
        text = json.dumps(doc, indent=2, sort_keys=False, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"checkpoint meta is not JSON-able: {exc}") from None
    atomic_write_bytes(directory / WEIGHTS, st_save(tensors, metadata={"format": FORMAT}))
    if familiarity is not None:  # the fit is written before the model.json that names it
        from risk_plugin.model.familiarity import save_familiarity

        doc["familiarity"] = save_familiarity(directory, familiarity)
    if warning is not None:  # likewise
        from risk_plugin.model.warning import save_warning

        doc["warning"] = save_warning(directory, warning)
    if familiarity is not None or warning is not None:
        text = json.dumps(doc, indent=2, sort_keys=False, allow_nan=False)
    atomic_write_bytes(directory / META, (text + "\n").encode())
    return directory


def weights_sha256(directory: str | Path) -> str:
    """sha256 of the checkpoint's weights file: what a risk log's figures were produced by."""
    import hashlib

    path = Path(directory) / WEIGHTS
    if not path.is_file():
        raise UserError(f"checkpoint {directory}: missing {WEIGHTS}")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_meta(directory: str | Path) -> dict[str, Any]:
    """Parse and validate ``model.json`` alone (cheap: for ``check_compatible`` before loading weights)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise UserError(f"checkpoint directory not found: {directory}")
    path = directory / META
    if not path.is_file():
        raise UserError(f"checkpoint {directory}: missing {META}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"checkpoint {path} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UserError(f"checkpoint {path} is not a {FORMAT} model.json (format key missing or wrong)")
    if doc.get("format_version") != FORMAT_VERSION:
        raise UserError(f"checkpoint {path}: format_version {doc.get('format_version')!r} is not supported "
                        f"(this risk-plugin {__version__} reads {FORMAT_VERSION})")
    if not isinstance(doc.get("model_config"), dict):
        raise UserError(f"checkpoint {path}: model_config missing")
    cfg = from_mapping(ModelConfig, doc["model_config"], where=f"{path}: model_config")
    for key, expected in (("cameras", list(cfg.cameras)), ("inputs", cfg.inputs), ("image_size", cfg.image_size),
                          ("seq_len", cfg.seq_len)):
        if key in doc and doc[key] != expected:
            raise UserError(f"checkpoint {path}: {key} {doc[key]!r} disagrees with model_config {expected!r}")
    doc["model_config"] = cfg
    return doc


def load(directory: str | Path, *, device: str | torch.device = "cpu") -> tuple[DPM, dict[str, Any]]:
    """Rebuild the model from a checkpoint directory; returns ``(model in eval mode, meta)``.

    ``meta`` is the parsed ``model.json`` with ``model_config`` as a ``ModelConfig``. Any missing
    file, corrupt weights, unknown config key, missing/extra tensor or shape mismatch raises
    ``UserError`` with one line naming it.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory = Path(directory)
    doc = read_meta(directory)
    cfg: ModelConfig = doc["model_config"]
    wpath = directory / WEIGHTS
    if not wpath.is_file():
        raise UserError(f"checkpoint {directory}: missing {WEIGHTS}")
    try:
        tensors = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise UserError(f"checkpoint {wpath} is corrupt or not a safetensors file: {exc}") from None
    model = DPM(cfg)
    expected = model.state_dict()
    missing = [k for k in expected if k not in tensors]
    extra = [k for k in tensors if k not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing weight(s) {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
        if extra:
            parts.append(f"unexpected weight(s) {', '.join(extra[:3])}{' ...' if len(extra) > 3 else ''}")
        raise UserError(f"checkpoint {wpath}: {'; '.join(parts)} for the model described in {META} "
                        f"(inputs {cfg.inputs}, layers {cfg.layers})")
    for name, ref in expected.items():
        got = tensors[name]
        if tuple(got.shape) != tuple(ref.shape):
            raise UserError(f"checkpoint {directory}: {_fields_for(name, cfg)} in {META} but weight {name} has "
                            f"shape {list(got.shape)} (that config needs {list(ref.shape)})")
        if not got.is_floating_point():
            raise UserError(f"checkpoint {wpath}: weight {name} has dtype {got.dtype}, expected floating point")
        if not bool(torch.isfinite(got).all()):
            raise UserError(f"checkpoint {wpath}: weight {name} contains NaN/inf")
    model.load_state_dict({k: tensors[k].to(ref.dtype) for k, ref in expected.items()})
    norm = doc.get("normalization") or {}
    for key, value in norm.items():
        buf = tensors.get(key)
        try:
            same = buf is not None and torch.allclose(torch.tensor(value, dtype=torch.float32), buf, atol=1e-6)
        except (TypeError, ValueError, RuntimeError):
            same = False
        if not same:
            raise UserError(f"checkpoint {directory}: normalization {key} in {META} does not match {WEIGHTS} "
                            f"(files from different checkpoints?)")
    from risk_plugin.model.calibration import from_meta

    model.calibration = from_meta(doc)  # a bad block is one UserError
    if "familiarity" in doc:
        from risk_plugin.model.familiarity import feature_dims, load_familiarity

        model.familiarity = load_familiarity(directory, doc["familiarity"], feature_dims=feature_dims(model))
    if "warning" in doc:
        from risk_plugin.model.warning import check_calibration, load_warning

        model.warning = load_warning(directory, doc["warning"])
        check_calibration(model.warning, model.calibration, directory)
    return model.to(device).eval(), doc


def check_compatible(meta: Mapping[str, Any], *, cameras: Sequence[str] | None = None,
                     image_size: int | None = None, inputs: str | None = None,
                     seq_len: int | None = None) -> None:
    """Refuse to run a checkpoint on data it was not trained for (camera set/order, size, inputs)."""
    cfg = meta["model_config"]
    if not isinstance(cfg, ModelConfig):
        cfg = from_mapping(ModelConfig, dict(cfg), where="model_config")
    if cameras is not None and tuple(cameras) != tuple(cfg.cameras):
        raise UserError(f"the model was trained on cameras {','.join(cfg.cameras)} but the data provides "
                        f"{','.join(cameras) or 'none'} (same cameras, same order needed)")
    if image_size is not None and int(image_size) != cfg.image_size:
        raise UserError(f"the model expects {cfg.image_size}x{cfg.image_size} images but the data has "
                        f"{image_size}x{image_size}")
    if inputs is not None and inputs != cfg.inputs:
        raise UserError(f"the model was trained with inputs {cfg.inputs}, not {inputs}")
    if seq_len is not None and int(seq_len) != cfg.seq_len:
        raise UserError(f"the model was trained on {cfg.seq_len}-frame windows, not {seq_len}")
