"""Rendering and output, for scripts and the command line: render a scene with the PBVR engine
(as F12 does) and get its image back, the colour legend, OpenEXR/PNG export and the scene's view
transform. Results and errors come back through :data:`.render_state.STATE`
(``bpy.ops.render.render`` returns neither).

Colour management. The render is scene-linear (the EXR keeps it so). Blender shows it, and saves
8-bit images, through the scene's view transform: *Standard* is the plain sRGB curve, under which
a colour map's colours come out as matplotlib draws them; AgX (Blender's default) and Filmic
compress and desaturate them. :func:`set_view_transform` sets it (import and the command line
set Standard); the PNG the core writes (:func:`.core.exr.write_png`) is what Standard shows."""
from __future__ import annotations

import bpy

from ..core import exr, legend
from ..core.accumulation import EnsembleImage
from ..core.errors import PBVRError
from ..scene.render_state import STATE
from ..scene.volumes import abspath, volume_inputs, volumes


def render(scene=None) -> EnsembleImage:
    """Render the scene with the PBVR engine (as F12 does) and return the ensemble image."""
    scene = scene or bpy.context.scene
    scene.render.engine = "PBVR"
    STATE.begin(scene.name)
    try:
        bpy.ops.render.render(scene=scene.name)
    except RuntimeError:  # the engine reported an error: STATE.errors says which
        if STATE.error(scene.name) is None:
            raise
    image = STATE.result(scene.name)
    if image is None:
        err = STATE.take_error(scene.name)
        if err == "interrupted":
            raise KeyboardInterrupt  # Ctrl-C in a background render: hand it back to the script
        raise PBVRError(err or "the PBVR render produced no image")
    return image


STANDARD_VIEW = "Standard"


def set_view_transform(scene=None, name: str = STANDARD_VIEW) -> None:
    """The scene's view transform ``name`` with no look, exposure 0 and gamma 1: with Standard,
    the pixels Blender shows and saves are the sRGB encoding of the linear render."""
    vs = (scene or bpy.context.scene).view_settings
    try:
        vs.view_transform = name
    except TypeError:
        names = [i.identifier for i in vs.bl_rna.properties["view_transform"].enum_items]
        raise PBVRError(f"unknown view transform {name!r}; this display offers {', '.join(names)}") from None
    vs.look, vs.exposure, vs.gamma = "None", 0.0, 1.0


def save_png_viewed(path: str, rgba, scene=None) -> None:
    """Write premultiplied linear RGBA (h, w, 4), rows top-down, as an 8-bit RGB PNG through the
    scene's view transform, as Blender saves a render (over black). Under Standard this is the
    core's :func:`.core.exr.write_png`, byte for byte (tested)."""
    import numpy as np

    scene = scene or bpy.context.scene
    h, w = rgba.shape[:2]
    img = bpy.data.images.new(".pbvr png", w, h, alpha=True, float_buffer=True)
    st = scene.render.image_settings
    old = (st.file_format, st.color_mode, st.color_depth)
    try:
        img.alpha_mode = "PREMUL"
        img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
        st.file_format, st.color_mode, st.color_depth = "PNG", "RGB", "8"
        img.save_render(abspath(path), scene=scene)
    finally:
        st.file_format, st.color_mode, st.color_depth = old
        bpy.data.images.remove(img)


def view_warning(scene=None) -> str | None:
    """One line when the view transform is not Standard (AgX, Filmic, ...), else None."""
    vs = (scene or bpy.context.scene).view_settings
    if vs.view_transform == STANDARD_VIEW and vs.look in ("None", ""):
        return None
    what = vs.view_transform if vs.view_transform != STANDARD_VIEW else f"look {vs.look}"
    return f"{what}: colors will not match the color map (use Standard)"


def legend_source(scene, obj=None):
    """What a legend shows, (TF, title, time label), for a volume (the first rendered one by
    default; None without one), and kept in ``STATE.legend_sources`` for the viewport's draw
    handler, which reads no file (addon/ui/viewport_legend.py)."""
    vols = [obj] if obj is not None else volumes(scene)
    if not vols:
        STATE.legend_sources.pop(scene.name, None)
        return None
    mesh, field, tf = volume_inputs(vols[0], scene.frame_current)
    t = mesh.time_values[mesh.step] if len(mesh.time_values) > 1 else None
    src = (tf, legend.field_title(field.name, field.component), legend.time_text(t))
    if obj is None:
        STATE.legend_sources[scene.name] = src
    return src


def legend_settings(scene) -> dict:
    """The scene's legend placement and size, as :func:`.core.legend.legend_layout` takes them."""
    st = scene.pbvr
    return {"position": st.legend_position.lower().replace("_", "-"), "size": st.legend_size}


def legend_for(scene, width: int, height: int, obj=None):
    """The colour legend (:class:`.core.legend.Legend`) of a volume's TF (the first rendered
    volume by default) for a ``width`` × ``height`` image with the scene's legend settings: field
    and component, range, ticks, and the data time for a series."""
    src = legend_source(scene, obj)
    if src is None:
        return None
    tf, title, time_label = src
    return legend.draw_legend(width, height, tf, title, time_label=time_label, **legend_settings(scene))


def check_legend(scene) -> None:
    """Before a render: the legend the scene asks for fits its image (scaled down if need be), or
    the render stops now with the reason (:class:`.core.legend.LegendError`), not after it ran."""
    if scene.pbvr.legend:
        r = scene.render
        pct = r.resolution_percentage / 100.0
        legend_for(scene, max(1, int(r.resolution_x * pct)), max(1, int(r.resolution_y * pct)))


def add_legend(scene, image) -> None:
    """Composite the legend into ``image.rgba`` when the scene asks for it (``scene.pbvr.legend``);
    the error and depth passes stay as rendered. ``image.meta['legend']`` records where it went."""
    if not scene.pbvr.legend:
        return
    lg = legend_for(scene, image.width, image.height)
    if lg is None:
        return
    legend.composite(image.rgba, lg)
    image.meta["legend"] = {"box": list(lg.box), "bar": list(lg.bar), "title": lg.title, "time": lg.time_label,
                            "ticks": [[v, t] for v, t, _ in lg.ticks]}


def export_exr(filepath: str, scene=None, png: str | None = None) -> EnsembleImage:
    """Write the scene's last PBVR render (rendering first if there is none) to OpenEXR."""
    scene = scene or bpy.context.scene
    image = STATE.result(scene.name) or render(scene)
    try:
        exr.write_exr(abspath(filepath), image)
        if png:
            exr.write_png(abspath(png), image.rgba)
    except OSError as exc:
        raise PBVRError(str(exc)) from None
    return image
