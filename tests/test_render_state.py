"""The render state (addon/scene/render_state.py): one object owns the last result and error of each
scene, the particle and streaming caches and what panels show about a file. Results and errors
through real renders, the particle cache through ``particles_for`` on a real volume (reused for the
same inputs, a new set when the TF or the field changes, the old one back when it changes back),
and a failed file read kept so that it is not read again at every redraw."""
import os

import numpy as np
import pytest

from conftest import box_tets, save_tets


def test_bounded_cache_drops_least_recently_used():
    from pbvr.addon.scene.render_state import BoundedCache

    c = BoundedCache(2)
    c.put("a", 1)
    c.put("b", 2)
    assert c.get("a") == 1  # "a" is now the most recent
    c.put("c", 3)
    assert "b" not in c and c.keys() == ["a", "c"] and len(c) == 2
    made = []
    assert c.setdefault("a", lambda: made.append(1) or 9) == 1 and not made  # present: not made
    assert c.setdefault("d", dict) == {} and c.keys() == ["a", "d"]


def test_results_and_errors_lifecycle():
    from pbvr.addon.scene.render_state import RenderState

    st = RenderState()
    st.succeed("S", "image 1")
    st.begin("S")  # a new render: the old result is gone until it succeeds
    assert st.result("S") is None and st.error("S") is None
    st.fail("S", "the scene has no camera")
    assert st.result("S") is None and st.error("S") == "the scene has no camera"
    assert st.take_error("S") == "the scene has no camera" and st.error("S") is None
    st.fail("S", "render cancelled")
    st.succeed("S", "image 2")  # success clears the error
    assert st.result("S") == "image 2" and st.error("S") is None
    st.succeed("T", "image 3")
    st.forget("S")
    assert st.result("S") is None and st.result("T") == "image 3"


def test_failed_read_is_cached_until_the_file_changes(tmp_path):
    from pbvr.addon.core.errors import PBVRError
    from pbvr.addon.scene.render_state import RenderState

    st = RenderState()
    path = str(tmp_path / "broken.vtu")
    with open(path, "w") as f:
        f.write("not a mesh")
    calls = []

    def read():
        calls.append(1)
        raise PBVRError("cannot read broken.vtu")

    assert st.file_info(path) is None  # not read yet; file_info itself never reads
    for _ in range(3):
        info = st.read_file_info(path, "", read)
        assert info.error == "cannot read broken.vtu" and info.n_steps == 0
    assert len(calls) == 1 and st.file_reads == 1 and st.file_info(path) is info
    with open(path, "w") as f:
        f.write("still not a mesh, but longer")  # a new size (and mtime): a new key
    os.utime(path, ns=(1, 1))
    assert st.file_info(path) is None
    assert st.read_file_info(path, "", lambda: (3, ["a"])).fields == ("a",) and st.file_reads == 2
    assert st.read_file_info(path, "block", lambda: (1, [])).n_steps == 1  # another block, another entry


def test_volume_file_info_and_a_broken_file(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.scene import volumes

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    path = save_tets(tmp_path / "v.vtu", pts, tets, point_data={"s": pts[:, 0]})
    vol = api.import_volume(path, field="s")
    info = volumes.file_info(vol.pbvr_volume)  # filled by the import: a panel shows it at once
    assert info is not None and info.error is None and info.n_steps <= 1 and "s" in info.fields
    bad = tmp_path / "bad.vtu"
    bad.write_text("<VTKFile> this is not a mesh")
    vol.pbvr_volume.filepath = str(bad)
    assert volumes.file_info(vol.pbvr_volume) is None
    n0 = api.STATE.file_reads
    first = volumes.read_file_info(vol.pbvr_volume)
    again = volumes.read_file_info(vol.pbvr_volume)
    assert first.error and again is first and api.STATE.file_reads == n0 + 1
    assert volumes.file_info(vol.pbvr_volume) is first


def test_render_result_and_error_through_the_engine(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core import camera as C

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    path = save_tets(tmp_path / "v.vtu", pts, tets, point_data={"s": pts[:, 0] + 2.0})
    vol = api.import_volume(path, field="s", opacity=0.3)
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 2, 1
    api.set_scene_camera(scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 16, 16))
    vol.pbvr_volume.field = "no such field"
    with pytest.raises(api.PBVRError, match="no such field"):
        api.render(scene)  # the engine's error, handed back through the state
    assert api.STATE.result(scene.name) is None and api.STATE.error(scene.name) is None  # taken by render
    vol.pbvr_volume.field = "s"
    image = api.render(scene)
    assert api.STATE.result(scene.name) is image and image.rgba[..., 3].max() > 0
    assert api.export_exr(str(tmp_path / "o.exr"), scene) is image  # the stored result, not a new render


def test_particle_cache_reuse_and_invalidation(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core import camera as C

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    path = save_tets(tmp_path / "v.vtu", pts, tets,
                     point_data={"s": pts[:, 0] + 2.0, "t": np.exp(-np.sum(pts ** 2, axis=1))})
    vol = api.import_volume(path, field="s", opacity=0.3)
    cam = C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 16, 16)
    api.set_scene_camera(scene, cam)
    scene.pbvr.repetition_level = 2
    api.STATE.particles.clear()

    def particles():
        return api.particles_for(vol, scene, cam)[0]

    p1 = particles()
    assert particles() is p1 and len(api.STATE.particles) == 1  # same inputs: the cached set
    vol.pbvr_volume.opacity_points[0].alpha *= 2.0  # a TF change: a new key, new particles
    p2 = particles()
    assert p2 is not p1 and len(api.STATE.particles) == 2 and p2.count != p1.count
    vol.pbvr_volume.opacity_points[0].alpha /= 2.0  # back: the first set again, not regenerated
    assert particles() is p1 and len(api.STATE.particles) == 2
    vol.pbvr_volume.field = "t"  # a field change: a new set whose values are the other field's
    p3 = particles()
    assert p3 is not p1 and len(api.STATE.particles) == 3
    assert p3.values.max() <= 1.0 + 1e-6 and p1.values.min() >= 1.0 - 1e-6  # t = exp(-|x|²) ≤ 1 ≤ s = x + 2
    assert p1.values.mean() > 1.5 > 1.0 > p3.values.mean()
    for k in range(api.STATE.particles.limit):  # other renders push the oldest out (limit 4)
        scene.pbvr.seed = 100 + k
        particles()
    scene.pbvr.seed = 0
    assert len(api.STATE.particles) == api.STATE.particles.limit
    assert particles() is not p3  # dropped from the cache: made again, the same particles
    assert np.array_equal(particles().positions, p3.positions)
