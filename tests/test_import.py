"""Importing as Blender users expect: drag and drop (the file handler), several files at once, a
numbered series as one volume with the scene's frame range set to its steps, paths relative to the
saved .blend, a series' range read off the main thread (and its cancel), and the Gmsh and Abaqus
files the file browser offers."""
from __future__ import annotations

import os
import time
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import box_tets, save_tets

SCALES = (1.0, 3.0, 2.0)  # step k's field is SCALES[k]·u, u in [0, 1]: the series' range is [0, 3]


@pytest.fixture(scope="module")
def series_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("numbered")
    pts, tets = box_tets((0.0, 0.0, 0.0), (1.0, 1.0, 0.5), n=(4, 4, 2), jitter=0.1)
    u = pts[:, 0]
    for k, c in enumerate(SCALES):
        save_tets(folder / f"run_{k:03d}.vtu", pts, tets, point_data={"s": c * u})
    save_tets(folder / "other.vtu", pts + 5.0, tets, point_data={"s": 1.0 - u})
    return folder


def _drop(bpy, folder, names, **kw):
    """The operator as a drop or a multi-file browser selection calls it (directory + files)."""
    return bpy.ops.pbvr.import_volume(directory=str(folder), files=[{"name": n} for n in names],
                                      standard_view=False, **kw)


def test_file_handler_accepts_drops_in_the_3d_view_and_the_outliner_only(scene):
    import bpy

    from pbvr.operators.import_volume import EXTENSIONS, PBVR_FH_volume

    assert PBVR_FH_volume.is_registered
    assert PBVR_FH_volume.bl_import_operator == "pbvr.import_volume"
    assert set(PBVR_FH_volume.bl_file_extensions.split(";")) == set(EXTENSIONS)
    view3d = SimpleNamespace(area=SimpleNamespace(type="VIEW_3D"))
    props = SimpleNamespace(area=SimpleNamespace(type="PROPERTIES"))
    outliner = SimpleNamespace(area=SimpleNamespace(type="OUTLINER", spaces=SimpleNamespace(
        active=SimpleNamespace(display_mode="VIEW_LAYER"))))
    assert PBVR_FH_volume.poll_drop(view3d) and PBVR_FH_volume.poll_drop(outliner)
    assert not PBVR_FH_volume.poll_drop(props)
    assert not PBVR_FH_volume.poll_drop(SimpleNamespace(area=None))


def test_a_drop_of_numbered_files_is_one_series_volume_with_the_frame_range(scene, series_folder):
    import bpy

    from pbvr.addon.scene import volumes

    names = [f"run_{k:03d}.vtu" for k in (2, 0, 1)]  # in any order, as a file manager hands them over
    assert _drop(bpy, series_folder, names, field="s") == {"FINISHED"}
    vols = volumes.volumes(scene)
    assert len(vols) == 1
    s = vols[0].pbvr_volume
    assert os.path.basename(s.filepath) == "run_#.vtu"
    assert (scene.frame_start, scene.frame_end) == (1, 3)
    # background import: the range over every step is read at once and stored
    assert tuple(s.series_range) == pytest.approx((0.0, 3.0), abs=1e-6)
    assert [volumes.volume_step(s, f) for f in (1, 2, 3)] == [0, 1, 2]
    assert volumes.volume_mesh(s, 2).scalar_field("s").range[1] == pytest.approx(3.0, abs=1e-6)


def test_frames_per_step_stretch_the_range_and_hold_each_step(scene, series_folder):
    import bpy

    from pbvr.addon.scene import volumes

    names = [f"run_{k:03d}.vtu" for k in range(3)]
    assert _drop(bpy, series_folder, names, field="s", frames_per_step=4) == {"FINISHED"}
    s = volumes.volumes(scene)[0].pbvr_volume
    assert (scene.frame_start, scene.frame_end) == (1, 12)
    steps = [volumes.volume_step(s, f) for f in range(1, 13)]
    assert steps == [0] * 4 + [1] * 4 + [2] * 4


def test_unrelated_files_become_one_volume_each_and_the_last_is_active(scene, series_folder):
    import bpy

    from pbvr.addon.scene import volumes

    assert _drop(bpy, series_folder, ["run_000.vtu", "other.vtu"], field="s") == {"FINISHED"}
    vols = sorted(volumes.volumes(scene), key=lambda o: o.name)
    assert [o.name for o in vols] == ["other", "run_000"]
    assert bpy.context.view_layer.objects.active.name == "other"
    assert all(o.select_get() for o in vols)
    assert (scene.frame_start, scene.frame_end) == (1, 250)  # no series: the frame range is left alone
    # and with the series option off, numbered files stay separate volumes
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert _drop(bpy, series_folder, ["run_000.vtu", "run_001.vtu"], field="s", as_series=False) == {"FINISHED"}
    assert len(volumes.volumes(bpy.context.scene)) == 2


def test_paths_are_relative_to_a_saved_blend_and_resolve(scene, series_folder, tmp_path):
    import bpy

    from pbvr.addon.scene import volumes

    path = str(series_folder / "other.vtu")
    assert bpy.ops.pbvr.import_volume(filepath=path, field="s", standard_view=False) == {"FINISHED"}
    assert volumes.volumes(scene)[0].pbvr_volume.filepath == path  # an unsaved .blend: absolute
    blend = tmp_path / "sub" / "scene.blend"
    blend.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert bpy.ops.pbvr.import_volume(filepath=path, field="s", standard_view=False) == {"FINISHED"}
    rel = bpy.context.view_layer.objects.active.pbvr_volume.filepath
    assert rel.startswith("//") and os.path.samefile(volumes.abspath(rel), path)
    assert bpy.ops.pbvr.import_volume(filepath=path, field="s", standard_view=False,
                                      relative_path=False) == {"FINISHED"}
    assert bpy.context.view_layer.objects.active.pbvr_volume.filepath == path


def _import_deferred(bpy, series_folder):
    from pbvr.addon.core import mesh as mesh_mod
    from pbvr.addon.core import series
    from pbvr.addon.scene import volumes

    mesh_mod.clear_cache()
    series.clear_cache()
    obj = volumes.import_volume(str(series_folder / "run_#.vtu"), field="s", series_range_now=False)
    assert volumes.needs_series_range(obj.pbvr_volume)
    return obj


def test_the_series_range_is_read_on_a_worker_thread_and_stored_when_done(scene, series_folder):
    import bpy

    from pbvr.addon.scene import volumes

    obj = _import_deferred(bpy, series_folder)
    job = volumes.SeriesRangeJob(obj)
    fractions = []
    deadline = time.monotonic() + 120
    while (f := job.poll()) is not None:  # the main thread stays free: it polls, as the modal timer does
        fractions.append(f)
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert all(0.0 <= f <= 1.0 for f in fractions) and fractions == sorted(fractions)
    s = obj.pbvr_volume
    assert tuple(s.series_range) == pytest.approx((0.0, 3.0), abs=1e-6)
    assert not volumes.needs_series_range(s)
    assert volumes.auto_range(s) == pytest.approx((0.0, 3.0), abs=1e-6)


def test_cancelling_the_series_range_stores_nothing(scene, series_folder):
    import bpy

    from pbvr.addon.scene import volumes

    obj = _import_deferred(bpy, series_folder)
    job = volumes.SeriesRangeJob(obj)
    job.cancel()  # returns once the worker has stopped, after at most the step it was reading
    assert job.poll() is None and job.result is None
    s = obj.pbvr_volume
    assert s.series_range_key == "" and volumes.needs_series_range(s)


@pytest.mark.parametrize("ext, fmt", [(".inp", "abaqus"), (".msh", "gmsh")])
def test_abaqus_and_gmsh_files_read_as_the_mesh_they_hold(tmp_path, ext, fmt):
    import meshio

    from pbvr.addon.core.mesh import read_mesh

    pts, tets = box_tets((0.0, 0.0, 0.0), (2.0, 1.0, 1.0), n=(3, 2, 2), jitter=0.1)
    s = pts[:, 0] * 2.0 - pts[:, 1]
    path = str(tmp_path / f"deck{ext}")
    point_data = {} if fmt == "abaqus" else {"s": s}  # an Abaqus deck holds no nodal results
    meshio.write(path, meshio.Mesh(pts, [("tetra", tets)], point_data=point_data), file_format=fmt, binary=True) \
        if fmt == "gmsh" else meshio.write(path, meshio.Mesh(pts, [("tetra", tets)]), file_format=fmt)
    mesh = read_mesh(path)
    assert mesh.n_cells == len(tets)
    np.testing.assert_allclose(mesh.bounds, [pts.min(0), pts.max(0)], atol=1e-9)
    if fmt == "gmsh":
        np.testing.assert_allclose(mesh.scalar_field("s").range, (s.min(), s.max()), atol=1e-12)




def test_surfaces_of_a_real_series_follow_the_frame_and_keep_each_step(scene, real):
    """can.pvd (a crushed can, 3 steps, a moving mesh): the boundary surface and an isosurface made
    at frame 1 show the geometry of step 0 at frame 1 and of step 2 at frame 3, as the core makes it
    from that step; back at frame 1 the first data block is swapped in again, not made anew."""
    import bpy

    from pbvr.addon.core import geometry
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.scene import surfaces, volumes

    path = real("can.pvd")
    bpy.ops.pbvr.import_volume(filepath=path, field="EQPS", standard_view=False)
    vol = volumes.volumes(scene)[0]
    assert (scene.frame_start, scene.frame_end) == (1, 3)
    scene.frame_set(2)  # step 1: EQPS spans [0, 1.88]; an isosurface at 1.0 exists at steps 1 and 2
    boundary = surfaces.boundary_surface_object(vol)
    iso = surfaces.isosurface_object(vol, [1.0])
    first_boundary, first_iso = boundary.data.name, iso.data.name

    def expected(step):
        grid = geometry.as_grid(read_mesh(path, step=step))
        return geometry.boundary_surface(grid), geometry.isosurface(grid, "EQPS", [1.0])

    for frame, step in ((3, 2), (1, 0), (2, 1)):
        scene.frame_set(frame)
        want_b, want_i = expected(step)
        got_b = surfaces.read_triangle_mesh(boundary)
        assert boundary["pbvr_step"] == step and iso["pbvr_step"] == step
        np.testing.assert_allclose(np.sort(got_b.vertices, axis=0), np.sort(want_b.vertices, axis=0), atol=1e-4)
        got_i = surfaces.read_triangle_mesh(iso)
        assert got_i.n_triangles == want_i.n_triangles
        if want_i.n_triangles:
            np.testing.assert_allclose(np.sort(got_i.vertices, axis=0), np.sort(want_i.vertices, axis=0), atol=1e-4)
    assert expected(0)[1].n_triangles == 0  # step 0 has EQPS = 0 everywhere: an empty isosurface there
    assert boundary.data.name == first_boundary and iso.data.name == first_iso  # frame 2 again: kept, not remade
    assert boundary.parent == vol and boundary.material_slots[0].material is not None


def test_the_dialog_summarises_the_chosen_real_file_without_reading_in_draw(scene, real):
    """The import dialog's box: "Reading" at the first draw (the read runs on a worker thread), then
    the file's cells, steps and every field with its range; the Field box offers those fields."""
    import bpy

    from conftest import RecordingLayout
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.scene import file_preview
    from pbvr.addon.scene import volumes as volumes_mod
    from pbvr.operators.import_volume import draw_file_summary

    path = real("disk_out_ref.ex2")
    calls = []
    draw_file_summary(RecordingLayout(calls), path)
    texts = [c[2].get("text", "") for c in calls if c[0] == "label"]
    assert texts == ["Reading the file..."]
    assert file_preview.wait(path) is not None
    calls.clear()
    draw_file_summary(RecordingLayout(calls), path)
    texts = [c[2].get("text", "") for c in calls if c[0] == "label"]
    mesh = read_mesh(path)
    assert texts[0] == f"{mesh.n_cells:,} cells, 1 time step"
    for name in mesh.field_names():
        lo, hi = mesh.scalar_field(name, "magnitude" if mesh.point_data.get(name, np.zeros(1)).ndim > 1 else None).range
        assert any(t.startswith(f"{name} (") and t.endswith(f"{lo:.4g} .. {hi:.4g}") for t in texts), (name, texts)
    assert "Blocks:" in texts and any("Element Blocks/" in t for t in texts)
    v = mesh.point_data["V"]  # a vector field: each component's range on a line of its own
    for k in range(3):
        assert f"      {k}: {v[:, k].min():.4g} .. {v[:, k].max():.4g}" in texts
    assert sorted(file_preview.field_names(path)) == sorted(mesh.field_names())
    op_props = bpy.ops.pbvr.import_volume.get_rna_type().properties.keys()
    for name in ("field", "component", "block", "recenter", "relative_path", "set_frame_range", "frames_per_step"):
        assert name in op_props
    assert file_preview.block_names(path) == mesh.blocks and mesh.blocks  # what the Block box offers
    side_set = next(b for b in mesh.blocks if b.startswith("Side Sets/"))
    element = next(b for b in mesh.blocks if b.startswith("Element Blocks/"))
    assert bpy.ops.pbvr.import_volume(filepath=path, block=element, standard_view=False) == {"FINISHED"}
    vol = bpy.context.view_layer.objects.active
    assert vol.pbvr_volume.block == element and volumes_mod.volume_mesh(vol.pbvr_volume).n_cells == mesh.n_cells
    assert side_set  # a side set is a surface: importing it as a volume is an error, named
    with pytest.raises(RuntimeError):
        bpy.ops.pbvr.import_volume(filepath=path, block=side_set, standard_view=False)


def test_the_dialog_says_why_a_file_cannot_be_read(scene, tmp_path):
    from conftest import RecordingLayout
    from pbvr.addon.scene import file_preview
    from pbvr.operators.import_volume import draw_file_summary

    bad = tmp_path / "garbage.vtu"
    bad.write_bytes(b"not a mesh at all")
    assert "error" in file_preview.wait(str(bad))
    calls = []
    draw_file_summary(RecordingLayout(calls), str(bad))
    assert [c[2].get("icon") for c in calls if c[0] == "label"] == ["ERROR"]
