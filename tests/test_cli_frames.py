"""``pbvr render --frames A:B`` in one process (no cluster): one image per time step, each the
same image as that step rendered alone with ``--step``, named with the frame's number."""
from __future__ import annotations

import json

import numpy as np

from conftest import box_tets, run_cli, save_tets


def test_local_frames_render_each_step_like_a_single_step_render(tmp_path):
    from pbvr.addon.core.exr import read_exr

    pts, tets = box_tets((0.0, 0.0, 0.0), (1.0, 1.0, 0.4), n=(4, 4, 2), jitter=0.1)
    for k, c in enumerate((0.2, 1.0)):  # step 1 is far denser: the images differ
        save_tets(tmp_path / f"ser_{k}.vtu", pts, tets, point_data={"s": c * pts[:, 0]})
    series = str(tmp_path / "ser_#.vtu")
    common = ["render", series, "--field", "s", "--range", 0, 1, "--opacity-points", "0,0,1,0.9", "--unit-length", 0.1,
              "--size", 24, 20, "--lr", 3, "--ls", 1, "--seed", 4, "--quiet"]
    rc, out, err = run_cli(*common, "--frames", "0:1", "--out", tmp_path / "f_##.exr")
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] == [0, 1] and [p.rsplit("/", 1)[1] for p in summary["outs"]] == ["f_00.exr", "f_01.exr"]
    rc, out, err = run_cli(*common, "--step", 1, "--out", tmp_path / "one.exr")
    assert rc == 0, err
    f0, f1, one = (read_exr(str(tmp_path / n))[0] for n in ("f_00.exr", "f_01.exr", "one.exr"))
    for c in "RGBA":
        assert np.array_equal(f1[c], one[c]), c
    assert f1["A"].mean() > f0["A"].mean() + 0.05
    rc, _, err = run_cli(*common, "--frames", "0:2", "--out", tmp_path / "g_#.exr")
    assert rc == 2 and "has 2 time steps (0..1)" in err and not (tmp_path / "g_0.exr").exists()


def test_a_saved_blend_renders_as_it_is_frame_by_frame(tmp_path):
    """``pbvr render scene.blend --frames 1:2``: the saved scene (volume, camera, settings) rendered
    at each scene frame, the same image as Blender's own background render of that file; scene
    options given on the command line are refused, not ignored."""
    import subprocess
    import sys

    from conftest import DEMO
    from pbvr.addon.core.exr import read_exr

    blend = tmp_path / "scene.blend"
    script = f"""
import bpy, pbvr
pbvr.register()
from pbvr.addon import api
from pbvr.addon.core import camera as C
bpy.ops.wm.read_factory_settings(use_empty=True)
vol = api.import_volume({DEMO!r}, field="density", opacity=0.5, unit_length=0.1)
sc = bpy.context.scene
api.set_scene_camera(sc, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 36, 28))
sc.render.engine = "PBVR"
sc.pbvr.repetition_level, sc.pbvr.subpixel_level, sc.pbvr.seed = 3, 1, 9
vol.rotation_euler = (0, 0, 0)
vol.keyframe_insert("rotation_euler", frame=1)
vol.rotation_euler = (0, 0, 1.2)
vol.keyframe_insert("rotation_euler", frame=2)
bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
sc.frame_set(2)
image = api.render(sc)
from pbvr.addon.core.exr import write_exr
write_exr({str(tmp_path / "direct.exr")!r}, image)
"""
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    rc, out, err = run_cli("render", blend, "--frames", "1:2", "--out", tmp_path / "f_#.exr", "--quiet")
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] == [1, 2] and summary["lr"] == 3 and summary["width"] == 36
    f1, f2, direct = (read_exr(str(tmp_path / n))[0] for n in ("f_1.exr", "f_2.exr", "direct.exr"))
    for c in "RGBA":
        assert np.array_equal(f2[c], direct[c]), c
    assert not np.array_equal(f1["A"], f2["A"])  # the keyframed rotation moved the volume
    rc, _, err = run_cli("render", blend, "--lr", 8, "--field", "x", "--out", tmp_path / "g.exr")
    assert rc == 2 and "--field, --lr do not apply to a saved scene" in err, err


def test_save_blend_writes_the_scene_the_render_built(tmp_path):
    """``--save-blend``: the scene a command-line render builds, saved; rendered again from the
    .blend it gives the same image."""
    from conftest import DEMO
    from pbvr.addon.core.exr import read_exr

    saved = tmp_path / "built.blend"
    rc, _, err = run_cli("render", DEMO, "--field", "density", "--size", 30, 24, "--lr", 3, "--ls", 1, "--seed", 2,
                         "--opacity", 0.4, "--save-blend", saved, "--out", tmp_path / "a.exr", "--quiet")
    assert rc == 0 and saved.is_file(), err
    rc, _, err = run_cli("render", saved, "--out", tmp_path / "b.exr", "--quiet")
    assert rc == 0, err
    a, b = read_exr(str(tmp_path / "a.exr"))[0], read_exr(str(tmp_path / "b.exr"))[0]
    assert a["A"].max() > 0.1
    for c in "RGBA":
        assert np.array_equal(a[c], b[c]), c
    rc, _, err = run_cli("render", DEMO, "--field", "density", "--save-blend", tmp_path / "nope" / "x.blend",
                         "--out", tmp_path / "c.exr")
    assert rc == 2 and "does not exist" in err
