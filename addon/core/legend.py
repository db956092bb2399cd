"""The colour legend (scalar bar), rasterised in numpy (no bpy, no GPU): a vertical bar of the
transfer function's colours from the range's minimum (bottom) to its maximum (top), tick marks and
labels at round values inside the range (:func:`tick_values`: matplotlib's ``MaxNLocator``, as its
own colour bars place them), the field name (and component) above it, and the data time below it
for a time series, on a dark translucent panel in one corner of the image.

Colours: the bar holds the TF's own scene-linear colours (``tf.color``), premultiplied like the
render it is laid over; the PNG writer (:func:`.exr.to_srgb8`) and Blender's *Standard* view
transform encode both alike for display, so the bar shows a colour map as matplotlib draws it.

Text is drawn with matplotlib's FreeType binding (``matplotlib.ft2font``, DejaVu Sans, shipped with
matplotlib, which pyvista needs anyway): Blender's ``blf`` draws only into a GPU context, and the
legend must be the same in background renders, on the command line and in tests.

:func:`draw_legend` returns a :class:`Legend` (its premultiplied RGBA patch, where it goes, and
where the bar is); :func:`composite` lays it over an image (premultiplied "over"): pixels outside
the legend's box are not touched.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import PBVRError

POSITIONS = ("top-left", "top-right", "bottom-left", "bottom-right")
PANEL_RGBA = (0.0, 0.0, 0.0, 0.55)  # premultiplied: black at 55 %
TEXT_RGB = (1.0, 1.0, 1.0)

_FONT = {}


def _font():
    if "f" not in _FONT:
        from matplotlib import font_manager, ft2font

        _FONT["f"] = ft2font.FT2Font(font_manager.findfont("DejaVu Sans"))
        _FONT["flags"] = ft2font.LoadFlags.DEFAULT if hasattr(ft2font, "LoadFlags") else 0
    return _FONT["f"], _FONT["flags"]


def text_mask(text: str, px: int) -> np.ndarray:
    """Coverage (h, w) in [0, 1] of ``text`` at a font size of ``px`` pixels (one line)."""
    if not text:
        return np.zeros((px, 0), np.float32)
    f, flags = _font()
    f.set_size(float(px), 72.0)  # points at 72 dpi = pixels
    f.set_text(text, 0.0, flags=flags)
    f.draw_glyphs_to_bitmap(antialiased=True)
    img = np.asarray(f.get_image(), dtype=np.float32) / 255.0
    cols = np.nonzero(img.max(axis=0) > 0)[0]
    if len(cols):
        img = img[:, : cols[-1] + 1]
    return img


def format_value(v: float) -> str:
    s = f"{v:.4g}"
    return "0" if s in ("-0", "0") else s


def tick_values(lo: float, hi: float, n_ticks: int = 5) -> np.ndarray:
    """Round values in [lo, hi] for the ticks: matplotlib's ``MaxNLocator`` (steps 1, 2, 2.5, 5
    times a power of ten) with ``n_ticks`` intervals, or up to twice as many where fewer than
    ``n_ticks − 1`` ticks fall inside the range (its ends are not ticks unless round); the
    range's ends where fewer than two do."""
    from matplotlib.ticker import MaxNLocator  # matplotlib draws the legend's text too (see _font)

    n = max(1, int(n_ticks))
    if not hi > lo:
        return np.array([lo, hi], dtype=np.float64)
    eps = 1e-9 * (hi - lo)
    v = np.empty(0)
    for bins in range(n, 2 * n + 1):
        v = MaxNLocator(nbins=bins, steps=[1, 2, 2.5, 5, 10]).tick_values(lo, hi)
        v = v[(v >= lo - eps) & (v <= hi + eps)]
        if len(v) >= n - 1:
            break
    return np.clip(v, lo, hi) if len(v) >= 2 else np.array([lo, hi], dtype=np.float64)


def tick_labels(values) -> list[str]:
    """Labels of evenly spaced round tick values, all with the decimals their step needs (0.25 →
    two); scientific notation, with the digits the step needs, for very large or small values."""
    v = np.asarray(values, dtype=np.float64)
    step = float(np.min(np.diff(v))) if len(v) > 1 else 0.0
    big = float(np.abs(v).max()) if len(v) else 0.0
    if step <= 0:
        return [format_value(x) for x in v]
    if big >= 1e6 or big < 1e-3:
        sig = max(1, int(np.ceil(np.log10(big / step) + 1e-9)) + 1)
        return [f"{x:.{sig}g}" for x in v]
    d = next((d for d in range(13) if abs(step * 10 ** d - round(step * 10 ** d)) < 1e-6 * step * 10 ** d), 12)
    return [f"{0.0 if abs(x) < 1e-9 * step else x:.{d}f}" for x in v]


@dataclass
class Legend:
    rgba: np.ndarray  # (h, w, 4) float32 premultiplied, top row first
    x0: int  # the patch's top-left pixel in the image (column, row from the top)
    y0: int
    bar: tuple  # (x0, y0, x1, y1) of the colour bar in image pixels, end-exclusive
    bar_values: np.ndarray  # the scalar of each bar row, top first
    ticks: list = field(default_factory=list)  # (value, label, image row)
    title: str = ""
    time_label: str = ""

    @property
    def box(self) -> tuple:
        """(x0, y0, x1, y1), end-exclusive: every pixel the legend touches is inside."""
        h, w = self.rgba.shape[:2]
        return (self.x0, self.y0, self.x0 + w, self.y0 + h)


@dataclass
class TextBox:
    text: str
    x: int  # left column of its box, image pixels
    y: int  # top row of its box (rows from the top)
    w: int
    h: int


@dataclass
class LegendLayout:
    """Where everything of a legend goes, in image pixels (columns from the left, rows from the
    top, end-exclusive boxes), before clipping to the image: what :func:`draw_legend` rasterises
    and the viewport's draw handler (addon/ui/viewport_legend.py) draws with ``gpu`` and ``blf``."""

    panel: tuple  # (x0, y0, x1, y1)
    bar: tuple  # (x0, y0, x1, y1)
    bar_values: np.ndarray  # the scalar of each bar row, top first
    font_px: int
    ticks: list  # (value, label, row, (x0, x1) of the tick mark)
    labels: list  # TextBox of each tick label
    title: TextBox | None
    time: TextBox | None
    title_text: str = ""
    time_text: str = ""


def _mask_size(text: str, px: int) -> tuple[int, int]:
    m = text_mask(text, px)
    return m.shape[1], m.shape[0]


class LegendError(PBVRError):
    """The legend cannot fit the image even at its smallest (text of MIN_FONT_PX pixels)."""


MIN_FONT_PX = 8  # the smallest legible text; a legend smaller than that is refused
MIN_BAR_PX = 8  # the shortest colour bar


def legend_layout(width: int, height: int, tf, title: str, position: str = "top-right", size: float = 0.4,
                  time_label: str = "", n_ticks: int = 5, measure=None) -> LegendLayout:
    """The legend's layout for a ``width`` × ``height`` image. ``size`` is the bar's height as a
    fraction of the image height (the text scales with it); the panel keeps a margin of 3 % of the
    smaller side from the image's edges. ``measure(text, px) -> (w, h)`` sizes a text (default:
    this module's FreeType raster; the viewport passes ``blf``'s). A legend too big for the image
    is scaled down until it fits; one that does not fit even with the smallest text is a
    :class:`LegendError` saying how many pixels it needs."""
    lay = _layout(width, height, tf, title, position, size, time_label, n_ticks, measure)
    scale = 1.0
    while not _fits(lay, width, height) and lay.bar[3] - lay.bar[1] > MIN_BAR_PX:
        scale *= 0.85
        lay = _layout(width, height, tf, title, position, size * scale, time_label, n_ticks, measure)
    if not _fits(lay, width, height):
        x0, y0, x1, y1 = lay.panel
        margin = max(2, int(round(0.03 * min(width, height))))
        raise LegendError(f"the colour legend needs at least {x1 - x0 + 2 * margin}x{y1 - y0 + 2 * margin} pixels "
                          f"(text of {MIN_FONT_PX} px, a bar of {MIN_BAR_PX}), the image is {width}x{height}: render a larger image or "
                          f"leave the legend out")
    return lay


def _fits(lay: LegendLayout, width: int, height: int) -> bool:
    x0, y0, x1, y1 = lay.panel
    return x0 >= 0 and y0 >= 0 and x1 <= width and y1 <= height


def _layout(width, height, tf, title, position, size, time_label, n_ticks, measure) -> LegendLayout:
    if position not in POSITIONS:
        raise ValueError(f"legend position must be one of {', '.join(POSITIONS)}, not {position!r}")
    if not 0.0 < size <= 1.0:
        raise ValueError(f"legend size must be in (0, 1], not {size}")
    measure = measure or _mask_size

    def sized(text, px):
        if not text:
            return 0, px
        w, h = measure(text, px)
        return int(np.ceil(w)), int(np.ceil(h))

    lo, hi = (float(v) for v in tf.scalar_range)
    bar_h = max(MIN_BAR_PX, int(round(size * height)))
    font_px = max(MIN_FONT_PX, int(round(bar_h / 9)))
    bar_w = max(4, int(round(font_px * 1.2)))
    pad = max(2, font_px // 2)
    tick_len = max(2, bar_w // 3)
    values = tick_values(lo, hi, n_ticks)
    labels = tick_labels(values)
    sizes = [sized(t, font_px) for t in labels]
    title_w, title_h = sized(title, font_px)
    time_w, time_h = sized(time_label, font_px)
    label_w = max(w for w, _ in sizes)
    label_h = max(h for _, h in sizes)
    # panel: pad | title | pad | bar (labels half a line above and below) | pad | time | pad
    top_text = title_h + pad if title else 0
    bottom_text = time_h + pad if time_label else 0
    inner_w = max(bar_w + tick_len + pad + label_w, title_w if title else 0, time_w if time_label else 0)
    pw = inner_w + 2 * pad
    ph = pad + top_text + label_h // 2 + bar_h + label_h - label_h // 2 + bottom_text + pad
    margin = max(2, int(round(0.03 * min(width, height))))
    x0 = margin if position.endswith("left") else width - margin - pw
    y0 = margin if position.startswith("top") else height - margin - ph
    r = pad
    title_box = None
    if title:
        title_box = TextBox(title, x0 + pad, y0 + r, title_w, title_h)
        r += top_text
    bar_r0 = r + label_h // 2
    bar = (x0 + pad, y0 + bar_r0, x0 + pad + bar_w, y0 + bar_r0 + bar_h)
    rows = np.arange(bar_h)
    bar_values = hi - (rows + 0.5) / bar_h * (hi - lo)  # top row = max
    ticks, boxes = [], []
    for v, t, (w, h) in zip(values, labels, sizes):
        tr = bar_r0 + int(round((hi - v) / (hi - lo) * (bar_h - 1))) if hi > lo else bar_r0
        ticks.append((float(v), t, y0 + tr, (bar[2], bar[2] + tick_len)))
        boxes.append(TextBox(t, bar[2] + tick_len + pad, y0 + tr - h // 2, w, h))
    time_box = None
    if time_label:
        time_box = TextBox(time_label, x0 + pad, y0 + bar_r0 + bar_h + (label_h - label_h // 2) + pad, time_w, time_h)
    return LegendLayout((x0, y0, x0 + pw, y0 + ph), bar, bar_values, font_px, ticks, boxes, title_box, time_box,
                        title, time_label)


def draw_legend(width: int, height: int, tf, title: str, position: str = "top-right", size: float = 0.4,
                time_label: str = "", n_ticks: int = 5) -> Legend:
    """The legend for a ``width`` × ``height`` image (:func:`legend_layout`: scaled down to fit,
    or an error), rasterised: its premultiplied patch."""
    lay = legend_layout(width, height, tf, title, position, size, time_label, n_ticks)
    x0, y0, x1, y1 = lay.panel
    pw, ph = x1 - x0, y1 - y0
    patch = np.zeros((ph, pw, 4), np.float32)
    patch[:] = PANEL_RGBA

    def put_text(box):
        mask = text_mask(box.text, lay.font_px)
        r, c = box.y - y0, box.x - x0
        h, w = mask.shape
        h, w = min(h, ph - r), min(w, pw - c)
        if h <= 0 or w <= 0:
            return
        a = mask[:h, :w, None]
        dst = patch[r:r + h, c:c + w]
        dst[:] = np.concatenate([np.asarray(TEXT_RGB, np.float32) * a, a], axis=2) + (1.0 - a) * dst

    if lay.title is not None:
        put_text(lay.title)
    bx0, by0, bx1, by1 = (lay.bar[0] - x0, lay.bar[1] - y0, lay.bar[2] - x0, lay.bar[3] - y0)
    rgb = np.clip(np.asarray(tf.color(lay.bar_values), dtype=np.float32), 0.0, 1.0)
    patch[by0:by1, bx0:bx1, :3] = rgb[:, None, :]
    patch[by0:by1, bx0:bx1, 3] = 1.0
    for (_, _, row, (t0, t1)), box in zip(lay.ticks, lay.labels):
        patch[row - y0, t0 - x0:t1 - x0] = (*TEXT_RGB, 1.0)
        put_text(box)
    if lay.time is not None:
        put_text(lay.time)
    # clipped to the image
    cx0, cy0 = max(0, x0), max(0, y0)
    cx1, cy1 = min(width, x1), min(height, y1)
    patch = patch[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    return Legend(np.ascontiguousarray(patch), cx0, cy0, lay.bar, lay.bar_values,
                  [(v, t, row) for v, t, row, _ in lay.ticks], title, time_label)


def composite(rgba: np.ndarray, legend: Legend) -> np.ndarray:
    """``legend`` over the premultiplied image ``rgba`` (h, w, 4), top row first, in place;
    returns it. Pixels outside ``legend.box`` are unchanged."""
    x0, y0, x1, y1 = legend.box
    if x1 <= x0 or y1 <= y0:
        return rgba
    dst = rgba[y0:y1, x0:x1]
    src = legend.rgba
    dst[:] = src + (1.0 - src[..., 3:4]) * dst
    return rgba


def field_title(name: str, component: str | None) -> str:
    """``density``, ``velocity (magnitude)``, ``stress (von_mises)``: the legend's title."""
    return f"{name} ({component})" if component else name


def time_text(time_value) -> str:
    return "" if time_value is None else f"t = {format_value(float(time_value))}"
