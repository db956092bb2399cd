"""Benchmark of the end-to-end pipeline (issue 2): particle generation and GPU render time.

For the demo and bluntfin_tet.vtu, with the default camera framing the volume, at 512² and
Ls = 1: generation rate (particles/s, cells/s per repetition) and render time per repetition,
taken as the slope between Lr = 8 and Lr = 32 renders (so fixed start-up costs drop out),
median of 3. Writes bench/results/pipeline.{md,json}.

Run: ``.venv/bin/python bench/bench_pipeline.py`` (or ``make bench``).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import pbvr_scene, REAL, ROOT, machine, machine_text, median_time, save, table  # noqa: E402

CASES = [
    ("demo", os.path.join(ROOT, "assets", "demo.vtu"), "density", [(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], 0.1),
    ("bluntfin_tet", os.path.join(REAL, "bluntfin_tet.vtu"), "Density", None, None),
]
SIZE = 512


def main():
    import bpy

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import sampling
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    pbvr.register()
    rows, gpu_name = [], None
    for name, path, field, points, unit in CASES:
        if not os.path.exists(path):
            print(f"skip {name}: {path} missing")
            continue
        mesh = read_mesh(path)
        f = mesh.scalar_field(field)
        lo, hi = f.range
        ul = unit or mesh.default_unit_length()
        if points is None:  # KVS's bluntfin example: opacity ramp 0 -> 0.1 over the range
            points = [(lo, 0.0), (hi, 0.1)]
        tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=points, unit_length=ul)
        cam = C.frame_bounds(mesh.bounds, SIZE, SIZE)
        r = C.quantize_radius(C.auto_radius(cam, mesh.bounds, 1))
        t0 = time.perf_counter()
        sampler = sampling.ParticleSampler(mesh, f, tf, r)
        prep = time.perf_counter() - t0
        gen_t, parts = median_time(lambda: sampler.generate(32, seed=1))
        per_rep = parts.count / 32
        row = {"data": name, "cells": mesh.n_cells, "active cells": sampler.n_active_cells,
               "radius": r, "particles/rep": per_rep, "prepare s": prep,
               "generate particles/s": parts.count / gen_t, "generate cells/s": 32 * mesh.n_cells / gen_t,
               "bytes/particle": parts.nbytes_per_particle()}
        times = {}
        for lr in (8, 32):
            scene, _ = pbvr_scene(path, field, tf, cam, mesh.center, lr, 1, r)
            api.render(scene)  # warm: particles cached, shaders compiled
            times[lr], img = median_time(lambda: api.render(scene))
        from common import gpu_renderer

        gpu_name = gpu_name or "llvmpipe (Mesa, OpenGL)"  # the engine's GPU; see BLENDER_NOTES
        row["render s (Lr=32)"] = times[32]
        row["render s/rep"] = (times[32] - times[8]) / 24
        row["fixed s"] = times[8] - 8 * row["render s/rep"]
        row["load"] = os.getloadavg()[0]
        rows.append(row)
        print(row, flush=True)
    m = machine()
    cols = ["data", "cells", "active cells", "radius", "particles/rep", "prepare s", "generate particles/s",
            "generate cells/s", "bytes/particle", "render s (Lr=32)", "render s/rep", "fixed s", "load"]
    md = (f"# Pipeline benchmark ({SIZE}², Ls = 1)\n\nMachine: {machine_text(m)}; GPU: {gpu_name}; {m['date']}.\n\n" + table(rows, cols) + "\n\n"
          "Generation is repetition 0..31 of Poisson thinning (median of 3); cells/s counts every cell of "
          "the mesh once per repetition. Render time per repetition is the slope between Lr = 8 and 32 "
          "(median of 3 each, particles already generated), so it holds the clear, the ranged draw and "
          "the accumulate dispatch; 'fixed' is the rest (shader compile, upload, read-back).\n")
    save("pipeline", {"machine": m, "gpu": gpu_name, "rows": rows}, md)
    print(md)


if __name__ == "__main__":
    main()
