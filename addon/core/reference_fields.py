"""The exact reference of a volume coloured by one field with its opacity from others.

With a combined opacity (:mod:`.opacity`) the extinction at a point is
τ = −ln(1 − min(α, 1 − ε))/u, α = clip(f(α₁(v₁), …), 0, 1), and the colour c(s) comes from the
colour field s. On a linear tetrahedron every field is linear along a ray segment, so α is a
piecewise-smooth function of t whose kinks lie where some field crosses a knot of one of its
curves (and c is linear between the crossings of the colour knots). Per pixel centre ray:

1. the exact ray/tetrahedron segments of :mod:`.reference` (``_prepare``/``_clip_candidates``; the
   canonical vertex order depends on the coordinates only, so every field gets the same segments),
   with every field's values at both ends;
2. each segment is cut at every knot crossing of every field, so on each piece each curve's α and
   the colour are linear in t and the integrand is smooth (f is a polynomial/min/max of them);
3. a piece is integrated by composite Gauss–Legendre (``GL_NODES``) on sub-pieces of optical depth
   ≤ ``OD_PER_SUBPIECE``: the optical depth from the sub-piece start to each node by a nested
   Gauss–Legendre rule on [start, node], so T at every node is the exponential of a converged
   integral; I = ∫ c τ T, A = 1 − T(end);
4. pieces are composited front to back per pixel.

Two things are not linear-exact and are bounded instead: a kink of the combined α inside a piece,
where f contains min/max of two curves or α meets the clip at 0/1 or the cap 1 − ε (the tests
compare with the one-field reference, which splits there, to 1e-5 on smooth cases), and the nested
rule's error (sub-pieces of optical depth ≤ 0.25 keep the integrand smooth; what is tested is the
agreement with the one-field reference to 1e-5, tests/test_multifield.py).

Lambert shading uses the colour field's gradient (constant per tetrahedron), as the particle
sampler's normals do. Tetrahedra only (and what the cell registry splits on its own points);
surfaces are not composited here; clip regions cut the segments as in the reference.
"""
from __future__ import annotations

import time

import numpy as np

from . import cells as cellmod
from . import reference_kernels as ref
from .accumulation import EnsembleImage
from .camera import Camera
from .clipping import ClipRegion
from .mesh import ScalarField, VolumeMesh
from .opacity import opacity_of
from .transfer_function import TransferFunction

GL_NODES = 8
OD_PER_SUBPIECE = 0.25
MAX_SUBPIECES = 4096
ITEMS_PER_CHUNK = 20_000  # sub-pieces integrated at once (GL_NODES² evaluations each)
_X, _W = np.polynomial.legendre.leggauss(GL_NODES)
_X, _W = 0.5 * (_X + 1.0), 0.5 * _W


def _tets(mesh: VolumeMesh, fields: list[ScalarField], center: np.ndarray):
    """(points relative to the centre (n, 4, 3), values (n, 4, F)) of the mesh as tetrahedra."""
    conn, cid, _ = ref.mesh_tetrahedra(mesh, "the reference of a combined opacity renders tetrahedra (and polyhedra "
                                            "and prisms, split when read); not {name} cells")
    cols = []
    for f in fields:
        v = np.asarray(f.values, dtype=np.float64)
        cols.append(v[conn] if f.association == "point" else np.repeat(v[cid][:, None], 4, axis=1))
    xyz = (np.asarray(mesh.points, dtype=np.float64) - center)[conn]
    return xyz, np.stack(cols, axis=-1)


def _segments(xyz, vals, op, view, light) -> dict:
    """Every (pixel, tetrahedron) segment: pix, t_in, t_out, S_in/S_out (ns, F), dlen, shade."""
    out = {k: [] for k in ("pix", "t_in", "t_out", "S_in", "S_out", "dlen", "shade")}
    n, F = len(xyz), vals.shape[-1]
    for c0 in range(0, n, ref.CELLS_PER_PREP_CHUNK):
        x, v = xyz[c0:c0 + ref.CELLS_PER_PREP_CHUNK], vals[c0:c0 + ref.CELLS_PER_PREP_CHUNK]
        finite = np.all(np.isfinite(v), axis=(1, 2)) & np.all(np.isfinite(x), axis=(1, 2))
        degenerate = finite & cellmod.Tetra.classify(np.where(finite[:, None, None], x, 0.0)).degenerate
        ov = np.where(finite[:, None, None], v[..., 1:], 0.0)
        lit = finite & ~degenerate & (op.max_alpha(ov.min(axis=1), ov.max(axis=1)) > 0)
        if not lit.any():
            continue
        x, v = x[lit], v[lit]
        i0, i1, j0, j1, on = ref.bbox(view, x)
        box = np.stack([i0[on], i1[on], j0[on], j1[on]], axis=1).astype(np.int32)
        x, v = x[on], v[on]
        for chunk, ci0, ci1, cj0, cj1, _ in ref.band_chunks(box, np.arange(len(box)), 0, view.height - 1):
            coefs = [ref.prepare_tets(view, x[chunk], v[chunk][..., f], light if f == 0 else None) for f in range(F)]
            cell, row, col = ref.expand(ci0, ci1, cj0, cj1)
            ends = [ref.clip_candidates(view, c, cell, row, col) for c in coefs]
            valid, t_in, t_out = ends[0][:3]
            keep = np.nonzero(valid & (t_out - t_in > 1e-12 * np.maximum(np.abs(t_out), 1.0)))[0]
            pix = (row * view.width + col)[keep]
            t0, t1 = t_in[keep], t_out[keep]
            S0 = np.stack([e[3][keep] for e in ends], axis=1)
            S1 = np.stack([e[4][keep] for e in ends], axis=1)
            if view.clip_lo is not None:  # the part inside the clip region; every field is linear in t
                cut = [ref.clip_segments(view, pix, t0, t1, S0[:, f], S1[:, f]) for f in range(F)]
                kc = cut[0][0]
                keep, pix = keep[kc], pix[kc]
                t0, t1 = cut[0][1], cut[0][2]
                S0 = np.stack([c[3] for c in cut], axis=1)
                S1 = np.stack([c[4] for c in cut], axis=1)
            col, row = col[keep], row[keep]
            out["pix"].append(pix)
            out["t_in"].append(t0)
            out["t_out"].append(t1)
            out["S_in"].append(S0)
            out["S_out"].append(S1)
            out["dlen"].append(view.dlen(row, col) if view.persp
                               else np.ones(keep.size))
            out["shade"].append(coefs[0]["shade"][cell[keep]] if light is not None else np.ones(keep.size))
    empty = {"pix": np.zeros(0, np.int64), "S_in": np.zeros((0, F)), "S_out": np.zeros((0, F))}
    return {k: (np.concatenate(x) if x else empty.get(k, np.zeros(0))) for k, x in out.items()}


def _pieces(seg: dict, knots: list[np.ndarray]):
    """Cut every segment at every field's knot crossings: (segment, w_a, w_b) with w ∈ [0, 1]."""
    ns = seg["pix"].size
    ks, ws = [np.arange(ns), np.arange(ns)], [np.zeros(ns), np.ones(ns)]
    for f, K in enumerate(knots):
        s0, s1 = seg["S_in"][:, f], seg["S_out"][:, f]
        lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
        i0 = np.searchsorted(K, lo, side="right")
        i1 = np.searchsorted(K, hi, side="left")
        cnt = np.maximum(i1 - i0, 0)
        if not cnt.sum():
            continue
        k = np.repeat(np.arange(ns), cnt)
        j = i0[k] + (np.arange(k.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        ks.append(k)
        ws.append(np.clip((K[j] - s0[k]) / (s1[k] - s0[k]), 0.0, 1.0))
    k, w = np.concatenate(ks), np.concatenate(ws)
    order = np.lexsort((w, k))
    k, w = k[order], w[order]
    nxt = (k[1:] == k[:-1]) & (w[1:] > w[:-1])
    return k[:-1][nxt], w[:-1][nxt], w[1:][nxt]


def _integrate(seg, tf: TransferFunction, op, k, wa, wb):
    """(optical depth, premultiplied rgb (p, 3)) of pieces, T = 1 at each piece start."""
    S0, dS = seg["S_in"], seg["S_out"] - seg["S_in"]
    L = (seg["t_out"] - seg["t_in"])[k] * seg["dlen"][k] * (wb - wa)  # world length of each piece

    def tau(kk, w):  # τ at parameter w of segment kk (any matching shapes)
        S = S0[kk] + w[..., None] * dS[kk]
        return op.extinction(S[..., 1:])

    x = wa[:, None] + (wb - wa)[:, None] * _X
    od_est = L * (tau(np.repeat(k[:, None], GL_NODES, 1), x) * _W).sum(axis=1)
    m = np.clip(np.ceil(od_est / OD_PER_SUBPIECE), 1, MAX_SUBPIECES).astype(np.int64)
    item = np.repeat(np.arange(k.size), m)
    sub = np.arange(item.size) - np.repeat(np.cumsum(m) - m, m)
    od_sub = np.zeros(item.size)
    rgb_sub = np.zeros((item.size, 3))
    for c0 in range(0, item.size, ITEMS_PER_CHUNK):
        it = item[c0:c0 + ITEMS_PER_CHUNK]
        kk, mm = k[it], m[it]
        h = (wb - wa)[it] / mm  # sub-piece width in w
        w0 = wa[it] + sub[c0:c0 + ITEMS_PER_CHUNK] * h
        wn = w0[:, None] + h[:, None] * _X  # (q, G) nodes
        kn = np.repeat(kk[:, None], GL_NODES, 1)
        tn = tau(kn, wn)
        Lh = (L[it] / (wb - wa)[it])  # world length per unit w
        # nested rule: the optical depth from the sub-piece start to node i
        wi = w0[:, None, None] + (h[:, None] * _X)[:, :, None] * _X[None, None, :]  # (q, G, G)
        ti = tau(np.repeat(kn[:, :, None], GL_NODES, 2), wi)
        od_to = (Lh * h)[:, None] * _X[None, :] * (ti * _W).sum(axis=2)
        S = S0[kn] + wn[..., None] * dS[kn]
        c = tf.color(S[..., 0])  # (q, G, 3)
        wt = (Lh * h)[:, None] * _W[None, :] * tn * np.exp(-od_to)
        od_sub[c0:c0 + it.size] = (Lh * h) * (tn * _W).sum(axis=1)
        rgb_sub[c0:c0 + it.size] = (c * wt[..., None]).sum(axis=1) * seg["shade"][kk][:, None]
    # sub-pieces of one piece front to back
    starts = np.concatenate([[0], np.cumsum(m)[:-1]])
    od, rgb = ref.segmented_composite(item, starts, od_sub, rgb_sub, k.size)
    return od, rgb


def render_reference_fields(mesh: VolumeMesh, field: ScalarField, tf: TransferFunction, camera: Camera,
                            center=None, progress=None, shading: str = "lambert", light=None,
                            clip=None) -> EnsembleImage:
    """The exact image of ``field``'s colours with the combined opacity ``tf`` carries
    (:func:`.opacity.with_opacity`): premultiplied RGBA, depth of the first non-zero extinction,
    zero error channels. ``shading``/``light``/``clip`` as :func:`.reference.render_reference`
    (each segment cut to the ray's interval in the clip region, every field interpolated there)."""
    t_start = time.perf_counter()
    op = opacity_of(tf)
    if op is None:
        raise ref.ReferenceRenderError("render_reference_fields needs a TF with a combined opacity")
    light = ref.light_of(shading, light, camera)
    center = mesh.center if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    xyz, vals = _tets(mesh, [field] + op.fields_on(mesh), center)
    scale = float(np.abs(xyz).max()) if xyz.size else 1.0
    view = ref.View.build(camera, center, scale)
    clip = ClipRegion.combine([clip, camera.depth_clip()])  # with the camera's clipping range
    view.set_clip(clip.translated(center) if clip is not None and len(clip) else None)
    seg = _segments(xyz, vals, op, view, light)
    knots = [np.unique(tf.color_x)] + [op.knots_of_field(i) for i in range(op.n_fields)]
    k, wa, wb = _pieces(seg, knots)
    od, rgb = _integrate(seg, tf, op, k, wa, wb) if k.size else (np.zeros(0), np.zeros((0, 3)))
    if progress is not None:
        progress(1.0)
    H, W = camera.height, camera.width
    rgba = np.zeros((H * W, 4))
    depth = np.full(H * W, np.inf)
    if k.size:
        pix = seg["pix"][k]
        t_a = seg["t_in"][k] + wa * (seg["t_out"] - seg["t_in"])[k]
        order = np.lexsort((t_a, pix))
        pix, t_a, od, rgb = pix[order], t_a[order], od[order], rgb[order]
        starts = np.concatenate([[0], np.nonzero(np.diff(pix))[0] + 1])
        group = np.repeat(np.arange(starts.size), np.diff(np.concatenate([starts, [pix.size]])))
        tot, col = ref.segmented_composite(group, starts, od, rgb, starts.size)
        up = pix[starts]
        rgba[up, :3] = col
        rgba[up, 3] = -np.expm1(-tot)
        depth[up] = np.minimum.reduceat(np.where(od > 0, t_a, np.inf), starts)
    meta = {"renderer": "reference (combined opacity)", "opacity": op.describe(), "segments": int(seg["pix"].size),
            "pieces": int(k.size), "width": W, "height": H, "shading": "none" if light is None else "lambert",
            "center": " ".join(f"{c:.17g}" for c in center), "render_s": time.perf_counter() - t_start,
            "field": field.name + (f"[{field.component}]" if field.component else ""),
            "association": field.association}
    return EnsembleImage(rgba=rgba.reshape(H, W, 4).astype(np.float32), error=np.zeros((H, W, 4), np.float32),
                         depth=depth.reshape(H, W).astype(np.float32), meta=meta)
