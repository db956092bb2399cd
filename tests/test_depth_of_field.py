"""Depth of field from the repetitions: each repetition through its own lens point is an exact
off-axis perspective with the focal plane fixed, so the ensemble's mean is the mean of exact images
over the aperture. Tested against the average of exact references over the same lens points, the
plane in focus against the image without depth of field, and the blur of a small blob against the
thin-lens circle of confusion."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets
from test_streaming import _mesh


def _render(mesh, tf, cam, lens, lr, ls=1, seed=5, radius=0.0, sampling="independent"):
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]), radius=radius)
        near, far = cam.clip_range(mesh.bounds)
        r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=seed, max_tiles=64, lens=lens,
                                      sampling=sampling)
        img = r.render(lr)[0]
        img.meta["strata"] = r.strata
        return img

    return gpu_context.run(fn)


def test_lens_points_are_uniform_on_the_aperture():
    """The disc and a rotated anamorphic hexagon: every point inside, mean at the centre, the
    disc's E[ρ²] = R²/2, and a repetition's point independent of the batch it is drawn in."""
    from pbvr.addon.core.camera import Lens

    disc = Lens(0.2, 3.0)
    o = disc.offsets(7, 0, 40000)
    rho2 = np.sum(o ** 2, axis=1)
    assert rho2.max() <= 0.04 + 1e-12
    assert abs(rho2.mean() - 0.02) < 4 * rho2.std() / math.sqrt(len(o))
    assert np.all(np.abs(o.mean(axis=0)) < 4 * o.std(axis=0) / math.sqrt(len(o)))
    np.testing.assert_array_equal(disc.offsets(7, 123, 5), o[123:128])
    hexa = Lens(0.2, 3.0, blades=6, rotation=0.4, ratio=2.0)
    p = hexa.offsets(7, 0, 20000) * [2.0, 1.0]  # undo the ratio: the regular hexagon
    ang = np.arctan2(p[:, 1], p[:, 0]) - 0.4
    apothem = 0.2 * math.cos(math.pi / 6)
    # inside the hexagon with corners at radius 0.2, turned by 0.4: distance to the centre along
    # the nearest edge normal within the apothem
    edge = np.abs(((ang + math.pi / 6) % (math.pi / 3)) - math.pi / 6)
    assert np.all(np.hypot(p[:, 0], p[:, 1]) * np.cos(edge) <= apothem + 1e-12)


@pytest.mark.parametrize("sampling", ["independent", "stratified"])
def test_mean_equals_the_average_of_exact_references_over_the_same_lens_points(blender, sampling):
    """A jittered blob with a strong aperture (blades, rotation, ratio), focused behind it: the
    ensemble against the mean of the exact references through the repetitions' own lens points
    (stratified repetitions: stratified lens points too)."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=7, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    cam = C.Camera("persp", position=[2.2, -2.9, 1.4], target=[0, 0, 0], fov_deg=45, width=32, height=28,
                   shift_x=0.05)
    lens = C.Lens(0.35, 5.0, blades=5, rotation=0.3, ratio=1.3)
    lr, seed = 64, 5
    image = _render(mesh, tf, cam, lens, lr, seed=seed, sampling=sampling)
    assert (image.meta["strata"] > 1) == (sampling == "stratified")
    offsets = lens.offsets(seed, 0, lr, image.meta["strata"])
    refs = [render_reference(mesh, mesh.scalar_field("s", None), tf, cam.through_lens(o, lens.focus), shading="none")
            for o in offsets]
    mean = np.mean([r.rgba for r in refs], axis=0)
    sharp = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    a, se = image.rgba.astype(np.float64), image.error.astype(np.float64)
    m = se[..., 3] > 0
    assert np.abs(mean - sharp.rgba).max() > 0.04  # the aperture blurs visibly
    for c in range(4):
        diff = (a[..., c] - mean[..., c])[m]
        se_mean = math.sqrt(np.mean(se[..., c][m] ** 2) / m.sum())
        assert abs(diff.mean()) < 4.5 * se_mean + 2e-4, (c, diff.mean(), se_mean)
    # the error channel holds the lens points' spread too, which the comparison with the same lens
    # points leaves out: at least the usual share of pixels within 2σ, no upper bound
    assert np.mean(np.abs(a - mean)[m] <= 2 * se[m]) > 0.88


def _thin_slab(z0, z1, field, n=(12, 2, 12), half=1.0):
    """A slab y ∈ [z0, z1] (the camera looks along +y from the origin), field(x, z)."""
    from pbvr.addon.core.mesh import VolumeMesh

    pts, tets = box_tets((-half, z0, -half), (half, z1, half), n=n)
    return VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": field(pts[:, 0], pts[:, 2])})


def test_a_plane_in_focus_stays_sharp_and_one_out_of_focus_blurs(blender):
    """An opaque thin slab with a steep colour ramp across x at the focal distance renders as it
    does without depth of field; focused elsewhere, its ramp is visibly blurred."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _thin_slab(2.99, 3.01, lambda x, z: np.clip(0.5 + 2.0 * x, 0.0, 1.0))
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity=0.99, unit_length=0.003)
    cam = C.Camera("persp", position=[0, 0, 0], target=[0, 1, 0], up=[0, 0, 1], fov_deg=30, width=32, height=8)
    plain = _render(mesh, tf, cam, None, 32)
    focused = _render(mesh, tf, cam, C.Lens(0.3, 3.0), 32)
    blurred = _render(mesh, tf, cam, C.Lens(0.3, 1.5), 32)
    row = lambda img: img.rgba[..., 0].astype(np.float64).mean(axis=0)  # noqa: E731  (red across x)
    se = lambda img: np.sqrt((img.error[..., 0].astype(np.float64) ** 2).mean(axis=0) / img.rgba.shape[0])  # noqa: E731
    d_f = np.abs(row(focused) - row(plain))
    assert np.all(d_f <= 4.0 * np.hypot(se(focused), se(plain)) + 2e-3), d_f.max()
    assert np.abs(row(blurred) - row(plain)).max() > 0.05


def test_blur_radius_at_a_defocus_is_the_thin_lens_circle_of_confusion(blender):
    """A small opaque square at depth z on the axis, the lens focused at F: the image is its sharp
    image spread by the disc of confusion, radius A·|z − F|/(z·F) on the image plane (at unit
    depth), whose E[ρ²] is R²/2: the measured second moment less the sharp one's matches it."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    z, F, A = 2.0, 4.0, 0.3
    mesh = _thin_slab(z - 0.005, z + 0.005, lambda x, zz: np.full_like(x, 0.5), n=(1, 1, 1), half=0.02)
    tf = TransferFunction.from_colormap("grayscale", (0, 1), opacity=0.99, unit_length=0.002)
    cam = C.Camera("persp", position=[0, 0, 0], target=[0, 1, 0], up=[0, 0, 1], fov_deg=20, width=48, height=48)
    px = cam.width / (2.0 * cam.half_extent[0])  # pixels per image-plane unit
    R = A * abs(z - F) / (z * F) * px
    assert 6.0 < R < 20.0

    def second_moment(img):
        a = img.rgba[..., 3].astype(np.float64)
        j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        cx, cy = (a * j).sum() / a.sum(), (a * i).sum() / a.sum()
        return (a * ((j - cx) ** 2 + (i - cy) ** 2)).sum() / a.sum(), a.sum()

    m0, s0 = second_moment(_render(mesh, tf, cam, None, 32, ls=2))
    m1, s1 = second_moment(_render(mesh, tf, cam, C.Lens(A, F), 256, ls=2))
    # the blur moves the alpha, it does not add any: the sharp square covers whole subpixels
    # (9 pixels here), the blurred one its continuous area (side 2.7 pixels plus the radius)
    assert abs(s1 - s0) < 0.15 * s0, (s0, s1)
    measured = math.sqrt(2.0 * (m1 - m0))
    print(f"circle of confusion: measured {measured:.3f} px, thin lens {R:.3f} px")
    assert abs(measured - R) < 0.05 * R, (measured, R)


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_blender_depth_of_field_on_both_paths_matches_the_lens_references(scene, tmp_path, path_kind):
    """Blender's camera depth of field (f-stop, blades, rotation, ratio, a focus object): both paths
    against the mean of exact references through the same lens points; no warning."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import camera as scene_camera
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction
    from conftest import save_tets

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4), jitter=0.25, seed=2)
    path = save_tets(tmp_path / "blob.vtu", pts, tets, point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    api.import_volume(path, field="s", tf=tf, unit_length=0.4, recenter=False)
    cam = Camera("persp", position=[2.4, -3.0, 1.5], target=[0, 0, 0], fov_deg=40, width=24, height=20)
    api.set_scene_camera(scene, cam)
    focus = bpy.data.objects.new("focus", None)
    focus.location = (1.0, 1.5, -0.5)  # behind the blob's centre
    scene.collection.objects.link(focus)
    dof = scene.camera.data.dof
    dof.use_dof, dof.focus_object, dof.aperture_fstop = True, focus, 0.03
    dof.aperture_blades, dof.aperture_rotation, dof.aperture_ratio = 6, 0.2, 1.2
    bpy.context.view_layer.update()
    st = scene.pbvr
    st.repetition_level, st.subpixel_level, st.seed, st.shading, st.render_path = 48, 1, 4, "NONE", path_kind
    if path_kind == "STORED":
        st.particle_radius = 0.02
    lens = scene_camera.lens_from_blender(scene)
    assert lens.radius == pytest.approx(scene.camera.data.lens * 1e-3 / 0.06)
    assert lens.focus == pytest.approx(float(cam.forward @ (np.array(focus.location) - cam.position)))
    img = api.render(scene)
    assert img.meta["warnings"] == [] and img.meta["path"] == path_kind.lower()
    mesh = read_mesh(path)
    cam_b = scene_camera.camera_from_blender(scene)
    refs = [render_reference(mesh, mesh.scalar_field("s"), tf, cam_b.through_lens(o, lens.focus), shading="none").rgba
            for o in lens.offsets(4, 0, 48)]
    mean = np.mean(refs, axis=0)
    sharp = render_reference(mesh, mesh.scalar_field("s"), tf, cam_b, shading="none").rgba
    assert np.abs(mean - sharp).max() > 0.04  # visibly out of focus
    a, se = img.rgba.astype(np.float64), img.error.astype(np.float64)
    m = se[..., 3] > 0
    for c in range(4):
        diff = (a[..., c] - mean[..., c])[m]
        se_mean = math.sqrt(np.mean(se[..., c][m] ** 2) / m.sum())
        assert abs(diff.mean()) < 4.5 * se_mean + 2e-4, (c, diff.mean(), se_mean)
    assert np.mean(np.abs(a - mean)[m] <= 2 * se[m]) > 0.88


def test_stratified_lens_points_are_uniform_per_repetition_and_even_per_group():
    """Stratified repetitions (groups of G): over many groups, the points of each position in the
    group are uniform on the aperture (chi-square on an 8×8 grid of the (u, v) square, through the
    disc's inverse map), every group's G points fall one in each u stratum and one in each v stratum,
    and a repetition's point is the same however the repetitions are batched."""
    from pbvr.addon.core.camera import Lens

    G, groups = 16, 4000
    lens = Lens(1.0, 3.0)
    o = lens.offsets(11, 0, G * groups, strata=G)
    np.testing.assert_array_equal(lens.offsets(11, 37, 50, strata=G), o[37:87])
    u = np.sum(o ** 2, axis=1)  # the disc: ρ² = u, φ = 2πv
    v = (np.arctan2(o[:, 1], o[:, 0]) / (2 * math.pi)) % 1.0
    iu, iv = np.floor(u * G).astype(int).reshape(groups, G), np.floor(v * G).astype(int).reshape(groups, G)
    assert np.all(np.sort(iu, axis=1) == np.arange(G)) and np.all(np.sort(iv, axis=1) == np.arange(G))
    for pos in (0, 7):
        cells = np.floor(u.reshape(groups, G)[:, pos] * 8).astype(int) * 8 + np.floor(v.reshape(groups, G)[:, pos] * 8)
        counts = np.bincount(cells.astype(int), minlength=64)
        expected = groups / 64
        chi2 = float(np.sum((counts - expected) ** 2 / expected))
        assert chi2 < 110.0, chi2  # 63 degrees of freedom: P(χ² > 110) ≈ 2·10⁻⁴
