"""Every real file in ../shared/data/real/ imports and renders through the operators (issue 4), the
two render paths agree with each other, and one file of each cell type (hexahedra, wedges,
pyramids, quadratic tetrahedra, wedges and hexahedra) agrees with the exact reference within the
ensemble's own statistical error (issue 15: "finite, mean alpha > 1e-3" let half the particles go)."""
from __future__ import annotations

import math
import os
import zipfile

import numpy as np
import pytest

from conftest import real_file

CASES = [
    ("bluntfin_tet.vtu", "Density", "magnitude"),
    ("post.vtk", "Pressure", "magnitude"),
    ("CylinderLinear.vtk", "vel_norm", "magnitude"),
    ("CylinderQuadratic.vtk", "pressure", "magnitude"),
    ("QuadraticTetra.vtu", "DistanceToCenter", "magnitude"),
    ("QuadraticWedge.vtu", "DistanceToCenter", "magnitude"),
    ("QuadraticPyramid.vtu", "DistanceToCenter", "magnitude"),
    ("TriQuadraticHexahedron.vtu", "material", "magnitude"),
    ("disk_out_ref.vtu", "Temp", "magnitude"),
    ("disk_out_ref.ex2", "Temp", "magnitude"),
    ("hexa.vtk", "scalars", "magnitude"),
    ("notch_disp.vtu", "Nodal Displacement", "magnitude"),
    ("notch_stress_fixed.vtk", "Nodal Stress", "von_mises"),
    ("AngularSector.vtk", "Coordinates", "2"),
    ("mesh_fs8.exo", "Coordinates", "magnitude"),
    ("can.pvd", "Coordinates", "0"),
    ("openfoam_cavity.zip", "p", "magnitude"),
]


@pytest.mark.parametrize("name,field,component", CASES, ids=[c[0] for c in CASES])
def test_real_file_imports_and_renders_through_operators(scene, tmp_path, name, field, component):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import compat
    from pbvr.addon.core import camera as C

    path = real_file(name)
    if name.endswith(".zip"):
        with zipfile.ZipFile(path) as z:
            z.extractall(tmp_path)
        path = [os.path.join(d, f) for d, _, fs in os.walk(tmp_path) for f in fs
                if f.endswith(".foam") and os.path.basename(d) == "cavity"][0]
    result = bpy.ops.pbvr.import_volume(filepath=path, field=field, component=component, opacity=0.6)
    assert result == {"FINISHED"}
    vol = api.volumes(scene)[0]
    mesh = api.volume_mesh(vol.pbvr_volume)
    api.set_scene_camera(scene, C.frame_bounds(mesh.bounds, 32, 32))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 2, 1
    assert bpy.ops.pbvr.generate_particles() == {"FINISHED"}
    n = compat.point_count(vol.pbvr_volume.particles.data)
    scene.render.engine = "PBVR"
    bpy.ops.render.render()
    first = api.STATE.results[scene.name]
    assert first.meta["path"] in ("streaming", "stored")
    assert np.all(np.isfinite(first.rgba)) and np.all(np.isfinite(first.error))
    scene.pbvr.render_path = "STORED"  # the point cloud's particles
    bpy.ops.render.render()
    image = api.STATE.results[scene.name]
    assert image.meta["particles"] == n > 0
    assert np.all(np.isfinite(image.rgba)) and np.all(np.isfinite(image.error))
    # two independent estimates of one image (streaming and the point cloud, or two stored sets):
    # their means agree within 5 standard errors of the difference, per channel
    for c in range(4):
        se = math.sqrt((np.mean(first.error[..., c].astype(np.float64) ** 2) +
                        np.mean(image.error[..., c].astype(np.float64) ** 2)) / image.error[..., c].size)
        d = float(first.rgba[..., c].mean()) - float(image.rgba[..., c].mean())
        assert abs(d) < 5 * se + 1e-4, (c, d, se)
    assert image.rgba[..., 3].mean() > 1e-3


# one file per cell type other than the linear tetrahedron, against the exact reference (on the
# cells themselves, addon/core/reference_cells.py)
REFERENCE_CASES = [
    ("hexa.vtk", "scalars", None),  # hexahedra (streaming)
    ("mesh_fs8.exo", "Coordinates", "magnitude"),  # wedges (streaming)
    ("AngularSector.vtk", "Coordinates", "2"),  # hexahedra and pyramids (streaming)
    ("QuadraticTetra.vtu", "DistanceToCenter", None),  # quadratic tetrahedra (stored)
    ("QuadraticWedge.vtu", "DistanceToCenter", None),  # quadratic wedges (stored)
    ("notch_disp.vtu", "Nodal Displacement", "magnitude"),  # quadratic hexahedra and wedges (stored)
]


@pytest.mark.parametrize("name,field,component", REFERENCE_CASES, ids=[c[0] for c in REFERENCE_CASES])
def test_cell_types_agree_with_the_exact_reference(scene, name, field, component):
    """The default path's render at M = 64 against the reference at the pixel centres: the image
    mean per channel within 4.5 standard errors, and about 95% of the pixels within 2 (two-sided:
    88%–99.5%) where the reference expects at least 5 hits and 5 misses (M·A ≥ 5, M(1 − A) ≥ 5:
    the normal approximation holds; a pixel there with no hit, standard error 0, counts as outside;
    the nearly opaque pixels are hit every time, so their standard error is 0 and only the mean
    checks them). The radius is a third
    of the automatic one: these meshes are a few pixels thick, and the finite-radius bias (measured
    on AngularSector: +5.6% of the mean alpha at the automatic radius, +2.2% at half, +0.4% at a
    quarter) is then below the statistical tolerance."""
    from pbvr.addon import api
    from pbvr.addon.scene import compat
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction, data_range

    path = real_file(name)
    mesh = read_mesh(path)
    f = mesh.scalar_field(field, component)
    lo, hi = data_range(*f.range)
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.1), (hi, 0.8)],
                                        unit_length=mesh.default_unit_length())
    cam = C.frame_bounds(mesh.bounds, 24, 24)
    M = 64
    ref = render_reference(mesh, f, tf, cam, shading="none")
    api.import_volume(path, field=field, component=component, tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.shading, s.seed = M, 1, "NONE", 3
    s.particle_radius = C.auto_radius(cam, mesh.bounds, 1) / 3
    img = api.render(scene)
    d = img.rgba.astype(np.float64) - ref.rgba
    se = img.error.astype(np.float64)
    covered = (ref.rgba[..., 3] >= 5.0 / M) & (ref.rgba[..., 3] <= 1.0 - 5.0 / M)
    assert covered.sum() >= 40 and ref.rgba[..., 3].mean() > 0.02
    for c in range(4):
        se_mean = math.sqrt(np.mean(se[..., c] ** 2) / se[..., c].size)
        assert abs(d[..., c].mean()) < 4.5 * se_mean + 2e-4, (c, d[..., c].mean(), se_mean)
    inside = float(np.mean(np.abs(d[covered]) <= 2 * se[covered]))
    assert 0.88 < inside < 0.995, inside
