"""Triangle surfaces in the exact reference renderer (addon/core/reference.py, ``surfaces=``).

The reference composites opaque and semi-transparent triangles with the volume exactly and in depth
order (the truth PBVR's stochastic transparency is measured against, PBVR.md §6). Every expected
value here is computed independently: coverage from the pixel-centre rays of Camera.pixel_rays,
slab transmittances in closed form, ray/triangle hits by a 3×3 solve per ray, sorted "over"
compositing written out per case.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import box_tets
from pbvr.addon.core.camera import Camera
from pbvr.addon.core.mesh import VolumeMesh
from pbvr.addon.core.reference import ReferenceRenderError, render_reference, render_tetrahedra
from pbvr.addon.core.transfer_function import TransferFunction

TOL = 1e-6
ALPHA, UNIT, CV = 0.4, 0.8, np.array([0.9, 0.5, 0.2])  # slab TF: opacity per unit, unit, colour
LO, HI = np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5])


def make_mesh(pts, tets, values) -> VolumeMesh:
    return VolumeMesh(points=np.asarray(pts, float), cells={10: np.asarray(tets, np.int64)},
                      cell_ids={10: np.arange(len(tets))}, point_data={"s": np.asarray(values, float)},
                      cell_data={})


def const_tf(alpha=ALPHA, rgb=CV, unit_length=UNIT):
    return TransferFunction([0.0, 1.0], [rgb, rgb], [0.0, 1.0], [alpha, alpha], unit_length=unit_length)


def slab(n=(2, 2, 2), shift=0.0):
    pts, tets = box_tets(LO + shift, HI + shift, n)
    return make_mesh(pts, tets, np.full(len(pts), 0.5))


def slab_alpha(length):
    return 1.0 - (1.0 - ALPHA) ** (np.asarray(length, float) / UNIT)


def quad(z, x0, x1, y0, y1, rgba, shift=0.0):
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float) + shift
    return {"vertices": v, "triangles": np.array([[0, 1, 2], [0, 2, 3]]),
            "colors": np.tile(np.asarray(rgba, float), (4, 1))}


def ortho_z(w=30, h=30, scale=3.0, shift=0.0):
    """Orthographic camera on the +z axis looking down −z: image x = world x, image y = world y."""
    return Camera("ortho", position=np.array([0.0, 0.0, 5.0]) + shift, target=np.zeros(3) + shift,
                  up=[0, 1, 0], ortho_scale=scale, width=w, height=h)


def ray_xy(cam):
    o, _ = cam.pixel_rays()
    return o[..., 0], o[..., 1]


def covered(x, y, x0, x1, y0, y1):
    return (x > x0) & (x < x1) & (y > y0) & (y < y1)


def render(mesh, cam, surfaces, tf=None):
    tf = const_tf() if tf is None else tf
    field = mesh.scalar_field("s") if mesh is not None else None
    img = render_reference(mesh, field, tf, cam, surfaces=surfaces)
    assert np.all(np.isfinite(img.rgba))
    return img


QUAD_BOX = (-1.2, 0.6, -0.7, 0.3)  # partly outside the slab's footprint [-1, 1]²
RGBA_Q = np.array([0.2, 0.7, 0.95, 0.55])


# ---------------------------------------------------------------------------------------------
# one surface alone
# ---------------------------------------------------------------------------------------------
def test_single_semi_transparent_quad_alone():
    cam = ortho_z()
    img = render_reference(None, None, None, cam, surfaces=[quad(0.3, *QUAD_BOX, RGBA_Q)])
    x, y = ray_xy(cam)
    q = covered(x, y, *QUAD_BOX)
    assert 100 < q.sum() < q.size - 100
    a, c = RGBA_Q[3], RGBA_Q[:3]
    np.testing.assert_allclose(img.rgba[..., 3], a * q, atol=TOL, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], (a * c) * q[..., None], atol=TOL, rtol=0)
    np.testing.assert_allclose(img.depth[q], 5.0 - 0.3, rtol=1e-6)
    assert np.all(np.isinf(img.depth[~q]))
    assert img.meta["surface_hits"] == q.sum()  # the shared diagonal is not hit twice


@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_shared_edges_and_vertices_are_hit_exactly_once(kind):
    """A fan of 4 triangles around a vertex on a pixel centre, diagonals through pixel centres:
    every covered ray hits exactly one triangle (alpha is a, never a + a(1 − a), never 0)."""
    if kind == "ortho":
        cam = ortho_z(31, 31, 3.1)
    else:
        cam = Camera("persp", position=[0, 0, 5.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=34.0,
                     width=31, height=31)
    h = 0.55
    v = np.array([[0, 0, 0], [-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
    t = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    a = 0.3
    img = render_reference(None, None, None, cam, surfaces=[{"vertices": v, "triangles": t,
                                                             "colors": [1.0, 1.0, 1.0, a]}])
    o, d = cam.pixel_rays()
    s = -o[..., 2] / d[..., 2]
    px, py = o[..., 0] + s * d[..., 0], o[..., 1] + s * d[..., 1]
    q = (np.abs(px) < h) & (np.abs(py) < h)
    assert np.all(np.abs(np.abs(px[q]) - h) > 1e-3)  # no pixel centre on the outer boundary
    assert img.rgba[15, 15, 3] == pytest.approx(a, abs=1e-7)  # the ray through the centre vertex
    np.testing.assert_allclose(img.rgba[..., 3], a * q, atol=1e-7, rtol=0)
    assert img.meta["surface_hits"] == q.sum()


# ---------------------------------------------------------------------------------------------
# a quad and a homogeneous slab, orthographic along z
# ---------------------------------------------------------------------------------------------
def _slab_and_quad_expectations(cam):
    x, y = ray_xy(cam)
    s = covered(x, y, -1.0, 1.0, -1.0, 1.0)
    q = covered(x, y, *QUAD_BOX)
    assert (s & q).sum() > 100 and (s & ~q).sum() > 100 and (~s & q).sum() > 10 and (~s & ~q).sum() > 10
    return s, q


@pytest.mark.parametrize("a", [0.55, 1.0])
@pytest.mark.parametrize("z", [0.8, 0.5])  # 0.5: exactly on the slab's top face
def test_quad_in_front_of_slab(z, a):
    cam = ortho_z()
    rgba = np.concatenate([RGBA_Q[:3], [a]])
    img = render(slab(), cam, [quad(z, *QUAD_BOX, rgba)])
    s, q = _slab_and_quad_expectations(cam)
    aq, asl = a * q, slab_alpha(1.0) * s
    c = RGBA_Q[:3]
    np.testing.assert_allclose(img.rgba[..., 3], aq + (1 - aq) * asl, atol=TOL, rtol=0)
    expected = aq[..., None] * c + ((1 - aq) * asl)[..., None] * CV
    np.testing.assert_allclose(img.rgba[..., :3], expected, atol=TOL, rtol=0)
    depth = np.where(q, 5.0 - z, np.where(s, 4.5, np.inf))
    np.testing.assert_allclose(img.depth, depth, rtol=1e-6)


@pytest.mark.parametrize("z", [-0.8, -0.5])  # -0.5: exactly on the slab's bottom face
def test_quad_behind_slab(z):
    cam = ortho_z()
    img = render(slab(), cam, [quad(z, *QUAD_BOX, RGBA_Q)])
    s, q = _slab_and_quad_expectations(cam)
    aq, asl = RGBA_Q[3] * q, slab_alpha(1.0) * s
    np.testing.assert_allclose(img.rgba[..., 3], asl + (1 - asl) * aq, atol=TOL, rtol=0)
    expected = asl[..., None] * CV + ((1 - asl) * aq)[..., None] * RGBA_Q[:3]
    np.testing.assert_allclose(img.rgba[..., :3], expected, atol=TOL, rtol=0)
    depth = np.where(s, 4.5, np.where(q, 5.0 - z, np.inf))
    np.testing.assert_allclose(img.depth, depth, rtol=1e-6)


@pytest.mark.parametrize("n_z, z", [(2, 0.0), (3, 0.0), (3, 0.2), (4, -0.37)])
def test_quad_in_the_middle_of_slab(n_z, z):
    """The segments through the slab are split at the hit (z = 0 with 2 layers: on a tet face)."""
    cam = ortho_z()
    img = render(slab((2, 2, n_z)), cam, [quad(z, *QUAD_BOX, RGBA_Q)])
    s, q = _slab_and_quad_expectations(cam)
    a, c = RGBA_Q[3], RGBA_Q[:3]
    af, ab = slab_alpha(0.5 - z), slab_alpha(z + 0.5)  # slab in front of / behind the quad
    both = s & q
    alpha = np.where(both, 1 - (1 - af) * (1 - a) * (1 - ab), np.where(s, slab_alpha(1.0), a * q))
    np.testing.assert_allclose(img.rgba[..., 3], alpha, atol=TOL, rtol=0)
    col_both = af * CV + (1 - af) * (a * c + (1 - a) * ab * CV)
    expected = np.where(both[..., None], col_both,
                        np.where(s[..., None], slab_alpha(1.0) * CV, (a * q)[..., None] * c))
    np.testing.assert_allclose(img.rgba[..., :3], expected, atol=TOL, rtol=0)
    depth = np.where(s, 4.5, np.where(q, 5.0 - z, np.inf))
    np.testing.assert_allclose(img.depth, depth, rtol=1e-6)


@pytest.mark.parametrize("n_z", [2, 3])
def test_opaque_quad_in_the_middle_hides_what_is_behind(n_z):
    """Behind an opaque quad nothing shows: alpha 1 and colour = front half of the slab over the
    quad colour, α_f c_v + (1 − α_f) c with α_f = 1 − (1 − α)^(0.5/u)."""
    cam = ortho_z()
    c = np.array([0.1, 0.3, 0.8])
    img = render(slab((2, 2, n_z)), cam, [quad(0.0, *QUAD_BOX, np.concatenate([c, [1.0]]))])
    s, q = _slab_and_quad_expectations(cam)
    af = slab_alpha(0.5)
    both = s & q
    alpha = np.where(q, 1.0, np.where(s, slab_alpha(1.0), 0.0))
    np.testing.assert_allclose(img.rgba[..., 3], alpha, atol=TOL, rtol=0)
    assert np.all(img.rgba[q, 3] == 1.0)
    expected = np.where(both[..., None], af * CV + (1 - af) * c,
                        np.where(q[..., None], c, s[..., None] * slab_alpha(1.0) * CV))
    np.testing.assert_allclose(img.rgba[..., :3], expected, atol=TOL, rtol=0)


@pytest.mark.parametrize("with_slab", [False, True])
@pytest.mark.parametrize("order", ["A in front", "B in front"])
def test_two_overlapping_quads_both_orders(order, with_slab):
    cam = ortho_z()
    boxA, boxB = (-0.8, 0.25, -0.8, 0.25), (-0.25, 0.8, -0.25, 0.8)
    cA, cB = np.array([0.9, 0.1, 0.1, 0.35]), np.array([0.1, 0.2, 0.9, 0.7])
    zA, zB = (0.3, -0.2) if order == "A in front" else (-0.2, 0.3)  # inside the slab when it is there
    surfaces = [quad(zA, *boxA, cA), quad(zB, *boxB, cB)]
    mesh = slab((2, 2, 3)) if with_slab else None
    img = render(mesh, cam, surfaces)
    x, y = ray_xy(cam)
    qA, qB = covered(x, y, *boxA), covered(x, y, *boxB)
    s = covered(x, y, -1.0, 1.0, -1.0, 1.0) if with_slab else np.zeros_like(qA)
    assert (qA & qB).sum() > 20
    # events along each ray, front (large z) to back, composited with "over"
    events = sorted([(zA, qA, cA), (zB, qB, cB)], key=lambda e: -e[0])
    T = np.ones(x.shape)
    C = np.zeros(x.shape + (3,))
    z_prev = 0.5
    for z, cov, col in events + [(-0.5, np.zeros_like(qA), np.zeros(4))]:
        av = slab_alpha(z_prev - z) * s  # the slab piece between the previous event and this one
        C += (T * av)[..., None] * CV
        T *= 1 - av
        C += (T * col[3] * cov)[..., None] * col[:3]
        T *= 1 - col[3] * cov
        z_prev = z
    np.testing.assert_allclose(img.rgba[..., 3], 1 - T, atol=TOL, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], C, atol=TOL, rtol=0)
    if not with_slab:  # quads alone: A over B or B over A, written out
        f, b = (cA, cB) if order == "A in front" else (cB, cA)
        both = qA & qB
        over = np.concatenate([f[3] * f[:3] + (1 - f[3]) * b[3] * b[:3], [f[3] + (1 - f[3]) * b[3]]])
        np.testing.assert_allclose(img.rgba[both], np.broadcast_to(over, (both.sum(), 4)), atol=TOL, rtol=0)


# ---------------------------------------------------------------------------------------------
# per-vertex colours, perspective, translation
# ---------------------------------------------------------------------------------------------
def tri_hits(o, d, v):
    """Ray/triangle hit (distance along unit d, barycentric λ (…, 3)) by a 3×3 solve per ray."""
    M = np.stack([np.broadcast_to(-d, o.shape), np.broadcast_to(v[1] - v[0], o.shape),
                  np.broadcast_to(v[2] - v[0], o.shape)], axis=-1)
    sol = np.linalg.solve(M, (o - v[0])[..., None])[..., 0]
    s, b, g = sol[..., 0], sol[..., 1], sol[..., 2]
    lam = np.stack([1 - b - g, b, g], axis=-1)
    hit = np.all(lam > 0, axis=-1) & (s > 0)
    return s, lam, hit


@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_per_vertex_colours_are_interpolated_at_the_hit(kind):
    v = np.array([[-0.9, -0.7, 0.3], [0.8, -0.4, -0.5], [-0.1, 0.9, 0.1]])
    cols = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, 0.9], [0.0, 0.0, 1.0, 0.6]])
    if kind == "ortho":
        cam = Camera("ortho", position=[0.6, -0.8, 4.0], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=2.6,
                     width=40, height=36)
    else:
        cam = Camera("persp", position=[0.6, -0.8, 3.0], target=[0, 0, 0], up=[0, 1, 0], fov_deg=50.0,
                     width=40, height=36)
    img = render_reference(None, None, None, cam, surfaces=[{"vertices": v, "triangles": [[0, 1, 2]],
                                                             "colors": cols}])
    o, d = cam.pixel_rays()
    s, lam, hit = tri_hits(o, d, v)
    assert 200 < hit.sum() < hit.size - 200
    rgba = lam @ cols
    a = np.where(hit, rgba[..., 3], 0.0)
    np.testing.assert_allclose(img.rgba[..., 3], a, atol=TOL, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], a[..., None] * rgba[..., :3], atol=TOL, rtol=0)
    view_depth = s * (d @ cam.forward)
    np.testing.assert_allclose(img.depth[hit], view_depth[hit], rtol=1e-6)


def box_chords(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tn = np.max(np.minimum(t1, t2), axis=-1)
    tf_ = np.min(np.maximum(t1, t2), axis=-1)
    tn = np.maximum(tn, 0.0)
    return tn, tf_, tf_ > tn


def persp_scene(shift=0.0):
    """An oblique perspective view of the slab cut by a tilted semi-transparent quad that sticks
    out of it (rays hit the quad in front of, inside and behind the slab)."""
    cam = Camera("persp", position=np.array([2.2, -2.9, 2.4]) + shift, target=np.array([0.0, 0.0, 0.0]) + shift,
                 up=[0, 0, 1], fov_deg=40.0, width=40, height=36)
    v = np.array([[-1.6, -1.3, -0.9], [1.5, -1.4, 0.2], [1.4, 1.5, 0.9], [-1.5, 1.2, -0.3]])
    cols = np.array([[0.9, 0.2, 0.1, 0.5], [0.2, 0.9, 0.1, 0.3], [0.1, 0.2, 0.9, 0.8], [0.9, 0.9, 0.1, 0.6]])
    surf = {"vertices": v + shift, "triangles": np.array([[0, 1, 2], [0, 2, 3]]), "colors": cols}
    return cam, surf, v, cols


def test_perspective_slab_cut_by_a_tilted_quad():
    cam, surf, v, cols = persp_scene()
    img = render(slab((3, 3, 3)), cam, [surf])
    o, d = cam.pixel_rays()
    tn, tf_, inside = box_chords(o, d, LO, HI)
    s1, l1, h1 = tri_hits(o, d, v[[0, 1, 2]])
    s2, l2, h2 = tri_hits(o, d, v[[0, 2, 3]])
    hit = h1 | h2
    s_hit = np.where(h1, s1, s2)
    rgba = np.where(h1[..., None], l1 @ cols[[0, 1, 2]], l2 @ cols[[0, 2, 3]])
    a = np.where(hit, rgba[..., 3], 0.0)
    L = np.where(inside, tf_ - tn, 0.0)
    Lf = np.where(inside, np.clip(s_hit, tn, tf_) - tn, 0.0)  # slab before the hit (all if no hit)
    Lf = np.where(hit, Lf, L)
    af, ab = slab_alpha(Lf), slab_alpha(L - Lf)
    front_in = inside & hit & (s_hit > tn)
    assert (inside & hit & (s_hit < tn)).sum() > 20 and (inside & hit & (s_hit > tf_)).sum() > 20
    assert (front_in & (s_hit < tf_)).sum() > 100
    alpha = 1 - (1 - af) * (1 - a) * (1 - ab)
    rgb = af[..., None] * CV + ((1 - af) * a)[..., None] * rgba[..., :3] + ((1 - af) * (1 - a) * ab)[..., None] * CV
    np.testing.assert_allclose(img.rgba[..., 3], alpha, atol=TOL, rtol=0)
    np.testing.assert_allclose(img.rgba[..., :3], rgb, atol=TOL, rtol=0)
    fwd = d @ cam.forward
    depth = np.minimum(np.where(inside, tn, np.inf), np.where(hit, s_hit, np.inf)) * fwd
    np.testing.assert_allclose(img.depth, depth, rtol=1e-6)


def test_translation_by_1e6_changes_nothing():
    cam, surf, _, _ = persp_scene()
    a = render(slab((3, 3, 3)), cam, [surf])
    shift = 1e6
    cam2, surf2, _, _ = persp_scene(shift)
    b = render(slab((3, 3, 3), shift), cam2, [surf2])
    np.testing.assert_allclose(b.rgba, a.rgba, atol=TOL, rtol=0)
    finite = np.isfinite(a.depth)
    np.testing.assert_array_equal(finite, np.isfinite(b.depth))
    np.testing.assert_allclose(b.depth[finite], a.depth[finite], rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# splitting keeps the volume exact; API corners
# ---------------------------------------------------------------------------------------------
def linear_slab(lo=LO, hi=HI, n=(3, 3, 3)):
    pts, tets = box_tets(lo, hi, n, jitter=0.2, seed=3)
    s = 0.5 + 0.4 * pts[:, 2] + 0.1 * pts[:, 0]  # linear: exact on every tetrahedron
    return make_mesh(pts, tets, s)


RAMP = TransferFunction([0.0, 0.5, 1.0], [[0.9, 0.1, 0.1], [0.1, 0.9, 0.1], [0.1, 0.1, 0.9]],
                        [0.0, 0.3, 1.0], [0.05, 0.6, 0.2], unit_length=0.7)


def test_transparent_surface_inside_a_linear_field_changes_nothing():
    """A surface of opacity 0 splits nothing visible; one of tiny opacity splits every segment
    and the volume must come out the same (s interpolated exactly at the split points)."""
    cam, surf, _, _ = persp_scene()
    mesh = linear_slab()
    base = render(mesh, cam, None, RAMP)
    zero = dict(surf, colors=np.zeros((4, 4)))
    img0 = render(mesh, cam, [zero], RAMP)
    np.testing.assert_array_equal(img0.rgba, base.rgba)
    assert img0.meta["transparent_triangles"] == 2 and img0.meta["surface_hits"] == 0
    eps = 1e-12
    tiny = dict(surf, colors=np.tile([0.0, 0.0, 0.0, eps], (4, 1)))
    img1 = render(mesh, cam, [tiny], RAMP)
    assert img1.meta["segments"] > base.meta["segments"]  # segments were split
    np.testing.assert_allclose(img1.rgba, base.rgba, atol=TOL, rtol=0)


def test_opaque_plane_in_a_linear_field_shows_the_front_half_over_it():
    """An opaque plane z = 0 through the slab: the image is the half z ∈ [0, 0.5] (rendered on its own,
    without surfaces) over the plane's colour."""
    cam, _, _, _ = persp_scene()
    c = np.array([0.3, 0.6, 0.2])
    plane = quad(0.0, -4.0, 4.0, -4.0, 4.0, np.concatenate([c, [1.0]]))
    pts, tets = box_tets(LO, HI, (3, 3, 2))  # a face layer at z = 0
    s = 0.5 + 0.4 * pts[:, 2] + 0.1 * pts[:, 0]
    full = render(make_mesh(pts, tets, s), cam, [plane], RAMP)
    hp, ht = box_tets([-1.0, -1.0, 0.0], [1.0, 1.0, 0.5], (3, 3, 1))
    half = render(make_mesh(hp, ht, 0.5 + 0.4 * hp[:, 2] + 0.1 * hp[:, 0]), cam, None, RAMP)
    o, d = cam.pixel_rays()
    t = -o[..., 2] / d[..., 2]
    px, py = o[..., 0] + t * d[..., 0], o[..., 1] + t * d[..., 1]
    on_plane = (t > 0) & (np.abs(px) < 4.0) & (np.abs(py) < 4.0)
    assert on_plane.sum() > 100
    expected = half.rgba[..., :3] + (1.0 - half.rgba[..., 3:]) * c
    np.testing.assert_allclose(full.rgba[on_plane][:, :3], expected[on_plane], atol=TOL, rtol=0)
    assert np.all(full.rgba[on_plane][:, 3] == 1.0)
    np.testing.assert_allclose(full.rgba[~on_plane], half.rgba[~on_plane], atol=TOL, rtol=0)


def test_empty_surface_list_is_the_volume_path_bit_for_bit():
    cam, _, _, _ = persp_scene()
    mesh = linear_slab()
    a = render(mesh, cam, None, RAMP)
    b = render(mesh, cam, [], RAMP)
    np.testing.assert_array_equal(a.rgba, b.rgba)
    np.testing.assert_array_equal(a.depth, b.depth)


def test_render_tetrahedra_with_surfaces_and_surfaces_only():
    cam = ortho_z()
    mesh = slab()
    q = quad(0.8, *QUAD_BOX, RGBA_Q)
    a = render(mesh, cam, [q])
    xyz = mesh.points[mesh.cells[10]]
    b = render_tetrahedra(xyz, np.full(len(xyz), 0.5), const_tf(), cam, center=mesh.center, surfaces=[q])
    np.testing.assert_allclose(b.rgba, a.rgba, atol=1e-7, rtol=0)
    c = render_tetrahedra(np.zeros((0, 4, 3)), np.zeros(0), None, cam, surfaces=q)  # a single surface
    d = render_reference(mesh, None, None, cam, surfaces=[q])  # the mesh only sets the centre
    np.testing.assert_allclose(c.rgba, d.rgba, atol=1e-7, rtol=0)
    x, y = ray_xy(cam)
    np.testing.assert_allclose(c.rgba[..., 3], RGBA_Q[3] * covered(x, y, *QUAD_BOX), atol=TOL, rtol=0)


def test_bad_surfaces_are_clear_errors():
    cam = ortho_z(8, 8)
    good = quad(0.0, -1, 1, -1, 1, RGBA_Q)
    for bad, msg in [(dict(good, vertices=np.zeros((4, 2))), "vertices"),
                     (dict(good, triangles=np.array([[0, 1, 4]])), "indices"),
                     (dict(good, triangles=np.array([[0.0, 1.0, 2.0]])), "integers"),
                     (dict(good, colors=np.zeros((3, 4))), "colors"),
                     ({"vertices": good["vertices"], "triangles": good["triangles"]}, "colors")]:
        with pytest.raises(ReferenceRenderError, match=msg):
            render_reference(None, None, None, cam, surfaces=[bad])
    # non-finite and degenerate triangles are skipped, not errors
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [np.nan, 0, 0]], float)
    img = render_reference(None, None, None, cam, surfaces=[{"vertices": v, "triangles": [[0, 1, 2], [0, 1, 3]],
                                                             "colors": RGBA_Q}])
    assert img.meta["degenerate_triangles"] == 1 and img.meta["nonfinite_triangles"] == 1
    assert not img.rgba.any()
