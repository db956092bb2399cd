"""Camera and render settings the engine does not draw yet are named in the render's report (one
line each, also in the image's meta), never a silently different image; a plain camera has none."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import box_tets, save_tets


@pytest.fixture
def slab_scene(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pts, tets = box_tets((-1, -1, -0.5), (1, 1, 0.5), n=(2, 2, 1))
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    api.import_volume(path, field="s", colormap="viridis", opacity=0.5)
    api.set_scene_camera(scene, Camera("persp", position=[0.3, -0.4, 4.0], target=[0, 0, 0], up=[0, 1, 0],
                                       fov_deg=40.0, width=16, height=12))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 2, 1
    return scene


def _warnings(scene):
    from pbvr.addon import api

    img = api.render(scene)
    assert img.rgba[..., 3].max() > 0  # the slab is in view
    return img.meta["warnings"]


def test_plain_camera_has_no_warnings(slab_scene):
    assert _warnings(slab_scene) == []


@pytest.mark.parametrize("setting, words", [
    ("pano", "Panoramic camera (Mirror Ball) drawn as a perspective one"),
    ("dof_ortho", "Depth of field is rendered for perspective cameras only"),
    ("dof_ipbr", "Depth of field is not rendered by the I-PBR and hybrid methods"),
    ("motion_blur", "Motion blur is not rendered"),
    ("multiview", "Multiview with a camera per view is not rendered"),
])
def test_each_unsupported_setting_is_one_warning(slab_scene, setting, words):
    scene = slab_scene
    cam, r = scene.camera.data, scene.render
    if setting == "pano":
        cam.type, cam.panorama_type = "PANO", "MIRRORBALL"
    elif setting == "dof_ortho":
        cam.type, cam.dof.use_dof = "ORTHO", True
    elif setting == "dof_ipbr":
        cam.dof.use_dof, scene.pbvr.method = True, "IPBR"
    elif setting == "motion_blur":
        r.use_motion_blur = True
    elif setting == "multiview":
        r.use_multiview, r.views_format = True, "MULTIVIEW"
    warnings = _warnings(scene)
    assert len(warnings) == 1 and words in warnings[0], warnings
