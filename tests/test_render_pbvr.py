"""The PBVR pipeline through Blender: slab against the analytic answer, noise against 1/√M,
reproducibility, EXR layout, operators on the demo and on a real mesh.

Every number here is a statistic of the rendered image against an analytic value, with a
tolerance of a few estimated standard errors (the image carries its own error estimate).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import DEMO, box_tets, save_tets

ALPHA, UNIT, THICK = 0.3, 0.25, 0.5  # opacity per unit length, unit length, slab thickness


def _grey() -> float:
    """The grayscale TF's colour at the middle of its range: mid-grey as displayed, scene-linear."""
    from pbvr.addon.core.transfer_function import TransferFunction

    g = float(TransferFunction.from_colormap("grayscale", (0.0, 2.0)).color(np.array([1.0]))[0, 0])
    assert abs(g - 0.2140) < 1e-3  # ((0.5 + 0.055)/1.055)^2.4
    return g


GREY = _grey()


@pytest.fixture(scope="module")
def slab_file(tmp_path_factory):
    pts, tets = box_tets((-0.8, -0.8, 0.0), (0.8, 0.8, THICK), n=(4, 4, 2), jitter=0.25)
    return save_tets(tmp_path_factory.mktemp("slab") / "slab.vtu", pts, tets,
                     point_data={"s": np.ones(len(pts))})


def render_file(path, cam, lr=16, ls=2, seed=0, opacity=ALPHA, unit=UNIT, field="s", rng=(0.0, 2.0),
                radius=0.0, shading="NONE", target_error=0.0, max_repetitions=1024):
    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    import bpy

    scene = bpy.context.scene
    for old in api.volumes(scene, render_only=False):  # one volume per render (two would fuse)
        bpy.data.objects.remove(old)
    mesh = read_mesh(path)
    tf = TransferFunction.from_colormap("grayscale", rng, opacity=opacity, unit_length=unit)
    api.import_volume(path, field=field, tf=tf, unit_length=unit, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = lr, ls, seed, shading
    s.particle_radius, s.target_error, s.max_repetitions = radius, target_error, max_repetitions
    return api.render(scene)


def expected_alpha_map(cam, z0=0.0, z1=THICK):
    """1 − (1 − α)^(L/u) per pixel with L the chord of the pixel's centre ray through the slab."""
    _, d = cam.pixel_rays()
    length = (z1 - z0) / np.abs(d[..., 2])
    return 1.0 - (1.0 - ALPHA) ** (length / UNIT)


def ortho_down(size=48, height=5.0, scale=1.0):
    from pbvr.addon.core.camera import Camera

    return Camera("ortho", position=[0, 0, height], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=scale,
                  width=size, height=size)


def persp_down(size=48, height=3.0, fov=20.0):
    from pbvr.addon.core.camera import Camera

    return Camera("persp", position=[0, 0, height], target=[0, 0, 0], up=[0, 1, 0], fov_deg=fov,
                  width=size, height=size)


def assert_matches(image, expected, sigmas=4.0):
    a = image.rgba[..., 3].astype(np.float64)
    se = image.error[..., 3].astype(np.float64)
    n = a.size
    se_mean = math.sqrt(np.mean(se ** 2) / n)
    diff = float(np.mean(a - expected))
    assert abs(diff) < sigmas * se_mean + 1e-4, (diff, se_mean)
    # per-pixel calibration: about 95% within 2 estimated standard errors
    inside = np.mean(np.abs(a - expected) <= 2 * se)
    assert 0.88 < inside < 0.995, inside
    assert np.all(np.isfinite(image.rgba)) and np.all(np.isfinite(image.error))


@pytest.mark.parametrize("camera", ["ortho", "persp_near", "persp_far"])
def test_slab_mean_alpha_matches_transmittance(scene, slab_file, camera):
    cam = {"ortho": ortho_down(), "persp_near": persp_down(height=2.5, fov=24.0),
           "persp_far": persp_down(height=40.0, fov=1.5)}[camera]
    image = render_file(slab_file, cam, lr=16, ls=2)
    assert_matches(image, expected_alpha_map(cam))
    # grayscale TF at s = 1 of [0, 2]: colour GREY, premultiplied colour = GREY·alpha
    rgb = image.rgba[..., :3].mean(axis=(0, 1))
    assert np.allclose(rgb, GREY * image.rgba[..., 3].mean(), atol=1e-4)
    assert image.meta["repetition_level"] == 16 and image.meta["particles"] > 0


def test_noise_falls_as_one_over_sqrt_m(scene, slab_file):
    cam = ortho_down(size=48)
    truth = expected_alpha_map(cam)
    rms, est = [], []
    for lr, ls in ((4, 1), (16, 2)):  # M = 4 and 64
        image = render_file(slab_file, cam, lr=lr, ls=ls, seed=3)
        a = image.rgba[..., 3]
        rms.append(float(np.sqrt(np.mean((a - truth) ** 2))))
        est.append(float(np.sqrt(np.mean(image.error[..., 3] ** 2))))
    ratio = rms[0] / rms[1]
    assert 3.0 < ratio < 5.4, (rms, ratio)  # √(64/4) = 4
    # the per-pixel error estimate tracks the true error at both levels
    for r, e in zip(rms, est):
        assert 0.75 < e / r < 1.3, (r, e)


def test_same_seed_same_pixels_and_other_seed_differs(scene, slab_file):
    cam = ortho_down(size=32)
    a = render_file(slab_file, cam, lr=4, ls=1, seed=11).rgba.copy()
    b = render_file(slab_file, cam, lr=4, ls=1, seed=11).rgba.copy()
    c = render_file(slab_file, cam, lr=4, ls=1, seed=12).rgba.copy()
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_device_is_a_scene_setting_that_the_environment_overrides(scene, slab_file, tmp_path, monkeypatch):
    """The Device setting (saved in the scene) picks the streaming path's renderer: the CPU engine's
    slab has the GPU's mean alpha within their standard errors; PBVR_DEVICE, where set, overrides
    the setting; ``--device`` sets it from the command line (the summary and the EXR header say
    which device rendered)."""
    import json

    from conftest import run_cli
    from pbvr.addon.core import cpu_engine, exr

    monkeypatch.delenv("PBVR_DEVICE", raising=False)
    cam = ortho_down(24)
    gpu = render_file(slab_file, cam, lr=8)
    assert scene.pbvr.device == "GPU" and gpu.meta["device"] == "gpu"
    why = cpu_engine.available()
    if why is not None:
        print(f"\nthe CPU engine is not available here ({why}): the setting's CPU renders not checked")
        return
    scene.pbvr.device = "CPU"
    cpu = render_file(slab_file, cam, lr=8)
    assert cpu.meta["device"] == "cpu" and "setting" in cpu.meta["device_reason"]
    se = math.sqrt((np.mean(gpu.error[..., 3].astype(np.float64) ** 2) + np.mean(cpu.error[..., 3] ** 2)) / 24 ** 2)
    assert abs(float(cpu.rgba[..., 3].mean()) - float(gpu.rgba[..., 3].mean())) < 4 * se + 1e-6
    monkeypatch.setenv("PBVR_DEVICE", "gpu")  # the environment overrides the scene's setting
    assert render_file(slab_file, cam, lr=8).meta["device"] == "gpu"
    monkeypatch.delenv("PBVR_DEVICE")
    out = tmp_path / "cli.exr"
    rc, stdout, stderr = run_cli("render", slab_file, "--field", "s", "--size", 16, 16, "--lr", 2, "--device", "cpu",
                                 "--out", out, "--quiet")
    assert rc == 0, stderr
    assert json.loads(stdout.splitlines()[-1])["device"] == "cpu" == exr.read_exr(str(out))[1]["pbvr.device"]


def test_depth_is_view_z_of_nearest_hit(scene, slab_file):
    cam = ortho_down(size=32, height=5.0)
    image = render_file(slab_file, cam, lr=8, ls=1, opacity=0.9)
    z = image.depth
    hit = image.rgba[..., 3] > 0
    assert np.all(np.isinf(z[~hit])) and np.all(np.isfinite(z[hit]))
    # the slab's top face is at view depth 5 - 0.5 = 4.5, its bottom at 5: nearest hits just below 4.5
    assert 4.5 - 1e-3 <= z[hit].min() and z[hit].max() <= 5.0 + 1e-3
    assert np.median(z[hit]) < 4.6


def test_exr_channels_and_header_round_trip(scene, slab_file, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core import exr

    cam = ortho_down(size=24)
    image = render_file(slab_file, cam, lr=4, ls=2, seed=5)
    out = tmp_path / "slab.exr"
    api.export_exr(str(out), png=str(tmp_path / "slab.png"))
    chans, header = exr.read_exr(str(out))
    assert set(chans) == {"R", "G", "B", "A", "Z", "error.R", "error.G", "error.B", "error.A"}
    for c in chans.values():
        assert c.dtype == np.float32 and c.shape == (24, 24)
    assert np.array_equal(chans["A"], image.rgba[..., 3])  # row 0 is the top in both
    assert np.array_equal(chans["error.A"], image.error[..., 3])
    assert header["pbvr.repetition_level"] == 4 and header["pbvr.subpixel_level"] == 2
    assert header["pbvr.seed"] == 5 and header["pbvr.particles"] == image.meta["particles"]
    assert abs(header["pbvr.particle_radius"] - image.meta["particle_radius"]) < 1e-6 * image.meta["particle_radius"]
    assert (tmp_path / "slab.png").stat().st_size > 100


def test_rows_top_down_and_pixel_centres(scene, tmp_path):
    """A slab covering only the upper half of the view shows up in the top rows of the EXR."""
    pts, tets = box_tets((-0.8, 0.0, 0.0), (0.8, 0.8, THICK), n=(4, 2, 2))
    path = save_tets(tmp_path / "half.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    cam = ortho_down(size=32)  # +y is up in the image
    image = render_file(path, cam, lr=8, ls=1, opacity=0.95)
    a = image.rgba[..., 3]
    assert a[:16].mean() > 0.9 and a[16:].max() == 0.0


def test_target_error_adds_repetitions_until_reached(scene, slab_file):
    cam = ortho_down(size=32)
    image = render_file(slab_file, cam, lr=4, ls=1, target_error=0.03, max_repetitions=400)
    m = image.meta
    assert m["reached_target"] and m["rms_error"] <= 0.03
    # σ of a pixel's alpha is about √(A(1 − A)) ≈ 0.5 here, its colour's GREY times that; the RMS
    # over the four channels reaches 0.03 after about (0.5·√((1 + 3·GREY²)/4)/0.03)² ≈ 79 repetitions
    need = (0.5 * math.sqrt((1 + 3 * GREY ** 2) / 4) / 0.03) ** 2
    assert 0.6 * need <= m["repetition_level"] <= 400, (m["repetition_level"], need)
    assert_matches(image, expected_alpha_map(cam))


def test_operators_on_demo(scene, tmp_path):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import compat
    from pbvr.addon.core import camera as C

    assert bpy.ops.pbvr.import_volume(filepath=DEMO, field="density") == {"FINISHED"}
    vol = api.volumes(scene)[0]
    assert vol.pbvr_volume.field == "density" and len(vol.data.vertices) == 8  # a box, not the mesh
    api.set_scene_camera(scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 64, 64))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 4, 1
    assert bpy.ops.pbvr.generate_particles() == {"FINISHED"}
    pc = vol.pbvr_volume.particles
    n = compat.point_count(pc.data)
    assert n > 100
    rep = np.empty(n, np.int32)
    pc.data.attributes["repetition"].data.foreach_get("value", rep)
    assert set(np.unique(rep)) == {0, 1, 2, 3}
    for name in ("value", "normal", "color", "radius"):
        assert name in pc.data.attributes
    scene.render.engine = "PBVR"
    bpy.ops.render.render()
    image = api.STATE.results[scene.name]
    assert image.meta["path"] == "streaming"  # tetrahedra stream by default; the cloud is for looking at
    scene.pbvr.render_path = "STORED"
    bpy.ops.render.render()
    image = api.STATE.results[scene.name]
    assert image.meta["path"] == "stored"
    assert image.meta["particles"] == n  # the stored path drew exactly the point cloud's particles
    assert bpy.ops.pbvr.export_exr(filepath=str(tmp_path / "demo.exr")) == {"FINISHED"}
    assert (tmp_path / "demo.exr").exists()
    assert 0.005 < image.rgba[..., 3].mean() < 0.9


def test_import_errors_leave_scene_unchanged(scene, tmp_path):
    import bpy

    before = set(bpy.data.objects.keys())
    bad = tmp_path / "garbage.vtu"
    bad.write_bytes(b"\x00\x01 not a mesh" * 100)
    for kwargs in ({"filepath": str(tmp_path / "missing.vtu")}, {"filepath": str(bad)},
                   {"filepath": DEMO, "field": "no_such_field"}):
        with pytest.raises(RuntimeError):
            bpy.ops.pbvr.import_volume(**kwargs)
        assert set(bpy.data.objects.keys()) == before


# -- mixing with surfaces (PBVR.md §6) ----------------------------------------------------------
def _plane(z, color, opacity, half=0.7):
    import bpy

    me = bpy.data.meshes.new("plane")
    me.from_pydata([(-half, -half, z), (half, -half, z), (half, half, z), (-half, half, z)], [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new("plane", me)
    obj["pbvr_color"] = color
    obj["pbvr_opacity"] = opacity
    bpy.context.scene.collection.objects.link(obj)
    return obj


@pytest.mark.parametrize("where", ["front", "behind"])
def test_semi_transparent_plane_composites_like_sorted_blending(scene, slab_file, where):
    """A red plane of opacity a in front of / behind the grey slab (colour g = GREY, alpha A):
    front:  alpha = a + (1 − a)A,  R = a + (1 − a)·gA,  G = (1 − a)·gA
    behind: alpha = A + (1 − A)a,  R = gA + (1 − A)a,   G = gA"""
    a = 0.4
    # slab spans z in [0, 0.5] (recentred to [-0.25, 0.25]); camera looks down from +z
    _plane(0.6 if where == "front" else -0.6, (1.0, 0.0, 0.0), a)
    cam = ortho_down(size=32)
    image = render_file(slab_file, cam, lr=64, ls=2)
    A = 1.0 - (1.0 - ALPHA) ** (THICK / UNIT)
    if where == "front":
        exp = (a + (1 - a) * A, a + (1 - a) * GREY * A, (1 - a) * GREY * A)
    else:
        exp = (A + (1 - A) * a, GREY * A + (1 - A) * a, GREY * A)
    got = image.rgba[..., 3].mean(), image.rgba[..., 0].mean(), image.rgba[..., 1].mean()
    se = [math.sqrt(np.mean(image.error[..., c] ** 2) / image.error[..., c].size) for c in (3, 0, 1)]
    for g, e, s in zip(got, exp, se):
        assert abs(g - e) < 5 * s + 2e-3, (where, got, exp, se)
    assert image.meta["surfaces"] == 1 and image.meta["triangles"] == 2


def test_opaque_plane_occludes_exactly_the_particles_behind(scene, slab_file):
    """An opaque red plane through the middle of the slab: only the upper half of the slab is seen,
    alpha = 1, R = A_top·GREY + (1 − A_top), G = GREY·A_top with A_top = 1 − (1 − α)^(L/2u)."""
    _plane(0.0, (1.0, 0.0, 0.0), 1.0)  # recentred slab: z in [-0.25, 0.25]
    cam = ortho_down(size=32)
    image = render_file(slab_file, cam, lr=32, ls=2)
    a_top = 1.0 - (1.0 - ALPHA) ** (0.5 * THICK / UNIT)
    assert np.all(image.rgba[..., 3] == 1.0)
    g = image.rgba[..., 1].mean()
    se = math.sqrt(np.mean(image.error[..., 1] ** 2) / image.error[..., 1].size)
    assert abs(g - GREY * a_top) < 5 * se + 1e-3
    assert abs(image.rgba[..., 0].mean() - (GREY * a_top + 1 - a_top)) < 5 * se + 1e-3
