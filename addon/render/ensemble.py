"""Streaming PBVR on the GPU: :class:`EnsembleRenderer`, the render loop.

Set up once for a scene and a camera, it keeps the volumes' tables (``core/streaming.py``) and
the ensemble's mean, M2 and depth images on the GPU (:class:`~.gpu_resources.TileImages`, shared
by its passes, :mod:`.ensemble_passes`; the kernels and textures: :mod:`.gpu_resources`).
``step(n)`` adds n repetitions, K at a time, each dispatch running the passes' stages:

1. surfaces and lines are rasterised into K tiles of one tiled image (stochastic transparency,
   repetition k in tile k), and the init pass starts each tile's depth at the surfaces' depth;
2. the splat pass makes every candidate of the K repetitions (one work group per tile and
   block) and keeps the nearest depth per subpixel by an atomic minimum (pass 0), then the
   smallest id among the candidates at that depth (pass 1);
3. the colour pass makes each winner again from its id and writes its shaded colour;
4. the accumulate pass folds the K tiles into the running mean and M2 (Welford), in order.

``sampling="stratified"`` draws the repetitions of each group of ``strata`` as a
Latin hypercube (``core/streaming.py`` explains it; each repetition is still exactly a Poisson
process); the accumulate pass then also keeps the Welford state of the group means, and the
standard error comes from the spread between groups (:func:`streaming.grouped_standard_error`).

Particles are never stored; the fixed cost of a repetition (clears, dispatches, state) is paid
once per K. K is the largest number of tiles that fits the texture size limit and
``TILE_BUDGET_BYTES`` (24 B per subpixel, 48 with surfaces), at most ``MAX_TILES``.

Needs a GPU context, like :mod:`gpu_renderer`: call it from ``RenderEngine.render()``.
"""
from __future__ import annotations

import atexit
import math
import time
import weakref
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..core import ipbr as ipbr_core
from ..core import streaming
from ..core.accumulation import EnsembleImage, rms_error, standard_error
from ..core.camera import Camera
from .ensemble_passes import AccumulatePass, Block, ParticlePass, SurfacePass
from .gpu_renderer import RenderCancelled, RenderStats, SurfaceDraw
from .gpu_resources import (GROUP, MAX_GROUPS, NO_HIT_DEPTH, SPLAT_GROUP, TABLES, StreamShaders,  # noqa: F401
                            TileImages, bind_shader, dispatch_groups, float_texture, kernel_key, read_texture,
                            table_texture)
from .ipbr_pass import IPBRPass

# the passes a method's entry in core.ipbr.METHOD_TABLE names: (method, I-PBR's cost ratio) -> a pass
PASSES = {"particles": lambda method, kappa: ParticlePass(), "ipbr": IPBRPass}

TILE_BUDGET_BYTES = 256 << 20
MAX_TILES = 64
DISPATCH_TARGET_S = 0.25  # aim for dispatches of about this long (cancelling, progress)


# textures of a StreamVolume's static tables (nodes, cells, TF, cell values, colour and opacity
# fields): the same for every camera, clip region and seed, so renderers of one volume share them
STATIC_TABLES = ("t_nodes", "t_cells", "t_tf", "t_cellval", "t_colnodes", "t_onodes")
_SHARED_TABLES: list = []  # weak references to the volumes that hold such textures


@atexit.register
def _free_shared_tables() -> None:
    """Drop the shared textures before Blender exits (registered after bpy's own exit handler, so
    run before it): a texture still alive then is reported as unfreed memory on stdout."""
    for ref in _SHARED_TABLES:
        vol = ref()
        if vol is not None:
            vol.gpu_tables = None
    _SHARED_TABLES.clear()


@dataclass
class StreamDraw:
    """One volume on the streaming path."""

    volume: streaming.StreamVolume
    model_view: np.ndarray  # (4, 4) float64: local (relative to the volume centre) -> view
    light_object: np.ndarray  # (3,) unit light direction in local space
    radius: float = 0.0  # 0: automatic (half a subpixel at each cell's far side)
    optical_depth_cut: float = streaming.OPTICAL_DEPTH_CUT
    view: streaming.ViewTables | None = None
    textures: dict = field(default_factory=dict)
    # the clip region (core/clipping.ClipRegion) in the volume's local frame, relative to its
    # centre: candidates outside it are rejected by position; None: no clipping
    clip: object = None
    ipbr: object = None  # core.ipbr.PairTables of the cells drawn by I-PBR (method ipbr/hybrid), else None


class EnsembleRenderer:
    """The streaming ensemble for one scene and camera: ``step(n)``, ``reset()``, ``image()``."""

    @classmethod
    def of(cls, draws: list[StreamDraw], camera: Camera, near: float, far: float, options, **kw) -> "EnsembleRenderer":
        """The renderer of a scene's render settings (``options``: core.settings.Options: the
        subpixel level, shading, seed, sampling, strata and method); ``kw``: the rest of
        :meth:`__init__`'s (surfaces, light, features)."""
        o = options
        return cls(draws, camera, near, far, o.subpixel_level, shading=o.shading, seed=o.seed, sampling=o.sampling,
                   strata=o.strata, method=o.method, **kw)

    def __init__(self, draws: list[StreamDraw], camera: Camera, near: float, far: float, subpixel_level: int,
                 shading: str = "lambert", seed: int = 0, surfaces: list[SurfaceDraw] | None = None,
                 light_view: np.ndarray | None = None, max_tiles: int = MAX_TILES, features: bool = False,
                 method: str = ipbr_core.DEFAULT_METHOD, ipbr_kappa: float | None = None,
                 sampling: str = "independent", strata: int = streaming.DEFAULT_STRATA,
                 ipbr_subpixel_strata: bool = True, lens=None):
        """``features``: also average the first hit's albedo and normal (:meth:`image`'s
        ``features``, the denoiser's passes). ``method``: "opbr" (particles), "ipbr" or "hybrid"
        (ray events for some or all tetrahedra, ipbr_pass.py; ``ipbr_kappa`` the hybrid's cost ratio).
        ``sampling``: "independent" repetitions, or "stratified" in groups of ``strata``
        (core/streaming.py: the particles' random numbers; core/ipbr.py: the I-PBR events').
        ``ipbr_subpixel_strata``: the I-PBR events of a pixel's Ls² subpixels stratified (core/ipbr.py;
        off only to measure what it gains). ``lens`` (a core.camera.Lens, perspective and the
        particle method only): depth of field, each repetition through its own lens point (one set
        of view tables for all of them, core/streaming.py view_tables)."""
        self.draws, self.camera, self.seed = draws, camera, int(seed) & 0x7FFFFFFF
        if sampling not in streaming.SAMPLINGS:
            raise ValueError(f"sampling must be one of {', '.join(streaming.SAMPLINGS)}, not {sampling!r}")
        if not 1 <= int(strata) <= streaming.MAX_STRATA:
            raise ValueError(f"strata must be in [1, {streaming.MAX_STRATA}], not {strata}")
        # G is a setting, not min(G, Lr): a repetition's particles must not depend on the render's
        # length, or parts [K, K + N) would not be those of one longer render (core/merge.py)
        self.sampling = sampling
        self.strata = int(strata) if sampling == "stratified" else 0
        self.ls = int(subpixel_level)
        self.ipbr_subpixel_strata = bool(ipbr_subpixel_strata)
        self.w, self.h = camera.width, camera.height
        self.W, self.H = self.w * self.ls, self.h * self.ls
        self.near, self.far = near, far
        self.lambert = 1.0 if shading == "lambert" else 0.0
        self.surfaces = [sf for sf in (surfaces or []) if len(sf.triangles)]
        if len(draws) > streaming.MAX_VOLUMES:
            raise streaming.StreamingUnsupported(f"{len(draws)} volumes (the streaming ids hold {streaming.MAX_VOLUMES})")
        lv = np.asarray(light_view if light_view is not None else (0.0, 0.0, 1.0), dtype=np.float64)
        self.surface_light = tuple(float(x) for x in lv / (np.linalg.norm(lv) or 1.0)) + (self.lambert,)
        self.hx, self.hy, self.cx, self.cy = camera.window
        self.ortho = camera.type == "ortho"
        self.window = (self.hx, self.hy, self.cx, self.cy)
        self.lens = lens if lens is not None and lens.active else None
        if self.lens is not None and (self.ortho or method != "opbr"):
            raise ValueError("depth of field needs a perspective camera and the particle method (opbr)")
        kinds = sorted({kernel_key(d.volume) for d in draws}) or [("tet", False, ())]
        self.clip = any(d.clip is not None and len(d.clip) for d in draws)
        self.features = bool(features)
        self.kernels = {k: StreamShaders(k[0], self.clip, self.features, color_field=k[1], strata=self.strata,
                                         opacity=k[2], lens=self.lens is not None) for k in kinds}
        self.shaders = self.kernels[kinds[0]]  # init and accumulate: the same for every kind
        # the images every pass shares: K repetitions per dispatch, in tiles
        self.images = im = TileImages(self.w, self.h, self.ls, max_tiles, TILE_BUDGET_BYTES, bool(self.surfaces),
                                      self.features, self.strata)
        self.K, self.tiles_x, self.tiles_y, self.TW, self.TH = im.K, im.tiles_x, im.tiles_y, im.TW, im.TH
        self.exact_id_passes = 0  # tiles that needed pass 1 (a tie or a raced id write)
        self.reused_tables = 0  # volumes whose static textures came from an earlier renderer
        self.batch = 1  # repetitions in the next dispatch (grows to K, see step)
        # the ensemble's repetition i is repetition first_repetition + i of the seed's streams (a part
        # [K, K + N) of a bigger render, core/merge.py); set it before the first step
        self.first_repetition = 0
        self.setup_s = 0.0
        t0 = time.perf_counter()
        # the passes (ensemble_passes.py): surfaces first, then the method's volume passes
        # (core.ipbr.METHOD_TABLE; image-space PBVR's "ipbr" and "hybrid" draw some cells as ray
        # events, ipbr_pass.py), then the accumulation
        if method not in ipbr_core.METHOD_TABLE:
            raise ValueError(f"method must be one of {', '.join(ipbr_core.METHODS)}, not {method!r}")
        self.method = method
        kappa = ipbr_core.KAPPA if ipbr_kappa is None else ipbr_kappa
        volume_passes = [PASSES[name](method, kappa) for name in ipbr_core.METHOD_TABLE[method].passes]
        self.particles = volume_passes[0]
        self.ipbr = next((p for p in volume_passes if isinstance(p, IPBRPass)), None)
        self.passes = ([SurfacePass()] if self.surfaces else []) + volume_passes + [self.accumulation()]
        for p in self.passes:
            p.setup(self)
        for d in draws:
            self._upload(d)
        self.setup_s = time.perf_counter() - t0
        self.reset()

    accumulation = AccumulatePass  # the last pass (the partitioned path reads the tiles back instead)

    @property
    def t_depth(self):
        """The tiles' nearest-depth image (``images.t_depth``), for checks that read a dispatch."""
        return self.images.t_depth

    @property
    def t_id(self):
        """The tiles' winner-id image (``images.t_id``)."""
        return self.images.t_id

    # -- tables -----------------------------------------------------------------------------------
    def _upload(self, d: StreamDraw) -> None:
        vol = d.volume
        if d.view is None:
            d.view = streaming.view_tables(vol, d.model_view, self.window, self.ortho, self.W, d.radius,
                                           optical_depth_cut=d.optical_depth_cut, clip=d.clip, lens=self.lens)
        for p in self.passes:
            p.plan(d)
        tx = d.textures
        if "t_clip" not in tx:  # texel 0: the count; then (n, d) per half-space
            planes = d.clip.planes if d.clip is not None else np.zeros((0, 4))
            head = np.array([[float(len(planes)), 0.0, 0.0, 0.0]])
            tx["t_clip"] = float_texture(np.concatenate([head, planes]).astype(np.float32)[None])
        cached = getattr(vol, "gpu_tables", None)
        if "t_nodes" not in tx and cached:  # an earlier renderer's upload of this volume: a next frame
            tx.update(cached)  # whose camera alone moved reuses the static textures
            self.reused_tables += 1
        if "t_nodes" not in tx:
            tx["t_nodes"] = table_texture(vol.nodes)
            # 4 node ids per texel: one texel per tetrahedron, two per trilinear cell
            tx["t_cells"] = table_texture(vol.cell_nodes.reshape(-1, 4) if vol.n_cells else np.zeros((1, 4)))
            tx["t_tf"] = float_texture(vol.tf_knots)
            tx["t_cellval"] = table_texture(vol.cell_values if vol.cell_values is not None else np.zeros(1), 1)
            if vol.color_nodes is not None:
                tx["t_colnodes"] = table_texture(vol.color_nodes, 1)
            if vol.opacity_nodes is not None:
                tx["t_onodes"] = table_texture(vol.opacity_nodes)
            # kept with the volume (the render state's streaming cache holds it while its data, field
            # and TF stay the same): they depend on nothing else
            vol.gpu_tables = {k: tx[k] for k in STATIC_TABLES if k in tx}
            _SHARED_TABLES[:] = [r for r in _SHARED_TABLES if r() is not None] + [weakref.ref(vol)]
        v = d.view
        tx["t_slots"] = table_texture(v.slots if len(v.slots) else np.zeros((1, 4)))
        tx["t_guide"] = table_texture(v.guide if len(v.guide) else np.zeros(1), 1)
        tx["t_groups"] = table_texture(v.groups.astype(np.float64), 1)
        tx["t_blocks"] = table_texture(v.blocks if len(v.blocks) else np.zeros((1, 4)))

    def lens_table(self, k0: int, m: int) -> np.ndarray:
        """(K, 4) per tile of a dispatch of repetitions k0 .. k0 + m − 1: the lens point and the
        window's move (core/camera.py Lens.window_offsets; stratified repetitions take stratified
        lens points); zeros without depth of field."""
        out = np.zeros((self.K, 4))
        if self.lens is not None:
            out[:m] = self.lens.window_offsets(self.lens.offsets(self.seed, k0, m, self.strata))
        return out

    def set_camera(self, model_views: list[np.ndarray]) -> None:
        """A new camera position for the same data and TF (a "next frame"): rebuild the view tables
        only, and start a new ensemble."""
        for d, mv in zip(self.draws, model_views):
            d.model_view = np.asarray(mv, dtype=np.float64)
            d.view = None
            self._upload(d)
        self.reset()

    @property
    def expected_candidates(self) -> float:
        """E[candidates per repetition], all volumes."""
        return float(sum(d.view.expected_candidates for d in self.draws))

    def resident_bytes(self) -> int:
        return int(sum(d.volume.resident_bytes() + d.view.resident_bytes() for d in self.draws)
                   + (self.ipbr.resident_bytes() if self.ipbr is not None else 0))

    # -- the ensemble -------------------------------------------------------------------------------
    def reset(self) -> None:
        self.repetitions = 0
        self.candidates = 0
        self.images.img_subvar.clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))

    def step(self, n: int, cancelled: Callable[[], bool] | None = None) -> None:
        """Add n repetitions to the ensemble.

        Dispatches start at one repetition and double while one takes under half of
        ``DISPATCH_TARGET_S`` (up to K), so a render can be cancelled within about that time
        and the first image comes quickly; the repetitions are the same whatever the sizes."""
        done = 0
        while done < n:
            if cancelled is not None and cancelled():
                raise RenderCancelled()
            m = min(self.batch, self.K, n - done)
            t0 = time.perf_counter()
            self._dispatch(self.repetitions, m)
            dt = time.perf_counter() - t0  # the tie flags' read-back waits for the GPU
            if dt < 0.5 * DISPATCH_TARGET_S and m == self.batch:
                self.batch = min(2 * self.batch, self.K)
            elif dt > 2.0 * DISPATCH_TARGET_S:
                self.batch = max(1, self.batch // 2)
            self.repetitions += m
            done += m

    def _dispatch(self, e0: int, m: int) -> None:
        block = Block(self.first_repetition + e0, e0, m)  # k0: the streams' repetition index
        im = self.images
        self._draw(block, "surfaces")
        im.t_mask = im.t_mask_all
        self._init(m, ids_only=False)
        im.t_flags.clear(format="UINT", value=(0,))
        self._draw(block, "splat")
        self._draw(block, "color")
        redo = self._flags()[:m].any(axis=1)
        if redo.any():
            # a tie or a raced id write in these tiles: their exact id pass, then their colours again
            self.exact_id_passes += int(redo.sum())
            im.t_mask = float_texture(np.concatenate([redo, np.zeros(self.K - m, bool)]).astype(np.float32)[None, :, None])
            self._init(m, ids_only=True)
            im.t_flags.clear(format="UINT", value=(0,))
            self._draw(block, "exact_ids")
            self._draw(block, "color")
        self._draw(block, "accumulate")

    def _draw(self, block: Block, stage: str) -> None:
        for p in self.passes:
            p.draw(block, stage)

    def _flags(self) -> np.ndarray:
        """(K, 2) ties and id mismatches per tile of the last dispatch."""
        return self.images.flags()

    def _init(self, m: int, ids_only: bool) -> None:
        import gpu

        s, im = self.shaders.init, self.images
        bind_shader(s)
        s.uniform_sampler("t_surf_hit", im.t_surf_hit)
        s.uniform_sampler("t_mask", im.t_mask)
        s.uniform_int("TileParams", (im.tiles_x, m, self.W, self.H))
        s.image("img_depth", im.t_depth)
        s.image("img_id", im.t_id)
        s.uniform_int("Params", (im.TW, im.TH, 1 if self.surfaces else 0, 1 if ids_only else 0))
        gpu.compute.dispatch(s, *im.tile_groups(m), 1)

    def view_params(self, d: StreamDraw) -> tuple:
        """ViewParams of d's kernels: the tile size in subpixels, ortho, cell data."""
        return (float(self.W), float(self.H), 1.0 if self.ortho else 0.0,
                1.0 if d.volume.cell_values is not None else 0.0)

    def bind_color_targets(self, shader, d: StreamDraw) -> None:
        """What every colour pass (particles' and I-PBR's) reads and writes: the winners' ids and
        depths, the colour (and feature) images and the volume's light."""
        im = self.images
        shader.image("img_color", im.t_color)
        if self.features:
            shader.image("img_albedo", im.t_albedo)
            shader.image("img_normal", im.t_normal)
        shader.uniform_sampler("t_id", im.t_id)
        shader.uniform_sampler("t_depth", im.t_depth)
        shader.uniform_float("LightParams", tuple(float(x) for x in d.light_object) + (self.lambert,))

    def bind_tables(self, shader, d: StreamDraw, offsets) -> None:
        """d's tables, the dispatch's candidate offsets and the tile mask, as every volume kernel reads them."""
        for name in TABLES:
            if name not in ("t_offsets", "t_mask", "t_groups"):
                shader.uniform_sampler(name, d.textures[name])
        shader.uniform_sampler("t_offsets", offsets)
        shader.uniform_sampler("t_mask", self.images.t_mask)

    def candidates_of(self, repetition: int, volume_index: int = 0) -> dict:
        """Every candidate of one repetition as the kernels make it (for tests): positions, scalars,
        cells (indices into the volume's sorted cells), accepted flags, radii, blocks."""
        import gpu

        d = self.draws[volume_index]
        off = d.view.offsets(self.seed, repetition, 1, volume_index, self.sampling, self.strata or 1)
        n = int(off[0, -1])
        if n == 0:
            return {k: np.zeros(0) for k in ("p", "s", "cell", "accepted", "r", "block")}
        rows = -(-n // streaming.TEX_WIDTH)
        out = gpu.types.GPUTexture((streaming.TEX_WIDTH, rows), format="RGBA32F")
        out2 = gpu.types.GPUTexture((streaming.TEX_WIDTH, rows), format="RGBA32F")
        cache = self.__dict__.setdefault("_cand_shaders", {})
        sh = cache.get(d.volume.kind) or StreamShaders.candidates(d.volume.kind, self.clip, self.strata)
        cache[d.volume.kind] = sh
        bind_shader(sh)
        if self.clip:
            sh.uniform_sampler("t_clip", d.textures["t_clip"])
        saved, self.images.t_mask = self.images.t_mask, self.images.t_mask_all
        t_off = table_texture(off.ravel().astype(np.float64), 1)  # kept alive until the dispatch ran
        self.bind_tables(sh, d, t_off)
        self.images.t_mask = saved
        sh.image("img_out", out)
        sh.image("img_out2", out2)
        sh.uniform_float("ViewParams", self.view_params(d))
        sh.uniform_int("StreamParams", (self.seed, repetition, d.view.n_blocks, 0))
        sh.uniform_int("TileParams", (self.tiles_x, 1, volume_index, d.volume.n_knots))
        sh.uniform_int("ListParams", (n, 0, 0, 0))
        groups = -(-n // SPLAT_GROUP)
        gx = min(groups, MAX_GROUPS)
        gpu.compute.dispatch(sh, gx, -(-groups // gx), 1)
        a = read_texture(out, streaming.TEX_WIDTH, rows)[::-1].reshape(-1, 4)[:n]
        del t_off
        b = read_texture(out2, streaming.TEX_WIDTH, rows)[::-1].reshape(-1, 4)[:n]
        return {"p": a[:, :3].astype(np.float64), "s": a[:, 3].astype(np.float64), "cell": b[:, 0].astype(np.int64),
                "accepted": b[:, 1] > 0.5, "r": b[:, 2].astype(np.float64), "block": b[:, 3].astype(np.int64)}

    def rms_error(self) -> float:
        return rms_error(self._error())

    def _error(self, m2: np.ndarray | None = None, subvar: np.ndarray | None = None) -> np.ndarray:
        """The standard error of the mean per pixel and channel: Welford's for independent
        repetitions; for stratified ones from the spread between complete groups
        (:func:`streaming.grouped_standard_error`), the independent formula until MIN_GROUPS are complete."""
        m2 = read_texture(self.images.img_m2, self.w, self.h) if m2 is None else m2
        if self.strata and self.repetitions >= 2:
            complete, _ = streaming.group_counts(self.first_repetition, self.repetitions, self.strata)
            gm2 = read_texture(self.images.img_group, 3 * self.w, self.h)[:, 2 * self.w:] if complete >= streaming.MIN_GROUPS else None
            return streaming.grouped_standard_error(m2, gm2, self.repetitions, complete, self.strata)
        if subvar is None:
            subvar = read_texture(self.images.img_subvar, self.w, self.h) if self.repetitions == 1 else np.zeros_like(m2)
        return standard_error(m2, subvar, self.repetitions, self.ls)

    def image(self) -> EnsembleImage:
        """Read the ensemble back: mean, standard error, nearest depth (+inf where nothing was hit)."""
        mean = read_texture(self.images.img_mean, self.w, self.h)
        m2 = read_texture(self.images.img_m2, self.w, self.h)
        aux = read_texture(self.images.img_aux, self.w, self.h)
        subvar = read_texture(self.images.img_subvar, self.w, self.h)
        err = self._error(m2, subvar)
        depth = aux[..., 0].copy()
        depth[depth >= NO_HIT_DEPTH * 0.5] = np.inf
        stats = {"n": np.full(mean.shape, self.repetitions, np.float32), "mean": mean.copy(), "M2": m2,
                 "subvar": subvar if self.repetitions >= 1 and self.ls > 1 else np.zeros_like(m2)}
        feats = None
        if self.features:
            feats = {"albedo": read_texture(self.images.img_feat_albedo, self.w, self.h),
                     "normal": read_texture(self.images.img_feat_normal, self.w, self.h)}
        return EnsembleImage(rgba=mean, error=err, depth=depth, meta={}, stats=stats, features=feats)

    def render(self, repetition_level: int, target_error: float = 0.0, max_repetitions: int = 1024,
               progress: Callable[[float], None] | None = None,
               cancelled: Callable[[], bool] | None = None) -> tuple[EnsembleImage, RenderStats]:
        """Lr repetitions, or with ``target_error`` > 0 until the RMS standard error is ≤ it (checked
        where σ/√k predicts it, as :func:`gpu_renderer.render_ensemble` does)."""
        t0 = time.perf_counter()
        target = float(target_error) if target_error and target_error > 0 else 0.0
        cap = max(int(max_repetitions), int(repetition_level)) if target else int(repetition_level)
        next_check = int(repetition_level)
        stats = RenderStats()
        while self.repetitions < cap:
            n = min(self.batch, next_check - self.repetitions) if target else min(self.batch, cap - self.repetitions)
            n = max(1, n)
            self.step(n, cancelled)
            if progress is not None:
                progress(self.repetitions / (cap if target else repetition_level))
            if target and self.repetitions >= next_check:
                stats.rms_error = self.rms_error()
                if stats.rms_error <= target:
                    break
                need = int(math.ceil(self.repetitions * (stats.rms_error / target) ** 2))
                next_check = min(cap, max(self.repetitions + 1, min(2 * self.repetitions, need)))
        image = self.image()
        stats.repetitions = self.repetitions
        stats.particles_drawn = self.candidates
        stats.render_s = time.perf_counter() - t0
        stats.per_repetition_s = stats.render_s / max(self.repetitions, 1)
        stats.rms_error = rms_error(image.error)
        stats.reached_target = bool(target) and stats.rms_error <= target
        return image, stats
