"""``python -m pbvr render`` of one mesh in this process: the Blender scene the UI would make (a
volume object, its camera, clip objects, surfaces and lines, the PBVR render settings), rendered
with the PBVR engine and written to the EXR. :mod:`.cli` sends partitioned inputs, Cycles and Dask
elsewhere and the rest here; a Dask worker renders its part here too (:mod:`.distributed`).
"""
from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from . import common
from ..scene import clip_objects, camera as scene_camera, surfaces, volumes
from ..render import denoise, rendering
from .. import registration
from ..core import camera as cam_mod
from ..core import exr, geometry, sampling, settings, streaming
from ..core.errors import PBVRError
from ..core.terminal import DriverLines
from ..scene.opacity_settings import set_opacity
from ..scene.render_state import STATE


def render_here(args, part: bool) -> dict:
    """``python -m pbvr render`` of one mesh file in this process (the PBVR engine in Blender), or a
    part of it (``part``: a range of repetitions, with the merge channels): the summary."""
    if args.denoise and (part or args.stats):
        raise common.CLIError("--denoise cannot be used with a part or --stats: denoised parts do not merge (denoise "
                       "the merged image instead)")
    common.check_settings(args)
    if getattr(args, "save_blend", None):
        common.check_output(args.save_blend)
    mesh, field, tf, cam = common.prepare(args)
    why = streaming.supported(mesh)
    if why is None:
        try:  # opacity from other fields (core/opacity.py): the GPU sampler takes one opacity field
            streaming.opacity_field_of(mesh, field, tf)
        except streaming.StreamingUnsupported as exc:
            why = str(exc)
    if args.path == "streaming" and why:
        raise common.CLIError(f"--path streaming: {why}")
    stored = args.path == "stored" or (args.path == "auto" and why is not None)
    if stored:
        radius = args.radius or cam_mod.quantize_radius(cam_mod.auto_radius(cam, mesh.bounds, args.ls))
        sampler = sampling.ParticleSampler(mesh, field, tf, radius)
        budget = args.max_particles or sampling.default_particle_budget()
        sampler.check_budget(args.lr, budget)  # before Blender, before any particle is allocated
        del sampler
    else:  # the engine checks the candidate budget before any GPU work
        radius, budget = args.radius, args.max_particles

    t0 = time.perf_counter()
    with DriverLines(keep=args.verbose) as driver:  # Mesa's EGL lines at GPU start-up
        image = _render_in_blender(args, mesh, field, tf, cam, radius, budget)
    common.note(args, f"rendered in Blender ({time.perf_counter() - t0:.2f} s; {driver.dropped} EGL driver lines left out)")
    common.finish_progress()

    out = image
    if args.denoise:  # R G B A denoised; the raw Combined and the passes beside them
        out = dataclasses.replace(image, rgba=image.meta.pop("denoised_rgba"))
        out.meta["denoised"] = "R G B A: the Denoise nodes' output (colour with albedo and normal, alpha alone); raw.*: the render itself"
    exr.write_exr(args.out, out, stats=args.stats or part, extra=denoise_channels(image) if args.denoise else None)
    if args.png and getattr(args, "view_transform", "Standard") != "Standard":  # through Blender's colour management
        rendering.save_png_viewed(args.png, out.rgba)
    elif args.png:
        exr.write_png(args.png, out.rgba)
    m = image.meta
    common.note(args, f"{m['path']} path, {m['repetition_level']} repetitions, RMS error {m['rms_error']:.4g}, "
               f"wrote {args.out}")
    return {"command": "render", "input": os.path.abspath(args.input), "out": os.path.abspath(args.out),
            "png": os.path.abspath(args.png) if args.png else None,
            "particles": m["particles"], "generate_s": round(m["generate_s"], 4),
            "render_s": round(m["render_s"], 4), "width": image.width, "height": image.height,
            "path": m["path"], "path_reason": m["path_reason"], "candidates": m.get("candidates"),
            "per_repetition_s": round(m["per_repetition_s"], 6), "rms_error": m["rms_error"],
            "reached_target": m["reached_target"], "field": field.name, "alpha_mean": float(image.rgba[..., 3].mean()),
            "mesh": args.report.as_dict(), "step": mesh.step, "time_steps": len(mesh.time_values),
            "surfaces": m.get("surfaces", 0), "triangles": m.get("triangles", 0),
            "lines": m.get("lines", 0), "legend": m.get("legend"), "clip_planes": len(args.clip),
            "clipped_cells": m.get("clipped_cells"), "device_reason": m.get("device_reason"),
            **settings.summary_of(m, common.options_of_args(args))}

def denoise_channels(image) -> dict:
    """The EXR channels a --denoise render adds: raw.R/G/B/A (the Combined pass as rendered) and
    the denoiser's passes albedo.R/G/B and normal.X/Y/Z (addon/render/denoise.py)."""
    ch = {f"raw.{c}": image.rgba[..., i] for i, c in enumerate("RGBA")}
    ch.update({f"albedo.{c}": image.features["albedo"][..., i] for i, c in enumerate("RGB")})
    ch.update({f"normal.{c}": image.features["normal"][..., i] for i, c in enumerate("XYZ")})
    return ch


def scene_of_args(args, mesh, field, tf, cam):
    """A fresh Blender scene with the arguments' volume (recentred), camera and clip objects."""
    import bpy

    # The factory start-up file, empty; not read_factory_settings, which resets the preferences
    # too: in a Blender with the extension installed that disables it, and Blender then removes
    # the extension's wheels from the user's folder.
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    registration.register()
    scene = bpy.context.scene
    volumes.import_volume(args.input, field=field.name, component=field.component or None, tf=tf,
                      unit_length=tf.unit_length, recenter=True, nan_policy=args.nan_policy,
                      block=args.block, step=mesh.step if mesh.time_values else None)
    if getattr(tf, "opacity", None) is not None:
        set_opacity(volumes.volumes(scene)[0], args.opacity_field or "", args.opacity_component or "",
                    args.opacity_expr or "", args.opacity_curve)
    scene_camera.set_scene_camera(scene, cam, offset=mesh.center)
    add_clipping(args, scene, mesh.center)
    rendering.set_view_transform(scene, getattr(args, "view_transform", "Standard"))
    return scene


def _render_in_blender(args, mesh, field, tf, cam, radius, budget):
    """The Blender scene of the arguments, rendered with the PBVR engine: the EnsembleImage."""
    scene = scene_of_args(args, mesh, field, tf, cam)
    add_geometry(args, volumes.volumes(scene)[0], mesh, field)
    s = scene.pbvr
    if getattr(args, "denoise", False):  # the passes and the compositor's Denoise node
        scene.render.engine = "PBVR"
    common.settings_to_scene(args, s, particle_radius=radius, max_particles=budget)  # core/settings.py
    if s.denoise:
        denoise.setup_compositor(scene, force=True)  # again, so that a failure is reported here
    if getattr(args, "save_blend", None):  # the scene as built, before it renders
        import bpy

        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.save_blend), copy=True)
    bar = common.progress("render")
    labels = {"particles": "particles"}  # the engine's status lines -> the bar's label

    def hook(fraction, status):
        if bar is not None and fraction is not None:
            bar(fraction)
        elif status and common.PROGRESS is not None:
            common.PROGRESS.label = labels.get(status.split(" ", 1)[0], "render")

    STATE.progress_hook = hook
    try:
        image = rendering.render(scene)
        if s.denoise:
            image.meta["denoised_rgba"] = denoise.denoised_rgba(scene)  # the composited Render Result
        return image
    finally:
        STATE.progress_hook = None


def add_clipping(args, scene, center) -> None:
    """The --clip-plane/--clip-box values as the scene's clip objects (Empties, as the Clipping
    panel makes them), moved from the mesh's coordinates to the recentred scene's (− ``center``)."""
    c = np.asarray(center, dtype=np.float64)
    for v in getattr(args, "clip_plane", None) or []:
        clip_objects.add_clip_plane(np.asarray(v[:3]) - c, v[3:6], scene)
    for v in getattr(args, "clip_box", None) or []:
        clip_objects.add_clip_box(np.array([v[0], v[2], v[4]]) - c, np.array([v[1], v[3], v[5]]) - c, scene)


def add_geometry(args, vol, mesh, field) -> None:
    """The --surface/--boundary/--isosurface/--streamlines/--hyperstreamlines objects, made with the
    same functions as the operators (children of the volume, in its local coordinates)."""
    for a in [args.surface_opacity, args.line_opacity] + ([args.boundary] if args.boundary is not None else []):
        if not 0.0 <= a <= 1.0:
            raise common.CLIError(f"opacities must be in [0, 1], not {a}")
    for path in args.surface:
        if not os.path.exists(path):
            raise common.CLIError(f"{path}: no such surface file")
        try:
            tm = geometry.surface_from_file(path)
        except PBVRError as exc:
            raise common.CLIError(f"{path}: cannot read surface ({exc})") from None
        colors = np.tile(np.asarray(list(args.surface_color) + [1.0], dtype=np.float32), (tm.n_vertices, 1))
        obj = surfaces.add_surface_object(vol, tm, os.path.basename(path), colors, args.surface_opacity)
        obj["pbvr_color"] = [float(c) for c in args.surface_color]
    if args.boundary is not None:
        surfaces.boundary_surface_object(vol, opacity=args.boundary)
    if args.isosurface:
        surfaces.isosurface_object(vol, surfaces.parse_values(args.isosurface), opacity=args.surface_opacity)
    if args.streamlines or args.hyperstreamlines:
        seeds = geometry.cell_seeds(mesh, args.seeds, seed=args.seed)
        if args.streamlines:
            surfaces.streamlines_object(vol, args.vector or "", seeds, line_width=args.line_width,
                                        opacity=args.line_opacity)
        if args.hyperstreamlines:
            surfaces.hyperstreamlines_object(vol, args.hyperstreamlines, seeds, args.eigen,
                                             line_width=args.line_width, opacity=args.line_opacity)
