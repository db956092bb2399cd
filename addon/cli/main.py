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
import copy
import json
import os
import sys
import time

import numpy as np

from . import blend, common
from . import cycles as cycles_cli, distributed, partitioned
from .common import EXIT_USAGE, CLIError, Parser, note, prepare  # noqa: F401  (cli.CLIError, cli.prepare)
from ..core import exr, partition
from ..core.cells import supported_type_names
from ..core.errors import PBVRError, user_message  # noqa: F401  (cli.PBVRError)
from ..core.mesh import read_mesh
from ..core.reference import render_reference
from ..core.terminal import Progress


def _add_output_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar and no notes on stderr (errors still print); the summary JSON stays")
    g.add_argument("-v", "--verbose", action="store_true",
                   help="a line per stage on stderr, and Blender's GPU driver lines (EGL) left in")


def _add_scene_options(p: argparse.ArgumentParser) -> None:
    _add_output_options(p)
    p.add_argument("input", help="volume mesh file (.vtu, .vtk, ... anything pyvista reads); for render also a "
                                 "saved scene (.blend), rendered with its own settings (--frames: scene frames)")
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
    p.add_argument("--azimuth", type=float, metavar="DEG",
                   help="camera about the volume's centre: degrees about +Z from +X (default: an oblique view)")
    p.add_argument("--elevation", type=float, metavar="DEG",
                   help="camera about the volume's centre: degrees above the XY plane (default: an oblique view)")
    p.add_argument("--zoom", type=float, metavar="F",
                   help="the volume F times larger than framed (the camera F times closer; default: 1)")
    p.add_argument("--size", nargs=2, type=int, default=[256, 256], metavar=("W", "H"),
                   help="image width and height in pixels")
    p.add_argument("--step", type=int, help="time step index (PVD, Exodus, OpenFOAM, numbered series name_#.vtu)")
    p.add_argument("--time", type=float, help="time value: the nearest time step")
    p.add_argument("--block", help="block of a multi-block file ('/'-separated names)")
    p.add_argument("--nan-policy", choices=("error", "skip"), default="error",
                   help="non-finite field values: an error (default), or skip the cells touching them")
    common.add_setting_options(p, "scene")  # --shading
    p.add_argument("--out", required=True, metavar="OUT.exr",
                   help="the image to write: float32 EXR, scene-linear, with the error and depth channels")
    p.add_argument("--png", metavar="OUT.png", help="also write an 8-bit preview")
    c = p.add_argument_group("clipping: the volume is kept inside every plane and box (the mesh's coordinates)")
    c.add_argument("--clip-plane", action="append", nargs=6, type=float, default=[],
                   metavar=("PX", "PY", "PZ", "NX", "NY", "NZ"),
                   help="keep the side of the plane through P that the normal N points to; repeatable")
    c.add_argument("--clip-box", action="append", nargs=6, type=float, default=[],
                   metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                   help="keep the inside of this axis-aligned box; repeatable")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="pbvr", description="Particle-based volume rendering of unstructured meshes")
    parser.add_argument("--version", action="version", version=f"pbvr {common.version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("render", help="render with the PBVR engine (Blender, GPU module)")
    _add_scene_options(r)
    common.add_setting_options(r)  # --lr, --ls, --radius, --seed, --sampling, ... (core/settings.py)
    distributed.add_render_options(r)  # --first-repetition/--repetitions/--stats/--dask/--frames/--chunk
    partitioned.add_render_options(r)  # --pieces-per-task (.pvtu/.vtm inputs)
    cycles_cli.add_render_options(r)  # --renderer cycles, --samples, --look, --pixel-filter
    g = r.add_argument_group("surfaces and lines, drawn in the same passes (stochastic transparency)")
    g.add_argument("--surface", action="append", default=[], metavar="FILE",
                   help="a surface mesh file (anything pyvista reads), in the volume's coordinates; repeatable")
    g.add_argument("--surface-opacity", type=float, default=1.0, metavar="A",
                   help="opacity of --surface meshes (below 1: stochastic transparency)")
    g.add_argument("--surface-color", nargs=3, type=float, default=[0.8, 0.8, 0.8], metavar=("R", "G", "B"),
                   help="scene-linear RGB, as Blender's colour fields hold (0.8 shows as 231 of 255)")
    g.add_argument("--boundary", type=float, metavar="A", help="the volume's external faces at opacity A")
    g.add_argument("--isosurface", metavar="VALUE[,VALUE]", help="isosurfaces of the field (TF colours)")
    g.add_argument("--streamlines", action="store_true", help="streamlines of a vector field")
    g.add_argument("--seeds", type=int, default=100, help="seed count for streamlines (random cell centres)")
    g.add_argument("--vector", help="vector field for --streamlines (default: the first 3-component one)")
    g.add_argument("--hyperstreamlines", metavar="TENSOR", help="hyperstreamlines of a symmetric tensor field")
    g.add_argument("--eigen", choices=("major", "medium", "minor"), default="major",
                   help="the eigenvector that --hyperstreamlines follow")
    g.add_argument("--line-width", type=float, default=2.0, help="line width in pixels")
    g.add_argument("--line-opacity", type=float, default=1.0, help="opacity of the lines")
    r.add_argument("--save-blend", metavar="SCENE.blend",
                   help="also save the Blender scene this render builds, to open in Blender or render again "
                        "with 'pbvr render SCENE.blend'")
    r.add_argument("--view-transform", default="Standard", metavar="NAME",
                   help="the Blender scene's view transform (default Standard: the PNG shows the colour map's "
                        "colours as matplotlib draws them; AgX, Filmic, ... change them, and the PNG is then "
                        "written through it); the EXR stays scene-linear")
    lg = r.add_argument_group("colour legend, composited into the image")
    common.add_setting_options(lg, "legend")
    f = sub.add_parser("reference", help="exact emission-absorption reference (no Blender)")
    _add_scene_options(f)
    d = sub.add_parser("demo", help="render the bundled demo to out/demo.exr and out/demo.png")
    _add_output_options(d)
    d.add_argument("--out-dir", default="out", help="folder of demo.exr and demo.png")
    d.add_argument("--size", nargs=2, type=int, default=[512, 512], metavar=("W", "H"),
                   help="image width and height in pixels")
    distributed.add_merge_parser(sub, _add_output_options)
    i = sub.add_parser("info", help="list a mesh's cells, fields with their ranges, time steps and blocks")
    _add_output_options(i)
    i.add_argument("input", help="the mesh file (a numbered series as name_#.vtu)")
    i.add_argument("--json", action="store_true", help="print the information as one JSON object")
    return parser


# -- commands -----------------------------------------------------------------------------------
def cmd_render(args) -> dict:
    if blend.is_blend(args.input):  # a saved scene, rendered as it is
        return blend.render_blend(args, build_parser())
    if partition.is_partitioned(args.input, args.pieces):  # .pvtu (.vtm with --pieces): piece by piece
        if getattr(args, "denoise", False):
            raise CLIError("--denoise cannot be used with a partitioned file (.pvtu/.vtm) yet")

        return partitioned.cmd_render(args)
    if args.renderer == "cycles":
        return cycles_cli.cmd_render_cycles(args)
    if args.dask and args.denoise:
        raise CLIError("--denoise cannot be used with --dask: the merged parts are not denoised (yet)")
    if args.dask:
        return distributed.cmd_render_dask(args)
    part = common.check_part_args(args)  # --repetitions N sets args.lr
    from . import render as cli_render  # bpy: the reference, info and merge commands run without Blender

    if args.frames:
        return render_frames_here(args, part, cli_render.render_here)
    return cli_render.render_here(args, part)


def render_frames_here(args, part: bool, render_one) -> dict:
    """``--frames A:B`` without ``--dask``: each time step rendered in this process in turn, into
    its own numbered output; the summary is the first frame's with every frame's output."""
    frames = distributed.frame_list(args.frames)
    if args.step is not None or args.time is not None:
        raise CLIError("give --frames or --step/--time, not both")
    steps = max(1, len(read_mesh(args.input, block=args.block).time_values))
    if frames[-1] >= steps:
        raise CLIError(f"--frames {args.frames}: {args.input} has {steps} time step{'s' if steps > 1 else ''} "
                       f"(0..{steps - 1})")
    summaries = []
    for f in frames:
        one = copy.copy(args)
        one.frames, one.step, one.time = None, f, None
        one.out, one.png = distributed.frame_path(args.out, f), distributed.frame_path(args.png, f)
        summaries.append(render_one(one, part))
    return {**summaries[0], "frames": frames, "outs": [s["out"] for s in summaries],
            "rms_errors": [s["rms_error"] for s in summaries]}


def cmd_reference(args) -> dict:
    mesh, field, tf, cam = prepare(args)
    t0 = time.perf_counter()
    image = render_reference(mesh, field, tf, cam, shading=args.shading, progress=common.progress("reference"),
                             clip=args.clip if len(args.clip) else None)
    common.finish_progress()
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
    return os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.realpath(__file__)))), "assets", "demo.vtu")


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
    mesh = read_mesh(args.input)
    b = mesh.bounds
    # cells as the file has them; polyhedra and prisms also under "decomposed" (split into
    # tetrahedra about their centroids when read, their centroids added to the points)
    return {"command": "info", "input": os.path.abspath(args.input), "points": len(mesh.points),
            "cells": mesh.cell_counts(), "decomposed": mesh.decomposed,
            "supported_cell_types": supported_type_names(),
            "ignored_cells": mesh.ignored_cells, "bounds": b.tolist(),
            "point_fields": {k: list(np.shape(v)[1:]) for k, v in mesh.point_data.items()},
            "cell_fields": {k: list(np.shape(v)[1:]) for k, v in mesh.cell_data.items()},
            "fields": mesh.field_table(), "time_steps": max(1, len(mesh.time_values)),
            "time_values": list(mesh.time_values), "blocks": list(mesh.blocks)}


def info_table(info: dict) -> str:
    """``pbvr info`` for people: cells, bounds, steps and blocks, then one row per field and scalar
    with its range (``--json`` prints the dictionary itself)."""
    cells = ", ".join(f"{n:,} {t}" for t, n in info["cells"].items()) or "none"
    lo, hi = np.asarray(info["bounds"])
    lines = [info["input"],
             f"  cells      {sum(info['cells'].values()):,} ({cells}); {info['points']:,} points",
             "  bounds     " + "   ".join(f"{a} {lo[i]:.6g} .. {hi[i]:.6g}" for i, a in enumerate("xyz"))]
    times = info["time_values"]
    steps = f"{info['time_steps']}" + (f" (t = {times[0]:.6g} .. {times[-1]:.6g})" if len(times) > 1 else "")
    lines.append(f"  time steps {steps}")
    if info["blocks"]:
        lines.append("  blocks     " + "\n             ".join(info["blocks"]))
    if info["ignored_cells"]:
        lines.append("  ignored    " + ", ".join(f"{n:,} {t}" for t, n in info["ignored_cells"].items()))
    rows = [("field", "where", "scalar", "range")]
    for f in info["fields"]:
        for comp, r in f["ranges"].items():
            rng = "no finite value" if r is None else f"{r[0]:.6g} .. {r[1]:.6g}"
            rows.append((f["name"] if comp in ("value", "magnitude") else "", f["association"], comp, rng))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines += ["  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows]
    return "\n".join(lines)


def cmd_merge(args) -> dict:
    return distributed.cmd_merge(args)


COMMANDS = {"render": cmd_render, "reference": cmd_reference, "demo": cmd_demo, "info": cmd_info,
            "merge": cmd_merge}


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        common.PROGRESS = Progress(enabled=False if args.quiet else None)  # draws only on a terminal
        summary = COMMANDS[args.command](args)
    except Exception as exc:  # a user error (core/errors.py) is one line and exit 2; a bug a traceback
        common.finish_progress()  # the error goes on a line of its own
        msg = user_message(exc, first_line=True)
        if msg is None:
            raise
        print(f"pbvr: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pbvr: error: interrupted", file=sys.stderr)
        return 130
    finally:
        common.finish_progress()
    sys.stdout.flush()
    print(info_table(summary) if args.command == "info" and not args.json else json.dumps(summary))
    sys.stdout.flush()
    return 0
