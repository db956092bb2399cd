"""Clip planes and clip boxes (issue 11 §5): the volume cut exactly, on both render paths and in the
exact reference, from Blender objects and from the command line.

The slab cases have an analytic answer: a constant opacity α per unit length u seen along a chord of
length L transmits (1 − α)^(L/u), so the pixel's alpha is 1 − (1 − α)^(L/u) with L the chord of the
clipped slab. The reference must give it to 1e-4; PBVR within its own statistics (assert_agrees of
tests/test_hard_cases.py: the mean within 4 standard errors, 85–99.5 % of the pixels within 2).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from conftest import animation_frames, box_tets, real_file, run_cli, save_tets

ALPHA, UNIT = 0.35, 0.5
SLAB_LO, SLAB_HI = (-1.0, -1.0, -0.25), (1.0, 1.0, 0.25)
PLANE = ((0.0, 0.0, 0.0), (1.0, 0.0, 1.0))  # keep x + z ≥ 0: the chord grows from 0 to 0.5 over |x| ≤ 0.25
BOX = ((-0.5, -0.7, -0.1), (0.6, 0.4, 1.0))  # chord 0.35 over its xy extent


# -- helpers --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def slab(tmp_path_factory):
    pts, tets = box_tets(SLAB_LO, SLAB_HI, n=(8, 8, 2), jitter=0.2, seed=4)
    s = 0.5 + 0.4 * pts[:, 0] * pts[:, 1]
    return save_tets(tmp_path_factory.mktemp("slab") / "slab.vtu", pts, tets, point_data={"s": s})


def _tf():
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap("viridis", (0.0, 1.0), opacity_points=[(0.0, ALPHA), (1.0, ALPHA)],
                                          unit_length=UNIT)


def _ortho(size=32):
    from pbvr.addon.core.camera import Camera

    return Camera("ortho", position=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=2.4, width=size,
                  height=size)


def _pixel_xy(cam, ls=1):
    """World x, y of the (sub)pixel centres of the top-down orthographic camera (row 0 at the top)."""
    hx, hy = cam.half_extent
    w, h = cam.width * ls, cam.height * ls
    x = ((np.arange(w) + 0.5) / w * 2.0 - 1.0) * hx
    y = (1.0 - (np.arange(h) + 0.5) / h * 2.0) * hy
    return np.meshgrid(x, y)


def _analytic_alpha(cam, chord, ls=1):
    """1 − (1 − α)^(L/u) per pixel, box-filtered over the Ls×Ls subpixels PBVR estimates."""
    X, Y = _pixel_xy(cam, ls)
    inside = (np.abs(X) <= 1.0) & (np.abs(Y) <= 1.0)
    a = np.where(inside, 1.0 - (1.0 - ALPHA) ** (chord(X, Y) / UNIT), 0.0)
    h, w = cam.height, cam.width
    return a.reshape(h, ls, w, ls).mean(axis=(1, 3))


def _plane_chord(X, Y):  # z in [−0.25, 0.25] with x + z ≥ 0
    return np.clip(0.25 - np.maximum(-0.25, -X), 0.0, 0.5)


def _box_chord(X, Y):
    (x0, y0, z0), (x1, y1, z1) = BOX
    inside = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    return np.where(inside, min(0.25, z1) - max(-0.25, z0), 0.0)


def _reference(path, tf, cam, clip, ls=1):
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference

    mesh = read_mesh(path)
    ref = render_reference(mesh, mesh.scalar_field("s"), tf, cam.with_size(cam.width * ls, cam.height * ls),
                           shading="none", clip=clip)
    ref.rgba = box_filter(ref.rgba, ls)
    return ref


def _region(kind):
    from pbvr.addon.core.clipping import ClipRegion

    return ClipRegion.plane(*PLANE) if kind == "plane" else ClipRegion.box(*BOX)


def _scene_with_volume(scene, path, tf, cam, lr=64, ls=2, radius=0.0, path_setting="AUTO", seed=3):
    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    mesh = read_mesh(path)
    vol = api.import_volume(path, field="s", tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = lr, ls, seed, "NONE"
    s.particle_radius, s.render_path = radius, path_setting
    return vol, mesh.center


def _add_clip(kind, center=(0.0, 0.0, 0.0), scene=None):
    from pbvr.addon.scene import clip_objects

    c = np.asarray(center)
    if kind == "plane":
        return clip_objects.add_clip_plane(np.asarray(PLANE[0]) - c, PLANE[1], scene)
    return clip_objects.add_clip_box(np.asarray(BOX[0]) - c, np.asarray(BOX[1]) - c, scene)


def _with_alpha(ref, alpha):
    """The reference image with its alpha channel replaced by the analytic one."""
    out = type(ref)(rgba=ref.rgba.copy(), error=ref.error, depth=ref.depth, meta=dict(ref.meta))
    out.rgba[..., 3] = alpha
    return out


# -- the numerical core ---------------------------------------------------------------------------
def test_region_geometry_and_frames():
    from pbvr.addon.core.clipping import ClipError, ClipRegion, parse_cli

    rng = np.random.default_rng(0)
    p = rng.uniform(-2, 2, (4000, 3))
    plane = ClipRegion.plane([0.1, 0.2, 0.3], [0.0, 0.0, -2.0])
    assert np.array_equal(plane.contains(p), p[:, 2] <= 0.3)
    box = ClipRegion.box([-1, -0.5, 0], [1, 0.5, 2])
    inb = np.all((p >= [-1, -0.5, 0]) & (p <= [1, 0.5, 2]), axis=1)
    assert np.array_equal(box.contains(p), inb)
    both = ClipRegion.combine([plane, box])
    assert len(both) == 7 and np.array_equal(both.contains(p), inb & (p[:, 2] <= 0.3))
    # a frame change: the region in coordinates y with x = M y keeps the same points
    a = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = a, [0.3, -0.7, 1.1]
    y = rng.uniform(-2, 2, (4000, 3))
    x = y @ a.T + m[:3, 3]
    assert np.array_equal(both.transformed(m).contains(y), both.contains(x))
    assert np.array_equal(both.translated([1, 2, 3]).contains(p - [1, 2, 3]), both.contains(p))
    # an object's local cube and local +Z plane
    lb = ClipRegion.local_box(m, (-1, -1, -1), (1, 1, 1))
    assert np.array_equal(lb.contains(x), np.all(np.abs(y) <= 1, axis=1))
    lp = ClipRegion.local_plane(m)
    assert np.array_equal(lp.contains(x), y[:, 2] >= 0)
    # ray intervals against sampling along the rays
    o = rng.uniform(-3, 3, (300, 3))
    d = rng.normal(size=(300, 3))
    lo, hi = both.ray_interval(o, d)
    ts = np.linspace(-8, 8, 4001)
    for i in range(0, 300, 7):
        ins = both.contains(o[i] + ts[:, None] * d[i])
        if ins.any():
            assert abs(ts[ins].min() - lo[i]) < 5e-3 and abs(ts[ins].max() - hi[i]) < 5e-3
        else:
            assert not hi[i] - lo[i] > 5e-3
    # cells beyond one plane
    cells = rng.uniform(-3, 3, (500, 4, 3))
    out = both.cells_outside(cells)
    assert not np.any(out & np.any(both.contains(cells.reshape(-1, 3)).reshape(500, 4), axis=1))
    # the command line's values
    r = parse_cli([[0, 0, 0, 1, 0, 0]], [[-1, 1, -2, 2, -3, 3]])
    assert len(r) == 7
    for bad in ([[0, 0, 0, 0, 0, 0]], None), (None, [[1, 0, -1, 1, -1, 1]]), ([[0, 0, float("nan"), 1, 0, 0]], None):
        with pytest.raises(ClipError):
            parse_cli(*bad)


def test_filter_particles_keeps_the_inside_and_recounts_repetitions():
    from pbvr.addon.core.clipping import ClipRegion, filter_particles
    from pbvr.addon.core.sampling import Particles

    rng = np.random.default_rng(1)
    counts = np.array([50, 0, 70, 31])
    n = counts.sum()
    p = Particles(rng.uniform(-1, 1, (n, 3)).astype(np.float32), rng.random(n).astype(np.float32),
                  rng.random((n, 3)).astype(np.float32), np.zeros((n, 3), np.float32),
                  np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), 0.01, np.zeros(3), 0, first_repetition=5)
    region = ClipRegion.plane([0, 0, 0], [1, 0, 0])
    q = filter_particles(p, region)
    keep = p.positions[:, 0] >= 0
    assert q.count == keep.sum() and np.all(q.positions[:, 0] >= 0)
    rep = np.repeat(np.arange(4), counts)
    assert np.array_equal(np.diff(q.offsets), np.bincount(rep[keep], minlength=4))
    assert q.first_repetition == 5 and filter_particles(p, None) is p


@pytest.mark.parametrize("kind", ["plane", "box"])
def test_reference_matches_the_analytic_clipped_slab(slab, kind):
    """The exact reference of the clipped slab against 1 − (1 − α)^(L/u) per pixel, to 1e-4."""
    cam = _ortho(40)
    ref = _reference(slab, _tf(), cam, _region(kind))
    a = _analytic_alpha(cam, _plane_chord if kind == "plane" else _box_chord)
    assert np.abs(ref.rgba[..., 3] - a).max() < 1e-4, np.abs(ref.rgba[..., 3] - a).max()
    assert a.max() > 0.25 and (a == 0).mean() > 0.2  # it shows both sides
    assert ref.meta["clipped_cells"] > 0


def test_reference_clip_perspective_and_through_cells(slab):
    """A perspective view with an oblique plane that cuts cells: the alpha of every pixel against
    the chord of the pixel ray through the clipped slab (the slab as a box region), to 1e-4."""
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.clipping import ClipRegion

    cam = Camera("persp", position=[1.5, -3.0, 2.5], target=[0, 0, 0], up=[0, 0, 1], fov_deg=40, width=32, height=32)
    plane = ClipRegion.plane([0.1, 0.05, 0.0], [1.0, 0.7, 0.4])
    ref = _reference(slab, _tf(), cam, plane)
    hx, hy = cam.half_extent
    X = ((np.arange(32) + 0.5) / 32 * 2 - 1) * hx
    Y = (1 - (np.arange(32) + 0.5) / 32 * 2) * hy
    XX, YY = np.meshgrid(X, Y)
    D = XX[..., None] * cam.right + YY[..., None] * cam.true_up + cam.forward
    both = ClipRegion.combine([plane, ClipRegion.box(SLAB_LO, SLAB_HI)])
    lo, hi = both.ray_interval(cam.position, D)
    lo = np.maximum(lo, 0.0)
    L = np.maximum(hi - lo, 0.0) * np.linalg.norm(D, axis=-1)
    a = 1.0 - (1.0 - ALPHA) ** (L / UNIT)
    assert np.abs(ref.rgba[..., 3] - a).max() < 1e-4
    assert (a > 0).mean() > 0.1 and ref.meta["clipped_cells"] > 0


@pytest.mark.parametrize("path_setting", ["STREAMING", "STORED"])
@pytest.mark.parametrize("kind", ["plane", "box"])
def test_pbvr_matches_the_analytic_clipped_slab(scene, slab, kind, path_setting):
    """Both render paths with a Blender clip object (an Empty) against the analytic alpha and the
    reference's colour, per pixel within the ensemble's statistics."""
    from test_hard_cases import assert_agrees, small_radius

    from pbvr.addon import api

    cam = _ortho(24)
    tf = _tf()
    radius = small_radius(cam, bounds=(SLAB_LO, SLAB_HI))
    _, center = _scene_with_volume(scene, slab, tf, cam, lr=64, ls=2, radius=radius, path_setting=path_setting)
    _add_clip(kind, center, scene)
    img = api.render(scene)
    assert img.meta["path"] == path_setting.lower() and img.meta["clip_planes"] == (1 if kind == "plane" else 6)
    ref = _reference(slab, tf, cam, _region(kind), ls=2)
    a = _analytic_alpha(cam, _plane_chord if kind == "plane" else _box_chord, ls=2)
    assert np.abs(ref.rgba[..., 3] - a).max() < 1e-4
    assert_agrees(img, _with_alpha(ref, a))
    # the clipped-away side is empty: no particle centre there, so nothing beyond the particle
    # radius and half a pixel (0.05) from the cut
    X, Y = _pixel_xy(cam)
    m = radius + 0.06
    if kind == "plane":
        far = X < -0.25 - m
    else:
        (x0, y0, _), (x1, y1, _) = BOX
        far = (X < x0 - m) | (X > x1 + m) | (Y < y0 - m) | (Y > y1 + m)
    assert far.sum() > 20 and img.rgba[..., 3][far].max() == 0.0


def test_streaming_candidates_outside_are_rejected_and_cells_culled(blender, slab):
    """The splat kernel's candidates: every accepted one lies in the region (in the volume's local
    frame), rejected ones exist beyond it, and cells wholly beyond are not sampled at all."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming
    from pbvr.addon.core.clipping import ClipRegion
    from pbvr.addon.core.mesh import read_mesh

    mesh = read_mesh(slab)
    tf = _tf()
    cam = _ortho(32)
    region = ClipRegion.plane([0.2, 0.0, 0.0], [1.0, 0.3, 0.2]).translated(mesh.center)

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s"), tf)
        d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]), radius=0.02,
                                clip=region)
        near, far = cam.clip_range(mesh.bounds)
        r = ensemble.EnsembleRenderer([d], cam, near, far, 1, shading="none", seed=2)
        cs = [r.candidates_of(k) for k in range(4)]
        return vol, d.view, cs

    vol, view, cs = gpu_context.run(fn)
    assert view.n_clipped > 0.2 * vol.n_cells
    p = np.concatenate([c["p"] for c in cs])
    acc = np.concatenate([c["accepted"] for c in cs])
    inside = region.contains(p)
    assert acc.sum() > 1000 and np.all(inside[acc])
    assert (~inside).sum() > 100  # cut cells make candidates beyond the plane, all rejected
    # no candidate in a cell whose nodes are all beyond the plane
    xyz = vol.nodes[vol.cell_nodes.astype(np.int64), :3].astype(np.float64)
    wholly_out = region.cells_outside(xyz)
    cells = np.concatenate([c["cell"] for c in cs])
    assert not wholly_out[cells].any()


# -- a real mesh ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name,field", [("bluntfin_tet.vtu", "Density"), ("post.vtk", "Pressure")])
def test_real_mesh_clipped_against_the_clipped_reference(scene, name, field):
    """A real mesh cut by an oblique clip plane (a Blender Empty through its centre), the streaming
    render against the exact reference clipped the same way, within statistics; the clip removes a
    good part of the image."""
    from test_hard_cases import assert_agrees, small_radius

    from pbvr.addon import api
    from pbvr.addon.scene import clip_objects
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.clipping import ClipRegion
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    path = real_file(name)
    mesh = read_mesh(path)
    f = mesh.scalar_field(field)
    lo, hi = f.range
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.0), (lo + 0.1 * (hi - lo), 0.0),
                                                                            (hi, 0.6)],
                                        unit_length=mesh.default_unit_length() * 4)
    size, ls = 32, 2
    cam = C.frame_bounds(mesh.bounds, size, size, fov_deg=28.0)
    normal = np.array([0.8, -0.5, 0.35])
    region = ClipRegion.plane(mesh.center, normal)
    sub = cam.with_size(size * ls, size * ls)
    from pbvr.addon.core.accumulation import box_filter

    ref = render_reference(mesh, f, tf, sub, shading="none", clip=region)
    ref.rgba = box_filter(ref.rgba, ls)
    full = render_reference(mesh, f, tf, cam, shading="none")
    assert ref.rgba[..., 3].mean() < 0.85 * full.rgba[..., 3].mean()
    api.import_volume(path, field=field, tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    clip_objects.add_clip_plane((0.0, 0.0, 0.0), normal, scene)  # the mesh centre, recentred
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.shading, s.seed = 128, ls, "NONE", 1
    # half the automatic radius: the cut is an opacity step, where the finite-radius blur is first order
    s.particle_radius = small_radius(cam, ls, factor=2.0, bounds=mesh.bounds) / 1.0
    img = api.render(scene)
    assert img.meta["path"] == "streaming" and img.meta["clip_planes"] == 1
    assert_agrees(img, ref)


# -- Blender objects --------------------------------------------------------------------------------
def test_moving_the_clip_object_changes_the_image(scene, slab):
    """A clip plane Empty moved along x: the image follows (each against its own analytic alpha),
    the viewport's fingerprint changes, the entry survives a .blend round trip, and disabling it
    renders the whole slab."""
    from test_hard_cases import assert_agrees, small_radius

    from pbvr.addon import api
    from pbvr.addon.render import viewport

    cam = _ortho(24)
    tf = _tf()
    radius = small_radius(cam, bounds=(SLAB_LO, SLAB_HI))
    _scene_with_volume(scene, slab, tf, cam, lr=48, ls=2, radius=radius)
    plane = _add_clip("plane", scene=scene)
    fp0 = viewport.fingerprint(scene)
    results = []
    for shift in (0.0, 0.4):
        plane.location = (shift, 0.0, 0.0)
        scene.view_layers[0].update()
        img = api.render(scene)
        chord = (lambda X, Y, s=shift: np.clip(0.25 - np.maximum(-0.25, s - X), 0.0, 0.5))
        a = _analytic_alpha(cam, chord, ls=2)
        from pbvr.addon.core.clipping import ClipRegion

        ref = _reference(slab, tf, cam, ClipRegion.plane((shift, 0, 0), PLANE[1]), ls=2)
        assert np.abs(ref.rgba[..., 3] - a).max() < 1e-4
        assert_agrees(img, _with_alpha(ref, a))
        results.append(img.rgba[..., 3].mean())
    assert viewport.fingerprint(scene) != fp0
    assert results[1] < results[0] - 0.02, results  # moved by 0.4 to +x: less of the slab is kept
    # saved in the .blend
    import bpy

    path = os.path.join(os.path.dirname(slab), "clip.blend")
    name = plane.name
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    sc = bpy.context.scene
    assert len(sc.pbvr.clip_objects) == 1 and sc.pbvr.clip_objects[0].object.name == name
    sc.pbvr.clip_objects[0].enabled = False
    whole = api.render(sc)
    assert "clip_planes" not in whole.meta and whole.rgba[..., 3].mean() > results[0] + 0.05


def test_mesh_cube_clips_as_a_box_and_is_not_drawn(scene, slab):
    """A mesh cube used as a clip box (its bounding box, rotated by its object): the image is the
    box-clipped reference's, and the cube itself is not drawn as a surface."""
    import bpy

    from test_hard_cases import assert_agrees, small_radius

    from pbvr.addon import api
    from pbvr.addon.scene import clip_objects
    from pbvr.addon.core.clipping import ClipRegion

    cam = _ortho(24)
    tf = _tf()
    _scene_with_volume(scene, slab, tf, cam, lr=48, ls=2, radius=small_radius(cam, bounds=(SLAB_LO, SLAB_HI)))
    me = bpy.data.meshes.new("cube")
    v = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(v, [], faces)
    cube = bpy.data.objects.new("ClipCube", me)
    scene.collection.objects.link(cube)
    cube.location = (0.1, -0.2, 0.0)
    cube.scale = (0.5, 0.4, 1.0)
    cube.rotation_euler = (0.0, 0.0, 0.5)
    bpy.context.view_layer.objects.active = cube
    assert bpy.ops.pbvr.clip_add(kind="ACTIVE") == {"FINISHED"}
    assert clip_objects.object_kind(cube) == "BOX"
    img = api.render(scene)
    assert img.meta["surfaces"] == 0 and img.meta["clip_planes"] == 6
    m = np.array(cube.matrix_world)
    ref = _reference(slab, tf, cam, ClipRegion.local_box(m), ls=2)
    assert_agrees(img, ref)
    assert bpy.ops.pbvr.clip_remove(index=0) == {"FINISHED"} and len(scene.pbvr.clip_objects) == 0
    assert api.render(scene).meta["surfaces"] == 1  # no longer a clip object: a surface again


# -- the command line -------------------------------------------------------------------------------
def test_cli_clip_flags(tmp_path, slab):
    """--clip-plane and --clip-box on render and reference: the summaries say so, the images agree
    with each other and with the analytic alpha, and bad values are one-line errors."""
    from pbvr.addon.core.exr import read_exr

    cam_json = tmp_path / "cam.json"
    cam_json.write_text(json.dumps({"type": "ortho", "position": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0],
                                    "ortho_scale": 2.4}))
    common = [slab, "--field", "s", "--opacity", str(ALPHA), "--range", "0", "1", "--unit-length", str(UNIT),
              "--camera", cam_json, "--size", "24", "24", "--shading", "none",
              "--clip-plane", "0", "0", "0", "1", "0", "1", "--clip-box", "-2", "2", "-0.5", "2", "-2", "2"]
    rc, out, err = run_cli("reference", *common, "--out", tmp_path / "ref.exr")
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["clip_planes"] == 7 and summary["clipped_cells"] > 0
    rc, out, err = run_cli("render", *common, "--lr", "32", "--out", tmp_path / "pbvr.exr")
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["clip_planes"] == 7 and summary["path"] == "streaming"
    ref, _ = read_exr(str(tmp_path / "ref.exr"))
    img, _ = read_exr(str(tmp_path / "pbvr.exr"))
    cam = _ortho(24)
    a = _analytic_alpha(cam, lambda X, Y: np.where(Y >= -0.5, _plane_chord(X, Y), 0.0))
    assert np.abs(ref["A"] - a).max() < 1e-4
    assert abs(float(img["A"].mean()) - float(ref["A"].mean())) < 0.02
    assert img["A"][(a == 0) & (_pixel_xy(cam)[1] < -0.6)].max() < 0.05
    for bad, what in ((["--clip-plane", "0", "0", "0", "0", "0", "0"], "normal"),
                      (["--clip-box", "1", "0", "-1", "1", "-1", "1"], "min < max"),
                      (["--clip-plane", "0", "0", "0"], "clip-plane")):
        rc, out, err = run_cli("reference", slab, "--out", tmp_path / "x.exr", *bad)
        assert rc == 2 and err.count("\n") == 1 and err.startswith("pbvr: error:") and what in err, err


# -- hexahedra and the optical-depth cut ------------------------------------------------------------
def _hex_slab(path, n=(8, 8, 2), jitter=0.15, seed=5):
    """The slab as trilinear hexahedra (VTK_HEXAHEDRON, jittered interior nodes)."""
    import pyvista as pv

    lo, hi = np.array(SLAB_LO), np.array(SLAB_HI)
    axes = [np.linspace(lo[d], hi[d], n[d] + 1) for d in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    h = (hi - lo) / np.asarray(n)
    inner = np.all((pts > lo + 1e-9) & (pts < hi - 1e-9), axis=1)
    pts[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, (inner.sum(), 3)) * h

    def node(i, j, k):
        return (i * (n[1] + 1) + j) * (n[2] + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(*[np.arange(m) for m in n], indexing="ij"))
    conn = np.stack([node(i, j, k), node(i + 1, j, k), node(i + 1, j + 1, k), node(i, j + 1, k),
                     node(i, j, k + 1), node(i + 1, j, k + 1), node(i + 1, j + 1, k + 1), node(i, j + 1, k + 1)], axis=1)
    grid = pv.UnstructuredGrid(np.column_stack([np.full(len(conn), 8), conn]).ravel(),
                               np.full(len(conn), 12, np.uint8), pts)
    grid.point_data["s"] = 0.5 + 0.4 * pts[:, 0] * pts[:, 1]
    grid.save(str(path))
    return str(path)


@pytest.mark.parametrize("kind", ["plane", "box"])
def test_hexahedra_reference_and_streaming_clipped(scene, tmp_path, kind):
    """The exact curved-cell reference (reference_cells: the ray's pieces cut to the clip interval)
    against the analytic alpha to 1e-4, and the streaming trilinear kernel against it within
    statistics."""
    from test_hard_cases import assert_agrees, small_radius

    from pbvr.addon import api

    path = _hex_slab(tmp_path / "hex.vtu")
    cam = _ortho(24)
    tf = _tf()
    chord = _plane_chord if kind == "plane" else _box_chord
    ref = _reference(path, tf, cam, _region(kind), ls=2)
    a = _analytic_alpha(cam, chord, ls=2)
    assert np.abs(ref.rgba[..., 3] - a).max() < 1e-4
    assert ref.meta["curved_cells"] > 0
    _, center = _scene_with_volume(scene, path, tf, cam, lr=48, ls=2,
                                   radius=small_radius(cam, bounds=(SLAB_LO, SLAB_HI)), path_setting="STREAMING")
    _add_clip(kind, center, scene)
    img = api.render(scene)
    assert img.meta["path"] == "streaming" and img.meta["clipped_cells"] > 0
    assert_agrees(img, _with_alpha(ref, a))


def test_optical_depth_cut_sees_through_a_clipped_front(scene, tmp_path):
    """An almost opaque slab whose colour changes with depth, its upper half clipped away: the cells
    just below the cut were deep inside the opaque region before it and would be truncated, but the
    cut measures depth inside the clip region, so PBVR shows the colour at the cut (the reference's)."""
    from test_hard_cases import small_radius

    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.clipping import ClipRegion
    from pbvr.addon.core.transfer_function import TransferFunction

    lo, hi = (-1.0, -1.0, -0.5), (1.0, 1.0, 0.5)
    pts, tets = box_tets(lo, hi, n=(10, 10, 10), jitter=0.2, seed=6)
    path = save_tets(tmp_path / "deep.vtu", pts, tets, point_data={"s": 0.5 + pts[:, 2]})
    tf = TransferFunction.from_colormap("viridis", (0.0, 1.0), opacity_points=[(0.0, 0.999), (1.0, 0.999)],
                                        unit_length=0.05)
    cam = Camera("persp", position=[0.3, -0.5, 3.0], target=[0.0, 0.0, 0.0], up=[0, 1, 0], fov_deg=30, width=24,
                 height=24)
    plane = ((0.0, 0.0, 0.2), (0.0, 0.0, -1.0))  # keep z ≤ 0.2
    ref = _reference(path, tf, cam, ClipRegion.plane(*plane), ls=2)
    _, center = _scene_with_volume(scene, path, tf, cam, lr=16, ls=2,
                                   radius=small_radius(cam, bounds=(lo, hi)), path_setting="STREAMING")
    from pbvr.addon.scene import clip_objects

    clip_objects.add_clip_plane(np.asarray(plane[0]) - center, plane[1], scene)
    img = api.render(scene)
    assert img.meta["truncated_cells"] > 0 and img.meta["clipped_cells"] > 0  # both at work
    # almost opaque: every repetition shows nearly the same colour (far less variance than the
    # two-sided calibration of assert_agrees expects), so the colour is checked against the reference
    # directly; it differs by the depth's colour change (about 0.1) where the cut was measured wrongly
    covered = ref.rgba[..., 3] > 0.5
    assert covered.mean() > 0.5
    d = np.abs(img.rgba[..., :3].astype(np.float64) - ref.rgba[..., :3])[covered]
    print("colour difference", d.mean(), d.max())
    assert d.mean() < 0.01 and np.abs(img.rgba[..., 3] - ref.rgba[..., 3]).max() < 0.02


def test_keyframed_clip_object_follows_the_frame_in_an_animation(scene, slab, tmp_path):
    """A clip plane Empty keyed at x = 0 (frame 1) and x = 0.4 (frame 2): the render of each frame is
    that frame's clip (the render depsgraph's evaluated object, also with frame_current set alone, as
    ``-f 2`` does), and an animation render (``-a``) writes the same frames bit for bit."""
    from test_hard_cases import small_radius

    from pbvr.addon import api

    cam = _ortho(24)
    _scene_with_volume(scene, slab, _tf(), cam, lr=16, ls=2, radius=small_radius(cam, bounds=(SLAB_LO, SLAB_HI)))
    plane = _add_clip("plane", scene=scene)
    for frame, x in ((1, 0.0), (2, 0.4)):
        plane.location = (x, 0.0, 0.0)
        plane.keyframe_insert("location", frame=frame)
    images = {}
    for frame in (1, 2):
        scene.frame_set(frame)
        images[frame] = api.render(scene).rgba
    X, _ = _pixel_xy(cam)
    assert images[2][..., 3][(X > -0.15) & (X < 0.1)].mean() < 0.5 * images[1][..., 3][(X > -0.15) & (X < 0.1)].mean()
    scene.frame_set(1)
    scene.frame_current = 2  # no frame_set: only the render's depsgraph evaluates frame 2
    assert np.array_equal(api.render(scene).rgba, images[2])
    for frame, got in animation_frames(scene, tmp_path, 1, 2).items():
        assert np.array_equal(got, images[frame]), frame


def test_viewport_shows_the_clip_and_restarts_when_it_moves(scene, slab):
    """The live viewport's stepper (addon/render/viewport.py, driven without a window as tests/test_viewport.py
    drives it) with a clip plane: its image is F12's streaming ensemble for the same camera bit for
    bit, the clipped side is empty, and moving the clip Empty restarts the ensemble on the new cut."""
    from types import SimpleNamespace

    from test_hard_cases import small_radius

    from pbvr.addon.render import engine, gpu_context, viewport

    cam = _ortho(24)
    _scene_with_volume(scene, slab, _tf(), cam, lr=6, ls=2, radius=small_radius(cam, bounds=(SLAB_LO, SLAB_HI)))
    plane = _add_clip("plane", scene=scene)
    region = SimpleNamespace(view_matrix=cam.view_matrix(), window_matrix=cam.projection_matrix(0.1, 100.0))

    def run():
        session = viewport.ViewportSession()
        out = []
        for x in (0.0, 0.5):
            plane.location = (x, 0.0, 0.0)
            scene.view_layers[0].update()
            changed = session.data_changed(scene)
            started = session.sync(scene, None, viewport.region_camera(region, cam.width, cam.height))
            while not session.step(scene, budget_s=0.0):
                pass
            batch, _ = engine.streaming_renderer(scene, engine.prepare_frame(scene, None, cam))[0].render(6)
            out.append((changed, started, session.image(), batch))
        return out

    out = gpu_context.run(run)
    X, Y = _pixel_xy(cam)
    for (changed, started, image, batch), x in zip(out, (0.0, 0.5)):
        assert changed and started
        np.testing.assert_array_equal(image.rgba, batch.rgba)
        assert image.rgba[..., 3][X < x - 0.25 - 0.1].max() == 0.0  # beyond the cut (and r + a pixel)
        assert image.rgba[..., 3][(X > x + 0.3) & (np.abs(X) < 0.9) & (np.abs(Y) < 0.9)].min() > 0.0
    assert out[1][2].rgba[..., 3].mean() < out[0][2].rgba[..., 3].mean() - 0.03
