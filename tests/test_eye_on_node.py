"""The eye exactly on a mesh node (a camera at the origin of a mesh with a node there): the cells
that touch the eye keep a finite particle count, and the image is the analytic one of a
homogeneous cube seen from its centre node; it costs about what an eye a hair away costs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, save_tets

ALPHA, UNIT = 0.3, 0.5  # opacity of a slab of thickness UNIT: τ = −ln(1 − α)/UNIT


@pytest.fixture
def cube(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4))  # a node at the centre
    assert np.any(np.all(pts == 0.0, axis=1))
    path = save_tets(tmp_path / "cube.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(path, field="s", tf=tf, unit_length=UNIT)
    st = scene.pbvr
    st.repetition_level, st.subpixel_level, st.shading, st.render_path = 96, 1, "NONE", "STREAMING"
    return scene


def _render(scene, eye):
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    cam = Camera("persp", position=eye, target=np.asarray(eye) + [0.3, 1.0, 0.2], up=[0, 0, 1], fov_deg=70.0,
                 width=20, height=16)
    api.set_scene_camera(scene, cam)
    return api.render(scene), cam


def test_eye_on_the_centre_node_renders_the_analytic_cube(cube):
    """Per pixel within the error channel; the image mean (whose error the pixels' correlation
    raises: one particle near the eye covers many pixels) against the spread over 8 seeds."""
    means = []
    for seed in range(8):
        cube.pbvr.seed = seed
        img, cam = _render(cube, [0.0, 0.0, 0.0])
        _, d = cam.pixel_rays()
        dist = 1.0 / np.abs(d).max(axis=-1)  # from the centre to the cube's boundary along each ray
        exact = 1.0 - np.exp(math.log(1 - ALPHA) / UNIT * dist)
        a, se = img.rgba[..., 3], img.error[..., 3]
        if seed == 0:
            within = np.mean(np.abs(a - exact) <= 2 * np.maximum(se, 1e-6))
            assert within > 0.85, within
            c = img.rgba[..., :3] / np.maximum(a, 1e-9)[..., None]  # one colour, premultiplied by α
            np.testing.assert_allclose(c[a > 0.05], np.broadcast_to(c[a > 0.05][0], c[a > 0.05].shape), atol=1e-4)
        means.append(float(a.mean() - exact.mean()))
    m = np.asarray(means)
    assert abs(m.mean()) < 3.5 * m.std(ddof=1) / math.sqrt(len(m)) + 1e-4, m


def test_eye_on_a_node_costs_what_an_eye_a_hair_away_costs(cube):
    on, _ = _render(cube, [0.0, 0.0, 0.0])
    near, _ = _render(cube, [0.004, -0.003, 0.002])
    assert 0.5 < on.meta["candidates"] / near.meta["candidates"] < 2.0, (on.meta["candidates"],
                                                                        near.meta["candidates"])
    np.testing.assert_allclose(on.rgba[..., 3].mean(), near.rgba[..., 3].mean(), atol=0.02)
