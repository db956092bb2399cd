"""The GPU accumulation kernels that render (issue 15: the Welford test used a CPU twin production
never called): ``stream_accumulate_comp.glsl`` (streaming, K tiles per dispatch, several
dispatches) and ``accumulate_comp.glsl`` (stored particles, one repetition per dispatch) on known
inputs, against a float64 box filter and Welford update: mean, M2, the first repetition's subpixel
variance, the nearest depth, and the standard error the host makes of them."""
from __future__ import annotations

import math

import numpy as np

NO_ID = 0xFFFFFFFF
EMPTY = 0x7F7FFFFF

_COPY = """
void main()
{
  ivec2 p = ivec2(gl_GlobalInvocationID.xy);
  if (p.x >= Size.x || p.y >= Size.y) {
    return;
  }
  vec2 v = texelFetch(src, p, 0).xy;
  imageStore(dst, p, uvec4((uint(v.x) << 16u) | uint(v.y)));
}
"""


def _uint_texture(a: np.ndarray):
    """An R32UI texture holding the (H, W) uint32 array a (row 0 = y 0): the Python API uploads
    float data only, so the two 16-bit halves go up as floats and a kernel puts them together."""
    import gpu

    from pbvr.addon.render import ensemble
    from pbvr.addon.render.gpu_renderer import bind_shader

    H, W = a.shape
    info = gpu.types.GPUShaderCreateInfo()
    info.sampler(0, "FLOAT_2D", "src")
    info.image(0, "R32UI", "UINT_2D", "dst", qualifiers={"WRITE"})
    info.push_constant("IVEC4", "Size")
    info.local_group_size(8, 8, 1)
    info.compute_source(_COPY)
    sh = gpu.shader.create_from_info(info)
    halves = np.stack([(a >> 16).astype(np.float64), (a & 0xFFFF).astype(np.float64)], axis=-1)
    src = ensemble.float_texture(halves)
    dst = gpu.types.GPUTexture((W, H), format="R32UI")
    bind_shader(sh)
    sh.uniform_sampler("src", src)
    sh.image("dst", dst)
    sh.uniform_int("Size", (W, H, 0, 0))
    gpu.compute.dispatch(sh, math.ceil(W / 8), math.ceil(H / 8), 1)
    return dst


def _read(tex, w, h):
    """(h, w, 4) in texture order (row 0 = y 0)."""
    buf = tex.read()
    buf.dimensions = w * h * 4
    return np.asarray(buf, dtype=np.float32).reshape(h, w, 4).copy()


def _subpixels(rng, H, W, p_particle=0.5, p_surface=0.2):
    """One repetition's subpixels: ids, depth bits, particle colours, surface colours, and the
    colour each contributes (particle, else surface, else transparent black)."""
    kind = rng.choice(3, size=(H, W), p=[p_particle, p_surface, 1 - p_particle - p_surface])
    depth = rng.uniform(0.5, 20.0, (H, W)).astype(np.float32)
    bits = np.where(kind < 2, depth.view(np.uint32), np.uint32(EMPTY)).astype(np.uint32)
    ids = np.where(kind == 0, rng.integers(0, 1 << 28, (H, W)), NO_ID).astype(np.uint32)
    color = np.concatenate([rng.uniform(0, 1, (H, W, 3)), np.ones((H, W, 1))], -1).astype(np.float32)
    surf = rng.uniform(0, 1, (H, W, 4)).astype(np.float32)
    surf[..., :3] *= surf[..., 3:]  # premultiplied
    # what the kernel must read: the particle's colour where an id won, the surface's where only
    # the surface was hit; garbage elsewhere must be ignored
    color[kind != 0] = rng.uniform(5, 9, (np.count_nonzero(kind != 0), 4))
    surf[kind == 2] = rng.uniform(5, 9, (np.count_nonzero(kind == 2), 4))
    seen = np.where((kind == 0)[..., None], color, np.where((kind == 1)[..., None], surf, 0.0)).astype(np.float64)
    hit_depth = np.where(kind < 2, depth.astype(np.float64), np.inf)
    return ids, bits, color, surf, seen, hit_depth


def _welford64(xs):
    """float64 mean, M2 and standard error of a stack of repetition images (R, h, w, 4)."""
    xs = np.asarray(xs, dtype=np.float64)
    mean = xs.mean(axis=0)
    m2 = ((xs - mean) ** 2).sum(axis=0)
    return mean, m2, xs.std(axis=0, ddof=1) / math.sqrt(len(xs))


def _box(sub, ls):
    H, W = sub.shape[:2]
    return sub.reshape(H // ls, ls, W // ls, ls, -1)


def test_stream_accumulate_kernel_against_float64_welford(blender):
    """Two dispatches (5 tiles, then 4, on a 3-tile-wide tiled image) of the streaming kernel."""
    import gpu

    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core.accumulation import standard_error
    from pbvr.addon.render.gpu_renderer import bind_shader

    w, h, ls = 5, 4, 2
    W, H = w * ls, h * ls
    tiles_x, K = 3, 5
    TW, TH = tiles_x * W, -(-K // tiles_x) * H
    rng = np.random.default_rng(11)
    dispatches = [5, 4]
    reps = [_subpixels(rng, H, W) for _ in range(sum(dispatches))]

    def tiled(arrays, m, fill):
        out = np.full((TH, TW) + arrays[0].shape[2:], fill, dtype=arrays[0].dtype)
        for t in range(m):
            ox, oy = (t % tiles_x) * W, (t // tiles_x) * H
            out[oy:oy + H, ox:ox + W] = arrays[t]
        return out

    def fn():
        acc = ensemble.StreamShaders("tet").accumulate
        img = {n: gpu.types.GPUTexture((w, h), format="RGBA32F") for n in ("img_mean", "img_m2", "img_aux", "img_subvar")}
        img["img_subvar"].clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))
        for n in ("img_mean", "img_m2", "img_aux"):  # garbage: the first dispatch must not read it
            img[n].clear(format="FLOAT", value=(7.0, 7.0, 7.0, 7.0))
        k0, keep = 0, []
        for m in dispatches:
            part = reps[k0:k0 + m]
            t_id = _uint_texture(tiled([r[0] for r in part], m, np.uint32(NO_ID)))
            t_depth = _uint_texture(tiled([r[1] for r in part], m, np.uint32(EMPTY)))
            t_color = ensemble.float_texture(tiled([r[2] for r in part], m, np.float32(3.0)))
            t_surf = ensemble.float_texture(tiled([r[3] for r in part], m, np.float32(3.0)))
            keep += [t_id, t_depth, t_color, t_surf]
            bind_shader(acc)
            for name, tex in (("t_id", t_id), ("t_depth", t_depth), ("t_color", t_color), ("t_surf_color", t_surf)):
                acc.uniform_sampler(name, tex)
            for name, tex in img.items():
                acc.image(name, tex)
            acc.uniform_int("Params", (ls, k0, w, h))
            acc.uniform_int("TileParams", (tiles_x, m, W, H))
            gpu.compute.dispatch(acc, math.ceil(w / 8), math.ceil(h / 8), 1)
            k0 += m
        return {n: _read(t, w, h) for n, t in img.items()}

    out = gpu_context.run(fn)
    xs = [_box(r[4], ls).mean(axis=(1, 3)) for r in reps]
    mean, m2, se = _welford64(xs)
    assert np.abs(out["img_mean"] - mean).max() < 2e-6
    assert np.abs(out["img_m2"] - m2).max() < 1e-5 * max(1.0, m2.max())
    sub0 = _box(reps[0][4], ls)
    assert np.abs(out["img_subvar"] - sub0.var(axis=(1, 3), ddof=1)).max() < 2e-6
    zmin = np.min([_box(r[5][..., None], ls).min(axis=(1, 3))[..., 0] for r in reps], axis=0)
    assert np.array_equal(out["img_aux"][..., 0], np.where(np.isfinite(zmin), zmin, 3.0e38).astype(np.float32))
    # the host's standard error: √(M2/((n − 1) n)) for n ≥ 2
    assert np.abs(standard_error(out["img_m2"], out["img_subvar"], len(reps), ls) - se).max() < 2e-6


def test_stored_accumulate_kernel_against_float64_welford(blender):
    """The stored path's kernel, one repetition per dispatch; depth 0 means no hit."""
    import gpu

    from pbvr.addon.render import ensemble, gpu_context, gpu_renderer
    from pbvr.addon.core.accumulation import standard_error
    from pbvr.addon.render.gpu_renderer import bind_shader

    w, h, ls = 6, 5, 3
    W, H = w * ls, h * ls
    rng = np.random.default_rng(12)
    reps = []
    for _ in range(7):
        _, _, color, surf, seen, hit_depth = _subpixels(rng, H, W)
        reps.append((seen.astype(np.float32), np.where(np.isfinite(hit_depth), hit_depth, 0.0).astype(np.float32)))

    def fn():
        sh = gpu_renderer._accumulate_shader()
        img = {n: gpu.types.GPUTexture((w, h), format="RGBA32F") for n in ("img_mean", "img_m2", "img_aux", "img_subvar")}
        img["img_subvar"].clear(format="FLOAT", value=(0.0, 0.0, 0.0, 0.0))
        for n in ("img_mean", "img_m2", "img_aux"):
            img[n].clear(format="FLOAT", value=(7.0, 7.0, 7.0, 7.0))
        keep, subvar_after_1 = [], None
        for k, (col, dep) in enumerate(reps, start=1):
            t_col = ensemble.float_texture(col)
            t_dep = ensemble.float_texture(dep[..., None])
            keep += [t_col, t_dep]
            bind_shader(sh)
            for name, tex in img.items():
                sh.image(name, tex)
            sh.uniform_sampler("sub_color", t_col)
            sh.uniform_sampler("sub_depth", t_dep)
            sh.uniform_int("Params", (ls, k, w, h))
            gpu.compute.dispatch(sh, math.ceil(w / 8), math.ceil(h / 8), 1)
            if k == 1:
                subvar_after_1 = (_read(img["img_subvar"], w, h), _read(img["img_m2"], w, h))
        return {n: _read(t, w, h) for n, t in img.items()}, subvar_after_1

    out, (subvar1, m2_1) = gpu_context.run(fn)
    xs = [_box(c.astype(np.float64), ls).mean(axis=(1, 3)) for c, _ in reps]
    mean, m2, se = _welford64(xs)
    assert np.abs(out["img_mean"] - mean).max() < 2e-6
    assert np.abs(out["img_m2"] - m2).max() < 1e-5 * max(1.0, m2.max())
    assert np.all(m2_1 == 0.0)  # one repetition: M2 starts at 0 (nothing was cleared before)
    var1 = _box(reps[0][0].astype(np.float64), ls).var(axis=(1, 3), ddof=1)
    assert np.abs(subvar1 - var1).max() < 2e-6 and np.array_equal(out["img_subvar"], subvar1)
    # Lr = 1: the subpixel variance over Ls² stands in for the standard error; with Ls = 1 it is 0.5
    assert np.abs(standard_error(m2_1, subvar1, 1, ls) - np.sqrt(var1 / ls ** 2)).max() < 2e-6
    assert np.all(standard_error(m2_1, subvar1, 1, 1) == 0.5)
    d = np.stack([_box(dd[..., None].astype(np.float64), ls) for _, dd in reps])
    d = np.where(d > 0, d, np.inf).min(axis=(0, 2, 4))[..., 0]
    assert np.array_equal(out["img_aux"][..., 0], np.where(np.isfinite(d), d, 3.0e38).astype(np.float32))
    assert np.abs(standard_error(out["img_m2"], out["img_subvar"], len(reps), ls) - se).max() < 2e-6
