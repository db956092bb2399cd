"""The exact emission–absorption reference renderer (addon/core/reference.py).

Every expected value here is computed independently of the renderer: chord lengths by barycentric
coordinates or ray/box slabs, path integrals by brute-force midpoint quadrature with per-step
exact exponentials (refined until it has converged), chord lengths through a real mesh from its
boundary surface.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import box_tets
from pbvr.addon.core import reference as ref
from pbvr.addon.core import reference_kernels as kernels
from pbvr.addon.core.camera import Camera, frame_bounds
from pbvr.addon.core.mesh import VolumeMesh, read_mesh
from pbvr.addon.core.reference import ReferenceRenderError, render_reference, render_tetrahedra
from pbvr.addon.core.transfer_function import MAX_OPACITY, TransferFunction

F32 = 2e-7  # the image is stored in float32


def make_mesh(pts, tets, point_data=None, cell_data=None) -> VolumeMesh:
    return VolumeMesh(points=np.asarray(pts, float), cells={10: np.asarray(tets, np.int64)},
                      cell_ids={10: np.arange(len(tets))}, point_data=point_data or {},
                      cell_data=cell_data or {})


def const_tf(alpha, rgb=(1.0, 0.5, 0.25), unit_length=1.0, lo=0.0, hi=1.0):
    return TransferFunction([lo, hi], [rgb, rgb], [lo, hi], [alpha, alpha], unit_length=unit_length)


def box_chords(o, d, lo, hi):
    """Entry and exit t of rays o + t d through the box [lo, hi] (t clipped at 0), per ray."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tn = np.nanmax(np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf), axis=-1)
    tf_ = np.nanmin(np.where(np.isfinite(t1), np.maximum(t1, t2), np.inf), axis=-1)
    # rays parallel to a slab: inside iff the origin is between its planes
    par = ~np.isfinite(t1)
    outside = np.any(par & ((o < np.asarray(lo)) | (o > np.asarray(hi))), axis=-1)
    tn = np.maximum(tn, 0.0)
    ok = (tf_ > tn) & ~outside
    return np.where(ok, tn, 0.0), np.where(ok, tf_, 0.0), ok


def brute_ray(s_of_t, t0, t1, tf, n, extra_t=()):
    """Emission–absorption along one ray by the midpoint rule on n steps plus the TF-knot crossings
    ``extra_t`` (each step: exact exponential of its midpoint extinction). Returns (rgb, alpha)."""
    grid = np.unique(np.concatenate([np.linspace(t0, t1, n + 1),
                                     [t for t in extra_t if t0 < t < t1]]))
    mid = 0.5 * (grid[1:] + grid[:-1])
    h = np.diff(grid)
    s = s_of_t(mid)
    od = tf.extinction(s) * h
    T = np.exp(-np.concatenate([[0.0], np.cumsum(od)[:-1]]))
    rgb = (tf.color(s) * (T * -np.expm1(-od))[:, None]).sum(axis=0)
    return rgb, -np.expm1(-od.sum())


# ---------------------------------------------------------------------------------------------
# (1) one tetrahedron, constant scalar
# ---------------------------------------------------------------------------------------------
TET = np.array([[0.1, -0.2, 0.05], [1.3, 0.1, -0.1], [0.2, 1.1, 0.2], [0.4, 0.3, 1.2]])


def tet_chords(o, d, v):
    """Chord through the tetrahedron v (4, 3) of rays o + t d (t >= 0) via barycentric coordinates."""
    Minv = np.linalg.inv(np.column_stack([v[1] - v[0], v[2] - v[0], v[3] - v[0]]))
    l0 = (o - v[0]) @ Minv.T  # barycentric 1..3 of the origin
    dl = d @ Minv.T
    lam0 = np.concatenate([1.0 - l0.sum(-1, keepdims=True), l0], axis=-1)
    dlam = np.concatenate([-dl.sum(-1, keepdims=True), dl], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -lam0 / dlam
    t_lo = np.max(np.where(dlam > 0, t, -np.inf), axis=-1)
    t_hi = np.min(np.where(dlam < 0, t, np.inf), axis=-1)
    t_lo = np.maximum(t_lo, 0.0)
    ok = t_hi > t_lo
    return np.where(ok, t_lo, np.nan), np.where(ok, t_hi - t_lo, 0.0)


@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_single_tetrahedron_constant_scalar(kind):
    alpha, u, rgb = 0.35, 0.4, np.array([0.9, 0.4, 0.2])
    tf = const_tf(alpha, rgb, unit_length=u)
    target = TET.mean(axis=0)
    direction = np.array([0.5, -0.7, 0.45])
    if kind == "ortho":
        cam = Camera("ortho", position=target + 3 * direction, target=target, up=[0, 0, 1],
                     ortho_scale=2.2, width=48, height=40)
    else:
        cam = Camera("persp", position=target + 3 * direction, target=target, up=[0, 0, 1],
                     fov_deg=40.0, width=48, height=40)
    img = render_tetrahedra(TET[None], np.full((1, 4), 0.5), tf, cam)
    o, d = cam.pixel_rays()
    t_in, L = tet_chords(o, d, TET)
    expected_a = 1.0 - (1.0 - alpha) ** (L / u)
    hit = L > 0
    assert hit.sum() > 200 and (~hit).sum() > 200  # the tet is on screen, not filling it
    np.testing.assert_allclose(img.rgba[..., 3], expected_a, atol=F32, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], rgb * expected_a[..., None], atol=F32, rtol=0)
    view_depth = t_in * (d @ cam.forward)
    np.testing.assert_allclose(img.depth[hit], view_depth[hit], rtol=1e-6)
    assert np.all(np.isinf(img.depth[~hit]))
    assert not img.error.any()
    assert img.meta["renderer"] == "reference"


def test_degenerate_tetrahedron_is_skipped():
    tf = const_tf(0.5)
    cam = Camera("ortho", position=[0.5, -3, 0.5], target=[0.5, 0, 0.5], up=[0, 0, 1], ortho_scale=2.0,
                 width=24, height=24)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1.0]])  # four coplanar points
    a = render_tetrahedra(TET[None], np.full((1, 4), 0.5), tf, cam, center=np.zeros(3))
    b = render_tetrahedra(np.stack([TET, flat]), np.full((2, 4), 0.5), tf, cam, center=np.zeros(3))
    assert b.meta["degenerate_cells"] == 1 and a.meta["degenerate_cells"] == 0
    np.testing.assert_array_equal(a.rgba, b.rgba)


# ---------------------------------------------------------------------------------------------
# (2) homogeneous slab, (3) constant colour
# ---------------------------------------------------------------------------------------------
LO, HI = np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5])


@pytest.fixture(scope="module")
def slab():
    pts, tets = box_tets(LO, HI, n=(4, 4, 2))
    return pts, tets


SLAB_CAMERAS = {
    "ortho-oblique": lambda w, h: Camera("ortho", position=[1.6, -2.2, 1.5], target=[0, 0, 0], up=[0, 0, 1],
                                         ortho_scale=3.2, width=w, height=h),
    "persp-oblique": lambda w, h: Camera("persp", position=[1.9, -2.6, 1.7], target=[0.05, 0, 0], up=[0, 0, 1],
                                         fov_deg=45.0, width=w, height=h),
    # rays exactly along the grid planes x = 0, y = 0 and the diagonal faces x = y: a ray lying in a
    # face shared by two tetrahedra must be counted once
    "ortho-axis-aligned-32": lambda w, h: Camera("ortho", position=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0],
                                                 ortho_scale=2.0, width=32, height=32),
    "ortho-axis-aligned-33": lambda w, h: Camera("ortho", position=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0],
                                                 ortho_scale=2.0, width=33, height=33),
    "persp-inside": lambda w, h: Camera("persp", position=[0.1, 0.2, 0.05], target=[1.0, 0.6, 0.2], up=[0, 0, 1],
                                        fov_deg=70.0, width=w, height=h),
    "ortho-inside": lambda w, h: Camera("ortho", position=[0.1, 0.2, 0.05], target=[1.0, 0.6, 0.2], up=[0, 0, 1],
                                        ortho_scale=1.5, width=w, height=h),
}


@pytest.mark.parametrize("name", list(SLAB_CAMERAS))
def test_homogeneous_slab(slab, name):
    pts, tets = slab
    alpha, u = 0.3, 0.5
    rgb = np.array([0.2, 0.6, 0.9])
    cam = SLAB_CAMERAS[name](40, 32)
    mesh = make_mesh(pts, tets, point_data={"s": np.full(len(pts), 0.5)})
    img = render_reference(mesh, mesh.scalar_field("s"), const_tf(alpha, rgb, unit_length=u), cam)
    o, d = cam.pixel_rays()
    t0, t1, ok = box_chords(o, d, LO, HI)
    L = t1 - t0
    expected = 1.0 - (1.0 - alpha) ** (L / u)
    assert ok.sum() > 0.3 * ok.size
    a = img.rgba[..., 3].astype(np.float64)
    np.testing.assert_allclose(a, expected, atol=1e-6, rtol=0)
    assert abs(a.mean() - expected.mean()) < 1e-7
    # (3) constant colour: RGB = colour × alpha, pixel by pixel
    np.testing.assert_allclose(img.rgba[..., :3], rgb * a[..., None], atol=F32, rtol=0)
    depth = t0 * (d @ cam.forward)
    np.testing.assert_allclose(img.depth[ok], depth[ok], rtol=1e-6, atol=1e-6)
    assert np.all(np.isinf(img.depth[~ok]))


@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_jittered_mesh_is_watertight(kind):
    """Interior points moved at random: the tetrahedra still tile the box exactly, so the opacity of
    every pixel is fixed by the box chord alone (no gaps or overlaps between oblique faces)."""
    pts, tets = box_tets(LO, HI, n=(5, 4, 3), jitter=0.35, seed=7)
    mesh = make_mesh(pts, tets, point_data={"s": np.full(len(pts), 0.5)})
    name = "ortho-oblique" if kind == "ortho" else "persp-oblique"
    cam = SLAB_CAMERAS[name](48, 40)
    img = render_reference(mesh, mesh.scalar_field("s"), const_tf(0.6, unit_length=0.7), cam)
    o, d = cam.pixel_rays()
    t0, t1, ok = box_chords(o, d, LO, HI)
    np.testing.assert_allclose(img.rgba[..., 3], 1.0 - 0.4 ** ((t1 - t0) / 0.7), atol=1e-6, rtol=0)


def test_order_of_cells_and_vertices_does_not_matter():
    pts, tets = box_tets(LO, HI, n=(3, 3, 2), jitter=0.3, seed=2)
    s = linear_field(pts) + 0.2 * np.sin(5 * pts[:, 0])
    tf = TFS["steep"]
    cam = SLAB_CAMERAS["persp-oblique"](24, 20)
    a = render_reference(make_mesh(pts, tets, {"s": s}), make_mesh(pts, tets, {"s": s}).scalar_field("s"), tf, cam)
    rng = np.random.default_rng(0)
    t2 = tets[rng.permutation(len(tets))]
    t2 = np.take_along_axis(t2, np.argsort(rng.random(t2.shape), axis=1), axis=1)
    m2 = make_mesh(pts, t2, {"s": s})
    b = render_reference(m2, m2.scalar_field("s"), tf, cam)
    assert a.rgba[..., 3].max() > 0.5
    np.testing.assert_allclose(b.rgba, a.rgba, atol=1e-7, rtol=0)
    np.testing.assert_array_equal(b.depth, a.depth)


def test_nonfinite_values_skip_their_cells_and_progress_reaches_one():
    pts, tets = box_tets(LO, HI, n=(3, 3, 2))
    s = np.full(len(pts), 0.5)
    s[np.argmin(np.linalg.norm(pts - [1, 1, 0.5], axis=1))] = np.nan  # a corner point
    mesh = make_mesh(pts, tets, {"s": s})
    seen = []
    img = render_reference(mesh, mesh.scalar_field("s"), const_tf(0.5), SLAB_CAMERAS["ortho-oblique"](16, 16),
                           progress=seen.append)
    assert 1 <= img.meta["nonfinite_cells"] <= 6 and np.all(np.isfinite(img.rgba))
    assert img.rgba[..., 3].max() > 0.5
    assert seen and seen[-1] == 1.0 and all(np.diff(seen) >= 0)


def test_in_face_rays_are_counted_once(slab, monkeypatch):
    """The axis-aligned case really has rays in shared faces: without the tie rule they double."""
    pts, tets = slab
    cam = SLAB_CAMERAS["ortho-axis-aligned-32"](32, 32)
    mesh = make_mesh(pts, tets, point_data={"s": np.full(len(pts), 0.5)})
    tf = const_tf(0.3, unit_length=0.5)
    good = render_reference(mesh, mesh.scalar_field("s"), tf, cam).rgba[..., 3]
    orig = ref.prepare_tets

    def no_tie(view, xyz, vals, light=None):
        c = orig(view, xyz, vals, light)
        c["tie"] = np.ones_like(c["tie"])  # every cell accepts an in-face ray
        return c

    monkeypatch.setattr(ref, "prepare_tets", no_tie)
    bad = render_reference(mesh, mesh.scalar_field("s"), tf, cam).rgba[..., 3]
    expected = 1.0 - 0.7 ** 2
    assert np.abs(good - expected).max() < 1e-6
    assert np.abs(bad - expected).max() > 0.1  # double counted on the in-face rays


def test_cell_data_front_to_back(slab):
    """Two layers with different constant cell values: the order of compositing matters."""
    pts, tets = slab
    centroid_z = pts[tets].mean(axis=1)[:, 2]
    vals = np.where(centroid_z > 0, 1.0, 0.0)  # top layer s = 1, bottom s = 0
    c_top, c_bot = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    tf = TransferFunction([0, 1], [c_bot, c_top], [0, 1], [0.6, 0.2], unit_length=0.5)
    mesh = make_mesh(pts, tets, cell_data={"m": vals})
    cam = Camera("ortho", position=[0.4, -0.3, 3], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.5,
                 width=16, height=16)
    img = render_reference(mesh, mesh.scalar_field("m"), tf, cam)
    o, d = cam.pixel_rays()
    # every ray enters through the top (z = 0.5) and leaves through the bottom (z = -0.5)
    per_layer = 0.5 / abs(d[..., 2])
    a_top = 1 - 0.8 ** (per_layer / 0.5)
    a_bot = 1 - 0.4 ** (per_layer / 0.5)
    rgb = c_top * a_top[..., None] + ((1 - a_top) * a_bot)[..., None] * c_bot
    alpha = 1 - (1 - a_top) * (1 - a_bot)
    np.testing.assert_allclose(img.rgba[..., 3], alpha, atol=F32, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], rgb, atol=F32, rtol=0)
    assert img.meta["association"] == "cell"


# ---------------------------------------------------------------------------------------------
# (4) linear field through a slab, (5) the 1e-4 tolerance on hard transfer functions
# ---------------------------------------------------------------------------------------------
def linear_field(p):
    return 0.5 + 0.4 * p[..., 2] + 0.15 * p[..., 0] - 0.1 * p[..., 1]  # in [0.1, 0.9] on the slab


TFS = {
    "linear": TransferFunction([0.0, 1.0], [[0.1, 0.2, 0.9], [1.0, 0.8, 0.1]], [0.0, 1.0], [0.0, 0.6],
                               unit_length=0.5),
    # steep ramps, α = 1 (capped at 1 − ε), a jump, many colour knots, short unit length
    "steep": TransferFunction(np.linspace(0, 1, 9), np.random.default_rng(3).uniform(0, 1, (9, 3)),
                              [0.0, 0.38, 0.39, 0.55, 0.55, 0.7, 0.705, 1.0],
                              [0.0, 0.0, 1.0, 0.3, 0.05, 0.05, 0.99, 0.99], unit_length=0.02),
    "opaque-front": TransferFunction([0.0, 1.0], [[1, 1, 1], [0, 0, 0]], [0.0, 0.6, 0.62, 1.0],
                                     [0.0, 0.0, 1.0, 1.0], unit_length=0.001),
    "faint": TransferFunction([0.0, 1.0], [[0.3, 0.9, 0.5], [0.9, 0.1, 0.4]], [0.0, 1.0], [1e-5, 4e-4],
                              unit_length=1.0),
}


GRAD = np.array([0.15, -0.1, 0.4])  # the gradient of linear_field


@pytest.mark.parametrize("shading", ["none", "lambert"])
@pytest.mark.parametrize("tf_name", list(TFS))
def test_linear_field_against_fine_quadrature(slab, tf_name, shading):
    """With Lambert shading the emission is scaled by 0.25 + 0.75·|ĝ·l|, here one number for the
    whole slab (a global linear field under the default headlight, l = −forward), computed here
    from the field's formula and the camera's position and target, not from the renderer's code."""
    pts, tets = slab
    tf = TFS[tf_name]
    mesh = make_mesh(pts, tets, point_data={"s": linear_field(pts)})
    position, target = np.array([1.2, -2.0, 2.4]), np.array([0.1, 0, 0])
    cam = Camera("ortho", position=position, target=target, up=[0, 0, 1], ortho_scale=2.6,
                 width=12, height=10)
    img = render_reference(mesh, mesh.scalar_field("s"), tf, cam, shading=shading)
    to_light = (position - target) / np.linalg.norm(position - target)
    shade = 0.25 + 0.75 * abs(GRAD @ to_light) / np.linalg.norm(GRAD) if shading == "lambert" else 1.0
    assert shade < 0.95 or shading == "none"  # the shaded case differs from the unshaded one
    o, d = cam.pixel_rays()
    t0, t1, ok = box_chords(o, d, LO, HI)
    assert ok.sum() >= 60
    worst = 0.0
    knots = tf.breakpoints()
    steps = 100_000 if tf_name == "opaque-front" else 20_000  # optical depth ~1e4 per unit there
    for i, j in zip(*np.nonzero(ok)):
        s0, s1 = linear_field(o[i, j] + t0[i, j] * d[i, j]), linear_field(o[i, j] + t1[i, j] * d[i, j])
        cross = t0[i, j] + (knots - s0) / (s1 - s0) * (t1[i, j] - t0[i, j]) if s1 != s0 else []
        f = lambda t, i=i, j=j: linear_field(o[i, j] + t[:, None] * d[i, j])
        rgb_a, a_a = brute_ray(f, t0[i, j], t1[i, j], tf, steps, cross)
        rgb_b, a_b = brute_ray(f, t0[i, j], t1[i, j], tf, 2 * steps, cross)
        rgb_a, rgb_b = shade * rgb_a, shade * rgb_b
        conv = max(np.abs(rgb_a - rgb_b).max(), abs(a_a - a_b))
        assert conv < 1e-6  # the brute force has converged far below the tolerance
        err = max(np.abs(img.rgba[i, j, :3] - rgb_b).max(), abs(img.rgba[i, j, 3] - a_b))
        worst = max(worst, err)
    assert worst < 1e-5, worst  # the specification asks for 1e-4
    assert np.all(img.rgba[~ok] == 0)


HARD_PIECES = [  # (length, α at start, α at end, unit length): steep, capped, deep, faint
    (1.0, 0.0, MAX_OPACITY, 1.0), (1.0, MAX_OPACITY, 0.0, 1.0), (5.0, 0.0, MAX_OPACITY, 0.01),
    (5.0, MAX_OPACITY, 0.0, 0.01), (0.3, 0.2, 0.9, 0.01), (2.0, 0.999, 0.5, 0.05), (1.0, 1e-9, 2e-9, 1.0),
    (1.0, 0.0, 0.1, 1.0), (10.0, 0.5, 0.6, 0.1), (1.0, 0.99999, MAX_OPACITY, 0.001), (1.0, 0.0, 1e-3, 1e-4),
    (0.01, 0.0, MAX_OPACITY, 1e-3), (3.0, 0.7, 0.7, 0.2), (1.0, 0.5, 0.5001, 1.0),
]


def brute_piece(ell, a0, a1, c0, c1, u, n):
    x = (np.arange(n) + 0.5) / n
    a = np.minimum(a0 + (a1 - a0) * x, MAX_OPACITY)
    od = -np.log1p(-a) / u * (ell / n)
    T = np.exp(-np.concatenate([[0.0], np.cumsum(od)[:-1]]))
    c = c0 * (1 - x)[:, None] + c1 * x[:, None]
    return od.sum(), (c * (T * -np.expm1(-od))[:, None]).sum(axis=0)


def test_piece_integration_tolerance():
    """∫cτT on single pieces with linear α and c, against a converged brute-force midpoint rule."""
    c0, c1 = np.array([1.0, 0.0, 0.3]), np.array([0.0, 1.0, 0.7])
    ell, a0, a1, u = (np.array(v) for v in zip(*HARD_PIECES))
    worst = 0.0
    for k in range(len(HARD_PIECES)):
        od, rgb = kernels.integrate_pieces(ell[k:k + 1], a0[k:k + 1], a1[k:k + 1], c0[None], c1[None], float(u[k]))
        od_b, rgb_b = brute_piece(ell[k], a0[k], a1[k], c0, c1, u[k], 1_000_000)
        _, rgb_c = brute_piece(ell[k], a0[k], a1[k], c0, c1, u[k], 250_000)
        assert np.abs(rgb_b - rgb_c).max() < 1e-6
        assert od[0] == pytest.approx(od_b, rel=1e-6)
        worst = max(worst, np.abs(rgb[0] - rgb_b).max())
    assert worst < 1e-5, worst  # measured about 8e-7; the specification asks for 1e-4


def test_tolerance_test_has_teeth(monkeypatch):
    """A one-point rule without sub-division fails the same check (so the check can fail)."""
    monkeypatch.setattr(kernels, "_GL_X", np.array([0.5]))
    monkeypatch.setattr(kernels, "_GL_W", np.array([1.0]))
    monkeypatch.setattr(kernels, "OD_PER_SUBPIECE", 1e9)
    c0, c1 = np.array([1.0, 0.0, 0.3]), np.array([0.0, 1.0, 0.7])
    od, rgb = kernels.integrate_pieces(np.array([1.0]), np.array([MAX_OPACITY]), np.array([0.0]),
                                    c0[None], c1[None], 1.0)
    _, rgb_b = brute_piece(1.0, MAX_OPACITY, 0.0, c0, c1, 1.0, 1_000_000)
    assert np.abs(rgb[0] - rgb_b).max() > 1e-4


def test_depth_is_first_nonzero_extinction(slab):
    """s = z + 0.5, seen from above: opacity is non-zero only for s < 0.4, so the depth is where the
    ray comes down to z = 0.4 − 0.5 = −0.1."""
    pts, tets = slab
    mesh = make_mesh(pts, tets, point_data={"s": pts[:, 2] + 0.5})
    tf = TransferFunction([0, 1], [[1, 1, 1], [1, 1, 1]], [0.0, 0.4, 1.0], [0.5, 0.0, 0.0])
    cam = Camera("persp", position=[0.3, -0.4, 2.5], target=[0, 0, 0], up=[0, 1, 0], fov_deg=20.0,
                 width=16, height=16)
    img = render_reference(mesh, mesh.scalar_field("s"), tf, cam)
    o, d = cam.pixel_rays()
    t_hit = (-0.1 - o[..., 2]) / d[..., 2]
    p = o + t_hit[..., None] * d
    inside = np.all(np.abs(p[..., :2]) < 1.0, axis=-1)
    assert inside.sum() > 100
    np.testing.assert_allclose(img.depth[inside], (t_hit * (d @ cam.forward))[inside], rtol=1e-6)
    # pixels whose rays miss the non-zero part carry no depth and no opacity
    t0, t1, ok = box_chords(o, d, LO, HI)
    miss = ~ok
    assert np.all(np.isinf(img.depth[miss])) and np.all(img.rgba[miss] == 0)


def test_unsupported_cell_type_is_a_clear_error():
    mesh = VolumeMesh(points=np.zeros((8, 3)), cells={99: np.arange(8)[None]}, cell_ids={99: np.arange(1)},
                      point_data={"s": np.zeros(8)})
    with pytest.raises(ReferenceRenderError, match="VTK type 99"):
        render_reference(mesh, mesh.scalar_field("s"), const_tf(0.5), Camera(width=8, height=8))
    # hexahedra are rendered on the cells themselves (reference_cells.py); this one is degenerate
    hexa = VolumeMesh(points=np.zeros((8, 3)), cells={12: np.arange(8)[None]}, cell_ids={12: np.arange(1)},
                      point_data={"s": np.zeros(8)})
    img = render_reference(hexa, hexa.scalar_field("s"), const_tf(0.5), Camera(width=8, height=8))
    assert img.meta["degenerate_curved_cells"] == 1 and not img.rgba.any()


# ---------------------------------------------------------------------------------------------
# (6) a real mesh
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def post():
    from conftest import real_file

    return read_mesh(real_file("post.vtk"))


def shifted(mesh: VolumeMesh, offset) -> VolumeMesh:
    return VolumeMesh(points=mesh.points + offset, cells=mesh.cells, cell_ids=mesh.cell_ids,
                      point_data=mesh.point_data, cell_data=mesh.cell_data)


def test_post_pressure_finite_and_translation_invariant(post):
    field = post.scalar_field("Pressure")
    tf = TransferFunction.from_colormap("viridis", field.range, opacity_points=[(0.0, 0.0), (1.0, 0.8)],
                                        normalized_opacity=True, unit_length=0.5)
    cam = frame_bounds(post.bounds, 64, 64)
    img = render_reference(post, field, tf, cam)
    rgba = img.rgba
    assert np.all(np.isfinite(rgba)) and rgba.min() >= 0 and rgba.max() <= 1
    assert np.all(rgba[..., :3] <= rgba[..., 3:] + 1e-6)  # premultiplied, colours in [0, 1]
    covered = rgba[..., 3] > 0
    assert 0.2 < covered.mean() < 0.95 and rgba[..., 3].max() > 0.3
    assert np.all(np.isfinite(img.depth[covered])) and np.all(np.isinf(img.depth[~covered]))
    shift = np.array([1e6, -1e6, 1e6])
    cam2 = Camera("persp", position=cam.position + shift, target=cam.target + shift, up=cam.up,
                  fov_deg=cam.fov_deg, width=64, height=64)
    img2 = render_reference(shifted(post, shift), field, tf, cam2)
    assert np.abs(img2.rgba - rgba).max() < 1e-6
    np.testing.assert_allclose(img2.depth[covered], img.depth[covered], rtol=1e-7)


def boundary_triangles(points, tets):
    """Boundary faces of a conforming tetrahedral mesh, oriented outward: (m, 3, 3)."""
    faces = tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3)
    opposite = tets[:, [0, 1, 2, 3]].reshape(-1)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inv.ravel()] == 1
    f, opp = faces[once], opposite[once]
    a, b, c = points[f[:, 0]], points[f[:, 1]], points[f[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), points[opp] - a) > 0
    f[inward] = f[inward][:, [0, 2, 1]]
    return points[f]


def test_post_chord_lengths_from_the_boundary_surface(post):
    """Constant field: α must equal 1 − (1 − α₀)^(L/u) with L the chord length through the real mesh,
    computed here from its boundary surface (Σ ± t over ray/triangle crossings): no gaps, no overlaps."""
    pts = post.points - post.center
    tris = boundary_triangles(pts, post.cells[10])
    field = post.scalar_field("Pressure")
    tf = const_tf(0.4, unit_length=2.0, lo=field.range[0], hi=field.range[1])
    cam = Camera("persp", position=np.array([5.0, -6.5, 4.0]), target=[0.1, 0.05, 0.3], up=[0, 0, 1],
                 fov_deg=35.0, width=40, height=40)
    img = render_reference(post, field, tf, cam, center=post.center)
    o, d = cam.pixel_rays(center=post.center)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    a, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    normal = np.cross(e1, e2)
    L = np.zeros(len(d))
    for k in range(0, len(d), 200):  # Möller–Trumbore, rays × triangles
        dd, oo = d[k:k + 200, None, :], o[k:k + 200, None, :]
        p = np.cross(dd, e2)
        det = np.einsum("rtk,tk->rt", p, e1)
        ok = np.abs(det) > 1e-14  # the camera is outside the mesh: every crossing has t > 0
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = oo - a
        bu = np.einsum("rtk,rtk->rt", s, p) * inv
        q = np.cross(s, e1)
        bv = np.einsum("rtk,rk->rt", q, d[k:k + 200]) * inv
        t = np.einsum("rtk,tk->rt", q, e2) * inv
        hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
        sign = np.sign(np.einsum("rk,tk->rt", d[k:k + 200], normal))  # + leaving, − entering
        L[k:k + 200] = np.sum(np.where(hit, sign * t, 0.0), axis=1)
    expected = (1.0 - 0.6 ** (L / 2.0)).reshape(40, 40)
    assert (L > 0).mean() > 0.3
    # (measured: every pixel within 3e-8)
    np.testing.assert_allclose(img.rgba[..., 3], expected, atol=1e-6, rtol=0)
