"""The pieces of the exact reference renderer (:mod:`.reference`) that the other exact renderers
share: the cell sources and views, the piecewise transfer function and its exact segment integral,
the bounding-box pass, the (cell, pixel) clipping and the front-to-back compositing. The algorithm
and its traps are described in :mod:`.reference`'s docstring; the curved cells
(:mod:`.reference_cells`), the multi-field opacity (:mod:`.reference_fields`) and the fused
renderer (:mod:`.fusion`) build on these pieces, and :mod:`.reference` runs them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import cells as cellmod
from .camera import Camera
from .mesh import MeshError
from .shading import check_shading, lambert, unit_light
from .transfer_function import MAX_OPACITY, TransferFunction

GL_ORDER = 6  # Gauss–Legendre nodes per sub-piece for the mean transmittance
OD_PER_SUBPIECE = 1.0  # upper bound of the optical depth of one quadrature sub-piece
OD_TRUNCATE = 40.0  # a piece is integrated only up to this optical depth (T < 4.3e-18 beyond)
OD_CAP = 100.0  # optical depths are capped here before cumulative sums (exp(−100) ≈ 0)
MAX_SUBPIECES = 4096
CANDIDATES_PER_CHUNK = 200_000  # (cell, pixel) pairs clipped at once: ~60 MB of temporaries
CANDIDATES_PER_BAND = 2_000_000  # bounds the segments kept per image band before compositing
CELLS_PER_PREP_CHUNK = 50_000  # cells projected at once in the bounding-box pass
TIE_KAPPA = 0.7548776662466927  # generic slope of the tie-breaking displacement
PIXEL_MARGIN = 1e-7  # bounding boxes are widened by this (pixels) so edge-on pixels are kept

_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # face k is opposite vertex k
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


class ReferenceRenderError(MeshError):
    """The mesh cannot be rendered by the reference (e.g. a cell type with no tetra split)."""


# The cell types the reference takes as tetrahedra on their own points come from the cell registry
# (cells.REGISTRY, ``tets_on_nodes``): the linear tetrahedron, and so polyhedra and prisms, which
# the mesh reader splits into tetrahedra (cells.decompose). A read-only view for older callers.
TETRAHEDRALIZE = {t: c.tets_on_nodes for t, c in cellmod.CELL_TYPES.items() if c.tets_on_nodes(np.zeros((0, c.n_nodes), np.int64)) is not None}


def mesh_tetrahedra(mesh, refusal: str, curved: bool = False):
    """The mesh's cells as tetrahedra on its own points (the cell registry's ``tets_on_nodes``):
    (connectivity (n, 4), the index of each tetrahedron's cell in the mesh's cell order (n,), and
    the (cell class, vtk type, connectivity) of the types with no such split that ``curved`` keeps
    for rendering on the cells themselves). A type it can neither split nor keep raises
    :class:`ReferenceRenderError` with ``refusal`` (``{name}``: the type's name)."""
    conns, cids, kept = [], [], []
    for vtk_type, conn in mesh.cells.items():
        ctype = cellmod.cell_class(vtk_type)  # the cell registry
        split = None if ctype is None else ctype.tets_on_nodes(np.asarray(conn))
        if split is None and curved and ctype is not None and ctype.n_nodes == np.asarray(conn).shape[1]:
            kept.append((ctype, vtk_type, conn))  # exact, on the cell
            continue
        if split is None:
            raise ReferenceRenderError(refusal.format(name=cellmod.vtk_type_name(vtk_type)))
        tets, parent = split
        conns.append(np.asarray(tets, dtype=np.int64))
        cids.append(np.asarray(mesh.cell_ids[vtk_type])[parent])
    conn = np.concatenate(conns) if conns else np.zeros((0, 4), np.int64)
    cid = np.concatenate(cids) if cids else np.zeros(0, np.int64)
    return conn, cid, kept


@dataclass
class TetSource:
    """Tetrahedra as connectivity into a float64 point array (relative to the centre)."""

    points: np.ndarray  # (P, 3)
    conn: np.ndarray  # (n, 4)
    point_values: np.ndarray | None  # (P,) nodal scalar, or None
    cell_values: np.ndarray | None  # (n,) per-cell scalar, or None

    def __len__(self) -> int:
        return len(self.conn)

    def gather(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.conn[idx]
        xyz = self.points[c]
        if self.point_values is not None:
            vals = self.point_values[c]
        else:
            vals = np.repeat(self.cell_values[idx][:, None], 4, axis=1)
        return xyz, vals


def light_of(shading: str, light, camera: Camera) -> np.ndarray | None:
    """The unit light vector of a shaded render, None for ``shading="none"``."""
    try:
        if check_shading(shading) == "none":
            return None
        return unit_light(-camera.forward if light is None else light)
    except ValueError as e:
        raise ReferenceRenderError(str(e)) from None


# ---------------------------------------------------------------------------------------------
# triangle surfaces
# ---------------------------------------------------------------------------------------------
@dataclass
class TriSource:
    """Triangle surfaces, concatenated: vertices relative to the centre, per-vertex RGBA."""

    points: np.ndarray  # (V, 3) float64 (world until :meth:`recentred`)
    tris: np.ndarray  # (M, 3) int64 into points
    colors: np.ndarray  # (V, 4) float64: linear RGB, opacity in [0, 1]

    def __len__(self) -> int:
        return len(self.tris)

    def bbox_center(self) -> np.ndarray:
        p = self.points[self.tris.reshape(-1)] if len(self.tris) else self.points
        p = p[np.all(np.isfinite(p), axis=1)]
        return 0.5 * (p.min(axis=0) + p.max(axis=0)) if len(p) else np.zeros(3)

    def recentred(self, center: np.ndarray) -> "TriSource":
        return TriSource(self.points - center, self.tris, self.colors)

    def gather(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.tris[idx]
        return self.points[t], self.colors[t]


def field_of(obj, name: str):
    if isinstance(obj, dict):
        if name not in obj:
            raise ReferenceRenderError(f"a surface needs {name!r} (got keys {sorted(obj)})")
        return obj[name]
    if not hasattr(obj, name):
        raise ReferenceRenderError(f"a surface needs {name!r} ({type(obj).__name__} has none)")
    return getattr(obj, name)


def surface_source(surfaces, center) -> TriSource | None:
    """Validate and concatenate ``surfaces`` (a list of surfaces, or one) into a :class:`TriSource`
    (relative to ``center`` unless it is None). Each surface has ``vertices`` (n, 3), ``triangles``
    (m, 3) integer indices into them and ``colors``: (n, 4) linear RGB + opacity per vertex, (n, 3)
    for opaque, or one (4,)/(3,) colour for the whole surface. Opacities are clipped to [0, 1]."""
    if surfaces is None:
        return None
    if isinstance(surfaces, dict) or hasattr(surfaces, "vertices"):
        surfaces = [surfaces]
    pts, tris, cols = [], [], []
    base = 0
    for k, srf in enumerate(surfaces):
        v = np.asarray(field_of(srf, "vertices"), dtype=np.float64)
        t = np.asarray(field_of(srf, "triangles"))
        c = np.asarray(field_of(srf, "colors"), dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ReferenceRenderError(f"surface {k}: vertices must be (n, 3), not {v.shape}")
        n = len(v)
        if t.size == 0:
            t = np.zeros((0, 3), np.int64)
        if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
            raise ReferenceRenderError(f"surface {k}: triangles must be (m, 3) integers, not {t.shape} {t.dtype}")
        t = t.astype(np.int64)
        if t.size and (t.min() < 0 or t.max() >= n):
            raise ReferenceRenderError(f"surface {k}: triangle indices must be in [0, {n}), "
                                       f"got [{t.min()}, {t.max()}]")
        if c.ndim == 1 and c.shape[0] in (3, 4):
            c = np.broadcast_to(c, (n, c.shape[0]))
        if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
            raise ReferenceRenderError(f"surface {k}: colors must be (n, 4) RGBA (or (n, 3), (4,), (3,)) "
                                       f"for n = {n} vertices, not {c.shape}")
        if c.shape[1] == 3:
            c = np.concatenate([c, np.ones((n, 1))], axis=1)
        c = c.copy()
        c[:, 3] = np.clip(c[:, 3], 0.0, 1.0)  # NaN stays NaN: such triangles are dropped
        pts.append(v)
        tris.append(t + base)
        cols.append(c)
        base += n
    if not pts:
        return None
    src = TriSource(np.concatenate(pts), np.concatenate(tris), np.concatenate(cols))
    return src.recentred(center) if center is not None else src


# ---------------------------------------------------------------------------------------------
# transfer function, prepared for piecewise integration
# ---------------------------------------------------------------------------------------------
def _one_sided(xp: np.ndarray, fp: np.ndarray, x: np.ndarray, side: str) -> np.ndarray:
    """Left or right limit at x of the clamped piecewise-linear function through (xp, fp);
    repeated knots are jumps (first occurrence = value from the left)."""
    x = np.asarray(x, dtype=np.float64)
    n = len(xp)
    if side == "left":
        hi = np.searchsorted(xp, x, side="left")  # first knot >= x
        lo = hi - 1
    else:
        lo = np.searchsorted(xp, x, side="right") - 1  # last knot <= x
        hi = lo + 1
    out = np.empty(x.shape + fp.shape[1:])
    below, above = lo < 0, hi >= n
    out[below] = fp[0]
    out[above & ~below] = fp[-1]
    mid = ~below & ~above
    lo_m, hi_m = lo[mid], hi[mid]
    span = xp[hi_m] - xp[lo_m]
    w = np.where(span > 0, (x[mid] - xp[lo_m]) / np.where(span > 0, span, 1.0), 0.0)
    if side == "left":
        w = np.where(xp[hi_m] == x[mid], 1.0, w)  # exactly on a knot: the knot's first value
    else:
        w = np.where(xp[lo_m] == x[mid], 0.0, w)
    w = w.reshape(w.shape + (1,) * (fp.ndim - 1))
    out[mid] = fp[lo_m] * (1.0 - w) + fp[hi_m] * w
    return out


@dataclass
class PiecewiseTF:
    """The TF as intervals between refined knots K (colour knots, opacity knots, cap crossings).

    Interval j in 0..k: 0 is (−inf, K₀), k is (K_{k−1}, inf), j is [K_{j−1}, K_j] otherwise; on each,
    c and the capped α are linear (constant on the outer two). ``xa/xb`` are the interval ends,
    ``aa/ab`` and ``ca/cb`` the one-sided limits of α and c there.
    """

    knots: np.ndarray
    xa: np.ndarray
    xb: np.ndarray
    aa: np.ndarray
    ab: np.ndarray
    ca: np.ndarray
    cb: np.ndarray
    unit_length: float

    @classmethod
    def build(cls, tf: TransferFunction) -> "PiecewiseTF":
        ox, oa = tf.opacity_x, tf.opacity_a
        extra = []  # knots where α crosses the cap 1 − ε (the capped α has a kink there)
        a0, a1, x0, x1 = oa[:-1], oa[1:], ox[:-1], ox[1:]
        cross = ((a0 - MAX_OPACITY) * (a1 - MAX_OPACITY) < 0) & (x1 > x0)
        if np.any(cross):
            w = (MAX_OPACITY - a0[cross]) / (a1[cross] - a0[cross])
            extra.append(x0[cross] + w * (x1[cross] - x0[cross]))
        K = np.unique(np.concatenate([tf.color_x, ox] + extra))
        xa = np.concatenate([[K[0]], K])
        xb = np.concatenate([K, [K[-1]]])
        alpha_r = np.minimum(_one_sided(ox, oa, K, "right"), MAX_OPACITY)
        alpha_l = np.minimum(_one_sided(ox, oa, K, "left"), MAX_OPACITY)
        col_r = _one_sided(tf.color_x, tf.color_rgb, K, "right")
        col_l = _one_sided(tf.color_x, tf.color_rgb, K, "left")
        aa = np.concatenate([[alpha_l[0]], alpha_r])  # value at the left end of each interval
        ab = np.concatenate([alpha_l, [alpha_r[-1]]])  # value at the right end
        ca = np.concatenate([col_l[:1], col_r])
        cb = np.concatenate([col_l, col_r[-1:]])
        return cls(K, xa, xb, aa, ab, ca, cb, float(tf.unit_length))

    def interval(self, s_mid: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.knots, s_mid, side="right")

    def evaluate(self, j: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """α and colour at s, linear within interval j (clamped to it)."""
        xa, xb = self.xa[j], self.xb[j]
        span = xb - xa
        w = np.where(span > 0, (s - xa) / np.where(span > 0, span, 1.0), 0.0)
        np.clip(w, 0.0, 1.0, out=w)
        a = self.aa[j] * (1.0 - w) + self.ab[j] * w
        c = self.ca[j] * (1.0 - w)[:, None] + self.cb[j] * w[:, None]
        return a, c


# ---------------------------------------------------------------------------------------------
# exact piece integration
# ---------------------------------------------------------------------------------------------
def _g(q: np.ndarray) -> np.ndarray:
    """g(q) = 1 − (1 + q) ln(1 + q) / q, with its series near 0 (no cancellation)."""
    small = np.abs(q) < 1e-3
    qs = np.where(small, 1.0, q)
    direct = 1.0 - (1.0 + qs) * np.log1p(qs) / qs
    series = q * (-1.0 / 2 + q * (1.0 / 6 + q * (-1.0 / 12 + q * (1.0 / 20 - q / 30))))
    return np.where(small, series, direct)


def _od(ell_u: np.ndarray, la: np.ndarray, da: np.ndarray, ba: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Optical depth from the piece start to fraction x of the piece.

    α = α_a + dα·x (linear on the piece), τ = −ln(1 − α)/u, ``ell_u`` = ℓ/u, ``la`` = −ln(1 − α_a),
    ``ba`` = 1 − α_a. With β = 1 − α = β_a(1 + q), q = −dα·x/β_a, the mean of −ln β over the part is
    −ln β_a + g(q), so the optical depth is (ℓ/u)·x·(−ln β_a + g(q)).
    """
    q = -da * x / ba
    return ell_u * x * (la + _g(q))


_GL_X, _GL_W = np.polynomial.legendre.leggauss(GL_ORDER)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def integrate_pieces(ell: np.ndarray, a0: np.ndarray, a1: np.ndarray, c0: np.ndarray, c1: np.ndarray,
                      unit_length: float) -> tuple[np.ndarray, np.ndarray]:
    """Optical depth and premultiplied colour ∫cτT of pieces with α, c linear from (a0, c0) to (a1, c1)
    over a length ℓ (T = 1 at the piece start). Exact up to the quadrature of the mean transmittance.
    """
    n = len(ell)
    ell_u = ell / unit_length
    la = -np.log1p(-a0)
    lb = -np.log1p(-a1)
    da = a1 - a0
    ba = 1.0 - a0
    od1 = _od(ell_u, la, da, ba, np.ones(n))
    u1 = -np.expm1(-od1)  # 1 − T_ℓ
    mean_u = np.empty(n)  # mean of 1 − T over the piece

    const = da == 0.0
    if np.any(const):  # T = exp(−τt): mean(1 − T) = 1 − (1 − e^{−OD})/OD
        o = od1[const]
        tiny = o < 1e-4
        os_ = np.where(tiny, 1.0, o)
        mean_u[const] = np.where(tiny, o * (0.5 - o * (1.0 / 6 - o / 24)), 1.0 + np.expm1(-os_) / os_)

    var = np.nonzero(~const)[0]
    if var.size:
        eu, lav, dav, bav = ell_u[var], la[var], da[var], ba[var]
        xs = np.ones(var.size)
        deep = od1[var] > OD_TRUNCATE
        if np.any(deep):  # truncate where the optical depth reaches OD_TRUNCATE (bisection)
            d = np.nonzero(deep)[0]
            lo, hi = np.zeros(d.size), np.ones(d.size)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                over = _od(eu[d], lav[d], dav[d], bav[d], mid) > OD_TRUNCATE
                hi = np.where(over, mid, hi)
                lo = np.where(over, lo, mid)
            xs[d] = hi
        l_end = -np.log1p(-(a0[var] + dav * xs))
        tau_len = np.maximum(lav, l_end) * eu * xs  # τ_max · (truncated length)
        m = np.clip(np.ceil(tau_len / OD_PER_SUBPIECE), 1, MAX_SUBPIECES).astype(np.int64)
        piece = np.repeat(np.arange(var.size), m)
        first = np.concatenate([[0], np.cumsum(m)[:-1]])
        sub = np.arange(piece.size) - first[piece]
        mm = m[piece].astype(np.float64)
        x = ((sub[:, None] + _GL_X[None, :]) / mm[:, None]) * xs[piece][:, None]
        u = -np.expm1(-_od(eu[piece][:, None], lav[piece][:, None], dav[piece][:, None],
                           bav[piece][:, None], x))
        per_sub = (u @ _GL_W) / mm
        mu_trunc = np.bincount(piece, weights=per_sub, minlength=var.size)
        mean_u[var] = (1.0 - xs) + xs * mu_trunc
    np.clip(mean_u, 0.0, u1, out=mean_u)
    rgb = c0 * mean_u[:, None] + c1 * (u1 - mean_u)[:, None]
    return od1, rgb


def segmented_composite(group: np.ndarray, starts: np.ndarray, od: np.ndarray, rgb: np.ndarray,
                         n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Front-to-back compositing of items sorted within contiguous groups: (Σ OD, Σ T_before·rgb)."""
    odc = np.minimum(od, OD_CAP)
    cs = np.cumsum(odc)
    excl = cs - odc
    excl -= excl[starts][group]
    w = np.exp(-np.maximum(excl, 0.0))
    tot = np.bincount(group, weights=odc, minlength=n_groups)
    out = np.stack([np.bincount(group, weights=w * rgb[:, c], minlength=n_groups) for c in range(3)], axis=1)
    return tot, out


def integrate_segments(ptf: PiecewiseTF, t_in, t_out, s_in, s_out, dlen):
    """Split segments at the TF knots, integrate the pieces and composite them per segment.

    Returns (mask of segments with non-zero extinction, their optical depth, rgb (n, 3), and the view
    depth of their first point with non-zero extinction)."""
    ns = len(t_in)
    K = ptf.knots
    lo, hi = np.minimum(s_in, s_out), np.maximum(s_in, s_out)
    i0 = np.searchsorted(K, lo, side="right")
    i1 = np.searchsorted(K, hi, side="left")
    cnt = np.maximum(i1 - i0, 0)
    npc = cnt + 1
    seg = np.repeat(np.arange(ns), npc)
    seg_first = np.concatenate([[0], np.cumsum(npc)[:-1]])
    kk = np.arange(seg.size) - seg_first[seg]
    asc = (s_out >= s_in)[seg]
    c_seg, i0s, i1s = cnt[seg], i0[seg], i1[seg]

    def boundary(k):
        inner = np.clip(np.where(asc, i0s + k - 1, i1s - k), 0, len(K) - 1)
        v = K[inner]
        v = np.where(k == 0, s_in[seg], v)
        return np.where(k == c_seg + 1, s_out[seg], v)

    sa, sb = boundary(kk), boundary(kk + 1)
    ds = (s_out - s_in)[seg]
    nz = ds != 0
    dss = np.where(nz, ds, 1.0)
    fa = np.where(kk == 0, 0.0, np.where(nz, (sa - s_in[seg]) / dss, 0.0))
    fb = np.where(kk == c_seg, 1.0, np.where(nz, (sb - s_in[seg]) / dss, 1.0))
    dt = (t_out - t_in)[seg]
    ell = np.maximum(fb - fa, 0.0) * dt * dlen[seg]
    t_start = t_in[seg] + fa * dt
    j = ptf.interval(0.5 * (sa + sb))
    a0, c0 = ptf.evaluate(j, sa)
    a1, c1 = ptf.evaluate(j, sb)

    live = (a0 > 0) | (a1 > 0)
    od = np.zeros(seg.size)
    rgb = np.zeros((seg.size, 3))
    idx = np.nonzero(live)[0]
    if idx.size:
        od[idx], rgb[idx] = integrate_pieces(ell[idx], a0[idx], a1[idx], c0[idx], c1[idx], ptf.unit_length)
    z = np.where(live, t_start, np.inf)
    seg_od, seg_rgb = segmented_composite(seg, seg_first, od, rgb, ns)
    seg_z = np.minimum.reduceat(z, seg_first) if ns else np.zeros(0)
    keep = np.isfinite(seg_z)
    return keep, seg_od, seg_rgb, seg_z


# ---------------------------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------------------------
@dataclass
class View:
    persp: bool
    cam: np.ndarray  # camera position relative to the centre
    r: np.ndarray
    u: np.ndarray
    f: np.ndarray
    hx: float
    hy: float
    width: int
    height: int
    xs: np.ndarray  # (w,) image-plane X of the pixel centres
    ys: np.ndarray  # (h,) image-plane Y, row 0 at the top
    z_near: float
    cx: float = 0.0  # the window's centre (lens shift, core/camera.py)
    cy: float = 0.0
    # with a clip region: each pixel ray's interval [clip_lo, clip_hi] inside it (h·w,), row-major
    clip_lo: np.ndarray | None = None
    clip_hi: np.ndarray | None = None
    # a list of rays in place of the pixel grid (one row; the rays of a panoramic camera that fall
    # in one cube face, ``xs`` sorted): each column's own image-plane Y
    ycol: np.ndarray | None = None

    def xy(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image-plane (X, Y) of the rays of pixels (row, col)."""
        return self.xs[col], (self.ys[row] if self.ycol is None else self.ycol[col])

    def dlen(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """|D| of the rays (perspective: D = X·r + Y·u + f, so that t is the view depth)."""
        X, Y = self.xy(row, col)
        return np.sqrt(1.0 + X ** 2 + Y ** 2)

    def set_clip(self, region) -> None:
        """The pixel rays' intervals in ``region`` (a ClipRegion relative to the centre)."""
        if region is None or not len(region):
            self.clip_lo = self.clip_hi = None
            return
        X = np.tile(self.xs, self.height)
        Y = np.repeat(self.ys, self.width) if self.ycol is None else self.ycol
        if self.persp:
            O = self.cam
            D = X[:, None] * self.r + Y[:, None] * self.u + self.f
        else:
            O = self.cam + X[:, None] * self.r + Y[:, None] * self.u
            D = self.f
        lo, hi = region.ray_interval(O, D)
        self.clip_lo = np.broadcast_to(lo, X.shape).copy()
        self.clip_hi = np.broadcast_to(hi, X.shape).copy()

    @classmethod
    def build(cls, camera: Camera, center: np.ndarray, scale: float) -> "View":
        hx, hy, cx, cy = camera.window
        w, h = camera.width, camera.height
        nx = (np.arange(w, dtype=np.float64) + 0.5) / w * 2.0 - 1.0
        ny = 1.0 - (np.arange(h, dtype=np.float64) + 0.5) / h * 2.0
        cam = camera.position - center
        z_near = 1e-10 * max(scale, float(np.linalg.norm(cam)), 1e-300)
        return cls(camera.type == "persp", cam, camera.right.copy(), camera.true_up.copy(),
                   camera.forward.copy(), hx, hy, w, h, nx * hx + cx, ny * hy + cy, z_near, cx, cy)


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis, written out (the same rounding for a and −a)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def bbox(view: View, xyz: np.ndarray, edges: np.ndarray = _EDGES) -> tuple[np.ndarray, ...]:
    """Pixel bounding boxes (i0, i1, j0, j1), inclusive, and a mask of cells that may be on screen.
    ``xyz`` (n, k, 3): the k vertices of each cell (4 for tetrahedra, 3 for triangles), ``edges``
    its edges (clipped at the near plane in perspective)."""
    rel = xyz - view.cam
    xv, yv, zv = dot3(rel, view.r), dot3(rel, view.u), dot3(rel, view.f)
    if view.persp:
        zn = view.z_near
        front = zv > zn
        zs = np.where(front, zv, 1.0)
        X = np.where(front, xv / zs, np.nan)
        Y = np.where(front, yv / zs, np.nan)
        a, b = edges[:, 0], edges[:, 1]
        za, zb = zv[:, a], zv[:, b]
        crossing = front[:, a] != front[:, b]
        dz = np.where(crossing, zb - za, 1.0)
        w = (zn - za) / dz
        ex = np.where(crossing, (xv[:, a] + w * (xv[:, b] - xv[:, a])) / zn, np.nan)
        ey = np.where(crossing, (yv[:, a] + w * (yv[:, b] - yv[:, a])) / zn, np.nan)
        X = np.concatenate([X, ex], axis=1)
        Y = np.concatenate([Y, ey], axis=1)
        on = front.any(axis=1)
    else:
        X, Y = xv, yv
        on = zv.max(axis=1) >= 0.0
    with np.errstate(invalid="ignore"):
        xmin, xmax = np.nanmin(np.where(on[:, None], X, 0.0), axis=1), np.nanmax(np.where(on[:, None], X, 0.0), axis=1)
        ymin, ymax = np.nanmin(np.where(on[:, None], Y, 0.0), axis=1), np.nanmax(np.where(on[:, None], Y, 0.0), axis=1)
    W, H = view.width, view.height
    if view.ycol is not None:  # a ray list: the columns whose X is in the cell's range (any Y)
        j0 = np.searchsorted(view.xs, xmin - PIXEL_MARGIN * 2.0 * view.hx / max(W, 1), side="left")
        j1 = np.searchsorted(view.xs, xmax + PIXEL_MARGIN * 2.0 * view.hx / max(W, 1), side="right") - 1
        zero = np.zeros(len(j0), np.int64)
        on &= j0 <= j1
        return zero, zero, j0.astype(np.int64), j1.astype(np.int64), on
    jlo = np.clip(((xmin - view.cx) / view.hx + 1.0) * (W / 2.0) - 0.5 - PIXEL_MARGIN, -2.0, W + 1.0)
    jhi = np.clip(((xmax - view.cx) / view.hx + 1.0) * (W / 2.0) - 0.5 + PIXEL_MARGIN, -2.0, W + 1.0)
    ilo = np.clip((1.0 - (ymax - view.cy) / view.hy) * (H / 2.0) - 0.5 - PIXEL_MARGIN, -2.0, H + 1.0)
    ihi = np.clip((1.0 - (ymin - view.cy) / view.hy) * (H / 2.0) - 0.5 + PIXEL_MARGIN, -2.0, H + 1.0)
    j0 = np.maximum(np.ceil(jlo), 0).astype(np.int64)
    j1 = np.minimum(np.floor(jhi), W - 1).astype(np.int64)
    i0 = np.maximum(np.ceil(ilo), 0).astype(np.int64)
    i1 = np.minimum(np.floor(ihi), H - 1).astype(np.int64)
    on &= (j0 <= j1) & (i0 <= i1)
    return i0, i1, j0, j1, on


def canonical(xyz: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of each cell sorted lexicographically by (x, y, z): shared faces get the same order."""
    n = len(xyz)
    flat = xyz.reshape(-1, 3)
    order = np.lexsort((flat[:, 2], flat[:, 1], flat[:, 0], np.repeat(np.arange(n), 4))).reshape(n, 4)
    order -= 4 * np.arange(n)[:, None]
    rows = np.arange(n)[:, None]
    return xyz[rows, order], vals[rows, order]


def prepare_tets(view: View, xyz: np.ndarray, vals: np.ndarray, light: np.ndarray | None = None) -> dict:
    """Per-cell coefficients of the face-plane tests and of s(t) along the rays; with a ``light``,
    the Lambert factor of each cell's (constant) gradient as ``shade``."""
    xyz, vals = canonical(xyz, vals)
    a = xyz[:, _FACES[:, 0]]  # (k, 4, 3): canonical base vertex of each face
    n = np.cross(xyz[:, _FACES[:, 1]] - a, xyz[:, _FACES[:, 2]] - a)
    side = dot3(n, xyz - a)  # opposite vertex k against face k
    flip = side > 0  # normal points inward: flip (exact negation)
    n = np.where(flip[..., None], -n, n)
    cam_a = view.cam - a
    coef = {"A0": dot3(n, cam_a), "Nf": dot3(n, view.f), "Nr": dot3(n, view.r), "Nu": dot3(n, view.u)}
    # A ray lying exactly in a face plane is decided as if it were displaced by ε·(right + κ·up)
    # + ε²·up (origin for ortho, direction for persp): inside iff n·(that) < 0. The neighbour across
    # the face has the exact negative normal, so exactly one of the two takes it, and since it is
    # one global displacement, exactly one cell of the ring around an edge takes a ray along it.
    key = coef["Nr"] + TIE_KAPPA * coef["Nu"]
    coef["tie"] = np.where(key == 0, coef["Nu"], key) < 0
    grad = cellmod.Tetra.gradient(xyz, vals)
    const = np.all(vals == vals[:, :1], axis=1)
    grad[const] = 0.0
    coef["S0"] = vals[:, 0] + dot3(grad, view.cam - xyz[:, 0])
    coef["Gf"], coef["Gr"], coef["Gu"] = dot3(grad, view.f), dot3(grad, view.r), dot3(grad, view.u)
    coef["vmin"], coef["vmax"] = vals.min(axis=1), vals.max(axis=1)
    if light is not None:
        coef["shade"] = lambert(grad, light)
    return coef


def clip_candidates(view: View, coef: dict, cell: np.ndarray, row: np.ndarray, col: np.ndarray):
    """Exact ray/tetrahedron clipping of candidate (cell, pixel) pairs: (valid, t_in, t_out, s_in, s_out)."""
    X, Y = view.xy(row, col)
    m = len(cell)
    t_lo = np.zeros(m)
    t_hi = np.full(m, np.inf)
    empty = np.zeros(m, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(4):
            if view.persp:
                num = coef["A0"][cell, k]
                den = coef["Nf"][cell, k] + coef["Nr"][cell, k] * X + coef["Nu"][cell, k] * Y
            else:
                num = coef["A0"][cell, k] + coef["Nr"][cell, k] * X + coef["Nu"][cell, k] * Y
                den = coef["Nf"][cell, k]
            t = -num / den
            enter, leave = den < 0, den > 0
            t_lo = np.where(enter & (t > t_lo), t, t_lo)
            t_hi = np.where(leave & (t < t_hi), t, t_hi)
            par = den == 0
            empty |= par & ((num > 0) | ((num == 0) & ~coef["tie"][cell, k]))
    valid = ~empty & (t_hi > t_lo)
    if view.persp:
        slope = coef["Gf"][cell] + coef["Gr"][cell] * X + coef["Gu"][cell] * Y
        base = coef["S0"][cell]
    else:
        slope = coef["Gf"][cell]
        base = coef["S0"][cell] + coef["Gr"][cell] * X + coef["Gu"][cell] * Y
    vmin, vmax = coef["vmin"][cell], coef["vmax"][cell]
    s_in = np.clip(base + t_lo * slope, vmin, vmax)
    s_out = np.clip(base + np.where(valid, t_hi, t_lo) * slope, vmin, vmax)
    return valid, t_lo, t_hi, s_in, s_out


def clip_segments(view: View, pix: np.ndarray, t_in, t_out, s_in, s_out):
    """Ray segments [t_in, t_out] (s linear in t between s_in and s_out) of pixels ``pix`` cut to
    the pixel rays' clip intervals: (kept mask, t_in, t_out, s_in, s_out) of the kept parts.
    The region is convex, so a segment keeps at most one part; s is interpolated exactly."""
    lo, hi = view.clip_lo[pix], view.clip_hi[pix]
    a = np.maximum(t_in, lo)
    b = np.minimum(t_out, hi)
    keep = b > a
    t_in, t_out, s_in, s_out, a, b = t_in[keep], t_out[keep], s_in[keep], s_out[keep], a[keep], b[keep]
    dt = t_out - t_in  # > 0: a kept part has b > a inside [t_in, t_out]
    ds = s_out - s_in
    sa = np.where(a > t_in, s_in + (a - t_in) / dt * ds, s_in)
    sb = np.where(b < t_out, s_in + (b - t_in) / dt * ds, s_out)
    return keep, a, b, sa, sb


def band_chunks(box: np.ndarray, sel: np.ndarray, b0: int, b1: int, cap: int = CANDIDATES_PER_CHUNK):
    """The (primitive, pixel) candidates of the boxes ``sel`` clipped to rows b0..b1, in chunks of
    about ``cap``: yields (slice of sel, row0, row1, col0, col1, candidate count)."""
    if not sel.size:
        return
    ci0 = np.maximum(box[sel, 0], b0).astype(np.int64)
    ci1 = np.minimum(box[sel, 1], b1).astype(np.int64)
    cj0, cj1 = box[sel, 2].astype(np.int64), box[sel, 3].astype(np.int64)
    area = (ci1 - ci0 + 1) * (cj1 - cj0 + 1)
    cuma = np.cumsum(area)
    p = 0
    while p < sel.size:
        q = int(np.searchsorted(cuma, (cuma[p - 1] if p else 0) + cap, side="right"))
        q = min(max(q, p + 1), sel.size)
        chunk = slice(p, q)
        yield chunk, ci0[chunk], ci1[chunk], cj0[chunk], cj1[chunk], float(area[chunk].sum())
        p = q


def expand(i0, i1, j0, j1):
    """Candidate pairs of the cells' (clipped) bounding boxes: (local cell index, row, col)."""
    wid = j1 - j0 + 1
    area = (i1 - i0 + 1) * wid
    cell = np.repeat(np.arange(len(area)), area)
    first = np.concatenate([[0], np.cumsum(area)[:-1]])
    off = np.arange(cell.size) - first[cell]
    di = off // wid[cell]
    return cell, i0[cell] + di, j0[cell] + (off - di * wid[cell])


# ---------------------------------------------------------------------------------------------
# ray/triangle hits and splitting volume segments at them
# ---------------------------------------------------------------------------------------------
_TRI_EDGES = np.array([[0, 1], [1, 2], [2, 0]])  # edge k is opposite vertex (k + 2) % 3


def prepare_tri(view: View, xyz: np.ndarray) -> dict:
    """Per-triangle coefficients of the edge functions and of the hit depth along the rays.

    Edge function of edge (a, b), linear in the image-plane pixel position (X, Y):
    perspective E = ((a − O) × (b − O))·D, orthographic E = ((b − a) × f)·(O − a), with
    D = X r + Y u + f resp. O = camera + X r + Y u. Computed with the edge's endpoints in canonical
    (lexicographic) order and then negated if the triangle runs the other way, so two triangles
    sharing an edge get bit-identical values of opposite sign. Inside (two-sided): all three
    oriented edge functions have the same sign; a zero is decided as for tetrahedron faces, by a
    fixed infinitesimal displacement of the ray, so a ray along a shared edge (or through a shared
    vertex) hits exactly one triangle of a fan.
    """
    k = len(xyz)
    pa = xyz[:, _TRI_EDGES[:, 0]]  # (k, 3, 3)
    pb = xyz[:, _TRI_EDGES[:, 1]]
    # lexicographic a < b per edge
    swap = (pa[..., 0] > pb[..., 0]) | ((pa[..., 0] == pb[..., 0]) & (
        (pa[..., 1] > pb[..., 1]) | ((pa[..., 1] == pb[..., 1]) & (pa[..., 2] > pb[..., 2]))))
    a = np.where(swap[..., None], pb, pa)
    b = np.where(swap[..., None], pa, pb)
    if view.persp:
        n = np.cross(a - view.cam, b - view.cam)
        e0 = dot3(n, view.f)
    else:
        n = np.cross(b - a, np.broadcast_to(view.f, a.shape))
        e0 = dot3(n, view.cam - a)
    er, eu = dot3(n, view.r), dot3(n, view.u)
    sgn = np.where(swap, -1.0, 1.0)
    e0, er, eu = e0 * sgn, er * sgn, eu * sgn
    key = er + TIE_KAPPA * eu
    tie = np.sign(np.where(key == 0, eu, key))
    N = np.cross(xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0])
    return {"E0": e0, "Er": er, "Eu": eu, "tie": tie, "P0": dot3(N, xyz[:, 0] - view.cam),
            "Pr": dot3(N, view.r), "Pu": dot3(N, view.u), "Pf": dot3(N, view.f), "n": k}


def hit_candidates(view: View, coef: dict, cols: np.ndarray, tri: np.ndarray, row: np.ndarray,
                    col: np.ndarray):
    """Ray/triangle hits of candidate (triangle, pixel) pairs: (valid, t, opacity, rgb).

    ``cols`` (k, 3, 4) the triangles' vertex RGBA, interpolated barycentrically at the hit (the
    oriented edge functions are proportional to the barycentric coordinates, in perspective too)."""
    X, Y = view.xy(row, col)
    E = [coef["E0"][tri, k] + coef["Er"][tri, k] * X + coef["Eu"][tri, k] * Y for k in range(3)]
    S = [np.where(e != 0, np.sign(e), coef["tie"][tri, k]) for k, e in enumerate(E)]
    inside = (S[0] != 0) & (S[0] == S[1]) & (S[1] == S[2])
    P0, Pr, Pu, Pf = coef["P0"][tri], coef["Pr"][tri], coef["Pu"][tri], coef["Pf"][tri]
    with np.errstate(divide="ignore", invalid="ignore"):
        if view.persp:
            t = P0 / (Pf + Pr * X + Pu * Y)
        else:
            t = (P0 - Pr * X - Pu * Y) / Pf
        tot = E[0] + E[1] + E[2]
        valid = inside & np.isfinite(t) & (t >= 0.0) & (tot != 0)
        v = np.nonzero(valid)[0]
        lam = np.stack([E[1][v], E[2][v], E[0][v]], axis=1) / tot[v, None]  # λ_k ∝ E of the opposite edge
    np.clip(lam, 0.0, 1.0, out=lam)
    lam /= lam.sum(axis=1, keepdims=True)
    rgba = np.einsum("nk,nkc->nc", lam, cols[tri[v]])
    a = np.clip(rgba[:, 3], 0.0, 1.0)
    return v, t[v], a, rgba[:, :3]


def first_index(vals: np.ndarray, lo: np.ndarray, hi: np.ndarray, x: np.ndarray, right: bool) -> np.ndarray:
    """Vectorised binary search in the sorted runs vals[lo:hi]: the first index whose value is > x
    (``right``) or >= x; hi if there is none."""
    lo, hi = lo.copy(), hi.copy()
    last = len(vals) - 1
    while True:
        act = lo < hi
        if not act.any():
            return lo
        mid = (lo + hi) >> 1
        v = vals[np.minimum(mid, last)]
        go = act & ((v <= x) if right else (v < x))
        lo = np.where(go, mid + 1, lo)
        hi = np.where(act & ~go, mid, hi)


def split_at_hits(t_in, t_out, s_in, s_out, first, count, ht):
    """Split segments at the surface hits strictly inside them (the hits of the segment's pixel are
    ht[first:first + count], sorted by t). Returns (parent index, t_in, t_out, s_in, s_out) of the
    pieces; s is linear in t along a segment, so it is interpolated at the split points."""
    n = len(t_in)
    cnt = np.zeros(n, np.int64)
    lo = np.zeros(n, np.int64)
    has = np.nonzero(count > 0)[0]
    if has.size:
        f, e = first[has], first[has] + count[has]
        lo_h = first_index(ht, f, e, t_in[has], right=True)
        hi_h = first_index(ht, f, e, t_out[has], right=False)
        lo[has] = lo_h
        cnt[has] = np.maximum(hi_h - lo_h, 0)
    if not cnt.any():
        return np.arange(n), t_in, t_out, s_in, s_out
    npc = cnt + 1
    seg = np.repeat(np.arange(n), npc)
    seg_first = np.concatenate([[0], np.cumsum(npc)[:-1]])
    k = np.arange(seg.size) - seg_first[seg]
    c, l0 = cnt[seg], lo[seg]
    last = len(ht) - 1
    ta = np.where(k == 0, t_in[seg], ht[np.clip(l0 + k - 1, 0, last)])
    tb = np.where(k == c, t_out[seg], ht[np.clip(l0 + k, 0, last)])
    dt = (t_out - t_in)[seg]
    ds = (s_out - s_in)[seg]
    with np.errstate(divide="ignore", invalid="ignore"):
        wa = np.where(dt > 0, (ta - t_in[seg]) / dt, 0.0)
        wb = np.where(dt > 0, (tb - t_in[seg]) / dt, 1.0)
    sa = np.where(k == 0, s_in[seg], s_in[seg] + wa * ds)
    sb = np.where(k == c, s_out[seg], s_in[seg] + wb * ds)
    return seg, ta, tb, sa, sb


def surface_od(a: np.ndarray) -> np.ndarray:
    """Optical depth −ln(1 − a) of a surface of opacity a, OD_CAP for a = 1 (no inf)."""
    with np.errstate(divide="ignore"):
        return np.where(a < 1.0, np.minimum(-np.log1p(-np.minimum(a, 1.0)), OD_CAP), OD_CAP)


# ---------------------------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------------------------
def surface_boxes(view: View, surf: TriSource) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pass 1 for triangles: indices of the triangles that may show and their pixel boxes."""
    keep_idx, boxes = [], []
    counts = {"nonfinite": 0, "degenerate": 0, "transparent": 0}
    m = len(surf)
    for c0 in range(0, m, CELLS_PER_PREP_CHUNK):
        idx = np.arange(c0, min(m, c0 + CELLS_PER_PREP_CHUNK))
        xyz, cols = surf.gather(idx)
        finite = np.all(np.isfinite(xyz), axis=(1, 2)) & np.all(np.isfinite(cols), axis=(1, 2))
        N = np.cross(xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0])
        degenerate = finite & ~np.any(N != 0, axis=1)
        transparent = finite & ~degenerate & ~np.any(cols[..., 3] > 0, axis=1)
        act = finite & ~degenerate & ~transparent
        counts["nonfinite"] += int((~finite).sum())
        counts["degenerate"] += int(degenerate.sum())
        counts["transparent"] += int(transparent.sum())
        if not act.any():
            continue
        idx, xyz = idx[act], xyz[act]
        i0, i1, j0, j1, on = bbox(view, xyz, _TRI_EDGES)
        keep_idx.append(idx[on])
        boxes.append(np.stack([i0[on], i1[on], j0[on], j1[on]], axis=1).astype(np.int32))
    if keep_idx:
        return np.concatenate(keep_idx), np.concatenate(boxes), counts
    return np.zeros(0, np.int64), np.zeros((0, 4), np.int32), counts


def band_hits(view: View, surf: TriSource, tris: np.ndarray, tbox: np.ndarray, b0: int, b1: int,
               on_chunk) -> tuple[np.ndarray, ...]:
    """All ray/triangle hits (t >= 0, opacity > 0) of the pixels in rows b0..b1: (pixel, t, a, rgb),
    sorted by (pixel, t); ties keep the order of the triangles (surface by surface)."""
    W = view.width
    sel = np.nonzero((tbox[:, 0] <= b1) & (tbox[:, 1] >= b0))[0]
    out = {"pix": [], "t": [], "a": [], "rgb": []}
    for chunk, i0, i1, j0, j1, n_cand in band_chunks(tbox, sel, b0, b1):
        xyz, cols = surf.gather(tris[sel[chunk]])
        coef = prepare_tri(view, xyz)
        tri, row, col = expand(i0, i1, j0, j1)
        v, t, a, rgb = hit_candidates(view, coef, cols, tri, row, col)
        live = a > 0
        out["pix"].append((row[v] * W + col[v])[live])
        out["t"].append(t[live])
        out["a"].append(a[live])
        out["rgb"].append(rgb[live])
        on_chunk(n_cand)
    if not out["pix"]:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 3))
    pix, t = np.concatenate(out["pix"]), np.concatenate(out["t"])
    order = np.lexsort((t, pix))  # stable: equal (pixel, t) keep the triangle order
    return pix[order], t[order], np.concatenate(out["a"])[order], np.concatenate(out["rgb"])[order]
