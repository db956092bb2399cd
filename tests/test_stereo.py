"""Stereo: with multiview on, the engine renders each of Blender's views (left and right) through
that view's eye, as Blender places it (convergence mode, interocular and convergence distances,
pivot), each with its own seed stream, into the render result's views. Tested on a thin opaque
plate facing the camera: the two views differ by the analytic parallax, each view equals a plain
render from its eye within statistics, and both views reach the saved files."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, save_tets

W, H, FOV = 64, 32, 40.0
DEPTH = 4.0  # the plate's distance from the camera (its mid-plane)
B = 0.2  # interocular distance


@pytest.fixture
def plate_scene(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pts, tets = box_tets((-0.6, -0.5, -0.02), (0.6, 0.5, 0.02), n=(4, 4, 1))
    path = save_tets(tmp_path / "plate.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    obj = api.import_volume(path, field="s", colormap="viridis", scalar_range=(0.0, 1.0), opacity=1.0,
                            unit_length=0.005)
    obj.rotation_euler[2] = 0.12  # the side edges cross the rows at every sub-pixel phase
    api.set_scene_camera(scene, Camera("persp", position=[0.0, 0.0, DEPTH], target=[0, 0, 0], up=[0, 1, 0],
                                       fov_deg=FOV, width=W, height=H))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level, scene.pbvr.seed = 24, 1, 3
    return scene


def _stereo(scene, mode, convergence, pivot="LEFT"):
    r, st = scene.render, scene.camera.data.stereo
    r.use_multiview, r.views_format = True, "STEREO_3D"
    st.convergence_mode, st.interocular_distance, st.convergence_distance, st.pivot = mode, B, convergence, pivot


def _render_views(scene):
    from pbvr.addon import api
    from pbvr.addon.scene.render_state import STATE

    img = api.render(scene)
    views = STATE.view_result(scene.name)
    assert views is not None and list(views) == ["left", "right"], views
    assert views["left"] is img
    return views


def _centres(img) -> np.ndarray:
    """The plate's centre in each middle row (the alpha-weighted mean image x): the plate is turned
    a little about the view axis, so its edges fall at every sub-pixel phase across the rows and
    the rows' mean shift between two views is the disparity to a small fraction of a pixel."""
    a = img.rgba[H // 4: 3 * H // 4, :, 3].astype(np.float64)
    x = np.arange(W) + 0.5
    return (a * x).sum(axis=1) / a.sum(axis=1)


def _focal_px() -> float:
    return W / (2.0 * math.tan(math.radians(FOV) / 2.0))


def _disparity(views) -> float:
    return float(np.mean(_centres(views["right"]) - _centres(views["left"])))


def _within_statistics(a, b, k=5.0):
    d = np.abs(a.rgba.astype(np.float64) - b.rgba)
    se = np.sqrt(a.error.astype(np.float64) ** 2 + b.error.astype(np.float64) ** 2)
    return float(np.mean(d <= k * se + 2e-3)), float(np.abs(d).mean())


def test_offaxis_views_differ_by_the_analytic_parallax_and_each_is_its_eyes_render(plate_scene, tmp_path):
    """Off-axis, the left eye the camera (pivot Left): a point at depth z moves by
    b·f·(1/C − 1/z) pixels from the left view to the right one. The left view is the plain render
    (same seed: identical); the right view equals a plain render from the right eye (the camera
    moved by b along its x axis, shifted by −b·lens/(sensor·C)) within statistics, drawn from
    another seed stream. Both views reach the files Blender writes."""
    import bpy

    from pbvr.addon import api

    scene = plate_scene
    mono = api.render(scene)
    C = 2.0
    _stereo(scene, "OFFAXIS", C)
    out = str(tmp_path / "stereo_")
    scene.render.filepath, scene.render.image_settings.file_format = out, "OPEN_EXR"
    scene.render.image_settings.views_format = "INDIVIDUAL"
    bpy.ops.render.render(write_still=True, scene=scene.name)
    from pbvr.addon.scene.render_state import STATE

    views = STATE.view_result(scene.name)
    assert sorted(views) == ["left", "right"]
    assert views["left"].meta["warnings"] == [] and views["right"].meta["view"] == "right"
    expected = B * _focal_px() * (1.0 / C - 1.0 / DEPTH)
    measured = _disparity(views)
    print(f"off-axis disparity {measured:.3f} px, analytic {expected:.3f} px")
    assert abs(measured - expected) < 0.05
    np.testing.assert_array_equal(views["left"].rgba, mono.rgba)
    assert views["left"].meta["seed"] != views["right"].meta["seed"]
    assert not np.array_equal(views["right"].rgba, views["left"].rgba)

    # the files: Blender's views of the render result (…_L / …_R), each the view's own pixels
    from pbvr.addon.core.exr import read_exr

    for name, suffix in (("left", "_L"), ("right", "_R")):
        channels, header = read_exr(out + suffix + ".exr")
        np.testing.assert_allclose(channels["A"], views[name].rgba[..., 3], atol=1e-3)

    # the right view against a plain render from the right eye
    r = scene.render
    r.use_multiview = False
    cam = scene.camera
    d = cam.data
    cam.location = (B, 0.0, DEPTH)
    d.shift_x = -B * d.lens / (d.sensor_width * C)
    eye = api.render(scene)
    ok, mad = _within_statistics(views["right"], eye)
    print(f"right view vs the right eye's render: {ok:.4f} of values within 5 se, mean |diff| {mad:.4f}")
    assert ok > 0.995
    assert abs(np.mean(_centres(eye) - _centres(views["right"]))) < 0.05


def _plate_centres(cam) -> np.ndarray:
    """:func:`_centres` of the plate's mid-plane (z = 0) as the camera's pixel-centre rays see it."""
    from pbvr.addon.core.camera import Camera

    o, d = Camera.pixel_rays(cam)
    p = o + d * (-o[..., 2:3] / d[..., 2:3])
    c, s = math.cos(0.12), math.sin(0.12)
    u, v = c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]  # the plate's own axes
    a = ((np.abs(u) <= 0.6) & (np.abs(v) <= 0.5)).astype(np.float64)[H // 4: 3 * H // 4]
    x = np.arange(W) + 0.5
    return (a * x).sum(axis=1) / a.sum(axis=1)


@pytest.mark.parametrize("mode, pivot", [("PARALLEL", "LEFT"), ("TOE", "CENTER")])
def test_parallel_and_toe_in_views(plate_scene, mode, pivot):
    """Parallel eyes converge at infinity: disparity −b·f/z. Toe-in eyes (pivot Center: each eye
    b/2 aside, turned towards the point at the convergence distance on the axis), the plate at
    that point: no disparity but the keystone of the plate turned by ±atan(b/2C) in each eye,
    which the eyes' pixel rays give (about 0.1 px)."""
    from pbvr.addon.core.camera import Camera

    scene = plate_scene
    _stereo(scene, mode, DEPTH, pivot)
    views = _render_views(scene)
    if mode == "PARALLEL":
        expected = -B * _focal_px() / DEPTH
    else:
        eyes = [Camera("persp", position=[x, 0.0, DEPTH], target=[0, 0, 0], up=[0, 1, 0], fov_deg=FOV, width=W,
                       height=H) for x in (-B / 2, B / 2)]
        expected = float(np.mean(_plate_centres(eyes[1]) - _plate_centres(eyes[0])))
    measured = _disparity(views)
    print(f"{mode} disparity {measured:.3f} px, expected {expected:.3f} px")
    assert abs(measured - expected) < 0.05
