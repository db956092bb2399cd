"""Every real file in ../shared/data/real/ imports and renders through the operators (issue 4)."""
from __future__ import annotations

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
    n = len(vol.pbvr_volume.particles.data.points)
    scene.render.engine = "PBVR"
    bpy.ops.render.render()
    image = api.LAST_RESULT[scene.name]
    assert image.meta["path"] in ("streaming", "stored") and image.rgba[..., 3].mean() > 1e-3
    assert np.all(np.isfinite(image.rgba)) and np.all(np.isfinite(image.error))
    scene.pbvr.render_path = "STORED"  # the point cloud's particles
    bpy.ops.render.render()
    image = api.LAST_RESULT[scene.name]
    assert image.meta["particles"] == n > 0
    assert np.all(np.isfinite(image.rgba)) and np.all(np.isfinite(image.error))
    assert image.rgba[..., 3].mean() > 1e-3
