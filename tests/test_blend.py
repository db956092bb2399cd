"""Settings live in the .blend: save, reopen in a fresh process, render the same image; and a
background render of a saved file (what ``blender -b file.blend -f 1`` does) writes the frame."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np

from conftest import DEMO


def _run(code: str, timeout=600):
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_save_reopen_renders_the_same_image(tmp_path):
    blend = tmp_path / "scene.blend"
    first = _run(f"""
        import json, bpy, numpy as np, pbvr
        pbvr.register()
        from pbvr.addon import api
        from pbvr.addon.scene import compat
        from pbvr.addon.core import camera as C
        bpy.ops.wm.read_factory_settings(use_empty=True)
        vol = api.import_volume({DEMO!r}, field="density", colormap="plasma",
                                opacity_points=[(0.05, 0.0), (1.0, 0.6)], unit_length=0.2)
        api.set_scene_camera(bpy.context.scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 48, 40))
        s = bpy.context.scene.pbvr
        s.repetition_level, s.subpixel_level, s.seed, s.shading = 6, 2, 42, "LAMBERT"
        api.generate_particles(vol)
        img = api.render()
        assert img.meta["path"] == "streaming"
        np.save({str(tmp_path / 'a.npy')!r}, img.rgba)
        s.render_path = "STORED"  # the point cloud's particles, as saved
        img = api.render()
        np.save({str(tmp_path / 'c.npy')!r}, img.rgba)
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
        print(json.dumps({{"n": compat.point_count(vol.pbvr_volume.particles.data), "drawn": img.meta["particles"]}}))
    """)
    second = _run(f"""
        import json, bpy, numpy as np, pbvr
        pbvr.register()
        from pbvr.addon import api
        from pbvr.addon.scene import compat
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        vol = api.volumes()[0]
        s = vol.pbvr_volume
        sc = bpy.context.scene
        info = {{"field": s.field, "colormap": s.colormap, "unit_length": s.unit_length,
                 "lr": sc.pbvr.repetition_level, "ls": sc.pbvr.subpixel_level, "seed": sc.pbvr.seed,
                 "points": [(p.position, p.alpha) for p in s.opacity_points],
                 "n": compat.point_count(s.particles.data), "engine": sc.render.engine, "path": sc.pbvr.render_path}}
        img = api.render()
        np.save({str(tmp_path / 'd.npy')!r}, img.rgba)
        info["drawn"] = img.meta["particles"]
        sc.pbvr.render_path = "AUTO"
        img = api.render()
        info["streamed"] = img.meta["path"]
        np.save({str(tmp_path / 'b.npy')!r}, img.rgba)
        print(json.dumps(info))
    """)
    assert second["field"] == "density" and second["colormap"] == "plasma"
    assert abs(second["unit_length"] - 0.2) < 1e-6 and (second["lr"], second["ls"], second["seed"]) == (6, 2, 42)
    assert len(second["points"]) == 2 and second["engine"] == "PBVR" and second["path"] == "STORED"
    # the point cloud came back and the stored path drew exactly its particles
    assert second["n"] == first["n"] == first["drawn"] == second["drawn"]
    c, d = np.load(tmp_path / "c.npy"), np.load(tmp_path / "d.npy")
    assert c[..., 3].mean() > 0.01 and np.array_equal(c, d)
    # the streaming path: the same seed gives the same image in a fresh process
    a, b = np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy")
    assert second["streamed"] == "streaming" and a[..., 3].mean() > 0.01
    assert np.array_equal(a, b)


def test_background_render_of_saved_file_writes_frame(tmp_path):
    blend = tmp_path / "f.blend"
    out = tmp_path / "frame_"
    _run(f"""
        import json, bpy, pbvr
        pbvr.register()
        from pbvr.addon import api
        from pbvr.addon.scene import compat
        from pbvr.addon.core import camera as C
        bpy.ops.wm.read_factory_settings(use_empty=True)
        vol = api.import_volume({DEMO!r}, field="density", opacity=0.5, unit_length=0.1)
        api.set_scene_camera(bpy.context.scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 40, 30))
        sc = bpy.context.scene
        sc.render.engine = "PBVR"
        sc.pbvr.repetition_level = 4
        sc.render.image_settings.file_format = "OPEN_EXR"
        sc.render.filepath = {str(out)!r}
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
        print("{{}}")
    """)
    # the equivalent of `blender -b f.blend -f 1` with the bpy module
    _run(f"""
        import bpy, pbvr
        pbvr.register()
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        sc = bpy.context.scene
        sc.frame_start = sc.frame_end = 1
        bpy.ops.render.render(animation=True)
        print("{{}}")
    """)
    frame = tmp_path / "frame_0001.exr"
    assert frame.exists()
    import OpenEXR

    with OpenEXR.File(str(frame), separate_channels=True) as f:
        chans = {k: np.array(v.pixels) for k, v in f.channels().items()}
    a = [v for k, v in chans.items() if k.endswith("A")][0]
    assert a.shape == (30, 40) and 0.01 < float(a.mean()) < 1.0
