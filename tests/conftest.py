"""Shared fixtures: paths, real data (skipped with the reason when missing), synthetic meshes, and
a Blender session reset to a factory scene around each test that uses it."""
from __future__ import annotations

import gc
import math
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REAL = os.environ.get("PBVR_REAL_DATA") or os.path.join(os.path.dirname(ROOT), "shared", "data", "real")
DEMO = os.path.join(ROOT, "assets", "demo.vtu")


REAL_SKIP = "real data missing"  # the reason's prefix: counted by pytest_terminal_summary


def real_file(name: str) -> str:
    """The path of a file of ../shared/data/real. Without that folder (a bare clone) the test is
    skipped, and the run's summary says how many were and why; where the folder exists, as in CI,
    a missing file is a failure, not a skip."""
    path = os.path.join(REAL, name)
    _REAL_TESTS.add(os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0])
    if not os.path.isdir(REAL):
        pytest.skip(f"{REAL_SKIP}: {REAL} is not laid out here")
    if not os.path.exists(path):
        pytest.fail(f"real data file {path} is missing from {REAL}", pytrace=False)
    return path


_REAL_TESTS: set[str] = set()  # node ids of the tests that asked for real data


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Where the real data are present, a test that used them and then skipped (for whatever
    reason) is reported as a failure: nothing that CI can run is skipped quietly."""
    outcome = yield
    rep = outcome.get_result()
    if rep.skipped and item.nodeid in _REAL_TESTS and os.path.isdir(REAL) and call.when in ("setup", "call"):
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        rep.outcome = "failed"
        rep.longrepr = f"a real-data test skipped although {REAL} is present: {reason}"


def pytest_terminal_summary(terminalreporter):
    """One line saying how many real-data tests were skipped and why (a clone without ../shared)."""
    skipped = [r for r in terminalreporter.stats.get("skipped", [])
               if isinstance(r.longrepr, tuple) and REAL_SKIP in str(r.longrepr[2])]
    if skipped:
        terminalreporter.write_line(
            f"pbvr: {len(skipped)} real-data tests skipped: {REAL} is missing (clone the project "
            f"beside ../shared/data/real to run them; CI has it)", yellow=True, bold=True)


# The Blender-facing tests: what `make test` runs on every supported Blender (the whole suite runs
# on the newest). A module is Blender-facing when it drives Blender's own objects: the render
# engine, the viewport, panels, transfer-function nodes, the compositor (denoise), Cycles, .blend
# files, the command line (which runs Blender) and the installed extension.
BLENDER_FACING = {
    "test_render_pbvr", "test_viewport", "test_viewport_legend", "test_panels", "test_tf_graph",
    "test_denoise", "test_cycles", "test_blend", "test_cli", "test_extension_package", "test_animation",
    "test_colour", "test_camera_settings", "test_eye_on_node", "test_line_colors", "test_import", "test_operator_poll", "test_cli_frames", "test_quality_presets", "test_opacity_curves",
}


def pytest_configure(config):
    config.addinivalue_line("markers", "blender: a Blender-facing test, run on every supported Blender")
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # A pytest-xdist worker receives its tests on a thread of its own (execnet's), and Python's
        # cyclic garbage collector runs on whichever thread happens to allocate; Blender aborts
        # when one of its objects is freed off the main thread (seen with bpy 4.5.18: "Fatal
        # Python error: Aborted" while garbage-collecting in execnet's thread). In a worker the
        # collector runs on the main thread only, after each test (pytest_runtest_teardown).
        gc.disable()


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # Collect what this test left, then freeze the survivors (modules, session fixtures,
        # Blender's own data) into the permanent generation, so that the next collection walks
        # only what the next test allocates instead of the whole heap again.
        gc.collect()
        gc.freeze()


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rpartition(".")[2] in BLENDER_FACING:
            item.add_marker(pytest.mark.blender)


@pytest.fixture
def real():
    return real_file


def box_tets(lo, hi, n=(4, 4, 4), jitter=0.0, seed=0):
    """A box split into tetrahedra (6 per hexahedron, conformal), optional interior jitter.

    Returns (points (m, 3), tets (k, 4)) with every tetrahedron positively oriented.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.linspace(lo[d], hi[d], n[d] + 1) for d in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    if jitter:
        h = (hi - lo) / np.asarray(n)
        inner = np.all((pts > lo + 1e-9) & (pts < hi - 1e-9), axis=1)
        rng = np.random.default_rng(seed)
        pts[inner] += rng.uniform(-jitter, jitter, (inner.sum(), 3)) * h
    i, j, k = np.meshgrid(*[np.arange(m) for m in n], indexing="ij")
    base = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)

    def node(ijk):
        return (ijk[:, 0] * (n[1] + 1) + ijk[:, 1]) * (n[2] + 1) + ijk[:, 2]

    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        cur = base.copy()
        ids = [node(cur)]
        for axis in perm:
            cur = cur.copy()
            cur[:, axis] += 1
            ids.append(node(cur))
        tets.append(np.stack(ids, axis=1))
    tets = np.concatenate(tets)
    e = pts[tets[:, 1:]] - pts[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3], tets[neg, 2].copy()
    return pts, tets


def save_tets(path, pts, tets, point_data=None, cell_data=None):
    import pyvista as pv

    cells = np.column_stack([np.full(len(tets), 4), tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(tets), 10, np.uint8), pts)
    for k, v in (point_data or {}).items():
        grid.point_data[k] = v
    for k, v in (cell_data or {}).items():
        grid.cell_data[k] = v
    grid.save(str(path))
    return str(path)


@pytest.fixture(scope="session")
def blender():
    """The bpy module with PBVR registered (one Blender per test session)."""
    bpy = pytest.importorskip("bpy", reason="bpy (Blender as a module) is not installed")
    import pbvr

    pbvr.register()
    return bpy


@pytest.fixture
def scene(blender):
    """A factory-empty scene around each test (like Molecular Nodes' test fixture)."""
    from pbvr.addon import api

    blender.ops.wm.read_factory_settings(use_empty=True)
    api.STATE.results.clear()
    yield blender.context.scene
    blender.ops.wm.read_factory_settings(use_empty=True)


def run_cli(*args, timeout=600):
    """Run ``python -m pbvr ARGS`` in a fresh process: (returncode, stdout, stderr)."""
    env = dict(os.environ)
    p = subprocess.run([sys.executable, "-m", "pbvr", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env)
    return p.returncode, p.stdout, p.stderr


def animation_frames(scene, folder, first: int, last: int) -> dict:
    """Frames first..last of an animation render (``bpy.ops.render.render(animation=True)``, what
    ``blender -b file.blend -a`` runs) as float32 EXR files in ``folder``: {frame: RGBA (h, w, 4)}."""
    import bpy

    from pbvr.addon.core.exr import read_exr

    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = os.path.join(str(folder), "f_")
    scene.frame_start, scene.frame_end = first, last
    scene.frame_set(first)
    bpy.ops.render.render(animation=True)
    out = {}
    for frame in range(first, last + 1):
        chans, _ = read_exr(os.path.join(str(folder), f"f_{frame:04d}.exr"))
        out[frame] = np.stack([chans[c] for c in "RGBA"], axis=-1)
    return out


class RecordingLayout:
    """Records the UILayout calls of a panel's draw() and checks them against Blender's RNA (the
    bpy module cannot open a window to draw the real panel)."""

    def __init__(self, calls):
        import bpy

        self.calls, self.rna = calls, bpy.types.UILayout.bl_rna.functions
        self.use_property_split, self.enabled = False, True

    def __getattr__(self, name):
        fn = self.rna.get(name)
        assert fn is not None, f"UILayout has no {name}"
        params = {p.identifier for p in fn.parameters}

        def call(*args, **kw):
            assert set(kw) <= params, (name, set(kw) - params)
            self.calls.append((name, args, kw))
            if name in ("prop", "template_color_ramp", "template_curve_mapping") and args:
                assert args[1] in args[0].bl_rna.properties.keys(), (name, args[1])
            if name == "operator":  # its properties are set on what it returns
                import types

                return types.SimpleNamespace()
            return RecordingLayout(self.calls) if name in ("row", "column", "box", "split") else None

        return call


# -- shared pieces of several test files ----------------------------------------------------------
def bit_flipped_post_vtk(tmp_path) -> str:
    """The real post.vtk with 1 to 40 bits flipped (seed 0): a corrupted binary legacy file that
    makes vtkUnstructuredGridReader segfault (found by tests/test_bad_input.py's fuzz)."""
    import random

    data = bytearray(open(real_file("post.vtk"), "rb").read())  # a loud skip without ../shared
    rng = random.Random(0)
    for _ in range(rng.randint(1, 40)):
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    bad = tmp_path / "flipped.vtk"
    bad.write_bytes(bytes(data))
    return str(bad)


def two_quads() -> list[dict]:
    """Two axis-aligned squares of surfaces (a red one at opacity 0.5 inside a box of half-size 1,
    a larger blue opaque one below it) as the renderers' surface dicts."""
    quads = [((0.0, 0.0, 0.15), 1.3, (0.9, 0.1, 0.1), 0.5), ((0.0, 0.0, -0.9), 1.8, (0.1, 0.2, 0.9), 1.0)]
    surfaces = []
    for (cx, cy, cz), h, col, a in quads:
        v = np.array([[cx - h, cy - h, cz], [cx + h, cy - h, cz], [cx + h, cy + h, cz], [cx - h, cy + h, cz]])
        surfaces.append({"vertices": v, "triangles": np.array([[0, 1, 2], [0, 2, 3]]),
                         "colors": np.tile([*col, a], (4, 1))})
    return surfaces


def add_quad_objects(scene, center) -> None:
    """:func:`two_quads` as mesh objects of ``scene`` (with their PBVR colour and opacity), moved
    by −``center`` (a scene recentred on the mesh)."""
    import bpy

    for k, q in enumerate(two_quads()):
        me = bpy.data.meshes.new(f"q{k}")
        me.from_pydata([tuple(v) for v in q["vertices"] - np.asarray(center)], [], [(0, 1, 2, 3)])
        obj = bpy.data.objects.new(f"q{k}", me)
        obj["pbvr_color"], obj["pbvr_opacity"] = [float(x) for x in q["colors"][0, :3]], float(q["colors"][0, 3])
        scene.collection.objects.link(obj)


def table_lambda(view, n_cells: int) -> np.ndarray:
    """λ_c, the expected particles per repetition of each cell, read back from a view table's block
    slots (streaming.ViewTables: the cumulative fractions of each block's λ)."""
    slots = view.slots[:, 0].astype(np.int64)
    frac = view.slots[:, 1].astype(np.float64)
    first, nb = view.blocks[:, 0].astype(np.int64), view.blocks[:, 1].astype(np.int64)
    prev = np.concatenate([[0.0], frac[:-1]])
    prev[first] = 0.0
    lam = np.zeros(n_cells)
    lam[slots] = (frac - prev) * np.repeat(view.block_lambda, nb)
    return lam


def assert_uniform_alpha(image, expect: float) -> None:
    """An image of uniform expected alpha ``expect``: its mean within 4.5 standard errors, and
    88 to 99.5 % of the pixels within 2 of their own."""
    a, se = image.rgba[..., 3].astype(np.float64), image.error[..., 3].astype(np.float64)
    se_mean = math.sqrt(np.mean(se ** 2) / a.size)
    assert abs(a.mean() - expect) < 4.5 * se_mean, (a.mean(), expect, se_mean)
    assert 0.88 < np.mean(np.abs(a - expect) <= 2 * se) < 0.995


def assert_same_mean(a, b, k: float = 4.0, atol: float = 1e-4) -> None:
    """Two images of one expectation: every channel's whole-image mean difference within ``k``
    standard errors (pixels correlated only over a particle's footprint, about a pixel) + ``atol``."""
    diff = a.rgba.astype(np.float64) - b.rgba
    se = np.sqrt(a.error.astype(np.float64) ** 2 + b.error.astype(np.float64) ** 2)
    for c in range(4):
        se_mean = math.sqrt(np.mean(se[..., c] ** 2) / se[..., c].size)
        assert abs(diff[..., c].mean()) < k * se_mean + atol, (c, diff[..., c].mean(), se_mean)
