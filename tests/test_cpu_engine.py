"""The CPU engine (core/cpu_engine.py, numba): the same process as the GPU's streaming path.

- against the exact reference (camera outside, near, inside the mesh) and the analytic constant
  opacity through hexahedra, wedges, pyramids and a mix with tetrahedra (two volumes);
- its in-kernel Poisson block counts against the Poisson law (mean, variance, frequencies);
- the same repetitions whatever the batches, and the same image for the same seed;
- bit for bit the GPU path's (llvmpipe here) with the GPU's block counts: every repetition's
  nearest depth and winner id per subpixel, and the ensemble's mean and M2 (unshaded); Lambert
  shading within float rounding of the GPU's normals (measured and bounded below).

The first run compiles the kernels (about 30 s on the 2-core machine, printed); later runs load
them from the numba cache (NUMBA_CACHE_DIR, else the source's __pycache__)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from conftest import assert_uniform_alpha, box_tets, save_tets
from test_streaming import _box_cells, _mesh, _read_uint, _reference_check

pytest.importorskip("numba", reason="numba is not installed (the CPU engine needs it)")


class Draw:
    """What the engine reads of a draw (ensemble.StreamDraw has the same fields)."""

    def __init__(self, volume, model_view, light=(0.0, 0.0, 1.0), radius=0.0):
        from pbvr.addon.core import streaming

        self.volume, self.model_view = volume, np.asarray(model_view, dtype=np.float64)
        self.light_object = np.asarray(light, dtype=np.float64)
        self.radius, self.optical_depth_cut, self.view, self.clip = radius, streaming.OPTICAL_DEPTH_CUT, None, None


_COMPILED = []


def _engine(draws, cam, ls=1, seed=5, shading="none", **kw):
    from pbvr.addon.core import cpu_engine

    if not _COMPILED:
        t0 = time.perf_counter()
        cpu_engine.kernels()
        e = cpu_engine.CpuEngine(draws, cam, ls, shading=shading, seed=seed, **kw)
        e.step(1)  # compiles (or loads from the cache) every kernel this test file uses on tetrahedra
        print(f"\nCPU engine kernels ready in {time.perf_counter() - t0:.1f} s (compile or cache load)")
        _COMPILED.append(True)
    return cpu_engine.CpuEngine(draws, cam, ls, shading=shading, seed=seed, **kw)


def _tet_scene(n=7, jitter=0.25):
    from pbvr.addon.core import streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=n, jitter=jitter)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.05), (1, 0.6)], unit_length=0.4)
    vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
    return mesh, tf, vol


@pytest.mark.parametrize("where", ["outside", "near", "inside", "ortho"])
def test_cpu_engine_matches_reference(where):
    """A jittered blob against the exact reference (the per-cell radius and culling near and inside
    the mesh, an orthographic view), error channel included: the mean within 4.5 standard errors,
    88-99.5% of the pixels within 2."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.reference import render_reference

    mesh, tf, vol = _tet_scene()
    cam = {"outside": C.frame_bounds(mesh.bounds, 40, 40),
           "near": C.Camera("persp", position=[0.4, -1.3, 0.3], target=[0, 0, 0], fov_deg=60, width=40, height=40),
           "inside": C.Camera("persp", position=[0.1, -0.4, 0.05], target=[0.2, 1.0, 0.1], fov_deg=70,
                              width=40, height=40),
           "ortho": C.Camera("ortho", position=[3, -2, 1.5], target=[0, 0, 0], ortho_scale=2.6, width=40, height=36),
           }[where]
    e = _engine([Draw(vol, cam.view_matrix(mesh.center))], cam, ls=1, seed=5)
    image, stats = e.render(96)
    assert stats["repetitions"] == 96 and image.meta["device"] == "cpu"
    ref = render_reference(mesh, mesh.scalar_field("s", None), tf, cam, shading="none")
    _reference_check(image, ref)


@pytest.mark.parametrize("kind", ["hex", "wedge", "pyramid", "mixed"])
def test_cpu_trilinear_cells_give_the_analytic_alpha(kind):
    """Jittered hexahedra, wedges, pyramids (and, mixed, with tetrahedra: two volumes into the same
    key images) at constant opacity: alpha through the box is 1 − (1 − α)^(2/u) at every pixel."""
    from pbvr.addon.core import streaming
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, cells, types = _box_cells(kind)
    if kind == "mixed":
        tp, tt = box_tets((1.2, -1, -1), (1.8, 1, 1), n=(1, 2, 2))
        cells = np.concatenate([cells, np.column_stack([np.full(len(tt), 4), tt + len(pts)]).ravel()])
        types = np.concatenate([types, np.full(len(tt), 10, np.uint8)])
        pts = np.vstack([pts, tp])
    by_type, at = {}, 0
    for t in types:  # the pyvista cell array to VolumeMesh's {type: (n, k)}
        k = int(cells[at])
        by_type.setdefault(int(t), []).append(cells[at + 1:at + 1 + k])
        at += k + 1
    conn = {t: np.array(v, np.int64) for t, v in by_type.items()}
    mesh = VolumeMesh(points=pts, cells=conn, cell_ids={t: np.arange(len(v)) for t, v in conn.items()},
                      point_data={"s": np.ones(len(pts))})
    alpha, unit = 0.25, 1.0
    tf = TransferFunction.from_colormap("grayscale", (0, 2), opacity=alpha, unit_length=unit)
    vols = streaming.StreamVolume.build_all(mesh, mesh.scalar_field("s", None), tf)
    assert len(vols) == (2 if kind == "mixed" else 1)
    cam = Camera("ortho", position=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.8, width=32, height=32)
    e = _engine([Draw(v, cam.view_matrix(mesh.center)) for v in vols], cam, ls=1, seed=3)
    image, _ = e.render(32)
    expect = 1.0 - (1.0 - alpha) ** (2.0 / unit)
    assert_uniform_alpha(image, expect)


def test_block_counts_are_poisson():
    """The in-kernel counts (inversion below Λ = 10, transformed rejection above) over 4000
    repetitions: mean and variance Λ within 5 standard errors, and the frequencies of each count
    against the Poisson law (chi-square, 5 sigma); other seeds and volumes give other counts."""
    from pbvr.addon.core import cpu_engine

    k = cpu_engine.kernels()
    lam = np.array([0.0, 0.3, 2.5, 9.9, 10.0, 47.0, 256.0, 3000.0])
    reps = 4000
    off = np.empty((reps, len(lam) + 1), np.int64)
    k.block_counts(lam, np.exp(-lam), 11, 0, reps, 0, off)
    n = np.diff(off, axis=1)
    assert np.all(n[:, 0] == 0)
    for b in range(1, len(lam)):
        L = lam[b]
        m, v = n[:, b].mean(), n[:, b].var(ddof=1)
        assert abs(m - L) < 5 * math.sqrt(L / reps), (L, m)
        assert abs(v - L) < 5 * math.sqrt((L + 2 * L * L) / reps), (L, v)  # Var(s²) of a Poisson sample
        kk = np.arange(int(L + 12 * math.sqrt(L) + 12))
        logp = kk * math.log(L) - L - np.array([math.lgamma(x + 1.0) for x in kk])
        expect = reps * np.exp(logp)
        seen = np.bincount(np.minimum(n[:, b], kk[-1]), minlength=len(kk))[:len(kk)]
        ok = expect > 5
        chi2 = float(np.sum((seen[ok] - expect[ok]) ** 2 / expect[ok]))
        dof = int(ok.sum())
        assert abs(chi2 - dof) < 5 * math.sqrt(2 * dof) + 5, (L, chi2, dof)
    # any range of repetitions gives the same counts; other seeds and volumes others
    part = np.empty((7, len(lam) + 1), np.int64)
    k.block_counts(lam, np.exp(-lam), 11, 100, 7, 0, part)
    assert np.array_equal(part, off[100:107])
    k.block_counts(lam, np.exp(-lam), 12, 100, 7, 0, part)
    assert not np.array_equal(part, off[100:107])
    k.block_counts(lam, np.exp(-lam), 11, 100, 7, 1, part)
    assert not np.array_equal(part, off[100:107])


def test_cpu_repetitions_do_not_depend_on_the_batches():
    """Repetitions in batches of 1, 3 and the engine's own: with the per-repetition Welford steps
    the same image bit for bit (the random streams are keyed by repetition); with the batches
    merged by Chan's formula (the default) the same to float32 rounding, with the exact steps'
    statistics; another seed gives another image."""
    from pbvr.addon.core import camera as C

    mesh, tf, vol = _tet_scene(n=5)
    cam = C.frame_bounds(mesh.bounds, 32, 24)
    mv = cam.view_matrix(mesh.center)
    runs = {True: [], False: []}
    for exact in (True, False):
        for reps_per_task, steps in ((None, [20]), (1, [1] * 20), (2, [3, 5, 12])):
            e = _engine([Draw(vol, mv)], cam, ls=2, seed=3, shading="lambert", reps_per_task=reps_per_task,
                        exact_welford=exact)
            for s in steps:
                e.step(s)
            runs[exact].append(e.image())
    a = runs[True][0]
    for r in runs[True][1:]:
        assert np.array_equal(a.rgba, r.rgba) and np.array_equal(a.error, r.error)
    for r in runs[False]:
        assert np.allclose(a.rgba, r.rgba, rtol=0, atol=1e-6)
        assert np.allclose(a.stats["M2"], r.stats["M2"], rtol=0, atol=1e-5)
        assert np.allclose(a.error, r.error, rtol=1e-4, atol=1e-7)
    other = _engine([Draw(vol, mv)], cam, ls=2, seed=4, shading="lambert").render(20)[0]
    assert not np.array_equal(a.rgba, other.rgba)
    assert abs(a.rgba[..., 3].mean() - other.rgba[..., 3].mean()) < 0.03


@pytest.mark.parametrize("case", ["tet", "tet_ortho", "tet_lambert", "hex"])
def test_cpu_engine_is_bit_equal_to_the_gpu_path(blender, case):
    """With the GPU's block counts and the same seed, every repetition has the GPU's nearest depth
    bits and winner id at every subpixel, in the same process as Blender's GPU module (llvmpipe:
    numba's LLVM and Mesa's side by side), and the ensemble (mean, M2, error, depth) is the GPU's
    bit for bit without shading. With Lambert shading the normal's float rounding differs on a few
    winners (the GPU's g/|g| and numba's): those colours differ by an ulp or two, the mean of
    6 repetitions by at most 4 ulp, on under 10% of the pixel channels (3.6% measured)."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import streaming
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.transfer_function import TransferFunction

    if case == "hex":
        pts, cells, _ = _box_cells("hex", n=5)
        hexes = cells.reshape(-1, 9)[:, 1:]
        mesh = VolumeMesh(points=pts, cells={12: hexes}, cell_ids={12: np.arange(len(hexes))},
                          point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
        tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.05), (1, 0.5)], unit_length=0.5)
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf, kind="hex")
    else:
        mesh, tf, vol = _tet_scene()
    cam = (C.Camera("ortho", position=[3, -2, 1.5], target=[0, 0, 0], ortho_scale=2.6, width=40, height=36)
           if case == "tet_ortho" else C.frame_bounds(mesh.bounds, 48, 40))
    shading = "lambert" if case in ("tet_lambert", "hex") else "none"
    light = np.array([0.3, 0.4, 0.866])
    reps = 6

    def fn():
        d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), light)
        near, far = cam.clip_range(mesh.bounds)
        r = ensemble.EnsembleRenderer([d], cam, near, far, 1, shading=shading, seed=7, max_tiles=1)
        out = []
        for _ in range(reps):
            r.step(1)
            out.append((_read_uint(r.t_depth, r.TW, r.TH)[:r.H, :r.W], _read_uint(r.t_id, r.TW, r.TH)[:r.H, :r.W]))
        return out, r.image(), d

    gpu_reps, gpu_img, d = gpu_context.run(fn)
    e = _engine([d], cam, 1, shading=shading, seed=7, counts="gpu")
    covered = 0
    for k in range(reps):
        e.step(1)
        key = e.keys[0].reshape(e.H, e.W)
        depth = (key >> np.uint64(32)).astype(np.uint32)
        ids = (key & np.uint64(0xFFFFFFFF)).astype(np.uint32)
        gd, gi = gpu_reps[k]
        assert np.array_equal(depth, gd), (k, int((depth != gd).sum()))
        assert np.array_equal(ids, gi), (k, int((ids != gi).sum()))
        covered += int((gi != streaming.NO_ID).sum())
    assert covered > 0.1 * reps * e.W * e.H
    img = e.image()
    finite = np.isfinite(gpu_img.depth)
    assert np.array_equal(finite, np.isfinite(img.depth)) and np.array_equal(img.depth[finite], gpu_img.depth[finite])
    if shading == "none":
        assert np.array_equal(img.rgba, gpu_img.rgba)
        assert np.array_equal(img.stats["M2"], gpu_img.stats["M2"]) and np.array_equal(img.error, gpu_img.error)
    else:
        diff = np.abs(img.rgba.astype(np.float64) - gpu_img.rgba)
        ulp = np.spacing(np.maximum(np.abs(gpu_img.rgba), np.abs(img.rgba)).astype(np.float32)).astype(np.float64)
        print(f"\nLambert: {np.mean(diff > 0):.1%} of pixel channels differ from the GPU's, at most "
              f"{float((diff / np.maximum(ulp, 1e-45)).max()):.1f} ulp")
        assert np.all(diff <= 4 * ulp)  # a colour 1-2 ulp off, carried through Welford's mean
        assert np.mean(diff > 0) < 0.1


def test_device_setting_picks_the_cpu_engine_and_says_why(scene, tmp_path, monkeypatch):
    """PBVR_DEVICE: cpu renders with the CPU engine (meta and EXR header say so), auto picks it on
    this machine's software rasteriser, and where the engine lacks something (stratified
    repetitions) auto takes the GPU with the reason while cpu is an error; the CPU engine's image
    agrees with the GPU's within their standard errors."""
    from pbvr.addon import api
    from pbvr.addon.render import cpu_device
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.2)
    path = save_tets(tmp_path / "blob.vtu", pts, tets, point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.05), (1, 0.5)], unit_length=0.5)
    api.import_volume(path, field="s", tf=tf, unit_length=0.5)
    api.set_scene_camera(scene, C.frame_bounds(np.array([[-1, -1, -1], [1, 1, 1.0]]), 32, 32))
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed = 48, 1, 2
    images = {}
    for dev in ("gpu", "cpu", "auto"):
        monkeypatch.setenv("PBVR_DEVICE", dev)
        images[dev] = api.render(scene)
        assert images[dev].meta["path"] == "streaming"
    assert images["gpu"].meta["device"] == "gpu" and images["cpu"].meta["device"] == "cpu"
    software = cpu_device.is_software(images["auto"].meta["device_reason"])
    assert images["auto"].meta["device"] == ("cpu" if software else "gpu"), images["auto"].meta["device_reason"]
    a, b = images["gpu"], images["cpu"]
    se = np.sqrt(a.error.astype(np.float64) ** 2 + b.error.astype(np.float64) ** 2)
    m = se[..., 3] > 0
    d = (b.rgba - a.rgba.astype(np.float64))[m]
    assert np.all(np.abs(d.mean(axis=0)) < 4.5 * np.sqrt(np.mean(se[m] ** 2, axis=0) / m.sum()))
    from pbvr.addon.core import exr

    exr.write_exr(str(tmp_path / "cpu.exr"), b)
    header = exr.read_exr(str(tmp_path / "cpu.exr"))[1]
    assert "cpu" in str(header["pbvr.device"]) and "device" in str(header["pbvr.device_reason"])
    s.sampling = "STRATIFIED"
    monkeypatch.setenv("PBVR_DEVICE", "auto")
    img = api.render(scene)
    assert img.meta["device"] == "gpu" and "stratified" in img.meta["device_reason"]
    monkeypatch.setenv("PBVR_DEVICE", "cpu")
    with pytest.raises(Exception, match="CPU engine cannot render this scene: stratified"):
        api.render(scene)


@pytest.mark.parametrize("where", ["outside", "near", "inside", "ortho", "radius", "node", "shift", "ortho_shift"])
def test_compiled_view_tables_equal_numpys(where):
    """cpu_engine.view_tables (culling, radius and optical-depth truncation compiled) gives the
    tables of streaming.view_tables exactly, on an opaque blob where the truncation drops cells;
    shifted windows (lens shift: off-axis frustum planes) included."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import cpu_engine, streaming
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = _mesh(n=8, jitter=0.25)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.9), (1, 0.99)], unit_length=0.05)
    cam = {"outside": C.frame_bounds(mesh.bounds, 40, 40),
           "near": C.Camera("persp", position=[0.4, -1.3, 0.3], target=[0, 0, 0], fov_deg=60, width=40, height=40),
           "inside": C.Camera("persp", position=[0.1, -0.4, 0.05], target=[0.2, 1.0, 0.1], fov_deg=70,
                              width=40, height=40),
           "ortho": C.Camera("ortho", position=[3, -2, 1.5], target=[0, 0, 0], ortho_scale=2.6, width=40, height=36),
           "radius": C.frame_bounds(mesh.bounds, 40, 40),
           "shift": C.Camera("persp", position=[0.4, -1.3, 0.3], target=[0, 0, 0], fov_deg=60, width=40, height=40,
                             shift_x=0.3, shift_y=-0.2),
           "ortho_shift": C.Camera("ortho", position=[3, -2, 1.5], target=[0, 0, 0], ortho_scale=2.6, width=40,
                                   height=36, shift_x=-0.25, shift_y=0.15),
           # the eye exactly on a node (the radius rule of the cells mostly behind the eye)
           "node": None}[where]
    radius = 0.02 if where == "radius" else 0.0
    if where == "node":
        eye = mesh.points[np.argmin(np.linalg.norm(mesh.points - mesh.center, axis=1))]
        cam = C.Camera("persp", position=eye, target=eye + [0.3, 1.0, 0.2], fov_deg=70, width=40, height=40)
    for kind in ("tet", "hex"):
        if kind == "hex":
            from pbvr.addon.core.mesh import VolumeMesh

            pts, cells, _ = _box_cells("hex", n=6)
            hexes = cells.reshape(-1, 9)[:, 1:]
            m = VolumeMesh(points=pts, cells={12: hexes}, cell_ids={12: np.arange(len(hexes))},
                           point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
        else:
            m = mesh
        vol = streaming.StreamVolume.build(m, m.scalar_field("s", None), tf, kind=kind)
        mv = cam.view_matrix(m.center)
        a = streaming.view_tables(vol, mv, cam.window, cam.type == "ortho", 2 * cam.width, radius)
        b = cpu_engine.view_tables(vol, mv, cam.window, cam.type == "ortho", 2 * cam.width, radius)
        # the cut drops cells (not from inside, where every cell is near the eye; the 6³ hexahedra are too few)
        assert a.n_truncated > 0 or kind == "hex" or where in ("inside", "node"), where
        for name in ("slots", "guide", "blocks", "block_lambda", "groups"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (kind, name)
        assert (a.n_culled, a.n_truncated, a.expected_particles) == (b.n_culled, b.n_truncated, b.expected_particles)
        if where.endswith("shift"):  # the shift moves the culling (else this case would test nothing new)
            c = streaming.view_tables(vol, mv, cam.half_extent, cam.type == "ortho", 2 * cam.width, radius)
            assert c.n_culled != a.n_culled, (kind, c.n_culled)


def test_compiled_kernels_are_cached_in_a_per_user_folder(tmp_path):
    """Without NUMBA_CACHE_DIR the kernels' numba cache is the per-user folder ($XDG_CACHE_HOME/pbvr/numba
    here); NUMBA_CACHE_DIR wins; in a process with bpy, use_extension_cache takes the extension's user
    folder, or the per-user one where the package is no installed extension (bpy as a module here)."""
    import os
    import subprocess
    import sys

    child = """
import os, sys
from pbvr.addon.core import cpu_engine
k = cpu_engine.kernels()
print(k.splat_batch._cache._cache_path)
print(k.cell_pass._cache._cache_path)
"""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    out = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, check=True).stdout
    want = str(tmp_path / "xdg" / "pbvr" / "numba")
    assert all(line.startswith(want) for line in out.split()), out
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    out = subprocess.run([sys.executable, "-c", child], env=env, capture_output=True, text=True, check=True).stdout
    assert all(line.startswith(str(tmp_path / "mine")) for line in out.split()), out
    del env["NUMBA_CACHE_DIR"]
    ext = """
import bpy
from pbvr.addon.render import cpu_device
from pbvr.addon.core import cpu_engine
print(cpu_device.use_extension_cache("pbvr"))
print(cpu_engine.kernels().block_counts._cache._cache_path)
"""
    r = subprocess.run([sys.executable, "-c", ext], env=env, capture_output=True, text=True)
    if "No module named 'bpy'" in r.stderr:
        print("bpy is not in this environment: the extension's folder is not checked")
        return
    assert r.returncode == 0, r.stderr[-2000:]
    folder, path = r.stdout.split()[-2:]
    assert folder == want and path.startswith(want), r.stdout
