"""The CPU engine (core/cpu_engine.py, numba) against the llvmpipe streaming path, per repetition,
in one run and one process.

Data: jittered tetrahedral boxes with the two-Gaussian-blob field of bench_streaming.py (n³
hexahedra × 6 tetrahedra: n = 14, 32, 56, 90 → 16k, 197k, 1.05M, 4.37M tets), built in memory.
Scene: bench_streaming's (viridis, opacity ramp 0 → 0.3, default unit length, ``frame_bounds``
camera), at 256² and 512², Ls 1 and 2, Lambert shading, seed 1, automatic radius. Both paths read
the same view tables per (mesh, size, Ls); the per-camera cost is timed both ways: numpy
(``streaming.view_tables``) and compiled (``cpu_engine.view_tables``, what renders use; the same
tables).

- CPU engine: hash block counts in the kernel, numba's threads (2 here), default repetitions
  per task; one warm-up batch, then N repetitions timed (N for about 2 s).
- llvmpipe: ``ensemble.EnsembleRenderer`` with K = 8 tiles per dispatch (bench_streaming's choice
  at 256²: the best K on this machine), one warm-up step of K, then N repetitions timed.
- the two alternate: CPU, GPU, CPU; the CPU row is the better of its two timings (the machine is
  shared: each timing's 1-min load is recorded).

Compile time: a child process imports the kernels, builds a 48-tet box's view tables compiled and
renders a repetition, with an empty numba cache directory (first compile), then a second child with
that cache (cached load).

Writes bench/results/cpu.{md,json}. Run: ``.venv/bin/python bench/bench_cpu.py`` (``--quick``: the
two small meshes only).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import commit, gpu_renderer, load_span, machine, save, table  # noqa: E402
from bench_streaming import box_tets, scene_tf_camera  # noqa: E402

sys.path.append(os.path.join(os.path.dirname(os.path.abspath(__file__)), "gpu"))
from blob_field import blobs  # noqa: E402

SIZES, LEVELS, SEED = (256, 512), (1, 2), 1
BOXES = {"box16k": 14, "box197k": 32, "box1m": 56, "box4m": 90}
GPU_TILES = 8
TARGET_S = 1.5
LLVMPIPE_ISSUE_MCAND_S = 3.4  # llvmpipe's splat at 1M tets in bench/results/streaming.md
BUNYK_NEXT_S = {"box1m": 1.46, "box4m": 3.69}  # PEERS.md, 2026-12-22 (not this run)
EQUAL_ERROR_M = 1550  # repetitions for Bunyk's RMSE at Ls 1 (PEERS.md)

COMPILE_CHILD = r"""
import sys, time, numpy as np
t0 = time.perf_counter()
from pbvr.addon.core import cpu_engine
cpu_engine.set_cache_dir(sys.argv[1])
sys.path.insert(0, sys.argv[2])
from conftest import box_tets
from pbvr.addon.core import camera as C, streaming
from pbvr.addon.core.mesh import VolumeMesh
from pbvr.addon.core.transfer_function import TransferFunction
pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(2, 2, 2))
mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))}, point_data={"s": pts[:, 0]})
tf = TransferFunction.from_colormap("viridis", (-1, 1), opacity=0.3, unit_length=0.5)
cam = C.frame_bounds(mesh.bounds, 32, 32)
class D: pass
d = D(); d.volume = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
d.model_view = cam.view_matrix(mesh.center); d.light_object = np.array([0, 0, 1.0]); d.radius = 0.0
d.optical_depth_cut = streaming.OPTICAL_DEPTH_CUT; d.clip = None
d.view = cpu_engine.view_tables(d.volume, d.model_view, cam.half_extent, False, 32)
t1 = time.perf_counter()
e = cpu_engine.CpuEngine([d], cam, 1, shading="lambert", seed=1)
e.step(1)
print(time.perf_counter() - t1, t1 - t0)
"""


def compile_times(log) -> dict:
    """First compile (empty cache folder) and cached load, each in a fresh process: the seconds from
    the engine's construction to its first repetition done."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = {}
    with tempfile.TemporaryDirectory(prefix="pbvr_numba_") as cache:
        for name in ("first_compile_s", "cached_s"):
            r = subprocess.run([sys.executable, "-c", COMPILE_CHILD, cache, os.path.join(root, "tests")],
                               capture_output=True, text=True, env=dict(os.environ))
            if r.returncode:
                raise RuntimeError(r.stderr[-2000:])
            out[name] = float(r.stdout.split()[0])
            log(f"  {name}: {out[name]:.2f} s (load {os.getloadavg()[0]:.2f})")
    return out


class Draw:
    def __init__(self, vol, mv, view):
        from pbvr.addon.core import streaming

        self.volume, self.model_view, self.view = vol, mv, view
        self.light_object = np.array([0.0, 0.0, 1.0])
        self.radius, self.optical_depth_cut, self.clip = 0.0, streaming.OPTICAL_DEPTH_CUT, None


def _timed_steps(r, cap: int, finish=None) -> tuple[int, float, float]:
    """A warm-up batch of r.K repetitions, then n (about TARGET_S seconds' worth, r.K to cap) timed
    from a reset: (n, seconds, the higher 1-min load of start and end)."""
    t0 = time.perf_counter()
    r.step(r.K)
    warm = (time.perf_counter() - t0) / r.K
    n = int(max(r.K, min(cap, TARGET_S / max(warm, 1e-5))))
    r.reset()
    l0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    r.step(n)
    if finish is not None:
        finish()
    return n, time.perf_counter() - t0, max(l0, os.getloadavg()[0])


def time_cpu(draw, cam, ls: int) -> dict:
    from pbvr.addon.core import cpu_engine

    t0 = time.perf_counter()
    e = cpu_engine.CpuEngine([draw], cam, ls, shading="lambert", seed=SEED)
    setup = time.perf_counter() - t0
    n, dt, load = _timed_steps(e, 2048)
    return {"ms_rep": 1e3 * dt / n, "mcand_s": e.candidates / dt / 1e6, "cand_rep": e.candidates / n, "reps": n,
            "setup_s": setup, "threads": e.threads, "reps_per_task": e.R, "load": load}


def time_gpu(draw, cam, near, far, ls: int) -> dict:
    from pbvr.addon.render import ensemble, gpu_context

    def fn():
        d = ensemble.StreamDraw(draw.volume, draw.model_view, draw.light_object, view=draw.view)
        t0 = time.perf_counter()
        r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="lambert", seed=SEED, max_tiles=GPU_TILES)
        setup = time.perf_counter() - t0
        n, dt, load = _timed_steps(r, 1024, finish=r.image)  # image() waits for the GPU
        return {"ms_rep": 1e3 * dt / n, "mcand_s": r.candidates / dt / 1e6, "cand_rep": r.candidates / n, "reps": n,
                "setup_s": setup, "K": r.K, "load": load}

    return gpu_context.run(fn)


def _best_of(fn, n: int = 3):
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        v = fn()
        out.append(time.perf_counter() - t0)
    return v, min(out)


def run_box(name: str, n: int, log, sizes=SIZES, levels=LEVELS) -> list[dict]:
    from pbvr.addon.core import cpu_engine, streaming
    from pbvr.addon.core.mesh import VolumeMesh

    t0 = time.perf_counter()
    pts, tets = box_tets(n)
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"density": blobs(pts)})
    tf, _ = scene_tf_camera(mesh, "density", sizes[0])
    t1 = time.perf_counter()
    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("density", None), tf)
    streaming.interior_depths(vol)  # per volume, not per camera
    t2 = time.perf_counter()
    log(f"{name}: {len(tets):,} tets, mesh {t1 - t0:.1f} s, static tables {t2 - t1:.1f} s")
    rows = []
    for size in sizes:
        _, cam = scene_tf_camera(mesh, "density", size)
        mv = cam.view_matrix(mesh.center)
        near, far = cam.clip_range(mesh.bounds)
        ortho = cam.type == "ortho"
        for ls in levels:
            view, view_np = _best_of(lambda: streaming.view_tables(vol, mv, cam.half_extent, ortho, size * ls), 1)
            _, view_c = _best_of(lambda: cpu_engine.view_tables(vol, mv, cam.half_extent, ortho, size * ls))
            draw = Draw(vol, mv, view)
            log(f"  {size}² Ls {ls}: view tables numpy {view_np:.2f} s, compiled {view_c:.3f} s, "
                f"{view.n_blocks:,} blocks, Λ {view.expected_candidates:,.0f}")
            c1 = time_cpu(draw, cam, ls)
            log(f"    cpu  {c1['ms_rep']:.2f} ms/rep  {c1['mcand_s']:.1f} M cand/s  (load {c1['load']:.2f})")
            g = time_gpu(draw, cam, near, far, ls)
            log(f"    gpu  {g['ms_rep']:.2f} ms/rep  {g['mcand_s']:.2f} M cand/s  (load {g['load']:.2f})")
            c2 = time_cpu(draw, cam, ls)
            log(f"    cpu  {c2['ms_rep']:.2f} ms/rep  {c2['mcand_s']:.1f} M cand/s  (load {c2['load']:.2f})")
            c = min(c1, c2, key=lambda r: r["ms_rep"])
            row = {"data": name, "tets": len(tets), "size": size, "ls": ls, "static_s": t2 - t1, "view_s": view_np,
                   "view_compiled_s": view_c, "blocks": view.n_blocks, "cand_rep": view.expected_candidates,
                   "cpu": c, "cpu_runs": [c1, c2], "gpu": g, "speedup": g["ms_rep"] / c["ms_rep"]}
            if name in BUNYK_NEXT_S and size == 256 and ls == 1:
                row["cpu_frame_est_s"] = view_c + EQUAL_ERROR_M * c["ms_rep"] / 1e3
                row["gpu_frame_est_s"] = view_c + EQUAL_ERROR_M * g["ms_rep"] / 1e3
                row["bunyk_next_s"] = BUNYK_NEXT_S[name]
            rows.append(row)
    return rows


def markdown(rep: dict) -> str:
    m = rep["machine"]
    rows = []
    for r in rep["rows"]:
        c, g = r["cpu"], r["gpu"]
        rows.append({"data": r["data"], "tets": f"{r['tets']:,}", "size": f"{r['size']}²", "Ls": r["ls"],
                     "cand/rep": f"{r['cand_rep']:,.0f}", "CPU ms/rep": c["ms_rep"], "llvmpipe ms/rep": g["ms_rep"],
                     "CPU / llvmpipe speed": r["speedup"], "CPU Mcand/s": c["mcand_s"],
                     "llvmpipe Mcand/s": g["mcand_s"], "load (CPU, llvmpipe)": f"{c['load']:.2f}, {g['load']:.2f}",
                     "view tables s (numpy)": r["view_s"], "view tables s (compiled)": r["view_compiled_s"]})
    est = [{"data": r["data"], "view tables s (compiled)": r["view_compiled_s"],
            f"CPU frame at M {EQUAL_ERROR_M} (s)": r["cpu_frame_est_s"],
            f"llvmpipe frame at M {EQUAL_ERROR_M} (s)": r["gpu_frame_est_s"],
            "Bunyk next frame (PEERS.md) s": r["bunyk_next_s"],
            "CPU vs Bunyk": r["bunyk_next_s"] / r["cpu_frame_est_s"]} for r in rep["rows"] if "bunyk_next_s" in r]
    static = {}
    for r in rep["rows"]:
        static.setdefault(r["data"], r["static_s"])
    ct = rep["compile"]
    L = ["# The CPU engine against the llvmpipe streaming path\n",
         f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; GPU: {rep['gpu']}; Python {m['python']}, "
         f"numba {rep['numba']}, llvmlite {rep['llvmlite']}, numpy {rep['numpy']}; {m['date']}; commit {rep['commit']}. "
         f"Load average (1/5/15 min) {load_span(rep)}; {rep['seconds'] / 60:.1f} min in all. The machine is "
         "shared by several sessions: per-timing 1-min loads are in the table; a load above 2 on 2 cores means the "
         "timings had less than the whole machine.\n",
         f"Scene: jittered blob boxes (bench_streaming.py), viridis, opacity ramp 0 → 0.3, frame_bounds camera, "
         f"Lambert, seed {SEED}, automatic radius; the same view tables for both paths. CPU engine: "
         f"{rep['rows'][0]['cpu']['threads']} threads, block counts from the hash in the kernel; the better of two "
         f"timings (before and after llvmpipe's). llvmpipe: EnsembleRenderer, K = {GPU_TILES} tiles per dispatch. "
         f"ms/rep = seconds for N repetitions / N after a warm-up (N for about {TARGET_S:g} s). View tables: one "
         "numpy build, the best of three compiled builds (the same tables); static tables (per volume, with the "
         "interior depths): " + ", ".join(f"{k} {v:.1f} s" for k, v in static.items()) + ".\n",
         "## Per repetition\n",
         table(rows, list(rows[0])), "",
         f"Goal: ≥ 30 M candidates/s on these two cores (llvmpipe: ~{LLVMPIPE_ISSUE_MCAND_S} M/s in streaming.md).\n",
         "## Compile time (a fresh process, a 48-tet box, construction to the first repetition)\n",
         f"First compile (empty numba cache): {ct['first_compile_s']:.1f} s; from the cache: {ct['cached_s']:.2f} s "
         f"(load {rep['compile_load']:.2f}).\n"]
    if est:
        L += ["## A frame at Bunyk's error, estimated (256², Ls 1)\n",
              f"Compiled view tables (this run) + {EQUAL_ERROR_M} repetitions × ms/rep (this run), against the Bunyk "
              "caster's next frame from shared/PEERS.md (2026-12-22, another run: a ratio across runs, not a "
              "measurement side by side).\n", table(est, list(est[0])), ""]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    import bpy  # noqa: F401  (Blender's GPU module for the llvmpipe path)
    import llvmlite
    import numba

    import pbvr

    pbvr.register()
    t_start = time.time()

    def log(msg):
        print(f"[{time.time() - t_start:7.1f} s] {msg}", flush=True)

    rep = {"machine": machine(), "commit": commit(), "load_start": list(os.getloadavg()), "numba": numba.__version__,
           "llvmlite": llvmlite.__version__, "numpy": np.__version__, "sizes": SIZES, "levels": LEVELS, "seed": SEED}
    from pbvr.addon.render import gpu_context

    rep["gpu"] = gpu_context.run(gpu_renderer)
    log("compile times")
    rep["compile"] = compile_times(log)
    rep["compile_load"] = os.getloadavg()[0]
    boxes = dict(list(BOXES.items())[:2]) if args.quick else BOXES
    kw = {"sizes": SIZES[:1], "levels": LEVELS[:1]} if args.quick else {}
    rep["rows"] = [row for name, n in boxes.items() for row in run_box(name, n, log, **kw)]
    rep["load_end"] = list(os.getloadavg())
    rep["seconds"] = time.time() - t_start
    save("cpu" if not args.quick else "cpu_quick", rep, markdown(rep))
    print(markdown(rep))


if __name__ == "__main__":
    main()
