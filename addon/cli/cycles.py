"""`python -m pbvr render ... --renderer cycles`: path-traced PBVR in Cycles (addon/render/cycles.py).

The options are added to the render parser without importing bpy; the render itself runs the
same scene set-up as the PBVR engine's (the volume recentred, the camera, clip objects), then
:func:`addon.render.cycles.setup` and a Cycles render (CPU), and writes the project's EXR/PNG."""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

from .common import CLIError, note, prepare, progress
from ..core import exr
from ..core.accumulation import EnsembleImage
from ..core.terminal import DriverLines


def add_render_options(r: argparse.ArgumentParser) -> None:
    g = r.add_argument_group("Cycles: path-traced PBVR (--renderer cycles)")
    g.add_argument("--renderer", choices=("pbvr", "cycles"), default="pbvr",
                   help="the PBVR engine (default) or Cycles on the CPU: Lr repetitions' particles in one point "
                        "cloud, each opaque with weight 1/Lr per path")
    g.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel (default 16)")
    g.add_argument("--look", choices=("emission", "diffuse"), default="emission",
                   help="emission: the TF color emitted (the PBVR engine's look, with --shading); diffuse: the TF "
                        "color as albedo under a sun from the camera's upper left (lit, shadowed)")
    g.add_argument("--pixel-filter", choices=("box", "center"), default="box",
                   help="box: Cycles' one-pixel box filter (the limit of the engine's Ls box filter); center: "
                        "pixel-center rays (the engine at --ls 1, the reference)")


def _check(args) -> None:
    if args.samples < 1:
        raise CLIError(f"--samples must be ≥ 1, not {args.samples}")
    if args.lr < 1:
        raise CLIError(f"--lr must be ≥ 1, not {args.lr}")
    unsupported = [name for name, on in (
        ("--dask", args.dask), ("--target-error", args.target_error), ("--legend", args.legend),
        ("--stats", getattr(args, "stats", False)), ("--first-repetition", getattr(args, "first_repetition", 0)),
        ("--repetitions", getattr(args, "repetitions", None)), ("--frames", getattr(args, "frames", None)),
        ("--surface", args.surface), ("--boundary", args.boundary is not None), ("--isosurface", args.isosurface),
        ("--streamlines", args.streamlines), ("--hyperstreamlines", args.hyperstreamlines),
        ("--denoise", getattr(args, "denoise", False))) if on]
    if unsupported:
        raise CLIError(f"--renderer cycles does not take {', '.join(unsupported)} (yet)")


class _Stdout:
    """fd 1 to a temporary file around Blender's render (its 'Saved: ...' lines), so stdout holds
    only the summary; the text goes to stderr with --verbose."""

    def __init__(self, verbose: bool):
        self.verbose = verbose

    def __enter__(self):
        sys.stdout.flush()
        self._tmp = tempfile.TemporaryFile(prefix="pbvr-stdout-")
        self._saved = os.dup(1)
        os.dup2(self._tmp.fileno(), 1)
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        self._tmp.seek(0)
        text = self._tmp.read().decode(errors="replace")
        self._tmp.close()
        if self.verbose and text:
            sys.stderr.write(text)
        return False


def cmd_render_cycles(args) -> dict:
    _check(args)
    mesh, field, tf, cam = prepare(args)
    t0 = time.perf_counter()
    with DriverLines(keep=args.verbose), _Stdout(args.verbose):
        rgba, report, render_s = _render(args, mesh, field, tf, cam)
    note(args, f"Cycles: {report['particles']:,} particles, {report['transparent_bounces']} transparent bounces, "
                   f"{args.samples} samples ({time.perf_counter() - t0:.2f} s)")
    for w in report["warnings"]:
        print(f"pbvr: warning: {w}", file=sys.stderr)
    h, w = rgba.shape[:2]
    meta = {"renderer": "cycles", "repetition_level": report["lr"], "samples": args.samples,
            "particle_radius": report["radius"], "particles": report["particles"], "seed": args.seed,
            "transparent_bounces": report["transparent_bounces"], "look": report["look"],
            "shading": report["shading"], "pixel_filter": args.pixel_filter,
            "truncation_bias_bound": report["truncation_bias_bound"],
            "error": "not estimated: one particle set (render other seeds)"}
    image = EnsembleImage(rgba=rgba, error=np.full((h, w, 4), np.nan, np.float32),
                          depth=np.full((h, w), np.inf, np.float32), meta=meta)
    exr.write_exr(args.out, image)
    if args.png:
        exr.write_png(args.png, rgba)
    return {"command": "render", "renderer": "cycles", "input": os.path.abspath(args.input),
            "out": os.path.abspath(args.out), "png": os.path.abspath(args.png) if args.png else None,
            "lr": report["lr"], "samples": args.samples, "seed": args.seed, "look": report["look"],
            "shading": report["shading"], "pixel_filter": args.pixel_filter, "particles": report["particles"],
            "radius": report["radius"], "transparent_bounces": report["transparent_bounces"],
            "bounces_needed": report["bounces_needed"], "max_expected_crossings": report["max_expected_crossings"],
            "truncation_bias_bound": report["truncation_bias_bound"], "pointcloud_bytes": report["pointcloud_bytes"],
            "warnings": report["warnings"], "generate_s": round(report["generate_s"], 4),
            "render_s": round(render_s, 4), "width": w, "height": h, "field": field.name,
            "alpha_mean": float(rgba[..., 3].mean()), "mesh": args.report.as_dict(), "step": mesh.step,
            "clip_planes": len(getattr(args, "clip", None) or [])}


def _render(args, mesh, field, tf, cam):
    import bpy

    from . import render as cli_render
    from ..render import cycles

    # --clip-plane/--clip-box become clip objects there: the setup drops the particles outside
    scene = cli_render.scene_of_args(args, mesh, field, tf, cam)
    s = scene.pbvr
    s.particle_radius, s.seed, s.max_particles = args.radius, args.seed, args.max_particles
    if args.look == "diffuse":
        _add_sun(scene, cam)
    scene.cycles.device = "CPU"
    report = cycles.setup(scene, lr=args.lr, samples=args.samples, seed=args.seed, look=args.look.upper(),
                          shading=args.shading.upper(), pixel_filter=args.pixel_filter,
                          film_transparent=True, progress=progress("particles"))
    rgba, dt = cycles.render(scene)
    return rgba, report, dt


def _add_sun(scene, cam) -> None:
    """A sun from the camera's upper left, 35° off the view direction (shadows fall down-right)."""
    import bpy
    from mathutils import Vector

    d = np.asarray(cam.forward) * np.cos(np.radians(35)) + \
        (np.asarray(cam.right) - np.asarray(cam.true_up)) / np.sqrt(2) * np.sin(np.radians(35))
    sun = bpy.data.objects.new("PBVR Sun", bpy.data.lights.new("PBVR Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = Vector((-d).tolist()).to_track_quat("Z", "Y")  # the light travels along d
    scene.collection.objects.link(sun)
