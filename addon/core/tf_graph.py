"""The numbers behind the graphical transfer function (no bpy): fitting a colour map into Blender's
ColorRamp (at most 32 elements), sampling an opacity curve into piecewise-linear knots, and the
field histogram drawn behind the curve.

- :func:`reduce_knots` keeps at most ``max_knots`` of a piecewise-linear function's knots (greedy
  insertion of the knot with the largest error, ends always kept) and returns the largest error of
  the reduced function against the original one, exact for piecewise-linear functions (it is
  attained at one of the original knots). :func:`.colormaps.ramp_fit` measures colours as
  displayed (sRGB-encoded): the colour maps reduce to the ramp's 32 elements with the errors of
  :data:`COLORMAP_RAMP_ERROR` (under one 8-bit step for viridis, plasma, magma, coolwarm; tested).
- :func:`histogram` counts a field's finite values in the TF range (values outside it are counted
  apart, not clamped into the end bins); :func:`histogram_heights` scales the counts to [0, 1],
  linearly or as log10(1 + n) / log10(1 + max n); :func:`histogram_image` draws the bars as an
  RGBA float image (rows bottom-up, as Blender's preview images take them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RAMP_MAX_ELEMENTS = 32  # Blender's colour band limit (MAXCOLORBAND)
CURVE_SAMPLES = 257  # Blender's curve-mapping table: CM_TABLE + 1 samples, linear between them


def interp_rows(x: np.ndarray, xs: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of the rows ``vs`` (k, c) at knots ``xs`` (k,), at ``x``."""
    vs = np.asarray(vs, dtype=np.float64).reshape(len(xs), -1)
    return np.stack([np.interp(x, xs, vs[:, c]) for c in range(vs.shape[1])], axis=-1)


def reduce_knots(x, values, max_knots: int = RAMP_MAX_ELEMENTS, encode=None, tol: float = 0.0):
    """At most ``max_knots`` of the knots (x, values) of a piecewise-linear function, or fewer:
    as soon as the error is at most ``tol``.

    Returns (indices into the original knots, max error): the largest absolute difference, over
    every channel and every s, between the reduced and the original function. Both are linear
    between the original knots, so the maximum is at one of them and the error is exact.

    ``encode`` (a monotonic function of the values, e.g. :func:`.colormaps.linear_to_display`)
    measures the error after it: knots are chosen, and the error is returned, in encoded units
    (then taken at the original knots: between them the encoded functions are not linear).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    v = np.asarray(values, dtype=np.float64).reshape(len(x), -1)
    enc = encode or (lambda a: a)
    ve = enc(v)
    n = len(x)
    if max_knots < 2:
        raise ValueError("at least two knots are kept")
    if n <= max_knots and tol <= 0.0:
        return np.arange(n), 0.0
    keep = [0, n - 1]
    while True:
        idx = np.array(sorted(keep))
        err = np.abs(enc(interp_rows(x, x[idx], v[idx])) - ve).max(axis=1)
        worst = int(np.argmax(err))
        if len(keep) >= max_knots or err[worst] <= tol:
            return idx, float(err.max())
        keep.append(worst)


def sample_uniform(f, n: int = CURVE_SAMPLES, lo: float = 0.0, hi: float = 1.0):
    """(x, f(x)) at ``n`` evenly spaced points of [lo, hi] (``f`` takes one float)."""
    xs = np.linspace(lo, hi, n)
    return xs, np.array([f(float(t)) for t in xs], dtype=np.float64)


# -- histogram ----------------------------------------------------------------------------------
@dataclass
class Histogram:
    edges: np.ndarray  # (bins + 1,) in data units
    counts: np.ndarray  # (bins,) int64
    below: int  # finite values under the range's start
    above: int  # finite values over its end
    non_finite: int

    @property
    def bins(self) -> int:
        return len(self.counts)


def histogram(values, lo: float, hi: float, bins: int = 64) -> Histogram:
    """Counts of the finite ``values`` in ``bins`` equal bins of [lo, hi] (the last bin closed)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    finite = np.isfinite(v)
    f = v[finite]
    if not hi > lo:
        raise ValueError(f"histogram range [{lo}, {hi}] has zero width")
    edges = np.linspace(lo, hi, bins + 1)
    inside = (f >= lo) & (f <= hi)
    # bin i holds [e_i, e_{i+1}); the top value goes into the last bin
    k = np.minimum(((f[inside] - lo) / (hi - lo) * bins).astype(np.int64), bins - 1)
    counts = np.bincount(k, minlength=bins).astype(np.int64)
    return Histogram(edges, counts, int(np.sum(f < lo)), int(np.sum(f > hi)), int(v.size - f.size))


def histogram_heights(counts, log: bool = False) -> np.ndarray:
    """Bar heights in [0, 1]: n / max n, or log10(1 + n) / log10(1 + max n) with ``log``."""
    c = np.asarray(counts, dtype=np.float64)
    top = c.max() if c.size else 0.0
    if top <= 0:
        return np.zeros_like(c)
    if log:
        return np.log10(1.0 + c) / np.log10(1.0 + top)
    return c / top


def histogram_image(heights, width: int = 256, height: int = 64,
                    bar=(0.55, 0.55, 0.55, 1.0), background=(0.1, 0.1, 0.1, 1.0)) -> np.ndarray:
    """(height, width, 4) float32 RGBA, row 0 at the bottom: column j shows bin ⌊j·bins/width⌋,
    filled up to its height (a pixel row is filled when its centre is under the bar's top)."""
    h = np.asarray(heights, dtype=np.float64)
    col_bin = np.minimum((np.arange(width) * len(h)) // width, len(h) - 1)
    top = h[col_bin]  # (width,)
    rows = (np.arange(height) + 0.5) / height  # pixel-row centres, bottom first
    filled = rows[:, None] < top[None, :]
    img = np.empty((height, width, 4), np.float32)
    img[:] = np.asarray(background, np.float32)
    img[filled] = np.asarray(bar, np.float32)
    return img


# The largest colour error, in 8-bit display steps, of some maps reduced to 32 ramp elements
# (display values at the original knots, rounded up); tests/test_tf_graph.py recomputes them.
# Of all 183 names (matplotlib 3.11's 182 and grayscale), 109 fit under one step (median 0.57); a map with more detail than 32 linear
# pieces can hold errs more (jet's corners, turbo; the qualitative tab20 and the striped flag and
# prism not at all). The transfer function keeps the map's own knots until the ramp is edited.
COLORMAP_RAMP_ERROR = {"viridis": 0.88, "plasma": 0.68, "inferno": 1.62, "magma": 0.92, "coolwarm": 0.79,
                       "grayscale": 0.01, "jet": 4.31, "twilight_shifted": 1.92}
