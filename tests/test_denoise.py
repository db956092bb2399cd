"""The denoiser's passes and --denoise (issue 13 §2): Denoising Albedo is the first hit's unshaded TF
colour, Denoising Normal its gradient direction facing the eye in Cycles' camera space, both averaged
over the repetitions like Combined (so ∝ P(hit)); the compositor's Denoise node lowers the error of a
smooth scene at low M, and the raw Combined stays as it was. Images of 32²–64², a few seconds."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, run_cli, save_tets

ALPHA, UNIT, L = 0.3, 0.25, 0.5  # a slab: thickness L along the view, opacity α per unit length
PATHS = ("STREAMING", "STORED")


def _slab(tmp_path, s, name="slab.vtu"):
    pts, tets = box_tets((-0.8, -0.8, -L / 2), (0.8, 0.8, L / 2), n=(4, 4, 2))
    return save_tets(tmp_path / name, pts, tets, point_data={"s": s(pts)})


def _ortho(api, scene, w=32):
    from pbvr.addon.core.camera import Camera

    cam = Camera("ortho", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.0, width=w, height=w)
    api.set_scene_camera(scene, cam)


def _linear_field_volume(scene, tmp_path, cam=None):
    """s = g·x (g points away from the eye: the normal pass flips it) in a volume rotated and
    stretched by its object matrix M, seen by ``cam`` (None: :func:`_ortho`'s): the object and the normal pass's
    direction, M⁻ᵀg turned towards the eye at +z, in Cycles' camera space ((x, y, z) → (x, y, −z))."""
    from mathutils import Matrix

    from pbvr.addon import api
    from pbvr.addon.core.transfer_function import TransferFunction

    g = np.array([0.3, -0.2, -0.6])
    tf = TransferFunction.from_colormap("grayscale", (-2, 2), opacity=ALPHA, unit_length=UNIT)
    obj = api.import_volume(_slab(tmp_path, lambda p: p @ g), field="s", tf=tf, unit_length=UNIT)
    m = Matrix.Rotation(0.5, 4, "Z") @ Matrix.Rotation(0.3, 4, "X") @ Matrix.Diagonal((1.4, 0.8, 1.0, 1.0))
    obj.matrix_world = Matrix.Translation(obj.matrix_world.translation) @ m
    if cam is None:
        _ortho(api, scene)
    else:
        api.set_scene_camera(scene, cam)
    m3 = np.array(m, dtype=np.float64)[:3, :3]
    n = np.linalg.solve(m3.T, g)
    n /= np.linalg.norm(n)
    n = -n if n[2] < 0 else n  # towards the eye at +z
    return obj, np.array([n[0], n[1], -n[2]])


def _assert_normal_and_albedo(img, want) -> None:
    """The passes of :func:`_linear_field_volume`'s render: the normal over the hit fraction is
    ``want``; Lambert shading darkens Combined below the albedo (grayscale: every colour channel
    alike)."""
    a = img.rgba[..., 3]
    hit = a > 0
    assert hit.mean() > 0.5
    got = img.features["normal"][..., :3][hit] / a[hit][:, None]
    np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), atol=2e-3)
    alb = img.features["albedo"][..., :3][hit]
    assert np.all(img.rgba[..., :3][hit] <= alb + 1e-6)
    assert (img.rgba[..., 0][hit].sum() / alb[:, 0].sum()) < 0.99


@pytest.mark.parametrize("path", PATHS)
def test_albedo_of_a_constant_slab(scene, tmp_path, path):
    """A slab of constant s: per pixel the albedo is c(s) times the hit fraction, which is Combined's
    alpha (particles are opaque); its image mean is c(s)·(1 − (1 − α)^(L/u)) within the noise; it is
    unshaded, while Combined carries the Lambert shade of the scene's light (ambient where there is no
    gradient: here shade 1, so Combined equals it); the passes are off by default."""
    from pbvr.addon import api
    from pbvr.addon.scene import compat
    from pbvr.addon.core.transfer_function import TransferFunction

    s0 = 0.7
    tf = TransferFunction.from_colormap("viridis", (0, 2), opacity=ALPHA, unit_length=UNIT)
    api.import_volume(_slab(tmp_path, lambda p: np.full(len(p), s0)), field="s", tf=tf, unit_length=UNIT)
    _ortho(api, scene)
    st = scene.pbvr
    st.repetition_level, st.render_path = 8, path
    assert api.render(scene).features is None  # off unless asked for
    st.denoise = True
    ng = compat.compositor(scene)  # the setting's compositor: the passes into a Denoise node
    dn = [n for n in ng.nodes if n.bl_idname == "CompositorNodeDenoise"][0]
    assert compat.compositor_owner(ng) == "PBVR Denoise" and scene.render.use_compositing
    assert {lk.from_socket.name for lk in ng.links if lk.to_node == dn} == {"Image", "Denoising Albedo",
                                                                             "Denoising Normal"}
    img = api.render(scene)
    assert img.meta["path"] == path.lower()
    c = tf.color(np.array([s0]))[0]
    alb, a = img.features["albedo"], img.rgba[..., 3]
    np.testing.assert_allclose(alb[..., :3], c * a[..., None], atol=2e-6)
    np.testing.assert_array_equal(alb[..., 3], a)
    exact = 1 - (1 - ALPHA) ** (L / UNIT)
    se = a.std() / math.sqrt(a.size)  # pixels are independent here (one subpixel grid per pixel)
    assert abs(a.mean() - exact) < 4 * se + 2e-3
    np.testing.assert_allclose(alb[..., :3].mean(axis=(0, 1)), c * exact, atol=4 * se * c.max() + 2e-3)
    # no gradient: the normal is the view direction, (0, 0, -1) in Cycles' camera space, times P(hit)
    nor = img.features["normal"]
    np.testing.assert_allclose(nor[..., :3], np.array([0, 0, -1.0]) * a[..., None], atol=2e-6)
    st.denoise = False
    assert compat.compositor(scene) is None


@pytest.mark.parametrize("path", PATHS)
def test_normal_of_a_linear_field(scene, tmp_path, path):
    """s = g·x in a volume rotated and stretched by its object matrix M: the world gradient is
    M⁻ᵀ g; the normal pass divided by the hit fraction is that direction, turned towards the eye,
    in Cycles' camera space (the ortho camera looks down −z: (x, y, z) → (x, y, −z)); the albedo is
    the TF colour of the first hit, not Combined's shaded one."""
    from pbvr.addon import api

    obj, want = _linear_field_volume(scene, tmp_path)
    st = scene.pbvr
    st.repetition_level, st.render_path, st.denoise = 4, path, True
    _assert_normal_and_albedo(api.render(scene), want)


@pytest.mark.parametrize("path", PATHS)
def test_passes_with_an_opaque_surface_in_front(scene, tmp_path, path):
    """An opaque boundary surface in front of the volume (the kernels' surface branch): where it is
    hit, the albedo is the surface's colour (Combined's where it faces the headlight) and the normal
    faces the camera, (0, 0, −1) in Cycles' camera space."""
    from pbvr.addon import api
    from pbvr.addon.scene import surfaces
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("viridis", (-1, 1), opacity=0.05, unit_length=UNIT)
    vol = api.import_volume(_slab(tmp_path, lambda p: p[:, 0]), field="s", tf=tf, unit_length=UNIT)
    surfaces.boundary_surface_object(vol, opacity=1.0)
    _ortho(api, scene)
    st = scene.pbvr
    st.repetition_level, st.render_path, st.denoise = 2, path, True
    img = api.render(scene)
    assert img.meta["path"] == path.lower() and img.meta["surfaces"] == 1
    hit = img.rgba[..., 3] == 1.0
    assert hit.mean() > 0.9
    # the stored path's albedo is the surface's unshaded colour: at least Combined's shaded one
    assert np.all(img.features["albedo"][..., :3][hit] >= img.rgba[..., :3][hit] - 1e-6)
    # in the middle of the front face (|x|, |y| < 0.25, away from its edges' smoothed normals) the
    # face looks straight at the headlight: shade 1
    hit[:8], hit[24:], hit[:, :8], hit[:, 24:] = False, False, False, False
    assert hit.sum() == 256
    np.testing.assert_allclose(img.features["albedo"][..., :3][hit], img.rgba[..., :3][hit], atol=2e-6)
    np.testing.assert_allclose(img.features["normal"][hit], np.broadcast_to([0, 0, -1.0, 1.0], (hit.sum(), 4)),
                               atol=1e-6)


def _blob(tmp_path):
    """A smooth scene: a Gaussian bump of s on a 6×6×4 box of tetrahedra."""
    pts, tets = box_tets((-1, -1, -0.5), (1, 1, 0.5), n=(6, 6, 4), jitter=0.2, seed=3)
    s = np.exp(-1.5 * (pts[:, 0] ** 2 + pts[:, 1] ** 2)) + 0.2 * pts[:, 2]
    return save_tets(tmp_path / "blob.vtu", pts, tets, point_data={"s": s})


def test_cli_denoise_lowers_the_error_and_keeps_the_raw_image(tmp_path):
    """--denoise at M = Lr·Ls² = 8 on a smooth scene: the RGB RMSE against the exact reference falls
    to under 0.6 of the raw render's (measured 0.34 here), alpha's to under 0.5 (0.25); the raw.*
    channels, Z and the error channels equal a render without --denoise bit for bit; the passes are
    written beside them."""
    from pbvr.addon.core import exr

    vtu = _blob(tmp_path)
    common = [vtu, "--size", "64", "64", "--opacity", "0.5", "-q"]
    rc, _, err = run_cli("reference", *common, "--out", tmp_path / "ref.exr")
    assert rc == 0, err
    rc, _, err = run_cli("render", *common, "--lr", "2", "--ls", "2", "--out", tmp_path / "raw.exr")
    assert rc == 0, err
    rc, out, err = run_cli("render", *common, "--lr", "2", "--ls", "2", "--denoise", "--out", tmp_path / "den.exr",
                           "--png", tmp_path / "den.png")
    assert rc == 0, err
    assert '"denoised": true' in out
    ref, _ = exr.read_exr(str(tmp_path / "ref.exr"))
    raw, _ = exr.read_exr(str(tmp_path / "raw.exr"))
    den, hdr = exr.read_exr(str(tmp_path / "den.exr"))
    for c in "RGBA":
        np.testing.assert_array_equal(den[f"raw.{c}"], raw[c])
        np.testing.assert_array_equal(den[f"error.{c}"], raw[f"error.{c}"])
    np.testing.assert_array_equal(den["Z"], raw["Z"])
    assert {"albedo.R", "albedo.G", "albedo.B", "normal.X", "normal.Y", "normal.Z"} <= set(den)

    def rmse(ch):
        return math.sqrt(np.mean([(ch[c].astype(np.float64) - ref[c]) ** 2 for c in "RGB"]))

    ratio = rmse(den) / rmse(raw)
    print(f"raw RMSE {rmse(raw):.5f}, denoised {rmse(den):.5f}, ratio {ratio:.3f}")
    assert rmse(raw) > 0.01  # low M: the raw render is visibly noisy
    assert ratio < 0.6
    # alpha, denoised alone by a second node: its RMSE falls too (measured 0.078 -> 0.019)
    ra = [math.sqrt(np.mean((x["A"].astype(np.float64) - ref["A"]) ** 2)) for x in (raw, den)]
    assert ra[1] < 0.5 * ra[0], ra
    assert (tmp_path / "den.png").stat().st_size > 0


def test_cli_denoise_refuses_parts(tmp_path):
    vtu = _blob(tmp_path)
    rc, _, err = run_cli("render", vtu, "--size", "8", "8", "--denoise", "--repetitions", "2",
                         "--out", tmp_path / "x.exr")
    assert rc == 2 and "--denoise cannot be used with a part" in err
    rc, _, err = run_cli("render", vtu, "--size", "8", "8", "--denoise", "--dask", "local:1", "--out", tmp_path / "x.exr")
    assert rc == 2 and "--denoise cannot be used with --dask" in err
    import pyvista as pv

    vtm = tmp_path / "one.vtm"
    pv.MultiBlock({"a": pv.read(str(vtu))}).save(str(vtm))
    rc, _, err = run_cli("render", vtm, "--pieces", "--size", "8", "8", "--denoise", "--out", tmp_path / "x.exr")
    assert rc == 2 and "--denoise cannot be used with a partitioned file" in err
