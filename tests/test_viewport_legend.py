"""The legend in the 3D viewport (issue 11 §4): a POST_PIXEL draw handler (addon/ui/viewport_legend.py)
that draws the scalar bar with gpu and blf from core/legend.py's layout. The bpy module opens no
window, so Blender's own call of the handler in a 3D view cannot happen here. What is tested: the
handler is added by register() and removed by unregister(); the layout with blf's text sizes sits in
its corner; and the handler itself, called with a region-like context inside a GPU context, draws
into an offscreen framebuffer of the region's size (pixel-space matrices, as Blender sets them for
POST_PIXEL): nothing outside the layout's panel, the panel's translucent black, the bar's rows in the
transfer function's colours (sRGB-encoded), white text at the labels, and no file read while drawing."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from conftest import box_tets, save_tets


def _tf():
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap("plasma", (0.0, 2.5), opacity=0.3, unit_length=0.1)


def test_handler_is_added_by_register_and_removed_by_unregister(blender):
    from pbvr.addon.ui import viewport_legend

    assert viewport_legend._handle is not None  # pbvr.register() (the blender fixture) added it
    old = viewport_legend._handle
    viewport_legend.unregister()
    try:
        assert viewport_legend._handle is None
        with pytest.raises(ValueError):  # Blender no longer has it
            blender.types.SpaceView3D.draw_handler_remove(old, "WINDOW")
    finally:
        viewport_legend.register()
    assert viewport_legend._handle is not None and viewport_legend._handle is not old
    viewport_legend.register()  # once only
    assert viewport_legend._handle is not None


def _context(scene, w, h, shading="RENDERED"):
    return SimpleNamespace(scene=scene, region=SimpleNamespace(width=w, height=h),
                           space_data=SimpleNamespace(type="VIEW_3D", shading=SimpleNamespace(type=shading)))


@pytest.fixture
def legend_scene(scene, tmp_path):
    from pbvr.addon import api

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    path = save_tets(tmp_path / "v.vtu", pts, tets, point_data={"s": 1.25 + 1.25 * pts[:, 0]})
    vol = api.import_volume(path, field="s", colormap="plasma", opacity=0.3, scalar_range=(0.0, 2.5))
    scene.render.engine = "PBVR"
    scene.pbvr.legend = True
    scene.pbvr.legend_position, scene.pbvr.legend_size = "TOP_LEFT", 0.5
    return scene, vol


def test_what_is_drawn_comes_from_renders_and_the_setting_toggles_it(legend_scene):
    from pbvr.addon import api
    from pbvr.addon.render import rendering
    from pbvr.addon.ui import viewport_legend

    scene, vol = legend_scene
    api.STATE.legend_sources.clear()
    ctx = _context(scene, 200, 150)
    assert not viewport_legend.should_draw(ctx)  # nothing rendered yet: nothing to show
    src = rendering.legend_source(scene)  # as the viewport's ensemble and F12 renders do
    assert api.STATE.legend_sources[scene.name] is src and src[1] == "s"
    assert src[0].scalar_range == pytest.approx((0.0, 2.5))
    assert viewport_legend.should_draw(ctx)
    scene.pbvr.legend = False
    assert not viewport_legend.should_draw(ctx)
    scene.pbvr.legend = True
    assert not viewport_legend.should_draw(_context(scene, 200, 150, shading="SOLID"))
    scene.render.engine = "BLENDER_WORKBENCH"
    assert not viewport_legend.should_draw(ctx)


@pytest.mark.parametrize("position", ["top-left", "bottom-right"])
def test_blf_layout_sits_in_its_corner(blender, position):
    from pbvr.addon.ui import viewport_legend
    from pbvr.addon.core import legend

    W, H = 320, 200
    lay = viewport_legend.layout(W, H, (_tf(), "density", "t = 2"), position, 0.4)
    margin = max(2, round(0.03 * min(W, H)))
    x0, y0, x1, y1 = lay.panel
    assert (x0 == margin) if position.endswith("left") else (x1 == W - margin)
    assert (y0 == margin) if position.startswith("top") else (y1 == H - margin)
    assert lay.bar[3] - lay.bar[1] == round(0.4 * H)
    assert all(b.w > 0 and b.h > 0 and x0 <= b.x and b.x + b.w <= x1 and y0 <= b.y for b in lay.labels)
    assert [t for _, t, _, _ in lay.ticks] == ["0.0", "0.5", "1.0", "1.5", "2.0", "2.5"]
    # the same bar and ticks as the rendered legend's layout (its texts are sized by FreeType)
    ref = legend.legend_layout(W, H, _tf(), "density", position, 0.4, "t = 2")
    assert np.allclose(lay.bar_values, ref.bar_values) and lay.font_px == ref.font_px


def test_the_handler_draws_the_layout_into_the_region(legend_scene, monkeypatch):
    import gpu
    from mathutils import Matrix

    from pbvr.addon.render import gpu_context, rendering
    from pbvr.addon.ui import viewport_legend
    from pbvr.addon.core import mesh as mesh_mod

    scene, vol = legend_scene
    src = rendering.legend_source(scene)
    tf = src[0]
    W, H = 200, 150

    def refuse(*a, **kw):
        raise AssertionError("a file read while drawing")

    monkeypatch.setattr(mesh_mod, "read_mesh", refuse)

    def run():
        off = gpu.types.GPUOffScreen(W, H, format="RGBA16F")
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0))
            with gpu.matrix.push_pop():  # the pixel-space matrices of a POST_PIXEL handler
                gpu.matrix.load_matrix(Matrix.Identity(4))
                gpu.matrix.load_projection_matrix(Matrix([[2 / W, 0, 0, -1], [0, 2 / H, 0, -1], [0, 0, -1, 0],
                                                          [0, 0, 0, 1]]))
                viewport_legend.draw_handler(_context(scene, W, H))
            px = np.array(fb.read_color(0, 0, W, H, 4, 0, "FLOAT").to_list(), dtype=np.float32)
        off.free()
        return px[::-1]  # rows from the top, as the layout's

    px = gpu_context.run(run)
    lay = viewport_legend.layout(W, H, src, **rendering.legend_settings(scene))
    x0, y0, x1, y1 = lay.panel
    inside = np.zeros((H, W), bool)
    inside[y0:y1, x0:x1] = True
    assert np.all(px[~inside] == 0.0)  # nothing outside the panel
    # the panel: translucent black where nothing else is (its top-left padding)
    pad = lay.bar[0] - x0
    corner = px[y0:y0 + pad, x0:x0 + pad]
    np.testing.assert_allclose(corner[..., 3], 0.55, atol=2e-3)
    assert np.all(corner[..., :3] == 0.0)
    # the bar: each row the TF's colour at its value (opaque: alpha 1)
    bx0, by0, bx1, by1 = lay.bar
    col = px[by0:by1, (bx0 + bx1) // 2]
    np.testing.assert_allclose(col[:, 3], 1.0, atol=1e-3)
    # sRGB-encoded (the built-in shaders' input; a non-sRGB offscreen keeps it as given)
    np.testing.assert_allclose(col[:, :3], viewport_legend.linear_to_srgb(tf.color(lay.bar_values)), atol=2e-3)
    assert np.abs(col[0, :3] - col[-1, :3]).max() > 0.3  # top (max) and bottom (min) differ
    # the ticks: white marks right of the bar at their rows
    for _, _, row, (t0, t1) in lay.ticks:
        np.testing.assert_allclose(px[row, t0:t1, :3], 1.0, atol=2e-3)
    # the labels (blf): white text inside each label's box, none right of the panel
    for box in lay.labels + [lay.title]:
        patch = px[max(box.y - 2, 0):box.y + box.h + 2, box.x:box.x + box.w + 2, :3]
        assert patch.min(axis=2).max() > 0.8, box.text


def test_the_viewport_ensemble_fills_what_the_handler_shows(legend_scene):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.render import gpu_context, viewport
    from pbvr.addon.core.camera import Camera

    scene, vol = legend_scene
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 2, 1
    api.STATE.legend_sources.clear()
    cam = Camera("persp", position=[2.2, -2.8, 1.9], target=[0, 0, 0], up=[0, 0, 1], fov_deg=35, width=24, height=16)
    session = viewport.ViewportSession()
    gpu_context.run(lambda: session.sync(scene, bpy.context.evaluated_depsgraph_get(), cam))
    tf, title, time_label = api.STATE.legend_sources[scene.name]
    assert title == "s" and time_label == "" and tf.scalar_range == pytest.approx((0.0, 2.5))
    assert np.allclose(tf.color([0.0, 1.25, 2.5]), api.transfer_function(vol.pbvr_volume).color([0.0, 1.25, 2.5]))
