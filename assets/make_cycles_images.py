"""The README's Cycles pictures (issue 13): the demo volume path-traced in Cycles (diffuse look,
a sun, a ground plane that the volume shadows) next to the PBVR engine's render of the same view.

    .venv/bin/python assets/make_cycles_images.py [--size 256] [--samples 32] [--lr 16]

Writes ``assets/readme/cycles_lit.png`` (PBVR engine | Cycles emission | Cycles lit) and prints
the times and particle counts as one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "readme")
POSITION, TARGET = [3.4, -4.2, 2.4], [0.0, 0.0, 0.0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--lr", type=int, default=16)
    a = ap.parse_args()
    import bpy
    import numpy as np
    from mathutils import Vector
    from PIL import Image

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.core import exr
    from pbvr.addon.core.camera import Camera

    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    api.import_volume(os.path.join(HERE, "demo.vtu"), field="density", colormap="plasma",
                      opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    cam = Camera("persp", POSITION, TARGET, [0, 0, 1], fov_deg=40.0, width=a.size, height=a.size)
    api.set_scene_camera(scene, cam)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.shading, s.seed = a.lr, 2, "LAMBERT", 1
    t0 = time.perf_counter()
    engine = api.render(scene).rgba
    t_engine = time.perf_counter() - t0
    t0 = time.perf_counter()
    rep_e = cycles.setup(scene, lr=a.lr, samples=a.samples, seed=1, look="EMISSION", shading="LAMBERT")
    emission, t_emission = cycles.render(scene)
    # the lit scene: a ground plane under the volume, a sun from the upper left
    me = bpy.data.meshes.new("ground")
    me.from_pydata([(-30, -30, -1.05), (30, -30, -1.05), (30, 30, -1.05), (-30, 30, -1.05)], [], [(0, 1, 2, 3)])
    ground = bpy.data.objects.new("ground", me)
    mat = bpy.data.materials.new("ground")
    if mat.node_tree is None:
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.7, 0.7, 0.7, 1.0)
    me.materials.append(mat)
    scene.collection.objects.link(ground)
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 4.0
    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = Vector((-0.6, 0.5, 1.0)).normalized().to_track_quat("Z", "Y")
    scene.collection.objects.link(sun)
    rep_d = cycles.setup(scene, lr=a.lr, samples=a.samples, seed=1, look="DIFFUSE", film_transparent=False)
    scene.view_settings.view_transform = "Standard"
    lit, t_lit = cycles.render(scene)
    tiles = [exr.to_srgb8(img, (0.0, 0.0, 0.0)) for img in (engine, emission, lit)]
    os.makedirs(OUT, exist_ok=True)
    Image.fromarray(np.concatenate(tiles, axis=1), "RGB").save(os.path.join(OUT, "cycles_lit.png"), optimize=True)
    print(json.dumps({"size": a.size, "lr": a.lr, "samples": a.samples, "engine_s": round(t_engine, 2),
                      "cycles_emission_s": round(t_emission, 2), "cycles_lit_s": round(t_lit, 2),
                      "particles": rep_e["particles"], "bounces": rep_e["transparent_bounces"],
                      "lit_particles": rep_d["particles"], "setup_s": round(time.perf_counter() - t0, 2)}))


if __name__ == "__main__":
    main()
