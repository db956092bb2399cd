"""The PBVR repetition loop on the GPU, with Blender's ``gpu`` module (PBVR.md §2–§3).

Per repetition k: clear the (Ls·w)×(Ls·h) float colour, hit-depth and depth buffers, draw
repetition k of every volume as opaque, depth-tested point sprites (exact coverage test in the
fragment shader), then one compute dispatch box-filters the subpixels and folds the result into
the running mean / M2 (Welford) images. Nothing is read back until the end (or at the few
checkpoints of error-driven rendering), so the per-repetition cost is one clear, one ranged draw
per volume and one dispatch.

Particles are uploaded once per block of repetitions and each repetition is drawn as a range
(``GPUBatch.draw_range``) of that block's vertex buffer.

This module needs a GPU context: call it from ``RenderEngine.render()`` of an engine with
``bl_use_gpu_context = True`` (or from a viewport draw callback).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..core.accumulation import EnsembleImage, rms_error, standard_error
from ..core.camera import Camera, CameraError, lens_view
from ..core.sampling import Particles
from ..core.shading import AMBIENT
from .gpu_resources import (GROUP, NO_HIT_DEPTH, bind_shader, read_texture,  # noqa: F401  (gpu_renderer.bind_shader)
                            shader_source)

# Largest point sprite drawn (pixels): llvmpipe's limit is 255. A particle whose candidate box is
# wider (it lies within about (depth of the volume)/MAX_POINT_SIZE of the eye at the automatic
# radius, and only when the (sub)pixel viewport is wider than that) is also drawn as a quad over
# its whole box (big_particle_distance, VolumeDraw.big_blocks), so its coverage stays exact.
MAX_POINT_SIZE = 255.0
# Quad corners (two triangles) of a big particle, in units of its candidate box.
_QUAD_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], dtype=np.float32)


class RenderCancelled(Exception):
    pass


def _pass_shader(name: str, varyings, inputs, extra_push=(), defines=(), features: bool = False):
    """A shader drawing into the repetition buffers: shared push constants (ModelView, ProjParams,
    ProjShift, ViewParams, LightParams), outputs out_color and out_depth, GLSL from ``gpu_shaders/NAME_*.glsl``.
    ``varyings`` are (interpolation, type, name), ``inputs`` (type, name) vertex attributes.
    ``features``: also out_albedo and out_normal (the denoiser's passes), with FEATURES defined."""
    import gpu

    iface = gpu.types.GPUStageInterfaceInfo(f"pbvr_{name}_iface")
    for interp, typ, var in varyings:
        getattr(iface, interp)(typ, var)
    info = gpu.types.GPUShaderCreateInfo()
    info.define("AMBIENT", f"{AMBIENT:.6f}")
    for key, value in defines:
        info.define(key, value)
    for typ, uniform in (("MAT4", "ModelView"), ("VEC4", "ProjParams"), ("VEC4", "ProjShift"), ("VEC4", "ViewParams"),
                         ("VEC4", "LightParams")) + tuple(extra_push):
        info.push_constant(typ, uniform)
    for slot, (typ, attr) in enumerate(inputs):
        info.vertex_in(slot, typ, attr)
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "out_color")
    info.fragment_out(1, "VEC4", "out_depth")
    if features:
        info.define("FEATURES", "1")
        info.fragment_out(2, "VEC4", "out_albedo")
        info.fragment_out(3, "VEC4", "out_normal")
    lib = shader_source("coverage_lib.glsl") + "\n" if name == "particle" else ""  # the shared coverage rule
    info.vertex_source(lib + shader_source(f"{name}_vert.glsl"))
    info.fragment_source(lib + shader_source(f"{name}_frag.glsl"))
    return gpu.shader.create_from_info(info)


def pano_big(camera: Camera, width: int, height: int, radius: float) -> Callable:
    """The particles whose sprite through a panoramic camera may be wider than a point sprite can be
    (MAX_POINT_SIZE): a function of view-space centres (n, 3), float32, giving their mask. It
    bounds the shader's box (coverage_lib.glsl pano_box) from above, with half of the largest
    sprite to spare: the eye inside or near a particle (its cap over a quarter turn), an
    equirectangular cap reaching a pole or the longitude seam, or wider than that in either
    direction; a fisheye's sector bound."""
    limit = 0.5 * (MAX_POINT_SIZE - 3.0)
    two_pi = 2.0 * math.pi

    def select(c):
        c = np.asarray(c, dtype=np.float64)
        L = np.linalg.norm(c, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(L > radius, radius / np.maximum(L, 1e-300), 1.0)
            alpha = np.arcsin(np.minimum(s, 1.0)) + 1e-4
            ch = c / np.maximum(L, 1e-300)[:, None]
            big = alpha >= 1.5
            if camera.panorama == "equirectangular":
                lat = np.arcsin(np.clip(ch[:, 1], -1.0, 1.0))
                lat_span = camera.latitude_max - camera.latitude_min
                lon_span = camera.longitude_max - camera.longitude_min
                lon = camera.longitude_min + np.mod(np.arctan2(ch[:, 0], -ch[:, 2]) - camera.longitude_min, two_pi)
                pole = np.abs(lat) + alpha >= 0.5 * math.pi - 1e-3
                dl = np.arcsin(np.minimum(np.sin(alpha) / np.maximum(np.cos(lat), 1e-300), 1.0)) + 1e-4
                seam = (lon - dl <= camera.longitude_min) | (lon + dl >= camera.longitude_min + two_pi)
                wide = (2.0 * dl / lon_span * width + 2.0 >= limit) | (2.0 * alpha / lat_span * height + 2.0 >= limit)
                big |= pole | seam | wide
            else:
                theta = np.arccos(np.clip(-ch[:, 2], -1.0, 1.0))
                if camera.panorama == "fisheye_equidistant":
                    R = lambda t: t / (0.5 * camera.fisheye_fov)  # noqa: E731
                else:
                    R = lambda t: 4.0 * camera.fisheye_lens / camera.sensor_width * np.sin(0.5 * t)  # noqa: E731
                R2, Rc, R1 = R(np.minimum(theta + alpha, math.pi)), R(theta), R(np.maximum(theta - alpha, 0.0))
                dpsi = np.where(np.sin(alpha) >= np.sin(theta), math.pi,
                                np.arcsin(np.minimum(np.sin(alpha) / np.maximum(np.sin(theta), 1e-300), 1.0)))
                h = np.where(theta <= alpha, R2 + Rc, np.maximum(R2 - Rc, Rc - R1) + Rc * dpsi) + 1e-4
                big |= 2.0 * h * 0.5 * max(width, height / max(camera.aspect, 1e-300)) + 2.0 >= limit
        return big

    return select


def _particle_shader(quad: bool = False, features: bool = False, pano: bool = False):
    """Point sprites, or (``quad``) the same candidate boxes as triangles with a ``corner`` input.
    ``pano``: through a panoramic camera (PANORAMA: each fragment's own ray, the angle test)."""
    inputs = [("VEC3", "pos"), ("VEC3", "color"), ("VEC3", "normal")] + ([("VEC2", "corner")] if quad else [])
    defines = [("MAX_POINT_SIZE", f"{MAX_POINT_SIZE:.1f}")] + ([("PARTICLE_QUAD", "1")] if quad else [])
    defines += [("PANORAMA", "1")] if pano else []
    varyings = [("flat", "VEC3", "v_center"), ("flat", "VEC3", "v_color")]
    if features:
        varyings += [("flat", "VEC3", "v_albedo"), ("flat", "VEC3", "v_fnormal")]
    return _pass_shader("particle", varyings, inputs, defines=defines, features=features)


def big_particle_distance(camera: Camera, width: int, height: int, radius: float, lens=None) -> float:
    """View-space distance from the eye within which a particle's candidate box may be wider than
    a point sprite can be (MAX_POINT_SIZE, with 3 pixels to spare for float32): 0 when no particle
    can be (the box is clipped to the ``width`` × ``height`` viewport), inf when every one can (ortho
    with a radius of more than ~MAX_POINT_SIZE/2 pixels).

    Perspective: a particle at distance L subtends the cone sin θ = r/L. It covers a pixel only if
    its centre direction is within ψ + θ of the axis (ψ: the angle of the viewport's corner), and
    then its box on the image plane is at most 2 sin θ / (cos²(ψ + θ) − sin²θ) wide (the shader's
    tangent-plane bounds with ch_z² + a² ≤ 1); that bound grows with θ, so the distance is r/sin θ*
    at the θ* where the bound, in pixels, reaches the largest sprite. ψ is taken at the window's
    farthest corner (lens shift); with ``lens`` (depth of field) the window of every lens point (moved
    by up to A/F) and the eye's move (up to A) are included.
    """
    limit = MAX_POINT_SIZE - 3.0
    if max(width, height) < limit or not radius > 0:
        return 0.0
    hx, hy, cx, cy = camera.window
    k = width / (2.0 * hx)  # pixels per image-plane unit (= height / (2 hy))
    if camera.type == "ortho":
        return math.inf if 2.0 * radius * k >= limit else 0.0
    a, g = (lens.radius, lens.radius / lens.focus) if lens is not None and lens.active else (0.0, 0.0)
    psi = math.atan(math.hypot(abs(cx) + hx + g, abs(cy) + hy + g))

    def too_wide(theta):
        den = math.cos(psi + theta) ** 2 - math.sin(theta) ** 2
        return den <= 0.0 or 2.0 * math.sin(theta) * k >= limit * den

    lo, hi = 0.0, 0.5 * math.pi - psi  # too_wide(0) is False, too_wide(hi) is True
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if too_wide(mid) else (mid, hi)
    return 1.01 * radius / math.sin(lo) + a if lo > 0 else math.inf


def surface_shader(features: bool = False):
    return _pass_shader("surface", [("smooth", "VEC3", "v_normal"), ("smooth", "VEC4", "v_color"),
                                    ("smooth", "FLOAT", "v_depth")],
                        [("VEC3", "pos"), ("VEC3", "nor"), ("VEC4", "col")], extra_push=[("IVEC4", "SurfParams")],
                        features=features)


def _accumulate_shader(features: bool = False):
    import gpu

    info = gpu.types.GPUShaderCreateInfo()
    info.define("NO_HIT_DEPTH", f"{NO_HIT_DEPTH:.1e}")
    if features:  # the denoiser's albedo and normal, averaged like Combined
        info.define("FEATURES", "1")
        info.image(4, "RGBA32F", "FLOAT_2D", "img_albedo", qualifiers={"READ", "WRITE"})
        info.image(5, "RGBA32F", "FLOAT_2D", "img_normal", qualifiers={"READ", "WRITE"})
        info.sampler(2, "FLOAT_2D", "sub_albedo")
        info.sampler(3, "FLOAT_2D", "sub_normal")
    info.image(0, "RGBA32F", "FLOAT_2D", "img_mean", qualifiers={"READ", "WRITE"})
    info.image(1, "RGBA32F", "FLOAT_2D", "img_m2", qualifiers={"READ", "WRITE"})
    info.image(2, "RGBA32F", "FLOAT_2D", "img_aux", qualifiers={"READ", "WRITE"})
    info.image(3, "RGBA32F", "FLOAT_2D", "img_subvar", qualifiers={"WRITE"})
    info.sampler(0, "FLOAT_2D", "sub_color")
    info.sampler(1, "FLOAT_2D", "sub_depth")
    info.push_constant("IVEC4", "Params")
    info.local_group_size(GROUP, GROUP, 1)
    info.compute_source(shader_source("accumulate_comp.glsl"))
    return gpu.shader.create_from_info(info)


@dataclass
class VolumeDraw:
    """One volume to draw: its particles and transforms.

    ``more`` is called with a repetition index k beyond the generated ones (error-driven
    rendering) and returns the particles of repetitions [k, k + n) for some n ≥ 1.
    """

    particles: Particles
    model_view: np.ndarray  # (4, 4) float64: object space (relative to the volume centre) -> view
    light_object: np.ndarray  # (3,) unit light direction in object space
    more: Callable[[int], Particles] | None = None
    blocks: list = field(default_factory=list)  # [(first_rep, n_reps, batch, offsets)]
    # Particles nearer than big_distance to the eye (view space) are also drawn as quads: set by
    # render_ensemble (big_particle_distance); big_blocks maps first_rep to (batch, offsets) of them.
    big_distance: float = 0.0
    big_blocks: dict = field(default_factory=dict)
    # a panoramic camera's (pano_big): view-space centres (n, 3) -> the mask of those drawn as quads
    big_select: Callable | None = None

    def upload(self, particles: Particles) -> None:
        import gpu

        fmt = gpu.types.GPUVertFormat()
        fmt.attr_add(id="pos", comp_type="F32", len=3, fetch_mode="FLOAT")
        fmt.attr_add(id="color", comp_type="F32", len=3, fetch_mode="FLOAT")
        fmt.attr_add(id="normal", comp_type="F32", len=3, fetch_mode="FLOAT")
        n = max(particles.count, 1)
        vbo = gpu.types.GPUVertBuf(fmt, n)
        pad = (lambda a: a) if particles.count else (lambda a: np.zeros((1, 3), np.float32))
        vbo.attr_fill("pos", np.ascontiguousarray(pad(particles.positions), dtype=np.float32))
        vbo.attr_fill("color", np.ascontiguousarray(pad(particles.colors), dtype=np.float32))
        vbo.attr_fill("normal", np.ascontiguousarray(pad(particles.normals), dtype=np.float32))
        batch = gpu.types.GPUBatch(type="POINTS", buf=vbo)
        self.blocks.append((particles.first_repetition, particles.repetition_level, batch, particles.offsets))
        if self.big_distance > 0:
            self.upload_big(particles)

    def big_indices(self, particles: Particles) -> np.ndarray:
        """Indices of the particles within big_distance of the eye (in chunks: no n×3 float64 copy)."""
        if not self.big_distance > 0 or particles.count == 0:
            return np.zeros(0, np.int64)
        if math.isinf(self.big_distance) and self.big_select is None:
            return np.arange(particles.count)
        rot = self.model_view[:3, :3].astype(np.float32)
        t = self.model_view[:3, 3].astype(np.float32)
        d2 = np.float32(self.big_distance) ** 2
        found = []
        step = 1 << 20
        for i in range(0, particles.count, step):
            c = particles.positions[i:i + step] @ rot.T + t
            near = self.big_select(c) if self.big_select is not None else np.einsum("ij,ij->i", c, c) < d2
            found.append(i + np.flatnonzero(near))
        return np.concatenate(found)

    def upload_big(self, particles: Particles) -> None:
        """Upload the block's big particles as quads (6 vertices each), unless already done."""
        import gpu

        if particles.first_repetition in self.big_blocks:
            return
        idx = self.big_indices(particles)
        entry = None
        if len(idx):
            fmt = gpu.types.GPUVertFormat()
            for name, n in (("pos", 3), ("color", 3), ("normal", 3), ("corner", 2)):
                fmt.attr_add(id=name, comp_type="F32", len=n, fetch_mode="FLOAT")
            vbo = gpu.types.GPUVertBuf(fmt, 6 * len(idx))
            for name, arr in (("pos", particles.positions), ("color", particles.colors),
                              ("normal", particles.normals)):
                vbo.attr_fill(name, np.ascontiguousarray(np.repeat(arr[idx], 6, axis=0), dtype=np.float32))
            vbo.attr_fill("corner", np.ascontiguousarray(np.tile(_QUAD_CORNERS, (len(idx), 1))))
            batch = gpu.types.GPUBatch(type="TRIS", buf=vbo)
            # per repetition of the block: [offsets[i], offsets[i+1]) of the big ones, in vertices
            offsets = 6 * np.searchsorted(idx, particles.offsets - particles.offsets[0])
            entry = (batch, offsets)
        self.big_blocks[particles.first_repetition] = entry

    def big_range_for(self, k: int):
        """(batch, first vertex, vertex count) of repetition k's big particles, or None."""
        for first, n, _, _ in self.blocks:
            if first <= k < first + n:
                entry = self.big_blocks.get(first)
                if entry is None:
                    return None
                batch, offsets = entry
                i = k - first
                count = int(offsets[i + 1] - offsets[i])
                return (batch, int(offsets[i]), count) if count else None
        return None

    def range_for(self, k: int):
        for first, n, batch, offsets in self.blocks:
            if first <= k < first + n:
                i = k - first
                return batch, int(offsets[i]), int(offsets[i + 1] - offsets[i])
        if self.more is None:
            return None
        self.upload(self.more(k))
        return self.range_for(k)


@dataclass
class SurfaceDraw:
    """Triangles drawn in every repetition: opaque, or kept per fragment with probability
    ``colors[:, 3]`` (stochastic transparency). Lines arrive here as camera-facing ribbons."""

    positions: np.ndarray  # (n, 3) object space
    normals: np.ndarray  # (n, 3); zero = unshaded
    colors: np.ndarray  # (n, 4) linear RGB + opacity
    triangles: np.ndarray  # (m, 3) int
    model_view: np.ndarray  # (4, 4)
    object_id: int = 0
    batch: object = None

    def upload(self) -> None:
        import gpu

        fmt = gpu.types.GPUVertFormat()
        fmt.attr_add(id="pos", comp_type="F32", len=3, fetch_mode="FLOAT")
        fmt.attr_add(id="nor", comp_type="F32", len=3, fetch_mode="FLOAT")
        fmt.attr_add(id="col", comp_type="F32", len=4, fetch_mode="FLOAT")
        vbo = gpu.types.GPUVertBuf(fmt, len(self.positions))
        vbo.attr_fill("pos", np.ascontiguousarray(self.positions, dtype=np.float32))
        vbo.attr_fill("nor", np.ascontiguousarray(self.normals, dtype=np.float32))
        vbo.attr_fill("col", np.ascontiguousarray(self.colors, dtype=np.float32))
        ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=np.ascontiguousarray(self.triangles, dtype=np.int32))
        self.batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)


@dataclass
class RenderStats:
    repetitions: int = 0
    particles_drawn: int = 0
    render_s: float = 0.0
    per_repetition_s: float = 0.0
    rms_error: float = float("nan")
    reached_target: bool = False


def projection_params(camera: Camera, near: float, far: float) -> tuple:
    """The particle and surface shaders' ProjParams (hx, hy, near, far) and ProjShift (cx, cy, 0, 0):
    the camera's window (core/camera.py) and depth range. A panoramic camera: near and far are
    distances from the eye, its parameters in place of the window (coverage_lib.glsl pano_dir):
    equirectangular (lat min, lat max, near, far), (0, lon min, lon max, 0); a fisheye
    (0, 0, near, far), (kind, fov, 4·lens/sensor, aspect)."""
    if camera.type == "pano":
        if camera.panorama == "equirectangular":
            return ((camera.latitude_min, camera.latitude_max, near, far),
                    (0.0, camera.longitude_min, camera.longitude_max, 0.0))
        kind = 1.0 if camera.panorama == "fisheye_equidistant" else 2.0
        return ((0.0, 0.0, near, far),
                (kind, camera.fisheye_fov, 4.0 * camera.fisheye_lens / camera.sensor_width, camera.aspect))
    hx, hy, cx, cy = camera.window
    return (hx, hy, near, far), (cx, cy, 0.0, 0.0)


def set_projection(shader, proj) -> None:
    shader.uniform_float("ProjParams", proj[0])
    shader.uniform_float("ProjShift", proj[1])


def _draw_ranges(shader, proj, volumes, range_of, mvs, lights, views) -> int:
    """Bind ``shader`` and draw ``range_of(v)`` (batch, first element, count; None: nothing) of each
    volume v with its matrix, light and view parameters; the elements drawn."""
    bind_shader(shader)
    set_projection(shader, proj)
    drawn = 0
    for v, mv, light, vp in zip(volumes, mvs, lights, views):
        rng = range_of(v)
        if rng is None:
            continue
        batch, start, count = rng
        shader.uniform_float("ViewParams", vp)
        shader.uniform_float("ModelView", mv)
        shader.uniform_float("LightParams", light)
        batch.draw_range(shader, elem_start=start, elem_count=count)
        drawn += count
    return drawn


def render_ensemble(
    volumes: list[VolumeDraw],
    camera: Camera,
    near: float,
    far: float,
    repetition_level: int,
    subpixel_level: int,
    radius,
    shading: str = "lambert",
    target_error: float = 0.0,
    max_repetitions: int = 1024,
    progress: Callable[[float], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
    surfaces: list[SurfaceDraw] | None = None,
    light_view: np.ndarray | None = None,
    seed: int = 0,
    first_repetition: int = 0,
    features: bool = False,
    lens=None,
) -> tuple[EnsembleImage, RenderStats]:
    """Run the repetition loop and return the ensemble image (mean, standard error, depth).

    The ensemble's repetition i draws the volumes' repetition ``first_repetition + i`` (a part of a
    bigger render, core/merge.py): the particles of that repetition and its surface hashes.

    With ``target_error`` > 0 repetitions continue past ``repetition_level`` until the image-wide
    RMS of the estimated standard error is ≤ target_error, or ``max_repetitions`` is reached.
    ``radius`` is one particle radius, or one per volume (overlapping volumes with their own radii
    fuse exactly: independent Poisson processes superpose, each drawn with its own radius).
    ``features``: also average the first hit's albedo and normal (the image's ``features``, the
    denoiser's passes: core/accumulation.EnsembleImage); the Combined drawing is unchanged.
    ``lens`` (a core.camera.Lens, perspective): depth of field, each repetition drawn through its own
    lens point (the seed's lens stream, as the streaming path's).
    """
    import gpu
    import mathutils

    t0 = time.perf_counter()
    w, h, ls = camera.width, camera.height, int(subpixel_level)
    W, H = w * ls, h * ls
    pano = camera.type == "pano"
    if pano and (surfaces or (lens is not None and lens.active)):
        raise CameraError("a panoramic camera renders volumes only, without depth of field (surfaces, lines "
                          "and the lens need a perspective camera)")
    pshader = _particle_shader(features=features, pano=pano)
    cshader = _accumulate_shader(features)
    radii = [float(r) for r in radius] if np.ndim(radius) else [float(radius)] * len(volumes)
    if len(radii) != len(volumes):
        raise ValueError(f"{len(radii)} radii for {len(volumes)} volumes")
    if pano:  # a box wider than a point sprite can be anywhere (the poles, the seam): pano_big selects them
        bigs = [math.inf if max(W, H) >= MAX_POINT_SIZE - 3.0 else 0.0 for _ in radii]
    else:
        bigs = [big_particle_distance(camera, W, H, r, lens) for r in radii]
    qshader = _particle_shader(quad=True, features=features, pano=pano) if any(b > 0 for b in bigs) else None
    for v, big, r in zip(volumes, bigs, radii):
        v.big_distance = big
        v.big_select = pano_big(camera, W, H, r) if pano and big > 0 else None
        if big > 0 and v.particles is not None and any(b[0] == v.particles.first_repetition for b in v.blocks):
            v.upload_big(v.particles)
    surfaces = [sf for sf in (surfaces or []) if len(sf.triangles)]
    sshader = surface_shader(features) if surfaces else None
    for sf in surfaces:
        sf.upload()
    smvs = [mathutils.Matrix(sf.model_view.tolist()) for sf in surfaces]
    lv = np.asarray(light_view if light_view is not None else (0.0, 0.0, 1.0), dtype=np.float64)
    slight = tuple(float(x) for x in lv / (np.linalg.norm(lv) or 1.0)) + (1.0 if shading == "lambert" else 0.0,)
    sub_color = gpu.types.GPUTexture((W, H), format="RGBA32F")
    sub_hit = gpu.types.GPUTexture((W, H), format="R32F")  # hit depth, 0 = none
    sub_depth = gpu.types.GPUTexture((W, H), format="DEPTH_COMPONENT32F")
    slots = (sub_color, sub_hit)
    if features:
        sub_albedo = gpu.types.GPUTexture((W, H), format="RGBA32F")
        sub_normal = gpu.types.GPUTexture((W, H), format="RGBA32F")
        img_albedo = gpu.types.GPUTexture((w, h), format="RGBA32F")
        img_normal = gpu.types.GPUTexture((w, h), format="RGBA32F")
        slots += (sub_albedo, sub_normal)
    fb = gpu.types.GPUFrameBuffer(depth_slot=sub_depth, color_slots=slots)
    img_mean = gpu.types.GPUTexture((w, h), format="RGBA32F")
    img_m2 = gpu.types.GPUTexture((w, h), format="RGBA32F")
    img_aux = gpu.types.GPUTexture((w, h), format="RGBA32F")
    img_subvar = gpu.types.GPUTexture((w, h), format="RGBA32F")
    img_subvar.clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))

    proj = projection_params(camera, near, far)
    views = [(float(W), float(H), r, 1.0 if camera.type == "ortho" else 0.0) for r in radii]
    view = views[0] if views else (float(W), float(H), 1.0, 1.0 if camera.type == "ortho" else 0.0)
    lambert = 1.0 if shading == "lambert" else 0.0
    mvs = [mathutils.Matrix(v.model_view.tolist()) for v in volumes]
    lights = [tuple(float(x) for x in v.light_object) + (lambert,) for v in volumes]

    target = float(target_error) if target_error and target_error > 0 else 0.0
    cap = max(int(max_repetitions), int(repetition_level)) if target else int(repetition_level)
    next_check = int(repetition_level)
    stats = RenderStats()
    k = 0
    def particle_range(v):  # repetition k's particles of v, None if it has none
        rng = v.range_for(first_repetition + k)
        return None if rng is None or rng[2] == 0 else rng

    lens = lens if lens is not None and lens.active else None
    proj0 = proj
    while k < cap:
        if cancelled is not None and cancelled():
            raise RenderCancelled()
        if lens is not None:  # depth of field: repetition k through its own lens point (core/camera.py Lens)
            o = lens.window_offsets(lens.offsets(seed, first_repetition + k, 1))[0]
            t = lens_view(o)
            mvs = [mathutils.Matrix((t @ v.model_view).tolist()) for v in volumes]
            smvs = [mathutils.Matrix((t @ sf.model_view).tolist()) for sf in surfaces]
            proj = (proj0[0], (proj0[1][0] - o[2], proj0[1][1] - o[3], 0.0, 0.0))
        with fb.bind():
            gpu.state.viewport_set(0, 0, W, H)
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            gpu.state.depth_test_set("LESS")
            gpu.state.depth_mask_set(True)
            gpu.state.blend_set("NONE")
            gpu.state.program_point_size_set(True)
            stats.particles_drawn += _draw_ranges(pshader, proj, volumes, particle_range, mvs, lights, views)
            gpu.state.program_point_size_set(False)
            if qshader is not None:
                # the particles near the eye whose sprite the point-size limit would cut, in full
                # (the same opaque fragments twice where the point already covered them)
                gpu.state.face_culling_set("NONE")
                _draw_ranges(qshader, proj, volumes, lambda v: v.big_range_for(first_repetition + k), mvs, lights,
                             views)
            if surfaces:
                gpu.state.face_culling_set("NONE")
                bind_shader(sshader)
                set_projection(sshader, proj)
                sshader.uniform_float("ViewParams", view)
                sshader.uniform_float("LightParams", slight)
                for sf, mv in zip(surfaces, smvs):
                    sshader.uniform_float("ModelView", mv)
                    sshader.uniform_int("SurfParams", (first_repetition + k, sf.object_id, int(seed) & 0x7FFFFFFF, 0))
                    sf.batch.draw(sshader)
            gpu.state.depth_test_set("NONE")
        k += 1
        bind_shader(cshader)
        cshader.image("img_mean", img_mean)
        cshader.image("img_m2", img_m2)
        cshader.image("img_aux", img_aux)
        cshader.image("img_subvar", img_subvar)
        cshader.uniform_sampler("sub_color", sub_color)
        cshader.uniform_sampler("sub_depth", sub_hit)
        if features:
            cshader.image("img_albedo", img_albedo)
            cshader.image("img_normal", img_normal)
            cshader.uniform_sampler("sub_albedo", sub_albedo)
            cshader.uniform_sampler("sub_normal", sub_normal)
        cshader.uniform_int("Params", (ls, k, w, h))
        gpu.compute.dispatch(cshader, math.ceil(w / GROUP), math.ceil(h / GROUP), 1)
        if progress is not None:
            progress(k / (cap if target else repetition_level))
        if target and k >= next_check:
            m2 = read_texture(img_m2, w, h)
            sv = read_texture(img_subvar, w, h) if k == 1 else np.zeros_like(m2)
            stats.rms_error = rms_error(standard_error(m2, sv, k, ls))
            if stats.rms_error <= target:
                stats.reached_target = True
                break
            # predict the repetitions still needed from σ/√k, and check again there
            need = int(math.ceil(k * (stats.rms_error / target) ** 2))
            next_check = min(cap, max(k + 1, min(2 * k, need)))
    gpu.state.depth_mask_set(False)

    mean = read_texture(img_mean, w, h)
    m2 = read_texture(img_m2, w, h)
    aux = read_texture(img_aux, w, h)
    subvar = read_texture(img_subvar, w, h)
    err = standard_error(m2, subvar, k, ls)
    depth = aux[..., 0].copy()
    depth[depth >= NO_HIT_DEPTH * 0.5] = np.inf
    stats.repetitions = k
    stats.render_s = time.perf_counter() - t0
    stats.per_repetition_s = stats.render_s / max(k, 1)
    stats.rms_error = rms_error(err)
    if target:
        stats.reached_target = stats.rms_error <= target
    image = EnsembleImage(rgba=mean, error=err, depth=depth, meta={},
                          stats={"n": np.full(mean.shape, k, np.float32), "mean": mean.copy(), "M2": m2,
                                 "subvar": subvar if ls > 1 else np.zeros_like(m2)})
    if features:
        image.features = {"albedo": read_texture(img_albedo, w, h), "normal": read_texture(img_normal, w, h)}
    return image, stats
