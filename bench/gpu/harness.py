#!/usr/bin/env python3
"""Streaming PBVR kernels on a GPU without Blender: moderngl + EGL on synthetic tetrahedral boxes.

    python bench/gpu/harness.py --check
    python bench/gpu/harness.py --tets 1e6 4.4e6 2e7 --size 256 512 --ls 1 2 --reps 64

Meshes: n³ hexahedra of the box [−½, ½]³, 6 tetrahedra each (Kuhn split, conforming), interior
nodes jittered by ±0.15 h, a smooth point field of two Gaussian blobs; TF viridis with an opacity
ramp 0 → 0.3 over the field range, unit_length ≈ one cell (VolumeMesh.default_unit_length). The
camera is camera.frame_bounds' oblique perspective view of the box. Tables come from
addon/core/streaming.py; the host is addon/render/ensemble.py's EnsembleRenderer itself, its ``gpu``
calls served by gpu_shim.py on moderngl, and the kernels are gpu_shaders/stream_*.glsl (host.py).

A volume's tables index fewer than 2²⁴ cells (streaming.supported: indices are exact floats), so a
mesh with more tetrahedra (20M) is split along x into slabs of whole hexahedra, one volume each
(ids carry the volume index, as for several volumes in Blender); the image is the same.

--check compares (a) the list splat of given particles (exact ties in depth, centres off screen,
a particle around the eye, perspective and orthographic) with streaming.splat_cpu, bit for bit
except at subpixel centres within 1e-5·r² of a disc edge, and (b) the mean alpha of constant-
opacity slabs rendered by the streaming kernels with the analytic 1 − exp(−τL) (orthographic,
Ls = 1; perspective, Ls = 2), within 4 standard errors of batch means; also the TF colour of the
slab and that the same seed gives the same image bit for bit, and (c) that the box as one volume
and as two gives the same image in expectation. Exit status 1 on a failure.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import shlex
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import gpu_shim  # noqa: E402
from blob_field import blobs  # noqa: E402
import host  # noqa: E402

HOST = None  # host.Host, set up by main(): ctx, ensemble (addon/render/ensemble.py), the core modules
core = streaming = None
VTK_TETRA = 10  # cells.VTK_TETRA


def _setup():
    global HOST, core, streaming
    HOST = host.setup()
    core = HOST
    streaming = HOST.streaming
    assert HOST.cells.VTK_TETRA == VTK_TETRA
    return HOST


# -- synthetic meshes ----------------------------------------------------------------------------
def hexes_for(tets: float) -> int:
    return max(1, int(round((float(tets) / 6.0) ** (1.0 / 3.0))))


def grid_nodes(lo, hi, n, jitter: float = 0.15, seed: int = 0) -> np.ndarray:
    """(nx+1, ny+1, nz+1, 3) nodes of the box [lo, hi] cut into n = (nx, ny, nz) hexahedra,
    interior nodes jittered by ±jitter·h per axis."""
    lo, hi = np.broadcast_to(np.asarray(lo, np.float64), 3), np.broadcast_to(np.asarray(hi, np.float64), 3)
    g = np.empty(tuple(k + 1 for k in n) + (3,), dtype=np.float64)
    for d in range(3):
        shape = [1, 1, 1]
        shape[d] = n[d] + 1
        g[..., d] = np.linspace(lo[d], hi[d], n[d] + 1).reshape(shape)
    if jitter and min(n) > 1:
        h = (hi - lo) / np.asarray(n)
        inner = g[1:-1, 1:-1, 1:-1]
        inner += np.random.default_rng(seed).uniform(-jitter, jitter, inner.shape) * h
    return g


def kuhn_offsets(nodes_shape) -> np.ndarray:
    """(6, 4) node-index offsets, from a hexahedron's first corner, of its 6 tetrahedra (Kuhn
    split along the main diagonal: conforming between neighbours), all positively oriented, for
    nodes numbered (i·(ny+1) + j)·(nz+1) + k on a grid of nodes_shape = (nx+1, ny+1, nz+1)."""
    stride = np.array([nodes_shape[1] * nodes_shape[2], nodes_shape[2], 1], dtype=np.int64)
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner = np.zeros(3, dtype=np.int64)
        ids, pos = [0], [corner.copy()]
        for axis in perm:
            corner[axis] += 1
            ids.append(int(corner @ stride))
            pos.append(corner.copy())
        if np.linalg.det(np.array(pos[1:], dtype=np.float64) - pos[0]) < 0:
            ids[2], ids[3] = ids[3], ids[2]
        out.append(ids)
    return np.array(out, dtype=np.int64)


def grid_tets(g: np.ndarray):
    """Points (m, 3) and tetrahedra (6·hexahedra, 4) of a node grid (nx+1, ny+1, nz+1, 3)."""
    ns = g.shape[:3]
    i, j, k = np.meshgrid(*[np.arange(q - 1, dtype=np.int64) for q in ns], indexing="ij")
    base = ((i * ns[1] + j) * ns[2] + k).ravel()
    del i, j, k
    tets = (base[:, None, None] + kuhn_offsets(ns)[None]).reshape(-1, 4)
    return g.reshape(-1, 3), tets


def tet_volume(pts, tets, values):
    mesh = core.mesh.VolumeMesh(points=pts, cells={VTK_TETRA: tets},
                                cell_ids={VTK_TETRA: np.arange(len(tets), dtype=np.int64)})
    return mesh, core.mesh.ScalarField("f", "", "point", values)


def box_volumes(n: int, parts: int = 1, jitter: float = 0.15, seed: int = 0):
    """The n³-hexahedra box [−½, ½]³ as ``parts`` slabs along x (whole hexahedra; the nodes of the
    faces between slabs are repeated, with the same positions and values).
    Returns [(VolumeMesh, ScalarField, center)]."""
    g = grid_nodes(-0.5, 0.5, (n, n, n), jitter, seed)
    cuts = np.linspace(0, n, parts + 1).round().astype(int)
    out = []
    for i0, i1 in zip(cuts[:-1], cuts[1:]):
        pts, tets = grid_tets(g[i0:i1 + 1])
        pts = pts.copy()
        mesh, fld = tet_volume(pts, tets, blobs(pts))
        center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))  # every node is used (mesh.center sorts them all)
        out.append((mesh, fld, center))
    return out


def make_tf(lo: float, hi: float, unit_length: float):
    TF = core.transfer_function.TransferFunction
    return TF.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.0), (hi, 0.3)], unit_length=unit_length)


def light_object(model_view: np.ndarray, light_view=(0.0, 0.0, 1.0)) -> np.ndarray:
    r = np.asarray(model_view, dtype=np.float64)[:3, :3]
    l = r.T @ np.asarray(light_view, dtype=np.float64)
    return l / (np.linalg.norm(l) or 1.0)


# -- timing cases --------------------------------------------------------------------------------
class Budget:
    def __init__(self, seconds: float):
        self.t0, self.seconds = time.perf_counter(), float(seconds)

    @property
    def left(self) -> float:
        return self.seconds - (time.perf_counter() - self.t0)


def build_volumes(n_tets: float, log) -> dict:
    """Mesh, field, TF and static tables of the box with about n_tets tetrahedra."""
    n = hexes_for(n_tets)
    cells = 6 * n ** 3
    parts = max(1, -(-cells // (streaming.MAX_INDEX - 1)))
    t0 = time.perf_counter()
    vols = box_volumes(n, parts)
    mesh_s = time.perf_counter() - t0
    lo = min(float(f.values.min()) for _, f, _ in vols)
    hi = max(float(f.values.max()) for _, f, _ in vols)
    ul = math.sqrt(3.0) / cells ** (1.0 / 3.0)  # VolumeMesh.default_unit_length of the whole box
    tf = make_tf(lo, hi, ul)
    t0 = time.perf_counter()
    built = []
    while vols:
        mesh, fld, center = vols.pop(0)
        built.append((streaming.StreamVolume.build(mesh, fld, tf, center=center), center))
        del mesh, fld
    build_s = time.perf_counter() - t0
    log(f"  mesh {n}³ hexahedra = {cells:,} tetrahedra in {parts} volume(s): generated in {mesh_s:.2f} s, "
        f"static tables in {build_s:.2f} s (numpy {np.__version__}, CPU)")
    return {"n": n, "cells": cells, "parts": parts, "volumes": built, "tf": tf, "mesh_s": mesh_s,
            "build_s": build_s, "unit_length": ul}


def _sync():
    HOST.ctx.finish()


def time_case(mesh: dict, size: int, ls: int, reps: int, case_s: float, seed: int, log,
              pass_times: bool = True, dispatch: str = "host") -> dict:
    """One timing case. dispatch "host": the host's own dispatch sizes (EnsembleRenderer.step
    adapts them to its DISPATCH_TARGET_S, starting at 1); "K": every dispatch K repetitions."""
    E = HOST.ensemble
    saved_target = getattr(E, "DISPATCH_TARGET_S", None)
    if dispatch == "K" and saved_target is not None:
        E.DISPATCH_TARGET_S = float("inf")
    try:
        return _time_case(E, mesh, size, ls, reps, case_s, seed, log, pass_times, dispatch)
    finally:
        if saved_target is not None:
            E.DISPATCH_TARGET_S = saved_target


def _time_case(E, mesh, size, ls, reps, case_s, seed, log, pass_times, dispatch) -> dict:
    bounds = np.array([[-0.5] * 3, [0.5] * 3])
    cam = core.camera.frame_bounds(bounds, size, size)
    near, far = cam.clip_range(bounds)
    draws = []
    t0 = time.perf_counter()
    for vol, center in mesh["volumes"]:
        mv = cam.view_matrix(center)
        d = E.StreamDraw(vol, mv, light_object(mv))
        d.view = streaming.view_tables(vol, mv, cam.half_extent, False, size * ls, d.radius)
        draws.append(d)
    view_s = time.perf_counter() - t0
    row = {"tets": mesh["cells"], "volumes": mesh["parts"], "size": size, "Ls": ls, "view tables s": view_s,
           "dispatch": dispatch}
    gpu_shim.reset_stats()
    t0 = time.perf_counter()
    try:
        er = E.EnsembleRenderer(draws, cam, near, far, ls, shading="lambert", seed=seed)
        _sync()
    except streaming.StreamingUnsupported as exc:
        row["skipped"] = str(exc)
        log("  " + describe(row))
        return row
    row.update({"K": er.K, "expected candidates/rep": er.expected_candidates,
                "expected particles/rep": float(sum(getattr(d.view, "expected_particles", float("nan")) for d in draws)),
                "setup s": time.perf_counter() - t0, "upload s": er.setup_s,
                "resident B/cell": er.resident_bytes() / mesh["cells"]})
    if dispatch == "K" and hasattr(er, "batch"):
        er.batch = er.K
    sizes = []
    orig_dispatch = er._dispatch

    def counted(k0, m):  # the repetitions of each dispatch
        sizes.append(m)
        return orig_dispatch(k0, m)

    er._dispatch = counted
    try:
        er.step(er.K)  # warm-up: first dispatches, driver-side compilation, residency
        _sync()
        times, done = [], 0
        sizes.clear()
        c0, x0 = er.candidates, getattr(er, "exact_id_passes", 0)
        t_case = time.perf_counter()
        while done < reps or len(times) < 3:
            tb = time.perf_counter()
            er.step(er.K)
            _sync()
            times.append((time.perf_counter() - tb) / er.K)
            done += er.K
            if len(times) >= 3 and time.perf_counter() - t_case > case_s:
                break
        cand = (er.candidates - c0) / done
        ms = statistics.median(times) * 1e3
        row.update({"reps timed": done, "batches": len(times), "ms/rep": ms, "ms/rep min": min(times) * 1e3,
                    "candidates/rep": cand, "candidates/s": cand / (ms / 1e3),
                    "exact-id tiles": f"{getattr(er, 'exact_id_passes', 0) - x0}/{done}",
                    "reps/dispatch": (f"{min(sizes)}..{max(sizes)}" if min(sizes) != max(sizes) else str(sizes[0]))
                    + f" ({dispatch})"})
        if pass_times:
            try:
                gpu_shim.reset_stats()
                gpu_shim.STATS["timing"] = True
                er.step(er.K)
                _sync()
                secs, how = gpu_shim.collect_timing()
                row["pass ms/rep"] = {k: v * 1e3 / er.K for k, v in secs.items()}
                row["pass timing"] = how
            except Exception as exc:  # timer queries are optional
                row["pass ms/rep"] = f"unavailable ({type(exc).__name__}: {exc})"
            finally:
                gpu_shim.STATS["timing"] = False
                gpu_shim.STATS["pending"] = []
        img = er.image()
        row["mean alpha"] = float(img.rgba[..., 3].mean())
    except streaming.StreamingUnsupported as exc:  # e.g. more candidates in a repetition than ids hold
        row = {k: row[k] for k in ("tets", "volumes", "size", "Ls", "K", "expected candidates/rep")}
        row["skipped"] = str(exc)
        log("  " + describe(row))
        return row
    finally:
        del er
        draws.clear()
        gc.collect()
    log("  " + describe(row))
    return row


def describe(r: dict) -> str:
    if "skipped" in r:
        return f"{r['tets']:,} tets {r['size']}² Ls {r['Ls']}: skipped ({r['skipped']})"
    s = (f"{r['tets']:,} tets ({r['volumes']} vol) {r['size']}² Ls {r['Ls']}: K {r['K']}, "
         f"reps/dispatch {r['reps/dispatch']}, "
         f"E[candidates]/rep {r['expected candidates/rep']:,.0f}, {r['ms/rep']:.3f} ms/rep "
         f"(min {r['ms/rep min']:.3f}; {r['reps timed']} reps in {r['batches']} batches), "
         f"{r['candidates/s'] / 1e6:,.1f} M candidates/s, exact-id tiles {r['exact-id tiles']}, "
         f"view tables {r['view tables s']:.2f} s, upload {r['upload s']:.2f} s, "
         f"{r['resident B/cell']:.1f} B/cell resident, mean alpha {r['mean alpha']:.3f}")
    pt = r.get("pass ms/rep")
    if isinstance(pt, dict):
        s += "; ms/rep by kernel: " + ", ".join(f"{k} {v:.3f}" for k, v in pt.items())
    elif pt:
        s += f"; per-kernel times {pt}"
    return s


COLUMNS = ["tets", "volumes", "size", "Ls", "K", "reps/dispatch", "expected candidates/rep", "ms/rep", "ms/rep min", "reps timed",
           "candidates/s", "exact-id tiles", "table build s", "view tables s", "upload s", "resident B/cell"]


def _fmt(c, v):
    if c in ("tets", "expected candidates/rep") and isinstance(v, (int, float)):
        return f"{v:,.0f}"
    if c == "candidates/s" and isinstance(v, (int, float)):
        return f"{v / 1e6:,.1f} M"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown(info: dict, rows: list[dict], meshes: list[dict], note: str = "") -> str:
    kind = "software rasteriser (llvmpipe), NOT a GPU" if info["software"] else "GPU"
    lines = [f"# Streaming PBVR kernels through moderngl/EGL: {kind}", "",
             f"- GL renderer: **{info['renderer']}**; vendor {info['vendor']}; {info['version']}",
             f"- host CPU: {info['cpu']}, {info['cores']} cores; Python {info['python']}, numpy {info['numpy']}, "
             f"moderngl {info['moderngl']}",
             f"- {info['date']}; load average (1 min) before {info['load_before']}, after {info['load_after']}",
             f"- command: `{info['command']}`; code: {info['code']}", ""]
    if note:
        lines += [note, ""]
    lines.append("| " + " | ".join(COLUMNS) + " |")
    lines.append("|" + "---|" * len(COLUMNS))
    for r in rows:
        if "skipped" in r:
            cells = [_fmt(c, r.get(c, "")) for c in COLUMNS[:4]] + [f"skipped: {r['skipped']}"] + [""] * (len(COLUMNS) - 5)
        else:
            cells = [_fmt(c, r.get(c, "")) for c in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    pts = [r for r in rows if isinstance(r.get("pass ms/rep"), dict)]
    if pts:
        names = sorted({k for r in pts for k in r["pass ms/rep"]})
        lines += [f"Time by kernel, ms per repetition, over one extra batch of K repetitions with every dispatch "
                  f"run alone ({pts[0].get('pass timing', '')}):", "",
                  "| tets | size | Ls | reps/dispatch | " + " | ".join(names) + " |", "|" + "---|" * (4 + len(names))]
        for r in pts:
            lines.append(f"| {r['tets']:,} | {r['size']} | {r['Ls']} | {r.get('reps/dispatch', '')} | "
                         + " | ".join(f"{r['pass ms/rep'].get(k, 0.0):.3f}" for k in names) + " |")
        lines.append("")
    if meshes:
        lines += ["Meshes and static tables, built on the host CPU with numpy: " + "; ".join(
            f"{m['cells']:,} tets ({m['n']}³ hexahedra, {m['parts']} volume(s)): generated {m['mesh_s']:.1f} s, "
            f"tables {m['build_s']:.1f} s" for m in meshes) + ".", ""]
    lines += ["ms/rep: median over timed `EnsembleRenderer.step(K)` batches (after one warm-up batch) of the wall "
              "time per repetition, `ctx.finish()` before each clock stop; it includes the host's share (Poisson "
              "block counts, their upload, the flags read-back). candidates/s = mean candidates per repetition "
              "over that median. exact-id tiles: repetitions (tiles) that needed the exact id pass (a depth tie or a raced "
              "id write), of those timed. Resident B/cell: static + view tables (`resident_bytes`) over all tetrahedra. "
              "Volumes > 1: the tables index < 2²⁴ cells per volume, so the box is split along x into that many "
              "volumes (whole hexahedra). reps/dispatch: the repetitions per dispatch during the timed batches "
              "(host: as `EnsembleRenderer.step` sizes them, doubling from 1 while a dispatch takes less than half of "
              "its `DISPATCH_TARGET_S`; K: always K). The host code is addon/render/ensemble.py itself, run through "
              "bench/gpu/gpu_shim.py.", ""]
    return "\n".join(lines)


def machine_info(command: str) -> dict:
    import moderngl

    sys.path.insert(0, os.path.dirname(HERE))  # bench/: common.py (standard library only)
    from common import machine

    cpu = machine()["cpu"]
    import subprocess

    try:
        rev = subprocess.run(["git", "-C", host.ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", host.ROOT, "status", "--porcelain", "--", "addon", "gpu_shaders"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        code = (rev + (" + uncommitted changes in addon/ or gpu_shaders/" if dirty else "")) if rev else "unknown (no git)"
    except (OSError, subprocess.SubprocessError):
        code = "unknown (no git)"
    code = os.environ.get("PBVR_GPU_CODE", code)  # a snapshot without .git says which commit it is
    return dict(code=code, renderer=HOST.renderer, vendor=HOST.vendor, version=HOST.version, software=HOST.software,
                cpu=cpu, cores=os.cpu_count(), python=platform.python_version(), numpy=np.__version__,
                moderngl=getattr(moderngl, "__version__", "?"), date=time.strftime("%Y-%m-%d %H:%M %Z"),
                load_before=f"{os.getloadavg()[0]:.2f}", load_after="", command=command)


def run_timing(args, log) -> int:
    budget = Budget(args.budget_s)
    info = machine_info(args.command)
    log(f"GL renderer: {info['renderer']} | {info['vendor']} | {info['version']}"
        f"{'  (software rasteriser: NOT a GPU)' if info['software'] else ''}")
    rows, meshes = [], []

    def save(rows, final=False):  # after every case: a run cut short keeps what it finished
        info["load_after"] = f"{os.getloadavg()[0]:.2f}"
        note = args.note if final else (args.note + " (partial: the run had not finished)").strip()
        md = markdown(info, rows, meshes, note)
        if args.markdown:
            with open(args.markdown, "w") as f:
                f.write(md)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"machine": info, "rows": rows, "meshes": meshes}, f, indent=1, default=float)
        return md

    rate = args.build_rate  # seconds of mesh + table building per million tetrahedra
    cases = [(s, l) for s in args.size for l in args.ls]
    for tets in sorted(args.tets):
        n = hexes_for(tets)
        cells = 6 * n ** 3
        need = rate * cells / 1e6 + args.case_s
        if need > budget.left:
            why = f"time budget (building ≈ {rate * cells / 1e6:.0f} s at {rate:.1f} s per 1M tets, {budget.left:.0f} s left)"
            log(f"  {cells:,} tetrahedra skipped: {why}")
            rows += [{"tets": cells, "size": s, "Ls": l, "skipped": why} for s, l in cases]
            continue
        t0 = time.perf_counter()
        mesh = build_volumes(tets, log)
        rate = max(rate, (time.perf_counter() - t0) / (cells / 1e6))
        meshes.append({k: mesh[k] for k in ("n", "cells", "parts", "mesh_s", "build_s")})
        for s, l in cases:
            # a case needs its view tables (≈ a sixth of the build) and its timing
            if budget.left < 0.2 * rate * cells / 1e6 + min(args.case_s, 10.0):
                why = f"time budget ({budget.left:.0f} s left)"
                rows.append({"tets": cells, "volumes": mesh["parts"], "size": s, "Ls": l, "skipped": why})
                log(f"  {cells:,} tets {s}² Ls {l}: skipped ({why})")
                continue
            case_s = max(1.0, min(args.case_s, budget.left - 0.2 * rate * cells / 1e6 - 5.0))
            for mode in args.dispatch:
                r = time_case(mesh, s, l, args.reps, case_s, args.seed, log, not args.no_pass_times, mode)
                r["table build s"] = mesh["build_s"]
                rows.append(r)
                save(rows)
        del mesh
        gc.collect()
    md = save(rows, final=True)
    print()
    print(md, flush=True)
    return 0


# -- checks ----------------------------------------------------------------------------------------
def _edge_mask(view_pos, radius, W, H, half_extent, ortho, tol=1e-5):
    """Subpixels whose centre ray is within tol·r² of some disc's edge (or nearly perpendicular to
    a centre's direction): there float32 and float64 may decide differently."""
    hx, hy = half_extent
    px = ((np.arange(W) + 0.5) / W * 2.0 - 1.0) * hx
    py = ((np.arange(H) + 0.5) / H * 2.0 - 1.0) * hy
    X, Y = np.meshgrid(px, py)
    mask = np.zeros((H, W), dtype=bool)
    if not ortho:
        d = np.stack([X, Y, -np.ones_like(X)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
    for c, r in zip(np.asarray(view_pos, np.float64), np.asarray(radius, np.float64)):
        if not -c[2] > 0:
            continue
        if ortho:
            d2 = (X - c[0]) ** 2 + (Y - c[1]) ** 2
            mask |= np.abs(d2 - r * r) <= tol * r * r
        else:
            cr = np.cross(c, d)
            d2 = np.einsum("hwk,hwk->hw", cr, cr)
            dot = np.einsum("hwk,k->hw", d, c)
            mask |= (np.abs(d2 - r * r) <= tol * r * r) | (np.abs(dot) <= 1e-6 * np.linalg.norm(c))
    return mask


def _read_uint(tex) -> np.ndarray:
    buf = tex.read()
    buf.dimensions = tex.width * tex.height
    return np.asarray(buf, dtype=np.uint32).reshape(tex.height, tex.width).copy()


def gpu_list_splat(shaders, lsplat, c, r, ids, W, H, tiles_x, tiles, tile, half_extent, ortho):
    """The list splat of given particles into tile ``tile`` through the Blender API (the shim), as
    the host runs the streaming splat: pass 0 (depths, tentative ids, ties counted), then the ids
    reset and the exact id pass 1. Returns the whole tiled images: depth, pass-0 ids, exact ids,
    flags."""
    import gpu

    E = HOST.ensemble
    TW, TH = tiles_x * W, -(-tiles // tiles_x) * H
    t_depth = gpu.types.GPUTexture((TW, TH), format="R32UI")
    t_id = gpu.types.GPUTexture((TW, TH), format="R32UI")
    t_flags = gpu.types.GPUTexture((2, tiles), format="R32UI")  # (ties, mismatches) per tile, or in row 0
    t_flags.clear(format="UINT", value=(0,))
    hit = gpu.types.GPUTexture((1, 1), format="R32F")
    hit.clear(format="FLOAT", value=(0.0,))
    n = len(c)
    lst = np.zeros((n, 4), np.float32)
    lst[:, :3], lst[:, 3] = c, r
    halves = np.zeros((n, 4), np.float64)
    halves[:, 0], halves[:, 1] = ids >> 16, ids & 0xFFFF
    t_list, t_list_id = E.table_texture(lst), E.table_texture(halves)
    hx, hy = half_extent

    mask = gpu.types.GPUTexture((tiles, 1), format="R32F")  # tiles of the exact id pass: all
    mask.clear(format="FLOAT", value=(1.0,))

    # the interface of these kernels is still moving: bind what each one declares
    def sampler(s, name, tex):
        if name in s._samplers:
            s.uniform_sampler(name, tex)

    def ints(s, name, value):
        if name in s._push:
            s.uniform_int(name, value)

    def init(ids_only):
        s = shaders.init
        s.bind()
        sampler(s, "t_surf_hit", hit)
        sampler(s, "t_mask", mask)
        s.image("img_depth", t_depth)
        s.image("img_id", t_id)
        ints(s, "TileParams", (tiles_x, tiles, W, H))
        s.uniform_int("Params", (TW, TH, 0, 1 if ids_only else 0))
        gpu.compute.dispatch(s, math.ceil(TW / E.GROUP), math.ceil(TH / E.GROUP), 1)

    def splat(pass_):
        s = lsplat
        s.bind()
        sampler(s, "t_list", t_list)
        sampler(s, "t_list_id", t_list_id)
        sampler(s, "t_mask", mask)
        s.image("img_depth", t_depth)
        s.image("img_id", t_id)
        s.image("img_flags", t_flags)
        s.uniform_float("ProjParams", (hx, hy, 0.0, 0.0))
        s.uniform_float("ViewParams", (float(W), float(H), 1.0 if ortho else 0.0, 0.0))
        s.uniform_int("StreamParams", (0, 0, 1, pass_))
        s.uniform_int("TileParams", (tiles_x, tiles, 0, 2))
        s.uniform_int("ListParams", (n, tile, 0, 0))
        gpu.compute.dispatch(s, *E.dispatch_groups(-(-n // E.SPLAT_GROUP)), 1)

    init(False)
    splat(0)
    depth0, id0 = _read_uint(t_depth), _read_uint(t_id)
    flags = _read_uint(t_flags).sum(axis=0)
    init(True)
    splat(1)
    depth1, id1 = _read_uint(t_depth), _read_uint(t_id)
    return depth0, id0, depth1, id1, flags


def _particles(rng, n, ortho, hx, hy, W):
    """n view-space particles: centres some off screen, radii 0.3..6 subpixels, exact depth ties
    (overlapping pairs at one depth, exact duplicates), one behind the eye and one on its plane."""
    ndc = rng.uniform(-1.25, 1.25, (n, 2))
    depth = rng.uniform(1.0, 3.0, n)
    foot = 2.0 * hx / W * (1.0 if ortho else depth)  # subpixel size at the particle
    r = foot * rng.choice([0.3, 0.5, 0.71, 1.0, 1.7, 3.0, 6.0], n)
    if ortho:
        c = np.stack([ndc[:, 0] * hx, ndc[:, 1] * hy, -depth], axis=1)
    else:
        c = np.stack([ndc[:, 0] * hx * depth, ndc[:, 1] * hy * depth, -depth], axis=1)
    for a in range(0, 60, 2):
        c[a + 1, 2] = c[a, 2]
        c[a + 1, :2] = c[a, :2] + rng.uniform(-0.7, 0.7, 2) * r[a]
    for a in range(60, 80, 2):
        c[a + 1], r[a + 1] = c[a], r[a]
    c[80, 2], c[81, 2] = 0.5, 0.0
    return c, r


def check_list_splat(log) -> bool:
    E = HOST.ensemble
    shaders = E.StreamShaders()
    lsplat = E.StreamShaders.list_splat()
    rng = np.random.default_rng(12345)
    ok = True
    W, H, tiles_x, tiles, tile = 48, 40, 3, 5, 4
    for case in ("persp", "ortho", "persp, near the eye"):
        ortho = case == "ortho"
        hx = 1.5 if ortho else 0.45
        hy = hx * H / W
        n = 320
        c, r = _particles(rng, n, ortho, hx, hy, W)
        if case == "persp":  # a wide cone of rays off the axis, nearer than the rest: hides a part
            c[82], r[82] = (0.3, 0.0, -0.5), 0.2
        elif case != "ortho":  # a disc around the eye (covers every ray) and one just beside it
            c[82], r[82] = (0.01, -0.02, -0.03), 0.08
            c[83], r[83] = (0.05, 0.0, -0.06), 0.07
        ids = np.unique(rng.integers(1, 0xFFFFFFF0, 2 * n, dtype=np.int64))
        ids = rng.permutation(ids)[:n].astype(np.uint32)  # distinct, in random order
        ids[[5, 62]] = [0, 0xFFFFFFFE]
        c = c.astype(np.float32)
        r = r.astype(np.float32)
        d0, i0, d1, i1, flags = gpu_list_splat(shaders, lsplat, c, r, ids, W, H, tiles_x, tiles, tile, (hx, hy), ortho)
        ox, oy = (tile % tiles_x) * W, (tile // tiles_x) * H
        gd, gi, gi0 = d1[oy:oy + H, ox:ox + W], i1[oy:oy + H, ox:ox + W], i0[oy:oy + H, ox:ox + W]
        cd, ci = streaming.splat_cpu(c.astype(np.float64), r.astype(np.float64), ids, W, H, (hx, hy), ortho)
        edge = _edge_mask(c, r, W, H, (hx, hy), ortho)
        bad = ((gd != cd) | (gi != ci)) & ~edge
        depth_kept = bool(np.array_equal(d0, d1))
        outside = np.ones(d1.shape, dtype=bool)
        outside[oy:oy + H, ox:ox + W] = False
        spill = int(np.sum((d1 != 0x7F7FFFFF)[outside]) + np.sum((i1 != streaming.NO_ID)[outside]))
        covered = int(np.sum(ci != streaming.NO_ID))
        pairs = [(a, a + 1) for a in range(0, 80, 2)]
        both = int(sum(np.any(np.isin(ci, ids[list(p)]) & (cd == np.float32(-c[p[0], 2]).view(np.uint32)))
                       for p in pairs))
        tent = int(np.sum((gi0 != ci) & ~edge))
        ties_expected = case != "persp, near the eye"
        this_ok = (not bad.any() and spill == 0 and depth_kept and edge.mean() < 0.02 and covered > 0.3 * W * H
                   and (flags[0] > 0 or not ties_expected))
        log(f"  list splat {case}: {n} particles, {covered}/{W * H} subpixels covered, "
            f"{int(bad.sum())} differ from splat_cpu (depth bits or id), {int(edge.sum())} excluded at disc edges, "
            f"{spill} written outside tile {tile}, {both}/40 tie groups visible; flags (ties, mismatches) "
            f"{flags.tolist()}, tentative pass-0 ids differing {tent}: {'ok' if this_ok else 'FAIL'}")
        if bad.any():
            ys, xs = np.nonzero(bad)
            for y, x in list(zip(ys, xs))[:5]:
                log(f"    subpixel ({x}, {y}): GPU depth {gd[y, x]:#x} id {gi[y, x]:#x}, "
                    f"CPU depth {cd[y, x]:#x} id {ci[y, x]:#x}")
        ok &= this_ok
    return ok


def slab_volume(alpha: float, ul: float, thick: float, half: float, n=(10, 10, 3)):
    """A jittered box [−half, half]² × [−thick/2, thick/2] of tetrahedra with a constant field and a
    constant-opacity TF (α per unit_length ul)."""
    g = grid_nodes((-half, -half, -thick / 2), (half, half, thick / 2), n, jitter=0.15, seed=3)
    pts, tets = grid_tets(g)
    mesh, fld = tet_volume(pts, tets, np.full(len(pts), 0.5))
    tf = core.transfer_function.TransferFunction.from_colormap("viridis", (0.0, 1.0), opacity=alpha, unit_length=ul)
    return streaming.StreamVolume.build(mesh, fld, tf, center=np.zeros(3)), tf


def check_slab(log, ortho: bool, ls: int, size: int, reps: int = 256, batch: int = 16) -> bool:
    E = HOST.ensemble
    alpha, ul, thick, half = 0.3, 0.25, 0.5, 1.0
    vol, tf = slab_volume(alpha, ul, thick, half)
    Camera = core.camera.Camera
    if ortho:
        cam = Camera("ortho", position=[0.0, 0.0, 4.0], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0],
                     ortho_scale=1.5, width=size, height=size)
    else:  # the frustum stays inside the slab's sides: hx·(4 + thick/2) + r < half
        cam = Camera("persp", position=[0.0, 0.0, 4.0], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0],
                     fov_deg=2.0 * math.degrees(math.atan(0.2)), width=size, height=size)
    mv = cam.view_matrix(np.zeros(3))
    draw = E.StreamDraw(vol, mv, light_object(mv))
    er = E.EnsembleRenderer([draw], cam, 1.0, 10.0, ls, shading="lambert", seed=7)
    tau_l = -math.log1p(-alpha) / ul * thick
    if ortho:
        expect = 1.0 - math.exp(-tau_l)
    else:  # mean over the subpixel centre rays of 1 − exp(−τ L |d|/|d_z|)
        hx, hy = cam.half_extent
        Wd = size * ls
        px = ((np.arange(Wd) + 0.5) / Wd * 2.0 - 1.0) * hx
        py = ((np.arange(Wd) + 0.5) / Wd * 2.0 - 1.0) * hy
        X, Y = np.meshgrid(px, py)
        expect = float(np.mean(1.0 - np.exp(-tau_l * np.sqrt(1.0 + X * X + Y * Y))))
    prev = np.zeros(4)
    batch_means = []
    while er.repetitions < reps:
        er.step(batch)
        tot = er.image().rgba.astype(np.float64).mean(axis=(0, 1)) * er.repetitions
        batch_means.append((tot - prev) / batch)
        prev = tot
    bm = np.array(batch_means)
    mean_a = float(bm[:, 3].mean())
    se = float(bm[:, 3].std(ddof=1) / math.sqrt(len(bm)))
    z = (mean_a - expect) / se if se > 0 else float("inf")
    rgb = prev[:3] / prev[3]
    want_rgb = tf.color(0.5)
    rgb_err = float(np.max(np.abs(rgb - want_rgb)))
    first = er.image().rgba.copy()
    cands = er.candidates / er.repetitions
    exact = getattr(er, "exact_id_passes", 0)
    er.reset()
    er.step(reps)
    same = bool(np.array_equal(er.image().rgba.view(np.uint32), first.view(np.uint32)))
    ok = abs(z) <= 4.0 and rgb_err < 2e-4 and same and se > 0
    log(f"  slab {'ortho' if ortho else 'persp'} {size}² Ls {ls}: mean alpha {mean_a:.5f} ± {se:.5f} "
        f"(s.e. of {len(bm)} batch means), analytic {expect:.5f}, z = {z:+.2f}; colour/alpha "
        f"{np.round(rgb, 5).tolist()} vs TF {np.round(want_rgb, 5).tolist()} (max err {rgb_err:.1e}); "
        f"{reps} reps, K {er.K}, {cands:,.0f} candidates/rep, exact-id tiles {exact}; "
        f"same seed, same image bit for bit: {same}: {'ok' if ok else 'FAIL'}")
    del er
    gc.collect()
    return ok


def check_split(log, n: int = 14, size: int = 40, reps: int = 256) -> bool:
    """The box as one volume and as two (split along x, as the 20M case is): the same image in
    expectation. Per-pixel z² of the difference of the two means averages ≈ 1 (alpha channel),
    and the image means agree within 4 standard errors."""
    E = HOST.ensemble
    cells = 6 * n ** 3
    ul = math.sqrt(3.0) / cells ** (1.0 / 3.0)
    out = []
    for parts in (1, 2):
        vols = box_volumes(n, parts)
        lo = min(float(f.values.min()) for _, f, _ in vols)
        hi = max(float(f.values.max()) for _, f, _ in vols)
        tf = make_tf(lo, hi, ul)
        bounds = np.array([[-0.5] * 3, [0.5] * 3])
        cam = core.camera.frame_bounds(bounds, size, size)
        draws = []
        for mesh, fld, center in vols:
            mv = cam.view_matrix(center)
            draws.append(E.StreamDraw(streaming.StreamVolume.build(mesh, fld, tf, center=center), mv, light_object(mv)))
        er = E.EnsembleRenderer(draws, cam, 0.1, 10.0, 1, shading="lambert", seed=11 + parts)
        er.step(reps)
        img = er.image()
        out.append((img.rgba[..., 3].astype(np.float64), img.error[..., 3].astype(np.float64),
                    er.candidates / er.repetitions))
        del er
    (m1, e1, c1), (m2, e2, c2) = out
    var = e1 ** 2 + e2 ** 2
    sel = var > 0
    z2 = float(np.mean((m1 - m2)[sel] ** 2 / var[sel]))
    gz = float((m1.mean() - m2.mean()) / math.sqrt(var.sum()) * m1.size)
    ok = 0.6 < z2 < 1.6 and abs(gz) < 4.0 and bool(sel.sum() > 0.2 * m1.size)
    log(f"  one volume vs two ({6 * n ** 3:,} tets, {size}², {reps} reps): mean alpha {m1.mean():.4f} vs {m2.mean():.4f} "
        f"(z = {gz:+.2f} if pixels were independent), mean per-pixel z² {z2:.3f} over {int(sel.sum())} pixels, "
        f"candidates/rep {c1:,.0f} vs {c2:,.0f}: {'ok' if ok else 'FAIL'}")
    gc.collect()
    return ok


def run_check(log) -> int:
    log(f"check on GL renderer: {HOST.renderer} | {HOST.vendor} | {HOST.version}"
        f"{'  (software rasteriser: NOT a GPU)' if HOST.software else ''}")
    t0 = time.perf_counter()
    ok = check_list_splat(log)
    ok &= check_slab(log, ortho=True, ls=1, size=64)
    ok &= check_slab(log, ortho=False, ls=2, size=32)
    ok &= check_split(log)
    log(f"check {'passed' if ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s")
    return 0 if ok else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="run the correctness checks first")
    p.add_argument("--tets", type=float, nargs="*", default=None, help="tetrahedra counts (e.g. 1e6 4.4e6 2e7)")
    p.add_argument("--size", type=int, nargs="+", default=[256], help="image sizes (square, pixels)")
    p.add_argument("--ls", type=int, nargs="+", default=[1], help="subpixel levels")
    p.add_argument("--reps", type=int, default=64, help="timed repetitions per case, at least 3 batches of K")
    p.add_argument("--case-s", type=float, default=20.0, help="seconds of timing per case (after 3 batches)")
    p.add_argument("--budget-s", type=float, default=1e9, help="total seconds; meshes that would not fit are skipped")
    p.add_argument("--build-rate", type=float, default=5.0, help="first guess of mesh + tables, s per 1M tets")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--dispatch", nargs="+", choices=("host", "K"), default=["host"],
                   help="dispatch sizes: the host's own (adaptive, from 1 up to K) and/or always K")
    p.add_argument("--no-pass-times", action="store_true", help="skip the batch timed per kernel")
    p.add_argument("--markdown", help="also write the Markdown table here")
    p.add_argument("--json", help="write the rows as JSON here")
    p.add_argument("--note", default="", help="a paragraph under the header of the Markdown output")
    args = p.parse_args(argv)
    shown, skip = [], False  # the command as run, less the output paths and the note
    for a in (argv if argv is not None else sys.argv[1:]):
        if skip:
            skip = False
        elif a in ("--note", "--markdown", "--json"):
            skip = True
        elif not a.startswith(("--note=", "--markdown=", "--json=")):
            shown.append(a)
    args.command = shlex.join(["python", "bench/gpu/harness.py"] + shown)
    if not args.check and not args.tets:
        p.error("nothing to do: give --check and/or --tets")

    def log(msg):
        print(msg, flush=True)

    _setup()
    rc = 0
    if args.check:
        rc = run_check(log)
    if args.tets:
        rc |= run_timing(args, log)
    return rc


if __name__ == "__main__":
    sys.exit(main())
