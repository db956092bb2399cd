"""The passes of the streaming ensemble (:class:`.ensemble.EnsembleRenderer`), one object per thing
it draws, behind one protocol (:class:`RenderPass`: ``setup``, ``plan``, ``draw``, ``release``).

A dispatch of m ≤ K repetitions (a :class:`Block`) runs the stages in order, each pass doing its part:

- ``surfaces``: surfaces and lines rasterised into the m tiles (:class:`SurfacePass`, stochastic
  transparency, repetition k in tile k); the loop then starts each tile's depth at theirs;
- ``splat``: every candidate's depth into the tiles by an atomic minimum, tentative ids
  (:class:`ParticlePass`, then I-PBR's :class:`~.ipbr_pass.IPBRPass`);
- ``color``: each winner made again from its id, its shaded colour written;
- ``exact_ids`` (only for the tiles with a tie or a raced id write): the exact id pass, after
  which ``color`` runs again;
- ``accumulate``: the tiles folded into the ensemble's mean and M2 (:class:`AccumulatePass`; the
  partitioned path reads them back instead, ``partitioned.ReadBackPass``).

Which volume passes run is the method's (``core.ipbr.METHOD_TABLE``: its ``passes``, the names in
:data:`PASSES`); a new way of drawing cells is a class here and a name in that table, not a branch
in the loop. The passes share the renderer's :class:`~.gpu_resources.TileImages` (``r.images``)
and its kernels (``r.kernels``). Needs a GPU context.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.camera import lens_view
from .gpu_renderer import projection_params, set_projection, surface_shader
from .gpu_resources import GROUP, bind_shader, dispatch_groups, float_texture, kernel_key, table_texture

STAGES = ("surfaces", "splat", "color", "exact_ids", "accumulate")


@dataclass
class Block:
    """One dispatch: repetitions [k0, k0 + m) of the seed's streams in tiles 0..m−1; ``e0`` the
    first one's index in the ensemble."""

    k0: int
    e0: int
    m: int

    def tiles(self, tiles_x: int) -> tuple[int, int]:
        return tiles_x, self.m


class RenderPass:
    """The protocol of a pass: ``setup(r)`` once for the renderer ``r`` (its draws, images and
    settings: compile kernels, allocate what the pass keeps), ``plan(d)`` per volume draw and camera
    (before its tables are uploaded), ``draw(block, stage)`` its part of a stage of a dispatch, and
    ``release()`` at the end."""

    def setup(self, r) -> None:
        self.r = r

    def plan(self, d) -> None:
        pass

    def draw(self, block: Block, stage: str) -> None:
        pass

    def release(self) -> None:
        self.r = None


class SurfacePass(RenderPass):
    """Surfaces and lines, rasterised into the tiles before the volumes (stochastic transparency)."""

    def setup(self, r) -> None:
        super().setup(r)
        self.shader = surface_shader()
        for sf in r.surfaces:
            sf.upload()

    def draw(self, block: Block, stage: str) -> None:
        if stage != "surfaces":
            return
        import gpu
        import mathutils

        r, im, s = self.r, self.r.images, self.shader
        with im.fb.bind():
            im.fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS")
            gpu.state.depth_mask_set(True)
            gpu.state.blend_set("NONE")
            gpu.state.face_culling_set("NONE")
            bind_shader(s)
            proj = projection_params(r.camera, r.near, r.far)
            set_projection(s, proj)
            s.uniform_float("ViewParams", (float(im.W), float(im.H), 0.0, 1.0 if r.ortho else 0.0))
            s.uniform_float("LightParams", r.surface_light)
            mvs = [mathutils.Matrix(sf.model_view.tolist()) for sf in r.surfaces]
            lens = r.lens_table(block.k0, block.m) if r.lens else None
            for t in range(block.m):
                ox, oy = (t % im.tiles_x) * im.W, (t // im.tiles_x) * im.H
                gpu.state.viewport_set(ox, oy, im.W, im.H)
                if lens is not None:  # depth of field: this repetition's lens point (ensemble.lens_table)
                    mvs = [mathutils.Matrix((lens_view(lens[t]) @ sf.model_view).tolist())
                           for sf in r.surfaces]
                    set_projection(s, (proj[0], (proj[1][0] - lens[t, 2], proj[1][1] - lens[t, 3], 0.0, 0.0)))
                for sf, mv in zip(r.surfaces, mvs):
                    s.uniform_float("ModelView", mv)
                    s.uniform_int("SurfParams", (block.k0 + t, sf.object_id, r.seed, 0))
                    sf.batch.draw(s)
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)

    def release(self) -> None:
        self.shader = None
        super().release()


class ParticlePass(RenderPass):
    """O-PBR: every volume's candidates made on the GPU from its tables (streaming PBVR), splatted
    by their depth, the winners' colours made again from their ids."""

    def draw(self, block: Block, stage: str) -> None:
        import mathutils

        r = self.r
        tiles = block.tiles(r.images.tiles_x)
        if stage == "splat":  # the dispatch's candidate counts (prefix sums per block) and matrices
            self.offsets = []
            for vi, d in enumerate(r.draws):
                off = d.view.offsets(r.seed, block.k0, block.m, vi, r.sampling, r.strata or 1)
                r.candidates += int(off[:, -1].sum())
                self.offsets.append(table_texture(off.ravel().astype(np.float64), 1))
            self.mvs = [mathutils.Matrix(d.model_view.tolist()) for d in r.draws]
            self.lens = float_texture(r.lens_table(block.k0, block.m).astype(np.float32)[None]) if r.lens else None
            self.splat(0, block.k0, tiles, self.offsets, self.mvs)
        elif stage == "exact_ids":
            self.splat(1, block.k0, tiles, self.offsets, self.mvs)
        elif stage == "color":
            self.color(block.k0, tiles, self.offsets, self.mvs)
        elif stage == "accumulate":
            self.offsets = self.mvs = self.lens = None

    def _volume_pass(self, which: str, d, vi: int, k0: int, tiles, offsets, mvs, count: int, pass_: int = 0):
        """Bind the kernel ``which`` ("splat" or "color") of d's kind with d's tables and uniforms;
        ``count`` is StreamParams.z (work groups for the splat, blocks for the colour pass)."""
        r = self.r
        s = getattr(r.kernels[kernel_key(d.volume)], which)
        bind_shader(s)
        if which == "color" and d.volume.color_nodes is not None:
            s.uniform_sampler("t_colnodes", d.textures["t_colnodes"])
        if d.volume.opacity_nodes is not None:
            s.uniform_sampler("t_onodes", d.textures["t_onodes"])
        s.image("img_flags", r.images.t_flags)
        r.bind_tables(s, d, offsets[vi])
        s.uniform_float("ModelView", mvs[vi])
        s.uniform_float("ViewParams", r.view_params(d))
        s.uniform_int("StreamParams", (r.seed, k0, count, pass_))
        s.uniform_int("TileParams", tiles + (vi, d.volume.n_knots))
        return s

    def splat(self, pass_: int, k0: int, tiles, offsets, mvs) -> None:
        """The splat kernels of every volume: pass 0 (depths, tentative ids) or 1 (exact ids)."""
        import gpu

        r = self.r
        for vi, d in enumerate(r.draws):
            if d.view.n_blocks == 0:
                continue
            s = self._volume_pass("splat", d, vi, k0, tiles, offsets, mvs, d.view.n_groups, pass_)
            s.image("img_depth", r.images.t_depth)
            s.image("img_id", r.images.t_id)
            s.uniform_float("ProjParams", r.window)
            s.uniform_sampler("t_groups", d.textures["t_groups"])
            if r.clip:
                s.uniform_sampler("t_clip", d.textures["t_clip"])
            if r.lens:
                s.uniform_sampler("t_lens", self.lens)
            gpu.compute.dispatch(s, *dispatch_groups(tiles[1] * d.view.n_groups), 1)

    def color(self, k0: int, tiles, offsets, mvs) -> None:
        import gpu

        r = self.r
        for vi, d in enumerate(r.draws):
            if d.view.n_blocks == 0:
                continue
            c = self._volume_pass("color", d, vi, k0, tiles, offsets, mvs, d.view.n_blocks)
            r.bind_color_targets(c, d)
            gpu.compute.dispatch(c, *r.images.tile_groups(tiles[1]), 1)


class AccumulatePass(RenderPass):
    """The m tiles folded into the ensemble's running mean and M2 (Welford, in repetition order),
    its nearest depth and, stratified, the group means' state."""

    def draw(self, block: Block, stage: str) -> None:
        if stage != "accumulate":
            return
        import gpu

        r, im = self.r, self.r.images
        a = r.shaders.accumulate
        bind_shader(a)
        for name in ("t_id", "t_depth", "t_color", "t_surf_color"):
            a.uniform_sampler(name, getattr(im, name))
        for name in ("img_mean", "img_m2", "img_aux", "img_subvar") + (("img_group",) if r.strata else ()):
            a.image(name, getattr(im, name))
        if r.features:
            a.uniform_sampler("t_albedo", im.t_albedo)
            a.uniform_sampler("t_normal", im.t_normal)
            a.image("img_feat_albedo", im.img_feat_albedo)
            a.image("img_feat_normal", im.img_feat_normal)
        a.uniform_int("Params", (r.ls, block.e0, im.w, im.h))
        if r.strata:
            a.uniform_int("StrataParams", (r.first_repetition, 0, 0, 0))
        a.uniform_int("TileParams", (im.tiles_x, block.m, im.W, im.H))
        gpu.compute.dispatch(a, math.ceil(im.w / GROUP), math.ceil(im.h / GROUP), 1)
