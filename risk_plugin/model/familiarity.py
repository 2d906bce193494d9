"""Familiarity: how far a window's fused features lie from the windows a model was fitted on.

The MC-dropout spread (``p_std``) does not say when the model sees something new (docs/traffic.md
§7: AUROC 0.52 on an OSM town against factory nets). A density of the model's own features does:
a Gaussian fitted to the deterministic fused features of familiar windows (the branch outputs that
enter the head, :meth:`~risk_plugin.model.dpm.DPM.forward` ``features_out``) scores each new
window by its Mahalanobis distance to them. This is the feature-density family of
Lee et al. (2018), "A Simple Unified Framework for Detecting Out-of-Distribution Samples and
Adversarial Attacks" (Mahalanobis score), and Mukhoti et al. (2023), "Deep Deterministic
Uncertainty" (a Gaussian density of the features of one deterministic pass).

The fused features have ~1,500 dimensions and are strongly correlated, so the Gaussian is the
probabilistic PCA of Tipping & Bishop (1999): the ``components`` leading eigenvectors keep their own
variances and every other direction shares the mean of the remaining eigenvalues. Its Mahalanobis
distance is ``sum_k (v_k . (x - mu))^2 / l_k + |r|^2 / s2`` (``r`` the part of ``x - mu`` outside the
leading components): a direction the familiar windows never moved in costs as much as its residual
variance says, not ``1/eps``.

Which way is critical: **higher is less familiar**. The served score is ``ood = d2 / threshold_d2``,
with ``threshold_d2`` the ``quantile`` (0.99) of d2 over the fitted windows: ``ood >= 1`` means the
window is less familiar than 99 % of the familiar ones. Fitting reads the features a
``traffic-eval --features`` wrote (one ``runs/<net>.features.npz`` per net); the fit travels with
the weights as ``familiarity.safetensors`` plus a ``familiarity`` block in ``model.json``.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.errors import UserError

FILE = "familiarity.safetensors"
# which features a fit reads: DPM.forward's features_out (fused, hidden), the pictures' image_statistics, and
# the model's sensor readings at the prediction frame (radar, road, conflicts: the columns the block names)
FEATURES = ("fused", "hidden", "image", "sensors")
SERVED = ("fused", "image", "sensors")  # the kinds whose least familiar score is the served ood
KEPT = ("fused", "hidden", "image")  # what traffic-eval --features keeps (the sensors are in the risk log)
CLASS_SEP = "|"  # "fused|collision": the fit of one class of windows
PART_SEP = "@"  # "fused@dash": the fit of one part of the features (one camera's)


def base_kind(key: str) -> str:
    """``"fused@dash|collision"`` -> ``"fused"``."""
    return key.split(CLASS_SEP, 1)[0].split(PART_SEP, 1)[0]
DEFAULT_COMPONENTS = 64
DEFAULT_QUANTILE = 0.99

# Per camera, what a window's pictures look like, whatever they show: a camera that went dark, blurred,
# froze, died or turned to noise moves these before the fused features notice (docs/traffic.md §8:
# dark pictures lie *closer* to the familiar features than familiar ones). Luminance is Rec. 601's.
IMAGE_STATISTICS = ("luminance", "contrast", "log_gradient", "log_sharpness", "log_motion", "red_minus_blue",
                    "green_minus_luminance")
_EPS = 1e-3  # of a 0..1 luminance: one part in a thousand, below one grey level (1/255)
_CHUNK = 4  # vehicles whose pictures image_statistics reads at once


def image_statistics(images: Any) -> np.ndarray:
    """``images`` [B, K, T, 3, H, W] (uint8, as the model reads them; a torch tensor or an array) ->
    [B, K * S] float32, camera-major, S = len(IMAGE_STATISTICS), each a mean over the window's T frames:

    * ``luminance``: the mean of Y = 0.299 R + 0.587 G + 0.114 B, in 0..1;
    * ``contrast``: the standard deviation of Y over the picture;
    * ``log_gradient``: log(eps + mean |Y(x+1) - Y(x)| + mean |Y(y+1) - Y(y)|), the edge energy;
    * ``log_sharpness``: log_gradient - log(eps + contrast): edges per unit of contrast (blur lowers it,
      darkness does not);
    * ``log_motion``: log(eps + mean |Y_t - Y_(t-1)|) over consecutive frames (a frozen camera: low;
      pixel noise: high);
    * ``red_minus_blue``, ``green_minus_luminance``: the colour cast, mean R - B and G - Y in 0..1.
    """
    x = images.detach().cpu().numpy() if hasattr(images, "detach") else np.asarray(images)
    if x.ndim != 6 or x.shape[3] != 3:
        raise ValueError(f"images must be [B, K, T, 3, H, W], got {list(x.shape)}")
    # a few vehicles at a time: their float luminance stays in the CPU's cache (16 vehicles' at once took
    # 5.8 ms, 4 at a time 0.56 ms each, measured); each vehicle's numbers are its own either way
    if x.shape[0] > _CHUNK:
        return np.concatenate([image_statistics(x[i:i + _CHUNK]) for i in range(0, x.shape[0], _CHUNK)])
    # luminance straight from the bytes, and the colour means from the channel means (mean(R - B) = mean R -
    # mean B): no float copy of every channel (a third of a prediction's time, measured, for 16 vehicles)
    y = np.einsum("bktchw,c->bkthw", x, np.asarray([0.299, 0.587, 0.114], np.float32) / np.float32(255.0),
                  dtype=np.float32)  # [B, K, T, H, W]
    channel = x.mean(axis=(2, 4, 5), dtype=np.float64) / 255.0  # [B, K, 3]
    contrast = y.std(axis=(3, 4))  # [B, K, T]
    gradient = np.abs(np.diff(y, axis=4)).mean(axis=(3, 4)) + np.abs(np.diff(y, axis=3)).mean(axis=(3, 4))
    motion = np.abs(np.diff(y, axis=2)).mean(axis=(3, 4)) if y.shape[2] > 1 else np.zeros(y.shape[:2] + (1,))
    stats = np.stack([y.mean(axis=(3, 4)).mean(axis=2), contrast.mean(axis=2),
                      np.log(_EPS + gradient).mean(axis=2), (np.log(_EPS + gradient) - np.log(_EPS + contrast)).mean(axis=2),
                      np.log(_EPS + motion).mean(axis=2), channel[:, :, 0] - channel[:, :, 2],
                      channel[:, :, 1] - y.mean(axis=(2, 3, 4))], axis=2)  # [B, K, S]
    return stats.reshape(stats.shape[0], -1).astype(np.float32)


def image_columns(cameras: Any) -> dict[str, np.ndarray]:
    """Each camera's columns of :func:`image_statistics` (camera-major)."""
    s = len(IMAGE_STATISTICS)
    return {cam: np.arange(k * s, (k + 1) * s) for k, cam in enumerate(cameras)}


@dataclass(frozen=True)
class GaussianFit:
    """One probabilistic-PCA Gaussian: mean [D], leading components [k, D] (rows orthonormal), their
    variances [k], the residual variance ``s2`` of every other direction, and the served threshold.
    ``index``: the columns of the features it reads (a part of them, e.g. one camera's), None: all."""

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    residual_variance: float
    threshold_d2: float
    index: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def d2(self, x: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of each row of ``x`` [N, D] (float64, [N]); with ``index``,
        of those columns of ``x``."""
        x = np.asarray(x, dtype=np.float64)
        if self.index is not None:
            if x.ndim != 2 or x.shape[1] <= int(self.index.max()):
                raise ValueError(f"features must be [N, > {int(self.index.max())}], got {list(x.shape)}")
            x = x[:, self.index]
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"features must be [N, {self.dim}], got {list(x.shape)}")
        z = x - self.mean
        proj = z @ self.components.T  # [N, k]
        residual = np.einsum("nd,nd->n", z, z) - np.einsum("nk,nk->n", proj, proj)
        return (proj ** 2 / self.variances).sum(axis=1) + np.maximum(residual, 0.0) / self.residual_variance

    def score(self, x: np.ndarray) -> np.ndarray:
        """``d2 / threshold_d2``: 1 at the familiar windows' ``quantile`` (see the module docstring)."""
        return self.d2(x) / self.threshold_d2


class FeatureMoments:
    """Running count, sum and sum of outer products of feature rows (float64): memory flat in rows."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.sum = np.zeros(dim)
        self.outer = np.zeros((dim, dim))

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        if not np.isfinite(x).all():
            raise ValueError("features contain NaN/inf")
        self.n += x.shape[0]
        self.sum += x.sum(axis=0)
        self.outer += x.T @ x

    def fit(self, *, components: int, floor: float = 1e-8) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Mean, leading components, their variances and the residual variance (ddof=1)."""
        if self.n < 2:
            raise UserError(f"a familiarity fit needs at least 2 feature rows, got {self.n}")
        dim = self.sum.shape[0]
        mean = self.sum / self.n
        cov = (self.outer - self.n * np.outer(mean, mean)) / (self.n - 1)
        evals, evecs = np.linalg.eigh((cov + cov.T) / 2.0)
        order = np.argsort(evals)[::-1]
        evals, evecs = np.maximum(evals[order], floor), evecs[:, order]
        k = max(1, min(int(components), dim - 1, self.n - 1))
        rest = evals[k:]
        s2 = float(max(rest.mean() if rest.size else floor, floor))
        return mean, evecs[:, :k].T.copy(), evals[:k].copy(), s2


@dataclass(frozen=True)
class Familiarity:
    """The fits of a model and where they came from. A key of ``fits`` is a feature kind of
    :data:`FEATURES` (``"fused"``), optionally a part of it (``"fused@dash"``: one camera's columns)
    and a class (``"fused|collision"``). A class-conditional fit (DDU's Gaussian per class) keeps one
    Gaussian per class of windows: a part's score is the window's score under the class it is most
    familiar to. A fit per part (per camera) scores a window by its least familiar part: one dead or
    unlike camera is not averaged away by the others."""

    fits: dict[str, GaussianFit]
    block: dict[str, Any]  # the model.json "familiarity" block (provenance, quantile, components)

    @property
    def sensor_columns(self) -> tuple[str, ...]:
        """The sensor columns a ``sensors`` fit reads, in its order (the block's ``sensor_columns``)."""
        return tuple(self.block.get("sensor_columns") or ())

    @cached_property
    def domain(self) -> Any:
        """The driving domain the block names (:class:`~risk_plugin.model.domain.DrivingDomain`), or None."""
        from risk_plugin.model.domain import DrivingDomain

        block = self.block.get("domain")
        return None if block is None else DrivingDomain.from_block(block)

    def keys_of(self, kind: str) -> list[str]:
        return [k for k in self.fits if base_kind(k) == kind]

    def has(self, kind: str) -> bool:
        return bool(self.keys_of(kind))

    def score(self, features: dict[str, Any], kind: str = "fused") -> np.ndarray:
        x = features[kind]
        x = x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)
        keys = self.keys_of(kind)
        if not keys:
            raise KeyError(f"no {kind!r} fit")
        parts: dict[str, list[str]] = {}
        for k in keys:
            parts.setdefault(k.split(CLASS_SEP, 1)[0], []).append(k)
        return np.max([np.min([self.fits[k].score(x) for k in ks], axis=0) for ks in parts.values()], axis=0)

    def ood(self, features: dict[str, Any]) -> np.ndarray:
        """The served ``risk.ood``: the least familiar of the :data:`SERVED` kinds the fit has (the fused
        features' score, and the pictures' and the sensors' where the fit has those parts), and of the
        driving domain's score (``features["domain"]``, :mod:`risk_plugin.model.domain`) where the fit has
        one. Features lacking a kind the fit scores are refused: a run kept before the fit had it is judged
        by another score."""
        kinds = [k for k in SERVED if self.has(k)]
        missing = [k for k in kinds if k not in features] + (["domain"] if self.domain is not None
                                                             and "domain" not in features else [])
        if missing:
            raise UserError(f"the familiarity fit scores {', '.join(missing)} features that these features lack "
                            f"(kept by an older traffic-eval --features: run it again)")
        scores = [self.score(features, k) for k in kinds]
        if self.domain is not None:
            d = features["domain"]
            scores.append(np.asarray(d.detach().cpu().numpy() if hasattr(d, "detach") else d, dtype=np.float64))
        return np.max(scores, axis=0)


def fit_familiarity(rows: dict[str, list[np.ndarray]], *, components: int = DEFAULT_COMPONENTS,
                    quantile: float = DEFAULT_QUANTILE, provenance: dict[str, Any] | None = None,
                    indexes: dict[str, np.ndarray] | None = None) -> Familiarity:
    """Fit one Gaussian per key on ``rows`` ({key: [arrays [N_i, D]]}); the threshold is the
    ``quantile`` of the fitted rows' own d2. ``indexes``: {key: the columns of its rows it fits}."""
    if not 0.5 <= quantile < 1.0:
        raise UserError(f"the familiarity quantile must be in [0.5, 1), got {quantile}")
    fits: dict[str, GaussianFit] = {}
    n_rows = 0
    for kind, arrays in rows.items():
        arrays = [a for a in arrays if len(a)]
        if not arrays:
            raise UserError(f"no {kind} feature rows to fit a familiarity on")
        index = None if indexes is None else indexes.get(kind)
        if index is not None:
            index = np.asarray(index, dtype=np.int64)
        moments = FeatureMoments(arrays[0].shape[1] if index is None else len(index))
        for a in arrays:
            moments.add(a if index is None else a[:, index])
        mean, comps, variances, s2 = moments.fit(components=components)
        fit = GaussianFit(mean, comps, variances, s2, 1.0, index)
        d2 = np.concatenate([fit.d2(a) for a in arrays])
        fits[kind] = GaussianFit(mean, comps, variances, s2, float(np.quantile(d2, quantile)), index)
        if base_kind(kind) == "fused" and kind.split(CLASS_SEP, 1)[0] == min(
                k.split(CLASS_SEP, 1)[0] for k in rows if base_kind(k) == "fused"):
            n_rows += moments.n  # the windows, counted over the classes of one part
    block = {"file": FILE, "quantile": quantile, "components": components, "rows": n_rows,
             "features": sorted(fits), **(provenance or {})}
    return Familiarity(fits, block)


def calibrate_served(fam: Familiarity, windows: Any, *, quantile: float) -> Familiarity:
    """The fit with every :data:`SERVED` part's threshold scaled by one factor, so that the served
    :meth:`Familiarity.ood` (the least familiar of several parts, each cut at its own ``quantile``) is
    at or above 1 on ``1 - quantile`` of the fitted ``windows`` (an iterable of feature dicts), as one
    part's score is: ``ood >= 1`` keeps its meaning however many parts there are. The parts keep their
    weights relative to each other; the factor goes into the block as ``served_scale``. A driving domain
    is not scaled (its 1 is its own tolerance) and not scored here."""
    density = Familiarity(fam.fits, {k: v for k, v in fam.block.items() if k != "domain"})
    scores = np.concatenate([density.ood(w) for w in windows])
    if not len(scores):
        raise UserError("no windows to calibrate the served familiarity on")
    scale = float(np.quantile(scores, quantile))
    fits = {k: (GaussianFit(f.mean, f.components, f.variances, f.residual_variance, f.threshold_d2 * scale, f.index)
                if base_kind(k) in SERVED else f) for k, f in fam.fits.items()}
    return Familiarity(fits, {**fam.block, "served_scale": scale})


def to_tensors(fam: Familiarity) -> dict[str, Any]:
    import torch

    out: dict[str, Any] = {}
    for kind, f in fam.fits.items():
        out[f"{kind}.mean"] = torch.from_numpy(f.mean.astype(np.float32))
        out[f"{kind}.components"] = torch.from_numpy(f.components.astype(np.float32))
        out[f"{kind}.variances"] = torch.from_numpy(f.variances.astype(np.float32))
        out[f"{kind}.scalars"] = torch.tensor([f.residual_variance, f.threshold_d2], dtype=torch.float32)
        if f.index is not None:
            out[f"{kind}.index"] = torch.from_numpy(f.index.astype(np.int64))
    return out


def save_familiarity(directory: str | Path, fam: Familiarity) -> dict[str, Any]:
    """Write ``familiarity.safetensors`` into ``directory``; returns the model.json block (with its sha256)."""
    from safetensors.torch import save as st_save

    from risk_plugin.files import atomic_write_bytes

    data = st_save(to_tensors(fam), metadata={"format": "risk-plugin-familiarity"})
    atomic_write_bytes(Path(directory) / FILE, data)
    return {**fam.block, "sha256": hashlib.sha256(data).hexdigest()}


def load_familiarity(directory: str | Path, block: Any, *, feature_dims: dict[str, int]) -> Familiarity:
    """The fit a model.json ``familiarity`` block names; a missing, corrupt or mismatched file is one
    UserError. ``feature_dims``: the width of each feature kind this model produces."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    if not isinstance(block, dict) or block.get("file") != FILE:
        raise UserError(f"model.json: familiarity must be an object naming file {FILE!r}, got {block!r}")
    from risk_plugin.files import read_sidecar

    path = Path(directory) / FILE
    sensors = block.get("sensor_columns")
    if sensors is not None and (not isinstance(sensors, list) or not sensors
                                or not all(isinstance(c, str) and c for c in sensors) or len(set(sensors)) != len(sensors)):
        raise UserError(f"model.json: familiarity.sensor_columns must be a list of distinct column names, got {sensors!r}")
    feature_dims = {**feature_dims, "sensors": len(sensors or ())}
    data = read_sidecar(directory, FILE, block, "a familiarity fit")
    try:
        tensors = {k: v.numpy().astype(np.float64) for k, v in st_load(data).items()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise UserError(f"checkpoint {path} is corrupt or not a safetensors file: {exc}") from None
    fits: dict[str, GaussianFit] = {}
    for kind in block.get("features") or ():
        try:
            mean, comps = tensors[f"{kind}.mean"], tensors[f"{kind}.components"]
            variances, (s2, thr) = tensors[f"{kind}.variances"], tensors[f"{kind}.scalars"]
        except (KeyError, ValueError):
            raise UserError(f"checkpoint {path}: no complete {kind!r} fit in it") from None
        full = feature_dims.get(base_kind(kind))
        index = tensors.get(f"{kind}.index")
        if index is not None:
            if full is None or index.ndim != 1 or not len(index) or (index != np.round(index)).any() \
                    or index.min() < 0 or index.max() >= full:
                raise UserError(f"checkpoint {path}: the {kind!r} fit reads columns outside the model's "
                                f"{full}-wide features")
            index = index.astype(np.int64)
        dim = full if index is None else len(index)
        ok = (dim is not None and mean.shape == (dim,) and comps.ndim == 2 and comps.shape[1] == dim
              and variances.shape == (comps.shape[0],))
        if not ok:
            raise UserError(f"checkpoint {path}: the {kind!r} fit is for {mean.shape[0]}-wide features, the "
                            f"model's are {dim}")
        if not all(np.isfinite(a).all() for a in (mean, comps, variances)) or not (s2 > 0 and thr > 0) \
                or (variances <= 0).any():
            raise UserError(f"checkpoint {path}: the {kind!r} fit holds NaN/inf or a variance <= 0")
        fits[kind] = GaussianFit(mean, comps, variances, float(s2), float(thr), index)
    if not any(base_kind(k) == "fused" for k in fits):
        raise UserError(f"checkpoint {path}: the familiarity fit has no 'fused' features")
    fam = Familiarity(fits, dict(block))
    _ = fam.domain  # a malformed domain block is refused at load, not at the first prediction
    return fam


def camera_columns(model_config: Any) -> dict[str, np.ndarray]:
    """Each camera's columns of the fused features: the ConvLSTM's last hidden state comes first,
    flattened as (grid row, grid column, camera, filter) (channels-last, the cameras as conv groups;
    ``ConvLSTMCell.step``), then the state branch's output."""
    cams, f, g = tuple(model_config.cameras), int(model_config.filters), int(model_config.grid)
    idx = np.arange(g * g * len(cams) * f).reshape(g * g, len(cams), f)
    return {cam: idx[:, k, :].reshape(-1) for k, cam in enumerate(cams)}


def feature_dims(model: Any) -> dict[str, int]:
    """The width of each feature kind ``model`` (a DPM) gives: ``features_out``'s and its pictures'
    :func:`image_statistics`."""
    return {"fused": int(model.head_fc.in_features), "hidden": int(model.head_fc.out_features),
            "image": len(IMAGE_STATISTICS) * len(tuple(model.config.cameras))}
