"""The I-PBR pass of the streaming ensemble: :class:`IPBRPass`, run by
:class:`ensemble.EnsembleRenderer` next to its particle splat when its ``method`` is "ipbr" or
"hybrid". Per volume of tetrahedra it chooses the cells it draws (``core/ipbr.py``: all visible
ones, or by the hybrid's cost rule), takes them out of the particles' view tables, and per
repetition tile writes their events into the same depth and id images as the particles and the
surfaces (``gpu_shaders/ipbr_splat_comp.glsl``), then their colours (``ipbr_color_comp.glsl``).
Needs a GPU context, like the ensemble."""
from __future__ import annotations

import numpy as np

from ..core import ipbr, streaming
from ..core.shading import AMBIENT
from .ensemble_passes import Block, RenderPass
from .gpu_resources import (GROUP, RW, SPLAT_GROUP, STREAM_LIBS, TABLE_SAMPLERS, bind_shader, compute_shader,
                            dispatch_groups, float_texture, table_texture)


def _shader(main: str, samplers, images, push, defines):
    """An I-PBR kernel: the streaming kernels' libraries and ipbr_lib.glsl, then ``main``."""
    local = (SPLAT_GROUP, 1) if main == "ipbr_splat_comp.glsl" else (GROUP, GROUP)
    return compute_shader(main, samplers, images, push, defines, local=local, libs=(*STREAM_LIBS, "ipbr_lib.glsl"))


class IPBRPass(RenderPass):
    """I-PBR for the draws of one :class:`~ensemble.EnsembleRenderer` (see the module docstring): a
    pass of :mod:`.ensemble_passes`' protocol, set up for its renderer."""

    def __init__(self, method: str, kappa: float = ipbr.KAPPA):
        if method not in ("ipbr", "hybrid"):
            raise ValueError(f"the I-PBR pass runs for method ipbr or hybrid, not {method!r}")
        self.method, self.kappa = method, float(kappa)
        self.pairs = 0  # (cell, pixel) pairs drawn, all repetitions
        self.events = 0

    def setup(self, renderer) -> None:
        """Compile the I-PBR kernels for the renderer's settings (clip, Ls, strata, features)."""
        import gpu

        super().setup(renderer)
        precise = [("PRECISE", "precise")] if gpu.platform.backend_type_get() == "OPENGL" else []
        clip_s, clip_d = ([("FLOAT_2D", "t_clip")], [("STREAM_CLIP", "1")]) if renderer.clip else ([], [])
        own = [("FLOAT_2D", "t_ipbr_tf"), ("FLOAT_2D", "t_ipbr_rec"), ("FLOAT_2D", "t_ipbr_groups")]
        defines = [("STREAM_CANDIDATES", "1"), ("IPBR_LS", str(renderer.ls)), ("IPBR_GROUP", str(ipbr.PAIR_GROUP)),
                   ("AMBIENT", f"{AMBIENT:.6f}"),
                   # stream_lib's to_view() names ModelView, which these kernels never call nor declare
                   ("ModelView", "RayMatrix")] + precise + clip_d
        # stratified events (core/ipbr.py): over a pixel's subpixels, and the repetitions of a group
        if renderer.ls > 1 and renderer.ipbr_subpixel_strata:
            defines.append(("IPBR_SUBPIXEL_STRATA", "1"))
        if renderer.strata:
            defines.append(("STRATA", str(renderer.strata)))
        push = [("MAT4", "RayMatrix"), ("VEC4", "ViewParams"), ("IVEC4", "StreamParams"), ("IVEC4", "TileParams")]
        flags = ("R32UI", "UINT_2D", "img_flags", RW)
        self.splat_shader = _shader(
            "ipbr_splat_comp.glsl", TABLE_SAMPLERS + own + clip_s,
            [("R32UI", "UINT_2D", "img_depth", RW), ("R32UI", "UINT_2D", "img_id", RW), flags], push,
            defines + [("IPBR_SPLAT", "1")])
        feats = getattr(renderer, "features", False)  # the denoiser's albedo and normal
        feat_w = [("RGBA32F", "FLOAT_2D", "img_albedo", {"WRITE"}), ("RGBA32F", "FLOAT_2D", "img_normal", {"WRITE"})]
        self.color_shader = _shader(
            "ipbr_color_comp.glsl", TABLE_SAMPLERS + own + clip_s + [("UINT_2D", "t_id"), ("UINT_2D", "t_depth")],
            [("RGBA32F", "FLOAT_2D", "img_color", {"WRITE"}), flags] + (feat_w if feats else []),
            push + [("VEC4", "LightParams")],
            defines + [("STREAM_COLOR", "1")] + ([("STREAM_FEATURES", "1")] if feats else []))
        self.features = feats
        self.t_dummy = float_texture(np.zeros((1, 1, 1)))

    # -- per camera ---------------------------------------------------------------------------------
    def plan(self, d) -> None:
        """Choose d's I-PBR cells, take them out of its particle view tables, build its pair tables."""
        r = self.r
        vol = d.volume
        d.ipbr = None
        # trilinear cells, and volumes coloured by another field than their opacity's, stay
        # particles (core/ipbr.py: not done here)
        if vol.kind != "tet" or getattr(vol, "color_nodes", None) is not None:
            return
        if vol.opacity_nodes is not None:  # opacity from several fields (core/opacity.py): I-PBR's
            return  # closed-form optical depth takes one curve of one field; particles instead

        cells = ipbr.choose_cells(vol, d.view, d.model_view, r.window, r.ortho, r.w, r.h, r.ls, self.method,
                                  self.kappa)
        if len(cells) == 0:
            return
        exclude = np.zeros(vol.n_cells, dtype=bool)
        exclude[cells] = True
        d.view = streaming.view_tables(vol, d.model_view, r.window, r.ortho, r.W, d.radius,
                                       optical_depth_cut=d.optical_depth_cut, clip=d.clip, exclude=exclude)
        d.ipbr = ipbr.pair_tables(vol, cells, d.model_view, r.window, r.ortho, r.w, r.h, r.ls)
        tx = d.textures
        tf_table = ipbr.opacity_table(vol.tf)
        tf_table[0, 2:] = (r.hx, r.hy)  # the image plane's half extent (the colour pass's normals)
        tf_table = np.vstack([tf_table, [[r.cx, r.cy, 0.0, 0.0]]])  # and the window's centre, after the knots
        tx["t_ipbr_tf"] = float_texture(tf_table[None])
        tx["t_ipbr_rec"] = table_texture(d.ipbr.records)
        tx["t_ipbr_groups"] = table_texture(d.ipbr.groups.astype(np.float64), 1)
        mv = np.asarray(d.model_view, dtype=np.float64)
        d.ipbr_ray = np.linalg.inv(mv) @ ipbr.window_matrix(r.window, r.ortho)

    # -- per dispatch -------------------------------------------------------------------------------
    def draw(self, block: Block, stage: str) -> None:
        tiles = block.tiles(self.r.images.tiles_x)
        if stage in ("splat", "exact_ids"):
            self.splat(0 if stage == "splat" else 1, block.k0, tiles)
        elif stage == "color":
            self.color(block.k0, tiles)

    def _bind(self, s, d, vi, k0, tiles, count, pass_):
        import mathutils

        r = self.r
        bind_shader(s)
        s.image("img_flags", r.images.t_flags)
        r.bind_tables(s, d, self.t_dummy)
        for name in ("t_ipbr_tf", "t_ipbr_rec", "t_ipbr_groups"):
            s.uniform_sampler(name, d.textures[name])
        if r.clip:
            s.uniform_sampler("t_clip", d.textures["t_clip"])
        s.uniform_float("RayMatrix", mathutils.Matrix(d.ipbr_ray.tolist()))
        s.uniform_float("ViewParams", r.view_params(d))
        s.uniform_int("StreamParams", (r.seed, k0, count, pass_))
        s.uniform_int("TileParams", tiles + (vi, d.volume.n_knots))

    def splat(self, pass_: int, k0: int, tiles) -> None:
        import gpu

        for vi, d in enumerate(self.r.draws):
            if d.ipbr is None or d.ipbr.n_groups == 0:
                continue
            s = self.splat_shader
            self._bind(s, d, vi, k0, tiles, d.ipbr.n_groups, pass_)
            s.image("img_depth", self.r.images.t_depth)
            s.image("img_id", self.r.images.t_id)
            gpu.compute.dispatch(s, *dispatch_groups(tiles[1] * d.ipbr.n_groups), 1)
            if pass_ == 0:
                self.pairs += tiles[1] * d.ipbr.n_pairs

    def color(self, k0: int, tiles) -> None:
        import gpu

        r = self.r
        for vi, d in enumerate(r.draws):
            if d.ipbr is None or d.ipbr.n_groups == 0:
                continue
            s = self.color_shader
            self._bind(s, d, vi, k0, tiles, d.ipbr.n_groups, 0)
            r.bind_color_targets(s, d)
            gpu.compute.dispatch(s, *r.images.tile_groups(tiles[1]), 1)

    def resident_bytes(self) -> int:
        return int(sum(d.ipbr.resident_bytes() for d in self.r.draws if getattr(d, "ipbr", None) is not None))

    def release(self) -> None:
        self.splat_shader = self.color_shader = self.t_dummy = None
        super().release()
