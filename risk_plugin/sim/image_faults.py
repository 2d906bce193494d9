"""Camera faults put on the rendered images before the model sees them: what-if sensor tests.

A user asks "what does the risk do when a camera goes dark, blurs or dies?" and the uncertainty
evaluation (``risk-plugin uncertainty``) needs camera images unlike training. One fault per run,
named by a short string (``PluginConfig.image_fault``, ``--image-fault``):

* ``none``        — the images as rendered;
* ``dark``        — every pixel times 0.3 (dusk, an under-exposed sensor);
* ``blur``        — a 5x5 box blur (a wet or defocused lens; at 32 px this is a strong blur);
* ``noise``       — Gaussian pixel noise, std 40 of 255, drawn from a seeded generator;
* ``drop:CAMERA`` — that camera's images all black (a dead camera), the others as rendered.

Images are ``H x W x 3`` uint8, as the bridge renders them; a fault never modifies its input (the
cameras it leaves alone are passed through as they are).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from risk_plugin.errors import UserError

KINDS = ("none", "dark", "blur", "noise", "drop")
DARK_GAIN = 0.3
BLUR_SIZE = 5
NOISE_STD = 40.0


@dataclass(frozen=True)
class ImageFault:
    kind: str = "none"
    camera: str | None = None  # drop: which camera

    @property
    def active(self) -> bool:
        return self.kind != "none"

    def apply(self, images: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        if self.kind == "none":
            return images
        out = {}
        for cam, img in images.items():
            if self.kind == "drop":
                out[cam] = np.zeros_like(img) if cam == self.camera else img
            elif self.kind == "dark":
                out[cam] = (img.astype(np.float32) * DARK_GAIN).round().astype(np.uint8)
            elif self.kind == "blur":
                out[cam] = box_blur(img, BLUR_SIZE)
            else:
                noisy = img.astype(np.float32) + rng.normal(0.0, NOISE_STD, img.shape).astype(np.float32)
                out[cam] = np.clip(noisy.round(), 0, 255).astype(np.uint8)
        return out


def box_blur(img: np.ndarray, size: int) -> np.ndarray:
    """Mean over a ``size x size`` window (edges replicated) of an ``H x W x C`` uint8 image."""
    pad = size // 2
    p = np.pad(img.astype(np.float32), ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    c = np.cumsum(np.cumsum(p, axis=0), axis=1)
    c = np.pad(c, ((1, 0), (1, 0), (0, 0)))
    h, w = img.shape[:2]
    s = c[size:size + h, size:size + w] - c[:h, size:size + w] - c[size:size + h, :w] + c[:h, :w]
    return np.clip((s / (size * size)).round(), 0, 255).astype(np.uint8)


def parse_fault(text: str, cameras: tuple[str, ...] | None = None) -> ImageFault:
    """``none``, ``dark``, ``blur``, ``noise`` or ``drop:CAMERA`` (CAMERA one of ``cameras`` when given)."""
    kind, _, camera = str(text).partition(":")
    if kind not in KINDS or (kind == "drop") != bool(camera):
        raise UserError(f"unknown image fault {text!r}: one of none, dark, blur, noise, drop:CAMERA")
    if kind == "drop" and cameras is not None and camera not in cameras:
        raise UserError(f"image fault {text!r} names camera {camera!r}; the model's cameras are {', '.join(cameras)}")
    return ImageFault(kind, camera or None)
