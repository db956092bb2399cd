"""Animation renders (`blender -b file.blend -a`, issue 11 §3): a keyframed camera and a keyframed
volume object render each frame where the frame puts them. The render takes the camera and the
volumes' placement from the objects as evaluated in its own depsgraph, not from the original
objects (which an animation render does not move)."""
from __future__ import annotations

import numpy as np

from conftest import animation_frames, box_tets, save_tets


def _slab_scene(scene, tmp_path, n: int, seed: int, size: int):
    """A jittered slab (n × n × 2 blocks, s = 0.5 + 0.4x, viridis) seen by a perspective camera at a
    size × size render: the volume object."""
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera

    pts, tets = box_tets((-1, -1, -0.5), (1, 1, 0.5), n=(n, n, 2), jitter=0.2, seed=seed)
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": 0.5 + 0.4 * pts[:, 0]})
    vol = api.import_volume(path, field="s", colormap="viridis", opacity_points=[(0.1, 0.1), (0.9, 0.7)])
    api.set_scene_camera(scene, Camera("persp", position=[2.5, -3.0, 2.0], target=[0, 0, 0], up=[0, 0, 1],
                                       fov_deg=40, width=size, height=size))
    scene.render.resolution_x = scene.render.resolution_y = size
    return vol


def test_animation_render_follows_a_keyframed_camera_and_volume(scene, tmp_path):
    from pbvr.addon import api

    vol = _slab_scene(scene, tmp_path, n=4, seed=6, size=24)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed = 8, 1, 3
    cam = scene.camera
    cam.keyframe_insert("location", frame=1)
    vol.keyframe_insert("location", frame=1)
    cam.location.x += 0.8
    vol.location.z += 0.3
    cam.keyframe_insert("location", frame=2)
    vol.keyframe_insert("location", frame=2)
    stills = {}
    for frame in (1, 2):
        scene.frame_set(frame)
        stills[frame] = api.render(scene).rgba
    assert np.abs(stills[1] - stills[2]).max() > 0.05  # the keys move the image
    for frame, got in animation_frames(scene, tmp_path, 1, 2).items():
        assert np.array_equal(got, stills[frame]), frame


def test_frames_whose_camera_alone_moves_reuse_the_volume_textures(scene, tmp_path, monkeypatch):
    """Issue 11 §3: an animation whose camera alone moves uploads the volume's static tables (nodes,
    cells, TF) once; the later frames reuse those textures and equal stills from a fresh upload."""
    from pbvr.addon import api
    from pbvr.addon.render import ensemble

    _slab_scene(scene, tmp_path, n=4, seed=8, size=24)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed = 8, 1, 5
    cam = scene.camera
    for frame in (1, 2, 3):
        cam.keyframe_insert("location", frame=frame)
        cam.location.x += 0.6
    stills = {}
    for frame in (1, 2, 3):
        scene.frame_set(frame)
        api.STATE.clear_caches()  # new tables, a fresh upload
        stills[frame] = api.render(scene).rgba
    assert np.abs(stills[1] - stills[3]).max() > 0.05  # the camera moves the image
    api.STATE.clear_caches()
    renderers = []
    init = ensemble.EnsembleRenderer.__init__

    def recording(self, *a, **kw):
        init(self, *a, **kw)
        renderers.append(self)

    monkeypatch.setattr(ensemble.EnsembleRenderer, "__init__", recording)
    frames = animation_frames(scene, tmp_path, 1, 3)
    assert [r.reused_tables for r in renderers] == [0, 1, 1]  # uploaded at frame 1 only
    for frame, got in frames.items():
        assert np.array_equal(got, stills[frame]), frame


def test_stored_path_animation_takes_the_radius_at_each_frame(scene, tmp_path):
    """Stored particles under -a: the automatic radius (half a subpixel at the volume) is taken
    where the frame puts the volume, so each frame equals the still render of that frame."""
    from pbvr.addon import api

    vol = _slab_scene(scene, tmp_path, n=3, seed=4, size=20)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.render_path = 4, 1, 2, "STORED"
    vol.keyframe_insert("location", frame=1)
    vol.location = (-1.5, 2.0, -1.0)  # farther from the camera: a larger automatic radius
    vol.keyframe_insert("location", frame=2)
    stills = {}
    for frame in (1, 2):
        scene.frame_set(frame)
        image = api.render(scene)
        assert image.meta["path"] == "stored"
        stills[frame] = image.rgba
    for frame, got in animation_frames(scene, tmp_path, 1, 2).items():
        assert np.array_equal(got, stills[frame]), frame
