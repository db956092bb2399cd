"""The colour legend in the 3D viewport: a ``POST_PIXEL`` draw handler on the 3D view that draws
the scalar bar with ``gpu`` (panel, bar, ticks) and ``blf`` (labels), from the same layout as the
rendered legend (:func:`.core.legend.legend_layout`, measured with ``blf``).

The TF's colours are scene-linear; the built-in shaders take sRGB-encoded colours, so the bar is
drawn sRGB-encoded: it matches the rendered legend seen through the *Standard* view transform,
not through AgX or Filmic (a POST_PIXEL overlay is not view-transformed).

It draws in Rendered shading with the PBVR engine while the scene's *Colour Legend* setting is on,
at the scene's legend position and size. What it shows (the TF, field title and data time) comes
from ``STATE.legend_sources``, filled by the viewport's ensemble and by renders: the handler reads
no file. The handler is added by :func:`register` and removed by :func:`unregister`.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core import legend as legend_mod
from ..core.colormaps import linear_to_display
from ..scene.render_state import STATE
from ..render.rendering import legend_settings

FONT_ID = 0  # Blender's default UI font
_handle = None


def blf_measure(text: str, px: int) -> tuple[float, float]:
    import blf

    blf.size(FONT_ID, px)
    return blf.dimensions(FONT_ID, text)


def layout(width: int, height: int, source, position: str, size: float):
    """The legend's layout for a region of ``width`` × ``height`` pixels, texts measured by blf."""
    tf, title, time_label = source
    return legend_mod.legend_layout(width, height, tf, title, position, size, time_label, measure=blf_measure)


def linear_to_srgb(rgb: np.ndarray) -> np.ndarray:
    """Scene-linear colours as sRGB-encoded ones: what Blender's built-in shaders take (they
    convert back to linear for an sRGB framebuffer such as the viewport's)."""
    return linear_to_display(rgb).astype(np.float32)


def _rect_tris(boxes, height: int) -> np.ndarray:
    """Two triangles per (x0, y0, x1, y1) box (rows from the top) in GPU pixel space (y up)."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    x0, x1 = b[:, 0], b[:, 2]
    yb, yt = height - b[:, 3], height - b[:, 1]
    quad = np.stack([np.stack([x0, yb], 1), np.stack([x1, yb], 1), np.stack([x1, yt], 1),
                     np.stack([x0, yb], 1), np.stack([x1, yt], 1), np.stack([x0, yt], 1)], 1)
    return quad.reshape(-1, 2)


def draw(lay: legend_mod.LegendLayout, tf, height: int) -> None:
    """Draw a layout in the current framebuffer (pixel-space matrices, ``height`` its rows):
    the panel with straight alpha, the bar's rows in the TF's colours (sRGB-encoded, so that they
    look as the rendered legend does through the Standard view transform), ticks and labels."""
    import blf
    import gpu
    from gpu_extras.batch import batch_for_shader

    gpu.state.blend_set("ALPHA")
    gpu.shader.unbind()  # the first bind below must switch the program (gpu_renderer.bind_shader)
    flat = gpu.shader.from_builtin("UNIFORM_COLOR")
    flat.uniform_float("color", (0.0, 0.0, 0.0, legend_mod.PANEL_RGBA[3]))  # PANEL_RGBA is black: straight = premultiplied
    batch_for_shader(flat, "TRIS", {"pos": _rect_tris([lay.panel], height)}).draw(flat)
    bx0, by0, bx1, by1 = lay.bar
    rows = np.arange(by0, by1)
    bar_boxes = np.stack([np.full(len(rows), bx0), rows, np.full(len(rows), bx1), rows + 1], 1)
    rgb = linear_to_srgb(tf.color(lay.bar_values))  # shown as the Standard view transform shows the render's
    colors = np.repeat(np.column_stack([rgb, np.ones(len(rgb), np.float32)]), 6, axis=0)
    smooth = gpu.shader.from_builtin("SMOOTH_COLOR")
    batch_for_shader(smooth, "TRIS", {"pos": _rect_tris(bar_boxes, height), "color": colors}).draw(smooth)
    flat.uniform_float("color", (*legend_mod.TEXT_RGB, 1.0))
    ticks = [(t0, row, t1, row + 1) for _, _, row, (t0, t1) in lay.ticks]
    batch_for_shader(flat, "TRIS", {"pos": _rect_tris(ticks, height)}).draw(flat)
    blf.size(FONT_ID, lay.font_px)
    blf.color(FONT_ID, *legend_mod.TEXT_RGB, 1.0)
    for box in [lay.title, *lay.labels, lay.time]:
        if box is None or not box.text:
            continue
        blf.position(FONT_ID, box.x, height - box.y - box.h, 0)  # the text's box bottom as baseline
        blf.draw(FONT_ID, box.text)
    gpu.state.blend_set("NONE")


def should_draw(context) -> bool:
    scene = context.scene
    space = getattr(context, "space_data", None)
    return (scene is not None and scene.pbvr.legend and scene.render.engine == "PBVR"
            and space is not None and space.type == "VIEW_3D" and space.shading.type == "RENDERED"
            and scene.name in STATE.legend_sources)


def draw_handler(context=None) -> None:
    """The ``POST_PIXEL`` callback (Blender calls it without arguments: ``bpy.context`` is the
    region's): the legend of the scene's viewport ensemble in the region."""
    context = context or bpy.context
    if not should_draw(context):
        return
    source = STATE.legend_sources[context.scene.name]
    region = context.region
    try:
        lay = layout(region.width, region.height, source, **legend_settings(context.scene))
    except legend_mod.LegendError:  # a region too small for the legend shows none
        return
    draw(lay, source[0], region.height)


def register() -> None:
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(draw_handler, (), "WINDOW", "POST_PIXEL")


def unregister() -> None:
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
