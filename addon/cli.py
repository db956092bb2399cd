"""Command line: ``python -m pbvr render|reference|demo|info ...``.

``render`` builds the same Blender scene the UI would (a volume object, a camera, the PBVR
render settings) in the ``bpy`` module, renders it with the PBVR engine and writes the EXR;
``reference`` runs the exact renderer of the numerical core (no Blender). Both print, as their last
line, one JSON object with the run's numbers. Every user error is one line ``pbvr: error: ...``
and exit code 2; inputs are checked before Blender is even imported.

On a terminal, long work (particle generation, the repetitions, the reference) shows a progress bar
on stderr (:mod:`.core.terminal`); with stderr not a terminal, or ``--quiet``, nothing is drawn.
The ``EGL Error`` lines that Mesa prints while Blender creates its GPU context are left out (they
are harmless: see :class:`.core.terminal.DriverLines`); ``--verbose`` keeps them and adds a line per
stage.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .core.errors import PBVRError, user_message

EXIT_USAGE = 2


class CLIError(PBVRError):
    """A bad command line (a PBVRError, reported like the core's)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own prints the whole usage)
        raise CLIError(message)


def _add_output_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar and no notes on stderr (errors still print); the summary JSON stays")
    g.add_argument("-v", "--verbose", action="store_true",
                   help="a line per stage on stderr, and Blender's GPU driver lines (EGL) left in")


def _add_scene_options(p: argparse.ArgumentParser) -> None:
    _add_output_options(p)
    p.add_argument("input", help="volume mesh file (.vtu, .vtk, ... anything pyvista reads)")
    p.add_argument("--field", help="scalar field (default: the first array)")
    p.add_argument("--component", default=None,
                   help="magnitude (of a tensor: its Frobenius norm), a component index 0, 1, 2, ... (x, y, z "
                        "for 0, 1, 2), or for tensors von_mises, eigen_max, eigen_mid, eigen_min")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tf", metavar="PRESET.json", help="ParaView colour/opacity preset (rescaled to the range)")
    g.add_argument("--colormap", default="viridis",
                   help="any of matplotlib's colour maps by name, e.g. plasma, twilight_shifted, viridis_r "
                        "(default viridis)")
    o = p.add_mutually_exclusive_group()
    o.add_argument("--opacity", type=float, help="constant opacity per unit length")
    o.add_argument("--opacity-points", metavar="s0,a0,s1,a1,...",
                   help="opacity curve knots: scalar value, opacity (data units)")
    p.add_argument("--opacity-field", metavar="NAME",
                   help="colour by --field, opacity by this field (ParaView's separate opacity array): the "
                        "opacity curve spans its data range")
    p.add_argument("--opacity-component", default=None, help="component of --opacity-field (as --component)")
    p.add_argument("--opacity-expr", metavar="EXPR",
                   help="multivariate opacity over the --opacity-curve names, e.g. \"a*b\" or \"0.5*a+0.5*b\" "
                        "(+ - * / **, min, max; non-decreasing in each curve)")
    p.add_argument("--opacity-curve", action="append", default=[], metavar="NAME=FIELD:s0,a0,s1,a1,...",
                   help="a named opacity curve of a field (data units; FIELD[COMPONENT]), repeatable")
    p.add_argument("--range", nargs=2, type=float, metavar=("MIN", "MAX"), help="scalar range of the TF")
    p.add_argument("--range-mode", choices=("series", "step"), default="series",
                   help="time series without --range: the field's range over every step (default: the colours "
                        "of an animation hold still) or the rendered step's own")
    p.add_argument("--unit-length", type=float, help="opacity unit length (default: about one cell)")
    p.add_argument("--camera", metavar="CAMERA.json", help="camera description (default: frame the volume)")
    p.add_argument("--size", nargs=2, type=int, default=[256, 256], metavar=("W", "H"))
    p.add_argument("--step", type=int, help="time step index (PVD, Exodus, OpenFOAM, numbered series name_#.vtu)")
    p.add_argument("--time", type=float, help="time value: the nearest time step")
    p.add_argument("--block", help="block of a multi-block file ('/'-separated names)")
    p.add_argument("--nan-policy", choices=("error", "skip"), default="error",
                   help="non-finite field values: an error (default), or skip the cells touching them")
    p.add_argument("--shading", choices=("none", "lambert"), default="lambert",
                   help="Lambert shading by the field's gradient under a headlight (default), or none")
    p.add_argument("--out", required=True, metavar="OUT.exr")
    p.add_argument("--png", metavar="OUT.png", help="also write an 8-bit preview")
    c = p.add_argument_group("clipping: the volume is kept inside every plane and box (the mesh's coordinates)")
    c.add_argument("--clip-plane", action="append", nargs=6, type=float, default=[],
                   metavar=("PX", "PY", "PZ", "NX", "NY", "NZ"),
                   help="keep the side of the plane through P that the normal N points to; repeatable")
    c.add_argument("--clip-box", action="append", nargs=6, type=float, default=[],
                   metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                   help="keep the inside of this axis-aligned box; repeatable")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pbvr", description="Particle-based volume rendering of unstructured meshes")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("render", help="render with the PBVR engine (Blender, GPU module)")
    _add_scene_options(r)
    r.add_argument("--lr", type=int, default=32, help="repetition level Lr")
    r.add_argument("--ls", type=int, default=2, help="subpixel level Ls")
    r.add_argument("--radius", type=float, default=0.0, help="particle radius (default: half a subpixel)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--sampling", choices=("independent", "stratified"), default="independent",
                   help="stratified: repetitions in groups of --strata drawn as a Latin hypercube, each still "
                        "exact, the error from the spread between groups (streaming path only; it lowers the "
                        "error of I-PBR's ray events, and of particles only where they are large against their "
                        "cells' blocks)")
    r.add_argument("--strata", type=int, default=16, help="repetitions per stratified group G (1..256)")
    r.add_argument("--device", choices=("auto", "gpu", "cpu"), default=None,
                   help="streaming path: the GPU's kernels, the CPU engine (numba), or auto: the CPU engine where "
                        "the GPU is a software rasteriser such as llvmpipe (default: PBVR_DEVICE, else gpu)")
    r.add_argument("--max-particles", type=int, default=0,
                   help="budget of expected particles (streaming: candidates) per frame, checked before any work "
                        "(default: streaming 2e9 candidates, a time bound; stored: tied to free memory)")
    r.add_argument("--path", choices=("auto", "streaming", "stored"), default="auto",
                   help="streaming (particles made and drawn on the GPU, tetrahedra), stored particles, or "
                        "auto: streaming where the mesh allows it; the summary's 'path' says which ran")
    r.add_argument("--method", choices=("opbr", "ipbr", "hybrid"), default="opbr",
                   help="streaming path: object-space particles (opbr, the default), image-space exact ray "
                        "events per tetrahedron (ipbr), or per cell the cheaper (hybrid: faster where cells are "
                        "optically thick, O-PBR elsewhere; bench/results/methods.md)")
    r.add_argument("--target-error", type=float, default=0.0,
                   help="add repetitions until the RMS standard error is at most this")
    r.add_argument("--max-repetitions", type=int, default=1024, help="cap for --target-error")
    r.add_argument("--denoise", action="store_true",
                   help="denoise in Blender's compositor (Denoise node, OpenImageDenoise, with the Denoising "
                        "Albedo and Normal passes; alpha by a second node): R G B A are then the denoised image (biased: it can smear "
                        "thin structures and sharp TF steps), raw.R/G/B/A the render as without --denoise, "
                        "albedo.* and normal.* the passes; --png shows the denoised image")
    from . import distributed

    distributed.add_render_options(r)  # --first-repetition/--repetitions/--stats/--dask/--frames/--chunk
    from . import partitioned

    partitioned.add_render_options(r)  # --pieces-per-task (.pvtu/.vtm inputs, issue 14 §3)
    from . import cycles_cli

    cycles_cli.add_render_options(r)  # --renderer cycles, --samples, --look, --pixel-filter (issue 13)
    g = r.add_argument_group("surfaces and lines, drawn in the same passes (stochastic transparency)")
    g.add_argument("--surface", action="append", default=[], metavar="FILE",
                   help="a surface mesh file (anything pyvista reads), in the volume's coordinates; repeatable")
    g.add_argument("--surface-opacity", type=float, default=1.0, metavar="A")
    g.add_argument("--surface-color", nargs=3, type=float, default=[0.8, 0.8, 0.8], metavar=("R", "G", "B"),
                   help="scene-linear RGB, as Blender's colour fields hold (0.8 shows as 231 of 255)")
    g.add_argument("--boundary", type=float, metavar="A", help="the volume's external faces at opacity A")
    g.add_argument("--isosurface", metavar="VALUE[,VALUE]", help="isosurfaces of the field (TF colours)")
    g.add_argument("--streamlines", action="store_true", help="streamlines of a vector field")
    g.add_argument("--seeds", type=int, default=100, help="seed count for streamlines (random cell centres)")
    g.add_argument("--vector", help="vector field for --streamlines (default: the first 3-component one)")
    g.add_argument("--hyperstreamlines", metavar="TENSOR", help="hyperstreamlines of a symmetric tensor field")
    g.add_argument("--eigen", choices=("major", "medium", "minor"), default="major")
    g.add_argument("--line-width", type=float, default=2.0, help="line width in pixels")
    g.add_argument("--line-opacity", type=float, default=1.0)
    r.add_argument("--view-transform", default="Standard", metavar="NAME",
                   help="the Blender scene's view transform (default Standard: the PNG shows the colour map's "
                        "colours as matplotlib draws them; AgX, Filmic, ... change them, and the PNG is then "
                        "written through it); the EXR stays scene-linear")
    lg = r.add_argument_group("colour legend, composited into the image")
    lg.add_argument("--legend", action="store_true", help="draw a scalar bar (field, range, ticks, data time)")
    lg.add_argument("--legend-position", choices=("top-left", "top-right", "bottom-left", "bottom-right"),
                    default="top-right")
    lg.add_argument("--legend-size", type=float, default=0.4, metavar="F",
                    help="bar height as a fraction of the image height (default 0.4)")
    f = sub.add_parser("reference", help="exact emission-absorption reference (no Blender)")
    _add_scene_options(f)
    d = sub.add_parser("demo", help="render the bundled demo to out/demo.exr and out/demo.png")
    _add_output_options(d)
    d.add_argument("--out-dir", default="out")
    d.add_argument("--size", nargs=2, type=int, default=[512, 512], metavar=("W", "H"))
    distributed.add_merge_parser(sub, _add_output_options)
    i = sub.add_parser("info", help="list a mesh's cells and fields")
    _add_output_options(i)
    i.add_argument("input")
    return parser


# -- terminal output ----------------------------------------------------------------------------
PROGRESS = None  # the run's core.terminal.Progress (set by main; None: draw nothing)


def note(args, text: str) -> None:
    """A line on stderr with --verbose only."""
    if getattr(args, "verbose", False):
        print(f"pbvr: {text}", file=sys.stderr, flush=True)


def _progress(label: str):
    """A progress callback (fraction 0..1) drawing the bar under ``label``, or None."""
    if PROGRESS is None or not PROGRESS.enabled:
        return None
    return lambda f: PROGRESS.update(f, label)


# -- shared set-up (no bpy) ---------------------------------------------------------------------
def _parse_points(text: str) -> list[tuple[float, float]]:
    try:
        vals = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise CLIError(f"--opacity-points must be numbers s0,a0,s1,a1,...: {text!r}") from None
    if len(vals) < 2 or len(vals) % 2:
        raise CLIError("--opacity-points needs pairs s,a (an even count of numbers)")
    return list(zip(vals[0::2], vals[1::2]))


def tf_of_args(args, lo: float, hi: float, ul: float) -> TransferFunction:
    """The transfer function of a render command line over [lo, hi]: ``--tf`` (a ParaView preset) or
    ``--colormap`` with ``--opacity``/``--opacity-points``, per ``ul`` (its unit length)."""
    from .core.transfer_function import TransferFunction

    if args.tf:
        return TransferFunction.load_paraview(args.tf, unit_length=ul, scalar_range=(lo, hi))
    points = _parse_points(args.opacity_points) if args.opacity_points else None
    if args.opacity is not None and not 0.0 <= args.opacity <= 1.0:
        raise CLIError(f"--opacity must be in [0, 1], not {args.opacity}")
    return TransferFunction.from_colormap(args.colormap, (lo, hi), opacity_points=points, opacity=args.opacity,
                                          unit_length=ul)


def prepare(args):
    """Mesh, field, transfer function and camera from the arguments, all validated."""
    from .core import camera as cam_mod
    from .core.mesh import read_mesh
    from .core.transfer_function import TransferFunction, check_range, data_range

    w, h = args.size
    if w < 1 or h < 1 or w > 16384 or h > 16384:
        raise CLIError(f"--size must be between 1 and 16384, not {w} {h}")
    _check_output(args.out)
    if args.png:
        _check_output(args.png)
    from .core.validation import mesh_report

    if args.step is not None and args.time is not None:
        raise CLIError("give --step or --time, not both")
    from .core.clipping import parse_cli

    args.clip = parse_cli(args.clip_plane, args.clip_box)  # validated before anything is read
    t0 = time.perf_counter()
    mesh = read_mesh(args.input, step=args.step, time=args.time, block=args.block)
    note(args, f"read {args.input}: {mesh.n_cells:,} cells, {len(mesh.points):,} points "
               f"({time.perf_counter() - t0:.2f} s)")
    field = mesh.scalar_field(args.field or mesh.default_field(), args.component)
    args.report = mesh_report(mesh, field, args.nan_policy)
    if args.range:
        lo, hi = check_range(args.range)
    elif args.range_mode == "series" and len(mesh.time_values) > 1:
        from .core.series import series_range

        lo, hi = data_range(*series_range(args.input, field.name, field.component or args.component, args.block))
        note(args, f"range over all {len(mesh.time_values)} steps: {lo:.6g} .. {hi:.6g}")
    else:
        lo, hi = data_range(*field.range)  # a constant field v renders over [v − d, v + d]
    ul = args.unit_length if args.unit_length is not None else mesh.default_unit_length()
    if not ul > 0:
        raise CLIError(f"--unit-length must be positive, not {ul}")
    tf = tf_of_args(args, lo, hi, ul)
    if args.opacity_field or args.opacity_expr or args.opacity_curve:
        from .core import opacity

        tf = opacity.build(tf, mesh, args.opacity_field or "", args.opacity_component or "",
                           args.opacity_expr or "", args.opacity_curve, color_field=field)
    if args.camera:
        cam = cam_mod.Camera.load(args.camera, w, h)
    else:
        cam = cam_mod.frame_bounds(mesh.bounds, w, h)
    return mesh, field, tf, cam


def _check_output(path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise CLIError(f"{path}: the output folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise CLIError(f"{path}: the output folder {folder} is not writable")
    if os.path.isdir(path):
        raise CLIError(f"{path}: is a directory")


# -- commands -----------------------------------------------------------------------------------
def cmd_render(args) -> dict:
    from .core import camera as cam_mod
    from .core import sampling

    from . import distributed
    from .core import partition

    if partition.is_partitioned(args.input, args.pieces):  # .pvtu (.vtm with --pieces): piece by piece
        from . import partitioned

        if getattr(args, "denoise", False):
            raise CLIError("--denoise cannot be used with a partitioned file (.pvtu/.vtm) yet")

        return partitioned.cmd_render(args)
    if args.renderer == "cycles":
        from . import cycles_cli

        return cycles_cli.cmd_render_cycles(args)
    if args.dask and args.denoise:
        raise CLIError("--denoise cannot be used with --dask: the merged parts are not denoised (yet)")
    if args.dask:
        return distributed.cmd_render_dask(args)
    part = distributed.check_part_args(args)  # --repetitions N sets args.lr
    if args.denoise and (part or args.stats):
        raise CLIError("--denoise cannot be used with a part or --stats: denoised parts do not merge (denoise "
                       "the merged image instead)")
    if args.lr < 1 or args.ls < 1 or args.ls > 8:
        raise CLIError("--lr must be ≥ 1 and --ls in 1..8")
    from .core import streaming

    mesh, field, tf, cam = prepare(args)
    why = streaming.supported(mesh)
    if why is None:
        try:  # opacity from other fields (core/opacity.py): the GPU sampler takes one opacity field
            streaming.opacity_field_of(mesh, field, tf)
        except streaming.StreamingUnsupported as exc:
            why = str(exc)
    if args.path == "streaming" and why:
        raise CLIError(f"--path streaming: {why}")
    stored = args.path == "stored" or (args.path == "auto" and why is not None)
    if stored:
        radius = args.radius or cam_mod.quantize_radius(cam_mod.auto_radius(cam, mesh.bounds, args.ls))
        sampler = sampling.ParticleSampler(mesh, field, tf, radius)
        budget = args.max_particles or sampling.default_particle_budget()
        sampler.check_budget(args.lr, budget)  # before Blender, before any particle is allocated
        del sampler
    else:  # the engine checks the candidate budget before any GPU work
        radius, budget = args.radius, args.max_particles

    from .core.terminal import DriverLines

    t0 = time.perf_counter()
    with DriverLines(keep=args.verbose) as driver:  # Mesa's EGL lines at GPU start-up
        image = _render_in_blender(args, mesh, field, tf, cam, radius, budget)
    note(args, f"rendered in Blender ({time.perf_counter() - t0:.2f} s; {driver.dropped} EGL driver lines left out)")
    if PROGRESS is not None:
        PROGRESS.finish()
    from .core import exr

    out = image
    if args.denoise:  # R G B A denoised; the raw Combined and the passes beside them
        import dataclasses

        out = dataclasses.replace(image, rgba=image.meta.pop("denoised_rgba"))
        out.meta["denoised"] = "R G B A: the Denoise nodes' output (colour with albedo and normal, alpha alone); raw.*: the render itself"
    exr.write_exr(args.out, out, stats=args.stats or part, extra=denoise_channels(image) if args.denoise else None)
    if args.png and getattr(args, "view_transform", "Standard") != "Standard":  # through Blender's colour management
        from .rendering import save_png_viewed

        save_png_viewed(args.png, out.rgba)
    elif args.png:
        exr.write_png(args.png, out.rgba)
    m = image.meta
    note(args, f"{m['path']} path, {m['repetition_level']} repetitions, RMS error {m['rms_error']:.4g}, "
               f"wrote {args.out}")
    return {"command": "render", "input": os.path.abspath(args.input), "out": os.path.abspath(args.out),
            "png": os.path.abspath(args.png) if args.png else None,
            "particles": m["particles"], "generate_s": round(m["generate_s"], 4),
            "render_s": round(m["render_s"], 4), "lr": m["repetition_level"], "ls": m["subpixel_level"],
            "radius": m["particle_radius"], "width": image.width, "height": image.height,
            "path": m["path"], "path_reason": m["path_reason"], "candidates": m.get("candidates"),
            "per_repetition_s": round(m["per_repetition_s"], 6), "rms_error": m["rms_error"],
            "target_error": args.target_error or None, "reached_target": m["reached_target"],
            "seed": args.seed, "sampling": m.get("sampling"), "strata": m.get("strata"),
            "first_repetition": args.first_repetition, "field": field.name, "alpha_mean": float(image.rgba[..., 3].mean()),
            "mesh": args.report.as_dict(), "step": mesh.step, "time_steps": len(mesh.time_values),
            "surfaces": m.get("surfaces", 0), "triangles": m.get("triangles", 0),
            "lines": m.get("lines", 0), "legend": m.get("legend"), "clip_planes": len(args.clip),
            "clipped_cells": m.get("clipped_cells"), "denoised": bool(args.denoise),
            "method": m.get("method", "opbr"), "device": m.get("device"), "device_reason": m.get("device_reason")}


def denoise_channels(image) -> dict:
    """The EXR channels a --denoise render adds: raw.R/G/B/A (the Combined pass as rendered) and
    the denoiser's passes albedo.R/G/B and normal.X/Y/Z (addon/denoise.py)."""
    ch = {f"raw.{c}": image.rgba[..., i] for i, c in enumerate("RGBA")}
    ch.update({f"albedo.{c}": image.features["albedo"][..., i] for i, c in enumerate("RGB")})
    ch.update({f"normal.{c}": image.features["normal"][..., i] for i, c in enumerate("XYZ")})
    return ch


def scene_of_args(args, mesh, field, tf, cam):
    """A fresh Blender scene with the arguments' volume (recentred), camera and clip objects."""
    import bpy

    from .. import register
    from . import api

    # The factory start-up file, empty; not read_factory_settings, which resets the preferences
    # too: in a Blender with the extension installed that disables it, and Blender then removes
    # the extension's wheels from the user's folder.
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    register()
    scene = bpy.context.scene
    api.import_volume(args.input, field=field.name, component=field.component or None, tf=tf,
                      unit_length=tf.unit_length, recenter=True, nan_policy=args.nan_policy,
                      block=args.block, step=mesh.step if mesh.time_values else None)
    if getattr(tf, "opacity", None) is not None:
        from .opacity_settings import set_opacity

        set_opacity(api.volumes(scene)[0], args.opacity_field or "", args.opacity_component or "",
                    args.opacity_expr or "", args.opacity_curve)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    add_clipping(args, scene, mesh.center)
    api.set_view_transform(scene, getattr(args, "view_transform", "Standard"))
    return scene


def _render_in_blender(args, mesh, field, tf, cam, radius, budget):
    """The Blender scene of the arguments, rendered with the PBVR engine: the EnsembleImage."""
    from . import api

    scene = scene_of_args(args, mesh, field, tf, cam)
    add_geometry(args, api.volumes(scene)[0], mesh, field)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.particle_radius = args.lr, args.ls, radius
    s.seed, s.shading, s.max_particles = args.seed, args.shading.upper(), budget
    if getattr(args, "sampling", "independent") == "stratified":
        if not 1 <= args.strata <= 256:
            raise CLIError(f"--strata must be in 1..256, not {args.strata}")
        if args.path == "stored":
            raise CLIError("--sampling stratified runs on the streaming path only (not with --path stored)")
        s.sampling, s.strata = "STRATIFIED", args.strata
    s.first_repetition = getattr(args, "first_repetition", 0)
    if getattr(args, "device", None):
        os.environ["PBVR_DEVICE"] = args.device  # read by cpu_device.requested() when the frame renders
    s.render_path = args.path.upper()
    s.method = getattr(args, "method", "opbr").upper()
    s.target_error, s.max_repetitions = args.target_error, args.max_repetitions
    if args.legend and not 0.05 <= args.legend_size <= 1.0:
        raise CLIError(f"--legend-size must be in [0.05, 1], not {args.legend_size}")
    s.legend, s.legend_size = args.legend, args.legend_size
    s.legend_position = args.legend_position.upper().replace("-", "_")
    if getattr(args, "denoise", False):  # the passes and the compositor's Denoise node
        from . import denoise

        scene.render.engine = "PBVR"
        s.denoise = True
        denoise.setup_compositor(scene, force=True)  # again, so that a failure is reported here
    bar = _progress("render")
    labels = {"particles": "particles"}  # the engine's status lines -> the bar's label

    def hook(fraction, status):
        if bar is not None and fraction is not None:
            bar(fraction)
        elif status and PROGRESS is not None:
            PROGRESS.label = labels.get(status.split(" ", 1)[0], "render")

    api.STATE.progress_hook = hook
    try:
        image = api.render(scene)
        if s.denoise:
            from . import denoise

            image.meta["denoised_rgba"] = denoise.denoised_rgba(scene)  # the composited Render Result
        return image
    finally:
        api.STATE.progress_hook = None


def add_clipping(args, scene, center) -> None:
    """The --clip-plane/--clip-box values as the scene's clip objects (Empties, as the Clipping
    panel makes them), moved from the mesh's coordinates to the recentred scene's (− ``center``)."""
    from . import clip_objects

    c = np.asarray(center, dtype=np.float64)
    for v in getattr(args, "clip_plane", None) or []:
        clip_objects.add_clip_plane(np.asarray(v[:3]) - c, v[3:6], scene)
    for v in getattr(args, "clip_box", None) or []:
        clip_objects.add_clip_box(np.array([v[0], v[2], v[4]]) - c, np.array([v[1], v[3], v[5]]) - c, scene)


def add_geometry(args, vol, mesh, field) -> None:
    """The --surface/--boundary/--isosurface/--streamlines/--hyperstreamlines objects, made with the
    same functions as the operators (children of the volume, in its local coordinates)."""
    from . import surfaces
    from .core import geometry

    for a in [args.surface_opacity, args.line_opacity] + ([args.boundary] if args.boundary is not None else []):
        if not 0.0 <= a <= 1.0:
            raise CLIError(f"opacities must be in [0, 1], not {a}")
    for path in args.surface:
        if not os.path.exists(path):
            raise CLIError(f"{path}: no such surface file")
        try:
            tm = geometry.surface_from_file(path)
        except PBVRError as exc:
            raise CLIError(f"{path}: cannot read surface ({exc})") from None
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


def cmd_reference(args) -> dict:
    from .core import exr
    from .core.reference import render_reference

    mesh, field, tf, cam = prepare(args)
    t0 = time.perf_counter()
    image = render_reference(mesh, field, tf, cam, shading=args.shading, progress=_progress("reference"),
                             clip=args.clip if len(args.clip) else None)
    if PROGRESS is not None:
        PROGRESS.finish()
    dt = time.perf_counter() - t0
    note(args, f"reference in {dt:.2f} s")
    image.meta.setdefault("renderer", "reference")
    image.meta["render_s"] = dt
    exr.write_exr(args.out, image)
    if args.png:
        exr.write_png(args.png, image.rgba)
    return {"command": "reference", "input": os.path.abspath(args.input), "out": os.path.abspath(args.out),
            "render_s": round(dt, 4), "width": image.width, "height": image.height, "field": field.name,
            "shading": args.shading, "alpha_mean": float(image.rgba[..., 3].mean()), "mesh": args.report.as_dict(),
            "clip_planes": len(args.clip), "clipped_cells": image.meta.get("clipped_cells")}


def demo_path() -> str:
    return os.path.join(os.path.dirname(os.path.dirname(os.path.realpath(__file__))), "assets", "demo.vtu")


def demo_camera_json(out_dir: str) -> str:
    path = os.path.join(out_dir, "demo_camera.json")
    with open(path, "w") as f:
        json.dump({"type": "persp", "position": [3.4, -4.2, 2.4], "target": [0.0, 0.0, 0.0],
                   "up": [0.0, 0.0, 1.0], "fov_deg": 32.0}, f)
    return path


def cmd_demo(args) -> dict:
    os.makedirs(args.out_dir, exist_ok=True)
    argv = ["render", demo_path(), "--field", "density", "--colormap", "plasma",
            "--opacity-points", "0.05,0,0.4,0.35,1.2,0.8", "--unit-length", "0.1",
            "--camera", demo_camera_json(args.out_dir), "--size", str(args.size[0]), str(args.size[1]),
            "--lr", "64", "--ls", "2", "--out", os.path.join(args.out_dir, "demo.exr"),
            "--png", os.path.join(args.out_dir, "demo.png")]
    argv += ["--quiet"] if args.quiet else ["--verbose"] if args.verbose else []
    return cmd_render(build_parser().parse_args(argv))


def cmd_info(args) -> dict:
    from .core.cells import supported_type_names
    from .core.mesh import read_mesh

    mesh = read_mesh(args.input)
    b = mesh.bounds
    # cells as the file has them; polyhedra and prisms also under "decomposed" (split into
    # tetrahedra about their centroids when read, their centroids added to the points)
    return {"command": "info", "input": os.path.abspath(args.input), "points": len(mesh.points),
            "cells": mesh.cell_counts(), "decomposed": mesh.decomposed,
            "supported_cell_types": supported_type_names(),
            "ignored_cells": mesh.ignored_cells, "bounds": b.tolist(),
            "point_fields": {k: list(np.shape(v)[1:]) for k, v in mesh.point_data.items()},
            "cell_fields": {k: list(np.shape(v)[1:]) for k, v in mesh.cell_data.items()}}


def cmd_merge(args) -> dict:
    from .distributed import cmd_merge

    return cmd_merge(args)


COMMANDS = {"render": cmd_render, "reference": cmd_reference, "demo": cmd_demo, "info": cmd_info,
            "merge": cmd_merge}


def main(argv: list[str] | None = None) -> int:
    global PROGRESS
    from .core.terminal import Progress

    try:
        args = build_parser().parse_args(argv)
        PROGRESS = Progress(enabled=False if args.quiet else None)  # draws only on a terminal
        summary = COMMANDS[args.command](args)
    except Exception as exc:  # a user error (core/errors.py) is one line and exit 2; a bug a traceback
        if PROGRESS is not None:
            PROGRESS.finish()  # the error goes on a line of its own
        msg = user_message(exc, first_line=True)
        if msg is None:
            raise
        print(f"pbvr: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pbvr: error: interrupted", file=sys.stderr)
        return 130
    finally:
        if PROGRESS is not None:
            PROGRESS.finish()
    sys.stdout.flush()
    print(json.dumps(summary))
    sys.stdout.flush()
    return 0
