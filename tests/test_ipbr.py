"""Image-space PBVR and the hybrid (issue 12 §2–§3): the pair boxes hold every crossing ray, the
slab's alpha against the analytic 1 − (1 − α)^(L/u), I-PBR and the hybrid against the exact
reference (camera outside, inside the mesh, orthographic; a TF with a jump and α near 1), mixing
with a surface, a strongly graded mesh split between both methods, reproducibility, the command
line and the EXR header."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import add_quad_objects, box_tets, run_cli, save_tets, two_quads
from test_hard_cases import assert_agrees


def _mesh(pts, tets, s):
    from pbvr.addon.core.mesh import VolumeMesh

    return VolumeMesh(points=np.asarray(pts, float), cells={10: np.asarray(tets)},
                      cell_ids={10: np.arange(len(tets))}, point_data={"s": np.asarray(s, float)})


def _blob(n=6, jitter=0.25):
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(n, n, n), jitter=jitter, seed=4)
    return _mesh(pts, tets, np.exp(-np.sum(pts ** 2, axis=1)))


def graded_mesh(n=8, power=3.0, seed=2):
    """Fine near the origin (where the field peaks), coarse far away: a jittered grid of [-1, 1]³
    mapped by x -> sign(x)|x|^power (cell sizes from ~(1/n)^power to ~power/n)."""
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(n, n, n), jitter=0.2, seed=seed)
    pts = np.sign(pts) * np.abs(pts) ** power
    s = 0.15 + 0.85 * np.exp(-np.sum(pts ** 2, axis=1) / 0.02)
    return _mesh(pts, tets, s)


def _render(mesh, tf, cam, method, lr, ls=1, seed=1, kappa=None, shading="none", sampling="independent",
            strata=16):
    """(EnsembleImage, renderer facts) of the streaming ensemble with ``method``."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.3, -0.4, 0.866]))
        near, far = cam.clip_range(mesh.bounds)
        r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading=shading, seed=seed, method=method,
                                      ipbr_kappa=kappa, sampling=sampling, strata=strata)
        img, _ = r.render(lr)
        img.meta.update({"repetition_level": lr, "subpixel_level": ls})
        facts = {"ipbr_cells": d.ipbr.n_cells if d.ipbr is not None else 0, "particle_cells": len(d.view.slots),
                 "pairs": r.ipbr.pairs if r.ipbr is not None else 0, "candidates": r.candidates,
                 "exact_id_passes": r.exact_id_passes}
        return img, facts

    return gpu_context.run(fn)


def _reference(mesh, tf, cam, ls=1, shading="none"):
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.reference import render_reference

    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam.with_size(cam.width * ls, cam.height * ls),
                           shading=shading)
    ref.rgba = box_filter(ref.rgba, ls)
    return ref


def _tf(points, unit=0.4, lo=0.0, hi=1.0):
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap("plasma", (lo, hi), opacity_points=points, unit_length=unit)


# -- tables (no GPU) ----------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["outside", "inside", "ortho"])
def test_pair_boxes_hold_every_crossing_ray(where):
    """Every subpixel-centre ray (the reference's rays at Ls×) that crosses a cell over a positive
    length lies in a pixel of that cell's box (float64 brute force over all cells and rays)."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import ipbr, streaming

    mesh = _blob(n=4)
    tf = _tf([(0.0, 0.1), (1.0, 0.5)])
    w, ls = 12, 2
    cam = {"outside": C.frame_bounds(mesh.bounds, w, w),
           "inside": C.Camera("persp", position=[0.1, -0.3, 0.05], target=[0.3, 1, 0.2], fov_deg=80, width=w, height=w),
           "ortho": C.Camera("ortho", position=[2.5, -3, 1.7], target=[0, 0, 0], ortho_scale=2.6, width=w, height=w)}[where]
    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
    mv = cam.view_matrix(mesh.center)
    cells = np.arange(vol.n_cells)
    box = ipbr.pixel_boxes(vol, cells, mv, cam.half_extent, cam.type == "ortho", w, w, ls)
    o, d = cam.with_size(w * ls, w * ls).pixel_rays(center=mesh.center)  # row 0 at the top
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    rows, cols = np.divmod(np.arange(len(o)), w * ls)
    py = (w * ls - 1 - rows) // ls  # GL rows: 0 at the bottom
    px = cols // ls
    xyz = vol.nodes[:, :3].astype(np.float64)[vol.cell_nodes.astype(np.int64)]
    crossings = 0
    for c in cells:  # 384 cells × 576 rays
        p = xyz[c]
        T = np.linalg.inv(np.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]], axis=1))
        b0 = (o - p[0]) @ T.T
        b1 = d @ T.T
        lam0 = np.concatenate([1 - b0.sum(1, keepdims=True), b0], axis=1)
        lam1 = np.concatenate([-b1.sum(1, keepdims=True), b1], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -lam0 / lam1
        ok = (lam1 != 0) | (lam0 >= 0)  # a ray parallel to a face plane: inside it or not at all
        t_in = np.maximum(np.max(np.where(lam1 > 0, t, np.where(ok, 0.0, np.inf)), axis=1), 0.0)
        t_out = np.min(np.where(lam1 < 0, t, np.where(ok, np.inf, -np.inf)), axis=1)
        hit = t_out > t_in + 1e-9
        crossings += hit.sum()
        x0, y0, x1, y1 = box[c]
        assert np.all((px[hit] >= x0) & (px[hit] <= x1) & (py[hit] >= y0) & (py[hit] <= y1)), c
    assert crossings > 500
    # the pair tables enumerate exactly the boxes' pixels
    pt = ipbr.pair_tables(vol, cells, mv, cam.half_extent, cam.type == "ortho", w, w, ls)
    areas = np.maximum(box[:, 2] - box[:, 0] + 1, 0) * np.maximum(box[:, 3] - box[:, 1] + 1, 0)
    assert pt.n_pairs == areas.sum() and pt.n_cells == np.count_nonzero(areas)
    # the hybrid never takes a cell whose box holds no pixel centre from the particles, even at
    # kappa 0 (drawn by neither, its particles' blur would be missing from its neighbours)
    view = streaming.view_tables(vol, mv, cam.half_extent, cam.type == "ortho", w * ls)
    chosen = ipbr.choose_cells(vol, view, mv, cam.half_extent, cam.type == "ortho", w, w, ls, "hybrid", kappa=0.0)
    assert np.all(areas[chosen] > 0) and len(chosen) == np.count_nonzero(areas[view.slots[:, 0].astype(int)])


def test_opacity_table_adds_the_cap_crossing_and_keeps_jumps():
    from pbvr.addon.core import ipbr
    from pbvr.addon.core.transfer_function import MAX_OPACITY

    tf = _tf([(0.0, 0.2), (0.4, 0.2), (0.4, 0.7), (0.8, 1.0), (1.0, 1.0)], unit=0.25)
    t = ipbr.opacity_table(tf)
    n = int(t[0, 0])
    assert n == 6 and t[0, 1] == np.float32(4.0)
    x, a, b = t[1:, 0], t[1:, 1], t[1:, 2]
    assert np.all(np.diff(x) >= 0) and x[1] == x[2]  # the jump at 0.4 stays a repeated knot
    assert np.all(a <= np.float32(MAX_OPACITY))
    assert np.isclose(x[3], 0.4 + 0.4 * (MAX_OPACITY - 0.7) / 0.3, atol=1e-7)  # where α reaches the cap
    assert np.allclose(b[3:], 1e-6, rtol=1e-3)  # 1 − α from float64


# -- against analytic answers and the reference ---------------------------------------------------
@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_slab_alpha_matches_the_analytic_chord(blender, kind):
    """A homogeneous slab (constant α per unit length u): per subpixel ray the exact alpha is
    1 − (1 − α)^(L/u), L the chord through the box; I-PBR's alpha within its statistics."""
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    lo, hi = np.array([-1.0, -1.0, -0.3]), np.array([1.0, 1.0, 0.3])
    pts, tets = box_tets(lo, hi, n=(4, 4, 2), jitter=0.2, seed=1)
    mesh = _mesh(pts, tets, np.ones(len(pts)))
    alpha, unit = 0.3, 0.25
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=alpha, unit_length=unit)
    w, ls = 32, 2
    cam = (Camera("ortho", position=[1.2, -1.9, 2.6], target=[0, 0, 0], ortho_scale=3.0, width=w, height=w)
           if kind == "ortho" else Camera("persp", position=[1.4, -2.1, 2.4], target=[0, 0, 0], fov_deg=45,
                                          width=w, height=w))
    img, facts = _render(mesh, tf, cam, "ipbr", lr=32, ls=ls, seed=3)
    assert facts["ipbr_cells"] == len(tets) and facts["candidates"] == 0
    o, d = cam.with_size(w * ls, w * ls).pixel_rays(center=mesh.center)
    c = mesh.center
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - c - o) / d
        t2 = (hi - c - o) / d
    t_in = np.maximum(np.max(np.minimum(t1, t2), axis=-1), 0.0)
    t_out = np.min(np.maximum(t1, t2), axis=-1)
    chord = np.maximum(t_out - t_in, 0.0)
    exact = box_filter((1.0 - (1.0 - alpha) ** (chord / unit))[..., None], ls)[..., 0]
    a, se = img.rgba[..., 3].astype(np.float64), img.error[..., 3].astype(np.float64)
    assert exact.mean() > 0.2
    covered = (exact > 1e-3) | (a > 0)
    z = (a - exact)[covered].mean() / math.sqrt(np.mean(se[covered] ** 2) / covered.sum())
    assert abs(z) < 3.0, z
    inside = np.mean(np.abs(a - exact)[covered] <= 2 * np.maximum(se[covered], 1.0 / (32 * ls * ls)))
    assert 0.88 < inside < 0.995, inside


@pytest.mark.parametrize("case", ["outside_ls2", "inside", "ortho_lambert"])
def test_ipbr_matches_the_exact_reference(blender, case):
    """A jittered blob, a TF with a jump, a steep ramp and α reaching the cap near the top: the
    optical depth's pieces, the exact depth of the event, the colour at it; camera outside (Ls 2),
    inside the mesh, orthographic with Lambert shading (the reference shades by each cell's
    gradient under the same light)."""
    from pbvr.addon.core import camera as C

    mesh = _blob(n=6)
    tf = _tf([(0.0, 0.0), (0.3, 0.05), (0.3, 0.4), (0.7, 0.5), (0.95, 1.0), (1.0, 1.0)], unit=0.6)
    w = 32
    cam, ls, shading = {
        "outside_ls2": (C.frame_bounds(mesh.bounds, w, w), 2, "none"),
        "inside": (C.Camera("persp", position=[0.1, -0.4, 0.05], target=[0.2, 1.0, 0.1], fov_deg=70,
                            width=w, height=w), 1, "none"),
        "ortho_lambert": (C.Camera("ortho", position=[2.5, -3, 1.7], target=[0, 0, 0], ortho_scale=2.4,
                                   width=w, height=w), 1, "lambert"),
    }[case]
    img, facts = _render(mesh, tf, cam, "ipbr", lr=40, ls=ls, seed=2, shading=shading)
    if shading == "lambert":
        from pbvr.addon.core.reference import render_reference

        # _render's light, in the volume's local frame = the mesh's frame (no rotation)
        ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="lambert",
                               light=np.array([0.3, -0.4, 0.866]))
    else:
        ref = _reference(mesh, tf, cam, ls)
    assert ref.rgba[..., 3].mean() > 0.05
    assert facts["exact_id_passes"] <= 2  # the colour pass made the events again bit for bit
    assert_agrees(img, ref)


@pytest.mark.parametrize("sampling", ["independent", "stratified"])
def test_hybrid_on_a_graded_mesh_matches_the_reference(blender, sampling):
    """A strongly graded mesh (cells from ~0.002 near the peak to ~0.7 far away): the hybrid draws
    the big cells as ray events and the small ones as particles, and the union is unbiased; also
    with stratified repetitions (issue 12 §1: particles and ray events stratified over groups of 16;
    4 groups, the error from their spread with the gain pooled over pixel blocks)."""
    from pbvr.addon.core import camera as C

    mesh = graded_mesh()
    tf = _tf([(0.0, 0.0), (0.15, 0.45), (0.5, 0.5), (1.0, 0.9)], unit=0.3)
    cam = C.frame_bounds(mesh.bounds, 32, 32)
    # the cost ratio given (the default is measured): the split, not the constant, is under test
    img, facts = _render(mesh, tf, cam, "hybrid", lr=64, ls=1, seed=5, kappa=0.05, sampling=sampling)
    assert facts["ipbr_cells"] > 200 and facts["particle_cells"] > 1000, facts
    assert_agrees(img, _reference(mesh, tf, cam))


@pytest.mark.parametrize("case", ["inside_G8", "ortho_ls2_G4", "outside_G16_4_groups"])
def test_stratified_events_match_the_exact_reference(blender, case):
    """Stratified events (core/ipbr.py): the event uniforms of a (cell, pixel) pair stratified over
    the G repetitions of a group (and, at Ls 2, the pixel's subpixels too): unbiased, and the
    group-based error calibrated, with 12 complete groups (camera inside the mesh, orthographic)
    and with 4 (the gain pooled over pixel blocks: about 95% within 2 SE, not t₃'s 86%)."""
    from pbvr.addon.core import camera as C

    mesh = _blob(n=6)
    tf = _tf([(0.0, 0.0), (0.3, 0.05), (0.3, 0.4), (0.7, 0.5), (0.95, 1.0), (1.0, 1.0)], unit=0.6)
    w = 32
    cam, ls, G, groups = {
        "inside_G8": (C.Camera("persp", position=[0.1, -0.4, 0.05], target=[0.2, 1.0, 0.1], fov_deg=70,
                               width=w, height=w), 1, 8, 12),
        "ortho_ls2_G4": (C.Camera("ortho", position=[2.5, -3, 1.7], target=[0, 0, 0], ortho_scale=2.4,
                                  width=w, height=w), 2, 4, 12),
        "outside_G16_4_groups": (C.frame_bounds(mesh.bounds, w, w), 1, 16, 4),
    }[case]
    img, facts = _render(mesh, tf, cam, "ipbr", lr=groups * G, ls=ls, seed=4, sampling="stratified", strata=G)
    assert facts["ipbr_cells"] > 0 and facts["candidates"] == 0
    ref = _reference(mesh, tf, cam, ls)
    assert ref.rgba[..., 3].mean() > 0.05
    assert_agrees(img, ref)


def test_each_stratified_repetition_is_marginally_exact(blender):
    """Stratification must keep every repetition exact on its own, not only the group's mean:
    repetitions 0 and 7 of a group of 8 (first_repetition, one repetition each, Ls 2: the first
    and the last repetition's slots of the group's subpixels × repetitions), each over 48 seeds on a thick
    coarse blob, against the exact reference (a slot-ordered stratum, unbiased over the group,
    would put repetition 0 at the bottom of every event's uniform)."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import streaming

    mesh = _blob(n=4, jitter=0.2)
    tf = _tf([(0.0, 0.3), (1.0, 0.9)], unit=0.5)
    cam = C.frame_bounds(mesh.bounds, 12, 12)

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        near, far = cam.clip_range(mesh.bounds)
        out = {}
        for k in (0, 7):
            imgs = []
            for seed in range(48):
                d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]))
                r = ensemble.EnsembleRenderer([d], cam, near, far, 2, shading="none", seed=seed, method="ipbr",
                                              sampling="stratified", strata=8)
                r.first_repetition = k
                imgs.append(r.render(1)[0].rgba)
            out[k] = np.array(imgs, np.float64)
        return out

    out = gpu_context.run(fn)
    ref = _reference(mesh, tf, cam, 2).rgba
    covered = ref[..., 3] > 0.02
    assert covered.sum() > 40
    for k, x in out.items():
        d = (x.mean(axis=0) - ref)[covered]
        se = np.sqrt(x.var(axis=0, ddof=1)[covered] / len(x))
        z = d.mean(axis=0) / np.sqrt(np.mean(se ** 2, axis=0) / len(d))
        assert np.all(np.abs(z) < 4), (k, z)


@pytest.fixture(scope="module")
def seeds_thick(blender):
    """16 seeds of I-PBR at M = 64 on a coarse, optically thick blob (a ray's α per cell 0.2-0.6),
    with independent and stratified repetitions (G 8) at Ls 1, and at Ls 2 with and without the
    subpixel strata: {config: (rgba, error)} over the seeds, and the exact references."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import streaming

    mesh = _blob(n=4, jitter=0.2)
    tf = _tf([(0.0, 0.3), (1.0, 0.9)], unit=0.5)
    cam = C.frame_bounds(mesh.bounds, 16, 16)
    configs = {"independent": (1, "independent", True), "stratified": (1, "stratified", True),
               "ls2_plain": (2, "independent", False), "ls2_subpixels": (2, "independent", True)}

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        near, far = cam.clip_range(mesh.bounds)
        out = {}
        for name, (ls, sampling, sub) in configs.items():
            imgs = []
            for seed in range(16):
                d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]))
                r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=seed, method="ipbr",
                                              sampling=sampling, strata=8, ipbr_subpixel_strata=sub)
                imgs.append(r.render(64 // (ls * ls))[0])
            out[name] = (np.array([i.rgba for i in imgs], np.float64), np.array([i.error for i in imgs], np.float64))
        return out

    out = gpu_context.run(fn)
    return out, {ls: _reference(mesh, tf, cam, ls).rgba for ls in (1, 2)}


def test_stratified_events_lower_the_variance(seeds_thick):
    """At equal M the variance of a pixel's mean over 16 seeds: stratified repetitions against
    independent ones, and the subpixel strata against none at Ls 2; every configuration unbiased
    against the exact reference (the mean of the 16 seeds, in its standard error from the seeds)."""
    out, refs = seeds_thick
    var = {k: x.var(axis=0, ddof=1) for k, (x, _) in out.items()}
    covered = refs[1][..., 3] > 0.02
    ratio_g = var["stratified"][covered].mean() / var["independent"][covered].mean()
    ratio_s = var["ls2_subpixels"][covered].mean() / var["ls2_plain"][covered].mean()
    print("variance ratios: stratified/independent", round(ratio_g, 3), "subpixel strata/none", round(ratio_s, 3))
    assert ratio_g < 0.6, ratio_g
    assert ratio_s < 0.9, ratio_s
    for name, (x, _) in out.items():
        ref = refs[2 if name.startswith("ls2") else 1]
        d = x.mean(axis=0) - ref
        se = np.sqrt(x.var(axis=0, ddof=1) / len(x))
        z = d[covered].mean(axis=0) / np.sqrt(np.mean(se[covered] ** 2, axis=0) / covered.sum())
        assert np.all(np.abs(z) < 4), (name, z)


def test_stratified_event_errors_are_calibrated(seeds_thick):
    """Each render's estimated standard error against the spread of the 16 seeds (the truth):
    mean estimated variance / observed variance in [0.75, 1.33] for the group-based error of
    stratified repetitions (8 complete groups) and the per-repetition one with subpixel strata
    (repetitions stay independent); the per-repetition formula would overstate the stratified
    error."""
    out, refs = seeds_thick
    covered = refs[1][..., 3] > 0.02
    for name in ("stratified", "ls2_subpixels", "independent"):
        x, se = out[name]
        ratio = (se ** 2).mean(axis=0)[covered].mean() / x.var(axis=0, ddof=1)[covered].mean()
        print(name, "estimated / observed variance", round(ratio, 3))
        assert 0.75 < ratio < 1.33, (name, ratio)


def test_same_seed_same_image_other_seed_other_image(blender):
    from pbvr.addon.core import camera as C

    mesh = graded_mesh(n=5)
    tf = _tf([(0.0, 0.0), (0.15, 0.35), (1.0, 0.9)], unit=0.5)
    cam = C.frame_bounds(mesh.bounds, 24, 24)
    a, fa = _render(mesh, tf, cam, "hybrid", lr=6, seed=7, kappa=0.3)
    b, _ = _render(mesh, tf, cam, "hybrid", lr=6, seed=7, kappa=0.3)
    c, _ = _render(mesh, tf, cam, "hybrid", lr=6, seed=8, kappa=0.3)
    assert fa["ipbr_cells"] > 0 and fa["particle_cells"] > 0
    assert np.array_equal(a.rgba, b.rgba) and np.array_equal(a.error, b.error)
    assert not np.array_equal(a.rgba, c.rgba)


# -- Blender: the setting, surfaces, the command line ----------------------------------------------
def test_ipbr_mixes_with_surfaces_through_blender(scene, tmp_path):
    """A semi-transparent quad cutting through the volume and an opaque one behind it, Method =
    I-PBR through api.render: against the reference compositing the surfaces exactly."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.reference import render_reference

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4), jitter=0.3, seed=3)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    path = save_tets(tmp_path / "box.vtu", pts, tets, point_data={"s": s})
    mesh = _mesh(pts, tets, s)
    tf = _tf([(0.0, 0.05), (1.0, 0.6)], unit=0.5)
    cam = Camera("persp", position=[3.0, -3.6, 2.2], target=[0, 0, 0], up=[0, 0, 1], fov_deg=35, width=24, height=24)
    surfaces = two_quads()
    ls = 2
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam.with_size(24 * ls, 24 * ls),
                           surfaces=surfaces, shading="none")
    ref.rgba = box_filter(ref.rgba, ls)
    api.import_volume(path, field="s", tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    add_quad_objects(scene, mesh.center)
    st = scene.pbvr
    st.repetition_level, st.subpixel_level, st.seed, st.shading, st.method = 32, ls, 1, "NONE", "IPBR"
    img = api.render(scene)
    assert img.meta["surfaces"] == 2 and img.meta["method"] == "ipbr" and img.meta["path"] == "streaming"
    assert img.meta["ipbr_cells"] > 0 and img.meta["candidates"] == 0
    assert ref.rgba[..., 3].mean() > 0.3
    assert_agrees(img, ref)


def test_cli_method_in_the_summary_and_the_exr_header(tmp_path):
    from pbvr.addon.core import exr

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3), jitter=0.2)
    path = save_tets(tmp_path / "b.vtu", pts, tets, point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
    out = tmp_path / "h.exr"
    rc, stdout, stderr = run_cli("render", path, "--field", "s", "--size", 24, 24, "--lr", 4, "--ls", 1,
                                 "--opacity", 0.4, "--method", "hybrid", "--out", out, "--quiet")
    assert rc == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["method"] == "hybrid"
    chans, header = exr.read_exr(str(out))
    assert header["pbvr.method"] == "hybrid" and "pbvr.ipbr_pairs" in header
    assert chans["A"].mean() > 0.01
    rc, _, stderr = run_cli("render", path, "--field", "s", "--method", "nope", "--out", out)
    assert rc == 2 and "--method" in stderr


@pytest.mark.parametrize("camera", ["ortho", "shifted_persp"])
def test_denoising_passes_of_ipbr_events(scene, tmp_path, camera):
    """The denoiser's albedo and normal (issue 13 §2) from I-PBR events, as test_denoise checks
    them for particles: a linear field in a rotated, stretched volume; the normal pass over the hit
    fraction is M⁻ᵀg turned to the eye in Cycles' camera space; Lambert darkens Combined only.
    Also through a perspective camera with lens shift (the off-axis ray matrix)."""
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from test_denoise import _assert_normal_and_albedo, _linear_field_volume

    cam = None if camera == "ortho" else Camera("persp", position=[0, 0, 3.0], target=[0, 0, 0], up=[0, 1, 0],
                                                fov_deg=12.0, width=32, height=32, shift_x=0.45, shift_y=-0.35)
    obj, want = _linear_field_volume(scene, tmp_path, cam)
    st = scene.pbvr
    st.repetition_level, st.render_path, st.denoise, st.method = 4, "STREAMING", True, "IPBR"
    img = api.render(scene)
    assert img.meta["method"] == "ipbr" and img.meta["candidates"] == 0
    _assert_normal_and_albedo(img, want)
