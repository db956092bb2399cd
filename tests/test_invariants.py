"""Exact answers a wrong renderer cannot match (issue 15 §3, §5): the same pixels under translation
and scale, the planar depth at the image corners, the colour maps against matplotlib's tables, the
rendered colour and Lambert shade of a known field, and the slab's alpha to a fraction of a percent,
on both render paths (streaming, the default, and stored particles).

Every check is either exact (float32 rounding) or a statistic against an analytic value with a
tolerance of a few standard errors small enough that a 2% error in the density fails it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, save_tets

PATHS = ["AUTO", "STORED"]  # AUTO streams these tetrahedra (asserted below)


def render(path, tf, cam, lr=16, ls=2, seed=7, shading="NONE", render_path="AUTO", field="s", radius=0.0):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = read_mesh(path)
    api.import_volume(path, field=field, tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = lr, ls, seed, shading
    s.render_path, s.particle_radius = render_path, radius
    image = api.render(scene)
    assert image.meta["path"] == ("stored" if render_path == "STORED" else "streaming")
    return image


def _tf(scale=1.0, colormap="viridis"):
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap(colormap, (0, 1), opacity_points=[(0, 0.05), (1, 0.6)],
                                          unit_length=0.5 * scale)


def _cam(scale=1.0, shift=0.0, size=32):
    from pbvr.addon.core.camera import Camera

    return Camera("persp", position=np.array([3.0, -3.6, 2.2]) * scale + shift, target=np.zeros(3) + shift,
                  up=[0, 0, 1], fov_deg=35.0, width=size, height=size)


@pytest.fixture(scope="module")
def blob(tmp_path_factory):
    """A jittered box of tets on [-1, 1]³ with the smooth field s = 0.5 + 0.25(x + y z)."""
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.3, seed=3)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    return tmp_path_factory.mktemp("blob"), pts, tets, s


_BASE: dict = {}


# -- §5: exact invariance under translation and scale ---------------------------------------------
@pytest.mark.parametrize("render_path,shift,scale", [
    ("AUTO", 1e7, 1.0), ("AUTO", 0.0, 1e-6), ("AUTO", 0.0, 1e6), ("AUTO", -3e6, 1e3),
    ("STORED", 1e7, 1.0), ("STORED", 0.0, 2.0 ** -20)])
def test_translated_and_scaled_mesh_gives_the_same_pixels(scene, blob, render_path, shift, scale):
    """Same seed, same relative geometry: the same particles hit the same subpixels, so alpha and
    the error estimate are equal bit for bit, the Lambert-shaded colour to float32 rounding of the
    gradient (a few 1e-8), and the depth scales exactly up to float32 rounding.

    The stored path rounds its automatic radius to a power of √2, so it is exact only under scales
    that keep that rounding (powers of two); at 1e-6 it draws other particles (the same image in
    expectation only, as the README says)."""
    folder, pts, tets, s = blob
    if render_path not in _BASE:
        base_path = save_tets(folder / "base.vtu", pts, tets, point_data={"s": s})
        _BASE[render_path] = render(base_path, _tf(), _cam(), shading="LAMBERT", render_path=render_path)
    base = _BASE[render_path]
    moved = save_tets(folder / "moved.vtu", pts * scale + shift, tets, point_data={"s": s})
    img = render(moved, _tf(scale), _cam(scale, shift), shading="LAMBERT", render_path=render_path)
    assert base.rgba[..., 3].mean() > 0.1 and img.meta["particles"] == base.meta["particles"]
    assert np.array_equal(img.rgba[..., 3], base.rgba[..., 3])
    assert np.array_equal(img.error[..., 3], base.error[..., 3])
    assert np.abs(img.rgba - base.rgba).max() <= 4e-7  # shading: float32 rounding of the normals
    assert np.abs(img.error - base.error).max() <= 4e-7
    hit = np.isfinite(base.depth)
    assert np.array_equal(hit, np.isfinite(img.depth))
    assert np.abs(img.depth[hit] / scale - base.depth[hit]).max() <= 4e-6 * base.depth[hit].max()


# -- §3: planar depth at the image corners ------------------------------------------------------
@pytest.mark.parametrize("render_path", PATHS)
def test_perspective_depth_is_planar_at_the_corners(scene, tmp_path, render_path):
    """A dense slab whose front face is perpendicular to the view axis at distance D, seen with a
    90° camera: the nearest hit's planar depth Z is D (plus a free path of ~1e-3) at every pixel,
    the corners included, where the radial distance is √3·D."""
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    D, thick = 1.0, 0.05
    pts, tets = box_tets((-2.0, -2.0, -thick), (2.0, 2.0, 0.0), n=(4, 4, 1))
    path = save_tets(tmp_path / "wall.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    # τ = −ln(1 − α)/u = 921 per unit length: mean free path 1.1e-3, optical depth 46 through the slab
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=0.9999, unit_length=0.01)
    cam = Camera("persp", position=[0, 0, D], target=[0, 0, 0], up=[0, 1, 0], fov_deg=90.0, width=32, height=32)
    img = render(path, tf, cam, lr=4, ls=1, render_path=render_path)
    assert np.all(img.rgba[..., 3] == 1.0)
    z = img.depth.astype(np.float64)
    assert np.all(np.isfinite(z))
    # planar depth of a point on the face: D; the nearest particle centre is behind the face by at
    # most a few free paths along the ray (P(none within 0.012 of the face) = e^-11 per ray)
    assert z.min() >= D * (1 - 1e-6) and z.max() <= D + 0.012, (z.min(), z.max())
    for corner in (z[0, 0], z[0, -1], z[-1, 0], z[-1, -1]):
        assert abs(corner - D) <= 0.012, corner  # radial: D/cos θ = 1.70 D at the corner pixels
    _, d = cam.pixel_rays()
    radial = D / np.abs(d[..., 2])
    assert radial[0, 0] > 1.6 * D


# -- §3: the colour maps against matplotlib's tables ---------------------------------------------
MPL_NAMES = {"viridis": "viridis", "plasma": "plasma", "inferno": "inferno", "magma": "magma",
             "coolwarm": "coolwarm", "grayscale": "gray", "jet": "jet", "twilight_shifted": "twilight_shifted"}


@pytest.mark.parametrize("name", sorted(MPL_NAMES))
def test_colormaps_match_matplotlib(name):
    """The knots are matplotlib's table entries (display values) made scene-linear: displayed again
    (sRGB-encoded), the TF is matplotlib's colour at every entry's centre to a quarter of an 8-bit
    step (the knots kept), within one table step of matplotlib's stepped lookup everywhere, and
    clamped to the end colours exactly."""
    import matplotlib

    from pbvr.addon.core.colormaps import KNOT_TOLERANCE_8BIT, linear_to_display
    from pbvr.addon.core.transfer_function import TransferFunction

    cm = matplotlib.colormaps[MPL_NAMES[name]]
    tf = TransferFunction.from_colormap(name, (-3.0, 5.0), opacity=0.5, unit_length=1.0)
    centres = (np.arange(cm.N) + 0.5) / cm.N
    shown = linear_to_display(tf.color(-3.0 + 8.0 * centres))
    tol = KNOT_TOLERANCE_8BIT / 255
    assert np.abs(shown - cm(centres)[:, :3]).max() <= tol + 1e-12
    assert np.abs(tf.color(-3.0 + 8.0 * centres) - cm(centres)[:, :3]).max() > 0.05  # linear is not display
    table = cm(np.arange(cm.N))[:, :3]
    step = np.abs(np.diff(table, axis=0)).max()
    x = np.linspace(0.0, 1.0, 4001)
    assert np.abs(linear_to_display(tf.color(-3.0 + 8.0 * x)) - cm(x)[:, :3]).max() <= step + tol + 1e-9
    ends = linear_to_display(tf.color(np.array([-10.0, 10.0])))
    assert np.allclose(ends, cm(np.array([0.0, 1.0]))[:, :3], atol=1e-12)  # clamped


# -- the rendered colour, shade and alpha of a known field -------------------------------------
THICK, UNIT = 0.5, 0.5  # slab thickness and unit length


def _slab(tmp_path, values):
    pts, tets = box_tets((-0.8, -0.8, 0.0), (0.8, 0.8, THICK), n=(4, 4, 2), jitter=0.25)
    return save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": values(pts)}), pts


def _ortho(size):
    from pbvr.addon.core.camera import Camera

    return Camera("ortho", position=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.0, width=size,
                  height=size)


@pytest.mark.parametrize("render_path", PATHS)
def test_slab_alpha_and_colour_to_a_fraction_of_a_percent(scene, tmp_path, render_path):
    """A slab of optical depth 1 (α = 1 − 1/e per unit length, L = u) with s = 0.3 everywhere:
    alpha = 1 − e⁻¹ within 4 standard errors of the image mean (about 0.0026, where a density 2%
    off moves it by 0.0074), per pixel calibrated, and every covered subpixel's colour is viridis(0.3)
    (a reversed map gives viridis(0.7))."""
    from pbvr.addon.core.transfer_function import TransferFunction

    path, _ = _slab(tmp_path, lambda p: np.full(len(p), 0.3))
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity=1 - math.exp(-1.0), unit_length=UNIT)
    img = render(path, tf, _ortho(64), lr=32, ls=2, seed=2, render_path=render_path)
    a, se = img.rgba[..., 3].astype(np.float64), img.error[..., 3].astype(np.float64)
    expect = 1.0 - math.exp(-THICK / UNIT)
    se_mean = math.sqrt(np.mean(se ** 2) / a.size)
    assert se_mean < 0.001
    assert abs(a.mean() - expect) < 4 * se_mean, (a.mean(), expect, se_mean)
    inside = np.mean(np.abs(a - expect) <= 2 * se)
    assert 0.88 < inside < 0.995, inside
    # premultiplied colour = c(0.3)·alpha in every pixel (all hits have the same colour)
    c = tf.color(np.array([0.3]))[0]
    assert np.abs(c - tf.color(np.array([0.7]))[0]).max() > 0.3
    assert np.abs(img.rgba[..., :3] - a[..., None] * c).max() < 2e-5


@pytest.mark.parametrize("render_path", PATHS)
def test_lambert_shade_of_a_constant_gradient(scene, tmp_path, render_path):
    """s = 0.5 + 0.2(x sin φ + z cos φ) with a constant colour and opacity: every particle's normal
    is ±(sin φ, 0, cos φ), the headlight is l = (0, 0, 1), so every hit is shaded
    0.25 + 0.75|cos φ| = 0.625 at φ = 60° (the model's ambient term 0.25; 0.70 with 0.40, 0.55 with
    0.10) and R/A = 0.8·0.625 exactly, in the mean and in every pixel; the same particles unshaded
    give 0.8, so the shaded image is 0.625 times the unshaded one, pixel by pixel."""
    from pbvr.addon.core.transfer_function import TransferFunction

    phi = math.radians(60.0)
    path, _ = _slab(tmp_path, lambda p: 0.5 + 0.2 * (p[:, 0] * math.sin(phi) + p[:, 2] * math.cos(phi)))
    rgb = np.array([0.8, 0.6, 0.4])
    tf = TransferFunction([0.0, 1.0], np.array([rgb, rgb]), [0.0, 1.0], [0.4, 0.4], unit_length=UNIT)
    img = render(path, tf, _ortho(32), lr=8, ls=1, shading="LAMBERT", render_path=render_path)
    shade = 0.25 + 0.75 * abs(math.cos(phi))
    a = img.rgba[..., 3].astype(np.float64)
    assert a.mean() > 0.2
    for ch in range(3):
        assert np.abs(img.rgba[..., ch] - rgb[ch] * shade * a).max() < 2e-5, ch
    # and without shading the same particles give the unshaded colour
    plain = render(path, tf, _ortho(32), lr=8, ls=1, shading="NONE", render_path=render_path)
    assert np.abs(plain.rgba[..., 0] - rgb[0] * plain.rgba[..., 3]).max() < 2e-5
    # the shaded image is the unshaded one times the shade factor: an ambient term 0.05 off would
    # move the ratio by 0.05·(1 − cos φ) = 0.025, 250 times the tolerance (and every pixel above by
    # 0.8·0.025·A, a thousand times its tolerance)
    hit = plain.rgba[..., 3] > 0.05
    assert np.array_equal(plain.rgba[..., 3], img.rgba[..., 3])  # the same particles
    ratio = img.rgba[..., :3][hit] / plain.rgba[..., :3][hit].astype(np.float64)
    assert np.abs(ratio - shade).max() < 1e-4
