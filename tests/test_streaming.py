"""The streaming path (issue 9): GPU splat against a CPU splat of the same particles, the cell
choice against λ_c/Λ_b (chi-square), candidates uniform in their cells and thinned by the TF,
frustum culling that loses nothing, the streaming render against the exact reference and the
analytic slab (camera far, near and inside), reproducibility and the fallback."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import assert_same_mean, box_tets, save_tets, table_lambda

NO_ID = 0xFFFFFFFF
EMPTY = 0x7F7FFFFF


def _mesh(n=6, jitter=0.2, field=None, lo=(-1, -1, -1), hi=(1, 1, 1)):
    from pbvr.addon.core.mesh import VolumeMesh

    pts, tets = box_tets(lo, hi, n=(n, n, n), jitter=jitter)
    s = np.exp(-np.sum(pts ** 2, axis=1)) if field is None else field(pts)
    return VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))}, point_data={"s": s})


def _read_uint(tex, w, h):
    buf = tex.read()
    buf.dimensions = w * h
    return np.asarray(buf, dtype=np.uint32).reshape(h, w).copy()


def gpu_list_splat(view_pos, radius, ids, W, H, half_extent, ortho):
    """Splat given particles with the streaming kernels: depth after pass 0, the tie count, and the
    ids of the exact id pass (and the tentative ids of pass 0)."""
    import gpu

    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming
    from pbvr.addon.render.gpu_renderer import bind_shader

    def fn():
        init = ensemble.StreamShaders().init
        sh = ensemble.StreamShaders.list_splat()
        depth = gpu.types.GPUTexture((W, H), format="R32UI")
        idt = gpu.types.GPUTexture((W, H), format="R32UI")
        flags = gpu.types.GPUTexture((2, 1), format="R32UI")
        flags.clear(format="UINT", value=(0,))
        hit = ensemble.float_texture(np.zeros((1, 1, 1)))
        mask = ensemble.float_texture(np.ones((1, 1, 1)))
        lst = ensemble.table_texture(np.column_stack([view_pos, radius]))
        idh = np.column_stack([np.asarray(ids, np.uint64) >> 16, np.asarray(ids, np.uint64) & 0xFFFF]).astype(np.float64)
        lid = ensemble.table_texture(idh, 2)

        def run_init(ids_only):
            bind_shader(init)
            init.uniform_sampler("t_surf_hit", hit)
            init.uniform_sampler("t_mask", mask)
            init.image("img_depth", depth)
            init.image("img_id", idt)
            init.uniform_int("Params", (W, H, 0, 1 if ids_only else 0))
            init.uniform_int("TileParams", (1, 1, W, H))
            gpu.compute.dispatch(init, math.ceil(W / 8), math.ceil(H / 8), 1)

        def run_splat(pass_):
            bind_shader(sh)
            sh.uniform_sampler("t_list", lst)
            sh.uniform_sampler("t_list_id", lid)
            sh.uniform_sampler("t_mask", mask)
            sh.image("img_depth", depth)
            sh.image("img_id", idt)
            sh.image("img_flags", flags)
            sh.uniform_float("ProjParams", (half_extent[0], half_extent[1], 0.0, 0.0))
            sh.uniform_float("ViewParams", (float(W), float(H), 1.0 if ortho else 0.0, 0.0))
            sh.uniform_int("StreamParams", (0, 0, 1, pass_))
            sh.uniform_int("TileParams", (1, 1, 0, 2))
            sh.uniform_int("ListParams", (len(view_pos), 0, 0, 0))
            gpu.compute.dispatch(sh, max(1, math.ceil(len(view_pos) / ensemble.SPLAT_GROUP)), 1, 1)

        run_init(False)
        run_splat(0)
        d0, i0, f0 = _read_uint(depth, W, H), _read_uint(idt, W, H), _read_uint(flags, 2, 1)
        run_init(True)
        run_splat(1)
        return d0, _read_uint(idt, W, H), i0, int(f0[0, 0])

    assert streaming.TEX_WIDTH > 0
    return gpu_context.run(fn)


def _edge_safe(view_pos, radius, W, H, half_extent, ortho, tol=1e-5):
    """Subpixels whose centre ray is within tol·r² of some particle's disc edge (where float32
    rounding may decide either way), as a mask to leave out of exact comparisons."""
    hx, hy = half_extent
    px = ((np.arange(W) + 0.5) / W * 2 - 1) * hx
    py = ((np.arange(H) + 0.5) / H * 2 - 1) * hy
    X, Y = np.meshgrid(px, py)
    amb = np.zeros((H, W), bool)
    for c, r in zip(view_pos, radius):
        if ortho:
            d2 = (X - c[0]) ** 2 + (Y - c[1]) ** 2
        else:
            d = np.stack([X, Y, -np.ones_like(X)], -1)
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            cr = np.cross(c, d)
            d2 = np.einsum("hwk,hwk->hw", cr, cr)
        amb |= np.abs(d2 - r * r) <= tol * r * r
    return ~amb


@pytest.mark.parametrize("ortho", [False, True])
def test_gpu_splat_equals_cpu_splat_with_ties_and_offscreen_centres(blender, ortho):
    from pbvr.addon.core import streaming

    rng = np.random.default_rng(4)
    W, H = 40, 32
    he = (0.5, 0.4) if ortho else (math.tan(math.radians(20)), math.tan(math.radians(20)) * 0.8)
    n = 300
    depth = rng.uniform(1.0, 3.0, n)
    if ortho:
        xy = rng.uniform(-0.6, 0.6, (n, 2)) * np.array(he) / 0.5  # some centres off screen
    else:
        xy = rng.uniform(-1.25, 1.25, (n, 2)) * np.array(he) * depth[:, None]
    pos = np.column_stack([xy, -depth])
    # exact ties: copies of earlier particles moved sideways a little at the same depth, so they
    # cover some of the same subpixels with the same depth bits
    k = 60
    pos[-k:] = pos[:k] + np.column_stack([rng.uniform(-0.01, 0.01, (k, 2)), np.zeros(k)])
    r = np.full(n, 0.03 if ortho else 0.03 * 2.0, np.float32).astype(np.float64)
    pos = pos.astype(np.float32).astype(np.float64)
    ids = rng.permutation(n).astype(np.uint64) * 7919 + 3  # ids far apart, not in list order
    safe = _edge_safe(pos, r, W, H, he, ortho)
    d_cpu, i_cpu = streaming.splat_cpu(pos, r, ids, W, H, he, ortho)
    assert (d_cpu != EMPTY).mean() > 0.3  # the test covers a good part of the image
    assert (i_cpu[0, :] != NO_ID).any() and (i_cpu[:, -1] != NO_ID).any()  # edges are covered
    d_gpu, i_gpu, i0_gpu, ties = gpu_list_splat(pos, r, ids, W, H, he, ortho)
    assert np.array_equal(d_gpu[safe], d_cpu[safe])
    assert np.array_equal(i_gpu[safe], i_cpu[safe])
    assert ties > 0  # the depth pass saw the ties and asked for the exact id pass
    # order independence: the reversed list gives the same images, bit for bit
    d_rev, i_rev, _, _ = gpu_list_splat(pos[::-1], r[::-1], ids[::-1], W, H, he, ortho)
    assert np.array_equal(d_rev, d_gpu) and np.array_equal(i_rev, i_gpu)
    # without ties the depth pass's tentative ids are already the winners
    d1, i1, i01, ties1 = gpu_list_splat(pos[:-k], r[:-k], ids[:-k], W, H, he, ortho)
    d1c, i1c = streaming.splat_cpu(pos[:-k], r[:-k], ids[:-k], W, H, he, ortho)
    s1 = _edge_safe(pos[:-k], r[:-k], W, H, he, ortho)
    assert ties1 == 0 and np.array_equal(i01[s1], i1c[s1]) and np.array_equal(i1[s1], i1c[s1])
    # centres at or just behind the eye (camera) plane: perspective rays can still pass within r
    # in front of them (dot(c, d) > 0); orthographic rays never do
    m = 12
    eye = np.column_stack([rng.uniform(-1, 1, (m, 2)) * 2 * r[0], rng.uniform(-0.9, 0.3, m) * r[0]])
    eye = np.concatenate([eye, pos[:40]]).astype(np.float32).astype(np.float64)
    re, ie = np.full(len(eye), r[0]), np.arange(len(eye), dtype=np.uint64) + 11
    de_c, ie_c = streaming.splat_cpu(eye, re, ie, W, H, he, ortho)
    de_g, ie_g, _, _ = gpu_list_splat(eye, re, ie, W, H, he, ortho)
    se = _edge_safe(eye, re, W, H, he, ortho)
    assert np.array_equal(de_g[se], de_c[se]) and np.array_equal(ie_g[se], ie_c[se])
    if not ortho:
        assert np.isin(ie_c, ie[:m]).mean() > 0.05  # the near-eye particles do cover pixels


def _renderer(mesh, tf, cam, ls=1, seed=1, radius=0.0, max_tiles=64):
    from pbvr.addon.render import ensemble
    from pbvr.addon.core import streaming

    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
    d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]), radius=radius)
    near, far = cam.clip_range(mesh.bounds)
    return ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=seed, max_tiles=max_tiles), vol, d


def test_cell_choice_matches_lambda_chi_square(blender):
    """Candidates per cell over many repetitions against R·λ_c (Poisson): chi-square over cells."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=7, jitter=0.35, field=lambda p: 0.5 + 0.5 * np.sin(3 * p[:, 0]) * np.cos(2 * p[:, 1]))
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.02), (0.6, 0.5), (1, 0.1)],
                                        unit_length=0.5)
    cam = C.frame_bounds(mesh.bounds, 48, 48)

    def fn():
        r, vol, d = _renderer(mesh, tf, cam)
        reps = 40
        counts = np.zeros(vol.n_cells)
        v = d.view
        lam = table_lambda(v, vol.n_cells)  # the table's λ_c
        cells_seen, accepted, total = [], 0, 0
        for k in range(reps):
            c = r.candidates_of(k)
            counts += np.bincount(c["cell"], minlength=vol.n_cells)
            accepted += int(c["accepted"].sum())
            total += len(c["cell"])
        return counts, lam * reps, accepted, total, v.expected_particles * reps

    counts, expect, accepted, total, exp_particles = gpu_context.run(fn)
    ok = expect > 5
    assert ok.sum() > 500
    chi2 = float(np.sum((counts[ok] - expect[ok]) ** 2 / expect[ok]))
    dof = int(ok.sum())
    assert abs(chi2 - dof) < 5 * math.sqrt(2 * dof), (chi2, dof)  # 5 sigma of chi-square(dof)
    assert counts[expect == 0].sum() == 0
    assert abs(total - expect.sum()) < 5 * math.sqrt(expect.sum())
    # thinning keeps E[particles] = ∫ρ dV (5-point rule per cell: agrees to ~1e-3 for this field)
    assert abs(accepted - exp_particles) < 5 * math.sqrt(exp_particles) + 2e-3 * exp_particles


def test_table_cell_probabilities_are_exact_for_ten_million_cells():
    """The float32 tables give each cell a probability within 2⁻²³ of λ_c/Λ_b of its block, for
    10⁷ cells with λ spread over 8 decades: counted exactly over the GPU's 2⁻²⁴ grid of u."""
    from pbvr.addon.core import streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    n = 10_000_000
    rng = np.random.default_rng(2)
    tf = TransferFunction.from_colormap("grayscale", (0, 1), opacity=0.5, unit_length=1.0)
    # a StreamVolume made by hand: cells on a pool of nodes in view (culling, radius and the tables
    # are what is tested; the volumes are given)
    nodes = np.zeros((1_000_000, 4), np.float32)
    nodes[:, :3] = rng.uniform(-1, 1, (len(nodes), 3))
    vol = streaming.StreamVolume(
        nodes=nodes, cell_nodes=rng.integers(0, len(nodes), (n, 4)).astype(np.float32),
        cell_od=10.0 ** rng.uniform(-6, 2, n), cell_od_mean=np.ones(n), cell_od_min=np.zeros(n),
        cell_volume=np.full(n, 1e-10),
        cell_values=None, tf=tf, tf_knots=streaming.tf_table(tf))
    mv = np.eye(4)
    mv[2, 3] = -10.0
    v = streaming.view_tables(vol, mv, (0.2, 0.2), False, 512, radius=1e-3)
    assert v.n_culled == 0 and len(v.slots) == n
    frac = v.slots[:, 1].astype(np.float64)
    first, nb = v.blocks[:, 0].astype(np.int64), v.blocks[:, 1].astype(np.int64)
    grid = np.ceil(frac * 2.0 ** 24)  # u = i/2^24 < F  ⇔  i < ceil(F·2^24): grid points below F
    prev = np.concatenate([[0.0], grid[:-1]])
    prev[first] = 0.0
    p_table = (grid - prev) / 2.0 ** 24
    lam = vol.cell_od[v.slots[:, 0].astype(np.int64)] * vol.cell_volume[0] / (math.pi * 1e-6)
    p_true = lam / np.repeat(v.block_lambda, nb)
    # F rounded to float32 (≤ 2⁻²⁵ each end) and u on the 2⁻²⁴ grid (≤ one grid point): ≤ 2⁻²³
    assert np.all(np.abs(p_table - p_true) <= 2.0 ** -23 * 1.0001)
    assert np.all(frac[first + nb - 1] == 1.0)
    # and the guide table points at or before the first slot of each bin (never past it)
    g = np.arange(n) - np.repeat(first, nb)
    lo_u = g / np.repeat(nb, nb)
    local_guide = v.guide.astype(np.int64)
    at = np.repeat(first, nb) + local_guide
    before = np.where(local_guide > 0, frac[np.maximum(at - 1, 0)], 0.0)
    assert np.all((local_guide == 0) | (before <= lo_u + 1e-7))


def test_candidates_are_uniform_in_their_cells_and_thinned_by_the_tf(blender):
    """Barycentric coordinates of the candidates in their cells are uniform (each coordinate's
    marginal is Beta(1, 3)), and accepted fraction per scalar bin follows a(s)/A_c."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C, streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=4, jitter=0.3, field=lambda p: 0.5 + 0.4 * p[:, 0])
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (1, 0.8)], unit_length=1.0)
    cam = C.frame_bounds(mesh.bounds, 32, 32)

    def fn():
        r, vol, d = _renderer(mesh, tf, cam)
        cs = [r.candidates_of(k) for k in range(6)]
        return vol, {key: np.concatenate([c[key] for c in cs]) for key in cs[0]}

    vol, c = gpu_context.run(fn)
    nodes = vol.nodes[:, :3].astype(np.float64)
    tet = nodes[vol.cell_nodes[c["cell"]].astype(np.int64)]  # (n, 4, 3)
    e = tet[:, 1:] - tet[:, :1]
    bary = np.linalg.solve(np.transpose(e, (0, 2, 1)), (c["p"] - tet[:, 0])[..., None])[..., 0]
    w = np.column_stack([1 - bary.sum(1), bary])
    assert w.min() > -1e-4 and w.max() < 1 + 1e-4  # inside the cell
    # marginal of a barycentric coordinate of a uniform point in a tetrahedron: P(w > t) = (1 − t)³
    for j in range(4):
        hist, edges = np.histogram(w[:, j], bins=10, range=(0, 1))
        p = (1 - edges[:-1]) ** 3 - (1 - edges[1:]) ** 3
        exp = p * len(w)
        ok = exp > 5
        chi2 = np.sum((hist[ok] - exp[ok]) ** 2 / exp[ok])
        assert chi2 < 40, (j, chi2)  # chi-square with ≤ 9 dof: p < 1e-5
    # thinning: accepted fraction against a(s)/A_c
    a = streaming.optical_depth(tf.alpha(c["s"] * 1.0))
    A = vol.cell_od[c["cell"]]
    expect = a / A
    assert abs(c["accepted"].mean() - expect.mean()) < 5 * math.sqrt(expect.mean() / len(expect))


def test_culled_cells_cannot_cover_any_pixel():
    """Points anywhere in a culled cell, with that cell's radius, cover no subpixel centre ray."""
    from pbvr.addon.core import camera as C, streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=8, jitter=0.3)
    tf = TransferFunction.from_colormap("grayscale", (0, 1), opacity=0.3, unit_length=0.3)
    for cam in (C.Camera("persp", position=[0.3, -1.6, 0.2], target=[1.5, 0.5, 0.4], fov_deg=25, width=24, height=20),
                C.Camera("ortho", position=[0.2, -4, 0.1], target=[0.9, 0, 0.6], ortho_scale=0.8, width=24, height=20),
                C.Camera("persp", position=[0.0, 0.0, 0.0], target=[0.0, 1.0, 0.0], fov_deg=40, width=24, height=20)):
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        mv = cam.view_matrix(mesh.center)
        W = cam.width
        v = streaming.view_tables(vol, mv, cam.half_extent, cam.type == "ortho", W)
        assert 0 < v.n_culled < vol.n_cells
        vis = np.zeros(vol.n_cells, bool)
        vis[v.slots[:, 0].astype(np.int64)] = True
        culled = np.nonzero(~vis)[0]
        rng = np.random.default_rng(1)
        pick = culled[rng.integers(0, len(culled), 4000)]
        tet = vol.nodes[vol.cell_nodes[pick].astype(np.int64), :3].astype(np.float64)
        w = rng.dirichlet(np.ones(4), len(pick))
        p = np.einsum("nk,nkd->nd", w, tet)
        pv = p @ mv[:3, :3].T + mv[:3, 3]
        # the radius each culled cell would have had: half a subpixel at its far side
        depth = -(tet @ mv[:3, :3].T + mv[:3, 3])[..., 2]
        k = cam.half_extent[0] / W
        r = np.full(len(pick), k) if cam.type == "ortho" else k * np.maximum(depth.max(axis=1), 1e-9)
        d_img, _ = streaming.splat_cpu(pv, r * 1.001, np.arange(len(pick)), W, cam.height, cam.half_extent,
                                       cam.type == "ortho")
        assert np.all(d_img == EMPTY)


def _reference_check(image, ref, sigmas=4.5):
    a, se = image.rgba.astype(np.float64), image.error.astype(np.float64)
    m = se[..., 3] > 0
    for c in range(4):
        diff = (a[..., c] - ref.rgba[..., c])[m]
        se_mean = math.sqrt(np.mean(se[..., c][m] ** 2) / m.sum())
        assert abs(diff.mean()) < sigmas * se_mean + 2e-4, (c, diff.mean(), se_mean)
    inside = np.mean(np.abs(a - ref.rgba)[m] <= 2 * se[m])
    assert 0.88 < inside < 0.995, inside


@pytest.mark.parametrize("where", ["outside", "near", "inside"])
def test_streaming_matches_reference(blender, where):
    """A jittered blob against the exact reference: camera outside, close, and inside the mesh
    (the per-cell radius and culling near the eye)."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=7, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    cam = {"outside": C.frame_bounds(mesh.bounds, 40, 40),
           "near": C.Camera("persp", position=[0.4, -1.3, 0.3], target=[0, 0, 0], fov_deg=60, width=40, height=40),
           "inside": C.Camera("persp", position=[0.1, -0.4, 0.05], target=[0.2, 1.0, 0.1], fov_deg=70,
                              width=40, height=40)}[where]
    image = gpu_context.run(lambda: _renderer(mesh, tf, cam, ls=1, seed=5)[0].render(96)[0])
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    _reference_check(image, ref)


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_perspective_slab_from_the_eye_to_far_behind(blender, tmp_path, path_kind):
    """A long homogeneous slab seen along its length from inside one end (depths 0.05 to 12):
    alpha against the analytic chord 1 − (1 − α)^(L/u), through the Blender path, on both the
    streaming and the stored-particle path (issue 15 §2: the eye inside a constant-field slab).

    Near the eye one particle covers much of the image, so pixels are strongly correlated and the
    image mean's error is not σ/√pixels: it is estimated from independent renders (seeds)."""
    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    pts, tets = box_tets((-1, -1, 0), (1, 1, 12), n=(4, 4, 24), jitter=0.2)
    path = save_tets(tmp_path / "long.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    alpha, unit = 0.05, 1.0
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=alpha, unit_length=unit)
    scene = bpy.context.scene
    api.import_volume(path, field="s", tf=tf, unit_length=unit)
    cam = Camera("persp", position=[0, 0, 0.05], target=[0, 0, 5], up=[0, 1, 0], fov_deg=40, width=32, height=32)
    api.set_scene_camera(scene, cam)
    o, d = cam.pixel_rays()
    t_side = np.min(np.where(np.abs(d[..., :2]) > 1e-12, (1.0 - np.sign(d[..., :2]) * o[..., :2]) /
                             np.maximum(np.abs(d[..., :2]), 1e-12), np.inf), axis=-1)
    length = np.minimum(t_side, (12.0 - 0.05) / d[..., 2])
    expect = 1.0 - (1.0 - alpha) ** (length / unit)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.shading, s.render_path = 24, 1, "NONE", path_kind
    means, inside = [], []
    # the stored path's one radius makes the particles near the eye cover many pixels (the
    # streaming path's per-cell radius does not): its image means vary more, so more seeds
    for seed in range(10 if path_kind == "STREAMING" else 48):
        s.seed = seed
        image = api.render(scene)
        assert image.meta["path"] == path_kind.lower()
        a, se = image.rgba[..., 3].astype(np.float64), image.error[..., 3].astype(np.float64)
        means.append(np.mean(a - expect))
        inside.append(np.mean(np.abs(a - expect) <= 2 * se))
    se_mean = np.std(means, ddof=1) / math.sqrt(len(means))
    assert abs(np.mean(means)) < 4.8 * se_mean + 2e-4, (np.mean(means), se_mean)  # t(9): p ≈ 1e-3
    assert abs(np.mean(means)) < 0.01 * expect.mean()  # and within 1% of the mean alpha
    assert 0.88 < np.mean(inside) < 0.995  # per pixel the error estimate is calibrated


def test_same_seed_same_image_other_seed_other_image(blender):
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=5)
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (1, 0.5)], unit_length=0.4)
    cam = C.frame_bounds(mesh.bounds, 32, 32)

    def fn():
        runs = [(tiles, _renderer(mesh, tf, cam, ls=2, seed=3, max_tiles=tiles)[0].render(20)[0].rgba)
                for tiles in (64, 64, 3, 3)]  # the default dispatches, then other ones
        c = _renderer(mesh, tf, cam, ls=2, seed=4)[0].render(20)[0].rgba
        return runs, c

    runs, c = gpu_context.run(fn)
    # other dispatches give the same pixels, bit for bit. This used to fail in about one full-suite
    # run in three: a renderer's first dispatch could run a freed shader's program (Blender skips
    # the bind of a new shader at a freed bound shader's address; gpu_renderer.bind_shader and
    # tests/test_gpu_binding.py)
    a = runs[0][1]
    for tiles, b in runs[1:]:
        assert np.array_equal(a, b), (tiles, int((a != b).any(-1).sum()))
    assert not np.array_equal(a, c) and abs(a[..., 3].mean() - c[..., 3].mean()) < 0.02


def _box_cells(kind, n=4, jitter=0.3, seed=0):
    """A [-1, 1]³ box of jittered trilinear hexahedra, or the same hexahedra split into wedges
    (2 each), pyramids (6 each, apex at an extra centre node) or a mix of all three: (points,
    cells as a pyvista cell array, cell types)."""
    axes = np.linspace(-1, 1, n + 1)
    X, Y, Z = np.meshgrid(axes, axes, axes, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    inner = np.all(np.abs(pts) < 1 - 1e-9, axis=1)
    pts[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, (inner.sum(), 3)) * (2.0 / n)
    i, j, k = [a.ravel() for a in np.meshgrid(*[np.arange(n)] * 3, indexing="ij")]
    node = lambda a, b, c: (a * (n + 1) + b) * (n + 1) + c  # noqa: E731
    hexes = np.stack([node(i, j, k), node(i + 1, j, k), node(i + 1, j + 1, k), node(i, j + 1, k),
                      node(i, j, k + 1), node(i + 1, j, k + 1), node(i + 1, j + 1, k + 1), node(i, j + 1, k + 1)], 1)
    cells, types = [], []
    for c, h in enumerate(hexes):
        pick = {"hex": 0, "wedge": 1, "pyramid": 2}.get(kind, c % 3)
        if pick == 0:
            cells.append([8, *h]), types.append(12)
        elif pick == 1:
            cells += [[6, h[0], h[1], h[2], h[4], h[5], h[6]], [6, h[0], h[2], h[3], h[4], h[6], h[7]]]
            types += [13, 13]
        else:
            apex = len(pts)
            pts = np.vstack([pts, pts[h].mean(axis=0)])
            for f in ([0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0]):
                cells.append([5, *h[f], apex]), types.append(14)
    return pts, np.concatenate(cells), np.array(types, np.uint8)


@pytest.mark.parametrize("kind", ["hex", "wedge", "pyramid", "mixed"])
def test_trilinear_cells_stream_exactly(scene, tmp_path, kind):
    """Jittered (non-affine) hexahedra, wedges and pyramids with a constant opacity: the |det J|
    thinning makes the particles uniform in physical space, so the alpha through the box is the
    analytic 1 − (1 − α)^(2/u) at every pixel."""
    import pyvista as pv

    from pbvr.addon import api
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, cells, types = _box_cells(kind)
    if kind == "mixed":  # and tetrahedra: two tables for one volume
        tp, tt = box_tets((1.2, -1, -1), (1.8, 1, 1), n=(1, 2, 2))
        cells = np.concatenate([cells, np.column_stack([np.full(len(tt), 4), tt + len(pts)]).ravel()])
        types = np.concatenate([types, np.full(len(tt), 10, np.uint8)])
        pts = np.vstack([pts, tp])
    grid = pv.UnstructuredGrid(cells, types, pts)
    grid.point_data["s"] = np.ones(len(pts))
    path = str(tmp_path / f"{kind}.vtu")
    grid.save(path)
    alpha, unit = 0.25, 1.0
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=alpha, unit_length=unit)
    api.import_volume(path, field="s", tf=tf, unit_length=unit)
    cam = Camera("ortho", position=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.8, width=32, height=32)
    api.set_scene_camera(scene, cam)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = 32, 1, 3, "NONE"
    image = api.render(scene)
    assert image.meta["path"] == "streaming"
    expect = 1.0 - (1.0 - alpha) ** (2.0 / unit)
    a, se = image.rgba[..., 3].astype(np.float64), image.error[..., 3].astype(np.float64)
    se_mean = math.sqrt(np.mean(se ** 2) / a.size)
    assert abs(a.mean() - expect) < 4.5 * se_mean, (a.mean(), expect, se_mean)
    assert 0.88 < np.mean(np.abs(a - expect) <= 2 * se) < 0.995
    # shading by the per-particle gradient works on these cells too (a non-constant field)
    grid.point_data["s"] = 0.5 + 0.4 * grid.points[:, 0] * grid.points[:, 1]
    grid.save(path)
    s.shading = "LAMBERT"
    for old in api.volumes(scene, render_only=False):
        bpy_data_remove(old)
    api.import_volume(path, field="s", colormap="viridis", opacity=0.3)
    image = api.render(scene)
    assert image.meta["path"] == "streaming" and np.all(np.isfinite(image.rgba)) and image.rgba[..., 3].mean() > 0.1


def bpy_data_remove(obj):
    import bpy

    bpy.data.objects.remove(obj)


def test_quadratic_mesh_falls_back_and_says_why(scene, tmp_path):
    import pyvista as pv

    from pbvr.addon import api
    from pbvr.addon.core import camera as C

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(2, 2, 2))
    edges = np.array([(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)])  # VTK's quadratic tetra order
    e = np.sort(tets[:, edges], axis=2).reshape(-1, 2)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mid = (pts[uniq[:, 0]] + pts[uniq[:, 1]]) / 2
    conn = np.column_stack([tets, len(pts) + inv.reshape(len(tets), 6)])
    grid = pv.UnstructuredGrid(np.column_stack([np.full(len(conn), 10), conn]).ravel(),
                               np.full(len(conn), 24, np.uint8), np.vstack([pts, mid]))
    grid.point_data["s"] = np.exp(-np.sum(grid.points ** 2, axis=1))
    path = str(tmp_path / "quad.vtu")
    grid.save(path)
    vol = api.import_volume(path, field="s", opacity=0.4)
    api.set_scene_camera(scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 24, 24))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 4, 1
    image = api.render(scene)
    assert image.meta["path"] == "stored" and "quadratic" in image.meta["path_reason"]
    assert image.rgba[..., 3].mean() > 0.01
    scene.pbvr.render_path = "STREAMING"
    with pytest.raises(api.PBVRError, match="streaming path cannot"):
        api.render(scene)


def test_interior_depth_bounds_are_below_the_true_distance():
    """d_L(c) never exceeds the distance from any point of c to the boundary of R_L (boundary faces
    sampled densely; the sample spacing is allowed)."""
    from pbvr.addon.core import streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=10, jitter=0.3, field=lambda p: 1.0 - np.linalg.norm(p * [1.0, 1.4, 0.8], axis=1))
    tf = TransferFunction.from_colormap("grayscale", (-1, 1), opacity_points=[(-1, 0.0), (0.2, 0.0), (0.3, 1.0)],
                                        unit_length=0.05)
    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
    taus, d = streaming.interior_depths(vol)
    xyz = vol.nodes[:, :3].astype(np.float64)
    conn = vol.cell_nodes.astype(np.int64)
    for li, tau in enumerate(taus):
        inside = vol.cell_od_min / tf.unit_length >= tau
        if not (d[:, li] > 0).any():
            continue
        faces = xyz[streaming._boundary_faces(conn[inside])]  # (m, 3, 3)
        g = np.array([(i, j) for i in range(9) for j in range(9 - i)]) / 8.0
        w = np.column_stack([1 - g.sum(1), g])  # 45 points per face
        samples = np.einsum("pk,fkd->fpd", w, faces).reshape(-1, 3)
        spacing = float(np.max(np.linalg.norm(faces[:, 1] - faces[:, 0], axis=1))) / 8.0
        cells = np.nonzero(d[:, li] > 0)[0]
        rng = np.random.default_rng(li)
        pick = cells[rng.integers(0, len(cells), 300)]
        pts = np.einsum("nk,nkd->nd", rng.dirichlet(np.ones(4), len(pick)), xyz[conn[pick]])
        pts = np.concatenate([pts, xyz[conn[pick]].reshape(-1, 3)])  # and the corners
        cell_of = np.concatenate([pick, np.repeat(pick, 4)])
        true = np.array([np.sqrt(((samples - p) ** 2).sum(1)).min() for p in pts])
        assert np.all(d[cell_of, li] <= true + spacing), (li, (d[cell_of, li] - true).max())
        assert (d[:, li] > 0).sum() > 20  # the test has cells well inside


def test_optical_depth_cut_drops_hidden_cells_with_bias_below_its_bound(blender):
    """Opaque on half of the range (α = 1): the cut leaves out cells inside the opaque part, draws
    fewer candidates, and the image equals the uncut one within the noise (bound e^-9.5 < 1e-4)."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C, streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=12, jitter=0.2, field=lambda p: 0.5 + 0.5 * p[:, 0])
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (0.5, 0.0), (0.5, 1.0), (1, 1.0)],
                                        unit_length=0.06)
    cam = C.Camera("persp", position=[2.2, -2.6, 1.8], target=[0.3, 0.0, 0.0], fov_deg=35, width=32, height=32)

    def fn():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        out = []
        for cut in (streaming.OPTICAL_DEPTH_CUT, 0.0):
            d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]), optical_depth_cut=cut)
            near, far = cam.clip_range(mesh.bounds)
            r = ensemble.EnsembleRenderer([d], cam, near, far, 1, shading="none", seed=9)
            out.append((r.render(64)[0], d.view.n_truncated, d.view.expected_candidates))
        return out

    (cut_img, n_trunc, cand_cut), (full_img, n0, cand_full) = gpu_context.run(fn)
    assert n0 == 0 and n_trunc > 0.05 * mesh.n_cells  # cells deeper than ~1 cell in the opaque half
    assert cand_cut < 0.9 * cand_full
    assert_same_mean(cut_img, full_img)  # whole-image means (pixels correlated over ≤ 1 pixel here)


def _trilinear_mesh(kind, n, field):
    import pyvista as pv

    from pbvr.addon.core.mesh import from_pyvista

    pts, cells, types = _box_cells(kind, n=n, jitter=0.3, seed=2)
    grid = pv.UnstructuredGrid(cells, types, pts)
    grid.point_data["s"] = field(pts)
    return from_pyvista(grid)


@pytest.mark.parametrize("kind", ["hex", "wedge", "pyramid"])
def test_interior_depth_bounds_of_trilinear_cells_are_below_the_true_distance(kind):
    """Trilinear cells (hexahedra; wedges and pyramids as hexahedra with repeated nodes): d_L(c)
    never exceeds the distance from any point of c to the boundary of R_L, whose faces are bilinear
    patches (sampled densely through their bilinear map; the sample spacing is allowed)."""
    from pbvr.addon.core import streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _trilinear_mesh(kind, 9, lambda p: 0.5 + 0.5 * p[:, 0] - 0.1 * p[:, 1] ** 2)
    tf = TransferFunction.from_colormap("grayscale", (0, 1), opacity_points=[(0, 0.0), (0.45, 0.0), (0.5, 1.0), (1, 1.0)],
                                        unit_length=0.06)
    vol = [v for v in streaming.StreamVolume.build_all(mesh, mesh.scalar_field("s", None), tf) if v.kind == "hex"][0]
    taus, d = streaming.interior_depths(vol)
    xyz = vol.nodes[:, :3].astype(np.float64)
    conn = vol.cell_nodes.astype(np.int64).reshape(-1, 8)
    u = np.linspace(0.0, 1.0, 9)
    U, V = [a.ravel() for a in np.meshgrid(u, u)]
    checked = 0
    for li, tau in enumerate(taus):
        inside = vol.cell_od_min / tf.unit_length >= tau
        if not (d[:, li] > 0).any():
            continue
        # every face of R_L's cells whose node set no other of them has, in its own cyclic order
        local = np.concatenate([conn[inside][:, list(f)] for f in streaming.HEX_FACES])
        key = np.sort(local, axis=1)
        _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
        quads = xyz[local[first[counts == 1]]]  # (m, 4, 3)
        w = np.stack([(1 - U) * (1 - V), U * (1 - V), U * V, (1 - U) * V], axis=1)  # 81 points per face
        samples = np.einsum("pk,fkd->fpd", w, quads).reshape(-1, 3)
        spacing = float(np.max(np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2))) / 8.0
        cells = np.nonzero(d[:, li] > 0)[0]
        rng = np.random.default_rng(li)
        pick = cells[rng.integers(0, len(cells), 100)]
        xi = rng.random((len(pick), 3))  # trilinear points of the cells, and their corners
        a, b, c = xi[:, 0:1], xi[:, 1:2], xi[:, 2:3]
        wc = np.concatenate([(1 - a) * (1 - b) * (1 - c), a * (1 - b) * (1 - c), a * b * (1 - c), (1 - a) * b * (1 - c),
                             (1 - a) * (1 - b) * c, a * (1 - b) * c, a * b * c, (1 - a) * b * c], axis=1)
        pts = np.einsum("nk,nkd->nd", wc, xyz[conn[pick]])
        pts = np.concatenate([pts, xyz[conn[pick]].reshape(-1, 3)])
        cell_of = np.concatenate([pick, np.repeat(pick, 8)])
        true = np.array([np.sqrt(((samples - p) ** 2).sum(1)).min() for p in pts])
        assert np.all(d[cell_of, li] <= true + spacing), (li, (d[cell_of, li] - true).max())
        checked += (d[:, li] > 0).sum()
    assert checked > 20  # the test has cells well inside


def test_optical_depth_cut_on_trilinear_cells_drops_hidden_cells_with_bias_below_its_bound(blender):
    """Pyramids (hexahedra with a repeated apex on the streaming path) opaque on half of the range
    (α = 1): the cut leaves out cells inside the opaque part and the image equals the uncut one
    within the noise (bound e^-9.5)."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C, streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _trilinear_mesh("pyramid", 9, lambda p: 0.5 + 0.5 * p[:, 0])
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (0.5, 0.0), (0.5, 1.0), (1, 1.0)],
                                        unit_length=0.06)
    cam = C.Camera("persp", position=[2.2, -2.6, 1.8], target=[0.3, 0.0, 0.0], fov_deg=35, width=32, height=32)

    def fn():
        vols = streaming.StreamVolume.build_all(mesh, mesh.scalar_field("s", None), tf)
        assert [v.kind for v in vols] == ["hex"]
        out = []
        for cut in (streaming.OPTICAL_DEPTH_CUT, 0.0):
            d = ensemble.StreamDraw(vols[0], cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]),
                                    optical_depth_cut=cut)
            near, far = cam.clip_range(mesh.bounds)
            r = ensemble.EnsembleRenderer([d], cam, near, far, 1, shading="none", seed=9)
            out.append((r.render(64)[0], d.view.n_truncated, d.view.expected_candidates, vols[0].n_cells))
        return out

    (cut_img, n_trunc, cand_cut, n_cells), (full_img, n0, cand_full, _) = gpu_context.run(fn)
    assert n0 == 0 and n_trunc > 0.05 * n_cells, (n_trunc, n_cells)
    assert cand_cut < 0.9 * cand_full
    assert_same_mean(cut_img, full_img)


def test_new_transfer_function_keeps_the_mesh_tables(scene, tmp_path):
    """A TF change rebuilds the per-cell values, not the sorted mesh tables (same geometry object),
    and the new TF is what is drawn (more opacity, more alpha)."""
    from pbvr.addon import api
    from pbvr.addon.core import camera as C

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4), jitter=0.2)
    path = save_tets(tmp_path / "b.vtu", pts, tets, point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
    vol = api.import_volume(path, field="s", opacity=0.1)
    api.set_scene_camera(scene, C.frame_bounds(api.volume_mesh(vol.pbvr_volume).bounds, 24, 24))
    scene.pbvr.repetition_level, scene.pbvr.subpixel_level = 8, 1
    api.STATE.stream_geometry.clear()
    a = api.render(scene).rgba[..., 3].mean()
    geom = [g for kinds in api.STATE.stream_geometry.values() for g in kinds.values()]
    for p in vol.pbvr_volume.opacity_points:
        p.alpha = 0.5
    b = api.render(scene).rgba[..., 3].mean()
    geom2 = [g for kinds in api.STATE.stream_geometry.values() for g in kinds.values()]
    assert len(geom) == 1 and len(geom2) == 1 and geom[0] is geom2[0]
    assert b > 1.5 * a > 0


def test_opaque_hard_case_renders_with_default_settings(scene, tmp_path):
    """Issue 9's hard case: a slab with α = 1 on half of its range, a 48² image through a camera that
    sees about a quarter of it, every setting at its default (Lambert shading, Lr 32, Ls 2, automatic
    radius, the default budget and optical-depth cut): it renders, culls and truncates. At the automatic
    radius the opaque part is dilated by r (a first-order finite-radius effect at its silhouette and
    opacity step); with the radius made small PBVR agrees with the exact reference within statistics
    alone, culling and truncation on."""
    from test_hard_cases import assert_agrees, reference, small_radius

    from pbvr.addon import api
    from pbvr.addon.core import streaming
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -0.25), (1, 1, 0.25), n=(24, 24, 6), jitter=0.2)
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": 0.5 + 0.5 * pts[:, 0]})
    vol = api.import_volume(path, field="s", colormap="viridis",
                            opacity_points=[(0.0, 0.0), (0.5, 0.0), (0.5, 1.0), (1.0, 1.0)])
    cam = Camera("persp", position=[0.5, -1.2, 1.3], target=[0.5, 0.5, 0.0], up=[0, 0, 1], fov_deg=30,
                 width=48, height=48)
    api.set_scene_camera(scene, cam)
    defaults = scene.pbvr
    assert (defaults.repetition_level, defaults.subpixel_level, defaults.particle_radius,
            defaults.max_particles) == (32, 2, 0.0, 0)
    assert defaults.shading == "LAMBERT"
    image = api.render(scene)
    m = image.meta
    assert m["path"] == "streaming"
    assert m["culled_cells"] > 0.15 * len(tets) and m["truncated_cells"] > 0  # of ~len/2 opaque cells
    assert m["candidates"] < streaming.DEFAULT_CANDIDATE_BUDGET / 20
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0.0, 0.0), (0.5, 0.0), (0.5, 1.0),
                                                                         (1.0, 1.0)],
                                        unit_length=vol.pbvr_volume.unit_length)
    ref = reference(path, "s", tf, cam, ls=2, shading="lambert")
    defaults.particle_radius = small_radius(cam, factor=2.0, bounds=((-1.0, -1, -0.25), (1, 1, 0.25)))
    defaults.repetition_level = 8  # the same candidate count as the render above
    image = api.render(scene)
    assert image.meta["truncated_cells"] > 0 and image.meta["culled_cells"] > 0.15 * len(tets)
    assert_agrees(image, ref)
