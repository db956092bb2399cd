"""Transfer function: colour c(s) and opacity α(s), piecewise linear in the scalar s.

Conventions (PBVR.md §1):

- α(s) is the opacity of a slab of thickness ``unit_length`` (ParaView's "scalar opacity unit
  distance"), so the extinction is τ(s) = −ln(1 − α(s)) / unit_length.
- Knots are in data units. Outside the first and last knot, colour and opacity are held at the
  end values (values outside the range clamp).
- α is capped at ``1 − OPACITY_EPSILON`` before the logarithm: an opacity of exactly 1 would give
  an infinite extinction and an unbounded particle count. The cap bounds τ at
  −ln(ε)/unit_length ≈ 13.8/unit_length, i.e. a slab of one unit length transmits at most 1e-6.

Colours are scene-linear RGB (``color_rgb``), interpolated linearly in that space between knots.
Colour maps and presets hold display (sRGB-encoded) colours: they enter through
:func:`.colormaps.display_to_linear` (``from_colormap``, ``from_paraview``) and leave through
:func:`.colormaps.linear_to_display` (``to_paraview``).

ParaView presets (JSON) are read and written: ``RGBPoints`` (x, r, g, b, ...: display colours)
and ``Points`` (x, α, midpoint, sharpness, ...). Midpoint/sharpness other than 0.5/0 are evaluated
with VTK's piecewise-function formula and resampled into linear pieces (32 per interval). A
preset's ``ColorSpace`` (RGB, Lab, Diverging, ...) is not followed: its knots are interpolated in
linear RGB, like every TF here (the difference from ParaView's display-RGB interpolation is
stated in :mod:`.colormaps`).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from .colormaps import colormap_knots, display_to_linear, linear_to_display
from .errors import PBVRError

OPACITY_EPSILON = 1e-6
MAX_OPACITY = 1.0 - OPACITY_EPSILON


class TransferFunctionError(PBVRError):
    pass


def _check_knots(x: np.ndarray, what: str) -> None:
    if x.size == 0:
        raise TransferFunctionError(f"{what}: no knots")
    if not np.all(np.isfinite(x)):
        raise TransferFunctionError(f"{what}: knots must be finite")
    if np.any(np.diff(x) < 0):
        raise TransferFunctionError(f"{what}: knots must be in increasing order")


@dataclass
class TransferFunction:
    color_x: np.ndarray  # (kc,) data values
    color_rgb: np.ndarray  # (kc, 3) scene-linear RGB in [0, 1]
    opacity_x: np.ndarray  # (ko,) data values
    opacity_a: np.ndarray  # (ko,) α per unit_length, in [0, 1]
    unit_length: float = 1.0
    name: str = "custom"

    def __post_init__(self):
        self.color_x = np.asarray(self.color_x, dtype=np.float64).ravel()
        self.color_rgb = np.clip(np.asarray(self.color_rgb, dtype=np.float64).reshape(-1, 3), 0.0, 1.0)
        self.opacity_x = np.asarray(self.opacity_x, dtype=np.float64).ravel()
        self.opacity_a = np.clip(np.asarray(self.opacity_a, dtype=np.float64).ravel(), 0.0, 1.0)
        _check_knots(self.color_x, "colour map")
        _check_knots(self.opacity_x, "opacity curve")
        if len(self.color_x) != len(self.color_rgb) or len(self.opacity_x) != len(self.opacity_a):
            raise TransferFunctionError("knot and value counts differ")
        if not (math.isfinite(self.unit_length) and self.unit_length > 0):
            raise TransferFunctionError(f"unit_length must be positive, not {self.unit_length}")
        self._build_range_max()

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_colormap(
        cls,
        colormap: str,
        scalar_range: tuple[float, float],
        opacity_points: list[tuple[float, float]] | None = None,
        opacity: float | None = None,
        unit_length: float = 1.0,
        normalized_opacity: bool = False,
    ) -> "TransferFunction":
        """A colour map (any of :func:`.colormaps.names`: matplotlib's) stretched over
        ``scalar_range`` with an opacity curve; its colours scene-linear (:func:`.colormaps.colormap_knots`).

        ``opacity_points`` are (s, α) pairs in data units (or in [0, 1] of the range with
        ``normalized_opacity``); ``opacity`` is a constant. Default: a linear ramp 0 → 0.5.
        """
        lo, hi = check_range(scalar_range)
        try:
            x01, rgb = colormap_knots(colormap)
        except PBVRError as exc:
            raise TransferFunctionError(str(exc)) from None
        cx = lo + (hi - lo) * x01
        if opacity is not None:
            ox, oa = np.array([lo, hi]), np.array([opacity, opacity], dtype=np.float64)
        elif opacity_points:
            pts = np.asarray(opacity_points, dtype=np.float64).reshape(-1, 2)
            ox, oa = pts[:, 0], pts[:, 1]
            if normalized_opacity:
                ox = lo + (hi - lo) * ox
        else:
            ox, oa = np.array([lo, hi]), np.array([0.0, 0.5])
        return cls(cx, rgb, ox, oa, unit_length=unit_length, name=colormap)

    # -- evaluation ---------------------------------------------------------------------------
    @property
    def scalar_range(self) -> tuple[float, float]:
        lo = min(self.color_x[0], self.opacity_x[0])
        hi = max(self.color_x[-1], self.opacity_x[-1])
        return float(lo), float(hi)

    def color(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        return np.stack([np.interp(s, self.color_x, self.color_rgb[:, c]) for c in range(3)], axis=-1)

    def alpha(self, s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.opacity_x, self.opacity_a)

    def extinction_from_alpha(self, a: np.ndarray) -> np.ndarray:
        """τ = −ln(1 − α)/unit_length with α capped at 1 − ε."""
        return -np.log1p(-np.minimum(a, MAX_OPACITY)) / self.unit_length

    def extinction(self, s: np.ndarray) -> np.ndarray:
        return self.extinction_from_alpha(self.alpha(s))

    @property
    def max_extinction(self) -> float:
        return float(self.extinction_from_alpha(self.opacity_a.max()))

    def breakpoints(self) -> np.ndarray:
        """Sorted unique scalar values where c or α changes slope (for exact piecewise integration)."""
        return np.unique(np.concatenate([self.color_x, self.opacity_x]))

    # -- range maximum ------------------------------------------------------------------------
    def _build_range_max(self) -> None:
        # sparse table over knot opacities for O(1) range-maximum queries (vectorised below)
        table = [self.opacity_a.copy()]
        k = 1
        while 2 * k <= len(self.opacity_a):
            prev = table[-1]
            table.append(np.maximum(prev[:-k], prev[k:]))
            k *= 2
        self._sparse = table

    def max_alpha(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """max α(s) over s in [lo, hi], elementwise, exact for the piecewise-linear curve."""
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        out = np.maximum(self.alpha(lo), self.alpha(hi))
        x = self.opacity_x
        i0 = np.searchsorted(x, lo, side="right")  # first knot > lo
        i1 = np.searchsorted(x, hi, side="left") - 1  # last knot < hi
        has = i1 >= i0
        if np.any(has):
            a, b = i0[has], i1[has]
            length = b - a + 1
            level = np.floor(np.log2(length)).astype(np.int64)
            m = np.empty(a.shape)
            for lev in np.unique(level):
                sel = level == lev
                tab = self._sparse[lev]
                m[sel] = np.maximum(tab[a[sel]], tab[b[sel] - (1 << lev) + 1])
            out[has] = np.maximum(out[has], m)
        return out

    # -- ParaView JSON presets ----------------------------------------------------------------
    def to_paraview(self) -> dict:
        """The TF as a ParaView preset: ``RGBPoints`` in display (sRGB-encoded) colours."""
        rgbp = np.column_stack([self.color_x, linear_to_display(self.color_rgb)]).ravel().tolist()
        pts = np.column_stack(
            [self.opacity_x, self.opacity_a, np.full(len(self.opacity_x), 0.5), np.zeros(len(self.opacity_x))]
        ).ravel().tolist()
        return {
            "Name": self.name,
            "ColorSpace": "RGB",
            "RGBPoints": rgbp,
            "Points": pts,
            "NanColor": [1.0, 1.0, 0.0],
            "pbvr_unit_length": self.unit_length,
            # a combined opacity over other fields (core/opacity.py) replaces the curve above
            **({"pbvr_opacity": self.opacity.describe()} if getattr(self, "opacity", None) is not None else {}),
        }

    def save_paraview(self, path: str | os.PathLike) -> None:
        with open(path, "w") as f:
            json.dump([self.to_paraview()], f, indent=1)

    @classmethod
    def from_paraview(cls, preset: dict | list, unit_length: float | None = None,
                      scalar_range: tuple[float, float] | None = None) -> "TransferFunction":
        """A TF from a ParaView preset (a dict, or the list a preset file holds: the first entry).
        Its ``RGBPoints`` colours are display (sRGB-encoded) values, made scene-linear here.

        ``scalar_range`` rescales the preset's knots onto the data range, as ParaView does when
        "rescale to data range" is on; without it the knots are taken as data values.
        """
        if isinstance(preset, list):
            if not preset:
                raise TransferFunctionError("empty preset list")
            preset = preset[0]
        if not isinstance(preset, dict) or "RGBPoints" not in preset:
            raise TransferFunctionError("not a ParaView colour preset (no RGBPoints)")
        rgbp = np.asarray(preset["RGBPoints"], dtype=np.float64)
        if rgbp.size < 4 or rgbp.size % 4:
            raise TransferFunctionError("RGBPoints must hold x, r, g, b quadruples")
        rgbp = rgbp.reshape(-1, 4)
        if "Points" in preset and len(preset["Points"]) >= 4:
            pts = np.asarray(preset["Points"], dtype=np.float64)
            if pts.size % 4:
                raise TransferFunctionError("Points must hold x, y, midpoint, sharpness quadruples")
            ox, oa = _resample_piecewise(pts.reshape(-1, 4))
        else:
            ox, oa = rgbp[[0, -1], 0], np.array([0.0, 1.0])
        cx = rgbp[:, 0]
        if scalar_range is not None:
            lo, hi = check_range(scalar_range)
            x0 = min(cx[0], ox[0])
            x1 = max(cx[-1], ox[-1])
            span = x1 - x0 if x1 > x0 else 1.0
            cx = lo + (cx - x0) / span * (hi - lo)
            ox = lo + (ox - x0) / span * (hi - lo)
        if unit_length is None:
            unit_length = float(preset.get("pbvr_unit_length", 1.0))
        return cls(cx, display_to_linear(rgbp[:, 1:]), ox, oa, unit_length=unit_length,
                   name=str(preset.get("Name", "preset")))

    @classmethod
    def load_paraview(cls, path: str | os.PathLike, **kw) -> "TransferFunction":
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise TransferFunctionError(f"{path}: cannot read preset ({exc})") from None
        return cls.from_paraview(data, **kw)


def data_range(lo: float, hi: float) -> tuple[float, float]:
    """A usable TF range from a field's data range: a constant field v gets [v − d, v + d] with
    d = ½·max(|v|, 1), so it renders in the colour of the range's centre instead of failing."""
    lo, hi = float(lo), float(hi)
    if hi > lo:
        return lo, hi
    d = 0.5 * max(abs(lo), 1.0)
    return lo - d, lo + d


def check_range(scalar_range) -> tuple[float, float]:
    lo, hi = (float(v) for v in scalar_range)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise TransferFunctionError(f"scalar range must be finite, not [{lo}, {hi}]")
    if not hi > lo:
        raise TransferFunctionError(f"scalar range [{lo}, {hi}] has zero or negative width")
    return lo, hi


def _vtk_piecewise_value(s, y1, y2, mid, sharp):
    """VTK's vtkPiecewiseFunction interpolation between two nodes, s in [0, 1] (vectorised)."""
    mid = min(max(mid, 1e-5), 1 - 1e-5)
    s = np.where(s < mid, 0.5 * s / mid, 0.5 + 0.5 * (s - mid) / (1.0 - mid))
    if sharp > 0.99:
        return np.where(s < 0.5, y1, y2)
    if sharp < 0.01:
        return (1 - s) * y1 + s * y2
    s = np.where(s < 0.5, 0.5 * (2 * s) ** (1 + 10 * sharp), 1 - 0.5 * (2 * (1 - s)) ** (1 + 10 * sharp))
    ss, sss = s * s, s * s * s
    h1, h2, h3, h4 = 2 * sss - 3 * ss + 1, -2 * sss + 3 * ss, sss - 2 * ss + s, sss - ss
    t = (1 - sharp) * (y2 - y1)
    v = h1 * y1 + h2 * y2 + h3 * t + h4 * t
    return np.clip(v, min(y1, y2), max(y1, y2))


def _resample_piecewise(pts: np.ndarray, per_interval: int = 32) -> tuple[np.ndarray, np.ndarray]:
    x, y, mid, sharp = pts.T
    order = np.argsort(x, kind="stable")
    x, y, mid, sharp = x[order], y[order], mid[order], sharp[order]
    if np.allclose(mid, 0.5) and np.allclose(sharp, 0.0):
        return x, y
    xs, ys = [x[:1]], [y[:1]]
    for i in range(len(x) - 1):  # loop over TF knots (a handful), not over cells or particles
        s = np.linspace(0, 1, per_interval + 1)[1:]
        xs.append(x[i] + s * (x[i + 1] - x[i]))
        ys.append(_vtk_piecewise_value(s, y[i], y[i + 1], mid[i], sharp[i]))
    return np.concatenate(xs), np.concatenate(ys)
