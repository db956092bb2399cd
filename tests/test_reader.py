"""One crash-isolated reader (issue 10 §4): surface files (``--surface``, geometry.surface_from_file)
and grids read from a path (geometry.as_grid) go through the child process of vtk_read.py, as the
volumes do: a good file reads as pyvista reads it in-process, a malformed one is a clean error, one
that crashes VTK is an error instead of a crashed Blender."""
from __future__ import annotations

import os

import numpy as np
import pytest

from conftest import DEMO, bit_flipped_post_vtk, run_cli

from pbvr.addon.core import geometry as G
from pbvr.addon.core.errors import PBVRError


def _in_process_surface(path):
    """What surface_from_file read before, in this process: pv.read, its surface, triangulated."""
    import warnings

    import pyvista as pv

    data = pv.read(path)
    if isinstance(data, pv.MultiBlock):
        data = data.combine(merge_points=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pyvista's notice that extract_surface's default will change
        poly = (data if isinstance(data, pv.PolyData) else data.extract_surface()).triangulate()
    return np.asarray(poly.points, np.float64), np.asarray(poly.regular_faces, np.int64).reshape(-1, 3)


@pytest.mark.parametrize("kind", ["sphere.vtk", "sphere.vtp", "sphere.stl", "demo.vtu"])
def test_good_surface_reads_as_in_process(tmp_path, kind):
    import pyvista as pv

    if kind == "demo.vtu":
        path = DEMO
    else:
        path = str(tmp_path / kind)
        pv.Sphere(theta_resolution=12, phi_resolution=9).save(path)
    tm = G.surface_from_file(path)
    v, tri = _in_process_surface(path)
    assert np.array_equal(tm.vertices, v) and np.array_equal(tm.triangles, tri)
    assert tm.normals.shape == v.shape and np.allclose(np.linalg.norm(tm.normals, axis=1), 1.0)


def test_grid_of_a_path_is_the_file(tmp_path):
    import pyvista as pv

    grid = G.as_grid(DEMO)
    ref = pv.read(DEMO)
    assert grid.n_cells == ref.n_cells and np.array_equal(grid.points, ref.points)
    assert np.array_equal(grid.point_data["density"], ref.point_data["density"])
    assert G.as_grid(DEMO) is grid  # cached by path, mtime and size


def test_malformed_surface_is_a_clean_error(tmp_path):
    bad = tmp_path / "garbage.vtk"
    bad.write_text("# vtk DataFile Version 3.0\nnot really\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n1 2\n")
    with pytest.raises(G.GeometryError, match="garbage.vtk: cannot read mesh") as e:
        G.surface_from_file(str(bad))
    assert isinstance(e.value, PBVRError) and "\n" not in str(e.value)
    with pytest.raises(G.GeometryError, match="no such file"):
        G.surface_from_file(str(tmp_path / "missing.stl"))
    out = tmp_path / "o.exr"
    rc, _, stderr = run_cli("render", DEMO, "--surface", bad, "--size", 8, 8, "--lr", 1, "--out", out)
    lines = [l for l in stderr.splitlines() if l.strip() and "EGL" not in l]
    assert rc == 2 and len(lines) == 1 and "cannot read surface" in lines[0], stderr
    assert not out.exists()


def _crashing_file(tmp_path):
    """tests/test_bad_input.py's bit-flipped post.vtk, which makes vtkUnstructuredGridReader segfault."""
    return bit_flipped_post_vtk(tmp_path)  # a loud skip without ../shared, a failure if the file is missing


def test_surface_and_grid_of_a_file_that_crashes_vtk_are_errors(tmp_path):
    bad = _crashing_file(tmp_path)
    for call in (G.surface_from_file, G.as_grid):
        with pytest.raises(G.GeometryError, match="flipped.vtk: (the mesh reader crashed|cannot read mesh)"):
            call(bad)
