"""The native CPU engine: streaming O-PBR compiled with numba, for machines without a GPU.

:class:`CpuEngine` renders the streaming path's volumes (``core/streaming.py``'s tables, the same
ones the GPU kernels read) on the CPU, the same process as the GPU: the same counter-based random
streams, cell choice, point, thinning, radius, culling and optical-depth truncation, the same
nearest-first rule with its ties, and Welford's mean and M2 with the same error channel
(``core/cpu_kernels.py`` has the kernels and says how they are laid out for the CPU).

``counts``: ``"hash"`` (default) draws each block's Poisson count inside the kernel from the hash
(:func:`cpu_kernels.block_counts`): an exact Poisson process, a different draw from the GPU's;
``"gpu"`` takes the GPU path's counts (``ViewTables.offsets``, numpy) and accumulates with the
GPU's float32 Welford steps, so that with the same seed a render is the GPU's, repetition for
repetition and bit for bit (tests/test_cpu_engine.py; Lambert shading within a few ulp). With
``"hash"`` a batch's repetitions are merged into the mean and M2 at once (Chan's formula, float64
sums): the same statistics to float32 rounding, without a division per repetition.

What it does not do (yet): clip regions, surfaces and lines, stratified repetitions, opacity from
another field or an expression, the denoiser's feature passes, I-PBR: :func:`unsupported` says
which, for the caller to fall back with the reason.

The numba cache (``cache=True``): the compiled kernels are kept under ``NUMBA_CACHE_DIR`` where it
is set, else the folder given to :func:`set_cache_dir` before the first render (in Blender the
extension's user folder, ``cpu_device.use_extension_cache``), else :func:`default_cache_dir`, so
later processes load them instead of compiling. No bpy here.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from . import streaming
from .accumulation import EnsembleImage, rms_error, standard_error
from .camera import window_of
from .shading import AMBIENT

NO_HIT_DEPTH = 3.0e38  # the GPU path's "no hit" depth (gpu_renderer.NO_HIT_DEPTH)
# repetitions one thread makes together, block by block (more: a block's cells are reused by more
# candidates while in cache; measured 190 ns per candidate at 2, 128 at 8, 113 at 32 with one thread
# at 1M tets, 256²), as many as fit IMAGE_BUDGET of key and colour images per thread, at most 32
IMAGE_BUDGET = 24 << 20
MAX_REPS_PER_TASK = 32
COUNT_MODES = ("hash", "gpu")
TF_GUIDE_BINS = 1024  # bins of the TF knots' guide table
CACHE_ENV = "NUMBA_CACHE_DIR"
_KERNELS = None


def default_cache_dir() -> str:
    """The per-user folder for the compiled kernels outside Blender: %LOCALAPPDATA%\\pbvr\\numba
    (Windows), ~/Library/Caches/pbvr/numba (macOS), $XDG_CACHE_HOME/pbvr/numba or ~/.cache/pbvr/numba."""
    if sys.platform == "win32":
        root = os.environ.get("LOCALAPPDATA") or os.path.join(os.path.expanduser("~"), "AppData", "Local")
    elif sys.platform == "darwin":
        root = os.path.join(os.path.expanduser("~"), "Library", "Caches")
    else:
        root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "pbvr", "numba")


def set_cache_dir(path: str) -> bool:
    """Keep numba's compiled kernels under ``path`` (before the kernels are first imported); False
    (numba's own place kept) where the folder cannot be made."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    os.environ[CACHE_ENV] = path
    if "numba" in sys.modules:  # numba reads the variable when imported; later, its config
        sys.modules["numba"].config.CACHE_DIR = path
    return True


def available() -> str | None:
    """None where numba imports, else why the CPU engine cannot run."""
    try:
        import numba  # noqa: F401
    except ImportError as e:
        return f"numba is not installed ({e})"
    return None


def kernels():
    """The compiled kernels module (imported, and compiled or loaded from the cache, on first use)."""
    global _KERNELS
    if _KERNELS is None:
        if not os.environ.get(CACHE_ENV):  # not set by the user or the extension: the per-user folder
            set_cache_dir(default_cache_dir())
        from . import cpu_kernels

        _KERNELS = cpu_kernels
    return _KERNELS


def unsupported(draws, surfaces=(), sampling: str = "independent", features: bool = False,
                method: str = "opbr") -> str | None:
    """Why the CPU engine cannot render this scene, or None."""
    why = available()
    if why:
        return why
    if method != "opbr":
        return f"method {method} (the CPU engine draws particles only)"
    if sampling != "independent":
        return "stratified repetitions"
    if features:
        return "the denoiser's feature passes"
    if surfaces:
        return "surfaces or lines in the scene"
    if len(draws) > streaming.MAX_VOLUMES:
        return f"{len(draws)} volumes"
    for d in draws:
        v = d.volume
        if d.clip is not None and len(d.clip):
            return "clip planes or boxes"
        if v.color_nodes is not None or v.opacity_nodes is not None:
            return "opacity from another field than the colour"
    return None


def view_tables(vol, model_view: np.ndarray, half_extent: tuple[float, float], ortho: bool, width: int,
                radius: float = 0.0, optical_depth_cut: float = streaming.OPTICAL_DEPTH_CUT) -> streaming.ViewTables:
    """:func:`streaming.view_tables` (no clip region, nothing excluded) compiled and parallel: the
    per-cell frustum culling, radius and optical-depth truncation (:func:`cpu_kernels.cell_pass`),
    the visible cells' rates and slots (:func:`cpu_kernels.visible_rates`), the blocks
    (:func:`cpu_kernels.block_starts`) and their fractions and guide tables
    (:func:`cpu_kernels.block_fractions`); numpy does the node transform and the few sums whose
    order it fixes (pairwise): the same tables, bit for bit (tests/test_cpu_engine.py). It serves
    both devices (``cpu_device.view_tables``)."""
    k_ = kernels()
    mv = np.asarray(model_view, dtype=np.float64)
    hx, hy, cx, cy = window_of(half_extent)
    s = float(np.cbrt(abs(np.linalg.det(mv[:3, :3])))) or 1.0
    constant = radius > 0
    k = float(radius) * s if constant else hx / float(width)
    pv = vol.nodes[:, :3].astype(np.float64) @ mv[:3, :3].T + mv[:3, 3]
    n = vol.n_cells
    ext, od_positive = _volume_constants(vol)
    z_floor = 1e-4 * max(float(ext) * s, 1e-300)
    truncate = optical_depth_cut > 0 and od_positive
    taus, dl = streaming.interior_depths(vol) if truncate else (np.zeros(0), np.zeros((n, 0), np.float32))
    truncate = truncate and _any_depth(vol, dl)
    state = np.empty(n, np.int8)
    rc = np.empty(n, np.float64)
    conn = vol.cell_nodes.reshape(n, -1)
    if ortho:  # the side planes as streaming.frustum_distances makes them (no lens)
        planes = np.array([cx + hx, cx - hx, cy + hy, cy - hy, 1.0, 1.0, 1.0, 1.0])
    else:
        x1, x0, y1, y0 = cx + hx, cx - hx, cy + hy, cy - hy
        planes = np.array([x1, x0, y1, y0, math.sqrt(1.0 + x1 * x1), math.sqrt(1.0 + x0 * x0),
                           math.sqrt(1.0 + y1 * y1), math.sqrt(1.0 + y0 * y0)])
    k_.cell_pass(pv, conn, planes, k, z_floor, not (constant or ortho), ortho, vol.cell_od,
                 dl, np.asarray(taus, dtype=np.float64), float(optical_depth_cut), s, truncate, state, rc)
    vis = np.flatnonzero(state == 0)
    n_truncated = int(np.count_nonzero(state == 2))
    n_culled = int(streaming.n_active_cells(vol) - len(vis) - n_truncated)
    return streaming.sampling_tables(vol, vis, rc, s, k, constant or ortho, n_culled, n_truncated,
                                     fractions=_block_fractions, rates=_rates, starts=_starts)


def _volume_constants(vol):
    """(the nodes' largest extent, whether any cell's least optical depth is positive): per volume,
    kept on it (what view_tables would otherwise reduce over every node and cell per camera)."""
    c = getattr(vol, "_cpu_view_constants", None)
    if c is None:
        ext = np.ptp(vol.nodes[:, :3], axis=0).max() if len(vol.nodes) else 1.0
        c = (ext, bool(vol.cell_od_min.max(initial=0.0) > 0))
        vol._cpu_view_constants = c
    return c


def _any_depth(vol, dl) -> bool:
    c = getattr(vol, "_cpu_any_depth", None)
    if c is None or c[0] is not dl:
        c = (dl, bool(dl.any()))
        vol._cpu_any_depth = c
    return c[1]


def _rates(vol, vis, rc, s):
    nv = len(vis)
    slots = np.empty((nv, 4), np.float32)
    lam = np.empty(nv, np.float64)
    part = np.empty(nv, np.float64)
    hexa = vol.kind != "tet"
    jac = vol.cell_jacobian if hexa else np.zeros(0)
    kernels().visible_rates(vis, rc, vol.cell_volume, vol.cell_od_mean, vol.cell_od, jac, hexa,
                            vol.tf.unit_length * math.pi, s, slots, lam, part)
    return lam, float(np.sum(part)), slots


def _block_fractions(cum, lam, first, counts, block_lam):
    frac = np.empty(len(lam), np.float32)
    guide = np.empty(len(lam), np.int64)
    kernels().block_fractions(cum, lam, np.ascontiguousarray(first, dtype=np.int64),
                              np.ascontiguousarray(counts, dtype=np.int64), block_lam, frac, guide)
    return frac, guide


def _starts(lam, block_target, block_cells):
    cum = np.empty(len(lam), np.float64)
    first = kernels().block_starts(lam, cum, float(block_target), int(block_cells))
    return cum, first


class _Tables:
    """One volume's tables in the kernels' layout (integers as integers, rows contiguous)."""

    def __init__(self, d, W: int, window, ortho: bool):
        vol = d.volume
        if d.view is None:
            d.view = streaming.view_tables(vol, d.model_view, window, ortho, W, d.radius,
                                           optical_depth_cut=d.optical_depth_cut, clip=d.clip)
        v = d.view
        width = 4 if vol.kind == "tet" else 8
        self.nodes = np.ascontiguousarray(vol.nodes, dtype=np.float32)
        self.cells = np.ascontiguousarray(vol.cell_nodes.reshape(-1, width).astype(np.int32))
        self.cellval = (np.ascontiguousarray(vol.cell_values, dtype=np.float32) if vol.cell_values is not None
                        else np.zeros(0, np.float32))
        sl = v.slots
        self.slot_cell = np.ascontiguousarray(sl[:, 0].astype(np.int32))
        self.slot_frac = np.ascontiguousarray(sl[:, 1])
        self.slot_r = np.ascontiguousarray(sl[:, 2])
        self.slot_a = np.ascontiguousarray(sl[:, 3])
        self.guide = np.ascontiguousarray(v.guide.astype(np.int32))
        self.bfirst = np.ascontiguousarray(v.blocks[:, 0].astype(np.int32))
        self.bcount = np.ascontiguousarray(v.blocks[:, 1].astype(np.int32))
        self.block_lam = np.ascontiguousarray(v.block_lambda, dtype=np.float64)
        self.block_exp = np.exp(-self.block_lam)
        self.tf = np.ascontiguousarray(vol.tf_knots, dtype=np.float32)
        self.n_knots = int(vol.n_knots)
        self.tfg, self.tfsc = tf_guide(self.tf, self.n_knots)
        self.mv = np.ascontiguousarray(np.asarray(d.model_view, dtype=np.float64).astype(np.float32))
        self.light = np.ascontiguousarray(np.asarray(d.light_object, dtype=np.float64).astype(np.float32))
        self.is_hex = vol.kind != "tet"
        self.shades = np.zeros(0, np.float32)  # per slot Lambert factors (tetrahedra, node data, Lambert)
        if len(self.bfirst) >= 1 << 24:
            raise streaming.StreamingUnsupported(f"{len(self.bfirst):,} blocks (the CPU engine's count streams hold 2²⁴)")


def tf_guide(tf: np.ndarray, n: int, bins: int = TF_GUIDE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Per TF row, the knot at or before each of ``bins`` equal bins of [x_0, x_{n-1}] (taken at the
    bin before's lower edge, so that a scalar rounded into a neighbouring bin still starts at or
    before its own knot), and the float32 bins per unit scalar: the kernels start their knot scan
    there."""
    rows = tf.shape[0]
    guide = np.zeros((rows, bins), np.int32)
    scale = np.zeros(rows, np.float32)
    for r in range(rows):  # a few rows
        x = tf[r, :n, 0].astype(np.float64)
        span = x[-1] - x[0]
        if n < 2 or not span > 0:
            continue
        scale[r] = np.float32(bins / span)
        edges = x[0] + (np.arange(bins) - 1.0) * span / bins
        guide[r] = np.clip(np.searchsorted(x, edges, side="right") - 1, 0, n - 2)
    return guide, scale


def subpixel_rays(W: int, H: int, hx: float, hy: float, ortho: bool, wx: float = 0.0, wy: float = 0.0) -> np.ndarray:
    """(H, W, 3) float32 per subpixel (row 0 at the bottom): the unit direction of its centre ray
    (perspective) or its point on the image plane (orthographic), computed as coverage_d2 does;
    (wx, wy) the window's centre (lens shift)."""
    f = np.float32
    ndx = (np.arange(W, dtype=f) + f(0.5)) / f(W) * f(2.0) - f(1.0)
    ndy = (np.arange(H, dtype=f) + f(0.5)) / f(H) * f(2.0) - f(1.0)
    X, Y = np.meshgrid(ndx * f(hx) + f(wx), ndy * f(hy) + f(wy))
    out = np.empty((H, W, 3), np.float32)
    if ortho:
        out[..., 0], out[..., 1], out[..., 2] = X, Y, 0.0
        return out
    Z = np.full_like(X, -1.0)
    inv = f(1.0) / np.sqrt(X * X + Y * Y + Z * Z)
    out[..., 0], out[..., 1], out[..., 2] = X * inv, Y * inv, Z * inv
    return out


class CpuEngine:
    """The streaming ensemble on the CPU for one scene and camera: ``step(n)``, ``reset()``,
    ``image()``, ``render(lr)`` (the interface of ``ensemble.EnsembleRenderer``).

    ``draws``: objects with ``volume`` (:class:`streaming.StreamVolume`), ``model_view`` (4×4, local
    relative to the volume centre → view), ``light_object`` (unit light in local space), ``radius``,
    ``optical_depth_cut``, ``view`` (:class:`streaming.ViewTables` or None: built here) and ``clip``
    (``ensemble.StreamDraw`` is one). ``threads``: numba threads (default: numba's);
    ``reps_per_task``: repetitions per thread and pass over the blocks (default: from IMAGE_BUDGET);
    ``exact_welford``: the GPU's per-repetition Welford steps (default: with ``counts="gpu"``).
    """

    def __init__(self, draws, camera, subpixel_level: int, shading: str = "lambert", seed: int = 0,
                 counts: str = "hash", reps_per_task: int | None = None, threads: int | None = None,
                 exact_welford: bool | None = None):
        why = unsupported(draws)
        if why:
            raise streaming.StreamingUnsupported(f"the CPU engine cannot render this: {why}")
        if counts not in COUNT_MODES:
            raise ValueError(f"counts must be one of {', '.join(COUNT_MODES)}, not {counts!r}")
        import numba

        self.k = kernels()
        if threads:
            numba.set_num_threads(int(threads))
        self.threads = numba.get_num_threads()
        self.draws, self.seed, self.counts = draws, int(seed) & 0x7FFFFFFF, counts
        self.exact_welford = counts == "gpu" if exact_welford is None else bool(exact_welford)
        self.ls = int(subpixel_level)
        self.w, self.h = camera.width, camera.height
        self.W, self.H = self.w * self.ls, self.h * self.ls
        self.hx, self.hy, self.wx, self.wy = (float(np.float32(x)) for x in camera.window)
        self.ortho = camera.type == "ortho"
        self.lambert = shading == "lambert"
        per_rep = self.W * self.H * 20  # 8 B key + 12 B colour per subpixel
        self.R = max(1, int(reps_per_task) if reps_per_task else min(MAX_REPS_PER_TASK, IMAGE_BUDGET // per_rep))
        self.K = self.R * self.threads  # repetitions per batch
        self.first_repetition = 0
        t0 = time.perf_counter()
        self.tables = [_Tables(d, self.W, (self.hx, self.hy, self.wx, self.wy), self.ortho) for d in draws]
        self.ambient = ambient = np.float32(float(f"{AMBIENT:.6f}"))
        for t in self.tables:
            if self.lambert and not t.is_hex and len(t.cellval) == 0:
                t.shades = np.empty(len(t.slot_cell), np.float32)
                self.k.slot_shades(t.nodes, t.cells, t.slot_cell, t.light, ambient, t.shades)
        self.rays = subpixel_rays(self.W, self.H, self.hx, self.hy, self.ortho, self.wx, self.wy)
        self.keys = np.empty((self.K, self.W * self.H), np.uint64)  # depth bits << 32 | id per subpixel
        self.colimg = np.empty((self.K, self.W * self.H, 3), np.float32)  # the winners' colours
        self.setup_s = time.perf_counter() - t0
        self.reset()

    @property
    def expected_candidates(self) -> float:
        return float(sum(d.view.expected_candidates for d in self.draws))

    def reset(self) -> None:
        self.repetitions = 0
        self.candidates = 0
        self.mean = np.zeros((self.h, self.w, 4), np.float32)
        self.m2 = np.zeros((self.h, self.w, 4), np.float32)
        self.aux = np.full((self.h, self.w), NO_HIT_DEPTH, np.float32)
        self.subvar = np.zeros((self.h, self.w, 4), np.float32)

    def offsets(self, vi: int, k0: int, m: int) -> np.ndarray:
        """(m, n_blocks + 1) prefix sums of volume vi's block counts of repetitions [k0, k0 + m)."""
        t = self.tables[vi]
        if self.counts == "gpu":
            return self.draws[vi].view.offsets(self.seed, k0, m, vi)
        off = np.empty((m, len(t.bfirst) + 1), np.int64)
        self.k.block_counts(t.block_lam, t.block_exp, self.seed, k0, m, vi, off)
        return off

    def step(self, n: int, cancelled=None) -> None:
        """Add n repetitions, a batch of up to K (threads × reps_per_task) at a time."""
        done = 0
        while done < n:
            if cancelled is not None and cancelled():
                from .errors import PBVRError

                raise PBVRError("render cancelled")
            m = min(self.K, n - done)
            self._batch(self.repetitions, m)
            self.repetitions += m
            done += m

    def _batch(self, e0: int, m: int) -> None:
        kk = self.k
        k0 = self.first_repetition + e0
        offs = [self.offsets(vi, k0, m) for vi in range(len(self.draws))]
        limit = min(streaming.MAX_INDEX, 1 << streaming.ID_BITS)
        tops = [int(o[:, -1].max(initial=0)) for o in offs]
        if max(tops, default=0) >= limit:
            raise streaming.StreamingUnsupported(
                f"{max(tops):,} candidates in one repetition (the streaming ids hold at most {limit - 1:,}): "
                "raise the particle radius or lower the opacity")
        self.candidates += int(sum(int(o[:, -1].sum()) for o in offs))
        keys = self.keys[:m]
        R = min(self.R, -(-m // self.threads))  # a short batch still uses every thread
        cleared = False
        for vi, (t, off) in enumerate(zip(self.tables, offs)):
            if len(t.bfirst) == 0:
                continue
            kk.splat_batch(keys, self.colimg, off, R, t.nodes, t.cells, t.cellval, t.slot_cell, t.slot_frac,
                           t.slot_r, t.slot_a, t.guide, t.bfirst, t.bcount, t.tf, t.tfg, t.tfsc, t.n_knots,
                           streaming.TF_BINS, t.mv, t.light, self.lambert, self.ambient,
                           self.seed, k0, vi, t.is_hex, self.W, self.H, np.float32(self.hx), np.float32(self.hy),
                           np.float32(self.wx), np.float32(self.wy), self.ortho, self.rays, not cleared, t.shades)
            cleared = True
        if not cleared:
            keys.fill(np.uint64(kk.EMPTY_KEY))
        kk.accumulate(keys.view(np.uint32), keys.view(np.float32), self.colimg, self.ls, self.w, self.h, e0,
                      self.mean, self.m2, self.aux, self.subvar, self.exact_welford)

    def image(self) -> EnsembleImage:
        """The ensemble: mean, standard error, nearest depth (+inf where nothing was hit), rows top-down."""
        mean = self.mean[::-1].copy()
        m2 = self.m2[::-1].copy()
        subvar = self.subvar[::-1].copy()
        err = standard_error(m2, subvar, self.repetitions, self.ls)
        depth = self.aux[::-1].copy()
        depth[depth >= NO_HIT_DEPTH * 0.5] = np.inf
        stats = {"n": np.full(mean.shape, self.repetitions, np.float32), "mean": mean.copy(), "M2": m2,
                 "subvar": subvar if self.repetitions >= 1 and self.ls > 1 else np.zeros_like(m2)}
        meta = {"device": "cpu", "cpu_threads": self.threads, "cpu_counts": self.counts}
        return EnsembleImage(rgba=mean, error=err, depth=depth, meta=meta, stats=stats)

    def rms_error(self) -> float:
        return rms_error(standard_error(self.m2, self.subvar, self.repetitions, self.ls))

    def render(self, repetition_level: int, target_error: float = 0.0, max_repetitions: int = 1024,
               progress=None, cancelled=None) -> tuple[EnsembleImage, dict]:
        """Lr repetitions, or with ``target_error`` > 0 until the RMS standard error is ≤ it."""
        t0 = time.perf_counter()
        target = float(target_error) if target_error and target_error > 0 else 0.0
        cap = max(int(max_repetitions), int(repetition_level)) if target else int(repetition_level)
        next_check = int(repetition_level)
        while self.repetitions < cap:
            n = (next_check if target else cap) - self.repetitions
            self.step(max(1, min(n, self.K)), cancelled)
            if progress is not None:
                progress(self.repetitions / (cap if target else repetition_level))
            if target and self.repetitions >= next_check:
                e = self.rms_error()
                if e <= target:
                    break
                need = int(math.ceil(self.repetitions * (e / target) ** 2))
                next_check = min(cap, max(self.repetitions + 1, min(2 * self.repetitions, need)))
        image = self.image()
        dt = time.perf_counter() - t0
        stats = {"repetitions": self.repetitions, "candidates": self.candidates, "render_s": dt,
                 "per_repetition_s": dt / max(self.repetitions, 1), "rms_error": rms_error(image.error)}
        return image, stats
