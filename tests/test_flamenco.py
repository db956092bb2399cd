"""The Flamenco job type (issue 14 §4): addon/farm/flamenco/pbvr.js compiled under node with a
minimal stand-in of Flamenco's `author` API (tests/flamenco_standin.js), then every task's
`blender-render` command line run here through the bpy module, in dependency order, one process per
task as on a farm; the merged frames equal a single render. No Flamenco Manager runs here."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import DEMO, ROOT

from pbvr.addon.core import exr

COMPILER = os.path.join(ROOT, "addon", "farm", "flamenco", "pbvr.js")
STANDIN = os.path.join(ROOT, "tests", "flamenco_standin.js")

# What Blender does with a blender-render task's command line, for the arguments the compiler
# uses: open the .blend, (the extension is enabled in a real Blender: register it here), then
# --python-exit-code N and --python-expr EXPR in order; anything else is refused.
RUNNER = r"""
import sys, bpy
blend, args = sys.argv[1], sys.argv[2:]
bpy.ops.wm.open_mainfile(filepath=blend)
import pbvr
pbvr.register()
code = 0
while args:
    a = args.pop(0)
    if a == "--python-exit-code":
        code = int(args.pop(0))
    elif a == "--python-expr":
        expr = args.pop(0)
        try:
            exec(compile(expr, "<python-expr>", "exec"), {})
        except BaseException:
            import traceback; traceback.print_exc()
            sys.exit(code)
    else:
        sys.exit(f"unsupported argument {a!r}")
"""


def compile_job(tmp_path, **settings) -> dict:
    node = shutil.which("node")
    assert node, "node is needed to test the Flamenco job compiler"
    f = tmp_path / "settings.json"
    f.write_text(json.dumps(settings))
    p = subprocess.run([node, STANDIN, COMPILER, str(f)], capture_output=True, text=True, timeout=60)
    if p.returncode:
        raise RuntimeError(p.stderr.strip().splitlines()[-1] if p.stderr.strip() else "node failed")
    return json.loads(p.stdout)


def run_task(task) -> None:
    for cmd in task["commands"]:
        assert cmd["type"] == "blender-render"
        prm = cmd["parameters"]
        assert prm["exe"] == "{blender}" and prm["exeArgs"] == "{blenderArgs}" and prm["argsBefore"] == []
        p = subprocess.run([sys.executable, "-c", RUNNER, prm["blendfile"], *prm["args"]], capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, f"{task['name']}: {p.stderr[-2000:]}"


def test_compiler_splits_frames_and_chunks(tmp_path):
    job = compile_job(tmp_path, frames="3-4, 7", repetitions=10, chunk_repetitions=4, render_output_root="/o",
                      blendfile="/b/s.blend")
    assert job["label"] == "PBVR Render"
    names = [t["name"] for t in job["tasks"]]
    per_frame = ["rep-0-4", "rep-4-8", "rep-8-10"]
    assert names == [f"pbvr-{f}-{x}" for f in (3, 4, 7) for x in per_frame + ["merge"]]
    merge = job["tasks"][3]
    assert merge["dependencies"] == [f"pbvr-3-{x}" for x in per_frame]
    assert all(not t["dependencies"] for t in job["tasks"] if "merge" not in t["name"])
    expr = job["tasks"][1]["commands"][0]["parameters"]["args"]
    assert expr[:3] == ["--python-exit-code", "1", "--python-expr"]
    assert ('importlib.import_module("bl_ext.user_default.pbvr.addon.render.parts").render_part('
            'out="/o/parts/pbvr_0003_rep_4-8.exr", first=4, repetitions=4, frame=3)') in expr[3]
    m = merge["commands"][0]["parameters"]["args"][3]
    assert '"/o/pbvr_0003.exr", png="/o/pbvr_0003.png", expect=(0, 10), remove=True' in m
    for bad, why in (("5-2", "ends before it starts"), ("x", "cannot read the frame range")):
        with pytest.raises(RuntimeError, match=why):
            compile_job(tmp_path, frames=bad, repetitions=4, render_output_root="/o", blendfile="/b.blend")


def test_compiled_tasks_render_and_merge_like_one_render(scene, tmp_path):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.render import parts
    from pbvr.addon.core.camera import frame_bounds
    from pbvr.addon.core.mesh import read_mesh

    api.import_volume(DEMO, field="density", opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    mesh = read_mesh(DEMO)
    api.set_scene_camera(scene, frame_bounds(mesh.bounds, 16, 16), offset=mesh.center)
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 5, 2
    scene.frame_start, scene.frame_end = 1, 2
    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    out = tmp_path / "out"
    job = compile_job(tmp_path, frames="1-2", repetitions=5, chunk_repetitions=2, render_output_root=str(out),
                      blendfile=blend, addon_module="pbvr")
    done = set()
    for task in job["tasks"]:  # in the order authored: every dependency comes first
        assert set(task["dependencies"]) <= done
        run_task(task)
        done.add(task["name"])
    assert sorted(os.listdir(out)) == ["parts", "pbvr_0001.exr", "pbvr_0001.png", "pbvr_0002.exr", "pbvr_0002.png"]
    assert os.listdir(out / "parts") == []  # merged parts are removed (keep_parts false)
    for frame in (1, 2):
        single = tmp_path / f"single_{frame}.exr"
        bpy.ops.wm.open_mainfile(filepath=blend)
        parts.render_part(str(single), 0, 5, frame=frame)
        a, ha = exr.read_exr(str(single))
        b, hb = exr.read_exr(str(out / f"pbvr_{frame:04d}.exr"))
        assert hb["pbvr.merged_ranges"] == "0:2,2:4,4:5" and hb["pbvr.scene_hash"] == ha["pbvr.scene_hash"]
        assert hb["pbvr.id.frame"] == frame
        for k in ("R", "G", "B", "A"):
            np.testing.assert_allclose(b[k], a[k], rtol=0, atol=2e-7)
            np.testing.assert_allclose(b[f"error.{k}"], a[f"error.{k}"], rtol=1e-5, atol=1e-8)
        np.testing.assert_array_equal(b["Z"], a["Z"])
        assert a["A"].max() > 0.3 and a["error.A"].max() > 0.01
