"""Depth compositing with a Cycles render (issue 6): PBVR's Z pass uses Blender's convention
(planar view depth, the same as Cycles' Depth pass), so a Cycles image of other objects composites
with the PBVR image by depth. The composite of separate renders is checked against PBVR drawing
the same object in its own passes (exact mixing)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, save_tets

ALPHA, UNIT = 0.3, 0.25


def _plane(bpy, z, color, half=1.5):
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(-half, -half, z), (half, -half, z), (half, 0.0, z), (-half, 0.0, z)], [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new("plane", me)
    mat = bpy.data.materials.new("m")
    mat.diffuse_color = (*color, 1.0)
    try:  # an emission-like flat colour for Cycles: principled base colour, no specular
        bsdf = mat.node_tree.nodes.get("Principled BSDF")
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    except AttributeError:
        pass
    obj.data.materials.append(mat)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _read_multilayer(path):
    import OpenEXR

    out = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for k, v in part.channels.items():
                out[k] = np.array(v.pixels)
    return out


@pytest.mark.parametrize("where", ["front", "behind"])
def test_cycles_depth_composite_matches_mixed_pbvr(scene, tmp_path, where):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-0.8, -0.8, -0.25), (0.8, 0.8, 0.25), n=(4, 4, 2))
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    cam = Camera("persp", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=30.0, width=32, height=32)
    z_plane = 0.6 if where == "front" else -0.6

    # 1. Cycles: only the plane (the lower half of the image), Depth pass, multilayer EXR
    _plane(bpy, z_plane, (0.8, 0.1, 0.1))
    api.set_scene_camera(scene, cam)
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.device = "CPU"
    scene.render.film_transparent = True
    scene.view_layers[0].use_pass_z = True
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.file_format = "OPEN_EXR_MULTILAYER"
    scene.render.filepath = str(tmp_path / "cycles.exr")
    bpy.ops.render.render(write_still=True)
    cyc = _read_multilayer(tmp_path / "cycles.exr")
    c_rgba = np.stack([cyc[f"ViewLayer.Combined.{c}"] for c in "RGBA"], -1)
    c_z = cyc["ViewLayer.Depth.Z"]
    hit = c_rgba[..., 3] > 0.99
    assert hit[16:].all() and not hit[:15].any()  # row 0 at the top: the plane fills the lower half
    assert np.allclose(c_z[hit], 3.0 - z_plane, rtol=1e-4)  # planar depth, like PBVR's Z

    # 2. PBVR: the volume alone (plane hidden from PBVR), then with the plane in its passes
    plane = bpy.data.objects["plane"]
    plane["pbvr_color"] = [float(v) for v in c_rgba[hit][:, :3].mean(axis=0)]  # the same flat colour as Cycles shows
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(path, field="s", tf=tf, unit_length=UNIT)
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level, scene.pbvr.shading = 32, 2, "NONE"
    plane.hide_render = True
    vol_only = api.render(scene)
    plane.hide_render = False
    mixed = api.render(scene)

    # 3. depth composite: the nearer of the two per pixel, the PBVR image 'over' when it is nearer
    p, pz = vol_only.rgba.astype(np.float64), vol_only.depth
    over = p + (1.0 - p[..., 3:4]) * c_rgba
    comp = np.where((c_z < pz)[..., None], c_rgba, over)
    d = comp - mixed.rgba
    se = math.sqrt(np.mean(mixed.error[..., 3] ** 2) / mixed.error[..., 3].size)
    for c in range(4):
        assert abs(d[..., c].mean()) < 5 * se + 5e-3, (where, c, d[..., c].mean(), se)
    if where == "front":  # in front, the opaque plane hides the volume completely
        assert np.allclose(comp[20:, :, 3], 1.0) and np.allclose(mixed.rgba[20:, 8:24, 3], 1.0)


def test_semi_transparent_surfaces_draw_the_same_whatever_order_the_scene_lists_them(scene, tmp_path):
    """Two half-transparent planes over a slab, created in one order and then in the other: the
    depsgraph lists them in creation order, and the image is bit for bit the same (each object's
    stochastic-transparency draws are keyed by its name, not by its place in the list)."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pts, tets = box_tets((-0.8, -0.8, -0.25), (0.8, 0.8, 0.25), n=(4, 4, 2))
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": pts[:, 0]})
    cam = Camera("persp", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=30.0, width=24, height=24)
    images = []
    for order in ((0.6, 0.4), (0.4, 0.6)):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        sc = bpy.context.scene
        api.import_volume(path, field="s", opacity=ALPHA, unit_length=UNIT)
        for z in order:
            obj = _plane(bpy, z, (0.2 + z, 0.3, 0.5))
            obj.name = f"plane at {z}"
            obj["pbvr_opacity"] = 0.5
        api.set_scene_camera(sc, cam)
        sc.pbvr.repetition_level, sc.pbvr.subpixel_level, sc.pbvr.seed = 6, 1, 3
        assert [o.name for o in sc.objects if o.type == "MESH" and "plane" in o.name] == [f"plane at {z}" for z in order]
        images.append(api.render(sc).rgba.copy())
    assert images[0][..., 3].max() > 0.3
    assert np.array_equal(images[0], images[1])
