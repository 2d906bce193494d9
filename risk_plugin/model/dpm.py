"""The Deep Predictive Model: per-camera Bayesian ConvLSTM branches + a Bayesian LSTM state branch.

Faithful to Strickland et al. (2018), "Deep Predictive Models for Collision Risk Assessment":

* peephole ConvLSTM in exactly the paper's gate form, with the peephole weights ``W_c`` as learned
  ``rows x cols x filters`` tensors applied as Hadamard products;
* Gal & Ghahramani (2016) dropout on inputs, recurrent (hidden) connections and outputs, with masks
  drawn once per sequence and per stochastic forward pass and held fixed over the time steps;
* one ConvLSTM branch per camera, one LSTM branch for state (+ action), fused into one logit.

Torch only: no simulator, no file I/O (checkpoints live in ``risk_plugin.model.checkpoint``).

Speed: ``mc_predict`` runs all vehicles x all passes as one batch of ``n_samples * B`` rows. The
patchify image stem sits *before* the first dropout mask, so it is deterministic and computed once
on ``B`` rows and broadcast; the camera branches are fused into grouped convolutions (``groups=K``,
so no weights are shared between cameras) in channels-last layout (several times faster in
oneDNN on CPU); each step is one convolution over ``[X, H]`` and contiguous element-wise gate
maths; the first step skips the terms that vanish for a zero initial state; all masks come from one
RNG draw. With the defaults (3 cameras, 64x64 -> 8x8 grid, 8 filters) 100 passes cost ~7x one pass.

``ModelConfig.mc_scope="head"`` (beyond the paper) keeps the masks on the branch outputs and the
head only: the ConvLSTM and LSTM branches are then deterministic and run once on ``B`` rows, and
the passes share them (16 vehicles x 100 passes: ~10 ms instead of ~280 ms on 2 cores).

Dropout masks are element-wise (one Bernoulli per feature-map element, as Keras ``ConvLSTM2D``
``dropout``/``recurrent_dropout``), shared by the four gates, and use inverted scaling
(kept units are divided by ``1 - dropout``), so the deterministic net (``n_samples=0``) is the
standard weight-scaling approximation of the MC mean.
"""
from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from risk_plugin.model.calibration import IDENTITY, Calibration

INPUTS = ("images", "images+state", "images+state+action")
MC_SCOPES = ("gal", "head")

Masks = dict[str, Tensor]
"""Dropout masks of one MC batch: each ``[n_samples, B, ...]``, no time axis (fixed over time)."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the DPM; saved verbatim in ``model.json`` so a checkpoint rebuilds itself.

    ``stem_stride`` is the down-sampling of the patchify stem (one conv with kernel = stride =
    ``stem_stride`` + ReLU per camera; 1 = no stem); the ConvLSTM runs on an
    ``image_size / stem_stride`` square grid, which is what keeps 1000 MC passes cheap.
    """

    cameras: tuple[str, ...] = ("left", "dash", "right")
    inputs: str = "images+state+action"
    image_size: int = 64
    state_dim: int = 4
    action_dim: int = 2
    seq_len: int = 5
    stem_channels: int = 8
    stem_stride: int = 8
    filters: int = 8
    layers: int = 1
    kernel: int = 3
    dropout: float = 0.2
    lstm_hidden: int = 16
    head_hidden: int = 32
    # indices of the state columns the net reads (empty: all). Why: absolute position and heading are
    # a property of one net's coordinates; a model for any net reads speed and acceleration only
    state_used: tuple[int, ...] = ()
    # where the MC-dropout masks sit. "gal": the paper's, on every connection (ConvLSTM and LSTM
    # inputs and recurrences, branch outputs, head), so each pass reruns the recurrent branches;
    # "head": on the branch outputs and the head only, so the branches are deterministic, run once
    # on B rows, and a pass costs only the head (~1/80 of a Gal pass): last-layer MC dropout
    mc_scope: str = "gal"

    def __post_init__(self) -> None:
        if isinstance(self.state_used, str | bytes) or not hasattr(self.state_used, "__iter__"):
            raise ValueError(f"state_used must be a list of state column indices, got {self.state_used!r}")
        object.__setattr__(self, "state_used", tuple(self.state_used))
        if any(not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < self.state_dim for i in self.state_used) \
                or len(set(self.state_used)) != len(self.state_used):
            raise ValueError(f"state_used must be distinct column indices in [0, {self.state_dim}), "
                             f"got {list(self.state_used)}")
        if not self.cameras or not all(isinstance(c, str) and c for c in self.cameras):
            raise ValueError(f"cameras must be a non-empty list of names, got {self.cameras!r}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be unique, got {list(self.cameras)}")
        if self.inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(INPUTS)}, got {self.inputs!r}")
        for name in ("image_size", "seq_len", "stem_channels", "stem_stride", "filters", "layers",
                     "kernel", "lstm_hidden", "head_hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("state_dim", "action_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        if self.uses_state and self.state_dim < 1:
            raise ValueError(f"inputs={self.inputs} needs state_dim >= 1")
        if self.uses_action and self.action_dim < 1:
            raise ValueError(f"inputs={self.inputs} needs action_dim >= 1")
        if self.image_size % self.stem_stride:
            raise ValueError(f"image_size {self.image_size} is not divisible by stem_stride {self.stem_stride}")
        if self.kernel % 2 == 0:
            raise ValueError(f"kernel must be odd (same padding), got {self.kernel}")
        if self.mc_scope not in MC_SCOPES:
            raise ValueError(f"mc_scope must be one of {', '.join(MC_SCOPES)}, got {self.mc_scope!r}")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")

    @property
    def uses_state(self) -> bool:
        return self.inputs != "images"

    @property
    def uses_action(self) -> bool:
        return self.inputs == "images+state+action"

    @property
    def grid(self) -> int:
        """Side of the square feature map the ConvLSTM runs on."""
        return self.image_size // self.stem_stride

    @property
    def state_input_dim(self) -> int:
        used = len(self.state_used) or self.state_dim
        return (used if self.uses_state else 0) + (self.action_dim if self.uses_action else 0)


class PeepholeConvLSTMCell(nn.Module):
    """Peephole ConvLSTM cell of the paper (gate order i, f, c, o), for ``groups`` independent branches.

    ``I = s(W_xi*X + W_hi*H + W_ci (.) C_prev + b_i)``, ``F`` likewise,
    ``C = F (.) C_prev + I (.) tanh(W_xc*X + W_hc*H + b_c)``,
    ``O = s(W_xo*X + W_ho*H + W_co (.) C + b_o)``, ``H = O (.) tanh(C)``.

    One grouped convolution ``conv`` computes ``W_x*X + W_h*H + b`` over the per-branch
    concatenation ``[X, H]``: ``w_x``/``w_h`` are its input-channel slices. Branch ``g`` (a camera)
    only ever sees its own channels. ``w_ci``, ``w_cf``, ``w_co`` have shape
    ``(groups * filters, rows, cols)``; slice ``[g*filters:(g+1)*filters]`` is branch g's tensor.
    Within a branch, conv output channels ``[k*filters:(k+1)*filters]`` belong to gate k of (i, f, c, o).

    ``forward`` is the plain NCHW single step. The fast path ``step`` takes channels-last tensors
    (``[N, rows, cols, channels]``): oneDNN's grouped convolutions are several times faster in that
    layout on CPU. Its output is transposed once per step to gate-outer ``[N, 4, rows, cols, G, F]``
    so every element-wise gate operation runs on contiguous memory.
    """

    def __init__(self, in_channels: int, filters: int, kernel: int, rows: int, cols: int, *, groups: int = 1):
        super().__init__()
        self.in_channels, self.filters, self.groups, self.rows, self.cols = in_channels, filters, groups, rows, cols
        self.padding = kernel // 2
        self.conv = nn.Conv2d(groups * (in_channels + filters), groups * 4 * filters, kernel,
                              padding=self.padding, groups=groups)
        self.w_ci = nn.Parameter(torch.empty(groups * filters, rows, cols))
        self.w_cf = nn.Parameter(torch.empty(groups * filters, rows, cols))
        self.w_co = nn.Parameter(torch.empty(groups * filters, rows, cols))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for w in (self.w_ci, self.w_cf, self.w_co):
            nn.init.uniform_(w, -0.1, 0.1)
        with torch.no_grad():  # forget-gate bias 1: remember by default early in training
            self.conv.bias.view(self.groups, 4, self.filters)[:, 1] = 1.0

    @property
    def w_x(self) -> Tensor:
        """``W_x`` of all gates: ``[G*4F, C_in, k, k]`` (a view of ``conv.weight``)."""
        return self.conv.weight[:, :self.in_channels]

    @property
    def w_h(self) -> Tensor:
        """``W_h`` of all gates: ``[G*4F, F, k, k]`` (a view of ``conv.weight``)."""
        return self.conv.weight[:, self.in_channels:]

    def peepholes(self) -> tuple[Tensor, Tensor]:
        """(W_ci, W_cf) as ``[2, r, c, G, F]`` and W_co as ``[r, c, G, F]``, computed once per sequence."""
        shape = (self.rows, self.cols, self.groups, self.filters)
        ci, cf, co = (w.permute(1, 2, 0).reshape(shape) for w in (self.w_ci, self.w_cf, self.w_co))
        return torch.stack([ci, cf]), co

    def step(self, x: Tensor, h: Tensor | None, c: Tensor | None, *,
             peep: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """One time step. ``x`` [N, r, c, G*C_in] and ``h`` [N, r, c, G*F] are channels-last and already
        multiplied by their dropout masks; ``c`` is [N, r, c, G, F]. ``h``/``c`` are ``None`` for the
        zero initial state, where ``W_h*H`` and ``W_c (.) C_prev`` vanish.
        Returns ``(H [N, r, c, G*F], C [N, r, c, G, F])`` in float32 (also under bf16 autocast).
        """
        n, r, cc, gr, f = x.shape[0], self.rows, self.cols, self.groups, self.filters
        w_cif, w_co = peep if peep is not None else self.peepholes()
        if h is None or c is None:
            z = F.conv2d(x.permute(0, 3, 1, 2), self.w_x, self.conv.bias, padding=self.padding, groups=gr)
        else:
            xh = torch.cat([x.view(n, r, cc, gr, -1), h.view(n, r, cc, gr, f)], dim=-1)
            z = self.conv(xh.view(n, r, cc, -1).permute(0, 3, 1, 2))  # NCHW view, channels-last strides
        z = z.permute(0, 2, 3, 1).view(n, r, cc, gr, 4, f).permute(0, 4, 1, 2, 3, 5)
        g = torch.empty(z.shape, dtype=torch.float32, device=z.device).copy_(z)  # gate-outer, contiguous
        if h is None or c is None:
            c_new = torch.sigmoid(g[:, 0]) * torch.tanh(g[:, 2])
        else:
            i_f = torch.sigmoid(torch.addcmul(g[:, :2], w_cif, c.unsqueeze(1)))
            c_new = torch.addcmul(i_f[:, 0] * torch.tanh(g[:, 2]), i_f[:, 1], c)
        o = torch.sigmoid(torch.addcmul(g[:, 3], w_co, c_new))
        h_new = (o * torch.tanh(c_new)).flatten(-2)
        return h_new, c_new

    def forward(self, x: Tensor, state: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Plain single step, NCHW, no dropout: ``x`` [N, G*C, r, c], ``state`` = (H, C) each [N, G*F, r, c]."""
        def nhwc(t: Tensor) -> Tensor:
            return t.permute(0, 2, 3, 1).contiguous()

        if state is None:
            h_new, c_new = self.step(nhwc(x), None, None)
        else:
            h, c = state
            c = nhwc(c).view(c.shape[0], self.rows, self.cols, self.groups, self.filters)
            h_new, c_new = self.step(nhwc(x), nhwc(h), c)
        return h_new.permute(0, 3, 1, 2), c_new.flatten(-2).permute(0, 3, 1, 2)


class GalLSTM(nn.Module):
    """LSTM over a ``[N, T, D]`` sequence with Gal dropout: input and hidden masks fixed over time.

    Gate order (i, f, o, g) so one sigmoid covers three gates. Masks are applied by the caller
    (input: before ``ih``; hidden: ``h_mask``) so the mask layout lives in one place, ``DPM.sample_masks``.
    """

    def __init__(self, input_dim: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.ih = nn.Linear(input_dim, 4 * hidden)
        self.hh = nn.Linear(hidden, 4 * hidden, bias=False)
        with torch.no_grad():
            self.ih.bias[hidden:2 * hidden] = 1.0  # forget-gate bias

    def forward(self, x: Tensor, h_mask: Tensor | None = None) -> Tensor:
        """Final hidden state ``[N, hidden]`` of an already input-masked sequence ``x`` [N, T, D]."""
        gx = self.ih(x)  # all time steps in one matmul
        hd = self.hidden
        h = c = None
        for t in range(x.shape[1]):
            g = gx[:, t]
            if h is not None:
                g = g + self.hh(h if h_mask is None else h * h_mask)
            s = torch.sigmoid(g[:, :3 * hd])
            cand = torch.tanh(g[:, 3 * hd:])
            c = s[:, :hd] * cand if c is None else torch.addcmul(s[:, :hd] * cand, s[:, hd:2 * hd], c)
            h = s[:, 2 * hd:3 * hd] * torch.tanh(c)
        assert h is not None
        return h


class DPM(nn.Module):
    """Deep Predictive Model: images [B, K, T, 3, H, W] (+ state, action) -> collision logits.

    Normalisation lives inside: pixels are divided by 255; state/action are standardised with the
    ``state_mean``/``state_std``/``action_mean``/``action_std`` buffers (set from the training
    data with ``set_normalization``), so a checkpoint is self-contained.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = cfg = config
        # the map mc_predict puts each pass's logit through (model.json "calibration"; not a weight:
        # training never sees it, and the identity leaves the probabilities as trained)
        self.calibration: Calibration = IDENTITY
        # the feature density of risk_plugin.model.familiarity (model.json "familiarity"), None when the
        # checkpoint carries none: like the calibration, not a weight
        self.familiarity: Any = None
        # the warning head of risk_plugin.model.warning (model.json "warning"), None when the checkpoint has none
        self.warning: Any = None
        k, g = len(cfg.cameras), cfg.grid
        # patchify stem: one stride=kernel=stem_stride conv per camera (grouped), before any dropout
        ch = 3
        self.stem: nn.Conv2d | None = None
        if cfg.stem_stride > 1:
            self.stem = nn.Conv2d(k * 3, k * cfg.stem_channels, cfg.stem_stride, stride=cfg.stem_stride, groups=k)
            ch = cfg.stem_channels
        self.convlstm = nn.ModuleList(
            PeepholeConvLSTMCell(ch if layer == 0 else cfg.filters, cfg.filters, cfg.kernel, g, g, groups=k)
            for layer in range(cfg.layers))
        self.stem_out_channels = ch
        head_in = k * cfg.filters * g * g
        if cfg.uses_state:
            self.state_branch = GalLSTM(cfg.state_input_dim, cfg.lstm_hidden)
            head_in += cfg.lstm_hidden
            self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
            self.register_buffer("state_std", torch.ones(cfg.state_dim))
        if cfg.uses_action:
            self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
            self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.head_fc = nn.Linear(head_in, cfg.head_hidden)
        self.head_out = nn.Linear(cfg.head_hidden, 1)
        # ConvLSTM weights channels-last, like its activations: oneDNN then skips a weight reorder per call
        self.convlstm.to(memory_format=torch.channels_last)

    # -- normalisation ---------------------------------------------------------------------------
    def set_normalization(self, *, state_mean: Tensor | None = None, state_std: Tensor | None = None,
                          action_mean: Tensor | None = None, action_std: Tensor | None = None) -> None:
        """Copy standardisation statistics into the buffers; std is floored at 1e-6 (constant columns)."""
        for name, value in (("state_mean", state_mean), ("state_std", state_std),
                            ("action_mean", action_mean), ("action_std", action_std)):
            if value is None or not hasattr(self, name):
                continue
            buf: Tensor = getattr(self, name)
            value = torch.as_tensor(value, dtype=buf.dtype).reshape(-1)
            if value.shape != buf.shape:
                raise ValueError(f"{name} has {value.numel()} entries, model expects {buf.numel()}")
            if name.endswith("std"):
                value = value.clamp_min(1e-6)
            buf.copy_(value)

    def normalization(self) -> dict[str, list[float]]:
        """The standardisation buffers as plain lists (for model.json)."""
        return {n: getattr(self, n).tolist() for n in ("state_mean", "state_std", "action_mean", "action_std")
                if hasattr(self, n)}

    # -- masks -----------------------------------------------------------------------------------
    def mask_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-row shape of every dropout mask, in the fixed order they are drawn.

        ``mc_scope="head"`` has only ``conv_out``, ``state_out`` and ``head``. Feature-map masks are channels-last ``(rows, cols, K*C)``, camera-major in the channel axis.
        """
        cfg = self.config
        k, g = len(cfg.cameras), cfg.grid
        gal = cfg.mc_scope == "gal"
        shapes: dict[str, tuple[int, ...]] = {}
        for layer in range(cfg.layers if gal else 0):
            c_in = self.stem_out_channels if layer == 0 else cfg.filters
            shapes[f"conv{layer}_x"] = (g, g, k * c_in)      # inputs of layer `layer`
            shapes[f"conv{layer}_h"] = (g, g, k * cfg.filters)  # recurrent connections
        shapes["conv_out"] = (g, g, k * cfg.filters)           # branch outputs
        if cfg.uses_state:
            if gal:
                shapes["state_x"] = (cfg.state_input_dim,)
                shapes["state_h"] = (cfg.lstm_hidden,)
            shapes["state_out"] = (cfg.lstm_hidden,)
        shapes["head"] = (cfg.head_hidden,)
        return shapes

    def sample_masks(self, n_samples: int, batch_size: int, *, generator: torch.Generator | None = None,
                     device: torch.device | str | None = None) -> Masks:
        """Draw one set of Gal dropout masks per (pass, sequence): ``{name: [n_samples, B, ...]}``.

        No time axis: the same mask multiplies every time step of the sequence in that pass.
        """
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1 to draw masks, got {n_samples}")
        device = device if device is not None else self.head_out.weight.device
        keep = 1.0 - float(self.config.dropout)
        shapes = {name: (n_samples, batch_size, *shape) for name, shape in self.mask_shapes().items()}
        sizes = [math.prod(shape) for shape in shapes.values()]
        # one draw for all masks: 64-bit random words cut into 16-bit uniforms (4x fewer RNG calls
        # than torch.rand); the keep probability is thereby quantised to 1/65536
        words = torch.randint(-2**63, 2**63 - 1, (-(-sum(sizes) // 4),), dtype=torch.int64,
                              generator=generator, device=device)
        threshold = round(keep * 65536) - 32768
        keep_all = words.view(torch.int16)[:sum(sizes)] < threshold
        masks: Masks = {}
        for (name, shape), chunk in zip(shapes.items(), torch.split(keep_all, sizes), strict=True):
            masks[name] = chunk.view(shape).to(torch.float32).div_(keep)
        return masks

    # -- forward ---------------------------------------------------------------------------------
    def _stem(self, images: Tensor) -> Tensor:
        """Deterministic stem on B rows: uint8 [B, K, T, 3, H, W] -> channels-last float [T, B, g, g, K*C].

        Pixels are scaled by 1/255 through the first conv's weights (same maths, one pass less
        over the largest tensor).
        """
        b, k, t, c, h, w = images.shape
        # time-major, cameras stacked as channel groups: contiguous runs of whole images, a cheap uint8 copy
        x = images.permute(2, 0, 1, 3, 4, 5).reshape(t * b, k * c, h, w).float()
        if self.stem is None:
            x = x / 255.0
        else:
            x = F.relu(F.conv2d(x, self.stem.weight * (1.0 / 255.0), self.stem.bias,
                                stride=self.stem.stride, groups=self.stem.groups))
        x = x.permute(0, 2, 3, 1).contiguous()  # channels-last for the ConvLSTM (small: after the stem)
        return x.view(t, b, *x.shape[1:])

    def _state_input(self, state: Tensor | None, action: Tensor | None) -> Tensor:
        cfg = self.config
        if state is None:
            raise ValueError(f"inputs={cfg.inputs} needs a state tensor [B, T, {cfg.state_dim}]")
        z = (state.float() - self.state_mean) / self.state_std
        parts = [z[..., list(cfg.state_used)] if cfg.state_used else z]
        if cfg.uses_action:
            if action is None:
                raise ValueError(f"inputs={cfg.inputs} needs an action tensor [B, T, {cfg.action_dim}]")
            parts.append((action.float() - self.action_mean) / self.action_std)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def _check_shapes(self, images: Tensor, state: Tensor | None, action: Tensor | None) -> None:
        cfg = self.config
        k, s = len(cfg.cameras), cfg.image_size
        if images.dim() != 6 or images.shape[1] != k or images.shape[3:] != (3, s, s):
            raise ValueError(f"images must be [B, {k}, T, 3, {s}, {s}] (cameras {','.join(cfg.cameras)}), "
                             f"got {list(images.shape)}")
        t = images.shape[2]
        if cfg.uses_state and state is not None and tuple(state.shape[1:]) != (t, cfg.state_dim):
            raise ValueError(f"state must be [B, {t}, {cfg.state_dim}], got {list(state.shape)}")
        if cfg.uses_action and action is not None and tuple(action.shape[1:]) != (t, cfg.action_dim):
            raise ValueError(f"action must be [B, {t}, {cfg.action_dim}], got {list(action.shape)}")

    def forward(self, images: Tensor, state: Tensor | None = None, action: Tensor | None = None, *,
                n_samples: int, generator: torch.Generator | None = None, masks: Masks | None = None,
                features_out: dict[str, Tensor] | None = None, conv_fill: Tensor | None = None) -> Tensor:
        """Collision logits ``[max(n_samples, 1), B]``.

        ``n_samples=0``: the deterministic net (no dropout), returned as ``[1, B]`` so callers never
        special-case the shape. ``n_samples>=1``: that many stochastic passes, masks drawn from
        ``generator`` (or given in ``masks``, ``[n_samples, B, ...]`` each — used by tests and
        ``mc_predict`` to reproduce passes exactly — or ``[n_samples, 1, ...]``: the same passes for
        every sequence). Training uses ``n_samples=1``.

        ``features_out`` (a dict) receives the fused features of the deterministic branches:
        ``"fused"`` [B, D], the branch outputs concatenated in ``head_fc``'s column order, and
        ``"hidden"`` [B, head_hidden], ``head_fc`` of them before the ReLU (what the familiarity
        density of :mod:`risk_plugin.model.familiarity` reads). Only where the branches are
        deterministic: ``mc_scope="head"`` or ``n_samples=0``; otherwise it is left empty.

        ``conv_fill`` [D_conv] (the ConvLSTM output flattened as in ``"fused"``): where finite, it
        replaces the branch output (mean ablation of cameras: :mod:`risk_plugin.plugin.ablation`).
        """
        self._check_shapes(images, state, action)
        cfg = self.config
        b, t = images.shape[0], images.shape[2]
        if masks is None and n_samples > 0:
            masks = self.sample_masks(n_samples, b, generator=generator, device=images.device)
        if masks is not None:
            n = next(iter(masks.values())).shape[0]
            if n_samples != n:
                raise ValueError(f"n_samples={n_samples} but masks hold {n} passes")
        else:
            n = 1
        rows = n * b

        def apply(x: Tensor, name: str) -> Tensor:
            """``x`` times its pass masks; ``x`` of B rows (still deterministic) is spread to n*B rows."""
            if masks is None or name not in masks:
                return x
            mk = masks[name]  # [n, B, ...], or [n, 1, ...]: one set shared by all B sequences
            if x.shape[0] == rows:
                return x * mk.expand(n, b, *mk.shape[2:]).reshape(rows, *mk.shape[2:])
            return (x.unsqueeze(0) * mk).reshape(rows, *x.shape[1:])

        # image branches: stem once on B rows (deterministic); rows become n*B at the first mask
        # ("gal": the ConvLSTM input, "head": the branch outputs, so the ConvLSTM runs on B rows)
        feats = self._stem(images)  # [T, B, g, g, C] channels-last
        seq: list[Tensor] = list(feats.unbind(0))  # inputs of the current layer, one per time step
        h = None
        for layer, cell in enumerate(self.convlstm):
            xs = [apply(x, f"conv{layer}_x") for x in seq]
            peep = cell.peepholes()
            h = c = None
            outs = []
            for x in xs:
                h_in = None if h is None else apply(h, f"conv{layer}_h")
                h, c = cell.step(x, h_in, c, peep=peep)
                outs.append(h)
            seq = outs
        assert h is not None
        if conv_fill is not None:
            fill = conv_fill.to(device=h.device, dtype=h.dtype)
            flat = h.reshape(h.shape[0], -1)
            h = torch.where(torch.isnan(fill), flat, fill).view_as(h)
        branches = [(h, "conv_out")]  # (branch output, its mask's name), in head_fc's column order

        if cfg.uses_state:
            s = self._state_input(state, action)  # [B, T, D], normalised
            if masks is not None and "state_x" in masks:  # one mask per pass, the same at every time step
                s = (s.unsqueeze(0) * masks["state_x"].unsqueeze(2)).reshape(rows, t, s.shape[-1])
            mh = None
            if masks is not None and "state_h" in masks:
                mh = masks["state_h"].expand(n, b, -1).reshape(rows, -1)
            branches.append((self.state_branch(s, mh), "state_out"))

        if features_out is not None and all(z.shape[0] == b for z, _ in branches):
            fused = torch.cat([z.flatten(1) for z, _ in branches], dim=1).float()
            features_out["fused"] = fused
            features_out["hidden"] = F.linear(fused, self.head_fc.weight.float(), self.head_fc.bias.float())
        if masks is not None and all(z.shape[0] == b for z, _ in branches) and rows > b:
            hidden = self._masked_head_fc(branches, masks, n, b)  # branches still deterministic ("head")
        else:
            parts = [apply(z, name).flatten(1) for z, name in branches]
            hidden = self.head_fc(torch.cat(parts, dim=1) if len(parts) > 1 else parts[0])
        z = apply(F.relu(hidden), "head")
        return self.head_out(z).view(n, b)

    def _masked_head_fc(self, branches: list[tuple[Tensor, str]], masks: Masks, n: int, b: int) -> Tensor:
        """``head_fc`` of the ``n*B`` masked rows ``cat_i(m_i (.) z_i)`` from B-row branch outputs ``z_i``
        (each flattened after its first axis, as its mask is).

        ``head_fc`` is linear, so pass p of sequence j is ``sum_i m_i[p, j] @ (z_i[j, :, None] * W_i^T)``:
        one batched matmul per branch against B scaled weight matrices ``[D_i, O]``, instead of writing
        ``n*B`` masked copies of every branch output and concatenating them (the copies cost more than
        the matmul). Same products, summed in another order: float32 results agree to rounding.
        """
        weight, bias = self.head_fc.weight, self.head_fc.bias  # [O, D], [O]
        total: Tensor | None = None
        start = 0
        for z, name in branches:
            z = z.flatten(1)
            d = z.shape[1]
            w_t = weight[:, start:start + d].t()  # [D_i, O]
            start += d
            mk = masks.get(name)
            if mk is None:
                term = (z @ w_t).unsqueeze(1)  # [B, 1, O]: the same in every pass
            else:
                mk = mk.reshape(n, mk.shape[1], d)
                per_pass = mk[:, 0] if mk.shape[1] == 1 else mk.transpose(0, 1)  # [n, D_i] shared, or [B, n, D_i]
                term = torch.matmul(per_pass, z.unsqueeze(2) * w_t)  # [B, n, O]
            total = term if total is None else total + term
        assert total is not None and start == weight.shape[1]
        return (total + bias).transpose(0, 1).reshape(n * b, -1)


def _autocast(bf16: bool, device: torch.device) -> contextlib.AbstractContextManager:
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def gal_scope_copy(model: DPM) -> DPM:
    """The same weights and calibration with the paper's Gal-scope masks (every connection, the
    branches included): the ``gal_std`` signal's model. In eval mode, on the model's device."""
    import dataclasses

    gal = DPM(dataclasses.replace(model.config, mc_scope="gal"))
    gal.load_state_dict(model.state_dict())
    gal.calibration = model.calibration
    return gal.to(model.head_out.weight.device).eval()


def mc_predict(model: DPM, batch: Mapping[str, Tensor], n_samples: int, *, seed: int, bf16: bool = False,
               max_rows: int | None = None, masks: Masks | None = None,
               features_out: dict[str, Tensor] | None = None, conv_fill: Tensor | None = None) -> Tensor:
    """Collision probabilities ``[n_samples, B]`` (``[1, B]`` for ``n_samples=0``), float32, each
    pass through ``model.calibration`` (:mod:`risk_plugin.model.calibration`; the identity unless
    the checkpoint carries one).

    All passes of all sequences run as one batched computation of ``n_samples * B`` rows with
    per-pass masks (no Python loop over passes). Masks are drawn up front from a
    ``torch.Generator`` seeded with ``seed``, so results do not depend on ``max_rows``, which
    optionally splits the rows into a few chunks to bound memory (e.g. 1000 passes x many vehicles).
    ``bf16`` runs under bfloat16 autocast (fast on CPUs with AMX). ``masks`` (e.g. from
    ``model.sample_masks(n_samples, 1, ...)``, shared by every sequence) replaces the draw: the
    plugin draws one such bank per run, so a frame costs no random numbers (``seed`` is then unused).
    ``features_out`` receives the deterministic fused features (see :meth:`DPM.forward`): free for a
    head-scope model (its branches run once anyway), one extra deterministic pass for a Gal-scope one.
    ``conv_fill``: the camera branch's mean ablation (:meth:`DPM.forward`).
    """
    if n_samples < 0:
        raise ValueError(f"n_samples must be >= 0, got {n_samples}")
    device = model.head_out.weight.device
    images = batch["images"].to(device)
    state = batch.get("state")
    action = batch.get("action")
    state = None if state is None or not model.config.uses_state else state.to(device)
    action = None if action is None or not model.config.uses_action else action.to(device)
    for name, value in (("state", state), ("action", action)):
        if value is not None and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} contains non-finite values (NaN/inf); the model cannot predict on it")
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    b = images.shape[0]
    with torch.inference_mode(), _autocast(bf16, device):
        if n_samples == 0:
            logits = model(images, state, action, n_samples=0, features_out=features_out, conv_fill=conv_fill)
        else:
            if features_out is not None and model.config.mc_scope != "head":
                model(images, state, action, n_samples=0, features_out=features_out, conv_fill=conv_fill)
                features_out = None
            if masks is None:
                masks = model.sample_masks(n_samples, b, generator=gen, device=device)
            else:
                shape = next(iter(masks.values())).shape
                if shape[0] != n_samples or shape[1] not in (1, b):
                    raise ValueError(f"masks hold {shape[0]} passes x {shape[1]} rows; need {n_samples} x 1 or {b}")
            per_chunk = n_samples if not max_rows else max(1, max_rows // max(b, 1))
            chunks = [model(images, state, action, n_samples=min(per_chunk, n_samples - i),
                            masks={k: v[i:i + per_chunk] for k, v in masks.items()},
                            features_out=features_out if i == 0 else None, conv_fill=conv_fill)
                      for i in range(0, n_samples, per_chunk)]
            logits = chunks[0] if len(chunks) == 1 else torch.cat(chunks, dim=0)
    logits = logits.float()
    cal = model.calibration
    if not cal.is_identity:  # every pass through the same monotone map: p_mean, p_std, quantiles all calibrated
        logits = logits * cal.scale + cal.bias
    return torch.sigmoid(logits)


def mc_memory_bytes(cfg: ModelConfig, n_samples: int, *, batch: int = 1, max_rows: int | None = None) -> int:
    """About how many bytes :func:`mc_predict` needs beyond the model for ``n_samples`` passes on
    ``batch`` sequences (``max_rows`` as given to it).

    Two parts: the dropout masks of all passes (drawn up front: one float32 per masked unit and
    pass) and the activations of the rows computed at once (all ``n_samples * batch`` rows, or one
    chunk of ``max_rows``): per row and ConvLSTM layer, ``seq_len`` steps of the layer input and of
    four gate-sized tensors on the ``grid x grid`` map of every camera. Calibrated against the
    peak RSS of the shipped model (3 cameras, 64x64, 8x8 grid: ~176 KB per pass and sequence
    unchunked; within 10 % of the measured peak); for larger grids it errs high (up to ~1.5x).
    ``mc_scope="head"``: the branch activations count once per sequence, a pass only its masks and head.
    ``n_samples=0`` (the deterministic net) counts as one row.
    """
    k, g = len(cfg.cameras), cfg.grid
    c0 = cfg.stem_channels if cfg.stem_stride > 1 else 3
    gal = cfg.mc_scope == "gal"
    mask = 0
    act = 0
    for layer in range(cfg.layers):
        c_in = c0 if layer == 0 else cfg.filters
        mask += g * g * k * (c_in + cfg.filters) if gal else 0
        act += cfg.seq_len * g * g * k * (c_in + 4 * cfg.filters)
    out = g * g * k * cfg.filters + cfg.head_hidden  # masked per pass in both scopes
    mask += out
    if cfg.uses_state:
        mask += (cfg.state_input_dim + cfg.lstm_hidden if gal else 0) + cfg.lstm_hidden
        act += cfg.seq_len * 6 * cfg.lstm_hidden
    n, b = max(int(n_samples), 0), max(int(batch), 1)
    rows = max(n, 1) * b
    if max_rows and n:
        rows = min(rows, max(1, max_rows // b) * b)
    if not gal:  # the branches run on B rows; a pass holds only its masked outputs and the head
        return 4 * (n * b * mask + b * act + rows * 2 * out)
    return 4 * (n * b * mask + rows * act)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (for reports)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

