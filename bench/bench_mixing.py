"""Benchmark of mixing (issue 6): render time of bluntfin_tet.vtu alone, with ~1M triangles of
semi-transparent surfaces, with 10k line segments, and with both, at 512², Lr = 16, Ls = 1
(median of 3 after a warm-up, particles cached). The triangles are a finely subdivided sphere
(opacity 0.4) around the fin; the lines are 100 streamlines of Velocity resampled to 10k segments.
Writes bench/results/mixing.{md,json}.
"""
from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import pbvr_scene, REAL, machine, median_time, save, table  # noqa: E402


def main():
    import bpy
    import pyvista as pv

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    pbvr.register()
    path = os.path.join(REAL, "bluntfin_tet.vtu")
    mesh = read_mesh(path)
    f = mesh.scalar_field("Density")
    lo, hi = f.range
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.0), (hi, 0.1)],
                                        unit_length=mesh.default_unit_length())
    cam = C.frame_bounds(mesh.bounds, 512, 512)
    r = C.quantize_radius(C.auto_radius(cam, mesh.bounds, 1))
    sphere = pv.Sphere(radius=3.0, center=mesh.center, theta_resolution=710, phi_resolution=710)
    tris = np.asarray(sphere.regular_faces).reshape(-1, 3)
    rows = []
    for case in ("volume only", "+ 1M triangles", "+ 10k line segments", "+ both"):
        scene, vol = pbvr_scene(path, "Density", tf, cam, mesh.center, 16, 1, r)
        n_tri = n_seg = 0
        if "triangles" in case or "both" in case:
            me = bpy.data.meshes.new("sphere")
            v = np.asarray(sphere.points) - mesh.center
            me.vertices.add(len(v))
            me.vertices.foreach_set("co", v.astype(np.float32).ravel())
            me.loops.add(tris.size)
            me.loops.foreach_set("vertex_index", tris.astype(np.int32).ravel())
            me.polygons.add(len(tris))
            me.polygons.foreach_set("loop_start", np.arange(0, tris.size, 3, dtype=np.int32))
            me.update(calc_edges=True)
            obj = bpy.data.objects.new("sphere", me)
            obj["pbvr_opacity"] = 0.4
            scene.collection.objects.link(obj)
            n_tri = len(tris)
        if "line" in case or "both" in case:
            from pbvr.addon.core import geometry
            from pbvr.addon.scene import surfaces

            seeds = geometry.cell_seeds(mesh, 100, seed=1)
            lines_obj = surfaces.streamlines_object(vol, "Velocity", seeds, line_width=2.0, opacity=0.8)
            n_seg = sum(max(len(s.points) - 1, 0) for s in lines_obj.data.splines)
        api.render(scene)
        t, img = median_time(lambda: api.render(scene))
        rows.append({"case": case, "triangles": n_tri, "line segments": n_seg,
                     "particles": img.meta["particles"], "render s (Lr=16)": t, "s/rep": t / 16,
                     "load": os.getloadavg()[0]})
        print(rows[-1], flush=True)
    m = machine()
    md = (f"# Mixing benchmark: bluntfin_tet.vtu with surfaces and lines (512², Lr = 16, Ls = 1)\n\n"
          f"Machine: {m['cpu']}, {m['cores']} cores; GPU: llvmpipe (Mesa); {m['date']}.\n\n"
          + table(rows, list(rows[0].keys())) + "\n\nSurfaces and lines are uploaded once per render and "
          "drawn in every repetition (stochastic transparency keeps or drops each fragment); the streamline "
          "count is what 100 seeds give on this mesh (the lines stop where the flow leaves the mesh).\n")
    save("mixing", {"machine": m, "rows": rows}, md)
    print(md)


if __name__ == "__main__":
    main()
