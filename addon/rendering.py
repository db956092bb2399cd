"""Rendering and output, for scripts and the command line: render a scene with the PBVR engine
(as F12 does) and get its image back, the colour legend, and OpenEXR/PNG export. Results and
errors come back through :data:`.render_state.STATE` (``bpy.ops.render.render`` returns neither)."""
from __future__ import annotations

import bpy

from .core.accumulation import EnsembleImage
from .core.errors import PBVRError
from .render_state import STATE
from .volumes import abspath, volume_inputs, volumes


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


def legend_source(scene, obj=None):
    """What a legend shows, (TF, title, time label), for a volume (the first rendered one by
    default; None without one), and kept in ``STATE.legend_sources`` for the viewport's draw
    handler, which reads no file (addon/viewport_legend.py)."""
    from .core import legend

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
    from .core import legend

    src = legend_source(scene, obj)
    if src is None:
        return None
    tf, title, time_label = src
    return legend.draw_legend(width, height, tf, title, time_label=time_label, **legend_settings(scene))


def add_legend(scene, image) -> None:
    """Composite the legend into ``image.rgba`` when the scene asks for it (``scene.pbvr.legend``);
    the error and depth passes stay as rendered. ``image.meta['legend']`` records where it went."""
    if not scene.pbvr.legend:
        return
    from .core import legend

    lg = legend_for(scene, image.width, image.height)
    if lg is None:
        return
    legend.composite(image.rgba, lg)
    image.meta["legend"] = {"box": list(lg.box), "bar": list(lg.bar), "title": lg.title, "time": lg.time_label,
                            "ticks": [[v, t] for v, t, _ in lg.ticks]}


def export_exr(filepath: str, scene=None, png: str | None = None) -> EnsembleImage:
    """Write the scene's last PBVR render (rendering first if there is none) to OpenEXR."""
    from .core import exr

    scene = scene or bpy.context.scene
    image = STATE.result(scene.name) or render(scene)
    try:
        exr.write_exr(abspath(filepath), image)
        if png:
            exr.write_png(abspath(png), image.rgba)
    except OSError as exc:
        raise PBVRError(str(exc)) from None
    return image
