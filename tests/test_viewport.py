"""The live viewport's stepper (issue 11 §1), driven as Blender would drive it, without a window:
the session of ``addon/render/viewport.py`` inside a GPU context with a region-like camera (the view and
window matrices a ``RegionView3D`` has), and its reset rules through real depsgraph updates."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from conftest import box_tets, save_tets


def _region(cam):
    """What ``context.region_data`` offers the engine: view and window matrices."""
    return SimpleNamespace(view_matrix=cam.view_matrix(), window_matrix=cam.projection_matrix(0.1, 100.0))


@pytest.fixture
def slab_scene(scene, tmp_path):
    from pbvr.addon import api

    pts, tets = box_tets((-1, -1, -0.5), (1, 1, 0.5), n=(6, 6, 3), jitter=0.2, seed=4)
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": 0.5 + 0.4 * pts[:, 0] * pts[:, 1]})
    vol = api.import_volume(path, field="s", colormap="viridis", opacity_points=[(0.1, 0.05), (0.9, 0.6)])
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed = 12, 2, 5
    return scene, vol


def _camera(**kw):
    from pbvr.addon.core.camera import Camera

    args = dict(position=[2.2, -2.8, 1.9], target=[0, 0, 0], up=[0, 0, 1], fov_deg=35, width=40, height=32)
    args.update(kw)
    return Camera("persp", **args)


@pytest.mark.parametrize("kind", ["persp", "ortho"])
def test_region_matrices_give_the_camera_back(kind):
    from pbvr.addon.render import viewport
    from pbvr.addon.core.camera import Camera

    cam = (_camera() if kind == "persp" else
           Camera("ortho", position=[1, -3, 2], target=[0.1, 0, 0], up=[0, 0, 1], ortho_scale=2.7, width=40, height=32))
    got = viewport.region_camera(_region(cam), 40, 32)
    assert got.type == kind
    np.testing.assert_allclose(got.view_matrix(), cam.view_matrix(), atol=1e-12)
    np.testing.assert_allclose(got.projection_matrix(0.5, 9.0), cam.projection_matrix(0.5, 9.0), atol=1e-12)


def test_stepped_viewport_ends_on_the_final_render(slab_scene):
    """Time slices of one repetition and more end on exactly the image F12 makes with the same
    camera, seed and settings (the repetitions do not depend on how they are batched), and every
    slice's status says how far it is."""
    from pbvr.addon import api
    from pbvr.addon.render import engine, gpu_context, viewport

    scene, _ = slab_scene
    cam = _camera()

    def run():
        session = viewport.ViewportSession()
        session.data_changed(scene)
        started = session.sync(scene, None, viewport.region_camera(_region(cam), cam.width, cam.height))
        seen, statuses = [], []
        while True:
            finished = session.step(scene, budget_s=0.0)  # one repetition per slice
            seen.append(session.renderer.repetitions)
            statuses.append(session.status(scene))
            if finished:
                break
        again = session.sync(scene, None, viewport.region_camera(_region(cam), cam.width, cam.height))
        # what F12 runs (engine.render_scene) for this camera, all repetitions in one call
        frame = engine.prepare_frame(scene, None, cam)
        batch, _ = engine.streaming_renderer(scene, frame)[0].render(12)
        return started, again, seen, statuses, session.image(), session.needs_redraw(scene), batch

    started, again, seen, statuses, image, redraw, batch = gpu_context.run(run)
    assert started and not again  # the same view and data: the ensemble is kept
    assert seen == list(range(1, 13)) and not redraw
    assert statuses[0].startswith("1/12 repetitions, RMS error ") and statuses[-1].startswith("12/12 ")
    assert image.rgba[..., 3].mean() > 0.05
    np.testing.assert_array_equal(image.rgba, batch.rgba)
    np.testing.assert_array_equal(image.error, batch.error)
    # and F12 through the scene camera (its lens and sensor round the field of view in float32, so
    # the particles differ a little): the same image within the ensemble's error
    api.set_scene_camera(scene, cam)
    scene.render.resolution_x, scene.render.resolution_y = cam.width, cam.height
    final = api.render(scene)
    assert final.meta["path"] == "streaming" and final.meta["repetition_level"] == 12
    d = final.rgba[..., 3].astype(np.float64) - image.rgba[..., 3]
    se = np.sqrt(final.error[..., 3].astype(np.float64) ** 2 + image.error[..., 3] ** 2)
    assert abs(d.mean()) < 4 * np.sqrt(np.mean(se ** 2) / se.size) + 1e-5


def test_moving_view_renders_reduced_then_refines(slab_scene):
    from pbvr.addon.render import gpu_context, viewport

    scene, _ = slab_scene
    scene.pbvr.viewport_divisor = 4
    a, b = _camera(), _camera(position=[2.0, -3.0, 1.7])

    def run():
        session = viewport.ViewportSession()
        log = []
        for cam in (a, b, b, b):
            rebuilt = session.sync(scene, None, viewport.region_camera(_region(cam), cam.width, cam.height))
            session.step(scene, budget_s=0.0)
            log.append((rebuilt, session.renderer.w, session.renderer.h, session.needs_redraw(scene)))
        return log

    log = gpu_context.run(run)
    assert log[0] == (True, 40, 32, True)  # the first view: full size
    assert log[1] == (True, 10, 8, True)  # the view moved: a quarter of the size, and more to come
    assert log[2][:3] == (True, 40, 32)  # the same view again: it stopped, refine at full size
    assert log[3][0] is False and log[3][1:3] == (40, 32)  # still: keep adding repetitions


def test_upscale_is_nearest_neighbour():
    from pbvr.addon.render import viewport

    small = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    big = viewport.upscale(small, 6, 4)
    assert big.shape == (4, 6, 4)
    np.testing.assert_array_equal(big[::2, ::2], small)
    np.testing.assert_array_equal(big[1::2, 1::2], small)


def test_reset_rules_follow_real_depsgraph_updates(slab_scene):
    """The handler Blender's viewport would run (view_update) marks the ensemble for a rebuild
    when a surface or the volume moves, an object is linked or the frame changes; a property set
    from Python (TF, settings) tags no depsgraph update, so view_draw compares the scene's
    fingerprint as well (``data_changed``), as here after each change. A selection changes neither."""
    import bpy

    from pbvr.addon.render import viewport

    scene, vol = slab_scene
    session = viewport.ViewportSession()
    session.data_changed(scene)
    session.dirty = False

    def on_update(scene_, depsgraph):  # what the engine's view_update runs
        viewport.on_depsgraph_update(session, scene_, depsgraph.updates)

    me = bpy.data.meshes.new("quad")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0)], [], [(0, 1, 2)])
    quad = bpy.data.objects.new("quad", me)
    scene.collection.objects.link(quad)
    bpy.app.handlers.depsgraph_update_post.append(on_update)
    try:
        def after(change, draw=False) -> bool:
            session.dirty = False
            change()
            bpy.context.view_layer.update()
            if draw:  # the fingerprint check of the next view_draw
                session.data_changed(scene)
            return session.dirty

        assert after(lambda: None) is True  # the quad just linked: a new surface
        assert after(lambda: None) is False
        assert after(lambda: quad.select_set(True), draw=True) is False  # a Scene update, same fingerprint
        assert after(lambda: setattr(vol.pbvr_volume, "unit_length", vol.pbvr_volume.unit_length * 2), True)
        assert after(lambda: setattr(vol.pbvr_volume.opacity_points[0], "alpha", 0.3), True)
        assert after(lambda: setattr(scene.pbvr, "subpixel_level", 1), True)
        assert after(lambda: setattr(scene.pbvr, "subpixel_level", 1), True) is False  # no change
        assert after(lambda: setattr(quad.location, "x", 0.5)) is True  # a surface moved
        assert after(lambda: setattr(vol.location, "z", 0.25)) is True  # the volume moved
        assert after(lambda: scene.frame_set(2), True) is True  # frame_change_post, not a depsgraph update
    finally:
        bpy.app.handlers.depsgraph_update_post.remove(on_update)


def test_stored_only_scene_says_so_in_the_viewport(slab_scene):
    from pbvr.addon.render import gpu_context, viewport

    scene, _ = slab_scene
    scene.pbvr.render_path = "STORED"
    cam = _camera()

    def run():
        session = viewport.ViewportSession()
        session.sync(scene, None, viewport.region_camera(_region(cam), cam.width, cam.height))
        return session.step(scene), session.image(), session.status(scene)

    finished, image, status = gpu_context.run(run)
    assert finished and image is None
    assert "streaming volumes only" in status and "F12" in status


def test_view_draw_draws_the_running_mean_into_the_region(slab_scene):
    """The engine's own view_draw, called as Blender calls it (pixel-space matrices, the region's
    framebuffer: here an offscreen one of the region's size) with a region-like context: after a
    few redraws the region holds the session's running mean, premultiplied, to half-float precision."""
    import bpy
    import gpu
    from mathutils import Matrix

    from pbvr.addon.render import engine, gpu_context

    scene, _ = slab_scene
    scene.pbvr.repetition_level = 4
    cam = _camera()
    w, h = cam.width, cam.height

    def run():
        eng = gpu_context.current_engine()
        ctx = SimpleNamespace(region=SimpleNamespace(width=w, height=h), region_data=_region(cam))
        depsgraph = bpy.context.evaluated_depsgraph_get()
        off = gpu.types.GPUOffScreen(w, h, format="RGBA16F")
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            with gpu.matrix.push_pop():
                gpu.matrix.load_matrix(Matrix.Identity(4))
                gpu.matrix.load_projection_matrix(Matrix([[2 / w, 0, 0, -1], [0, 2 / h, 0, -1], [0, 0, -1, 0],
                                                          [0, 0, 0, 1]]))
                for _ in range(6):
                    fb.clear(color=(0.0, 0.0, 0.0, 0.0))
                    engine.PBVRRenderEngine.view_draw(eng, ctx, depsgraph)
            px = np.array(fb.read_color(0, 0, w, h, 4, 0, "FLOAT").to_list(), dtype=np.float32)
        session = engine._viewport_session(eng)
        return px, session.image(), session.renderer.repetitions

    px, image, reps = gpu_context.run(run)
    assert reps == 4 and image.rgba[..., 3].mean() > 0.05
    np.testing.assert_allclose(px[::-1], image.rgba, atol=1e-3)  # GPU rows are bottom-up
