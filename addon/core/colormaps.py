"""Colour maps and colour spaces: every matplotlib colour map by name, in scene-linear RGB.

Colour spaces. A colour map as matplotlib defines it, and a ParaView preset's ``RGBPoints``, hold
*display* colours: sRGB-encoded values, the numbers a PNG stores and a screen shows. PBVR renders
*scene-linear* RGB (the Rec.709 primaries of sRGB, without its transfer curve), as Blender does:
light adds up linearly, and Blender's ColorRamp, Emission colour and images are scene-linear.
:func:`display_to_linear` is the one door between the two: everything that reads a colour map or a
preset passes its colours through it once, and everything downstream (the transfer function, the
ColorRamp, the GPU tables, the reference, Cycles' emission and albedo, the denoiser's albedo pass)
is linear. :func:`linear_to_display` is the way back (saving a preset, the 8-bit PNG, the viewport
legend). Both are the IEC 61966-2-1 sRGB curve, the one Blender's *Standard* view transform applies
for an sRGB display, so a linear colour from a colour map comes out as matplotlib's bytes.

Interpolation. The transfer function interpolates between knots in linear RGB (as Blender's ramp
does); matplotlib interpolates its segment data, and ParaView its ``RGBPoints``, in display values.
At the spacing of matplotlib's own table (256 entries for most maps) the two ways differ by at most
:data:`TABLE_SPACING_ERROR_8BIT` 8-bit steps over the smooth maps (plasma 0.07, viridis 0.02); the
TF as built here, from the kept knots, differs from matplotlib's table interpolated in display
values by at most :data:`INTERPOLATION_ERROR_8BIT` (tests/test_colour.py measures both).

Maps. :func:`names` lists matplotlib's registry (``matplotlib.colormaps``, the reversed ``_r`` maps
included) and ``grayscale`` (matplotlib's ``gray``, the name older files use). :func:`colormap_knots`
samples a map from matplotlib when it is first asked for, never from a copy in this source:

- a map with at least :data:`MIN_SMOOTH` entries (``cmap.N``, 256 for most) is read as a knot at
  the centre of each entry, x = (i + ½)/N, holding matplotlib's entry i, and knots at 0 and 1
  holding the end entries; of these, as few are kept as hold every entry's colour, as displayed,
  to :data:`KNOT_TOLERANCE_8BIT` of an 8-bit step (:func:`.tf_graph.reduce_knots`, greedy: 57 of
  258 for plasma, 58 viridis, 32 gray, 117 jet), so at every entry's centre the TF shows
  matplotlib's colour to within that, and in between it is linear (matplotlib steps from entry to
  entry there);
- a map with fewer entries (the qualitative ``tab10``, ``Set1``, ...) is held constant over each
  entry, a step at each boundary (two knots at x = i/N), as matplotlib draws it.
"""
from __future__ import annotations

import functools
import zlib

import numpy as np

from .tf_graph import RAMP_MAX_ELEMENTS, reduce_knots

ALIASES = {"grayscale": "gray"}  # names of earlier versions → matplotlib's
MIN_SMOOTH = 64  # maps with fewer entries are drawn as steps (qualitative maps)
KNOT_TOLERANCE_8BIT = 0.25  # the kept knots hold every table entry's displayed colour to this
# The largest differences, in 8-bit steps, over every smooth map of matplotlib's registry except
# the deliberately striped ones (flag, prism, gist_stern, gist_earth, gist_ncar, nipy_spectral,
# gnuplot2, gnuplot: up to 24 steps, their entries jump), between interpolating in linear values
# (PBVR, Blender's ramp) and in display values (ParaView, matplotlib's segment data): at the table's
# own spacing, and for the TF as built (the kept knots) against the table; tests/test_colour.py.
TABLE_SPACING_ERROR_8BIT = 0.25
INTERPOLATION_ERROR_8BIT = 0.3
# the built-in names of earlier versions keep their place in saved files (Blender stores an enum
# by number); every other map is numbered from its name (zlib.crc32), stable across versions
LEGACY_NUMBERS = {"viridis": 0, "plasma": 1, "inferno": 2, "magma": 3, "coolwarm": 4, "grayscale": 5, "jet": 6,
                  "CUSTOM": 7}


def display_to_linear(rgb) -> np.ndarray:
    """sRGB-encoded display colours (a colour map's, a preset's ``RGBPoints``) as scene-linear RGB,
    in float64: the one conversion at the door (IEC 61966-2-1)."""
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_display(rgb) -> np.ndarray:
    """Scene-linear RGB as sRGB-encoded display values in [0, 1] (float64): what Blender's
    *Standard* view transform shows, what a PNG stores and a preset's ``RGBPoints`` hold."""
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    out = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return np.where(c >= 1.0, 1.0, out)  # white stays exactly 1 (1.055 − 0.055 rounds below it)


def _registry():
    # matplotlib is imported here, when a colour map is first asked for, not when the add-on loads:
    # it takes a noticeable part of a second, and most sessions use one or two maps
    import matplotlib

    return matplotlib.colormaps


@functools.lru_cache(maxsize=1)
def names() -> tuple[str, ...]:
    """Every colour map's name: matplotlib's registry (sorted, case-insensitively) and the aliases."""
    return tuple(sorted(set(_registry()) | set(ALIASES), key=lambda n: (n.lower(), n)))


def is_colormap(name: str) -> bool:
    return name in ALIASES or name in _registry()


def check_name(name: str) -> str:
    """``name`` if it is a colour map, else a PBVRError naming a few close ones."""
    if is_colormap(name):
        return name
    import difflib

    from .errors import PBVRError

    close = difflib.get_close_matches(name, names(), n=5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise PBVRError(f"unknown colour map {name!r} (matplotlib's colour maps, e.g. viridis, plasma, "
                    f"twilight_shifted, and their reversed *_r){hint}")


def enum_number(name: str) -> int:
    """The stable number of a colour map in Blender's enum (what a .blend file stores)."""
    if name in LEGACY_NUMBERS:
        return LEGACY_NUMBERS[name]
    return 1000 + zlib.crc32(name.encode()) % (2 ** 30)


@functools.lru_cache(maxsize=None)
def _knots(name: str) -> tuple[np.ndarray, np.ndarray]:
    cmap = _registry()[ALIASES.get(name, name)]
    n = int(cmap.N)
    lut = np.asarray(cmap(np.arange(n)), dtype=np.float64)[:, :3]  # matplotlib's own table, display values
    if n >= MIN_SMOOTH:
        x = np.concatenate([[0.0], (np.arange(n) + 0.5) / n, [1.0]])
        rgb = display_to_linear(np.concatenate([lut[:1], lut, lut[-1:]]))
        keep, _ = reduce_knots(x, rgb, len(x), encode=linear_to_display, tol=KNOT_TOLERANCE_8BIT / 255)
        x, rgb = x[keep], rgb[keep]
    else:  # steps: entry i over [i/N, (i+1)/N]
        edges = np.arange(n + 1) / n
        x = np.repeat(edges, 2)[1:-1]
        rgb = display_to_linear(np.repeat(lut, 2, axis=0))
    x.flags.writeable = rgb.flags.writeable = False
    return x, rgb


def colormap_knots(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(x on [0, 1], scene-linear rgb (k, 3)) of a colour map, sampled from matplotlib (cached;
    read-only arrays). Raises a PBVRError for an unknown name."""
    return _knots(check_name(name))


def ramp_fit(x, rgb):
    """The ColorRamp's elements for scene-linear colour knots: (indices, max error in display
    values, [0, 1]). At most the ramp's 32, chosen by their error as displayed (sRGB-encoded, as the
    Standard view transform shows them), so dark colours, where the display curve is steep, stay
    close."""
    return reduce_knots(x, rgb, RAMP_MAX_ELEMENTS, encode=linear_to_display)


def ramp_errors(names_=None) -> dict[str, float]:
    """The display error (8-bit steps) of each colour map fitted into the ramp (:func:`ramp_fit`)."""
    return {n: ramp_fit(*colormap_knots(n))[1] * 255 for n in (names_ or names())}
