"""The same camera as Cycles: sensor fit, lens shift, pixel aspect and the clipping range on every
path. The core camera's window against Blender's own projection matrix; a shifted reference against
a crop of a wider one (exact); the streaming, stored and CPU paths against the exact reference with
a shifted, non-square-pixel camera; the clipping range against the analytic slab and the reference;
the eye close to an opaque multicoloured volume and to a surface (nearest colour and Z)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from conftest import box_tets, save_tets
from test_hard_cases import assert_agrees, pbvr_render, reference, small_radius


def _cam(kind="persp", **kw):
    from pbvr.addon.core.camera import Camera

    base = dict(position=[2.6, -3.4, 1.9], target=[0.1, 0.0, -0.1], up=[0, 0, 1], fov_deg=38.0, ortho_scale=3.0,
                width=24, height=18)
    base.update(kw)
    return Camera(kind, **base)


# -- the window itself ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["persp", "ortho"])
def test_projection_maps_the_pixel_rays_to_the_pixel_centres_and_back(kind):
    """The off-axis projection matrix sends every pixel ray to its pixel centre, and the viewport's
    reading of a (view, projection) pair gives back the window and the clipping range."""
    from pbvr.addon.core.camera import from_view_projection

    cam = _cam(kind, shift_x=0.17, shift_y=-0.08, pixel_aspect=1.6, clip_start=0.7, clip_end=9.0)
    P, V = cam.projection_matrix(cam.clip_start, cam.clip_end), cam.view_matrix()
    o, d = cam.pixel_rays()
    x = o + 2.5 * d
    q = np.einsum("ij,hwj->hwi", P @ V, np.concatenate([x, np.ones(x.shape[:2] + (1,))], axis=-1))
    ndc = q[..., :2] / q[..., 3:]
    col = (ndc[..., 0] + 1.0) / 2.0 * cam.width - 0.5
    row = (1.0 - ndc[..., 1]) / 2.0 * cam.height - 0.5
    np.testing.assert_allclose(col, np.broadcast_to(np.arange(cam.width), col.shape), atol=1e-9)
    np.testing.assert_allclose(row, np.broadcast_to(np.arange(cam.height)[:, None], row.shape), atol=1e-9)
    back = from_view_projection(V, P, cam.width, cam.height)
    np.testing.assert_allclose(back.window, cam.window, rtol=1e-9)
    np.testing.assert_allclose([back.clip_start, back.clip_end], [0.7, 9.0], rtol=1e-9)


@pytest.mark.parametrize("kind", ["persp", "ortho"])
def test_a_shifted_reference_is_a_crop_of_a_wider_one(kind):
    """A shift of exactly 2 pixels right and 1 up: the reference's rays are those of columns 4.. and
    rows 0..h−1 of a centred camera 4 pixels wider and 2 taller (the same pixel size)."""
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3), jitter=0.2, seed=4)
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": 0.5 + 0.3 * pts[:, 0] - 0.2 * pts[:, 2]})
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.1), (1, 0.7)], unit_length=0.6)
    w, h = 20, 14
    shifted = _cam(kind, width=w, height=h, shift_x=2.0 / w, shift_y=1.3 / w, pixel_aspect=1.3)  # one pixel up
    hx = shifted.half_extent[0]
    wide = _cam(kind, width=w + 4, height=h + 2, pixel_aspect=1.3, fov_deg=math.degrees(2 * math.atan(hx * (w + 4) / w)),
                ortho_scale=shifted.ortho_scale * (w + 4) / w)
    a = render_reference(mesh, mesh.scalar_field("s"), tf, shifted, shading="none")
    b = render_reference(mesh, mesh.scalar_field("s"), tf, wide, shading="none")
    assert a.rgba[..., 3].mean() > 0.2
    np.testing.assert_allclose(a.rgba, b.rgba[0:h, 4:4 + w], atol=1e-6)
    np.testing.assert_allclose(a.depth, b.depth[0:h, 4:4 + w], rtol=1e-6)


def test_blender_view_plane_is_the_camera_matrix_blender_computes(scene):
    """Sensor fit (auto, horizontal, vertical), lens shift and pixel aspect read from a Blender camera
    give the projection Blender itself computes for it (``calc_matrix_camera``, the view plane
    Cycles reads), perspective and orthographic."""
    import bpy

    from pbvr.addon.scene import camera as scene_camera

    data = bpy.data.cameras.new("c")
    obj = bpy.data.objects.new("c", data)
    scene.collection.objects.link(obj)
    scene.camera = obj
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 96, 64, 100
    dg = bpy.context.evaluated_depsgraph_get()
    checked = 0
    for kind in ("PERSP", "ORTHO"):
        for fit in ("AUTO", "HORIZONTAL", "VERTICAL"):
            for (ax, ay), (w, h) in (((1.0, 1.0), (96, 64)), ((1.0, 1.7), (96, 64)), ((2.0, 1.0), (64, 96))):
                data.type, data.sensor_fit, data.lens, data.ortho_scale = kind, fit, 42.0, 3.3
                data.sensor_width, data.sensor_height = 36.0, 20.0
                data.shift_x, data.shift_y = 0.21, -0.13
                r.pixel_aspect_x, r.pixel_aspect_y = ax, ay
                r.resolution_x, r.resolution_y = w, h
                dg.update()
                cam = scene_camera.camera_from_blender(scene, depsgraph=dg)
                want = np.array(obj.calc_matrix_camera(dg, x=w, y=h, scale_x=ax, scale_y=ay))
                got = cam.projection_matrix(data.clip_start, data.clip_end)
                np.testing.assert_allclose(got[:2, :4], want[:2, :4], rtol=1e-5, atol=1e-6, err_msg=f"{kind} {fit}")
                checked += 1
    assert checked == 18


# -- every path against the reference, with a shifted camera with non-square pixels ---------------------
@pytest.fixture(scope="module")
def box(tmp_path_factory):
    """A jittered box of tets on [-1, 1]³ with a smooth field."""
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.3, seed=3)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    return save_tets(tmp_path_factory.mktemp("box") / "box.vtu", pts, tets, point_data={"s": s})


def _tf(unit=0.5):
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=unit)


SHIFTED = dict(position=[3.0, -3.6, 2.2], target=[0.4, 0.3, 0.5], fov_deg=40.0, width=24, height=16,
               shift_x=-0.18, shift_y=0.12, pixel_aspect=1.5)


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_shifted_camera_with_non_square_pixels_matches_the_reference(scene, box, path_kind):
    """Through Blender (lens shift and pixel aspect on the scene camera) on both paths."""
    cam = _cam("persp", **SHIFTED)
    tf = _tf()
    img = _render_path(box, tf, cam, path_kind)
    assert img.meta["path"] == path_kind.lower() and img.meta["warnings"] == []
    ref = reference(box, "s", tf, cam)
    assert ref.rgba[..., 3].mean() > 0.05
    assert_agrees(img, ref)


def _render_path(path, tf, cam, path_kind, lr=64, radius=None, **kw):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = read_mesh(path)
    api.import_volume(path, field="s", tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    for add in kw.get("extra", ()):
        add(scene, mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading, s.render_path = lr, 2, 1, "NONE", path_kind
    s.particle_radius = small_radius(cam) if radius is None else radius
    return api.render(scene)


@pytest.mark.xdist_group("cpu-engine")  # with the CPU engine's other tests: one compile
def test_cpu_engine_with_a_shifted_camera_matches_the_reference():
    from pbvr.addon.core.reference import render_reference
    from test_cpu_engine import Draw, _engine, _tet_scene
    from test_streaming import _reference_check

    mesh, tf, vol = _tet_scene()
    cam = _cam("persp", position=[0.5, -1.6, 0.4], target=[0.1, 0.2, 0.0], fov_deg=55, width=36, height=24,
               shift_x=0.15, shift_y=-0.1, pixel_aspect=1.4)
    e = _engine([Draw(vol, cam.view_matrix(mesh.center))], cam, ls=1, seed=5)
    image, _ = e.render(96)
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    assert ref.rgba[..., 3].mean() > 0.05
    _reference_check(image, ref)


def test_streaming_with_a_shifted_orthographic_camera_matches_the_reference(blender):
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core.reference import render_reference
    from test_streaming import _mesh, _reference_check, _renderer
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=7, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    cam = _cam("ortho", position=[3, -2, 1.5], target=[0, 0, 0], ortho_scale=2.2, width=36, height=24,
               shift_x=0.12, shift_y=0.08, pixel_aspect=0.8)
    image = gpu_context.run(lambda: _renderer(mesh, tf, cam, ls=1, seed=5)[0].render(96)[0])
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    assert ref.rgba[..., 3].mean() > 0.05
    _reference_check(image, ref)


# -- the clipping range ------------------------------------------------------------------------------------
def test_reference_clipping_range_cuts_a_slab_analytically():
    """A homogeneous slab y ∈ [−1, 1] seen along +y, clip_start and clip_end inside it: every ray
    sees the chord between the two clip planes, 1 − (1 − α)^(L/u) with L = (end − start)/cos θ."""
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-3, -1, -3), (3, 1, 3), n=(2, 2, 2))
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": np.full(len(pts), 0.5)})
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity=0.3, unit_length=0.5)
    for kind in ("persp", "ortho"):
        cam = _cam(kind, position=[0.0, -2.0, 0.0], target=[0, 0, 0], fov_deg=50, ortho_scale=2.0, width=12, height=10,
                   shift_x=0.1, clip_start=1.3, clip_end=2.5)
        img = render_reference(mesh, mesh.scalar_field("s"), tf, cam, shading="none")
        _, d = cam.pixel_rays()
        L = (2.5 - 1.3) / np.abs(d @ cam.forward)
        np.testing.assert_allclose(img.rgba[..., 3], 1.0 - 0.7 ** (L / 0.5), rtol=1e-6)
        np.testing.assert_allclose(img.depth, 1.3, rtol=1e-6)


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_clipping_range_matches_the_reference(scene, box, path_kind):
    """The camera's clip_start inside the box and clip_end before its back: both paths cut the
    volume as the reference does (the clipping range's planes are two clip half-spaces)."""
    cam = _cam("persp", position=[2.2, -2.6, 1.6], target=[0, 0, 0], fov_deg=55, width=24, height=20,
               clip_start=3.2, clip_end=3.9)
    tf = _tf()
    img = _render_path(box, tf, cam, path_kind)
    assert img.meta["clip_planes"] == 2, img.meta.get("clip_planes")
    ref = reference(box, "s", tf, cam)
    full = reference(box, "s", tf, dataclasses.replace(cam, clip_start=0.0, clip_end=math.inf))
    assert ref.rgba[..., 3].mean() < 0.75 * full.rgba[..., 3].mean()  # the clipping takes a real part
    assert_agrees(img, ref)


# -- the near plane: the eye close to an opaque volume and to a surface ---------------------------------
NEAR_EYE = np.array([0.0, -1.03, 0.0])  # 0.03 in front of the slab's face y = −1, 0.02 from the near quad


def _quad(x0, x1, z0, z1, y):
    return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]]), np.array([[0, 1, 2], [0, 2, 3]])


NEAR_QUADS = [(_quad(-1.0, -0.004, -1.0, 1.0, -1.01), (0.9, 0.1, 0.1)),  # the left third of the view, depth 0.02
              (_quad(-6.0, 6.0, -6.0, 6.0, 2.0), (0.5, 0.5, 0.5))]  # far behind (depth 3.03): sets the far plane


@pytest.fixture(scope="module")
def opaque_slab(tmp_path_factory):
    """An opaque slab y ∈ [−1, −0.98], just wider than the view, whose colour changes across the
    patch the eye sees and with depth."""
    pts, tets = box_tets((-0.05, -1, -0.035), (0.05, -0.98, 0.035), n=(3, 1, 3))
    s = 0.5 + 10.0 * pts[:, 0] + 6.0 * pts[:, 2] + 20.0 * (pts[:, 1] + 1.0)
    return save_tets(tmp_path_factory.mktemp("slab") / "slab.vtu", pts, tets, point_data={"s": s})


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_eye_close_to_an_opaque_volume_and_a_surface_sees_the_nearest_colour_and_depth(scene, opaque_slab, path_kind):
    """Nothing between the eye and the scene is lost to a near plane: the surface 0.02 from the eye
    and the opaque volume 0.03 from it (far plane about 3 away) give the reference's colour, within
    statistics, and its depth to a fraction of the volume's first particle spacing, on both paths."""
    import bpy

    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("turbo", (0, 1), opacity=0.99, unit_length=0.004)
    cam = _cam("persp", position=NEAR_EYE, target=NEAR_EYE + [0.0, 1.0, 0.0], fov_deg=70.0, width=24, height=16)
    mesh = read_mesh(opaque_slab)
    surfaces = [{"vertices": v, "triangles": t, "colors": np.tile([*col, 1.0], (4, 1))} for (v, t), col in NEAR_QUADS]
    ls = 2
    ref = render_reference(mesh, mesh.scalar_field("s"), tf, cam.with_size(cam.width * ls, cam.height * ls),
                           surfaces=surfaces, shading="none")

    def add_quads(scene, c):
        for k, ((v, t), col) in enumerate(NEAR_QUADS):
            me = bpy.data.meshes.new(f"q{k}")
            me.from_pydata((v - c).tolist(), [], [(0, 1, 2, 3)])
            obj = bpy.data.objects.new(f"q{k}", me)
            obj["pbvr_color"], obj["pbvr_opacity"] = list(col), 1.0
            scene.collection.objects.link(obj)

    # a radius of half a subpixel at the slab's face (the finite-radius blur of the turbo colours
    # then stays within the statistics)
    img = _render_path(opaque_slab, tf, cam, path_kind, radius=0.0005, extra=[add_quads])
    assert img.meta["surfaces"] == 2 and img.meta["path"] == path_kind.lower()
    blocks = ref.depth.reshape(cam.height, ls, cam.width, ls)
    on_quad = np.all(np.abs(blocks - 0.02) < 1e-6, axis=(1, 3))  # every subpixel on the quad
    on_vol = np.all((blocks > 0.0299) & (blocks < 0.0301), axis=(1, 3))  # every subpixel on the volume
    assert 0.2 < on_quad.mean() < 0.5 and 0.4 < on_vol.mean() < 0.8
    from pbvr.addon.core.accumulation import box_filter

    ref.rgba = box_filter(ref.rgba, ls)
    assert np.ptp(ref.rgba[on_vol, 0]) > 0.3 and np.ptp(ref.rgba[on_vol, 1]) > 0.1  # multicoloured
    np.testing.assert_allclose(img.rgba[on_quad], np.broadcast_to([0.9, 0.1, 0.1, 1.0], img.rgba[on_quad].shape),
                               atol=1e-5)
    np.testing.assert_allclose(img.depth[on_quad], 0.02, rtol=1e-4)
    d = img.depth[on_vol]
    assert np.all((d >= 0.0299) & (d < 0.0312)), (d.min(), d.max())
    assert_agrees(img, ref)


# -- against Cycles: the silhouette and Z of a box ------------------------------------------------------
def _cycles_alpha_depth(scene):
    """Cycles (CPU) of the scene: alpha (coverage, box filter) and the Depth pass, rows top-down."""
    import os
    import tempfile

    import bpy
    import OpenEXR

    r = scene.render
    r.engine = "CYCLES"
    c = scene.cycles
    c.device, c.samples, c.use_adaptive_sampling, c.use_denoising = "CPU", 64, False, False
    c.pixel_filter_type = "BOX"
    c.max_bounces = 0
    r.film_transparent = True
    scene.view_layers[0].use_pass_z = True
    with tempfile.TemporaryDirectory() as tmp:
        if hasattr(r.image_settings, "media_type"):  # Blender 5: multilayer is a media type
            r.image_settings.media_type = "MULTI_LAYER_IMAGE"
        r.image_settings.file_format, r.image_settings.color_depth = "OPEN_EXR_MULTILAYER", "32"
        r.filepath = os.path.join(tmp, "c.exr")
        bpy.ops.render.render(write_still=True)
        ch = {}
        with OpenEXR.File(r.filepath, separate_channels=True) as f:
            for part in f.parts:
                ch.update({k: np.array(v.pixels) for k, v in part.channels.items()})
    return ch["ViewLayer.Combined.A"].astype(np.float64), ch["ViewLayer.Depth.Z"].astype(np.float64)


def _profile(alpha, axis):
    """Per row (axis 1) or column (axis 0): the covered length Σα and the coverage centre Σjα/Σα
    (for a convex silhouette the line enters it at c − n/2 and leaves at c + n/2, in pixels)."""
    j = np.arange(alpha.shape[axis], dtype=np.float64)
    n = alpha.sum(axis=axis)
    c = (alpha * (j[None, :] if axis == 1 else j[:, None])).sum(axis=axis) / np.maximum(n, 1e-12)
    return n, c


def test_opaque_box_silhouette_and_depth_match_cycles_with_a_shifted_vertical_fit_camera(scene, tmp_path):
    """An opaque box volume and its own box mesh (the volume object) in the same place, a camera
    with lens shift, a non-square image and vertical sensor fit: PBVR's silhouette (each row's and
    column's covered length and centre) and Z match Cycles' render of the mesh within half a pixel."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import camera as scene_camera
    from pbvr.addon.core.transfer_function import TransferFunction

    lo, hi = np.array([-0.5, -0.4, -0.3]), np.array([0.6, 0.5, 0.4])
    pts, tets = box_tets(lo, hi, n=(6, 5, 4))
    path = save_tets(tmp_path / "box.vtu", pts, tets, point_data={"s": 0.3 + 0.5 * (pts[:, 0] - lo[0])})
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity=0.99, unit_length=0.02)
    obj_vol = api.import_volume(path, field="s", tf=tf, unit_length=0.02, recenter=False)
    data = bpy.data.cameras.new("cam")
    cam_obj = bpy.data.objects.new("cam", data)
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    look = _cam("persp", position=[2.4, -3.1, 1.7], target=[0.25, 0.1, -0.05], width=64, height=40)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = look.right, look.true_up, -look.forward, look.position
    from mathutils import Matrix

    cam_obj.matrix_world = Matrix(m.tolist())
    data.sensor_fit, data.sensor_height, data.lens = "VERTICAL", 24.0, 60.0
    data.shift_x, data.shift_y = -0.09, 0.07
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 64, 40, 100
    st = scene.pbvr
    st.repetition_level, st.subpixel_level, st.seed, st.shading, st.render_path = 16, 2, 3, "NONE", "STREAMING"
    cam = scene_camera.camera_from_blender(scene)
    assert cam.shift_x != 0 and cam.fov_deg > 0
    img = api.render(scene)
    assert img.meta["warnings"] == []
    a_p, z_p = img.rgba[..., 3].astype(np.float64), img.depth.astype(np.float64)
    # Cycles: the same box as a mesh (the volume object, a PBVR box, is not drawn by Cycles)
    me = bpy.data.meshes.new("box")
    corners = [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    me.from_pydata(corners, [], [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    scene.collection.objects.link(bpy.data.objects.new("box", me))
    obj_vol.hide_render = True
    a_c, z_c = _cycles_alpha_depth(scene)
    a_c, z_c = a_c.reshape(40, 64), z_c.reshape(40, 64)
    assert 0.15 < a_c.mean() < 0.6 and a_c[:, 0].max() == 0 and a_c[0].max() == 0  # inside the frame
    for axis in (0, 1):
        n_p, c_p = _profile(a_p, axis)
        n_c, c_c = _profile(a_c, axis)
        # the lines that cross the silhouette, less two at each end (where an edge runs along the
        # line rather than across it, and the profile no longer measures where it crosses)
        lines = np.nonzero(n_c > 0)[0]
        full = np.zeros_like(n_c, dtype=bool)
        full[lines[2]:lines[-1] - 1] = True
        assert full.sum() > 20 and np.all(n_p[~full & (n_c == 0)] == 0)
        # the two edge crossings of each line, c ∓ n/2, each within half a pixel of Cycles'
        for sign in (-1.0, 1.0):
            e = np.abs((c_p + sign * n_p / 2) - (c_c + sign * n_c / 2))[full]
            print(f"silhouette vs Cycles: {'columns' if axis == 0 else 'rows'}, {'entry' if sign < 0 else 'exit'} "
                  f"crossing within {e.max():.3f} px")
            assert e.max() <= 0.5, (axis, sign, e.max())
    inner = (a_c == 1.0) & (a_p > 0.999)
    inner[1:-1, 1:-1] &= (a_c[:-2, 1:-1] == 1) & (a_c[2:, 1:-1] == 1) & (a_c[1:-1, :-2] == 1) & (a_c[1:-1, 2:] == 1)
    # half a pixel's change of Cycles' depth towards any neighbour (a ridge of the box included),
    # and the opaque volume's mean penetration 1/τ, as the nearest hit lies inside the volume
    zp = np.pad(z_c, 1, mode="edge")
    step = np.max([np.abs(zp[1 + dy:41 + dy, 1 + dx:65 + dx] - z_c) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    tol = 0.5 * step + tf.unit_length / -math.log(1.0 - 0.99)
    assert inner.sum() > 200
    bad = np.abs(z_p - z_c)[inner] - tol[inner]
    print(f"Z vs Cycles on {inner.sum()} inner pixels: max |dZ| {np.abs(z_p - z_c)[inner].max():.4f}, "
          f"max |dZ|/tolerance {(np.abs(z_p - z_c)[inner] / tol[inner]).max():.2f}")
    assert bad.max() <= 0.0, (bad.max(), np.abs(z_p - z_c)[inner].max())


@pytest.mark.parametrize("kind", ["persp", "ortho"])
def test_viewport_region_of_a_shifted_camera_gives_its_window_and_clipping_back(kind):
    """A camera view with lens shift and non-square pixels: the region's matrices (as Blender's
    RegionView3D holds them) give back the off-axis window and the clipping range, so the viewport
    draws what the render draws."""
    from types import SimpleNamespace

    from pbvr.addon.render import viewport

    cam = _cam(kind, shift_x=-0.21, shift_y=0.13, pixel_aspect=1.25, clip_start=0.3, clip_end=12.0)
    region = SimpleNamespace(view_matrix=cam.view_matrix(), window_matrix=cam.projection_matrix(0.3, 12.0))
    got = viewport.region_camera(region, cam.width, cam.height)
    assert got.type == kind
    np.testing.assert_allclose(got.projection_matrix(0.5, 9.0), cam.projection_matrix(0.5, 9.0), atol=1e-12)
    np.testing.assert_allclose(got.window, cam.window, rtol=1e-12)
    np.testing.assert_allclose([got.clip_start, got.clip_end], [0.3, 12.0], rtol=1e-9)
