"""The exact reference of several overlapping volumes: the fused emission–absorption integral.

PBVR fuses overlapping volumes by superposition: independent Poisson processes add into one whose
density is the sum, so along a pixel ray

    RGB = ∫ Σ_v c_v τ_v · T dt,     T(t) = exp(−∫₀ᵗ Σ_v τ_v),     A = 1 − T(∞),

each volume v with its own field, transfer function, unit length and placement (a 4×4 matrix from
its coordinates to the common world frame). This module renders that integral for volumes of
tetrahedra (and of everything the cell registry splits into tetrahedra on the cells' own points:
polyhedra and prisms arrive split), with the machinery of :mod:`.reference`:

1. per volume, the exact ray/tetrahedron segments of every pixel (``reference._clip_candidates``),
   s linear in t on each;
2. per pixel, the breakpoints of all volumes: segment ends and the t where each volume's s crosses
   one of its TF knots, so on every elementary interval each volume's α and c are linear in t;
3. an interval inside one volume only is integrated exactly by ``reference._integrate_segments``;
   an interval where several overlap is integrated by Gauss–Legendre (``GL_NODES``) on sub-pieces
   of total optical depth ≤ ``OD_PER_SUBPIECE``, with the transmittance at every node exact (the
   optical depth of each volume from the interval start, analytic);
4. the intervals are composited front to back per pixel.

Lambert shading is as in the reference (constant per tetrahedron); surfaces are not fused here.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import cells as cellmod
from . import reference_kernels as ref
from .accumulation import EnsembleImage
from .camera import Camera
from .mesh import ScalarField, VolumeMesh
from .transfer_function import TransferFunction

GL_NODES = 8
OD_PER_SUBPIECE = 0.5
MAX_SUBPIECES = 512
_X, _W = np.polynomial.legendre.leggauss(GL_NODES)
_X, _W = 0.5 * (_X + 1.0), 0.5 * _W


@dataclass
class FusedVolume:
    """One volume of a fused render: its mesh and field, TF and placement (local → world)."""

    mesh: VolumeMesh
    field: ScalarField
    tf: TransferFunction
    matrix: np.ndarray | None = None


def _tet_source(v: FusedVolume, center: np.ndarray) -> ref.TetSource:
    pts = np.asarray(v.mesh.points, dtype=np.float64)
    if v.matrix is not None:
        m = np.asarray(v.matrix, dtype=np.float64).reshape(4, 4)
        pts = pts @ m[:3, :3].T + m[:3, 3]
    conn, cid, _ = ref.mesh_tetrahedra(v.mesh, "the fused reference renders tetrahedra (and polyhedra and prisms, "
                                              "split when read); not {name} cells")
    point = v.field.association == "point"
    values = np.asarray(v.field.values, np.float64)
    return ref.TetSource(pts - center, conn, values if point else None, None if point else values[cid])


def _segments(src: ref.TetSource, tf: TransferFunction, view: ref.View, light) -> dict:
    """Every (pixel, tetrahedron) segment of one volume: pix, t_in, t_out, s_in, s_out, dlen, shade."""
    out = {k: [] for k in ("pix", "t_in", "t_out", "s_in", "s_out", "dlen", "shade")}
    n = len(src)
    for c0 in range(0, n, ref.CELLS_PER_PREP_CHUNK):
        idx = np.arange(c0, min(n, c0 + ref.CELLS_PER_PREP_CHUNK))
        xyz, vals = src.gather(idx)
        finite = np.all(np.isfinite(vals), axis=1) & np.all(np.isfinite(xyz), axis=(1, 2))
        degenerate = finite & cellmod.Tetra.classify(np.where(finite[:, None, None], xyz, 0.0)).degenerate
        lit = finite & ~degenerate & (tf.max_alpha(np.where(finite, vals.min(axis=1), 0.0),
                                                   np.where(finite, vals.max(axis=1), 0.0)) > 0)
        if not lit.any():
            continue
        idx, xyz, vals = idx[lit], xyz[lit], vals[lit]
        i0, i1, j0, j1, on = ref.bbox(view, xyz)
        box = np.stack([i0[on], i1[on], j0[on], j1[on]], axis=1).astype(np.int32)
        xyz, vals = xyz[on], vals[on]
        sel = np.arange(len(box))
        for chunk, ci0, ci1, cj0, cj1, _ in ref.band_chunks(box, sel, 0, view.height - 1):
            coef = ref.prepare_tets(view, xyz[chunk], vals[chunk], light)
            cell, row, col = ref.expand(ci0, ci1, cj0, cj1)
            valid, t_in, t_out, s_in, s_out = ref.clip_candidates(view, coef, cell, row, col)
            # empty segments (a ray through an edge or a vertex, length ~1e-16) add nothing, and
            # would hide the segment that starts where they do from _covering
            v = np.nonzero(valid & (t_out - t_in > 1e-12 * np.maximum(np.abs(t_out), 1.0)))[0]
            cell, row, col = cell[v], row[v], col[v]
            out["pix"].append(row * view.width + col)
            out["t_in"].append(t_in[v])
            out["t_out"].append(t_out[v])
            out["s_in"].append(s_in[v])
            out["s_out"].append(s_out[v])
            out["dlen"].append(np.sqrt(1.0 + view.xs[col] ** 2 + view.ys[row] ** 2) if view.persp
                               else np.ones(v.size))
            out["shade"].append(coef["shade"][cell] if light is not None else np.ones(v.size))
    return {k: (np.concatenate(x) if x else np.zeros(0, np.int64 if k == "pix" else np.float64))
            for k, x in out.items()}


def _covering(seg: dict, pix: np.ndarray, tm: np.ndarray) -> np.ndarray:
    """For each query (pixel, t), the segment of ``seg`` that contains it, or −1 (segments of one
    volume do not overlap: its cells are disjoint)."""
    ns = seg["pix"].size
    if ns == 0 or pix.size == 0:
        return np.full(pix.size, -1, np.int64)
    allp = np.concatenate([seg["pix"], pix])
    allt = np.concatenate([seg["t_in"], tm])
    kind = np.concatenate([np.zeros(ns, np.int8), np.ones(pix.size, np.int8)])  # a segment before a query
    order = np.lexsort((kind, allt, allp))
    is_seg = order < ns
    last = np.where(is_seg, np.arange(order.size), -1)
    last = np.maximum.accumulate(last)
    cand = np.where(last >= 0, order[np.maximum(last, 0)], -1)  # the latest segment at or before
    res = np.full(pix.size, -1, np.int64)
    q = ~is_seg
    qi = order[q] - ns
    c = cand[q]
    ok = (c >= 0)
    c_ok = np.where(ok, c, 0)
    ok &= (seg["pix"][c_ok] == pix[qi]) & (seg["t_out"][c_ok] > tm[qi])
    res[qi[ok]] = c_ok[ok]
    return res


def _s_at(seg: dict, k: np.ndarray, t: np.ndarray) -> np.ndarray:
    t_in, t_out = seg["t_in"][k], seg["t_out"][k]
    dt = t_out - t_in
    w = np.where(dt > 0, (t - t_in) / np.where(dt > 0, dt, 1.0), 0.0)
    return seg["s_in"][k] + (seg["s_out"][k] - seg["s_in"][k]) * w


def render_fused(volumes: list[FusedVolume], camera: Camera, center=None, shading: str = "lambert",
                 light=None) -> EnsembleImage:
    """The exact fused image of overlapping ``volumes`` (premultiplied RGBA, depth of the first
    non-zero extinction, zero error channels). ``shading`` and ``light`` as :func:`reference.render_reference`."""
    t_start = time.perf_counter()
    light = ref.light_of(shading, light, camera)
    H, W = camera.height, camera.width
    if center is None:
        lo, hi = [], []
        for v in volumes:
            b = np.asarray(v.mesh.points, np.float64)
            if v.matrix is not None:
                m = np.asarray(v.matrix, np.float64)
                b = b @ m[:3, :3].T + m[:3, 3]
            lo.append(b.min(0))
            hi.append(b.max(0))
        center = 0.5 * (np.min(lo, axis=0) + np.max(hi, axis=0)) if lo else np.zeros(3)
    center = np.asarray(center, np.float64).reshape(3)
    srcs = [_tet_source(v, center) for v in volumes]
    scale = max([float(np.abs(s.points).max()) for s in srcs if len(s.points)] or [1.0])
    view = ref.View.build(camera, center, scale)
    ptfs = [ref.PiecewiseTF.build(v.tf) for v in volumes]
    segs = [_segments(s, v.tf, view, light) for s, v in zip(srcs, volumes)]

    # 2. breakpoints: segment ends and TF-knot crossings of every volume, per pixel
    bp_pix, bp_t = [], []
    for seg, ptf in zip(segs, ptfs):
        bp_pix += [seg["pix"], seg["pix"]]
        bp_t += [seg["t_in"], seg["t_out"]]
        s0, s1 = seg["s_in"], seg["s_out"]
        lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
        i0 = np.searchsorted(ptf.knots, lo, side="right")
        i1 = np.searchsorted(ptf.knots, hi, side="left")
        cnt = np.maximum(i1 - i0, 0)
        if cnt.sum():
            k = np.repeat(np.arange(s0.size), cnt)
            j = i0[k] + (np.arange(k.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
            w = (ptf.knots[j] - s0[k]) / (s1[k] - s0[k])
            bp_pix.append(seg["pix"][k])
            bp_t.append(seg["t_in"][k] + w * (seg["t_out"][k] - seg["t_in"][k]))
    rgba = np.zeros((H * W, 4))
    depth = np.full(H * W, np.inf)
    n_overlap = 0
    if bp_pix and sum(x.size for x in bp_pix):
        P = np.concatenate(bp_pix)
        T = np.concatenate(bp_t)
        order = np.lexsort((T, P))
        P, T = P[order], T[order]
        same = (P[1:] == P[:-1]) & (T[1:] > T[:-1])
        pix, x0, x1 = P[:-1][same], T[:-1][same], T[1:][same]
        tm = 0.5 * (x0 + x1)
        cover = [_covering(seg, pix, tm) for seg in segs]
        active = np.stack([c >= 0 for c in cover], axis=1)
        na = active.sum(axis=1)
        keep = na > 0
        pix, x0, x1, na, active = pix[keep], x0[keep], x1[keep], na[keep], active[keep]
        cover = [c[keep] for c in cover]
        od = np.zeros(pix.size)
        rgb = np.zeros((pix.size, 3))
        lit = np.zeros(pix.size, bool)
        per_vol = []
        for v, (seg, ptf) in enumerate(zip(segs, ptfs)):
            a = np.nonzero(active[:, v])[0]
            k = cover[v][a]
            dl = seg["dlen"][k]
            kp, o, c, _ = ref.integrate_segments(ptf, x0[a], x1[a], _s_at(seg, k, x0[a]), _s_at(seg, k, x1[a]), dl)
            od[a] += o
            rgb[a] += np.where(na[a, None] == 1, c * seg["shade"][k][:, None], 0.0)
            lit[a] |= kp
            per_vol.append((a, k))
        multi = np.nonzero(na > 1)[0]
        n_overlap = int(multi.size)
        if multi.size:  # 3. overlaps: Gauss–Legendre with exact transmittance at every node
            m = np.clip(np.ceil(od[multi] / OD_PER_SUBPIECE), 1, MAX_SUBPIECES).astype(np.int64)
            item = np.repeat(np.arange(multi.size), m)
            sub = np.arange(item.size) - np.repeat(np.cumsum(m) - m, m)
            iv = multi[item]
            frac = (sub[:, None] + _X[None, :]) / m[item][:, None]  # (nodes, GL) in (0, 1)
            tn = x0[iv][:, None] + frac * (x1[iv] - x0[iv])[:, None]
            od_to = np.zeros(tn.shape)
            emit = np.zeros(tn.shape + (3,))
            for v, ((a, k), seg, ptf) in enumerate(zip(per_vol, segs, ptfs)):
                pos = np.full(pix.size, -1, np.int64)
                pos[a] = np.arange(a.size)
                here = pos[iv] >= 0
                if not here.any():
                    continue
                r = np.nonzero(here)[0]
                kk = k[pos[iv[r]]]
                tt = tn[r].ravel()
                k_rep = np.repeat(kk, GL_NODES)
                start = np.repeat(x0[iv[r]], GL_NODES)
                s_node = _s_at(seg, k_rep, tt)
                dl = seg["dlen"][k_rep]
                _, o, _, _ = ref.integrate_segments(ptf, start, tt, _s_at(seg, k_rep, start), s_node, dl)
                od_to[r] += o.reshape(-1, GL_NODES)
                alpha, col = ptf.evaluate(ptf.interval(s_node), s_node)
                tau = -np.log1p(-np.minimum(alpha, 1.0 - 1e-15)) / ptf.unit_length * dl  # per unit t
                e = (col * seg["shade"][k_rep][:, None]) * tau[:, None]
                emit[r] += e.reshape(-1, GL_NODES, 3)
            w = _W[None, :] * ((x1[iv] - x0[iv]) / m[item])[:, None]
            integrand = emit * np.exp(-od_to)[..., None] * w[..., None]
            per_item = integrand.sum(axis=1)
            rgb[multi] = np.stack([np.bincount(item, weights=per_item[:, c], minlength=multi.size)
                                   for c in range(3)], axis=1)
        # 4. composite the intervals front to back per pixel (they are sorted by (pixel, t))
        if pix.size:
            starts = np.concatenate([[0], np.nonzero(np.diff(pix))[0] + 1])
            group = np.repeat(np.arange(starts.size), np.diff(np.concatenate([starts, [pix.size]])))
            tot, col_sum = ref.segmented_composite(group, starts, od, rgb, starts.size)
            up = pix[starts]
            rgba[up, :3] = col_sum
            rgba[up, 3] = -np.expm1(-tot)
            z = np.where(lit & (od > 0), x0, np.inf)
            depth[up] = np.minimum.reduceat(z, starts)
    meta = {"renderer": "reference (fused)", "volumes": len(volumes), "overlap_intervals": n_overlap,
            "segments": int(sum(s["pix"].size for s in segs)), "width": W, "height": H,
            "shading": "none" if light is None else "lambert", "center": " ".join(f"{c:.17g}" for c in center),
            "render_s": time.perf_counter() - t_start}
    return EnsembleImage(rgba=rgba.reshape(H, W, 4).astype(np.float32), error=np.zeros((H, W, 4), np.float32),
                         depth=depth.reshape(H, W).astype(np.float32), meta=meta)
