"""Stratified repetitions on the streaming path (issue 12 §1): every repetition is still exactly a
Poisson process (block counts and per-cell counts against Poisson by chi-square), the ensemble is
unbiased against the exact reference, the group-based standard error is calibrated against the
spread of independent renders, variance drops where theory says it should, and repetitions are
the same whatever the dispatch or the range they are rendered in."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import table_lambda
from test_hard_cases import assert_agrees
from test_streaming import _mesh


def _tables(lam):
    """ViewTables with one block per given Λ (only the counts are drawn from them)."""
    from pbvr.addon.core import streaming

    lam = np.asarray(lam, dtype=np.float64)
    n = len(lam)
    blocks = np.zeros((n, 4), np.float32)
    blocks[:, 0], blocks[:, 1], blocks[:, 2] = np.arange(n), 1, lam
    return streaming.ViewTables(np.zeros((n, 4), np.float32), np.array([0, n]), np.zeros(n, np.float32), blocks,
                                lam, float(lam.sum()), 1.0, True, 0, 1.0)


def _poisson_chi2(counts, lam):
    """Chi-square of counts against Poisson(lam), classes with ≥ 5 expected (tails pooled); (chi2, dof)."""
    n = len(counts)
    kmax = int(lam + 8 * math.sqrt(lam) + 10)
    ks = np.arange(kmax + 1)
    logp = ks * math.log(lam) - lam - np.array([math.lgamma(k + 1.0) for k in ks])
    p = np.exp(logp)
    obs = np.bincount(np.minimum(counts, kmax), minlength=kmax + 1).astype(np.float64)
    p[-1] = max(1.0 - p[:-1].sum(), 0.0)
    # pool classes from both ends until every class expects ≥ 5
    cls_o, cls_e, acc_o, acc_e = [], [], 0.0, 0.0
    for o, e in zip(obs, p * n):
        acc_o, acc_e = acc_o + o, acc_e + e
        if acc_e >= 5:
            cls_o.append(acc_o)
            cls_e.append(acc_e)
            acc_o = acc_e = 0.0
    cls_o[-1] += acc_o
    cls_e[-1] += acc_e
    o, e = np.array(cls_o), np.array(cls_e)
    return float(np.sum((o - e) ** 2 / e)), len(o) - 1


def test_each_repetition_block_counts_are_poisson_and_groups_are_stratified():
    """Block counts of stratified repetitions: for every position i in the group, the counts over
    1500 groups against Poisson(Λ) (chi-square per position, summed over the 16 positions within
    5 sigma, and no position beyond p ≈ 1e-6), and the group sums far less variable than 16
    independent counts (a Latin hypercube of the count)."""
    lam = np.array([0.05, 0.8, 6.0, 256.0])
    G, groups = 16, 1500
    v = _tables(lam)
    off = v.offsets(7, 0, G * groups, sampling="stratified", strata=G)
    n = np.diff(off, axis=1).reshape(groups, G, len(lam))
    for b, l in enumerate(lam):
        tests = [_poisson_chi2(n[:, i, b], l) for i in range(G)]
        chi2, dof = sum(t[0] for t in tests), sum(t[1] for t in tests)
        assert abs(chi2 - dof) < 5 * math.sqrt(2 * dof), (l, chi2, dof)
        assert all(c < d + 8 * math.sqrt(2 * d) + 12 for c, d in tests), (l, tests)
        # the group sums: independent counts would give Var = G·Λ
        ratio = n[:, :, b].sum(axis=1).var() / (G * l)
        assert ratio < {0.05: 0.4, 0.8: 0.15, 6.0: 0.1, 256.0: 0.05}[l], (l, ratio)
    # repetitions of different groups stay independent: correlation of consecutive group sums ≈ 0
    s = n[:, :, 3].sum(axis=1)
    assert abs(np.corrcoef(s[1:], s[:-1])[0, 1]) < 4 / math.sqrt(groups)


def test_offsets_of_a_range_are_those_of_the_whole():
    """Repetitions [first, first + count) have the counts a render of all of them draws (parts merge)."""
    v = _tables([0.3, 12.0, 300.0])
    whole = v.offsets(3, 0, 80, volume_index=1, sampling="stratified", strata=16)
    for first, count in ((0, 1), (5, 20), (16, 16), (37, 43)):
        part = v.offsets(3, first, count, volume_index=1, sampling="stratified", strata=16)
        assert np.array_equal(part, whole[first:first + count])
    other = v.offsets(3, 0, 80, volume_index=2, sampling="stratified", strata=16)
    assert not np.array_equal(other, whole)


@pytest.mark.parametrize("first, n", [(0, 96), (3, 101)])
def test_grouped_error_formula_on_simulated_groups(first, n):
    """grouped_standard_error against the true standard error of a mean of correlated repetitions
    (numpy: stratified uniforms through a nonlinear map, 4000 trials): calibrated with complete
    groups only, conservative with a partial group (its repetitions counted as independent)."""
    from pbvr.addon.core import streaming

    rng = np.random.default_rng(0)
    G, trials = 8, 4000
    ks = np.arange(first, first + n)
    u = np.empty((trials, n))
    for g in np.unique(ks // G):
        sel = ks // G == g
        perm = np.argsort(rng.random((trials, G)), axis=1)[:, ks[sel] - g * G]
        u[:, sel] = (perm + rng.random((trials, sel.sum()))) / G
    x = u ** 2
    complete, rest = streaming.group_counts(first, n, G)
    assert complete == 12 and rest == n - 96
    means = x.mean(axis=1)
    m2 = ((x - means[:, None]) ** 2).sum(axis=1)
    inner = (ks >= (first + G - 1) // G * G) & (ks < (first + n) // G * G)
    gm = x[:, inner].reshape(trials, complete, G).mean(axis=2)
    gm2 = ((gm - gm.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    # the trials as the pixels of a 40 × 100 image (the ratio to the independent formula is pooled
    # over 8 × 8 blocks of it)
    se = streaming.grouped_standard_error(m2.reshape(40, 100), gm2.reshape(40, 100), n, complete, G)
    se = se.astype(np.float64).ravel()
    ratio = np.mean(se ** 2) / means.var()
    if rest == 0:
        assert 0.9 < ratio < 1.1, ratio
    else:
        assert 1.0 < ratio < 2.5, ratio
    assert np.mean(m2 / ((n - 1) * n)) / means.var() > 8  # the per-repetition formula: far too large


def _renderer(mesh, tf, cam, sampling, seed=1, radius=0.0, strata=8, max_tiles=64, ls=1, features=False):
    from pbvr.addon.render import ensemble
    from pbvr.addon.core import streaming

    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
    d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]), radius=radius)
    near, far = cam.clip_range(mesh.bounds)
    return ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=seed, max_tiles=max_tiles,
                                     sampling=sampling, strata=strata, features=features), vol, d


def test_each_repetition_cell_counts_are_poisson(blender):
    """Candidates per cell through the kernels (candidates_of), one repetition from each of 48
    groups (all positions in the group used), against R·λ_c: chi-square over cells; and the
    thinning keeps E[particles]."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=7, jitter=0.35, field=lambda p: 0.5 + 0.5 * np.sin(3 * p[:, 0]) * np.cos(2 * p[:, 1]))
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.02), (0.6, 0.5), (1, 0.1)],
                                        unit_length=0.5)
    cam = C.frame_bounds(mesh.bounds, 48, 48)
    G, reps = 16, 48

    def fn():
        r, vol, d = _renderer(mesh, tf, cam, "stratified", strata=G)
        v = d.view
        lam = table_lambda(v, vol.n_cells)
        counts = np.zeros(vol.n_cells)
        accepted = 0
        for g in range(reps):  # repetition g·G + (g mod G): independent of each other, every i used
            c = r.candidates_of(g * G + g % G)
            counts += np.bincount(c["cell"], minlength=vol.n_cells)
            accepted += int(c["accepted"].sum())
        return counts, lam * reps, accepted, v.expected_particles * reps

    counts, expect, accepted, exp_particles = gpu_context.run(fn)
    ok = expect > 5
    assert ok.sum() > 500
    chi2 = float(np.sum((counts[ok] - expect[ok]) ** 2 / expect[ok]))
    dof = int(ok.sum())
    assert abs(chi2 - dof) < 5 * math.sqrt(2 * dof), (chi2, dof)
    assert counts[expect == 0].sum() == 0
    assert abs(accepted - exp_particles) < 5 * math.sqrt(exp_particles) + 2e-3 * exp_particles


def test_stratified_ensemble_matches_the_exact_reference(blender):
    """256 stratified repetitions (32 groups of 8) of a jittered blob against the exact reference:
    |z| < 3 for the mean alpha error, and assert_agrees (every channel's mean within 4 SE, 85-99.5%
    of covered pixel channels within 2 estimated SE) with the group-based error."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=6, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    cam = C.frame_bounds(mesh.bounds, 24, 24)
    image = gpu_context.run(lambda: _renderer(mesh, tf, cam, "stratified", seed=5, strata=8)[0].render(256)[0])
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    image.meta.update(repetition_level=256, subpixel_level=1)
    d = image.rgba[..., 3].astype(np.float64) - ref.rgba[..., 3]
    z = d.mean() / math.sqrt(np.mean(image.error[..., 3].astype(np.float64) ** 2) / d.size)
    assert abs(z) < 3, z
    assert_agrees(image, ref)


@pytest.fixture(scope="module")
def seeds_big_particles(blender):
    """16 seeds × {independent, stratified} × 64 repetitions (8 groups of 8) of a blob drawn with
    particles of radius 0.4 (a fifth of the box): few candidates, each covering many pixels, where
    the stratified counts and positions decide most of a pixel's hits (the regime of PBVR.md §7)."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=6, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.3)], unit_length=0.4)
    cam = C.frame_bounds(mesh.bounds, 20, 20)

    def fn():
        out = {}
        for s in ("independent", "stratified"):
            imgs = [_renderer(mesh, tf, cam, s, seed=seed, radius=0.4)[0].render(64)[0] for seed in range(16)]
            out[s] = (np.array([i.rgba for i in imgs], np.float64), np.array([i.error for i in imgs], np.float64))
        return out

    return gpu_context.run(fn)


def test_group_based_error_is_calibrated(seeds_big_particles):
    """The group-based standard error of each render against the spread of 16 renders with other
    seeds (the truth): mean estimated variance / observed variance in [0.8, 1.25], per pixel
    channel; the per-repetition formula would overstate it."""
    x, se = seeds_big_particles["stratified"]
    covered = x.mean(axis=0)[..., 3] > 0.02
    observed = x.var(axis=0, ddof=1)[covered]  # (pixels, 4)
    estimated = (se ** 2).mean(axis=0)[covered]
    ratio = estimated.mean() / observed.mean()
    assert 0.8 < ratio < 1.25, ratio
    # per pixel: the renders' deviations from the mean of the 16, in their own SE (t with 7 dof)
    z = np.abs(x - x.mean(axis=0))[:, covered] / np.maximum(se[:, covered], 1e-6) / math.sqrt(15 / 16)
    assert 0.85 < np.mean(z <= 2) < 0.97, np.mean(z <= 2)


def test_stratified_variance_drops_against_independent(seeds_big_particles):
    """At equal M (64) the variance of a pixel's mean over 16 seeds, stratified/independent: alpha
    below 0.8 and the mean over RGBA below 0.85 (measured 0.71, 0.88, 0.75, 0.71 for R, G, B, A;
    at the default half-subpixel radius it is about 1.0, see bench/results/sampling.md)."""
    xi, _ = seeds_big_particles["independent"]
    xs, _ = seeds_big_particles["stratified"]
    covered = xi.mean(axis=0)[..., 3] > 0.02
    ratio = xs.var(axis=0, ddof=1)[covered].mean(axis=0) / xi.var(axis=0, ddof=1)[covered].mean(axis=0)
    print("stratified / independent variance (R, G, B, A):", np.round(ratio, 3))
    assert ratio[3] < 0.8 and ratio.mean() < 0.85, ratio
    # and both are unbiased against each other
    d = xs.mean(axis=0)[covered] - xi.mean(axis=0)[covered]
    se = np.sqrt((xs.var(axis=0, ddof=1)[covered] + xi.var(axis=0, ddof=1)[covered]) / 16)
    assert abs(d[:, 3].mean() / math.sqrt(np.mean(se[:, 3] ** 2) / len(se))) < 4


def test_same_seed_same_image_whatever_the_dispatch_and_range(blender):
    """Stratified renders are bit-equal for other dispatch sizes, and a part [8, 24) equals the same
    part rendered in other dispatches (one with the denoising features, which bind the most
    images); another sampling or seed gives another image."""
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=5)
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (1, 0.5)], unit_length=0.4)
    cam = C.frame_bounds(mesh.bounds, 24, 24)

    def fn():
        out = []
        for tiles, first in ((64, 0), (3, 0), (64, 8), (5, 8)):
            r = _renderer(mesh, tf, cam, "stratified", seed=3, max_tiles=tiles, ls=2, features=tiles == 5)[0]
            r.first_repetition = first
            im = r.render(16)[0]
            out.append((im.rgba.copy(), im.error.copy()))
        out.append((_renderer(mesh, tf, cam, "independent", seed=3, ls=2)[0].render(16)[0].rgba, None))
        return out

    runs = gpu_context.run(fn)
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert np.array_equal(runs[2][0], runs[3][0]) and np.array_equal(runs[2][1], runs[3][1])
    assert not np.array_equal(runs[0][0], runs[2][0]) and not np.array_equal(runs[0][0], runs[4][0])


def test_cli_sampling_is_recorded_and_checked(tmp_path):
    """render --sampling stratified --strata 8: the summary and the EXR header say so, the image
    differs from the independent one of the same seed (same scene, same mean within statistics);
    --path stored and a bad --strata are one-line errors."""
    import json

    from conftest import DEMO, run_cli
    from pbvr.addon.core import exr

    common = ("--field", "density", "--size", 32, 24, "--lr", 16, "--ls", 1, "--opacity", 0.3,
              "--unit-length", 0.1, "--path", "streaming")
    out = {}
    for sampling in ("independent", "stratified"):
        path = tmp_path / f"{sampling}.exr"
        rc, stdout, stderr = run_cli("render", DEMO, *common, "--sampling", sampling, "--strata", 8, "--out", path)
        assert rc == 0, stderr
        summary = json.loads(stdout.strip().splitlines()[-1])
        chans, header = exr.read_exr(str(path))
        assert summary["sampling"] == header["pbvr.sampling"] == sampling
        assert (summary["strata"], header.get("pbvr.strata")) == ((8, 8) if sampling == "stratified" else (None, None))
        out[sampling] = (chans, header)
    a, b = out["independent"][0], out["stratified"][0]
    assert not np.array_equal(a["A"], b["A"])
    se = math.sqrt(np.mean(a["error.A"].astype(np.float64) ** 2 + b["error.A"] ** 2) / a["A"].size)
    assert abs(float(a["A"].mean()) - float(b["A"].mean())) < 5 * se + 1e-4
    assert out["independent"][1]["pbvr.scene_hash"] != out["stratified"][1]["pbvr.scene_hash"]
    for bad in (("--sampling", "stratified", "--path", "stored"), ("--sampling", "stratified", "--strata", 300)):
        args = [x for x in common if x not in ("--path", "streaming")]
        rc, stdout, stderr = run_cli("render", DEMO, *args, *bad, "--out", tmp_path / "bad.exr")
        assert rc == 2 and len(stderr.strip().splitlines()) == 1, stderr


def test_stratified_parts_merge_to_the_single_render(scene):
    """Parts [0, 5) and [5, 32) of a stratified render (G = 4: 8 complete groups) through Blender's
    engine merge to the single render's mean and M2 (float rounding): their repetitions are the
    whole render's. The merged error is the per-repetition formula (the group statistics do not
    travel with parts: conservative), the single render's the group-based one."""
    from pbvr.addon import api
    from pbvr.addon.core import merge
    from pbvr.addon.core.camera import frame_bounds
    from pbvr.addon.core.mesh import read_mesh

    from conftest import DEMO

    api.import_volume(DEMO, field="density", opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    api.set_scene_camera(scene, frame_bounds(read_mesh(DEMO).bounds, 24, 24), offset=read_mesh(DEMO).center)
    s = scene.pbvr
    s.render_path, s.subpixel_level, s.sampling, s.strata = "STREAMING", 1, "STRATIFIED", 4

    def render(first, count):
        s.first_repetition, s.repetition_level = first, count
        api.STATE.results.clear()
        return api.render(scene)

    whole = render(0, 32)
    assert whole.meta["sampling"] == "stratified" and whole.meta["strata"] == 4
    parts = [merge.Part.from_image(f"p{k}", render(k, n)) for k, n in ((0, 5), (5, 27))]
    assert len({p.header["pbvr.scene_hash"] for p in parts}) == 1
    merged = merge.merge(parts)
    np.testing.assert_allclose(merged.rgba, whole.rgba, rtol=0, atol=2e-7)
    np.testing.assert_allclose(merged.stats["M2"], whole.stats["M2"], rtol=1e-5, atol=4e-7)
    per_rep = np.sqrt(np.maximum(whole.stats["M2"].astype(np.float64), 0) / (31 * 32))
    np.testing.assert_allclose(merged.error, per_rep, rtol=1e-5, atol=1e-8)
    assert not np.allclose(whole.error, per_rep)  # the single render's error is the group-based one
