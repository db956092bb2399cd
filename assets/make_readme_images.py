"""The README's and docs' pictures, made by the project itself:

    .venv/bin/python assets/make_readme_images.py [--only bluntfin|viewport|legend|clipped ...]

* ``bluntfin.png`` (the README's first picture): real simulation data, ``bluntfin_tet.vtu`` from
  ``../shared/data/real`` next to the repository (``PBVR_REAL_DATA`` to point elsewhere; read in
  place, never copied into the project): Density as the volume, a semi-transparent isosurface of
  Density, the domain's boundary faintly and streamlines of Velocity seeded on two rows upstream,
  in one PBVR render (320², with the Density legend);
* ``viewport_moving.png`` / ``viewport_still.png``: the live viewport's stepper
  (``addon/render/viewport.py``) driven with a region-like camera, as the engine's ``view_draw`` drives it:
  the reduced-resolution ensemble while the view moves, then the refined one when it stops;
* ``legend.png``: ``python -m pbvr render ... --legend``;
* ``clipped.png``: ``python -m pbvr render ... --clip-plane``;
* ``two_fields.png``: coloured by the density gradient's x component, opacity from the density
  (``--opacity-expr a --opacity-curve a=density:...``);
* ``fused.png``: the demo and a rotated, shifted copy of it with its own TF, overlapping;
* ``depth_of_field.png``: three copies of the demo one behind the other, the camera's depth of
  field focused on the middle one (f-stop 0.05, six blades);
* ``dome_master.png``: a dome master, the 180° equidistant fisheye from inside the demo, looking up.

Everything is written to ``assets/readme/`` (256² images and the 320² ``bluntfin.png``, a few hundred
kB in all). Without the real data, a run of all pictures says so and makes the others.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from types import SimpleNamespace

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
OUT = os.path.join(HERE, "readme")
DEMO_TF = ["--field", "density", "--colormap", "plasma", "--opacity-points", "0.05,0,0.4,0.35,1.2,0.8",
           "--unit-length", "0.1"]
POSITION, TARGET = [3.4, -4.2, 2.4], [0.0, 0.0, 0.0]


def viewport(size: int = 256) -> list[str]:
    import bpy
    import numpy as np

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.render import gpu_context, viewport as vp
    from pbvr.addon.core import exr
    from pbvr.addon.core.camera import Camera

    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    api.import_volume(os.path.join(HERE, "demo.vtu"), field="density", colormap="plasma",
                      opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.viewport_divisor = 32, 2, 4
    a = Camera("persp", position=[3.6, -4.0, 2.4], target=TARGET, up=[0, 0, 1], fov_deg=32, width=size, height=size)
    b = Camera("persp", position=POSITION, target=TARGET, up=[0, 0, 1], fov_deg=32, width=size, height=size)

    def region(cam):
        return SimpleNamespace(view_matrix=cam.view_matrix(), window_matrix=cam.projection_matrix(0.1, 100.0))

    def run():
        session = vp.ViewportSession()
        shots = {}
        for name, cam in (("first", a), ("moving", b), ("still", b)):
            session.sync(scene, None, vp.region_camera(region(cam), size, size))
            while not session.step(scene):
                pass
            shots[name] = (vp.upscale(session.image().rgba, size, size), session.status(scene))
        return shots

    shots = gpu_context.run(run)
    os.makedirs(OUT, exist_ok=True)
    written = []
    for name in ("moving", "still"):
        rgba, status = shots[name]
        path = os.path.join(OUT, f"viewport_{name}.png")
        exr.write_png(path, np.ascontiguousarray(rgba))
        print(f"{path}: {status}")
        written.append(path)
    return written


def cli(name: str, extra: list[str], size: int = 256, tf: list[str] = DEMO_TF) -> list[str]:
    import json
    import tempfile

    os.makedirs(OUT, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cam = os.path.join(tmp, "camera.json")
        with open(cam, "w") as f:
            json.dump({"type": "persp", "position": POSITION, "target": TARGET, "up": [0, 0, 1], "fov_deg": 32.0}, f)
        png = os.path.join(OUT, f"{name}.png")
        cmd = [sys.executable, "-m", "pbvr", "render", os.path.join(HERE, "demo.vtu"), *tf, "--camera", cam,
               "--size", str(size), str(size), "--lr", "32", "--ls", "2", "--quiet",
               "--out", os.path.join(tmp, f"{name}.exr"), "--png", png, *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode:
            raise SystemExit(f"{name}: {proc.stderr.strip()}")
        print(f"{png}: {proc.stdout.strip().splitlines()[-1][:160]}")
    return [png]


def fused(size: int = 256) -> list[str]:
    """Two overlapping volumes, each with its own TF and placement, in one render."""
    import bpy
    import numpy as np
    from mathutils import Matrix

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core import exr
    from pbvr.addon.core.camera import Camera

    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    path = os.path.join(HERE, "demo.vtu")
    a = api.import_volume(path, field="density", colormap="plasma", name="demo",
                          opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    b = api.import_volume(path, field="density", colormap="viridis", name="copy",
                          opacity_points=[(0.3, 0.0), (0.6, 0.5), (1.2, 0.9)], unit_length=0.1)
    c, s_ = np.cos(np.pi / 4), np.sin(np.pi / 4)
    b.matrix_world = Matrix([[c, -s_, 0, 0.9], [s_, c, 0, 0.6], [0, 0, 1, 0.3], [0, 0, 0, 1]]) @ a.matrix_world
    cam = Camera("persp", position=[4.4, -5.0, 3.0], target=[0.45, 0.3, 0.15], up=[0, 0, 1], fov_deg=34,
                 width=size, height=size)
    api.set_scene_camera(scene, cam)
    scene.render.resolution_x = scene.render.resolution_y = size
    s = scene.pbvr
    s.repetition_level, s.subpixel_level = 32, 2
    img = api.render(scene)
    os.makedirs(OUT, exist_ok=True)
    png = os.path.join(OUT, "fused.png")
    exr.write_png(png, img.rgba)
    print(f"{png}: {img.meta['path']} path, {len(api.volumes(scene))} volumes, RMS error {img.meta['rms_error']:.3g}")
    return [png]


def depth_of_field(size: int = 256, lr: int = 96) -> list[str]:
    """Depth of field from the repetitions: the demo three times along the view, focused on the middle."""
    import bpy
    import numpy as np

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    path = os.path.join(HERE, "demo.vtu")
    cam = Camera("persp", position=[4.4, -5.0, 3.0], target=[0.0, 0.0, 0.0], up=[0, 0, 1], fov_deg=40,
                 width=size, height=size)
    step = -cam.forward * 2.6 + cam.right * 1.3  # each copy farther and to the right
    for k, cmap in enumerate(("viridis", "plasma", "cividis")):
        obj = api.import_volume(path, field="density", colormap=cmap, name=f"demo{k}",
                                opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
        obj.location = (np.asarray(obj.location) - (k - 1) * step).tolist()
    api.set_scene_camera(scene, cam)
    dof = scene.camera.data.dof
    dof.use_dof, dof.aperture_fstop, dof.aperture_blades = True, 0.05, 6
    dof.focus_distance = float(np.linalg.norm(cam.position - cam.target))
    png, img = _render_png(scene, "depth_of_field", lr, 2)
    print(f"{png}: {img.meta['path']} path, aperture radius {img.meta['depth_of_field']['aperture_radius']:.3g}, "
          f"focus {img.meta['depth_of_field']['focus']:.3g}, RMS error {img.meta['rms_error']:.3g}")
    return [png]


def _render_png(scene, name: str, lr: int, ls: int):
    """Render the scene at Lr, Ls with the PBVR engine into OUT/name.png: (path, the image)."""
    from pbvr.addon import api
    from pbvr.addon.core import exr

    s = scene.pbvr
    s.repetition_level, s.subpixel_level = lr, ls
    img = api.render(scene)
    os.makedirs(OUT, exist_ok=True)
    png = os.path.join(OUT, f"{name}.png")
    exr.write_png(png, img.rgba)
    return png, img


def dome_master(size: int = 256, lr: int = 48) -> list[str]:
    """A dome master: a 180° equidistant fisheye from inside the demo, looking up."""
    import bpy
    import math

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    vol = api.import_volume(os.path.join(HERE, "demo.vtu"), field="density", colormap="plasma",
                            opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    c = list(vol.location)
    eye = [c[0], c[1], c[2] - 0.25]
    api.set_scene_camera(scene, Camera("persp", position=eye, target=[eye[0], eye[1], eye[2] + 1.0], up=[0, 1, 0],
                                       width=size, height=size))
    d = scene.camera.data
    d.type, d.panorama_type, d.fisheye_fov = "PANO", "FISHEYE_EQUIDISTANT", math.pi
    png, img = _render_png(scene, "dome_master", lr, 1)
    print(f"{png}: {img.meta['path']} path ({img.meta['path_reason']}), {img.meta['particles']:,} particles, "
          f"RMS error {img.meta['rms_error']:.3g}, {img.meta['render_s']:.1f} s")
    return [png]


REAL = os.environ.get("PBVR_REAL_DATA") or os.path.join(os.path.dirname(ROOT), "shared", "data", "real")
BLUNTFIN = dict(
    opacity=[(0.19, 0.0), (1.0, 0.0), (2.0, 0.12), (3.5, 0.45), (4.98, 0.8)],  # free stream clear
    iso=2.4, iso_opacity=0.35, boundary_opacity=0.12,
    seeds=[((-5.5, 0.3, 0.2), (-5.5, 7.0, 0.2)), ((-5.5, 0.3, 1.5), (-5.5, 7.0, 1.5))], n_seeds=9,
    line_color=(0.45, 0.85, 0.75), position=(-12.0, -14.0, 16.0), target=(2.5, 3.0, 1.8), fov=38.0,
    legend="TOP_RIGHT")


def bluntfin(size: int = 320, lr: int = 48, cfg: dict | None = None, png: str | None = None) -> list[str]:
    """Real data: the blunt-fin flow (Density volume, Density isosurface, Velocity streamlines)."""
    import bpy
    import numpy as np

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.scene import surfaces
    from pbvr.addon.core import exr, geometry
    from pbvr.addon.core.camera import Camera

    c = dict(BLUNTFIN, **(cfg or {}))
    path = os.path.join(REAL, "bluntfin_tet.vtu")
    if not os.path.exists(path):
        raise SystemExit(f"{path}: not found (set PBVR_REAL_DATA to the folder of the real data sets)")
    pbvr.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    vol = api.import_volume(path, field="Density", colormap="plasma", opacity_points=c["opacity"])
    if c["iso"]:
        surfaces.isosurface_object(vol, [c["iso"]], opacity=c["iso_opacity"])
    if c["boundary_opacity"]:
        surfaces.boundary_surface_object(vol, opacity=c["boundary_opacity"])
    if c["n_seeds"]:
        seeds = np.concatenate([geometry.line_seeds(a, b, c["n_seeds"]) for a, b in c["seeds"]])
        lines = surfaces.streamlines_object(vol, "Velocity", seeds, line_width=1.5)
        lines["pbvr_color"] = list(c["line_color"])
    cam = Camera("persp", position=list(c["position"]), target=list(c["target"]), up=[0, 0, 1],
                 fov_deg=c["fov"], width=size, height=size)
    api.set_scene_camera(scene, cam)
    scene.render.resolution_x = scene.render.resolution_y = size
    s = scene.pbvr
    s.repetition_level, s.subpixel_level = lr, 2
    if c["legend"]:
        s.legend, s.legend_position, s.legend_size = True, c["legend"], 0.35
    img = api.render(scene)
    os.makedirs(OUT, exist_ok=True)
    png = png or os.path.join(OUT, "bluntfin.png")
    exr.write_png(png, img.rgba)
    print(f"{png}: {img.meta['path']} path, {img.meta.get('lines')} lines, {img.meta.get('triangles')} triangles, "
          f"RMS error {img.meta['rms_error']:.3g}")
    return [png]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = ("bluntfin", "viewport", "legend", "clipped", "two_fields", "fused", "depth_of_field", "dome_master")
    ap.add_argument("--only", nargs="*", choices=names)
    args = ap.parse_args(argv)
    want = set(args.only or names)
    if "bluntfin" in want:
        if args.only or os.path.exists(os.path.join(REAL, "bluntfin_tet.vtu")):
            bluntfin()
        else:
            print(f"bluntfin.png: not made, no {os.path.join(REAL, 'bluntfin_tet.vtu')} (PBVR_REAL_DATA)")
    if "legend" in want:
        cli("legend", ["--legend", "--legend-position", "top-right"])
    if "clipped" in want:
        cli("clipped", ["--clip-plane", "0", "0", "0", "-0.6", "0.75", "-0.3"])
    if "two_fields" in want:
        cli("two_fields", ["--legend", "--legend-position", "top-right"],
            tf=["--field", "gradient", "--component", "x", "--colormap", "jet",
                "--range", "-2", "2", "--opacity-expr", "a",
                "--opacity-curve", "a=density:0.05,0,0.4,0.35,1.2,0.8", "--unit-length", "0.1"])
    if "fused" in want:
        fused()
    if "depth_of_field" in want:
        depth_of_field()
    if "dome_master" in want:
        dome_master()
    if "viewport" in want:
        viewport()
    return 0


if __name__ == "__main__":
    sys.exit(main())
