"""Path-traced PBVR in CPU Cycles (issue 13 §1): Lr repetitions' particles in one point cloud, each
opaque with weight 1/Lr per path (a Mix of Transparent and Emission/Diffuse). Small images, few
samples: each Cycles render here takes well under a second."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, run_cli, save_tets

ALPHA, UNIT, L = 0.3, 0.25, 0.5  # the slab: thickness L along the view, opacity α per unit length


def _slab(tmp_path, half=(0.8, 0.8), s=None, n=(4, 4, 2)):
    pts, tets = box_tets((-half[0], -half[1], -L / 2), (half[0], half[1], L / 2), n=n)
    vals = np.ones(len(pts)) if s is None else s(pts)
    return save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": vals})


def _pointcloud_world(bpy, api):
    from pbvr.addon.scene import compat

    pc = [o for o in bpy.data.objects if o.get("pbvr_cycles")][0]
    n = compat.point_count(pc.data)
    pos = np.empty(n * 3, np.float32)
    pc.data.attributes["position"].data.foreach_get("vector", pos)
    m = np.array(pc.matrix_world, dtype=np.float64)
    return pos.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def test_bounces_and_warning():
    from pbvr.addon.render import cycles

    b = cycles.transparent_bounces(32, 100.0)
    assert b["bounces"] == math.ceil(math.log(1e-4) / math.log1p(-1 / 32)) and not b["truncated"]
    assert (1 - 1 / 32) ** b["bounces"] <= 1e-4 < (1 - 1 / 32) ** (b["bounces"] - 1)
    thin = cycles.transparent_bounces(32, 0.1)  # few crossings: the Poisson quantile is the tighter bound
    assert thin["bounces"] == thin["poisson_bound"] < b["bounces"]
    assert cycles._poisson_tail(3.2, thin["bounces"]) <= 1e-4 < cycles._poisson_tail(3.2, thin["bounces"] - 1)
    big = cycles.transparent_bounces(512, 50.0)
    assert big["truncated"] and big["bounces"] == cycles.MAX_TRANSPARENT_BOUNCES
    assert big["truncation_bias_bound"] == pytest.approx((1 - 1 / 512) ** 1024)


def test_slab_alpha_and_exact_per_path(scene, tmp_path):
    """The slab's alpha against 1 − (1 − α)^(L/u), within the spread of four particle seeds; and per
    pixel, Cycles gives the exact expectation over the thinning for its particle set: 1 − (1 − 1/Lr)^N,
    N the particles within r of the pixel-centre ray (counted in numpy)."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    lr, w = 16, 24
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(_slab(tmp_path), field="s", tf=tf, unit_length=UNIT)
    cam = Camera("ortho", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.0, width=w, height=w)
    api.set_scene_camera(scene, cam)
    exact = 1 - (1 - ALPHA) ** (L / UNIT)
    means = []
    for seed in (1, 2, 3, 4):
        rep = cycles.setup(scene, lr=lr, samples=2, seed=seed, shading="NONE", pixel_filter="center")
        assert not rep["warnings"] and rep["transparent_bounces"] == scene.cycles.transparent_max_bounces
        rgba, _ = cycles.render(scene)
        means.append(rgba[..., 3].mean())
        grey = tf.color(np.array([1.0]))[0]  # mid-grey as displayed, scene-linear: 0.214
        assert np.allclose(rgba[..., :3], grey * rgba[..., 3:4], atol=1e-4)  # premultiplied
        if seed == 1:
            pw = _pointcloud_world(bpy, api)
            assert len(pw) == rep["particles"]
            r, xs = rep["radius"], (np.arange(w) + 0.5) / w - 0.5
            n_hit = np.array([[int((((pw[:, 0] - x) ** 2 + (pw[:, 1] - y) ** 2) <= r * r).sum()) for x in xs]
                              for y in -xs])
            pred = 1 - (1 - 1 / lr) ** n_hit
            assert np.sqrt(np.mean((pred - rgba[..., 3]) ** 2)) < 0.01  # only particles at r ± 0.005 px differ
            # the particle-set variance per pixel: e^−2T (e^{T/Lr} − 1), T the slab's optical depth
            T = -math.log(1 - exact)
            assert rgba[..., 3].var() == pytest.approx(math.exp(-2 * T) * math.expm1(T / lr), rel=0.35)
    se = np.std(means, ddof=1) / 2
    assert abs(np.mean(means) - exact) < 4 * se + 2e-3, (means, exact)


@pytest.mark.parametrize("shading", ["NONE", "LAMBERT"])
def test_emission_matches_pbvr_engine(scene, tmp_path, shading):
    """A varying field under a perspective camera: the Cycles emission image (pixel-centre rays)
    against the PBVR engine's unshaded (and Lambert-shaded, headlight) stored-particle image of the same scene and radius, within
    the errors of both (each estimated from four seeds)."""
    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    path = _slab(tmp_path, s=lambda p: p[:, 0] + 0.5 * p[:, 1] ** 2, n=(6, 6, 2))
    tf = TransferFunction.from_colormap("viridis", (-0.8, 1.1), opacity_points=[(-0.8, 0.05), (1.1, 0.6)],
                                        unit_length=UNIT)
    vol = api.import_volume(path, field="s", tf=tf, unit_length=UNIT)
    cam = Camera("persp", position=[0.3, -0.4, 3.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=32.0, width=24, height=24)
    api.set_scene_camera(scene, cam)
    radius = cycles.cycles_radius(vol, scene, api.camera_from_blender(scene))
    s = scene.pbvr
    s.particle_radius, s.subpixel_level, s.shading, s.render_path = radius, 1, shading, "STORED"
    pbvr_imgs, cyc_imgs = [], []
    for seed in (11, 12, 13, 14):
        s.seed, s.repetition_level = seed, 16
        scene.render.engine = "PBVR"
        pbvr_imgs.append(api.render(scene).rgba.astype(np.float64))
        # another seed: with the same seed and radius both would draw the very same particles
        cycles.setup(scene, lr=16, samples=2, seed=seed + 100, pixel_filter="center")
        cyc_imgs.append(cycles.render(scene)[0].astype(np.float64))
        for o in [o for o in scene.objects if o.get("pbvr_cycles")]:
            o.hide_render = True  # not drawn by the next PBVR render (it draws no point clouds anyway)
    P, C = np.array(pbvr_imgs), np.array(cyc_imgs)
    assert C[..., 3].mean() > 0.2  # something to compare
    # image means per channel: Welch-style, seeds independent in both
    dm = C.mean(axis=(1, 2)) - P.mean(axis=(1, 2))  # (4 seeds, 4 channels)
    se = np.sqrt(C.mean(axis=(1, 2)).var(axis=0, ddof=1) / 4 + P.mean(axis=(1, 2)).var(axis=0, ddof=1) / 4)
    assert np.all(np.abs(dm.mean(axis=0)) < 4 * se + 2e-3), (dm.mean(axis=0), se)
    # per pixel: the RMS difference of the seed means against their combined standard error
    d = C.mean(axis=0) - P.mean(axis=0)
    var = C.var(axis=0, ddof=1) / 4 + P.var(axis=0, ddof=1) / 4
    ratio = math.sqrt(np.mean(d ** 2) / np.mean(var))
    assert 0.6 < ratio < 1.5, ratio


def test_lit_scene_casts_a_volume_shadow(scene, tmp_path):
    """Diffuse look under a sun: a white plane behind a dense volume is darker where the volume
    shadows it (shadow rays cross the particles with the same 1 − 1/Lr weight)."""
    import bpy
    from mathutils import Vector

    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-0.8, -0.3, -L / 2), (-0.2, 0.3, L / 2), n=(2, 2, 2))
    path = save_tets(tmp_path / "block.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=0.95, unit_length=UNIT)
    api.import_volume(path, field="s", tf=tf, unit_length=UNIT)
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(-2, -2, -1), (2, -2, -1), (2, 2, -1), (-2, 2, -1)], [], [(0, 1, 2, 3)])
    plane = bpy.data.objects.new("plane", me)
    mat = bpy.data.materials.new("white")
    if mat.node_tree is None:
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    me.materials.append(mat)
    scene.collection.objects.link(plane)
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_mode = "QUATERNION"
    sun.rotation_quaternion = Vector((-1.0, 0.0, 1.0)).to_track_quat("Z", "Y")  # light travels to +x, −z
    scene.collection.objects.link(sun)
    w = 32
    cam = Camera("ortho", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=2.4, width=w, height=w)
    api.set_scene_camera(scene, cam)
    rep = cycles.setup(scene, lr=8, samples=8, seed=3, look="DIFFUSE", film_transparent=False)
    assert not rep["warnings"]
    rgba, _ = cycles.render(scene)
    lum = rgba[..., :3].mean(axis=-1)
    xs = (np.arange(w) + 0.5) / w * 2.4 - 1.2
    X, Y = np.meshgrid(xs, -xs)
    shadow = (X > 0.25) & (X < 0.75) & (np.abs(Y) < 0.15)  # the block's shadow: x + 0.75..1.25 on the plane
    lit = (X > 0.25) & (X < 0.75) & (np.abs(Y) > 0.6)
    assert lum[lit].mean() > 0.3
    assert lum[shadow].mean() < 0.25 * lum[lit].mean(), (lum[shadow].mean(), lum[lit].mean())


def test_cli_cycles(tmp_path):
    """`render --renderer cycles --samples N`: the EXR, the summary's Cycles fields, and the errors."""
    import json

    from pbvr.addon.core import exr

    path = _slab(tmp_path)
    out = tmp_path / "c.exr"
    rc, so, se = run_cli("render", path, "--field", "s", "--opacity", "0.3", "--unit-length", str(UNIT),
                         "--size", "16", "16", "--lr", "8", "--renderer", "cycles", "--samples", "2",
                         "--out", out, "--png", tmp_path / "c.png", "--quiet", timeout=300)
    assert rc == 0, se
    summary = json.loads(so.strip().splitlines()[-1])
    assert summary["renderer"] == "cycles" and summary["samples"] == 2 and summary["lr"] == 8
    assert summary["transparent_bounces"] >= 1 and summary["particles"] > 0 and summary["warnings"] == []
    assert so.count("\n") == 1  # only the summary on stdout (Blender's 'Saved:' lines left out)
    chans, header = exr.read_exr(str(out))
    alpha = chans["A"]
    assert alpha.shape == (16, 16) and 0.0 < alpha.mean() <= 1.0
    exact = 1 - (1 - 0.3) ** (L / UNIT)  # the default camera sees the slab's sides too: a loose check
    assert alpha.max() > 0.5 * exact and np.isnan(chans["error.A"]).all()
    assert (tmp_path / "c.png").exists()
    rc, so, se = run_cli("render", path, "--field", "s", "--renderer", "cycles", "--samples", "0",
                         "--out", tmp_path / "d.exr", "--quiet")
    assert rc == 2 and "samples" in se


def test_operator_sets_up_cycles_and_warns(scene, tmp_path):
    """The operator (UI): one point cloud per volume, replaced on a rerun, Cycles' settings, F12
    renders it; an Lr whose crossings exceed Cycles' 1024 transparent bounces warns."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import compat
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(_slab(tmp_path), field="s", tf=tf, unit_length=UNIT)
    api.set_scene_camera(scene, Camera("ortho", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0],
                                       ortho_scale=1.0, width=8, height=8))
    for _ in range(2):
        assert bpy.ops.pbvr.setup_cycles(repetitions=4, samples=1) == {"FINISHED"}
    clouds = [o for o in bpy.data.objects if o.get("pbvr_cycles")]
    assert len(clouds) == 1 and compat.point_count(clouds[0].data) > 0 and not clouds[0].hide_render
    c = scene.cycles
    assert scene.render.engine == "CYCLES" and c.samples == 1 and not c.use_adaptive_sampling
    assert c.transparent_max_bounces == c.min_transparent_bounces == scene["pbvr_cycles_report"]["transparent_bounces"]
    scene.render.filepath = str(tmp_path / "f12.exr")
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.film_transparent = True  # the alpha: what the particles' weight (the Mix's Fac) sets
    bpy.ops.render.render(write_still=True)
    assert (tmp_path / "f12.exr").exists()
    from pbvr.addon.core import exr

    # each of the N particles on a ray is opaque with weight Fac = 1/Lr, N ~ Poisson(Lr·T), T the
    # slab's optical depth: the mean alpha is 1 − e^(−Lr·T·Fac) = 1 − e^−T, the exact slab's (0.51);
    # a Fac of 2/Lr would give 0.76, one of 1/(2 Lr) 0.30, both over 7 standard errors away
    a = exr.read_exr(str(tmp_path / "f12.exr"))[0]["A"].astype(np.float64)
    exact = 1 - (1 - ALPHA) ** (L / UNIT)
    T = -math.log(1 - exact)
    se = math.sqrt(math.exp(-2 * T) * math.expm1(T / 4) / a.size)  # the particle sets' spread per pixel
    assert abs(a.mean() - exact) < 4 * se, (a.mean(), exact, se)
    from pbvr.addon.render import cycles

    rep = cycles.setup(scene, lr=400, samples=1)
    assert rep["warnings"] and "1024" in rep["warnings"][0] and rep["transparent_bounces"] == 1024


def test_clip_plane_drops_the_particles_outside(scene, tmp_path):
    """A clip plane (x ≥ 0.1, world) keeps only the particles on its side in the Cycles point cloud,
    and the render's left part is empty."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import clip_objects
    from pbvr.addon.render import cycles
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(_slab(tmp_path), field="s", tf=tf, unit_length=UNIT)
    api.set_scene_camera(scene, Camera("ortho", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0],
                                       ortho_scale=1.0, width=16, height=16))
    full = cycles.setup(scene, lr=4, samples=1, seed=5)["particles"]
    clip_objects.add_clip_plane((0.1, 0.0, 0.0), (1.0, 0.0, 0.0), scene)
    rep = cycles.setup(scene, lr=4, samples=1, seed=5, pixel_filter="center")
    pw = _pointcloud_world(bpy, api)
    assert len(pw) == rep["particles"] and (pw[:, 0] >= 0.1 - 1e-6).all()
    assert 0.3 * full < rep["particles"] < 0.6 * full
    rgba, _ = cycles.render(scene)
    assert rgba[:, :5, 3].max() == 0.0 and rgba[:, 11:, 3].mean() > 0.2  # pixels 0-4: x < −0.19


def test_animation_redoes_the_setup_per_frame(scene, tmp_path):
    """An animation render (-a) of a scene set up for Cycles runs the set-up again at every frame, as
    the render's depsgraph evaluates it: a keyframed perspective camera moving closer gives frame 2 a
    smaller automatic radius and new particles, and each frame of the animation equals the still
    render of that frame bit for bit (frame 2 with frame 1's particles would not: checked)."""
    import bpy

    from conftest import animation_frames
    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("viridis", (-1, 1), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(_slab(tmp_path, s=lambda p: p[:, 0]), field="s", tf=tf, unit_length=UNIT)
    api.set_scene_camera(scene, Camera("persp", position=[0, 0, 4.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=30.0,
                                       width=16, height=16))
    cam = scene.camera
    cam.keyframe_insert("location", frame=1)
    cam.location.z = 2.5
    cam.keyframe_insert("location", frame=2)
    scene.frame_set(1)
    setup = dict(lr=4, samples=2, seed=5, shading="NONE", pixel_filter="center")
    r1 = cycles.setup(scene, **setup)["radius"]
    frames = animation_frames(scene, tmp_path, 1, 2)
    stills, radii = {}, {}
    for f in (1, 2):
        scene.frame_set(f)
        radii[f] = cycles.setup(scene, **setup)["radius"]
        stills[f] = cycles.render(scene)[0]
    assert radii[1] == r1 and radii[2] < 0.9 * radii[1]
    for f in (1, 2):
        np.testing.assert_array_equal(frames[f], stills[f])
    scene.frame_set(1)
    cycles.setup(scene, **setup, per_frame=False)
    scene.frame_set(2)  # frame 1's particles seen from frame 2's camera
    stale = cycles.render(scene)[0]
    assert not np.array_equal(stale, stills[2])
    assert bpy.context.scene["pbvr_cycles_setup"]["per_frame"] is False


def test_cycles_radius_takes_the_volume_radius_then_the_scene_one(scene, tmp_path):
    """Issue 16 §1's per-volume Particle Radius holds for Cycles' point cloud too: the volume's
    own radius, else the scene's, else half a pixel of the camera at the volume."""
    from pbvr.addon import api
    from pbvr.addon.render import cycles
    from pbvr.addon.scene import particle_store
    from pbvr.addon.core import camera as C

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(2, 2, 2))
    vol = api.import_volume(save_tets(tmp_path / "v.vtu", pts, tets, point_data={"s": pts[:, 0]}), field="s")
    cam = C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 32, 32)
    auto = particle_store.auto_local_radius(vol, scene, cam, 1)
    assert auto > 0 and cycles.cycles_radius(vol, scene, cam) == auto
    scene.pbvr.particle_radius = 0.07
    assert cycles.cycles_radius(vol, scene, cam) == pytest.approx(0.07)
    vol.pbvr_volume.particle_radius = 0.03
    assert cycles.cycles_radius(vol, scene, cam) == pytest.approx(0.03)
