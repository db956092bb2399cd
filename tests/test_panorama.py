"""Panoramic cameras (equirectangular, equidistant and equisolid fisheye): the pixel rays, all from
the eye, and the exact reference casting them (each ray through the cube face it points at, as a
ray list of that face's perspective camera). Tested against the analytic chord of a homogeneous
slab, against the same rays split among other faces on a real mesh, and Blender's camera settings
read into the core camera."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets

PANORAMAS = ("equirectangular", "fisheye_equidistant", "fisheye_equisolid")


def _pano(kind, position, target, up=(0, 0, 1), w=64, h=None, **kw):
    from pbvr.addon.core.camera import Camera

    h = h or (w // 2 if kind == "equirectangular" else w)
    return Camera("pano", position, target, up, width=w, height=h, panorama=kind, **kw)


def test_pixel_directions_follow_each_projection():
    """Equirectangular: the centre looks forward, longitude across the width, latitude up the
    height. Equidistant fisheye: the angle from the axis is r·fov/2, nothing outside the circle.
    Equisolid: r on the sensor is 2·lens·sin(θ/2), cut at the field of view."""
    eq = _pano("equirectangular", [0, 0, 0], [0, 1, 0], w=8, h=4)
    d, ok = eq.pano_directions()
    assert ok.all()
    lon = np.arctan2(d[..., 0], -d[..., 2])
    lat = np.arcsin(d[..., 1])
    np.testing.assert_allclose(lon[0], -math.pi + (np.arange(8) + 0.5) * math.pi / 4, atol=1e-12)
    np.testing.assert_allclose(lat[:, 0], math.pi / 2 - (np.arange(4) + 0.5) * math.pi / 4, atol=1e-12)
    o, wd = eq.pixel_rays()
    np.testing.assert_allclose(np.linalg.norm(wd, axis=-1), 1.0, atol=1e-12)
    # pixel (row 1, col 4): just right of and above the centre; forward is world +Y, up +Z
    assert wd[1, 4, 1] > 0.8 and wd[1, 4, 0] > 0 and wd[1, 4, 2] > 0

    fe = _pano("fisheye_equidistant", [0, 0, 0], [0, 1, 0], w=32, fisheye_fov=math.radians(180))
    d, ok = fe.pano_directions()
    x = (np.arange(32) + 0.5) / 16 - 1.0
    r = np.hypot(*np.meshgrid(x, -x))
    theta = np.arccos(np.clip(-d[..., 2], -1, 1))
    np.testing.assert_allclose(theta[ok], (r * math.pi / 2)[ok], atol=1e-12)
    np.testing.assert_array_equal(ok, r <= 1.0)

    fs = _pano("fisheye_equisolid", [0, 0, 0], [0, 1, 0], w=32, fisheye_lens=8.0, sensor_width=30.0,
               fisheye_fov=math.radians(150))
    d, ok = fs.pano_directions()
    theta = np.arccos(np.clip(-d[..., 2], -1, 1))
    r_mm = r * 15.0
    np.testing.assert_allclose(r_mm[ok], (2 * 8.0 * np.sin(theta / 2))[ok], atol=1e-12)
    assert np.all(theta[ok] <= math.radians(75) + 1e-12)
    assert not ok[0, 0] and ok[16, 16]


def tau_of(alpha: float, unit_length: float) -> float:
    """The extinction of a constant opacity α per unit length."""
    return -math.log(1.0 - alpha) / unit_length


def _slab_mesh():
    from pbvr.addon.core.mesh import VolumeMesh

    pts, tets = box_tets((-3, -3, -0.5), (3, 3, 0.5), n=(6, 6, 2), jitter=0.2)
    return VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": np.full(len(pts), 0.5)})


@pytest.mark.parametrize("kind", PANORAMAS)
def test_reference_of_a_homogeneous_slab_is_the_analytic_chord(kind):
    """An eye 1 above a homogeneous slab (jittered tetrahedra, 6 × 6 wide, 1 thick), looking
    obliquely down: every ray that leaves through the bottom has A = 1 − exp(−τ·L), L = 1/|d_z|
    its chord, and depth the distance to the top face; the rays that go up see nothing."""
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _slab_mesh()
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.3), (1, 0.3)], unit_length=0.5)
    eye = np.array([0.1, 0.2, 1.5])
    cam = _pano(kind, eye, eye + [0.3, 1.0, -0.2])
    img = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    assert img.meta["camera_type"] == "pano"
    _, d = cam.pixel_rays()
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_top, t_bottom = (eye[2] - 0.5) / -dz, (eye[2] + 0.5) / -dz
        exit_xy = eye[:2] + d[..., :2] * t_bottom[..., None]
        expected = 1.0 - np.exp(-tau_of(0.3, 0.5) * (t_bottom - t_top))
    through = (dz < -1e-9) & np.all(np.abs(exit_xy) < 2.99, axis=-1)
    A = img.rgba[..., 3].astype(np.float64)
    err = np.abs(A - expected)[through].max()
    print(f"{kind}: {through.sum()} rays through the slab, max |A - analytic| {err:.2e}")
    assert through.sum() > 300 and err < 1e-6
    np.testing.assert_allclose(img.depth[through], t_top[through], rtol=1e-6)
    up = (dz > 0) | ~np.any(d != 0, axis=-1)
    assert up.sum() > 100 and A[up].max() == 0.0 and np.all(np.isinf(img.depth[up]))
    rgb = img.rgba[..., :3][through] / A[through][:, None]  # one colour everywhere
    np.testing.assert_allclose(rgb, np.broadcast_to(rgb[0], rgb.shape), atol=1e-5)


def _bluntfin(real, alpha: float, unit: float):
    """bluntfin_tet.vtu's mesh, its Density, a plasma TF (opacity 0 to ``alpha``, unit length the
    mesh's diagonal / ``unit``) and an eye inside it."""
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = read_mesh(real("bluntfin_tet.vtu"))
    f = mesh.scalar_field("Density")
    lo, hi = f.range
    size = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    tf = TransferFunction.from_colormap("plasma", (lo, hi), opacity_points=[(lo, 0.0), (hi, alpha)],
                                        unit_length=size / unit)
    return mesh, f, tf, mesh.center + 0.1 * (mesh.bounds[1] - mesh.bounds[0]), size


def test_reference_of_a_real_mesh_does_not_depend_on_the_cube_faces(real):
    """The same world rays split among other cube faces (the equirectangular camera turned by 45°
    about its up axis and its longitude range turned back): the same image, on a real mesh seen
    from inside it, with Lambert shading."""
    from pbvr.addon.core.reference import render_reference

    mesh, f, tf, eye, _ = _bluntfin(real, 0.5, 20)
    fw = np.array([1.0, 0.2, 0.0])  # level: the camera's up is +Z
    a = math.radians(45)
    turned = np.array([fw[0] * math.cos(a) - fw[1] * math.sin(a), fw[0] * math.sin(a) + fw[1] * math.cos(a), fw[2]])
    kw = dict(w=48, h=24, up=(0, 0, 1))
    one = render_reference(mesh, f, tf, _pano("equirectangular", eye, eye + fw, **kw), light=np.array([0.0, 0.0, 1.0]))
    # turned left by 45° about +Z (the up axis), a world ray's longitude grows by 45°: the same rays
    other = render_reference(mesh, f, tf, _pano("equirectangular", eye, eye + turned, longitude_min=-math.pi + a,
                                                longitude_max=math.pi + a, **kw), light=np.array([0.0, 0.0, 1.0]))
    assert one.rgba[..., 3].max() > 0.2 and (one.rgba[..., 3] > 0.01).mean() > 0.5
    diff = np.abs(one.rgba.astype(np.float64) - other.rgba).max()
    print(f"max |difference| over {one.meta['candidates']} candidates: {diff:.2e}")
    assert diff < 1e-5


def test_blender_panoramic_camera_reads_into_the_core(scene):
    """Blender's panorama type, field of view, lens, sensor and ranges, read into a core panoramic
    camera (pixel rays from the camera's position along its axes)."""
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.scene.camera import camera_from_blender

    api.set_scene_camera(scene, Camera("persp", position=[1, 2, 3], target=[1, 3, 3], up=[0, 0, 1], width=40,
                                       height=20))
    d = scene.camera.data
    d.type = "PANO"
    d.panorama_type, d.latitude_min, d.longitude_max = "EQUIRECTANGULAR", -1.0, 2.5
    cam = camera_from_blender(scene, panorama=True)
    assert (cam.type, cam.panorama, cam.width, cam.height) == ("pano", "equirectangular", 40, 20)
    assert math.isclose(cam.latitude_min, -1.0, rel_tol=1e-6) and math.isclose(cam.longitude_max, 2.5, rel_tol=1e-6)
    np.testing.assert_allclose(cam.position, [1, 2, 3], atol=1e-6)
    np.testing.assert_allclose(cam.forward, [0, 1, 0], atol=1e-6)
    d.panorama_type, d.fisheye_fov, d.fisheye_lens, d.sensor_width = "FISHEYE_EQUISOLID", 2.5, 7.0, 30.0
    cam = camera_from_blender(scene, panorama=True)
    assert cam.panorama == "fisheye_equisolid"
    assert math.isclose(cam.fisheye_fov, 2.5, rel_tol=1e-6) and math.isclose(cam.fisheye_lens, 7.0, rel_tol=1e-6)
    assert math.isclose(cam.sensor_width, 30.0, rel_tol=1e-6)
    assert camera_from_blender(scene).type == "persp"  # without panorama=True: a perspective reading
    # and back: a core panoramic camera into Blender's
    fe = _pano("fisheye_equidistant", [0, 0, 1], [0, 0, 2], up=(0, 1, 0), w=32, fisheye_fov=3.0)
    api.set_scene_camera(scene, fe)
    back = camera_from_blender(scene, panorama=True)
    assert (back.type, back.panorama, back.width, back.height) == ("pano", "fisheye_equidistant", 32, 32)
    assert math.isclose(back.fisheye_fov, 3.0, rel_tol=1e-6)
    np.testing.assert_allclose(back.pixel_rays()[1], fe.pixel_rays()[1], atol=1e-6)


def _exact_pano_coverage(cam, centers, r):
    """Each pixel's fraction of the particles (one per repetition) whose centre its ray passes
    within r of, in front of the eye (the angle test), float64."""
    _, d = cam.pixel_rays()
    c = np.asarray(centers, np.float64) - cam.position
    dot = np.einsum("hwk,nk->nhw", d, c)
    cr = np.cross(c[:, None, None, :], d[None])
    hit = (dot > 0) & (np.sum(cr ** 2, axis=-1) <= r * r) & np.any(d != 0, axis=-1)[None]
    return hit.mean(axis=0)


@pytest.mark.parametrize("kind, w", [(k, 64) for k in PANORAMAS] + [("equirectangular", 288),
                                                                    ("fisheye_equisolid", 272)])
def test_stored_particles_cover_exactly_through_a_panoramic_camera(blender, kind, w):
    """Particles all around the eye (the poles and the longitude seam, the eye inside some of
    them, 0.01 to 3 away), one per repetition, drawn by the stored-particle path through a
    panoramic camera: each pixel's covered fraction equals the exact angle test of its ray. Wider
    than the largest point sprite (288 and 272 pixels), the particles whose box may be wider are
    drawn as quads too (gpu_renderer.pano_big)."""
    from pbvr.addon.core.sampling import Particles
    from pbvr.addon.render import gpu_context, gpu_renderer

    rng = np.random.default_rng(4)
    eye = np.array([0.2, -0.1, 0.3])
    cam = _pano(kind, eye, eye + [0.0, 1.0, 0.0], w=w, fisheye_fov=math.radians(200) if kind != "equirectangular"
                else math.pi)
    n, r = (160, 0.06) if w == 64 else (48, 0.03)
    u = rng.normal(size=(n, 3))
    u[:8] = [[0, 0, 1]] * 4 + [[0, 0, -1]] * 4  # the poles
    u[8:16] = [[0, -1, 0.1 * k] for k in range(-4, 4)]  # behind: the equirectangular seam
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    centers = (eye + u * np.geomspace(0.01, 3.0, n)[rng.permutation(n)][:, None]).astype(np.float32)
    p = Particles(positions=centers, values=np.zeros(n, np.float32), colors=np.ones((n, 3), np.float32),
                  normals=np.zeros((n, 3), np.float32), offsets=np.arange(n + 1, dtype=np.int64), radius=r,
                  center=np.zeros(3), seed=0)

    def draw():
        v = gpu_renderer.VolumeDraw(p, cam.view_matrix(), np.array([0.0, 0.0, 1.0]))
        v.upload(p)
        return gpu_renderer.render_ensemble([v], cam, 0.0, 4.0, n, 1, r, shading="none")[0]

    img = gpu_context.run(draw)
    want = _exact_pano_coverage(cam, centers, r)
    got = img.rgba[..., 3].astype(np.float64)
    bad = np.abs(got - want) > 0.5 / n
    print(f"{kind}: mean coverage {want.mean():.4f}, {bad.sum()} of {bad.size} pixels differ, "
          f"max |diff| {np.abs(got - want).max():.4f}")
    assert want.mean() > 0.02
    assert bad.sum() == 0


def _stored_render(mesh, field, tf, cam, radius, lr, seed=1, light=None):
    """The stored-particle path through ``cam``: lr repetitions of the sampler's particles."""
    from pbvr.addon.core import sampling
    from pbvr.addon.render import gpu_context, gpu_renderer

    p = sampling.ParticleSampler(mesh, field, tf, radius, center=mesh.center).generate(lr, seed=seed)
    lv = np.array([0.0, 0.0, 1.0]) if light is None else light
    far = float(np.max(np.linalg.norm(np.array(np.meshgrid(*mesh.bounds.T)).reshape(3, -1).T - cam.position, axis=1)))

    def draw():
        v = gpu_renderer.VolumeDraw(p, cam.view_matrix(mesh.center), lv)
        v.upload(p)
        return gpu_renderer.render_ensemble([v], cam, 0.0, 1.01 * far, lr, 1, radius,
                                            shading="lambert" if light is not None else "none")[0]

    return gpu_context.run(draw), p.count


def _agrees(img, ref, label, lr):
    """Within statistics: the pixels' differences against 5 standard errors (at least the binomial
    one of the reference's alpha over lr repetitions: a pixel that every repetition, or none, hits
    has an estimated error of 0), and the image-wide mean difference against its own standard error."""
    a, b = img.rgba.astype(np.float64), ref.rgba.astype(np.float64)
    A = b[..., 3:4]
    se = np.maximum(img.error.astype(np.float64), np.sqrt(A * (1.0 - A) / lr))
    d = a - b
    ok = np.abs(d) <= 5.0 * se + 2e-3
    lit = b[..., 3] > 0.01
    z = d[lit].mean() / (np.sqrt(np.sum(se[lit] ** 2)) / d[lit].size)
    print(f"{label}: {ok.mean():.4f} of values within 5 se, mean diff {d[lit].mean():+.2e} "
          f"(z = {z:+.2f}), max |diff| {np.abs(d).max():.3f}, ref alpha mean {b[..., 3].mean():.3f}")
    assert lit.mean() > 0.1
    assert ok.mean() > 0.995 and abs(z) < 5.0


@pytest.mark.parametrize("kind", ["equirectangular", "fisheye_equidistant"])
def test_stored_path_panorama_of_a_slab_matches_the_reference(blender, kind):
    """A slab with a varying field seen from above through an equirectangular camera and a 180°
    dome fisheye: the stored-particle render against the exact reference within statistics."""
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-3, -3, -0.5), (3, 3, 0.5), n=(6, 6, 2), jitter=0.2)
    s = 0.5 + 0.5 * np.sin(pts[:, 0]) * np.cos(pts[:, 1])
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))}, point_data={"s": s})
    f = mesh.scalar_field("s", None)
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.1), (1, 0.7)], unit_length=0.4)
    eye = np.array([0.1, 0.2, 1.2])
    if kind == "equirectangular":
        cam = _pano(kind, eye, eye + [0.0, 1.0, 0.0], w=64)
    else:  # a dome master looking straight down
        cam = _pano(kind, eye, eye + [0.0, 0.0, -1.0], up=(0, 1, 0), w=48)
    ref = render_reference(mesh, f, tf, cam, shading="none")
    img, count = _stored_render(mesh, f, tf, cam, 0.02, 48)
    _agrees(img, ref, f"{kind} slab ({count:,} particles)", 48)


def test_stored_path_fisheye_inside_a_real_mesh_matches_the_reference(blender, real):
    """Inside bluntfin (a real tetrahedral mesh), an equisolid fisheye with Lambert shading: the
    stored-particle render against the exact reference within statistics."""
    from pbvr.addon.core.reference import render_reference

    mesh, f, tf, eye, size = _bluntfin(real, 0.6, 15)
    cam = _pano("fisheye_equisolid", eye, eye + [1.0, 0.3, 0.1], w=48, fisheye_lens=6.0,
                fisheye_fov=math.radians(220))
    light = np.array([0.3, 0.2, 0.93])
    ref = render_reference(mesh, f, tf, cam, light=light)
    img, count = _stored_render(mesh, f, tf, cam, size / 300, 32, light=light)
    _agrees(img, ref, f"bluntfin equisolid ({count:,} particles)", 32)


@pytest.mark.parametrize("kind", ["EQUIRECTANGULAR", "FISHEYE_EQUIDISTANT"])
def test_engine_renders_blenders_panoramic_camera_on_the_stored_path(scene, tmp_path, kind):
    """F12 with Blender's panoramic camera (equirectangular; a dome-master fisheye looking down):
    the stored-particle path (the automatic Path falls back to it, saying why), no warning, and the
    image against the exact reference through the same camera within statistics."""
    from conftest import save_tets

    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction
    from pbvr.addon.scene.camera import camera_from_blender

    pts, tets = box_tets((-3, -3, -0.5), (3, 3, 0.5), n=(6, 6, 2), jitter=0.2)
    s = 0.5 + 0.5 * np.sin(pts[:, 0]) * np.cos(pts[:, 1])
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": s})
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.1), (1, 0.7)], unit_length=0.4)
    api.import_volume(path, field="s", tf=tf)
    eye = [0.1, 0.2, 1.2]
    target = [0.1, 1.2, 1.2] if kind == "EQUIRECTANGULAR" else [0.1, 0.2, 0.2]
    api.set_scene_camera(scene, Camera("persp", position=eye, target=target, up=[0, 0, 1] if kind[0] == "E" else
                                       [0, 1, 0], width=48 if kind[0] == "E" else 40, height=24 if kind[0] == "E"
                                       else 40))
    d = scene.camera.data
    d.type, d.panorama_type = "PANO", kind
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level, scene.pbvr.shading = 32, 1, "NONE"
    scene.pbvr.particle_radius = 0.02
    img = api.render(scene)
    assert img.meta["path"] == "stored" and "panoramic" in img.meta["path_reason"], img.meta["path_reason"]
    assert img.meta["warnings"] == []
    cam = camera_from_blender(scene, panorama=True)
    mesh = read_mesh(str(path))
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    _agrees(img, ref, f"engine {kind.lower()}", 32)
