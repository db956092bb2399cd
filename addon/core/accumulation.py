"""Ensemble statistics: the running mean and variance of the repetition images (PBVR.md §3).

One repetition gives one image x_k per pixel (the box filter of its Ls×Ls subpixels). Welford's
update keeps the mean and M2 = Σ(x − mean)² in float32 without the cancellation of Σx² − (Σx)²/n:

    δ = x − mean;  mean += δ/k;  M2 += δ·(x − mean)

The GPU runs it in compute shaders: ``gpu_shaders/stream_accumulate_comp.glsl`` (streaming, K
repetitions per dispatch) and ``gpu_shaders/accumulate_comp.glsl`` (stored particles); both are
tested on known inputs against a float64 Welford in ``tests/test_accumulate.py``. The host turns
their M2 and subpixel variance into the standard error (:func:`standard_error`).

The standard error of the mean is √(M2/(Lr − 1)/Lr) with Lr ≥ 2 repetitions. With one repetition
the variance of the Ls² subpixels, divided by Ls², stands in (subpixels of one repetition are not
fully independent, so this under-estimates slightly); with a single sample (Lr = Ls = 1) there is no
estimate and 0.5, the largest standard deviation of a value in [0, 1], is reported.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import PBVRError

NO_ESTIMATE = 0.5


@dataclass
class EnsembleImage:
    """A finished PBVR (or reference) image, rows top-down, pixel centres at half-integers."""

    rgba: np.ndarray  # (h, w, 4) float32 linear, premultiplied
    error: np.ndarray  # (h, w, 4) float32 standard error of the mean per channel
    depth: np.ndarray  # (h, w) float32 view depth of the nearest hit, +inf where none
    meta: dict = field(default_factory=dict)
    # the ensemble's Welford state per pixel and channel, for merging partial renders
    # (core/merge.py): {"n", "mean", "M2", "subvar"}, each (h, w, 4); None for the reference
    stats: dict | None = None
    # the denoiser's passes, averaged over the repetitions like rgba, or None:
    # {"albedo": (h, w, 4) first hit's unshaded TF colour (rgb; a: P(hit)), 0 where nothing is hit;
    #  "normal": (h, w, 4) first hit's normal facing the eye in Cycles' camera space (x right, y up,
    #  z into the view), 0 where nothing is hit; a: P(hit)}
    features: dict | None = None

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


# the merge channels of a part (core/merge.py), written to and read from EXR files (core/exr.py)
RGBA = ("R", "G", "B", "A")
STATS = ("n", "mean", "M2", "subvar")
STAT_CHANNELS = tuple(f"stat.{s}.{c}" for s in STATS for c in RGBA)


def stat_channels(image: EnsembleImage) -> dict[str, np.ndarray]:
    """The merge channels of a rendered image (``image.stats``, set by both GPU paths)."""
    st = image.stats
    if st is None:
        raise PBVRError("this image has no ensemble statistics (only PBVR renders carry them)")
    out = {}
    for s in STATS:
        a = np.broadcast_to(np.asarray(st[s], dtype=np.float32), image.rgba.shape)
        for i, c in enumerate(RGBA):
            out[f"stat.{s}.{c}"] = np.ascontiguousarray(a[..., i])
    return out
