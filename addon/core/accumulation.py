"""Ensemble statistics: the running mean and variance of the repetition images (PBVR.md §3).

One repetition gives one image x_k per pixel (the box filter of its Ls×Ls subpixels). Welford's
update keeps the mean and M2 = Σ(x − mean)² in float32 without the cancellation of Σx² − (Σx)²/n:

    δ = x − mean;  mean += δ/k;  M2 += δ·(x − mean)

The GPU renderer runs the same update in a compute shader (``gpu_shaders/accumulate_comp.glsl``);
:class:`Accumulator` is the CPU twin, used by tests and as the reference for the shader.

The standard error of the mean is √(M2/(Lr − 1)/Lr) with Lr ≥ 2 repetitions. With one repetition
the variance of the Ls² subpixels, divided by Ls², stands in (subpixels of one repetition are not
fully independent, so this under-estimates slightly); with a single sample (Lr = Ls = 1) there is no
estimate and 0.5, the largest standard deviation of a value in [0, 1], is reported.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NO_ESTIMATE = 0.5


@dataclass
class EnsembleImage:
    """A finished PBVR (or reference) image, rows top-down, pixel centres at half-integers."""

    rgba: np.ndarray  # (h, w, 4) float32 linear, premultiplied
    error: np.ndarray  # (h, w, 4) float32 standard error of the mean per channel
    depth: np.ndarray  # (h, w) float32 view depth of the nearest hit, +inf where none
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return self.rgba.shape[0]

    @property
    def width(self) -> int:
        return self.rgba.shape[1]


def box_filter(sub: np.ndarray, ls: int) -> np.ndarray:
    """Average ls×ls blocks of a (ls·h, ls·w, c) image into (h, w, c)."""
    H, W = sub.shape[:2]
    return sub.reshape(H // ls, ls, W // ls, ls, -1).mean(axis=(1, 3))


class Accumulator:
    """CPU Welford accumulation of repetition images (float32, as on the GPU)."""

    def __init__(self, height: int, width: int, channels: int = 4):
        self.count = 0
        self.mean = np.zeros((height, width, channels), np.float32)
        self.m2 = np.zeros((height, width, channels), np.float32)
        self.sub_var = np.zeros((height, width, channels), np.float32)
        self.depth = np.full((height, width), np.inf, np.float32)
        self.ls = 1

    def add(self, subpixels: np.ndarray, ls: int = 1, depth: np.ndarray | None = None) -> None:
        """Add one repetition given at subpixel resolution (ls·h, ls·w, c)."""
        self.ls = ls
        x = box_filter(subpixels.astype(np.float32), ls).astype(np.float32)
        if self.count == 0 and ls > 1:
            H, W = x.shape[:2]
            blocks = subpixels.reshape(H, ls, W, ls, -1).astype(np.float64)
            self.sub_var = blocks.var(axis=(1, 3), ddof=1).astype(np.float32)
        self.count += 1
        delta = x - self.mean
        self.mean += delta / np.float32(self.count)
        self.m2 += delta * (x - self.mean)
        if depth is not None:
            H, W = x.shape[:2]
            self.depth = np.minimum(self.depth, depth.reshape(H, ls, W, ls).min(axis=(1, 3)))

    def standard_error(self) -> np.ndarray:
        return standard_error(self.m2, self.sub_var, self.count, self.ls)


def standard_error(m2: np.ndarray, sub_var: np.ndarray, count: int, ls: int) -> np.ndarray:
    if count >= 2:
        return np.sqrt(np.maximum(m2, 0.0) / ((count - 1) * count)).astype(np.float32)
    if ls > 1:
        return np.sqrt(np.maximum(sub_var, 0.0) / (ls * ls)).astype(np.float32)
    return np.full(m2.shape, NO_ESTIMATE, np.float32)


def rms_error(error: np.ndarray) -> float:
    """Image-wide RMS of the per-pixel standard error over the four channels."""
    return float(np.sqrt(np.mean(np.square(error.astype(np.float64)))))
