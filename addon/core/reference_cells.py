"""The exact reference (PBVR.md §1) for curved and multilinear cells, in physical space.

:mod:`.reference` integrates linear tetrahedra in closed form. Every other cell type of
:data:`.cells.CELL_TYPES` (hexahedra, voxels, wedges, pyramids and the five quadratic types) is
rendered here, on the cell itself, not on a tetrahedral split: each pixel's centre ray is
intersected with the cell's true boundary (bilinear or curved faces) and the field is evaluated
along the ray through the inverse of the cell's map x(ξ). The records handed back to the shared
compositing (per pixel segment: t at its start, optical depth, ∫ c·shade·τ·T with T relative to the
segment start, depth of the first non-zero extinction) are exactly those of the tetrahedron path.
Nothing here imports ``bpy``; everything is float64 numpy, vectorised over candidate (cell, pixel)
pairs, with loops only over faces, subdivision levels, Newton iterations and continuation steps.

Algorithm (per chunk of candidate pairs of one cell type)
---------------------------------------------------------
1. Candidates: the pixel bounding box of the cell's Bernstein control points (convex-hull property:
   a curved cell lies in the hull of its geometry's Bernstein coefficients, which can bulge beyond
   its nodes), clipped at the near plane in perspective.
2. Ray/boundary roots. Each face is a polynomial patch P(u, v) on [0, 1]² (triangles as collapsed
   quads, (u(1 − v), v)); its exact Bernstein control points (degree (1, 1) for linear types, (2, 2)
   for quadratic ones) are a fixed linear map of the nodes. A pixel ray is the intersection of two
   planes through it, so its roots on a face are the common zeros of f₁ = n₁·(P − O), f₂ = n₂·(P − O),
   whose Bernstein coefficients are n_k·(control point − O). Subdivision with the convex-hull
   exclusion (a box whose f₁ or f₂ coefficients all have one strict sign has no root) down to boxes
   of side 2⁻³, then Newton from each surviving box's centre, kept if it converges inside the box
   (slightly widened, so no root on a box edge is lost; duplicates are harmless, see 3). This finds
   every transversal root: roots are never excluded by the hull test, and Newton converges from a
   box this small around a simple root of a degree ≤ 2 patch (the tests check the chord lengths).
3. Inside intervals. The roots with t ≥ 0 of a pair, sorted, and t = 0 when the ray's origin may lie
   in the cell (inside the box of its control points), cut the ray into intervals. Each interval is
   followed from its end root by continuation of the inverse map (below) to M = 4 equal
   sub-intervals; it is inside the cell iff its midpoint's ξ lies in the reference domain. Points
   within 1e-9 of the domain's boundary are decided as the tetrahedron path decides points on a
   face: as if the ray were displaced by a fixed infinitesimal vector ε(right + κ·up) (+ ε²·up),
   i.e. inside iff that displacement moves ξ inwards (J⁻¹ applied to it); the neighbour across a
   shared face sees the opposite direction, so a ray lying in a shared face is counted once.
   Duplicate roots only make intervals of zero length (dropped).
4. Inverse map by continuation: from a known (t₀, ξ₀), each target t is reached by an Euler
   predictor (dξ/dt = J⁻¹D) and Newton on x(ξ) = O + tD, accepted when the Newton correction falls
   below 1e-12 (in reference units) within 8 iterations without a step over 0.5; otherwise the step
   in t is halved (and doubled again after a success); a corrector larger than 0.3 times the
   predictor's step is refused too (it would have jumped to another preimage). Along an inside interval det J ≠ 0 (unfolded
   cells), so the halving terminates; pairs where it would not (folded cells) are counted in
   ``meta["inverse_failures"]``.
5. Breakpoints. On each sub-interval: the extremum of s (a sign change of ds/dt), the TF knots that
   s crosses between its (now monotone) ends, the zeros of ∇s·l (the kink of |n̂·l| in the Lambert
   factor) and the surface hits inside; roots by the Illinois method on t, each evaluation by
   continuation. Between breakpoints s is smooth and monotone, c(s) and α(s) are linear in s, and
   the shade is smooth.
6. Quadrature. Each piece between breakpoints (cut further so that its optical depth stays ≤ 2) is
   integrated with Gauss–Legendre (``GL_NODES`` nodes): the optical depth ∫τ, the transmittance
   at each node from the spectral integral of τ through the nodes, and ∫ c·shade·τ·T. The pieces of
   a segment (an inside interval between surface hits) are composited front to back. The test
   suite proves the result against independent brute-force integrals to better than 1e-4.
7. Clipping (``view.clip_lo``/``clip_hi``, :mod:`.clipping`): each piece is cut to its ray's
   interval in the clip region (convex: one interval per ray); s stays smooth on the part kept.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import cells as cellmod
from . import reference_kernels as ref
from .shading import lambert

M_SUB = 4  # equal sub-intervals per inside interval (coarse samples of the inverse map)
GL_NODES = 8  # Gauss–Legendre nodes per piece
OD_PER_PIECE = 2.0  # a piece with more optical depth is cut (GL 8 then integrates e^{-2x} to ~1e-17)
MAX_PIECE_SPLIT = 256
SUBDIV_LEVELS = 3  # face boxes are subdivided to side 2^-3 before Newton
MAX_LEVELS = 9  # ... and further, where Newton leaves its box, down to 2^-9
ROOT_BOX_MARGIN = 0.25  # a Newton root is kept within its box widened by this fraction of its side
FACE_EPS = 1e-9  # face parameters within [−eps, 1 + eps] count as on the face
DOMAIN_EPS = 1e-9  # reference coordinates within this of the boundary are decided by the tie rule
NEWTON_TOL = 1e-12
NEWTON_ITERS = 8
MAX_MARCH_STEPS = 400
ILLINOIS_ITERS = 80
PAIRS_PER_CHUNK = 20_000  # candidate pairs per chunk (face roots: ~ pairs × faces × 9 × 2 floats)

_GLX, _GLW = np.polynomial.legendre.leggauss(GL_NODES)
_GLX = 0.5 * (_GLX + 1.0)
_GLW = 0.5 * _GLW


def _spectral_matrix(x: np.ndarray) -> np.ndarray:
    """S (n, n): ∫₀^{x_i} p = Σ_j S_ij p(x_j) for every polynomial p of degree < n."""
    n = len(x)
    V = np.vander(x, n, increasing=True)  # V[i, k] = x_i^k
    Vint = np.vander(x, n + 1, increasing=True)[:, 1:] / np.arange(1, n + 1)  # x_i^{k+1}/(k+1)
    return Vint @ np.linalg.inv(V)


_GLS = _spectral_matrix(_GLX)


# ---------------------------------------------------------------------------------------------
# per cell type: faces as polynomial patches, the reference domain's constraints
# ---------------------------------------------------------------------------------------------
def _cube_faces():
    z, o = np.zeros, np.ones
    return [lambda u, v: np.stack([z(u.shape), u, v], -1), lambda u, v: np.stack([o(u.shape), u, v], -1),
            lambda u, v: np.stack([u, z(u.shape), v], -1), lambda u, v: np.stack([u, o(u.shape), v], -1),
            lambda u, v: np.stack([u, v, z(u.shape)], -1), lambda u, v: np.stack([u, v, o(u.shape)], -1)]


def _tri(u, v):
    return u * (1.0 - v), v


def _wedge_faces():
    z, o = np.zeros, np.ones
    return [lambda u, v: np.stack([*_tri(u, v), z(u.shape)], -1),
            lambda u, v: np.stack([*_tri(u, v), o(u.shape)], -1),
            lambda u, v: np.stack([u, z(u.shape), v], -1),
            lambda u, v: np.stack([z(u.shape), u, v], -1),
            lambda u, v: np.stack([1.0 - u, u, v], -1)]


def _tet_faces():
    z = np.zeros

    def slant(u, v):
        a, b = _tri(u, v)
        return np.stack([a, b, 1.0 - a - b], -1)

    return [lambda u, v: np.stack([*_tri(u, v), z(u.shape)], -1),
            lambda u, v: (lambda a, b: np.stack([a, z(u.shape), b], -1))(*_tri(u, v)),
            lambda u, v: (lambda a, b: np.stack([z(u.shape), a, b], -1))(*_tri(u, v)),
            slant]


# constraints g = A ξ + b ≥ 0 of the reference domains
_CUBE_G = (np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float),
           np.array([0, 1, 0, 1, 0, 1], float))
_TET_G = (np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, -1, -1]], float), np.array([0, 0, 0, 1], float))
_WEDGE_G = (np.array([[1, 0, 0], [0, 1, 0], [-1, -1, 0], [0, 0, 1], [0, 0, -1]], float),
            np.array([0, 0, 1, 0, 1], float))


def _bern1(p: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Degree-p Bernstein basis on [0, 1] and its derivative at x (..., p + 1)."""
    x = np.asarray(x, dtype=np.float64)[..., None]
    j = np.arange(p + 1)
    c = np.array([math.comb(p, i) for i in range(p + 1)], dtype=np.float64)
    B = c * x ** j * (1.0 - x) ** (p - j)
    if p == 0:
        return B, np.zeros_like(B)
    cm = np.array([math.comb(p - 1, i) for i in range(p)], dtype=np.float64)
    Bm = cm * x ** np.arange(p) * (1.0 - x) ** (p - 1 - np.arange(p))  # degree p − 1
    dB = np.zeros(B.shape)
    dB[..., 1:] += p * Bm
    dB[..., :-1] -= p * Bm
    return B, dB


def _split_matrices(p: int) -> tuple[np.ndarray, np.ndarray]:
    """de Casteljau at ½: coefficients of the left and right halves = L @ c, R @ c."""
    L = np.zeros((p + 1, p + 1))
    for i in range(p + 1):
        for k in range(i + 1):
            L[i, k] = math.comb(i, k) / 2.0 ** i
    R = L[::-1, ::-1].copy()
    return L, R


@dataclass
class _TypeSpec:
    cls: type
    deg: int  # face patch degree per direction
    faces: list  # (u, v) -> ξ maps
    Mf: np.ndarray  # (F, nb, k): nodes -> face Bernstein control points
    child: np.ndarray  # (4, nb, nb): Bernstein coefficients of the 4 sub-boxes
    child_off: np.ndarray  # (4, 2): offsets (in units of half a side) of the sub-boxes
    GA: np.ndarray
    Gb: np.ndarray
    hull: np.ndarray  # (b, k): nodes -> Bernstein control points of the whole cell


_SPECS: dict = {}


def type_spec(cls) -> _TypeSpec:
    if cls in _SPECS:
        return _SPECS[cls]
    if cls.domain == "cube":
        faces = _cube_faces()
        if cls.collapsed:
            faces = faces[:5]  # the face t = 1 is the apex
        G = _CUBE_G
    elif cls.domain == "wedge":
        faces, G = _wedge_faces(), _WEDGE_G
    else:
        faces, G = _tet_faces(), _TET_G
    p = 1 if cls.linear else 2
    pts = cellmod._points_1d(p)
    M1 = np.linalg.inv(cellmod._bernstein_1d(p, pts))
    Muv = np.kron(M1, M1)
    U, V = np.meshgrid(pts, pts, indexing="ij")
    Mf = np.stack([Muv @ cls.shape(f(U.ravel(), V.ravel())) for f in faces])
    L, R = _split_matrices(p)
    child = np.stack([np.kron(A, B) for A in (L, R) for B in (L, R)])
    child_off = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], float)
    spec = _TypeSpec(cls, p, faces, Mf, child, child_off, G[0], G[1], cls.field_bernstein_matrix())
    _SPECS[cls] = spec
    return spec


# ---------------------------------------------------------------------------------------------
# evaluation of a batch of cells at parametric points
# ---------------------------------------------------------------------------------------------
class _Cells:
    """Cells of one type in a chunk: monomial coefficients of (x, y, z, s)."""

    def __init__(self, cls, xyz: np.ndarray, vals: np.ndarray):
        self.cls = cls
        self.C = cls.coefficients(np.concatenate([xyz, vals[..., None]], axis=2))  # (n, m, 4)
        const = np.all(vals == vals[:, :1], axis=1)  # a constant field has exactly zero gradient
        if const.any():
            k0 = int(np.nonzero(np.asarray(cls.exponents).sum(axis=1) == 0)[0][0])
            self.C[const, :, 3] = 0.0
            self.C[const, k0, 3] = vals[const, 0]

    def eval(self, ci: np.ndarray, xi: np.ndarray):
        """Position (N, 3), s (N,), J (N, 3, 3), ∇_ξ s (N, 3) of cells ci at xi (N, 3)."""
        md = self.cls.monomials_and_derivatives(xi)  # (N, 4, m)
        R = np.matmul(md, self.C[ci])  # (N, 4, 4): rows value, ∂r, ∂s, ∂t; columns x, y, z, s
        return R[:, 0, :3], R[:, 0, 3], np.swapaxes(R[:, 1:, :3], 1, 2), R[:, 1:, 3]


def _solve3(J: np.ndarray, b: np.ndarray) -> np.ndarray:
    adj, det = cellmod.adjugate3(J)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.einsum("nij,nj->ni", adj, b) / det[:, None]


def _newton(ev: _Cells, ci, xi, xs):
    """Newton on x(ξ) = xs from xi: (converged mask, ξ)."""
    xi = xi.copy()
    conv = np.zeros(len(xi), dtype=bool)
    act = np.arange(len(xi))
    for _ in range(NEWTON_ITERS):
        if act.size == 0:
            break
        x, _s, J, _g = ev.eval(ci[act], xi[act])
        d = _solve3(J, xs[act] - x)
        step = np.abs(d).max(axis=1)
        bad = ~np.isfinite(step) | (step > 0.5)
        xi[act] = np.where(bad[:, None], xi[act], xi[act] + d)
        done = ~bad & (step < NEWTON_TOL)
        conv[act[done]] = True
        act = act[~bad & ~done]
    return conv, xi


def _march(ev: _Cells, ci, xi0, t0, T, O, D):
    """Continuation of the inverse map along rays O + tD from (t0, ξ0) through the targets T (N, K)
    (in order, either direction). Returns (ok (N,), ξ (N, K, 3))."""
    N, K = T.shape
    out = np.zeros((N, K, 3))
    ok = np.ones(N, dtype=bool)
    if N == 0 or K == 0:
        return ok, out
    cur_xi, cur_t = xi0.astype(np.float64).copy(), t0.astype(np.float64).copy()
    j = np.zeros(N, dtype=np.int64)
    span = np.maximum(np.abs(T[:, -1] - t0), np.abs(T).max(axis=1) * 1e-300)
    h = np.abs(T[:, 0] - t0)
    h = np.where(h > 0, h, span / K)
    act = np.arange(N)
    for _ in range(MAX_MARCH_STEPS):
        if act.size == 0:
            break
        a = act
        goal = T[a, j[a]]
        rem = goal - cur_t[a]
        full = np.abs(rem) <= h[a] * (1.0 + 1e-9)
        tgt = np.where(full, goal, cur_t[a] + np.sign(rem) * h[a])
        x, _s, J, _g = ev.eval(ci[a], cur_xi[a])
        dxi = _solve3(J, D[a])
        pred = cur_xi[a] + (tgt - cur_t[a])[:, None] * dxi
        pred = np.where(np.isfinite(pred), pred, cur_xi[a])
        conv, xi = _newton(ev, ci[a], pred, O[a] + tgt[:, None] * D[a])
        # stay on the branch followed: the corrector must be small beside the predictor's step
        corr = np.abs(xi - pred).max(axis=1)
        s_ok = conv & (corr <= 0.3 * np.abs(pred - cur_xi[a]).max(axis=1) + 1e-9)
        cur_xi[a[s_ok]] = xi[s_ok]
        cur_t[a[s_ok]] = tgt[s_ok]
        hit = s_ok & full
        out[a[hit], j[a[hit]]] = xi[hit]
        j[a[hit]] += 1
        h[a] = np.where(s_ok, np.minimum(h[a] * 2.0, span[a]), h[a] * 0.5)
        dead = ~s_ok & (h[a] < 1e-13 * span[a])
        ok[a[dead]] = False
        finished = j[a] >= K
        act = a[~finished & ~dead]
    ok[act] = False
    return ok, out


# ---------------------------------------------------------------------------------------------
# ray/face roots
# ---------------------------------------------------------------------------------------------
def _patch_newton(p, g1, g2, u, v, scale):
    """Newton on (f₁, f₂) = 0 for patches with Bernstein coefficients g1, g2 (N, p+1, p+1) from
    (u, v): (u, v, converged and residual small)."""
    conv = np.zeros(u.size, dtype=bool)
    for _ in range(12):
        Bu, dBu = _bern1(p, u)
        Bv, dBv = _bern1(p, v)
        f1 = np.einsum("ni,nij,nj->n", Bu, g1, Bv)
        f2 = np.einsum("ni,nij,nj->n", Bu, g2, Bv)
        f1u = np.einsum("ni,nij,nj->n", dBu, g1, Bv)
        f1v = np.einsum("ni,nij,nj->n", Bu, g1, dBv)
        f2u = np.einsum("ni,nij,nj->n", dBu, g2, Bv)
        f2v = np.einsum("ni,nij,nj->n", Bu, g2, dBv)
        det = f1u * f2v - f1v * f2u
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            du = (f1 * f2v - f2 * f1v) / det
            dv = (f2 * f1u - f1 * f2u) / det
        fin = np.isfinite(du) & np.isfinite(dv)
        du = np.clip(np.where(fin, du, 0.0), -0.5, 0.5)
        dv = np.clip(np.where(fin, dv, 0.0), -0.5, 0.5)
        u, v = u - du, v - dv
        conv = fin & (np.maximum(np.abs(du), np.abs(dv)) < 1e-13)
    Bu, _ = _bern1(p, u)
    Bv, _ = _bern1(p, v)
    f1 = np.einsum("ni,nij,nj->n", Bu, g1, Bv)
    f2 = np.einsum("ni,nij,nj->n", Bu, g2, Bv)
    res_ok = np.maximum(np.abs(f1), np.abs(f2)) <= 1e-10 * scale
    return u, v, res_ok & np.isfinite(u) & np.isfinite(v)


def _face_roots(spec: _TypeSpec, view, ctrl_r, ctrl_u, ctrl_f, cell, X, Y):
    """All roots (t ≥ 0) of the rays of candidate pairs on the faces of their cells.

    ``ctrl_*`` (c, F, nb): the faces' Bernstein control points projected on right/up/forward,
    relative to the camera. Returns (pair index, t, ξ (R, 3)).

    Boxes of a face are discarded by the hull test (with a margin for rounding) and subdivided to
    side 2^-SUBDIV_LEVELS; then Newton runs from each box's centre; a box is resolved when its Newton
    converges to a root inside the box (widened by ROOT_BOX_MARGIN), and is subdivided further
    (down to 2^-MAX_LEVELS) otherwise, so a root is not lost to a neighbouring root that attracts the
    Newton iteration of its box. Every converged root on the face is kept (duplicates are harmless).
    A face whose two coefficient vectors are proportional (the ray lies in the plane of a planar
    face) has a curve of solutions, not roots, and is skipped: the ray's entry and exit are then
    on the adjacent faces, and the tie rule decides whether the face's points are inside."""
    nb = spec.Mf.shape[1]
    F = spec.Mf.shape[0]
    p = spec.deg
    n = len(cell)
    pair = np.repeat(np.arange(n), F)
    face = np.tile(np.arange(F), n)
    cf = cell[pair]
    Xp, Yp = X[pair], Y[pair]
    A1, A2, Af = ctrl_r[cf, face], ctrl_u[cf, face], ctrl_f[cf, face]
    if view.persp:
        c1 = A1 - Xp[:, None] * Af
        c2 = A2 - Yp[:, None] * Af
    else:
        c1 = A1 - Xp[:, None]
        c2 = A2 - Yp[:, None]
    ext = np.maximum(np.abs(ctrl_r).max(axis=(1, 2)), np.abs(ctrl_u).max(axis=(1, 2)))
    ext = np.maximum(ext, np.abs(ctrl_f).max(axis=(1, 2)))
    tol_all = 1e-12 * (ext[cf] * (1.0 + np.abs(Xp) + np.abs(Yp)))
    n1 = np.abs(c1).max(axis=1)
    n2 = np.abs(c2).max(axis=1)
    cross = np.abs(c1[:, :, None] * c2[:, None, :] - c2[:, :, None] * c1[:, None, :]).max(axis=(1, 2))
    flat = cross <= 1e-10 * n1 * n2
    front = Af.max(axis=1) >= 0.0  # faces entirely behind the origin (t < 0) have no root of interest
    first = np.nonzero(~flat & front)[0]
    item = first
    c1, c2 = c1[first], c2[first]
    u0 = np.zeros(item.size)
    v0 = np.zeros(item.size)
    w = 1.0
    out_i, out_u, out_v = [], [], []
    for level in range(MAX_LEVELS + 1):
        tol = tol_all[item]
        keep = ((c1.min(axis=1) <= tol) & (c1.max(axis=1) >= -tol) & (c2.min(axis=1) <= tol)
                & (c2.max(axis=1) >= -tol))
        item, u0, v0, c1, c2 = item[keep], u0[keep], v0[keep], c1[keep], c2[keep]
        if item.size == 0:
            break
        if level >= SUBDIV_LEVELS:
            if view.persp:
                g1 = A1[item] - Xp[item][:, None] * Af[item]
                g2 = A2[item] - Yp[item][:, None] * Af[item]
            else:
                g1 = A1[item] - Xp[item][:, None]
                g2 = A2[item] - Yp[item][:, None]
            g1 = g1.reshape(-1, p + 1, p + 1)
            g2 = g2.reshape(-1, p + 1, p + 1)
            scale = np.maximum(np.abs(g1).max(axis=(1, 2)), np.abs(g2).max(axis=(1, 2))) + 1e-300
            u, v, ok = _patch_newton(p, g1, g2, u0 + 0.5 * w, v0 + 0.5 * w, scale)
            onface = ok & (u >= -FACE_EPS) & (u <= 1 + FACE_EPS) & (v >= -FACE_EPS) & (v <= 1 + FACE_EPS)
            out_i.append(item[onface])
            out_u.append(u[onface])
            out_v.append(v[onface])
            m = ROOT_BOX_MARGIN * w
            resolved = ok & (u >= u0 - m) & (u <= u0 + w + m) & (v >= v0 - m) & (v <= v0 + w + m)
            rest = ~resolved
            item, u0, v0, c1, c2 = item[rest], u0[rest], v0[rest], c1[rest], c2[rest]
            if item.size == 0 or level == MAX_LEVELS:
                break
        # four children
        c1 = np.einsum("kab,nb->nka", spec.child, c1).reshape(-1, nb)
        c2 = np.einsum("kab,nb->nka", spec.child, c2).reshape(-1, nb)
        w = w * 0.5
        u0 = (u0[:, None] + w * spec.child_off[None, :, 0]).reshape(-1)
        v0 = (v0[:, None] + w * spec.child_off[None, :, 1]).reshape(-1)
        item = np.repeat(item, 4)
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3))
    item = np.concatenate(out_i)
    u = np.clip(np.concatenate(out_u), 0.0, 1.0)
    v = np.clip(np.concatenate(out_v), 0.0, 1.0)
    Bu, _ = _bern1(p, u)
    Bv, _ = _bern1(p, v)
    t = np.einsum("ni,nij,nj->n", Bu, Af[item].reshape(-1, p + 1, p + 1), Bv)
    it_pair, it_face = pair[item], face[item]
    xi = np.zeros((u.size, 3))
    for k, fmap in enumerate(spec.faces):
        sel = it_face == k
        if sel.any():
            xi[sel] = fmap(u[sel], v[sel])
    front = t >= 0.0
    return it_pair[front], t[front], xi[front]


# ---------------------------------------------------------------------------------------------
# inside test (tie rule on the boundary)
# ---------------------------------------------------------------------------------------------
def _inside(spec: _TypeSpec, view, xi: np.ndarray, J: np.ndarray) -> np.ndarray:
    g = xi @ spec.GA.T + spec.Gb  # (N, K)
    d1 = _solve3(J, np.broadcast_to(view.r + ref.TIE_KAPPA * view.u, xi.shape))
    d2 = _solve3(J, np.broadcast_to(view.u, xi.shape))
    k1, k2 = d1 @ spec.GA.T, d2 @ spec.GA.T
    tie_in = np.where(k1 != 0, k1 > 0, k2 > 0)
    ok = (g > DOMAIN_EPS) | ((g >= -DOMAIN_EPS) & tie_in)
    return ok.all(axis=1) & np.all(np.isfinite(xi), axis=1)


# ---------------------------------------------------------------------------------------------
# roots of a function of the point along a ray, bracketed (Illinois)
# ---------------------------------------------------------------------------------------------
def _illinois(fun, ev, ci, O, D, ta, xa, fa, tb, xb, fb):
    """Roots t in (ta, tb) of fun(point data) with fa, fb of opposite signs."""
    ta, tb, fa, fb = ta.copy(), tb.copy(), fa.copy(), fb.copy()
    xa, xb = xa.copy(), xb.copy()
    side = np.zeros(ta.size, np.int8)
    act = np.arange(ta.size)
    width0 = np.abs(tb - ta)
    for _ in range(ILLINOIS_ITERS):
        if act.size == 0:
            break
        a = act
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = (ta[a] * fb[a] - tb[a] * fa[a]) / (fb[a] - fa[a])
        mid = 0.5 * (ta[a] + tb[a])
        lo, hi = np.minimum(ta[a], tb[a]), np.maximum(ta[a], tb[a])
        bad = ~np.isfinite(tn) | (tn <= lo) | (tn >= hi)
        tn = np.where(bad, mid, tn)
        okm, xi = _march(ev, ci[a], xa[a], ta[a], tn[:, None], O[a], D[a])
        xi = xi[:, 0]
        x, s, J, g = ev.eval(ci[a], xi)
        fn = fun(a, s, J, g)
        fn = np.where(okm, fn, 0.0)  # a failed evaluation ends the search there
        same = np.sign(fn) == np.sign(fa[a])
        # Illinois: halve the retained end's value when the same end is kept twice
        ia, ib = a[same], a[~same]
        ta[ia], fa[ia], xa[ia] = tn[same], fn[same], xi[same]
        fb[ia] = np.where(side[ia] == 1, 0.5 * fb[ia], fb[ia])
        side[ia] = 1
        tb[ib], fb[ib], xb[ib] = tn[~same], fn[~same], xi[~same]
        fa[ib] = np.where(side[ib] == -1, 0.5 * fa[ib], fa[ib])
        side[ib] = -1
        done = (fn == 0) | (np.abs(tb[a] - ta[a]) <= 1e-13 * width0[a] + 1e-300)
        act = a[~done]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(fb != fa, (ta * fb - tb * fa) / (fb - fa), 0.5 * (ta + tb))
    lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
    t = np.where(np.isfinite(t), np.clip(t, lo, hi), 0.5 * (ta + tb))
    return t


# ---------------------------------------------------------------------------------------------
# the driver for one chunk of candidate pairs
# ---------------------------------------------------------------------------------------------
@dataclass
class CellSet:
    """Active cells of one type: coordinates relative to the centre, nodal values (cell data is
    repeated on the nodes: a constant field), pixel boxes, and their control points' boxes."""

    cls: type
    xyz: np.ndarray  # (n, k, 3)
    vals: np.ndarray  # (n, k)
    box: np.ndarray  # (n, 4) int32 pixel boxes
    lo: np.ndarray  # (n, 3) box of the control points
    hi: np.ndarray


def prepare(view, tf, cls, xyz: np.ndarray, vals: np.ndarray, counts: dict) -> CellSet:
    """Pass 1 for cells of type ``cls``: drop non-finite, degenerate and fully transparent cells,
    project the rest's Bernstein control points to pixel boxes."""
    spec = type_spec(cls)
    keep = []
    boxes, los, his = [], [], []
    n = len(xyz)
    chunk = 4096
    for c0 in range(0, n, chunk):
        x = xyz[c0:c0 + chunk]
        v = vals[c0:c0 + chunk]
        finite = np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(x), axis=(1, 2))
        xz = np.where(finite[:, None, None], x, 0.0)
        if hasattr(cls, "classify"):  # the registry's one rule (cells.classify_volumes)
            cl = cls.classify(xz)
            degenerate = finite & cl.degenerate
            counts["folded"] = counts.get("folded", 0) + int((finite & cl.folded).sum())
        else:
            ext = np.maximum(cellmod.cell_extent(xz), 1e-300)
            degenerate = finite & ~(cls.volume(xz) > 1e-12 * ext ** 3)
        lo, hi = cls.field_bounds(np.where(finite[:, None], v, 0.0))
        opaque = tf.max_alpha(lo, hi) > 0
        act = finite & ~degenerate & opaque
        counts["nonfinite"] += int((~finite).sum())
        counts["degenerate"] += int(degenerate.sum())
        counts["transparent"] += int((finite & ~degenerate & ~opaque).sum())
        idx = np.nonzero(act)[0]
        if not idx.size:
            continue
        cp = np.einsum("bk,nkd->nbd", spec.hull, x[idx])  # (m, b, 3)
        rel = cp - view.cam
        zv = ref.dot3(rel, view.f)
        straddle = (zv.min(axis=1) <= view.z_near) if view.persp else np.zeros(len(idx), bool)
        i0 = np.zeros(len(idx), np.int64)
        i1, j0, j1 = i0.copy(), i0.copy(), i0.copy()
        on = np.zeros(len(idx), bool)
        b = cp.shape[1]
        for sel, edges in ((~straddle, np.zeros((0, 2), np.int64)),
                           (straddle, np.array([(a, c) for a in range(b) for c in range(a + 1, b)]))):
            if sel.any():
                r = ref.bbox(view, cp[sel], edges)
                i0[sel], i1[sel], j0[sel], j1[sel], on[sel] = r
        idx, cp = idx[on], cp[on]
        keep.append(c0 + idx)
        boxes.append(np.stack([i0[on], i1[on], j0[on], j1[on]], axis=1).astype(np.int32))
        los.append(cp.min(axis=1))
        his.append(cp.max(axis=1))
    if keep:
        k = np.concatenate(keep)
        return CellSet(cls, xyz[k], vals[k], np.concatenate(boxes), np.concatenate(los), np.concatenate(his))
    k3 = xyz.shape[1]
    return CellSet(cls, np.zeros((0, k3, 3)), np.zeros((0, k3)), np.zeros((0, 4), np.int32),
                   np.zeros((0, 3)), np.zeros((0, 3)))


def band_records(view, ptf, light, cs: CellSet, b0: int, b1: int, hits, on_chunk, stats: dict):
    """Segment records of the cells of ``cs`` in image rows b0..b1: yields dicts with pix, t, od,
    rgb, z (as the tetrahedron path's). ``hits``: None or (hfirst, hcount, ht) of the band."""
    sel = np.nonzero((cs.box[:, 0] <= b1) & (cs.box[:, 1] >= b0))[0]
    for chunk, i0, i1, j0, j1, n_cand in ref.band_chunks(cs.box, sel, b0, b1, PAIRS_PER_CHUNK):
        idx = sel[chunk]
        rec = _chunk_records(view, ptf, light, cs, idx, i0, i1, j0, j1, b0, hits, stats)
        on_chunk(n_cand)
        if rec is not None:
            yield rec


def _chunk_records(view, ptf, light, cs: CellSet, idx, i0, i1, j0, j1, b0, hits, stats):
    spec = type_spec(cs.cls)
    W = view.width
    xyz, vals = cs.xyz[idx], cs.vals[idx]
    ev = _Cells(cs.cls, xyz, vals)
    cell, row, col = ref.expand(i0, i1, j0, j1)
    X, Y = view.xy(row, col)
    # rays: origin O, direction D (t is the view depth)
    if view.persp:
        O = np.broadcast_to(view.cam, (cell.size, 3))
        D = X[:, None] * view.r + Y[:, None] * view.u + view.f
        dlen = np.sqrt(1.0 + X ** 2 + Y ** 2)
    else:
        O = view.cam + X[:, None] * view.r + Y[:, None] * view.u
        D = np.broadcast_to(view.f, (cell.size, 3))
        dlen = np.ones(cell.size)
    # faces' control points projected on the camera frame
    ctrl = np.einsum("fbk,nkd->nfbd", spec.Mf, xyz) - view.cam
    cr, cu, cf = ref.dot3(ctrl, view.r), ref.dot3(ctrl, view.u), ref.dot3(ctrl, view.f)
    rp, rt, rxi = _face_roots(spec, view, cr, cu, cf, cell, X, Y)
    stats["roots"] += int(rp.size)
    # intervals between consecutive roots of a pair, and [0, first root] where the origin may be inside
    order = np.lexsort((rt, rp))
    rp, rt, rxi = rp[order], rt[order], rxi[order]
    same = rp[1:] == rp[:-1]
    ia = np.nonzero(same)[0]
    iv_pair = rp[ia]
    iv_ta, iv_tb = rt[ia], rt[ia + 1]
    iv_xi = rxi[ia]
    iv_back = np.zeros(ia.size, dtype=bool)
    first = np.concatenate([[True], ~same]) if rp.size else np.zeros(0, bool)
    fi = np.nonzero(first)[0]
    if fi.size:
        fp = rp[fi]
        oc = O[fp] if not view.persp else np.broadcast_to(view.cam, (fi.size, 3))
        lo, hi = cs.lo[idx][cell[fp]], cs.hi[idx][cell[fp]]
        maybe = np.all((oc >= lo) & (oc <= hi), axis=1) & (rt[fi] > 0)
        fi = fi[maybe]
        iv_pair = np.concatenate([iv_pair, rp[fi]])
        iv_ta = np.concatenate([iv_ta, np.zeros(fi.size)])
        iv_tb = np.concatenate([iv_tb, rt[fi]])
        iv_xi = np.concatenate([iv_xi, rxi[fi]])
        iv_back = np.concatenate([iv_back, np.ones(fi.size, bool)])
    scale_t = np.maximum(np.abs(iv_tb), 1e-300)
    long_ = (iv_tb - iv_ta) > 1e-13 * scale_t
    iv_pair, iv_ta, iv_tb, iv_xi, iv_back = (iv_pair[long_], iv_ta[long_], iv_tb[long_], iv_xi[long_],
                                             iv_back[long_])
    if iv_pair.size == 0:
        return None
    ni = iv_pair.size
    ci = cell[iv_pair]
    Oi, Di = O[iv_pair], D[iv_pair]
    # coarse samples: t_j = ta + (tb − ta) j / M, j = 0..M, by continuation from the root end
    frac = np.arange(M_SUB + 1) / M_SUB
    Tg = iv_ta[:, None] + (iv_tb - iv_ta)[:, None] * frac  # (ni, M+1)
    targets = np.where(iv_back[:, None], Tg[:, ::-1][:, 1:], Tg[:, 1:])
    start_t = np.where(iv_back, iv_tb, iv_ta)
    okm, xs = _march(ev, ci, iv_xi, start_t, targets, Oi, Di)
    xs = np.concatenate([iv_xi[:, None], xs], axis=1)
    xs = np.where(iv_back[:, None, None], xs[:, ::-1], xs)  # (ni, M+1, 3) in increasing t
    flat = xs.reshape(-1, 3)
    cir = np.repeat(ci, M_SUB + 1)
    _x, s_s, J_s, g_s = ev.eval(cir, flat)
    Jm = J_s.reshape(ni, M_SUB + 1, 3, 3)[:, M_SUB // 2]
    inside = okm & _inside(spec, view, xs[:, M_SUB // 2], Jm)
    # a march from t = 0's interval that fails left the cell: the origin is outside (not counted)
    stats["inverse_failures"] += int((~okm & ~iv_back).sum())
    keep = np.nonzero(inside)[0]
    if keep.size == 0:
        return None
    ni = keep.size
    iv_pair, ci, Oi, Di, Tg, xs = iv_pair[keep], ci[keep], Oi[keep], Di[keep], Tg[keep], xs[keep]
    s_s = s_s.reshape(-1, M_SUB + 1)[keep]
    J_s = J_s.reshape(-1, M_SUB + 1, 3, 3)[keep]
    g_s = g_s.reshape(-1, M_SUB + 1, 3)[keep]
    gx = _solve3(J_s.reshape(-1, 3, 3).transpose(0, 2, 1), g_s.reshape(-1, 3)).reshape(ni, M_SUB + 1, 3)
    gx = np.where(np.isfinite(gx), gx, 0.0)
    dsdt = np.einsum("nkd,nd->nk", gx, Di)

    # sub-intervals (ni·M): ends a = j, b = j + 1
    nsub = ni * M_SUB
    sub_iv = np.repeat(np.arange(ni), M_SUB)
    jj = np.tile(np.arange(M_SUB), ni)
    ta, tb = Tg[sub_iv, jj], Tg[sub_iv, jj + 1]
    xa, xb = xs[sub_iv, jj], xs[sub_iv, jj + 1]
    sa, sb = s_s[sub_iv, jj], s_s[sub_iv, jj + 1]
    da, db = dsdt[sub_iv, jj], dsdt[sub_iv, jj + 1]
    csub = ci[sub_iv]
    Os, Ds = Oi[sub_iv], Di[sub_iv]
    bp_sub, bp_t, bp_hit = [], [], []

    # (a) the extremum of s: a sign change of ds/dt
    ext = np.nonzero(np.sign(da) * np.sign(db) < 0)[0]
    te = np.full(nsub, np.nan)
    se = np.full(nsub, np.nan)
    if ext.size:
        def f_ds(a, s, J, g):
            gxx = _solve3(np.swapaxes(J, 1, 2), g)
            return np.einsum("nd,nd->n", np.where(np.isfinite(gxx), gxx, 0.0), Ds[ext][a])

        te[ext] = _illinois(f_ds, ev, csub[ext], Os[ext], Ds[ext], ta[ext], xa[ext], da[ext], tb[ext],
                            xb[ext], db[ext])
        okm2, xe = _march(ev, csub[ext], xa[ext], ta[ext], te[ext][:, None], Os[ext], Ds[ext])
        _x, se_v, _J, _g = ev.eval(csub[ext], xe[:, 0])
        se[ext] = se_v
        bp_sub.append(ext)
        bp_t.append(te[ext])
        bp_hit.append(np.zeros(ext.size, bool))
        stats["extrema"] += int(ext.size)

    # (b) TF knots crossed by s on the monotone parts [a, e], [e, b] (or [a, b])
    K = ptf.knots
    has_e = np.isfinite(te)
    parts = [(np.arange(nsub), ta, xa, sa, np.where(has_e, te, tb), np.where(has_e, se, sb)),
             (np.nonzero(has_e)[0], te, None, se, tb, sb)]
    knot_items = []
    for ids, t0, x0, s0, t1, s1 in parts:
        if ids.size == 0:
            continue
        t0, s0, t1, s1 = t0[ids], s0[ids], t1[ids], s1[ids]
        lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
        k0 = np.searchsorted(K, lo, side="right")
        k1 = np.searchsorted(K, hi, side="left")
        cnt = np.maximum(k1 - k0, 0)
        if not cnt.any():
            continue
        rep = np.repeat(np.arange(ids.size), cnt)
        off = np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        knot_items.append((ids[rep], t0[rep], s0[rep], t1[rep], s1[rep], K[k0[rep] + off]))
    if knot_items:
        kid = np.concatenate([k[0] for k in knot_items])
        kt0 = np.concatenate([k[1] for k in knot_items])
        ks0 = np.concatenate([k[2] for k in knot_items])
        kt1 = np.concatenate([k[3] for k in knot_items])
        ks1 = np.concatenate([k[4] for k in knot_items])
        kv = np.concatenate([k[5] for k in knot_items])
        # the bracket's left point: from the sub-interval start (continuation handles the jump)
        okk, xk0 = _march(ev, csub[kid], xa[kid], ta[kid], kt0[:, None], Os[kid], Ds[kid])
        xk0 = xk0[:, 0]

        def f_knot(a, s, J, g):
            return s - kv[a]

        tk = _illinois(f_knot, ev, csub[kid], Os[kid], Ds[kid], kt0, xk0, ks0 - kv, kt1, xk0, ks1 - kv)
        bp_sub.append(kid)
        bp_t.append(tk)
        bp_hit.append(np.zeros(kid.size, bool))
        stats["knot_crossings"] += int(kid.size)

    # (c) zeros of ∇s·l (the kink of the Lambert factor)
    if light is not None:
        ha, hb = gx[sub_iv, jj] @ light, gx[sub_iv, jj + 1] @ light
        sh = np.nonzero(np.sign(ha) * np.sign(hb) < 0)[0]
        if sh.size:
            def f_sh(a, s, J, g):
                gxx = _solve3(np.swapaxes(J, 1, 2), g)
                return np.where(np.isfinite(gxx), gxx, 0.0) @ light

            tsh = _illinois(f_sh, ev, csub[sh], Os[sh], Ds[sh], ta[sh], xa[sh], ha[sh], tb[sh], xb[sh], hb[sh])
            bp_sub.append(sh)
            bp_t.append(tsh)
            bp_hit.append(np.zeros(sh.size, bool))

    # (d) surface hits
    if hits is not None:
        hfirst, hcount, ht = hits
        pix_sub = (row[iv_pair] - b0) * W + col[iv_pair]
        loc = pix_sub[sub_iv]
        f_, e_ = hfirst[loc], hfirst[loc] + hcount[loc]
        has = np.nonzero(hcount[loc] > 0)[0]
        if has.size:
            lo_h = ref.first_index(ht, f_[has], e_[has], ta[has], right=True)
            hi_h = ref.first_index(ht, f_[has], e_[has], tb[has], right=False)
            cnt = np.maximum(hi_h - lo_h, 0)
            rep = np.repeat(np.arange(has.size), cnt)
            off = np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            bp_sub.append(has[rep])
            bp_t.append(ht[lo_h[rep] + off])
            bp_hit.append(np.ones(rep.size, bool))

    # pieces: sub-intervals cut at the breakpoints
    if bp_sub:
        bs, bt, bh = np.concatenate(bp_sub), np.concatenate(bp_t), np.concatenate(bp_hit)
        inside_b = (bt > ta[bs]) & (bt < tb[bs])
        bs, bt, bh = bs[inside_b], bt[inside_b], bh[inside_b]
    else:
        bs, bt, bh = np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
    all_sub = np.concatenate([np.arange(nsub), bs])
    all_t = np.concatenate([ta, bt])
    all_hit = np.concatenate([np.zeros(nsub, bool), bh])
    o = np.lexsort((all_t, all_sub))
    all_sub, all_t, all_hit = all_sub[o], all_t[o], all_hit[o]
    nxt_same = np.concatenate([all_sub[1:] == all_sub[:-1], [False]])
    p_sub = all_sub
    p_ta = all_t
    p_tb = np.where(nxt_same, np.concatenate([all_t[1:], [0.0]]), tb[all_sub])
    # segment groups: an inside interval between surface hits
    hit_cum = np.cumsum(all_hit)
    iv_of = sub_iv[p_sub]
    first_of_iv = np.concatenate([[0], np.nonzero(np.diff(iv_of))[0] + 1])
    base = np.repeat(hit_cum[first_of_iv] - all_hit[first_of_iv], np.diff(np.concatenate([first_of_iv, [iv_of.size]])))
    group_key = iv_of * (hits[1].max() + 2 if hits is not None and len(hits[1]) else 1) + (hit_cum - base)
    long_ = p_tb > p_ta
    p_sub, p_ta, p_tb, group_key = p_sub[long_], p_ta[long_], p_tb[long_], group_key[long_]
    if view.clip_lo is not None:  # clipping: each piece cut to its ray's clip interval
        cpix = row[iv_pair[sub_iv[p_sub]]] * W + col[iv_pair[sub_iv[p_sub]]]
        p_ta = np.maximum(p_ta, view.clip_lo[cpix])
        p_tb = np.minimum(p_tb, view.clip_hi[cpix])
        inside_c = p_tb > p_ta
        p_sub, p_ta, p_tb, group_key = p_sub[inside_c], p_ta[inside_c], p_tb[inside_c], group_key[inside_c]
        if p_sub.size == 0:
            return None

    od, rgb, live = _integrate(ev, ptf, light, csub, xa, ta, Os, Ds, dlen[iv_pair][sub_iv], p_sub, p_ta, p_tb, stats)
    # composite the pieces of each group (they are in t order within a group)
    _u, grp = np.unique(group_key, return_inverse=True)
    ng = _u.size
    gstart = np.concatenate([[0], np.nonzero(np.diff(grp))[0] + 1]) if grp.size else np.zeros(0, np.int64)
    g_od, g_rgb = ref.segmented_composite(grp, gstart, od, rgb, ng)
    z = np.where(live, p_ta, np.inf)
    g_z = np.minimum.reduceat(z, gstart) if grp.size else np.zeros(0)
    g_t = p_ta[gstart]
    g_pair = iv_pair[sub_iv[p_sub[gstart]]]
    keep = np.isfinite(g_z)
    pix = (row[g_pair] * W + col[g_pair])[keep]
    return {"pix": pix, "t": g_t[keep], "od": g_od[keep], "rgb": g_rgb[keep], "z": g_z[keep]}


def _integrate_parts(ev, ptf, light, csub, xa, ta, Os, Ds, dl, ps, t0, t1, stats):
    """GL quadrature of parts [t0, t1] of sub-intervals ps: (od, rgb, live, τ max · length)."""
    G = GL_NODES
    T = t0[:, None] + (t1 - t0)[:, None] * _GLX
    okm, xi = _march(ev, csub[ps], xa[ps], ta[ps], T, Os[ps], Ds[ps])
    stats["inverse_failures"] += int((~okm).sum())
    _x, s, J, g = ev.eval(np.repeat(csub[ps], G), xi.reshape(-1, 3))
    s = s.reshape(-1, G)
    j = np.repeat(ptf.interval(s[:, G // 2]), G)
    a, c = ptf.evaluate(j, s.reshape(-1))
    tau = (-np.log1p(-a) / ptf.unit_length).reshape(-1, G)
    c = c.reshape(-1, G, 3)
    if light is not None:
        gx = _solve3(np.swapaxes(J, 1, 2), g)
        gx = np.where(np.isfinite(gx), gx, 0.0)
        c = c * lambert(gx, light).reshape(-1, G, 1)
    ell = (t1 - t0) * dl[ps]
    Tn = np.exp(-(tau @ _GLS.T) * ell[:, None])
    od = ell * (tau @ _GLW)
    rgb = ell[:, None] * np.einsum("n,kn,kn,knc->kc", _GLW, tau, Tn, c)
    return od, rgb, tau.max(axis=1) > 0, tau.max(axis=1) * ell


def _integrate(ev, ptf, light, csub, xa, ta, Os, Ds, dl, p_sub, p_ta, p_tb, stats):
    """Optical depth, ∫ c·shade·τ·T (T from the piece start) and a liveness mask of the pieces;
    pieces whose optical depth may exceed OD_PER_PIECE are cut into equal parts first."""
    od, rgb, live, taul = _integrate_parts(ev, ptf, light, csub, xa, ta, Os, Ds, dl, p_sub, p_ta, p_tb, stats)
    need = np.minimum(np.ceil(taul / OD_PER_PIECE), MAX_PIECE_SPLIT).astype(np.int64)
    h = np.nonzero(need > 1)[0]
    if h.size:
        stats["split_pieces"] += int(h.size)
        m = need[h]
        grp = np.repeat(np.arange(h.size), m)
        first = np.cumsum(m) - m
        k = (np.arange(grp.size) - first[grp]).astype(np.float64)
        mm = m[grp].astype(np.float64)
        t0, t1 = p_ta[h][grp], p_tb[h][grp]
        a_t, b_t = t0 + (t1 - t0) * k / mm, t0 + (t1 - t0) * (k + 1) / mm
        b_t[k == mm - 1] = t1[k == mm - 1]
        q_od, q_rgb, q_live, _ = _integrate_parts(ev, ptf, light, csub, xa, ta, Os, Ds, dl, p_sub[h][grp],
                                                  a_t, b_t, stats)
        s_od, s_rgb = ref.segmented_composite(grp, first, q_od, q_rgb, h.size)
        od[h], rgb[h] = s_od, s_rgb
        live[h] = np.bincount(grp, weights=q_live.astype(float), minlength=h.size) > 0
    return od, rgb, live
