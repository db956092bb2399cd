"""Bad input gets a clear answer and loses nothing (issue 5): broken collections, mismatched
arrays, a bounded fuzz of the import path over corrupted real files, untouched sources, and a
cancelled render that leaves the scene as it was."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import DEMO, bit_flipped_post_vtk, real_file, run_cli


def _one_error_line(rc, stderr):
    assert rc == 2, stderr
    lines = [l for l in stderr.splitlines() if l.strip() and "EGL" not in l]
    assert len(lines) == 1 and lines[0].startswith("pbvr: error: "), stderr
    return lines[0]


def test_pvd_pointing_at_missing_files(tmp_path):
    pvd = tmp_path / "series.pvd"
    pvd.write_text('<?xml version="1.0"?><VTKFile type="Collection" version="0.1"><Collection>'
                   '<DataSet timestep="0" part="0" file="gone_0.vtu"/></Collection></VTKFile>')
    line = _one_error_line(*run_cli("render", pvd, "--out", tmp_path / "o.exr")[::2])
    assert "gone_0.vtu" in line


def test_field_length_mismatch(tmp_path):
    import pyvista as pv

    legacy = tmp_path / "demo.vtk"
    pv.read(DEMO).save(str(legacy), binary=False)
    text = legacy.read_text().replace("POINT_DATA 3375", "POINT_DATA 3000")
    bad = tmp_path / "mismatch.vtk"
    bad.write_text(text)
    line = _one_error_line(*run_cli("render", bad, "--out", tmp_path / "o.exr")[::2])
    assert "mismatch.vtk" in line


def test_empty_mesh(tmp_path):
    import pyvista as pv

    path = tmp_path / "empty.vtu"
    pv.UnstructuredGrid().save(str(path))
    line = _one_error_line(*run_cli("render", path, "--out", tmp_path / "o.exr")[::2])
    assert "empty" in line or "no supported volume cells" in line


def test_existing_output_is_not_replaced_by_a_failed_run(tmp_path):
    out = tmp_path / "keep.exr"
    out.write_bytes(b"previous result")
    rc, _, stderr = run_cli("render", DEMO, "--field", "nope", "--out", out)
    assert rc == 2 and out.read_bytes() == b"previous result"


def test_source_mesh_is_never_modified(tmp_path):
    before = hashlib.sha256(open(DEMO, "rb").read()).hexdigest()
    mtime = os.stat(DEMO).st_mtime
    rc, _, stderr = run_cli("render", DEMO, "--size", 16, 16, "--lr", 2, "--out", tmp_path / "o.exr")
    assert rc == 0, stderr
    assert hashlib.sha256(open(DEMO, "rb").read()).hexdigest() == before and os.stat(DEMO).st_mtime == mtime


FUZZ_SOURCES = ["post.vtk", "hexa.vtk", "QuadraticTetra.vtu", "CylinderLinear.vtk"]

FUZZ_SCRIPT = r'''
import os, sys, random
from hypothesis import HealthCheck, given, settings, strategies as st
from pbvr.addon.core.mesh import MeshError, read_mesh, clear_cache

sources = [p for p in sys.argv[1:] if os.path.exists(p)]
blobs = {p: open(p, "rb").read() for p in sources}
out = os.environ["FUZZ_DIR"]
found = []

@settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck), database=None)
@given(st.sampled_from(sources), st.integers(0, 2**32 - 1), st.sampled_from(["flip", "truncate", "zero", "splice"]))
def fuzz(src, seed, how):
    data = bytearray(blobs[src])
    rng = random.Random(seed)
    if how == "flip":
        for _ in range(rng.randint(1, 40)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif how == "truncate":
        data = data[: rng.randrange(1, len(data))]
    elif how == "zero":
        i = rng.randrange(len(data)); data[i:i + rng.randint(1, 4096)] = bytes(min(4096, len(data) - i))
    else:
        i = rng.randrange(len(data)); data = data[:i] + bytes(rng.getrandbits(8) for _ in range(64)) + data[i:]
    path = os.path.join(out, "case" + os.path.splitext(src)[1])
    with open(path, "wb") as f:
        f.write(data)
    clear_cache()
    try:
        mesh = read_mesh(path)
        name = mesh.default_field() if (mesh.point_data or mesh.cell_data) else None
        if name:
            mesh.scalar_field(name)
    except MeshError:
        pass

fuzz()
print("FUZZ-OK")
'''


def test_fuzz_import_of_corrupted_real_files(tmp_path):
    """Bounded fuzz (60 derandomised cases) in a child process, so a crash inside VTK would show
    as a failed child, not a dead test run. Every case must end in a mesh or a MeshError."""
    sources = [real_file(n) for n in FUZZ_SOURCES] + [DEMO]
    env = dict(os.environ, FUZZ_DIR=str(tmp_path))
    p = subprocess.run([sys.executable, "-c", FUZZ_SCRIPT, *sources], capture_output=True, text=True,
                       timeout=600, env=env)
    assert p.returncode == 0 and "FUZZ-OK" in p.stdout, (p.returncode, p.stdout[-2000:], p.stderr[-4000:])


def test_regression_bit_flipped_legacy_file_that_segfaults_vtk(tmp_path):
    """Found by the fuzz above (post.vtk, seed 0, 'flip'): this corrupted binary legacy file makes
    vtkUnstructuredGridReader segfault. Read in a child process, it is a clear error instead."""
    bad = bit_flipped_post_vtk(tmp_path)
    line = _one_error_line(*run_cli("render", bad, "--out", tmp_path / "o.exr")[::2])
    assert "flipped.vtk" in line


def test_cancelled_render_leaves_the_scene_as_it_was(scene):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.render import frame, gpu_renderer
    from pbvr.addon.core import camera as C

    vol = api.import_volume(DEMO, field="density", opacity=0.3, unit_length=0.1)
    api.set_scene_camera(scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 32, 32))
    scene.pbvr.repetition_level = 8
    before = (set(bpy.data.objects.keys()), set(bpy.data.pointclouds.keys()), set(bpy.data.meshes.keys()))
    calls = []

    def cancel_after_two():
        calls.append(1)
        return len(calls) > 2

    original = frame.render_scene  # what the engine's render() calls

    def render_then_cancel(scene_, depsgraph=None, progress=None, cancelled=None, status=None):
        return original(scene_, depsgraph, progress=progress, cancelled=cancel_after_two, status=status)

    frame.render_scene = render_then_cancel
    try:
        with pytest.raises(api.PBVRError, match="cancelled"):
            api.render(scene)
    finally:
        frame.render_scene = original
    after = (set(bpy.data.objects.keys()), set(bpy.data.pointclouds.keys()), set(bpy.data.meshes.keys()))
    assert before == after and api.STATE.result(scene.name) is None
    assert vol.pbvr_volume.particles is None  # a render never writes particles into the scene
    img = api.render(scene)  # and the next render works
    assert img.rgba[..., 3].mean() > 0.001
