"""Lines (streamlines, hyperstreamlines: Curve objects) are drawn in their own per-point colours,
as the transfer function coloured them, not in a default grey."""
from __future__ import annotations

import numpy as np

from conftest import DEMO


def test_lines_are_drawn_in_their_point_colours(scene):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.render import scene_geometry
    from pbvr.addon.scene import surfaces
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import geometry

    vol = api.import_volume(DEMO, field="density", opacity=0.0)  # a transparent volume: lines only
    mesh = api.volume_mesh(vol.pbvr_volume)
    c0 = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    # two straight lines across the middle, 5 points each: red to green, and blue
    t = np.linspace(-0.3, 0.3, 5)[:, None]
    pts = np.concatenate([c0 + t * [1.0, 0.0, 0.0], c0 + t * [0.0, 0.0, 1.0] + [0.0, 0.0, 0.0]])
    lines = geometry.Polylines(pts, np.array([0, 5, 10]))
    colors = np.zeros((10, 3), np.float32)
    colors[:5, 0] = np.linspace(1.0, 0.0, 5)
    colors[:5, 1] = np.linspace(0.0, 1.0, 5)
    colors[5:, 2] = 1.0
    obj = surfaces.add_lines_object(vol, lines, "lines", colors, opacity=1.0, line_width=3.0)
    cam = C.frame_bounds(mesh.bounds, 48, 48)
    api.set_scene_camera(scene, cam, offset=None)
    dg = bpy.context.evaluated_depsgraph_get()
    draws, counts = scene_geometry.collect(dg, scene, cam, cam.view_matrix(), 1)
    assert counts["lines"] == 2 and len(draws) == 1
    got = draws[0].colors[:, :3]
    # each ribbon quad takes its edge's two end colours: every drawn colour is one of the points'
    d = np.abs(got[:, None, :] - colors[None, :, :]).sum(axis=2).min(axis=1)
    assert d.max() < 1e-6
    assert {tuple(np.round(c, 4)) for c in got} == {tuple(np.round(c, 4)) for c in colors}
    # and the render shows them: the brightest pixels are not grey
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level, scene.pbvr.shading = 4, 1, "NONE"
    img = api.render(scene)
    rgb, a = img.rgba[..., :3], img.rgba[..., 3]
    lit = a > 0.5
    assert lit.sum() > 10
    spread = rgb[lit].max(axis=1) - rgb[lit].min(axis=1)  # grey has none
    assert np.median(spread) > 0.5
    assert obj.name in bpy.data.objects
