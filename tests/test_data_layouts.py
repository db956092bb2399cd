"""Data layouts (issue 4): tensor scalars, multi-block files, Exodus element blocks, OpenFOAM,
time series (PVD, numbered files) through the core, the command line and the scene frames."""
from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest

from conftest import real_file, run_cli


def test_tensor_scalars_against_independent_formulas():
    from pbvr.addon.core.mesh import tensor_matrices, tensor_scalar

    rng = np.random.default_rng(0)
    m = rng.normal(size=(500, 3, 3))
    sym = 0.5 * (m + m.transpose(0, 2, 1))
    six = np.column_stack([sym[:, 0, 0], sym[:, 1, 1], sym[:, 2, 2], sym[:, 0, 1], sym[:, 1, 2], sym[:, 0, 2]])
    assert np.allclose(tensor_matrices(six), sym)
    assert np.allclose(tensor_matrices(m.reshape(-1, 9)), sym)  # 9 components: the symmetric part
    ev = np.linalg.eigvalsh(sym)
    assert np.allclose(tensor_scalar(six, "eigen_max"), ev[:, 2])
    assert np.allclose(tensor_scalar(six, "eigen_mid"), ev[:, 1])
    assert np.allclose(tensor_scalar(six, "eigen_min"), ev[:, 0])
    # von Mises from the principal stresses: √(½[(σ1−σ2)² + (σ2−σ3)² + (σ3−σ1)²])
    vm = np.sqrt(0.5 * ((ev[:, 0] - ev[:, 1]) ** 2 + (ev[:, 1] - ev[:, 2]) ** 2 + (ev[:, 2] - ev[:, 0]) ** 2))
    assert np.allclose(tensor_scalar(six, "von_mises"), vm)


def test_real_stress_tensor_fields(tmp_path):
    from pbvr.addon.core.mesh import MeshError, read_mesh

    mesh = read_mesh(real_file("notch_stress_fixed.vtk"))
    vm = mesh.scalar_field("Nodal Stress", "von_mises")
    emax = mesh.scalar_field("Nodal Stress", "eigen_max").values
    emin = mesh.scalar_field("Nodal Stress", "eigen_min").values
    assert np.all(emax >= emin) and np.all(vm.values >= 0)
    with pytest.raises(MeshError, match="needs a tensor"):
        read_mesh(real_file("bluntfin_tet.vtu")).scalar_field("Velocity", "von_mises")
    out = tmp_path / "vm.exr"
    rc, stdout, stderr = run_cli("render", real_file("notch_stress_fixed.vtk"), "--field", "Nodal Stress",
                                 "--component", "von_mises", "--size", 32, 32, "--lr", 2, "--out", out)
    assert rc == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["particles"] > 0


def test_exodus_reads_element_blocks_only():
    from pbvr.addon.core.mesh import MeshError, read_mesh

    ex = read_mesh(real_file("disk_out_ref.ex2"))
    vtu = read_mesh(real_file("disk_out_ref.vtu"))
    assert ex.n_cells == vtu.n_cells == 7472 and not ex.ignored_cells  # no side-set quads
    assert set(vtu.point_data) <= set(ex.point_data) | {"vtkOriginalNodeIds"}
    one = read_mesh(real_file("disk_out_ref.ex2"), block="Element Blocks/Unnamed block ID: 1")
    assert one.n_cells == 7472
    with pytest.raises(MeshError, match="blocks here"):
        read_mesh(real_file("disk_out_ref.ex2"), block="Element Blocks/nope")


def test_openfoam_internal_mesh_and_time_steps(tmp_path):
    from pbvr.addon.core.mesh import read_mesh

    with zipfile.ZipFile(real_file("openfoam_cavity.zip")) as z:
        z.extractall(tmp_path)
    case = [os.path.join(d, f) for d, _, fs in os.walk(tmp_path) for f in fs
            if f.endswith(".foam") and os.path.basename(d) == "cavity"][0]
    m0 = read_mesh(case)
    assert m0.n_cells == 400 and len(m0.time_values) >= 3
    last = read_mesh(case, step=len(m0.time_values) - 1)
    u0 = m0.scalar_field("U").values
    u1 = last.scalar_field("U").values
    assert not np.allclose(u0, u1)  # the lid drives the flow: later steps differ


def test_pvd_and_numbered_series_steps_and_moving_mesh():
    from pbvr.addon.core.mesh import read_mesh

    pvd = real_file("can.pvd")
    steps = [read_mesh(pvd, step=k) for k in range(3)]
    assert steps[0].time_values == pytest.approx([0.0, 0.00209993, 0.00419997])
    b = [s.bounds for s in steps]
    assert not np.allclose(b[0], b[2])  # the can is crushed: the mesh moves
    near = read_mesh(pvd, time=0.0019)
    assert near.step == 1 and np.array_equal(near.points, steps[1].points)
    numbered = read_mesh(os.path.join(os.path.dirname(pvd), "can", "can_#.vtu"), step=2)
    assert np.array_equal(numbered.points, steps[2].points)


def test_cli_step_and_time_pick_a_step(tmp_path):
    pvd = real_file("can.pvd")
    for args, step in ((["--step", 2], 2), (["--time", 0.0021], 1)):
        rc, stdout, stderr = run_cli("render", pvd, "--field", "DISPL", *args, "--size", 24, 24, "--lr", 2,
                                     "--out", tmp_path / "c.exr")
        assert rc == 0, stderr
        assert json.loads(stdout.strip().splitlines()[-1])["step"] == step
    rc, _, stderr = run_cli("render", pvd, "--step", 9, "--out", tmp_path / "c.exr")
    assert rc == 2 and "time step 9 does not exist" in stderr


def test_scene_frames_map_to_time_steps_lazily(scene):
    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.mesh import cached_steps, clear_cache

    clear_cache()
    pvd = real_file("can.pvd")
    vol = api.import_volume(pvd, field="DISPL", opacity=0.5, scalar_range=(0.0, 1.0))
    s = vol.pbvr_volume
    s.keep_steps = 1
    mesh0 = api.volume_mesh(s, 1)
    api.set_scene_camera(scene, C.frame_bounds(np.array([[-10, -10, -15], [10, 10, 5]]), 32, 32))
    scene.pbvr.repetition_level, scene.pbvr.particle_radius = 2, 0.1
    centroids = []
    for frame, step in ((1, 0), (2, 1), (3, 2), (9, 2)):
        scene.frame_set(frame)
        assert api.volume_step(s, frame) == step
        img = api.render(scene)
        a = img.rgba[..., 3]
        ii, jj = np.nonzero(a > 0)
        centroids.append((ii.mean(), jj.mean()))
        assert len(cached_steps(pvd)) <= 1  # never more steps in memory than asked
    assert np.hypot(*np.subtract(centroids[0], centroids[2])) > 1.0  # the crushed can moved on screen
    # nearest mapping with a data time per frame
    s.time_mapping, s.time_per_frame, s.frame_offset = "NEAREST", 0.0015, 1
    assert [api.volume_step(s, f) for f in (1, 2, 3, 4)] == [0, 1, 1, 2]  # t = 0, .0015, .003, .0045
    s.time_mapping = "HOLD"
    assert [api.volume_step(s, f) for f in (1, 2, 3, 4)] == [0, 0, 1, 2]
    assert mesh0.step == 0


def test_meshio_formats_and_coordinate_field(tmp_path):
    """meshio's formats come through pyvista (Gmsh here); every mesh has a 'Coordinates' field, so
    files with ids only (AngularSector.vtk, mesh_fs8.exo) can be rendered by position."""
    from conftest import box_tets
    from pbvr.addon.core.mesh import read_mesh

    pts, tets = box_tets((0, 0, 0), (1, 2, 3), n=(2, 2, 2))
    path = tmp_path / "box.msh"
    # Gmsh 2.2 ASCII, written here (meshio's own writer puts numpy 2's repr, "np.float64(0.5)",
    # into the file): nodes, tetrahedra (element type 4), one node field
    n = len(pts)
    path.write_text("\n".join([
        "$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$Nodes", str(n),
        *(f"{i + 1} {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(pts.tolist())), "$EndNodes",
        "$Elements", str(len(tets)),
        *(f"{k + 1} 4 2 0 0 " + " ".join(str(v + 1) for v in t) for k, t in enumerate(tets.tolist())),
        "$EndElements", "$NodeData", "1", '"s"', "1", "0.0", "3", "0", "1", str(n),
        *(f"{i + 1} {x!r}" for i, x in enumerate(pts[:, 0].tolist())), "$EndNodeData", ""]))
    mesh = read_mesh(path)
    assert mesh.n_cells == len(tets) and np.allclose(mesh.scalar_field("s").values, mesh.points[:, 0])
    z = mesh.scalar_field("Coordinates", "2").values
    assert np.allclose(z, mesh.points[:, 2]) and mesh.default_field() != "Coordinates"
    ids_only = read_mesh(real_file("mesh_fs8.exo"))
    r = ids_only.scalar_field(ids_only.default_field() if ids_only.field_names() != ["Coordinates"] else "Coordinates")
    assert np.all(np.isfinite(r.values))
