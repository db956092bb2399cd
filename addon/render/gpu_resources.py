"""The GPU resources of the PBVR renderers: shader sources (gpu_shaders/) and the streaming kernels
(:class:`StreamShaders`, compiled once per render), textures of tables and their read-back, and
the dispatch sizes. :mod:`.ensemble` and its passes (:mod:`.ensemble_passes`, :mod:`.ipbr_pass`)
and the stored-particle renderer (:mod:`.gpu_renderer`) build on it. Needs a GPU context.
"""
from __future__ import annotations

import math
import os

import numpy as np

from ..core import streaming
from ..core.shading import AMBIENT

SHADER_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "gpu_shaders")
NO_HIT_DEPTH = 3.0e38
GROUP = 8  # the side of a 2-D work group (tiles, images)
SPLAT_GROUP = 64  # invocations per (tile, block) work group
MAX_GROUPS = 65535


def shader_source(name: str) -> str:
    """The text of gpu_shaders/NAME."""
    with open(os.path.join(SHADER_DIR, name)) as f:
        return f.read()


def bind_shader(shader) -> None:
    """``shader.bind()``, safe against a freed shader that was still bound.

    Blender's GPU context remembers the bound shader by its address and skips the program switch
    when asked to bind that address again; freeing a GPUShader while it is bound (as every render
    does with its kernels) leaves the address behind. A new shader allocated at that address then
    never becomes current: its first dispatch or draw runs the freed program, with the new
    shader's uniforms set at the freed one's locations (bpy 5.0.1 on llvmpipe: 4 to 9 of 150 first
    binds of new shaders, tests/test_gpu_binding.py). ``gpu.shader.unbind()`` clears the remembered
    shader, so the bind that follows always switches the program."""
    import gpu

    gpu.shader.unbind()
    shader.bind()


def read_texture(tex, w: int, h: int) -> np.ndarray:
    """RGBA32F texture to a (h, w, 4) array, rows flipped to top-down."""
    buf = tex.read()
    buf.dimensions = w * h * 4  # a flat buffer: multi-dimensional views are wrongly strided here
    return np.asarray(buf, dtype=np.float32).reshape(h, w, 4)[::-1].copy()


# what every streaming kernel's source starts with: the coverage rule, the repetition tiles and the
# depth/id write, the candidates
STREAM_LIBS = ("coverage_lib.glsl", "tile_lib.glsl", "stream_lib.glsl")


def compute_shader(main: str, samplers=(), images=(), push=(), defines=(), local=(GROUP, GROUP), libs=STREAM_LIBS):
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
    info.compute_source("\n".join(shader_source(f) for f in (*libs, main)))
    return gpu.shader.create_from_info(info)


TABLES = ("t_nodes", "t_cells", "t_slots", "t_guide", "t_blocks", "t_offsets", "t_tf", "t_cellval", "t_mask")
TABLE_SAMPLERS = [("FLOAT_2D", n) for n in TABLES]
RW = {"READ", "WRITE"}


class StreamShaders:
    """The compiled streaming kernels of one kind of cell ("tet" or "hex"), built once per render."""

    def __init__(self, kind: str = "tet", clip: bool = False, features: bool = False, color_field: bool = False,
                 strata: int = 0, opacity: tuple = (), lens: bool = False):
        import gpu

        self.kind, self.clip, self.features, self.strata = kind, bool(clip), bool(features), int(strata)
        # a volume coloured by another field than its opacity's (core/opacity.py): the colour pass
        # reads the colour field's nodal table t_colnodes (StreamVolume.color_nodes)
        color_s, color_d = ([("FLOAT_2D", "t_colnodes")], [("COLOR_FIELD", "1")]) if color_field else ([], [])
        # a combined opacity over several fields (StreamVolume.opacity_glsl): the thinning evaluates
        # the curves and the expression at each candidate, in every kernel that makes candidates
        color_s += opacity_samplers(opacity)
        color_d += opacity_defines(opacity)
        # the denoiser's albedo and normal per winner: extra images, compiled in only
        # when asked for, so the Combined kernels stay as they are
        feat_d = [("STREAM_FEATURES", "1")] if features else []
        feat_w = [("RGBA32F", "FLOAT_2D", "img_albedo", {"WRITE"}), ("RGBA32F", "FLOAT_2D", "img_normal", {"WRITE"})]
        # stratified repetitions in groups of `strata` (0: independent repetitions)
        cell = ([("CELL_HEX", "1")] if kind == "hex" else []) + ([("STRATA", str(self.strata))] if strata else [])
        # clip planes: the splat rejects candidates outside by position; the colour
        # pass makes only stored winners again, so it needs no test
        clip_s, clip_d = ([("FLOAT_2D", "t_clip")], [("STREAM_CLIP", "1")]) if clip else ([], [])
        # depth of field: each repetition's lens point (texel = tile) moves the splat's view
        if lens:
            clip_s, clip_d = clip_s + [("FLOAT_2D", "t_lens")], clip_d + [("STREAM_LENS", "1")]
        view_push = [("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams")]
        # `precise` keeps a candidate's depth bit-identical between the splat and colour kernels;
        # other backends translate GLSL, so there the colour pass's check may trigger the exact id
        # pass more often (slower, never wrong)
        precise = [("PRECISE", "precise")] if gpu.platform.backend_type_get() == "OPENGL" else []
        flags = ("R32UI", "UINT_2D", "img_flags", RW)
        self.splat = compute_shader(
            "stream_splat_comp.glsl", TABLE_SAMPLERS + [("FLOAT_2D", "t_groups")] + clip_s + opacity_samplers(opacity),
            [("R32UI", "UINT_2D", "img_depth", RW), ("R32UI", "UINT_2D", "img_id", RW), flags],
            [("MAT4", "ModelView"), ("VEC4", "ProjParams")] + view_push,
            [("STREAM_CANDIDATES", "1"), ("STREAM_SPLAT", "1")] + precise + cell + clip_d + opacity_defines(opacity),
            local=(SPLAT_GROUP, 1))
        self.color = compute_shader(
            "stream_color_comp.glsl", TABLE_SAMPLERS + [("UINT_2D", "t_id"), ("UINT_2D", "t_depth")] + color_s,
            [("RGBA32F", "FLOAT_2D", "img_color", {"WRITE"}), flags] + (feat_w if features else []),
            [("MAT4", "ModelView")] + view_push + [("VEC4", "LightParams")],
            [("STREAM_CANDIDATES", "1"), ("STREAM_COLOR", "1"), ("AMBIENT", f"{AMBIENT:.6f}")] + precise + cell + feat_d
            + color_d)
        self.init = compute_shader(
            "stream_init_comp.glsl", [("FLOAT_2D", "t_surf_hit"), ("FLOAT_2D", "t_mask")],
            [("R32UI", "UINT_2D", "img_depth", {"WRITE"}), ("R32UI", "UINT_2D", "img_id", {"WRITE"})],
            [("IVEC4", "Params"), ("IVEC4", "TileParams")])
        # stratified: one 3w x h image (the group's sum, the group means' mean and M2), so that
        # with the denoising features the kernel still binds at most 8 images
        group_img = [("RGBA32F", "FLOAT_2D", "img_group", RW)] if strata else []
        self.accumulate = compute_shader(
            "stream_accumulate_comp.glsl",
            [("UINT_2D", "t_id"), ("UINT_2D", "t_depth"), ("FLOAT_2D", "t_color"), ("FLOAT_2D", "t_surf_color")]
            + ([("FLOAT_2D", "t_albedo"), ("FLOAT_2D", "t_normal")] if features else []),
            [("RGBA32F", "FLOAT_2D", "img_mean", RW), ("RGBA32F", "FLOAT_2D", "img_m2", RW),
             ("RGBA32F", "FLOAT_2D", "img_aux", RW), ("RGBA32F", "FLOAT_2D", "img_subvar", {"WRITE"})]
            + ([("RGBA32F", "FLOAT_2D", "img_feat_albedo", RW), ("RGBA32F", "FLOAT_2D", "img_feat_normal", RW)]
               if features else []) + group_img,
            [("IVEC4", "Params"), ("IVEC4", "TileParams")] + ([("IVEC4", "StrataParams")] if strata else []),
            [("NO_HIT_DEPTH", f"{NO_HIT_DEPTH:.1e}")] + feat_d + ([("STRATA", str(self.strata))] if strata else []))

    @staticmethod
    def candidates(kind: str = "tet", clip: bool = False, strata: int = 0):
        """The kernel that writes out one repetition's candidates (tests, checks)."""
        return compute_shader(
            "stream_candidates_comp.glsl", TABLE_SAMPLERS + ([("FLOAT_2D", "t_clip")] if clip else []),
            [("RGBA32F", "FLOAT_2D", "img_out", {"WRITE"}), ("RGBA32F", "FLOAT_2D", "img_out2", {"WRITE"})],
            [("MAT4", "ModelView"), ("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams"),
             ("IVEC4", "ListParams")], [("STREAM_CANDIDATES", "1")] + ([("CELL_HEX", "1")] if kind == "hex" else [])
            + ([("STREAM_CLIP", "1")] if clip else []) + ([("STRATA", str(int(strata)))] if strata else []),
            local=(SPLAT_GROUP, 1))

    @staticmethod
    def list_splat():
        """The splat of given particles (tests, benchmarks)."""
        return compute_shader(
            "stream_list_splat_comp.glsl", [("FLOAT_2D", "t_list"), ("FLOAT_2D", "t_list_id"), ("FLOAT_2D", "t_mask")],
            [("R32UI", "UINT_2D", "img_depth", RW), ("R32UI", "UINT_2D", "img_id", RW),
             ("R32UI", "UINT_2D", "img_flags", RW)],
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


def kernel_key(vol) -> tuple:
    """Which compiled kernels draw a volume: its kind of cell, whether its colour pass reads a
    colour field of its own (opacity from another field), and its combined opacity's GLSL."""
    return vol.kind, vol.color_nodes is not None, vol.opacity_glsl or ()


def opacity_samplers(opacity) -> list:
    return [("FLOAT_2D", "t_onodes")] if opacity else []


def opacity_defines(opacity) -> list:
    if not opacity:
        return []
    expr, lookups, n = opacity
    return [("OPACITY_EXPR", expr), ("OPACITY_LOOKUPS", lookups), ("OPACITY_CURVES", str(int(n)))]


def dispatch_groups(total: int) -> tuple[int, int]:
    gx = max(1, min(total, MAX_GROUPS))
    return gx, max(1, -(-total // gx))


class TileImages:
    """The images the passes of a streaming ensemble share: K repetition tiles of the (Ls·w)×(Ls·h)
    subpixels (nearest depth, winner id, its colour, with ``features`` the denoiser's albedo and
    normal, with ``surfaces`` the surfaces' colour, hit and depth buffer), the tie flags per tile and
    the tile mask, and the ensemble's running mean, M2, depth (aux), subpixel variance and, with
    ``strata``, the group means' state. K is the largest number of tiles that fits the texture size
    limit and ``tile_budget`` bytes (24 B per subpixel, 48 with surfaces, 32 more with features), at
    most ``max_tiles``."""

    def __init__(self, w: int, h: int, ls: int, max_tiles: int, tile_budget: int, surfaces: bool = False,
                 features: bool = False, strata: int = 0):
        import gpu

        self.w, self.h, self.ls = int(w), int(h), int(ls)
        self.W, self.H = self.w * self.ls, self.h * self.ls
        max_size = gpu.capabilities.max_texture_size_get()
        per_tile = self.W * self.H * ((48 if surfaces else 24) + (32 if features else 0))
        fit = (max_size // self.W) * (max_size // self.H)
        self.K = int(max(1, min(max_tiles, fit, tile_budget // max(per_tile, 1))))
        if fit < 1:
            raise streaming.StreamingUnsupported(f"{self.W}x{self.H} subpixels exceed the GPU's texture size {max_size}")
        self.tiles_x = max(1, min(self.K, max_size // self.W))
        self.tiles_y = -(-self.K // self.tiles_x)
        TW, TH = self.tiles_x * self.W, self.tiles_y * self.H
        self.TW, self.TH = TW, TH
        self.t_depth = gpu.types.GPUTexture((TW, TH), format="R32UI")
        self.t_id = gpu.types.GPUTexture((TW, TH), format="R32UI")
        self.t_color = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
        if features:
            self.t_albedo = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
            self.t_normal = gpu.types.GPUTexture((TW, TH), format="RGBA32F")
            self.img_feat_albedo = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
            self.img_feat_normal = gpu.types.GPUTexture((self.w, self.h), format="RGBA32F")
        if surfaces:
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
        if strata:
            self.img_group = gpu.types.GPUTexture((3 * self.w, self.h), format="RGBA32F")
        self.t_flags = gpu.types.GPUTexture((2, self.K), format="R32UI")
        self.t_mask_all = float_texture(np.ones((1, self.K, 1)))
        self.t_mask = self.t_mask_all

    def tile_groups(self, m: int) -> tuple[int, int]:
        """8×8 work groups covering the first m tiles only (a small dispatch costs what it holds)."""
        w = min(m, self.tiles_x) * self.W
        h = -(-m // self.tiles_x) * self.H
        return math.ceil(w / GROUP), math.ceil(h / GROUP)

    def flags(self) -> np.ndarray:
        """(K, 2) ties and id mismatches per tile of the last dispatch."""
        buf = self.t_flags.read()
        buf.dimensions = 2 * self.K
        return np.asarray(buf, dtype=np.uint32).reshape(self.K, 2)

    def release(self) -> None:
        """Drop the textures (the GPU memory goes when nothing else holds them)."""
        self.__dict__.clear()
