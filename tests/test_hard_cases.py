"""Hard cases (issue 5): numerics that break naive renderers, each compared with the exact
reference (or with the easy case) within the ensemble's own statistical error."""
from __future__ import annotations

import math
import time
import tracemalloc

import numpy as np
import pytest

from conftest import add_quad_objects, box_tets, save_tets, two_quads


def _mesh(pts, tets, values):
    from pbvr.addon.core.mesh import VolumeMesh

    return VolumeMesh(points=np.asarray(pts, float), cells={10: np.asarray(tets)}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": np.asarray(values)})


def _tf(lo=0.0, hi=1.0, points=None, unit=0.5, colormap="viridis"):
    from pbvr.addon.core.transfer_function import TransferFunction

    points = points or [(lo, 0.05), (hi, 0.6)]
    return TransferFunction.from_colormap(colormap, (lo, hi), opacity_points=points, unit_length=unit)


def pbvr_render(path, field, tf, cam, lr=64, ls=2, seed=1, shading="NONE", nan_policy="error", radius=0.0):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = read_mesh(path)
    api.import_volume(path, field=field, tf=tf, unit_length=tf.unit_length, recenter=True, nan_policy=nan_policy)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = lr, ls, seed, shading
    s.particle_radius = radius
    return api.render(scene)


def reference(path, field, tf, cam, ls=2, shading="none"):
    """The exact image PBVR estimates: the reference at the Ls×Ls subpixel centres, box-filtered
    (with Ls = 1 it is the pixel-centre reference itself)."""
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference

    mesh = read_mesh(path)
    ref = render_reference(mesh, mesh.scalar_field(field), tf, cam.with_size(cam.width * ls, cam.height * ls),
                           shading=shading)
    ref.rgba = box_filter(ref.rgba, ls)
    return ref


def small_radius(cam, ls=2, factor=4.0, bounds=((-1.0, -1, -1), (1, 1, 1))):
    """The automatic radius divided by ``factor``: PBVR is exact for any r as r → 0, and its
    finite-radius effect (a lateral blur of the density by r: second order where the image is smooth,
    first order at opaque silhouettes and opacity steps) then stays well inside the statistical
    tolerances of :func:`assert_agrees`, which have no allowance for it."""
    from pbvr.addon.core.camera import auto_radius

    return auto_radius(cam, np.array(bounds, float), ls) / factor


def per_pixel_z(img, ref):
    """|PBVR − reference| / standard error per channel of every pixel that either image covers.
    A channel whose ensemble never varied (standard error 0: a hole where no particle landed, or a
    pixel covered in every repetition) is measured against the error of one event in M repetitions
    (|ref − img| ≤ 1/M passes, anything larger counts as a miss), so no pixel is left out."""
    d = img.rgba.astype(np.float64) - ref.rgba
    se = img.error.astype(np.float64)
    m = img.meta["repetition_level"] * img.meta["subpixel_level"] ** 2
    covered = (ref.rgba[..., 3] > 1e-3) | (img.rgba[..., 3] > 0)
    return np.abs(d[covered]) / np.maximum(se[covered], 1.0 / m)


def assert_agrees(img, ref, sigmas=4.0, within_2=(0.85, 0.995)):
    """Statistics only, no allowance: the mean of each channel within ``sigmas`` standard errors of
    the mean (+1e-5 for float32 rounding), and two-sided per-pixel calibration: the fraction of
    covered pixel channels with |PBVR − reference| ≤ 2σ lies in ``within_2`` (widened by three
    binomial standard deviations on small images: about 95% is expected), every covered pixel
    counted (:func:`per_pixel_z`)."""
    assert np.all(np.isfinite(img.rgba)) and np.all(np.isfinite(img.error))
    d = img.rgba.astype(np.float64) - ref.rgba
    se = img.error.astype(np.float64)
    for c in range(4):
        se_mean = math.sqrt(np.mean(se[..., c] ** 2) / se[..., c].size)
        assert abs(d[..., c].mean()) < sigmas * se_mean + 1e-5, (c, d[..., c].mean(), se_mean)
    z = per_pixel_z(img, ref)
    assert z.size >= 4 * 20, z.size  # at least 20 covered pixels: a test image that shows something
    slack = 3.0 * math.sqrt(0.05 * 0.95 / z.size)
    inside = float(np.mean(z <= 2.0))
    assert within_2[0] - slack < inside < min(within_2[1] + slack, 1.0), (inside, z.size)


def cam_persp(pos, target=(0, 0, 0), fov=35.0, size=24):
    from pbvr.addon.core.camera import Camera

    return Camera("persp", position=pos, target=target, up=[0, 0, 1], fov_deg=fov, width=size, height=size)


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    """A jittered box of tets on [-1, 1]³ with a smooth field s = 0.5 + 0.25(x + y z)."""
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.3, seed=3)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    path = save_tets(tmp_path_factory.mktemp("box") / "box.vtu", pts, tets, point_data={"s": s})
    return path, pts, tets, s


# -- opacity near and at 1 ----------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.999999, 1.0])
def test_opacity_near_and_at_one_is_finite_and_matches_reference(scene, box, alpha):
    """Opaque inside part of the range: finite everywhere; the finite-radius effect (the opaque part
    dilated by r) is visible at the automatic radius and shrinks with it (it is the radius, not a
    leak); at a small radius PBVR agrees with the reference within statistics alone."""
    path = box[0]
    tf = _tf(points=[(0.0, 0.0), (0.55, 0.0), (0.6, alpha), (1.0, alpha)], unit=0.5)
    cam = cam_persp([3.0, -3.6, 2.2])
    ref = reference(path, "s", tf, cam)
    r0 = small_radius(cam, factor=1.0)
    errs = []
    for r in (r0, r0 / 2, r0 / 4):
        img = pbvr_render(path, "s", tf, cam, lr=16, ls=2, radius=r)
        assert np.all(np.isfinite(img.depth[np.isfinite(img.depth)]))
        assert img.meta["particles"] < 20_000_000
        errs.append(np.abs(img.rgba[..., 3].astype(np.float64) - ref.rgba[..., 3]).mean())
    assert errs[1] < 0.75 * errs[0], errs
    assert_agrees(img, ref)


# -- degenerate, sliver, inverted and duplicate cells ------------------------------------------
def test_degenerate_slivers_inverted_duplicates(scene, tmp_path, box):
    from pbvr.addon.core import validation
    from pbvr.addon.core.mesh import read_mesh

    _, pts, tets, s = box
    pts2 = np.vstack([pts, pts[:5]])  # duplicate points (unused copies and used ones)
    s2 = np.concatenate([s, s[:5]])
    flat = np.array([[0, 1, 2, len(pts)]])  # duplicate of node 0 as 4th node: zero volume
    line = np.array([[0, 1, 1, 2]])  # repeated node: zero volume
    c = pts.mean(0)
    sliver_pts = np.array([c, c + [1e-3, 0, 0], c + [0, 1e-3, 0], c + [5e-4, 5e-4, 1e-9]])
    pts3 = np.vstack([pts2, sliver_pts])
    s3 = np.concatenate([s2, [0.5] * 4])
    sliver = np.array([[len(pts2), len(pts2) + 1, len(pts2) + 2, len(pts2) + 3]])
    good = tets.copy()
    inverted = good.copy()
    inverted[:, [2, 3]] = inverted[:, [3, 2]]  # every cell negatively oriented
    path_bad = save_tets(tmp_path / "bad.vtu", pts3, np.vstack([good, flat, line, sliver]), point_data={"s": s3})
    path_inv = save_tets(tmp_path / "inv.vtu", pts, inverted, point_data={"s": s})
    rep = validation.mesh_report(read_mesh(path_bad))
    assert rep.degenerate >= 2 and rep.duplicate_points >= 1
    assert validation.mesh_report(read_mesh(path_inv)).inverted == len(tets)
    tf = _tf()
    cam = cam_persp([3.0, -3.6, 2.2])
    ref = reference(box[0], "s", tf, cam)
    for p in (path_bad, path_inv):
        img = pbvr_render(p, "s", tf, cam, lr=32, ls=2, radius=small_radius(cam))
        assert_agrees(img, ref)
    # zero-volume cells get no particles
    from pbvr.addon.core import sampling

    m = read_mesh(path_bad)
    sampler = sampling.ParticleSampler(m, m.scalar_field("s"), tf, 0.02)
    assert sampler.n_degenerate >= 2 and sampler.n_active_cells <= len(good) + 1


# -- fields -------------------------------------------------------------------------------------
def test_constant_field_with_lambert_shading_has_no_nan(scene, tmp_path, box):
    _, pts, tets, _ = box
    path = save_tets(tmp_path / "const.vtu", pts, tets, point_data={"s": np.full(len(pts), 0.7)})
    img = pbvr_render(path, "s", _tf(), cam_persp([3.0, -3.6, 2.2]), lr=8, ls=1, shading="LAMBERT")
    assert np.all(np.isfinite(img.rgba)) and img.rgba[..., 3].mean() > 0.05


@pytest.mark.parametrize("kind", ["huge_range", "int32", "float64"])
def test_field_dtypes_and_dynamic_range(scene, tmp_path, box, kind):
    _, pts, tets, s = box
    if kind == "huge_range":
        vals = 10.0 ** (60 * s - 30)  # 1e-30 .. 1e30 across the box
        lo, hi = 1e-30, 1e30
        points = [(lo, 0.0), (1e25, 0.3), (hi, 0.6)]
    elif kind == "int32":
        vals = np.round(s * 100).astype(np.int32)
        lo, hi, points = 0.0, 100.0, None
    else:
        vals = s.astype(np.float64)
        lo, hi, points = 0.0, 1.0, None
    path = save_tets(tmp_path / f"{kind}.vtu", pts, tets, point_data={"s": vals})
    tf = _tf(lo, hi, points)
    cam = cam_persp([3.0, -3.6, 2.2])
    img = pbvr_render(path, "s", tf, cam, lr=128 if kind == "huge_range" else 32, ls=2, radius=small_radius(cam))
    assert_agrees(img, reference(path, "s", tf, cam))


def test_non_finite_values_error_by_default_and_skip_counts(scene, tmp_path, box):
    import bpy

    from pbvr.addon import api

    _, pts, tets, s = box
    bad = s.copy()
    bad[[3, 50, 60]] = [np.nan, np.inf, -np.inf]
    path = save_tets(tmp_path / "nan.vtu", pts, tets, point_data={"s": bad})
    with pytest.raises(api.PBVRError, match=r"'s' has 3 non-finite values"):
        api.import_volume(path, field="s", scalar_range=(0, 1))
    assert not api.volumes(scene)
    with pytest.raises(RuntimeError):
        bpy.ops.pbvr.import_volume(filepath=path, field="s")
    obj = api.import_volume(path, field="s", scalar_range=(0, 1), nan_policy="skip")
    assert "skipped cells" in obj["pbvr_import_report"]
    img = pbvr_render(path, "s", _tf(), cam_persp([3.0, -3.6, 2.2]), lr=8, ls=1, nan_policy="skip")
    assert np.all(np.isfinite(img.rgba)) and np.all(np.isfinite(img.error))


# -- transfer-function edges --------------------------------------------------------------------
def test_step_opacity_curve_matches_reference(scene, box):
    path = box[0]
    tf = _tf(points=[(0.0, 0.0), (0.45, 0.0), (0.45, 0.5), (0.6, 0.5), (0.6, 0.05), (1.0, 0.05)])
    cam = cam_persp([3.0, -3.6, 2.2])
    img = pbvr_render(path, "s", tf, cam, lr=64, ls=2, radius=small_radius(cam))
    ref = reference(path, "s", tf, cam)
    assert_agrees(img, ref)


# -- cameras ------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["inside", "near_plane_cuts", "ortho", "wide_fov", "narrow_fov"])
def test_cameras_match_reference(scene, box, case):
    from pbvr.addon.core.camera import Camera

    path = box[0]
    tf = _tf(unit=1.0)
    cam = {
        "inside": cam_persp([0.1, -0.2, 0.05], target=[1, 1, 0.3], fov=70.0),
        "near_plane_cuts": cam_persp([0.0, -0.95, 0.1], target=[0.2, 0, 0], fov=50.0),
        "ortho": Camera("ortho", position=[3.0, -3.6, 2.2], target=[0, 0, 0], up=[0, 0, 1], ortho_scale=3.2,
                        width=24, height=24),
        "wide_fov": cam_persp([1.05, -1.2, 0.8], fov=150.0),
        "narrow_fov": cam_persp([60.0, -72.0, 44.0], target=[0.1, 0.1, 0], fov=0.5),
    }[case]
    img = pbvr_render(path, "s", tf, cam, lr=96, ls=2, radius=small_radius(cam))
    ref = reference(path, "s", tf, cam)
    assert ref.rgba[..., 3].mean() > 0.01
    assert_agrees(img, ref)


# -- particle budget ------------------------------------------------------------------------------
def test_budget_check_is_fast_and_allocates_nothing_large(real):
    from pbvr.addon.core import sampling
    from pbvr.addon.core.mesh import read_mesh

    mesh = read_mesh(real("bluntfin_tet.vtu"))
    f = mesh.scalar_field("Density")
    tf = _tf(*f.range)
    sampler = sampling.ParticleSampler(mesh, f, tf, 1e-4)
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(sampling.ParticleBudgetError) as e:
        sampler.check_budget(4096, 50_000_000)
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert dt < 0.5 and peak < 64 * 2**20, (dt, peak)
    assert e.value.expected > 10**9
    assert sampling.default_particle_budget() >= 1_000_000


# -- mixing against the exact reference (issue 6) ------------------------------------------------
def test_mixed_volume_and_surfaces_match_the_sorted_reference(scene, box):
    """A semi-transparent quad cutting through the volume and an opaque one behind it: PBVR's
    stochastic transparency against the reference compositing the same surfaces exactly, sorted."""
    import bpy

    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference

    path = box[0]
    tf = _tf(unit=0.5)
    cam = cam_persp([3.0, -3.6, 2.2])
    surfaces = two_quads()
    mesh = read_mesh(path)
    ls = 2
    ref = render_reference(mesh, mesh.scalar_field("s"), tf, cam.with_size(cam.width * ls, cam.height * ls),
                           surfaces=surfaces, shading="none")
    ref.rgba = box_filter(ref.rgba, ls)

    from pbvr.addon import api

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    api.import_volume(path, field="s", tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    add_quad_objects(scene, mesh.center)  # the PBVR scene is recentred on the mesh
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = 64, ls, 1, "NONE"
    s.particle_radius = small_radius(cam)
    img = api.render(scene)
    assert img.meta["surfaces"] == 2
    assert ref.rgba[..., 3].mean() > 0.3
    assert_agrees(img, ref)


# -- coverage near the eye: one known particle per repetition, exact answer (issue 9) -------------
def _exact_coverage(cam, ls, centers, r):
    """Mean over the particles of each pixel's covered fraction of subpixels (Ls × Ls): a subpixel
    is covered when its centre ray (t > 0) passes within r of the centre, float64 (PBVR.md §2)."""
    sub = cam.with_size(cam.width * ls, cam.height * ls)
    _, d = sub.pixel_rays()
    total = np.zeros((sub.height, sub.width))
    for c in np.asarray(centers, np.float64) - cam.position:
        total += (d @ c > 0) & (np.sum(np.cross(c, d) ** 2, axis=-1) <= r * r)
    return (total / len(centers)).reshape(cam.height, ls, cam.width, ls).mean(axis=(1, 3))


@pytest.mark.parametrize("case", ["behind_eye_plane", "nearer_than_near_plane", "wider_than_largest_sprite"])
def test_stored_particles_near_the_eye_cover_exactly(blender, case):
    """Camera inside a volume (fly-throughs): every particle around the eye covers exactly the
    subpixels whose centre ray passes within r of its centre, drawn by the stored-particle path.
    Before the fix a centre behind the eye plane (reaching forward rays from beside the eye) or
    nearer than the near plane was dropped, and a particle whose candidate box is wider than
    MAX_POINT_SIZE (viewports over 255 subpixels) only covered a 255-pixel square of it."""
    from pbvr.addon.render import gpu_context, gpu_renderer
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.sampling import Particles

    rng = np.random.default_rng(9)
    eye = np.array([0.0, -3.6, 0.0])
    size, ls, r = (96, 3, 0.01) if case == "wider_than_largest_sprite" else (48, 1, 0.02)
    cam = Camera("persp", position=eye, target=[0.0, 4.0, 0.0], up=[0, 0, 1], fov_deg=40.0, width=size, height=size)
    n = 48
    if case == "behind_eye_plane":  # centres up to r behind the eye plane, beside the eye
        off = np.column_stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-r, 0.0, n), rng.uniform(-0.02, 0.02, n)])
    elif case == "nearer_than_near_plane":  # 0 < view depth < near = 1e-3
        off = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(0.0, 1e-3, n), rng.uniform(-0.03, 0.03, n)])
    else:  # 1e-4 … 0.05 from the eye, in and around the view: boxes up to the whole 288² viewport
        u = np.column_stack([rng.uniform(-0.45, 0.45, n), np.ones(n), rng.uniform(-0.45, 0.45, n)])
        off = u / np.linalg.norm(u, axis=1, keepdims=True) * np.geomspace(1e-4, 0.05, n)[:, None]
    centers = (eye + off).astype(np.float32)
    assert case != "wider_than_largest_sprite" or size * ls > gpu_renderer.MAX_POINT_SIZE
    p = Particles(positions=centers, values=np.zeros(n, np.float32), colors=np.ones((n, 3), np.float32),
                  normals=np.zeros((n, 3), np.float32), offsets=np.arange(n + 1, dtype=np.int64), radius=r,
                  center=np.zeros(3), seed=0)
    near = 1e-3 if case == "nearer_than_near_plane" else 8e-5

    def draw():
        v = gpu_renderer.VolumeDraw(p, cam.view_matrix(), np.array([0.0, 0.0, 1.0]))
        v.upload(p)
        return gpu_renderer.render_ensemble([v], cam, near, 8.0, n, ls, r, shading="none")[0]

    img = gpu_context.run(draw)
    want = _exact_coverage(cam, ls, centers, r)
    assert want.mean() > 0.005
    got = img.rgba[..., 3].astype(np.float64)
    # float32 positions: a subpixel centre within ~1e-7 of a disc edge may go either way
    assert abs(got.mean() - want.mean()) < 2e-4 * max(want.mean(), 0.1), (got.mean(), want.mean())
    assert np.mean(np.abs(got - want) > 1.5 / (n * ls * ls)) < 0.003
    hit = got > 0
    assert np.all(np.isfinite(img.depth[hit])) and np.all(img.depth[hit] > 0)
