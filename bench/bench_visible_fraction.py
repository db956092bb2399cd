"""Cost against the visible part of the mesh (issue 5): with opacity 0 over most of the mesh,
generation and rendering must scale with the visible part, not with the mesh.

A generated ~1.0M-tetrahedron box (Kuhn split of 56³ cubes) with the field s = x in [0, 1]; the
opacity is a constant 0.3 for s > 1 − f and 0 below, so a fraction f of the cells is visible. For
each f: sampler preparation (per-cell bounds over the whole mesh, paid once per TF), generation of
16 repetitions, particles, and the GPU render of those repetitions at 256² (median of 3, after a
warm-up). Writes bench/results/visible_fraction.{md,json}.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import pbvr_scene, machine, machine_text, median_time, save, table  # noqa: E402

N = 56  # 6·56³ ≈ 1.05M tetrahedra


def build(tmp):
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
    from conftest import box_tets, save_tets

    pts, tets = box_tets((0, 0, 0), (1, 1, 1), n=(N, N, N))
    return save_tets(os.path.join(tmp, "box.vtu"), pts, tets, point_data={"s": pts[:, 0].copy()}), len(tets)


def main():
    import tempfile

    import bpy

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import sampling
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    pbvr.register()
    tmp = tempfile.mkdtemp()
    path, n_cells = build(tmp)
    mesh = read_mesh(path)
    f = mesh.scalar_field("s")
    cam = C.Camera("persp", position=[2.6, -2.1, 1.9], target=[0.5, 0.5, 0.5], up=[0, 0, 1], fov_deg=30,
                   width=256, height=256)
    r = C.quantize_radius(C.auto_radius(cam, mesh.bounds, 1))
    rows = []
    for frac in (1.0, 0.3, 0.1, 0.03, 0.01):
        edge = 1.0 - frac
        tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0), (edge, 0), (edge + 1e-9, 0.3), (1, 0.3)],
                                            unit_length=0.02)
        prep, sampler = median_time(lambda: sampling.ParticleSampler(mesh, f, tf, r), repeat=1)
        gen, parts = median_time(lambda: sampler.generate(16, seed=1))
        scene, _ = pbvr_scene(path, "s", tf, cam, mesh.center, 16, 1, r)
        api.render(scene)
        rend, img = median_time(lambda: api.render(scene))
        rows.append({"visible fraction": frac, "active cells": sampler.n_active_cells, "particles": parts.count,
                     "prepare s": prep, "generate s (Lr=16)": gen, "render s (Lr=16)": rend,
                     "generate s per 1M particles": gen / max(parts.count, 1) * 1e6, "load": os.getloadavg()[0]})
        print(rows[-1], flush=True)
    m = machine()
    cols = list(rows[0].keys())
    md = (f"# Cost against the visible part of the mesh\n\n{n_cells:,} tetrahedra, 256², Lr = 16, Ls = 1, "
          f"radius {r:.4g}. Machine: {machine_text(m, memory=False)}; GPU: llvmpipe; {m['date']}.\n\n"
          + table(rows, cols) + "\n\nThe sampler's preparation (per-cell scalar bounds and ρ_max over all cells) is "
          "the only cost that grows with the whole mesh; generation and rendering follow the active cells and "
          "the particles (Poisson candidates are drawn only in cells with ρ_max > 0).\n")
    save("visible_fraction", {"machine": m, "cells": n_cells, "rows": rows}, md)
    print(md)


if __name__ == "__main__":
    main()
