"""Streaming PBVR on the GPU: :class:`EnsembleRenderer` (issue 9).

Set up once for a scene and a camera, it keeps the volumes' tables (``core/streaming.py``) and
the ensemble's mean, M2 and depth images on the GPU. ``step(n)`` adds n repetitions, K at a time:

1. surfaces and lines are rasterised into K tiles of one tiled image (stochastic transparency,
   repetition k in tile k), and the init pass starts each tile's depth at the surfaces' depth;
2. the splat pass makes every candidate of the K repetitions (one work group per tile and
   block) and keeps the nearest depth per subpixel by an atomic minimum (pass 0), then the
   smallest id among the candidates at that depth (pass 1);
3. the colour pass makes each winner again from its id and writes its shaded colour;
4. the accumulate pass folds the K tiles into the running mean and M2 (Welford), in order.

``sampling="stratified"`` (issue 12 §1) draws the repetitions of each group of ``strata`` as a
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

from .core import streaming
from .core.accumulation import EnsembleImage, rms_error, standard_error
from .core.camera import Camera
from .gpu_renderer import (AMBIENT, GROUP, NO_HIT_DEPTH, RenderCancelled, RenderStats, SurfaceDraw,
                           _read_texture, _source, _surface_shader, bind_shader)

TILE_BUDGET_BYTES = 256 << 20
MAX_TILES = 64
SPLAT_GROUP = 64  # invocations per (tile, block) work group
MAX_GROUPS = 65535
DISPATCH_TARGET_S = 0.25  # aim for dispatches of about this long (cancelling, progress)


STREAM_LIBS = ("coverage_lib.glsl", "stream_lib.glsl")  # what every streaming kernel's source starts with


def _compute_shader(main: str, samplers=(), images=(), push=(), defines=(), local=(GROUP, GROUP), libs=STREAM_LIBS):
    """A compute shader: ``libs`` then ``main`` (gpu_shaders/), the tables' defines, then ``defines``."""
    import gpu

    info = gpu.types.GPUShaderCreateInfo()
    info.define("TEX_WIDTH", str(streaming.TEX_WIDTH))
    info.define("TF_BINS", str(streaming.TF_BINS))
    for key, value in defines:
        info.define(key, value)
    for slot, (typ, name) in enumerate(samplers):
        info.sampler(slot, typ, name)
    for slot, (fmt, typ, name, qual) in enumerate(images):
        info.image(slot, fmt, typ, name, qualifiers=qual)
    for typ, name in push:
        info.push_constant(typ, name)
    info.local_group_size(local[0], local[1], 1)
    info.compute_source("\n".join(_source(f) for f in (*libs, main)))
    return gpu.shader.create_from_info(info)


TABLES = ("t_nodes", "t_cells", "t_slots", "t_guide", "t_blocks", "t_offsets", "t_tf", "t_cellval", "t_mask")
_TABLES = [("FLOAT_2D", n) for n in TABLES]
_RW = {"READ", "WRITE"}


class StreamShaders:
    """The compiled streaming kernels of one kind of cell ("tet" or "hex"), built once per render."""

    def __init__(self, kind: str = "tet", clip: bool = False, features: bool = False, color_field: bool = False,
                 strata: int = 0, opacity: tuple = ()):
        import gpu

        self.kind, self.clip, self.features, self.strata = kind, bool(clip), bool(features), int(strata)
        # a volume coloured by another field than its opacity's (core/opacity.py): the colour pass
        # reads the colour field's nodal table t_colnodes (StreamVolume.color_nodes)
        color_s, color_d = ([("FLOAT_2D", "t_colnodes")], [("COLOR_FIELD", "1")]) if color_field else ([], [])
        # a combined opacity over several fields (StreamVolume.opacity_glsl): the thinning evaluates
        # the curves and the expression at each candidate, in every kernel that makes candidates
        color_s += _opacity_samplers(opacity)
        color_d += _opacity_defines(opacity)
        # the denoiser's albedo and normal per winner (issue 13 §2): extra images, compiled in only
        # when asked for, so the Combined kernels stay as they are
        feat_d = [("STREAM_FEATURES", "1")] if features else []
        feat_w = [("RGBA32F", "FLOAT_2D", "img_albedo", {"WRITE"}), ("RGBA32F", "FLOAT_2D", "img_normal", {"WRITE"})]
        # stratified repetitions in groups of `strata` (0: independent repetitions)
        cell = ([("CELL_HEX", "1")] if kind == "hex" else []) + ([("STRATA", str(self.strata))] if strata else [])
        # clip planes (issue 11 §5): the splat rejects candidates outside by position; the colour
        # pass makes only stored winners again, so it needs no test
        clip_s, clip_d = ([("FLOAT_2D", "t_clip")], [("STREAM_CLIP", "1")]) if clip else ([], [])
        view_push = [("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams")]
        # `precise` keeps a candidate's depth bit-identical between the splat and colour kernels;
        # other backends translate GLSL, so there the colour pass's check may trigger the exact id
        # pass more often (slower, never wrong)
        precise = [("PRECISE", "precise")] if gpu.platform.backend_type_get() == "OPENGL" else []
        flags = ("R32UI", "UINT_2D", "img_flags", _RW)
        self.splat = _compute_shader(
            "stream_splat_comp.glsl", _TABLES + [("FLOAT_2D", "t_groups")] + clip_s + _opacity_samplers(opacity),
            [("R32UI", "UINT_2D", "img_depth", _RW), ("R32UI", "UINT_2D", "img_id", _RW), flags],
            [("MAT4", "ModelView"), ("VEC4", "ProjParams")] + view_push,
            [("STREAM_CANDIDATES", "1"), ("STREAM_SPLAT", "1")] + precise + cell + clip_d + _opacity_defines(opacity),
            local=(SPLAT_GROUP, 1))
        self.color = _compute_shader(
            "stream_color_comp.glsl", _TABLES + [("UINT_2D", "t_id"), ("UINT_2D", "t_depth")] + color_s,
            [("RGBA32F", "FLOAT_2D", "img_color", {"WRITE"}), flags] + (feat_w if features else []),
            [("MAT4", "ModelView")] + view_push + [("VEC4", "LightParams")],
            [("STREAM_CANDIDATES", "1"), ("AMBIENT", f"{AMBIENT:.6f}")] + precise + cell + feat_d + color_d)
        self.init = _compute_shader(
            "stream_init_comp.glsl", [("FLOAT_2D", "t_surf_hit"), ("FLOAT_2D", "t_mask")],
            [("R32UI", "UINT_2D", "img_depth", {"WRITE"}), ("R32UI", "UINT_2D", "img_id", {"WRITE"})],
            [("IVEC4", "Params"), ("IVEC4", "TileParams")])
        # stratified: one 3w x h image (the group's sum, the group means' mean and M2), so that
        # with the denoising features the kernel still binds at most 8 images
        group_img = [("RGBA32F", "FLOAT_2D", "img_group", _RW)] if strata else []
        self.accumulate = _compute_shader(
            "stream_accumulate_comp.glsl",
            [("UINT_2D", "t_id"), ("UINT_2D", "t_depth"), ("FLOAT_2D", "t_color"), ("FLOAT_2D", "t_surf_color")]
            + ([("FLOAT_2D", "t_albedo"), ("FLOAT_2D", "t_normal")] if features else []),
            [("RGBA32F", "FLOAT_2D", "img_mean", _RW), ("RGBA32F", "FLOAT_2D", "img_m2", _RW),
             ("RGBA32F", "FLOAT_2D", "img_aux", _RW), ("RGBA32F", "FLOAT_2D", "img_subvar", {"WRITE"})]
            + ([("RGBA32F", "FLOAT_2D", "img_feat_albedo", _RW), ("RGBA32F", "FLOAT_2D", "img_feat_normal", _RW)]
               if features else []) + group_img,
            [("IVEC4", "Params"), ("IVEC4", "TileParams")] + ([("IVEC4", "StrataParams")] if strata else []),
            [("NO_HIT_DEPTH", f"{NO_HIT_DEPTH:.1e}")] + feat_d + ([("STRATA", str(self.strata))] if strata else []))

    @staticmethod
    def candidates(kind: str = "tet", clip: bool = False, strata: int = 0):
        """The kernel that writes out one repetition's candidates (tests, checks)."""
        return _compute_shader(
            "stream_candidates_comp.glsl", _TABLES + ([("FLOAT_2D", "t_clip")] if clip else []),
            [("RGBA32F", "FLOAT_2D", "img_out", {"WRITE"}), ("RGBA32F", "FLOAT_2D", "img_out2", {"WRITE"})],
            [("MAT4", "ModelView"), ("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams"),
             ("IVEC4", "ListParams")], [("STREAM_CANDIDATES", "1")] + ([("CELL_HEX", "1")] if kind == "hex" else [])
            + ([("STREAM_CLIP", "1")] if clip else []) + ([("STRATA", str(int(strata)))] if strata else []),
            local=(SPLAT_GROUP, 1))

    @staticmethod
    def list_splat():
        """The splat of given particles (tests, benchmarks)."""
        return _compute_shader(
            "stream_list_splat_comp.glsl", [("FLOAT_2D", "t_list"), ("FLOAT_2D", "t_list_id"), ("FLOAT_2D", "t_mask")],
            [("R32UI", "UINT_2D", "img_depth", _RW), ("R32UI", "UINT_2D", "img_id", _RW),
             ("R32UI", "UINT_2D", "img_flags", _RW)],
            [("VEC4", "ProjParams"), ("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams"),
             ("IVEC4", "ListParams")], [("STREAM_SPLAT", "1")], local=(SPLAT_GROUP, 1))


def float_texture(rows: np.ndarray):
    """A (rows, width, c) float32 array as an R32F/RG32F/RGBA32F texture (float data only: the
    Python API uploads nothing else; integers below 2²⁴ are exact)."""
    import gpu

    a = np.ascontiguousarray(rows, dtype=np.float32)
    if a.ndim == 2:
        a = a[None]
    fmt = {1: "R32F", 2: "RG32F", 4: "RGBA32F"}[a.shape[2]]
    return gpu.types.GPUTexture((a.shape[1], a.shape[0]), format=fmt, data=gpu.types.Buffer("FLOAT", a.size, a.ravel()))


def table_texture(values: np.ndarray, channels: int = 4):
    a = np.asarray(values, dtype=np.float32)
    a = a.reshape(len(a), -1)
    lay = streaming.texture_layout(a)
    return float_texture(lay[..., :channels])


def _kernel_key(vol) -> tuple:
    """Which compiled kernels draw a volume: its kind of cell, whether its colour pass reads a
    colour field of its own (opacity from another field), and its combined opacity's GLSL."""
    return vol.kind, vol.color_nodes is not None, vol.opacity_glsl or ()


def _opacity_samplers(opacity) -> list:
    return [("FLOAT_2D", "t_onodes")] if opacity else []


def _opacity_defines(opacity) -> list:
    if not opacity:
        return []
    expr, lookups, n = opacity
    return [("OPACITY_EXPR", expr), ("OPACITY_LOOKUPS", lookups), ("OPACITY_CURVES", str(int(n)))]


def dispatch_groups(total: int) -> tuple[int, int]:
    gx = max(1, min(total, MAX_GROUPS))
    return gx, max(1, -(-total // gx))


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
    # centre: candidates outside it are rejected by position (issue 11 §5); None: no clipping
    clip: object = None
    ipbr: object = None  # core.ipbr.PairTables of the cells drawn by I-PBR (method ipbr/hybrid), else None


class EnsembleRenderer:
    """The streaming ensemble for one scene and camera: ``step(n)``, ``reset()``, ``image()``."""

    def __init__(self, draws: list[StreamDraw], camera: Camera, near: float, far: float, subpixel_level: int,
                 shading: str = "lambert", seed: int = 0, surfaces: list[SurfaceDraw] | None = None,
                 light_view: np.ndarray | None = None, max_tiles: int = MAX_TILES, features: bool = False,
                 method: str = "opbr", ipbr_kappa: float | None = None,
                 sampling: str = "independent", strata: int = streaming.DEFAULT_STRATA,
                 ipbr_subpixel_strata: bool = True):
        """``features``: also average the first hit's albedo and normal (:meth:`image`'s
        ``features``, the denoiser's passes). ``method``: "opbr" (particles), "ipbr" or "hybrid"
        (ray events for some or all tetrahedra, ipbr_pass.py; ``ipbr_kappa`` the hybrid's cost ratio).
        ``sampling``: "independent" repetitions, or "stratified" in groups of ``strata``
        (core/streaming.py: the particles' random numbers; core/ipbr.py: the I-PBR events').
        ``ipbr_subpixel_strata``: the I-PBR events of a pixel's Ls² subpixels stratified (core/ipbr.py;
        off only to measure what it gains)."""
        import gpu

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
        self.hx, self.hy = camera.half_extent
        self.ortho = camera.type == "ortho"
        kinds = sorted({_kernel_key(d.volume) for d in draws}) or [("tet", False, ())]
        self.clip = any(d.clip is not None and len(d.clip) for d in draws)
        self.features = bool(features)
        self.kernels = {k: StreamShaders(k[0], self.clip, self.features, color_field=k[1], strata=self.strata,
                                         opacity=k[2]) for k in kinds}
        self.shaders = self.kernels[kinds[0]]  # init and accumulate: the same for every kind
        self.sshader = _surface_shader() if self.surfaces else None
        for sf in self.surfaces:
            sf.upload()
        # tiles: K repetitions per dispatch
        max_size = gpu.capabilities.max_texture_size_get()
        per_tile = self.W * self.H * ((48 if self.surfaces else 24) + (32 if self.features else 0))
        fit = (max_size // self.W) * (max_size // self.H)
        self.K = int(max(1, min(max_tiles, fit, TILE_BUDGET_BYTES // max(per_tile, 1))))
        if fit < 1:
            raise streaming.StreamingUnsupported(f"{self.W}x{self.H} subpixels exceed the GPU's texture size {max_size}")
        self.tiles_x = max(1, min(self.K, max_size // self.W))
        self.tiles_y = -(-self.K // self.tiles_x)
        TW, TH = self.tiles_x * self.W, self.tiles_y * self.H
        self.TW, self.TH = TW, TH
        self.t_depth = gpu.types.GPUTexture((TW, TH), format="R32UI")
        self.t_id = gpu.types.GPUTexture((TW, TH), format="R32UI")
        self.t_color = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
        if self.features:
            self.t_albedo = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
            self.t_normal = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
            self.img_feat_albedo = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
            self.img_feat_normal = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        if self.surfaces:
            self.t_surf_color = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
            self.t_surf_hit = gpu.types.GPUTexture((TW, TH), format="R32F")
            self.t_surf_z = gpu.types.GPUTexture((TW, TH), format="DEPTH_COMPONENT32F")
            self.fb = gpu.types.GPUFrameBuffer(depth_slot=self.t_surf_z, color_slots=(self.t_surf_color, self.t_surf_hit))
        else:
            self.t_surf_color = gpu.types.GPUTexture((1, 1), format="RGBA32F")
            self.t_surf_hit = gpu.types.GPUTexture((1, 1), format="R32F")
            self.t_surf_color.clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))
            self.t_surf_hit.clear(format="FLOAT", value=(0.0,))
        self.img_mean = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        self.img_m2 = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        self.img_aux = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        self.img_subvar = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        if self.strata:
            self.img_group = gpu.types.GPUTexture((3 * self.w, self.h), format="RGBA32F")
        self.t_flags = gpu.types.GPUTexture((2, self.K), format="R32UI")
        self.t_mask_all = float_texture(np.ones((1, self.K, 1)))
        self.t_mask = self.t_mask_all
        self.exact_id_passes = 0  # tiles that needed pass 1 (a tie or a raced id write)
        self.reused_tables = 0  # volumes whose static textures came from an earlier renderer
        self.batch = 1  # repetitions in the next dispatch (grows to K, see step)
        # the ensemble's repetition i is repetition first_repetition + i of the seed's streams (a part
        # [K, K + N) of a bigger render, core/merge.py); set it before the first step
        self.first_repetition = 0
        self.setup_s = 0.0
        t0 = time.perf_counter()
        # image-space PBVR (issue 12 §2-3): "ipbr" or "hybrid" draw some cells as ray events (ipbr_pass.py)
        self.method = method
        self.ipbr = None
        if method != "opbr":
            from .core import ipbr as ipbr_core
            from .ipbr_pass import IPBRPass

            self.ipbr = IPBRPass(self, method, ipbr_core.KAPPA if ipbr_kappa is None else ipbr_kappa)
        for d in draws:
            self._upload(d)
        self.setup_s = time.perf_counter() - t0
        self.reset()

    # -- tables -----------------------------------------------------------------------------------
    def _upload(self, d: StreamDraw) -> None:
        vol = d.volume
        if d.view is None:
            d.view = streaming.view_tables(vol, d.model_view, (self.hx, self.hy), self.ortho, self.W, d.radius,
                                           optical_depth_cut=d.optical_depth_cut, clip=d.clip)
        if self.ipbr is not None:
            self.ipbr.plan(d)
        tx = d.textures
        if "t_clip" not in tx:  # texel 0: the count; then (n, d) per half-space
            planes = d.clip.planes if d.clip is not None else np.zeros((0, 4))
            head = np.array([[float(len(planes)), 0.0, 0.0, 0.0]])
            tx["t_clip"] = float_texture(np.concatenate([head, planes]).astype(np.float32)[None])
        cached = getattr(vol, "gpu_tables", None)
        if "t_nodes" not in tx and cached:  # an earlier renderer's upload of this volume: a next frame
            tx.update(cached)  # whose camera alone moved (issue 11 §3) reuses the static textures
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
        self.img_subvar.clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))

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
        import mathutils

        k0 = self.first_repetition + e0  # the streams' repetition index; e0 counts the ensemble's
        tiles = (self.tiles_x, m)
        if self.surfaces:
            self._draw_surfaces(k0, m)
        self.t_mask = self.t_mask_all
        self._init(m, ids_only=False)
        self.t_flags.clear(format="UINT", value=(0,))
        offsets = []
        for vi, d in enumerate(self.draws):
            off = d.view.offsets(self.seed, k0, m, vi, self.sampling, self.strata or 1)
            self.candidates += int(off[:, -1].sum())
            offsets.append(table_texture(off.ravel().astype(np.float64), 1))
        mvs = [mathutils.Matrix(d.model_view.tolist()) for d in self.draws]
        self._splat(0, k0, tiles, offsets, mvs)
        if self.ipbr is not None:
            self.ipbr.splat(0, k0, tiles)
        self._color(k0, tiles, offsets, mvs)
        if self.ipbr is not None:
            self.ipbr.color(k0, tiles)
        redo = self._flags()[:m].any(axis=1)
        if redo.any():
            # a tie or a raced id write in these tiles: their exact id pass, then their colours again
            self.exact_id_passes += int(redo.sum())
            self.t_mask = float_texture(np.concatenate([redo, np.zeros(self.K - m, bool)]).astype(np.float32)[None, :, None])
            self._init(m, ids_only=True)
            self.t_flags.clear(format="UINT", value=(0,))
            self._splat(1, k0, tiles, offsets, mvs)
            if self.ipbr is not None:
                self.ipbr.splat(1, k0, tiles)
            self._color(k0, tiles, offsets, mvs)
            if self.ipbr is not None:
                self.ipbr.color(k0, tiles)
        self._accumulate(e0, m)

    def _flags(self) -> np.ndarray:
        """(K, 2) ties and id mismatches per tile of the last dispatch."""
        buf = self.t_flags.read()
        buf.dimensions = 2 * self.K
        return np.asarray(buf, dtype=np.uint32).reshape(self.K, 2)

    def _init(self, m: int, ids_only: bool) -> None:
        import gpu

        s = self.shaders.init
        bind_shader(s)
        s.uniform_sampler("t_surf_hit", self.t_surf_hit)
        s.uniform_sampler("t_mask", self.t_mask)
        s.uniform_int("TileParams", (self.tiles_x, m, self.W, self.H))
        s.image("img_depth", self.t_depth)
        s.image("img_id", self.t_id)
        s.uniform_int("Params", (self.TW, self.TH, 1 if self.surfaces else 0, 1 if ids_only else 0))
        gpu.compute.dispatch(s, *self._tile_groups(m), 1)

    def _tile_groups(self, m: int) -> tuple[int, int]:
        """8×8 work groups covering the first m tiles only (a small dispatch costs what it holds)."""
        w = min(m, self.tiles_x) * self.W
        h = -(-m // self.tiles_x) * self.H
        return math.ceil(w / GROUP), math.ceil(h / GROUP)

    def _view_params(self, d: StreamDraw) -> tuple:
        return (float(self.W), float(self.H), 1.0 if self.ortho else 0.0,
                1.0 if d.volume.cell_values is not None else 0.0)

    def _volume_pass(self, which: str, d: StreamDraw, vi: int, k0: int, tiles, offsets, mvs, count: int, pass_: int = 0):
        """Bind the kernel ``which`` ("splat" or "color") of d's kind with d's tables and uniforms;
        ``count`` is StreamParams.z (work groups for the splat, blocks for the colour pass)."""
        s = getattr(self.kernels[_kernel_key(d.volume)], which)
        bind_shader(s)
        if which == "color" and d.volume.color_nodes is not None:
            s.uniform_sampler("t_colnodes", d.textures["t_colnodes"])
        if d.volume.opacity_nodes is not None:
            s.uniform_sampler("t_onodes", d.textures["t_onodes"])
        s.image("img_flags", self.t_flags)
        self._bind_tables(s, d, offsets[vi])
        s.uniform_float("ModelView", mvs[vi])
        s.uniform_float("ViewParams", self._view_params(d))
        s.uniform_int("StreamParams", (self.seed, k0, count, pass_))
        s.uniform_int("TileParams", tiles + (vi, d.volume.n_knots))
        return s

    def _splat(self, pass_: int, k0: int, tiles, offsets, mvs) -> None:
        import gpu

        for vi, d in enumerate(self.draws):
            if d.view.n_blocks == 0:
                continue
            s = self._volume_pass("splat", d, vi, k0, tiles, offsets, mvs, d.view.n_groups, pass_)
            s.image("img_depth", self.t_depth)
            s.image("img_id", self.t_id)
            s.uniform_float("ProjParams", (self.hx, self.hy, 0.0, 0.0))
            s.uniform_sampler("t_groups", d.textures["t_groups"])
            if self.clip:
                s.uniform_sampler("t_clip", d.textures["t_clip"])
            gpu.compute.dispatch(s, *dispatch_groups(tiles[1] * d.view.n_groups), 1)

    def _color(self, k0: int, tiles, offsets, mvs) -> None:
        import gpu

        for vi, d in enumerate(self.draws):
            if d.view.n_blocks == 0:
                continue
            c = self._volume_pass("color", d, vi, k0, tiles, offsets, mvs, d.view.n_blocks)
            self.bind_color_targets(c, d)
            gpu.compute.dispatch(c, *self._tile_groups(tiles[1]), 1)

    def bind_color_targets(self, shader, d: StreamDraw) -> None:
        """What every colour pass (particles' and I-PBR's) reads and writes: the winners' ids and
        depths, the colour (and feature) images and the volume's light."""
        shader.image("img_color", self.t_color)
        if self.features:
            shader.image("img_albedo", self.t_albedo)
            shader.image("img_normal", self.t_normal)
        shader.uniform_sampler("t_id", self.t_id)
        shader.uniform_sampler("t_depth", self.t_depth)
        shader.uniform_float("LightParams", tuple(float(x) for x in d.light_object) + (self.lambert,))

    def _accumulate(self, k0: int, m: int) -> None:
        import gpu

        a = self.shaders.accumulate
        bind_shader(a)
        for name, tex in (("t_id", self.t_id), ("t_depth", self.t_depth), ("t_color", self.t_color),
                          ("t_surf_color", self.t_surf_color)):
            a.uniform_sampler(name, tex)
        for name in ("img_mean", "img_m2", "img_aux", "img_subvar") + (("img_group",) if self.strata else ()):
            a.image(name, getattr(self, name))
        if self.features:
            a.uniform_sampler("t_albedo", self.t_albedo)
            a.uniform_sampler("t_normal", self.t_normal)
            a.image("img_feat_albedo", self.img_feat_albedo)
            a.image("img_feat_normal", self.img_feat_normal)
        a.uniform_int("Params", (self.ls, k0, self.w, self.h))
        if self.strata:
            a.uniform_int("StrataParams", (self.first_repetition, 0, 0, 0))
        a.uniform_int("TileParams", (self.tiles_x, m, self.W, self.H))
        gpu.compute.dispatch(a, math.ceil(self.w / GROUP), math.ceil(self.h / GROUP), 1)

    def _bind_tables(self, shader, d: StreamDraw, offsets) -> None:
        for name in TABLES:
            if name not in ("t_offsets", "t_mask", "t_groups"):
                shader.uniform_sampler(name, d.textures[name])
        shader.uniform_sampler("t_offsets", offsets)
        shader.uniform_sampler("t_mask", self.t_mask)

    def _draw_surfaces(self, k0: int, m: int) -> None:
        import gpu
        import mathutils

        s = self.sshader
        with self.fb.bind():
            self.fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS")
            gpu.state.depth_mask_set(True)
            gpu.state.blend_set("NONE")
            gpu.state.face_culling_set("NONE")
            bind_shader(s)
            s.uniform_float("ProjParams", (self.hx, self.hy, self.near, self.far))
            s.uniform_float("ViewParams", (float(self.W), float(self.H), 0.0, 1.0 if self.ortho else 0.0))
            s.uniform_float("LightParams", self.surface_light)
            mvs = [mathutils.Matrix(sf.model_view.tolist()) for sf in self.surfaces]
            for t in range(m):
                ox, oy = (t % self.tiles_x) * self.W, (t // self.tiles_x) * self.H
                gpu.state.viewport_set(ox, oy, self.W, self.H)
                for sf, mv in zip(self.surfaces, mvs):
                    s.uniform_float("ModelView", mv)
                    s.uniform_int("SurfParams", (k0 + t, sf.object_id, self.seed, 0))
                    sf.batch.draw(s)
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)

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
        saved, self.t_mask = self.t_mask, self.t_mask_all
        t_off = table_texture(off.ravel().astype(np.float64), 1)  # kept alive until the dispatch ran
        self._bind_tables(sh, d, t_off)
        self.t_mask = saved
        sh.image("img_out", out)
        sh.image("img_out2", out2)
        sh.uniform_float("ViewParams", self._view_params(d))
        sh.uniform_int("StreamParams", (self.seed, repetition, d.view.n_blocks, 0))
        sh.uniform_int("TileParams", (self.tiles_x, 1, volume_index, d.volume.n_knots))
        sh.uniform_int("ListParams", (n, 0, 0, 0))
        groups = -(-n // SPLAT_GROUP)
        gx = min(groups, MAX_GROUPS)
        gpu.compute.dispatch(sh, gx, -(-groups // gx), 1)
        a = _read_texture(out, streaming.TEX_WIDTH, rows)[::-1].reshape(-1, 4)[:n]
        del t_off
        b = _read_texture(out2, streaming.TEX_WIDTH, rows)[::-1].reshape(-1, 4)[:n]
        return {"p": a[:, :3].astype(np.float64), "s": a[:, 3].astype(np.float64), "cell": b[:, 0].astype(np.int64),
                "accepted": b[:, 1] > 0.5, "r": b[:, 2].astype(np.float64), "block": b[:, 3].astype(np.int64)}

    def rms_error(self) -> float:
        return rms_error(self._error())

    def _error(self, m2: np.ndarray | None = None, subvar: np.ndarray | None = None) -> np.ndarray:
        """The standard error of the mean per pixel and channel: Welford's for independent
        repetitions; for stratified ones from the spread between complete groups
        (:func:`streaming.grouped_standard_error`), the independent formula until MIN_GROUPS are complete."""
        m2 = _read_texture(self.img_m2, self.w, self.h) if m2 is None else m2
        if self.strata and self.repetitions >= 2:
            complete, _ = streaming.group_counts(self.first_repetition, self.repetitions, self.strata)
            gm2 = _read_texture(self.img_group, 3 * self.w, self.h)[:, 2 * self.w:] if complete >= streaming.MIN_GROUPS else None
            return streaming.grouped_standard_error(m2, gm2, self.repetitions, complete, self.strata)
        if subvar is None:
            subvar = _read_texture(self.img_subvar, self.w, self.h) if self.repetitions == 1 else np.zeros_like(m2)
        return standard_error(m2, subvar, self.repetitions, self.ls)

    def image(self) -> EnsembleImage:
        """Read the ensemble back: mean, standard error, nearest depth (+inf where nothing was hit)."""
        mean = _read_texture(self.img_mean, self.w, self.h)
        m2 = _read_texture(self.img_m2, self.w, self.h)
        aux = _read_texture(self.img_aux, self.w, self.h)
        subvar = _read_texture(self.img_subvar, self.w, self.h)
        err = self._error(m2, subvar)
        depth = aux[..., 0].copy()
        depth[depth >= NO_HIT_DEPTH * 0.5] = np.inf
        stats = {"n": np.full(mean.shape, self.repetitions, np.float32), "mean": mean.copy(), "M2": m2,
                 "subvar": subvar if self.repetitions >= 1 and self.ls > 1 else np.zeros_like(m2)}
        feats = None
        if self.features:
            feats = {"albedo": _read_texture(self.img_feat_albedo, self.w, self.h),
                     "normal": _read_texture(self.img_feat_normal, self.w, self.h)}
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
