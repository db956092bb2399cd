"""Meshes bigger than one machine: a partitioned mesh (``.pvtu`` pieces or a ``.vtm``
multi-block file) rendered piece by piece on the streaming path and composited exactly per
repetition (the maths and the exactness argument: ``core/partition.py``).

- :class:`PieceRenderer` is the streaming :class:`~.ensemble.EnsembleRenderer` with its
  accumulation pass replaced by a read-back (:class:`ReadBackPass`): after the splat, exact-id and colour passes of a
  dispatch, the K tiles hold each repetition's nearest depth, id and colour per subpixel, and
  they come back as :class:`~.core.partition.PieceBuffers` instead of being folded into the
  ensemble on the GPU.
- :func:`render_block` renders pieces for a block of repetitions, one piece at a time (a piece's
  mesh and tables are dropped before the next is read: memory is bounded by the largest piece).
- :func:`render_streamed` is the single-machine mode: blocks of repetitions, in each block every
  piece one after another, composited as they come; :func:`render_dask` sends a task per (group of
  pieces, block of repetitions) to a Dask cluster (``distributed.connect``), composites the blocks as
  their pieces arrive, in any order, and accumulates each block once all its pieces are in.
- Blocks are accumulated each on its own (float32, the shader's order) and merged in repetition
  order by the parallel Welford formula (``core/merge.py``), so the image does not depend on the
  order of arrival, the number of workers or the grouping of the pieces.

``python -m pbvr render FILE.pvtu|FILE.vtm ...`` takes this path by itself (:func:`cmd_render`).
"""
from __future__ import annotations

import os
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np

from . import distributed
from .common import CLIError, check_image_args, check_part_args, check_settings, progress, setting_values, tf_of_args
from ..core import camera as cam_mod
from ..core import exr, merge, partition, settings, streaming
from ..core.accumulation import rms_error
from ..core.camera import Camera
from ..core.errors import PBVRError
from ..core.transfer_function import TransferFunction, check_range, data_range
from .distributed import chunks
from ..render.ensemble import EnsembleRenderer, StreamDraw
from ..render.ensemble_passes import Block, RenderPass
from ..render.gpu_resources import read_texture

DEFAULT_BLOCK_BYTES = 64 << 20  # a block's composite buffers (18 B per subpixel and repetition)
# A piece's tiles (24 B per subpixel on the GPU, 40 B more read back per dispatch): a piece renderer
# keeps them under this, where the plain renderer takes up to 256 MB and 64 tiles, so that the
# read-back, not the piece, does not set the peak memory of a streamed render (a design bound: the
# committed bench/results/partitioned.md was measured with it, not against 64 tiles)
PIECE_TILE_BYTES = 16 << 20


@dataclass
class PieceScene:
    """Everything a worker needs to render its pieces (plain data: it is pickled to Dask workers).
    Every field comes from the whole mesh (the survey), none from one piece."""

    pieces: list
    field: str
    component: object
    tf: TransferFunction
    camera: Camera
    center: np.ndarray  # the whole mesh's centre: every piece's coordinates are taken relative to it
    near: float
    far: float
    subpixel_level: int
    seed: int
    shading: str = "lambert"
    radius: float = 0.0  # 0: automatic (half a subpixel at each cell's far side)
    optical_depth_cut: float = streaming.OPTICAL_DEPTH_CUT
    z_floor: float | None = None

    @property
    def light_world(self) -> np.ndarray:
        return -self.camera.forward  # the headlight of a scene without a sun (api.light_direction)


def make_scene(sv: partition.Survey, pieces, tf, cam, ls, seed, shading="lambert", radius=0.0,
               optical_depth_cut=streaming.OPTICAL_DEPTH_CUT, component=None) -> PieceScene:
    b = sv.bounds
    near, far = cam.clamp_range(*cam.clip_range(b))  # within the camera's clipping range
    ext = float(np.ptp(b, axis=0).max())
    return PieceScene(list(pieces), sv.field, component, tf, cam, sv.center, near, far, int(ls), int(seed),
                      shading, float(radius), float(optical_depth_cut), 1e-4 * max(ext, 1e-300))


class ReadBackPass(RenderPass):
    """The last pass of a piece's ensemble: each dispatch's tiles read back (nearest depth, id and
    colour per subpixel) into the renderer's ``dispatches``, in place of the GPU's Welford pass."""

    def draw(self, block: Block, stage: str) -> None:
        if stage != "accumulate":
            return
        r, im, m = self.r, self.r.images, block.m
        TW, TH, W, H = im.TW, im.TH, im.W, im.H
        depth = _read_uint(im.t_depth, TW, TH)
        ids = _read_uint(im.t_id, TW, TH)
        color = read_texture(im.t_color, TW, TH)[::-1]  # back to GL rows (row 0 at the bottom)
        d = np.empty((m, H, W), np.uint32)
        i = np.empty((m, H, W), np.uint32)
        c = np.empty((m, H, W, 4), np.float32)
        for t in range(m):  # the tiles of this dispatch (tile t at ((t % tiles_x)·W, (t // tiles_x)·H))
            ox, oy = (t % im.tiles_x) * W, (t // im.tiles_x) * H
            d[t], i[t], c[t] = depth[oy:oy + H, ox:ox + W], ids[oy:oy + H, ox:ox + W], color[oy:oy + H, ox:ox + W]
        hit = i != streaming.NO_ID
        r.dispatches.append((r.first_repetition + block.e0, hit, d[hit], c[hit][:, :3].copy()))


class PieceRenderer(EnsembleRenderer):
    """The streaming ensemble of one piece, handing back every repetition's subpixel buffers."""

    accumulation = ReadBackPass

    def __init__(self, *a, piece: int = 0, **kw):
        self.piece = piece
        self.dispatches: list = []  # (first repetition, hit mask, depth bits, rgb) per dispatch
        super().__init__(*a, **kw)

    def buffers(self, first: int, count: int) -> partition.PieceBuffers:
        """The dispatches so far as one :class:`PieceBuffers` of repetitions [first, first + count)."""
        parts = sorted(self.dispatches, key=lambda x: x[0])
        got = sum(len(p[1]) for p in parts)
        if got != count or (parts and parts[0][0] != first):
            raise PBVRError(f"internal error: piece {self.piece} rendered {got} repetitions from "
                            f"{parts[0][0] if parts else first}, not [{first}, {first + count})")
        hit = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, self.H, self.W), bool)
        return partition.PieceBuffers(
            self.piece, first, count, self.W, self.H, np.packbits(hit.ravel()),
            np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.uint32),
            np.concatenate([p[3] for p in parts]) if parts else np.zeros((0, 3), np.float32),
            candidates=int(self.candidates), resident_bytes=self.resident_bytes(),
            expected_particles=float(sum(dr.view.expected_particles for dr in self.draws)))


def _read_uint(tex, w: int, h: int) -> np.ndarray:
    """An R32UI texture as (h, w) uint32, GL rows (row 0 at the bottom)."""
    buf = tex.read()
    buf.dimensions = w * h
    return np.asarray(buf, dtype=np.uint32).reshape(h, w)


def empty_buffers(scene: PieceScene, piece: int, first: int, count: int) -> partition.PieceBuffers:
    W, H = scene.camera.width * scene.subpixel_level, scene.camera.height * scene.subpixel_level
    return partition.PieceBuffers(piece, first, count, W, H, np.packbits(np.zeros(count * H * W, bool)),
                                  np.zeros(0, np.uint32), np.zeros((0, 3), np.float32))


def render_piece(scene: PieceScene, piece: int, first: int, count: int) -> partition.PieceBuffers:
    """Repetitions [first, first + count) of one piece (needs a GPU context). The piece's mesh and
    tables live only during this call."""
    t0 = time.perf_counter()
    mesh, _ = partition.read_piece(scene.pieces[piece])
    if not mesh.cells:
        return empty_buffers(scene, piece, first, count)
    field = mesh.scalar_field(scene.field, scene.component)
    vols = streaming.StreamVolume.build_all(mesh, field, scene.tf, center=scene.center)
    del mesh, field
    cam, ls = scene.camera, scene.subpixel_level
    mv = cam.view_matrix(scene.center)
    # the camera's clipping range: two clip half-spaces in the pieces' frame (relative to the centre)
    clip = cam.depth_clip(scene.center) if cam.clips_depth else None
    draws = []
    for vol in vols:
        d = StreamDraw(vol, mv, scene.light_world, radius=scene.radius, optical_depth_cut=scene.optical_depth_cut,
                       clip=clip)
        d.view = streaming.view_tables(vol, mv, cam.window, cam.type == "ortho", cam.width * ls, scene.radius,
                                       z_floor=scene.z_floor, optical_depth_cut=scene.optical_depth_cut, clip=clip)
        draws.append(d)
    tiles = max(1, PIECE_TILE_BYTES // (24 * cam.width * cam.height * ls * ls))
    r = PieceRenderer(draws, cam, scene.near, scene.far, ls, shading=scene.shading,
                      seed=partition.piece_seed(scene.seed, piece), piece=piece, max_tiles=int(min(tiles, 64)))
    r.first_repetition = first
    r.step(count)
    out = r.buffers(first, count)
    out.seconds = time.perf_counter() - t0
    return out


def render_block(scene: PieceScene, pieces, first: int, count: int) -> list:
    """``pieces`` (indices) for repetitions [first, first + count), one after another, in one GPU
    context: a list of PieceBuffers."""
    from ..render import gpu_context  # bpy, imported late: see render_task

    return gpu_context.run(lambda: [render_piece(scene, p, first, count) for p in pieces])


def default_block(scene: PieceScene, total: int) -> int:
    """Repetitions per block: as many as keep a block's composite within DEFAULT_BLOCK_BYTES."""
    sub = scene.camera.width * scene.camera.height * scene.subpixel_level ** 2
    return int(max(1, min(total, DEFAULT_BLOCK_BYTES // max(18 * sub, 1))))


def _meta(scene: PieceScene, first: int, count: int) -> dict:
    return {"renderer": "pbvr", "path": "streaming", "path_reason": f"partitioned: {len(scene.pieces)} pieces",
            "first_repetition": first, "repetition_level": count, "subpixel_level": scene.subpixel_level,
            "seed": scene.seed, "shading": scene.shading, "pieces": len(scene.pieces), "scene_hash": scene_hash(scene)}


def scene_hash(scene: PieceScene) -> str:
    """The identity a merge of parts checks (core/merge.py): the files, field, TF, camera, settings."""
    import hashlib
    import json

    files = [(os.path.basename(p), os.path.getsize(p)) for p in scene.pieces]
    ident = [files, scene.field, str(scene.component), scene.tf.to_paraview(), scene.camera.to_dict(),
             scene.camera.width, scene.camera.height, scene.subpixel_level, scene.seed, scene.shading,
             repr(scene.radius), repr(scene.optical_depth_cut)]
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()


def finish(scene: PieceScene, done: dict) -> "EnsembleImage":  # noqa: F821
    """The blocks' images (first repetition -> image), merged in repetition order."""
    order = [done[a] for a in sorted(done)]
    if len(order) == 1:
        return order[0]
    return merge.merge([merge.Part.from_image(f"repetitions [{im.meta['first_repetition']}, ...)", im) for im in order])


def accumulate(scene: PieceScene, comp: partition.BlockComposite):
    acc = partition.Accumulator(scene.camera.width, scene.camera.height, scene.subpixel_level)
    acc.add(comp)
    image = acc.image(_meta(scene, comp.first, comp.count))
    image.meta["rms_error"] = rms_error(image.error)
    return image


def render_streamed(scene: PieceScene, repetitions: int, first: int = 0, block: int | None = None,
                    progress=None) -> tuple:
    """The single-machine mode: every block, every piece one after another (each read, drawn and
    dropped). Returns (image, info) with the bytes the pieces handed over and the peak RSS."""
    block = block or default_block(scene, repetitions)
    W, H = scene.camera.width * scene.subpixel_level, scene.camera.height * scene.subpixel_level
    todo = chunks(first, repetitions, block)
    info = {"bytes": 0, "piece_bytes": [0] * len(scene.pieces), "resident_bytes": [0] * len(scene.pieces),
            "candidates": 0, "particles": 0.0, "composite_s": 0.0,
            "blocks": len(todo), "block": block}

    def run():
        done = {}
        for bi, (a, n) in enumerate(todo):
            comp = partition.BlockComposite(a, n, W, H)
            for p in range(len(scene.pieces)):
                b = render_piece(scene, p, a, n)
                tc = time.perf_counter()
                comp.add(b)
                info["composite_s"] += time.perf_counter() - tc
                info["piece_bytes"][p] += b.nbytes
                info["resident_bytes"][p] = b.resident_bytes
                info["candidates"] += b.candidates
                info["particles"] += b.expected_particles * n
                del b
                if progress is not None:
                    progress((bi * len(scene.pieces) + p + 1) / (len(todo) * len(scene.pieces)))
            info["bytes"] += comp.bytes_in
            tc = time.perf_counter()
            done[a] = accumulate(scene, comp)
            info["composite_s"] += time.perf_counter() - tc
            del comp
        return done

    t0 = time.perf_counter()
    from ..render import gpu_context  # bpy, imported late: see render_task

    done = gpu_context.run(run)
    image = finish(scene, done)
    info["render_s"] = time.perf_counter() - t0
    info["peak_rss"] = peak_rss()
    return image, info


def peak_rss() -> int:
    """This process's peak resident set size in bytes (Linux reports KiB)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


# -- Dask --------------------------------------------------------------------------------------
def survey_task(paths, field, component) -> list:
    """A Dask task: the summaries of some pieces (no GPU), read on the worker."""
    return [partition.summarise(p, field, component) for p in paths]


def render_task(scene: PieceScene, pieces, first: int, count: int) -> dict:
    """A Dask task: ``pieces`` for repetitions [first, first + count), on this worker's bpy thread.
    This module imports no bpy when loaded: a worker unpickling this task drops Blender's script
    folders from its path first (``distributed.unshadow_bpy``), and the command line reads it
    before Blender starts."""
    import socket

    distributed.unshadow_bpy()
    t0 = time.perf_counter()
    bufs = distributed.on_bpy_thread(render_block, scene, list(pieces), first, count)
    return {"buffers": bufs, "pid": os.getpid(), "host": socket.gethostname(), "seconds": time.perf_counter() - t0,
            "peak_rss": peak_rss()}


def groups(n_pieces: int, size: int) -> list[list[int]]:
    return [list(range(a, min(a + size, n_pieces))) for a in range(0, n_pieces, size)]


def render_dask(scene: PieceScene, client, repetitions: int, first: int = 0, block: int | None = None,
                group: int = 1, quiet: bool = True, progress=None) -> tuple:
    """A task per (group of ``group`` pieces, block of repetitions) on ``client``'s cluster; the
    client composites each block as its pieces arrive and accumulates it once all are in."""
    from distributed import as_completed

    block = block or default_block(scene, repetitions)
    W, H = scene.camera.width * scene.subpixel_level, scene.camera.height * scene.subpixel_level
    todo = chunks(first, repetitions, block)
    gs = groups(len(scene.pieces), max(1, int(group)))
    token = f"{os.getpid()}-{time.time_ns()}"
    futures, submitted = {}, []
    for a, n in todo:
        for gi, g in enumerate(gs):
            fut = client.submit(render_task, scene, g, a, n, key=f"pbvr-pieces-{gi}-{a}-{n}-{token}", pure=False)
            futures[fut.key] = (gi, a, n)
            submitted.append(fut)
    comps = {a: partition.BlockComposite(a, n, W, H) for a, n in todo}
    done, info = {}, {"bytes": 0, "tasks": len(submitted), "task_s": 0.0, "worker_peak_rss": 0, "candidates": 0,
                      "particles": 0.0, "composite_s": 0.0, "blocks": len(todo), "block": block, "groups": len(gs),
                      "piece_bytes": [0] * len(scene.pieces), "resident_bytes": [0] * len(scene.pieces)}
    t0 = time.perf_counter()
    for k, fut in enumerate(as_completed(submitted), 1):
        gi, a, n = futures[fut.key]
        rec = distributed.task_result(fut, client, submitted,
                                      f"pieces {gs[gi][0]}..{gs[gi][-1]} repetitions [{a}, {a + n})")
        comp = comps[a]
        tc = time.perf_counter()
        for b in rec["buffers"]:
            comp.add(b)  # refuses a piece that arrives twice
            info["piece_bytes"][b.piece] += b.nbytes
            info["resident_bytes"][b.piece] = b.resident_bytes
            info["candidates"] += b.candidates
            info["particles"] += b.expected_particles * n
        if len(comp.pieces) == len(scene.pieces):
            info["bytes"] += comp.bytes_in
            done[a] = accumulate(scene, comp)
            del comps[a]
        info["composite_s"] += time.perf_counter() - tc
        info["task_s"] += rec["seconds"]
        info["worker_peak_rss"] = max(info["worker_peak_rss"], rec["peak_rss"])
        if not quiet:
            print(f"pbvr: task {k}/{len(submitted)}: pieces {gs[gi][0]}..{gs[gi][-1]} repetitions [{a}, {a + n}) "
                  f"from pid {rec['pid']} ({rec['seconds']:.2f} s)", file=sys.stderr, flush=True)
        if progress is not None:
            progress(k / len(submitted))
        fut.release()
    if comps:
        raise PBVRError(f"internal error: blocks {sorted(comps)} are missing pieces")
    image = finish(scene, done)
    info["render_s"] = time.perf_counter() - t0
    return image, info


# -- the command line -------------------------------------------------------------------------------
def add_render_options(r) -> None:
    g = r.add_argument_group("partitioned meshes (.pvtu, .vtm): docs/farms.md")
    g.add_argument("--pieces", action="store_true",
                   help="render a multi-block file's (.vtm) blocks as the pieces of one mesh, piece by piece "
                        "(a .pvtu always is)")
    g.add_argument("--pieces-per-task", type=int, default=1, metavar="N",
                   help="with --dask and a partitioned input: pieces rendered by one task (default 1)")


REFUSED = (("surface", "--surface"), ("boundary", "--boundary"), ("isosurface", "--isosurface"),
           ("streamlines", "--streamlines"), ("hyperstreamlines", "--hyperstreamlines"),
           ("clip_plane", "--clip-plane"), ("clip_box", "--clip-box"), ("frames", "--frames"), ("step", "--step"),
           ("time", "--time"), ("opacity_field", "--opacity-field"), ("opacity_expr", "--opacity-expr"),
           ("opacity_curve", "--opacity-curve"))
# and the render settings that a partitioned render does not take at other values than their
# defaults (yet): core/settings.py's ``partitioned=False``


def _refuse(args, text: str):
    return CLIError(f"{text} is not supported with a partitioned input ({os.path.basename(args.input)}) yet")


def prepare(args, summaries=None):
    """(survey, PieceScene) of a partitioned command line; every check before any GPU work."""
    for attr, flag in REFUSED:
        if getattr(args, attr, None):
            raise _refuse(args, flag)
    values = setting_values(args)
    for st in settings.refused_on_partitioned():
        if st.name in values and values[st.name] != st.option(st.default):
            raise _refuse(args, st.flag if st.kind != "enum" else f"{st.flag} {getattr(args, st.dest)}")
    if getattr(args, "renderer", "pbvr") != "pbvr":
        raise CLIError("a partitioned input renders with the PBVR streaming path only (not --renderer cycles)")
    if args.path == "stored":
        raise CLIError("a partitioned input renders on the streaming path (not --path stored)")
    check_settings(args)
    if args.pieces_per_task < 1:
        raise CLIError(f"--pieces-per-task must be ≥ 1, not {args.pieces_per_task}")
    w, h = check_image_args(args)
    pieces = partition.piece_files(args.input, args.block)
    sv = partition.survey(pieces, args.field, args.component, summaries)
    sv.check_ownership()
    bad = sum(p.non_finite for p in sv.pieces)
    if bad and args.nan_policy == "error":
        raise CLIError(f"field {sv.field!r} has {bad:,} non-finite values in the pieces (--nan-policy skip leaves "
                       f"their cells out)")
    lo, hi = check_range(args.range) if args.range else data_range(*sv.field_range)
    ul = args.unit_length if args.unit_length is not None else sv.default_unit_length()
    if not ul > 0:
        raise CLIError(f"--unit-length must be positive, not {ul}")
    tf = tf_of_args(args, lo, hi, ul)
    cam = cam_mod.Camera.load(args.camera, w, h) if args.camera else cam_mod.frame_bounds(sv.bounds, w, h)
    scene = make_scene(sv, pieces, tf, cam, args.ls, args.seed, args.shading, args.radius, component=args.component)
    return sv, scene


def cmd_render(args) -> dict:
    """``python -m pbvr render FILE.pvtu ...`` (and ``--dask``): the summary JSON."""
    part = check_part_args(args)
    client = cluster = None
    try:
        if args.dask:
            client, cluster = distributed.connect(args.dask)
            pieces = partition.piece_files(args.input, args.block)
            futs = [client.submit(survey_task, g, args.field, args.component, pure=False)
                    for g in [pieces[i:i + args.pieces_per_task] for i in range(0, len(pieces), args.pieces_per_task)]]
            summaries = [s for f in futs for s in f.result()]
            sv, scene = prepare(args, summaries)
            image, info = render_dask(scene, client, args.lr, args.first_repetition, args.chunk or None,
                                      args.pieces_per_task, quiet=args.quiet, progress=progress("cluster"))
        else:
            sv, scene = prepare(args)
            image, info = render_streamed(scene, args.lr, args.first_repetition, args.chunk or None,
                                          progress=progress("render"))
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    m = image.meta
    m.update({"particles": int(round(info["particles"])), "candidates": int(info["candidates"]),
              "render_s": info["render_s"], "generate_s": 0.0})
    exr.write_exr(args.out, image, stats=args.stats or part)
    if args.png:
        exr.write_png(args.png, image.rgba)
    W, H = scene.camera.width * scene.subpixel_level, scene.camera.height * scene.subpixel_level
    return {"command": "render", "input": os.path.abspath(args.input), "out": os.path.abspath(args.out),
            "png": os.path.abspath(args.png) if args.png else None, "path": "streaming",
            "path_reason": m["path_reason"], "pieces": len(scene.pieces), "cells": sv.n_cells,
            "mesh": {"cells": sv.cell_counts, "pieces": len(scene.pieces)},
            "dask": args.dask, "lr": m["repetition_level"], "first_repetition": m["first_repetition"],
            "ls": scene.subpixel_level, "width": image.width, "height": image.height, "seed": scene.seed,
            "field": sv.field, "rms_error": m["rms_error"],
            "alpha_mean": float(image.rgba[..., 3].mean()), "render_s": round(info["render_s"], 4),
            "particles": m["particles"], "candidates": m["candidates"], "blocks": info["blocks"],
            "block": info["block"], "bytes_moved": int(info["bytes"]), "composite_s": round(info["composite_s"], 4),
            "bytes_per_repetition": int(info["bytes"] // max(m["repetition_level"], 1)),
            "subpixels": W * H, "peak_rss": info.get("peak_rss"), "worker_peak_rss": info.get("worker_peak_rss"),
            "largest_piece_bytes": int(max(p.nbytes for p in sv.pieces)),
            "largest_piece_gpu_bytes": int(max(info["resident_bytes"]))}
