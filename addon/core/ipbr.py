"""Image-space PBVR (I-PBR: Koyamada and Sakamoto's stochastic projected tetrahedra) and the hybrid
with object-space particles. Tables for the GPU kernels ``gpu_shaders/ipbr_*``;
no ``bpy`` import.

**The event per ray and cell.** For one repetition, every subpixel-centre ray (the rays of the
reference at the subpixel resolution, :meth:`Camera.pixel_rays` of ``camera.with_size(w·Ls, h·Ls)``)
that crosses a tetrahedron gets its segment [t_in, t_out] from the cell's four face planes (t is
the view depth, as the reference's and the particles' depths). The field is linear along it, the
TF's α piecewise linear in s, so the optical depth τ = ∫ a(s(t))/u dℓ, a = −ln(1 − α), is a sum of
closed forms, one per piece between TF knots (the reference's ``_od``: ℓ/u · x · (−ln β_a + g(q))).
The kernel draws E ~ Exp(1) from a hash of (cell, subpixel, repetition, seed, volume) and keeps an
event at the point where the optical depth from t_in reaches E, if E < τ. So the cell gives the
ray its first event of a Poisson process of rate τ(t) inside the cell: P(event) = 1 − e^−τ and
the depth has the exact conditional law (exponential in optical depth). Cells are disjoint and
their hashes independent, so the nearest event over all cells (the atomic minimum of the depth
bits that the streaming path already keeps per subpixel) is the first event of the whole ray's
process: P(none) = e^−∫τ and E[c(first event)] = ∫ c τ T dℓ, the emission–absorption integral,
exactly, with no particle radius (no blur).

*Rounding.* The kernel is float32: τ has a relative error of a few 1e-7 (the series of g is
taken for |q| < 0.1, where the direct form would cancel), E lives on a 2⁻²⁴ grid. Faces shared by
two cells are computed from their three nodes in the order of their node ids, so both cells get
bit-identical plane values of opposite sign and the same crossing t (no gap or overlap along a ray);
a ray lying exactly in a face plane goes to the cell on the positive side of the canonical normal.

*Early rejection.* A_c = max a over the cell's scalar range (``StreamVolume.cell_od``, widened by
1e-5 past the kernel's float32 logarithms) bounds τ ≤ A_c·ℓ/u ≤ A_c·e_c/u, e_c the cell's longest
edge (its diameter): E ≥ A_c·e_c/u rejects before any node is read, E ≥ A_c·ℓ/u before the TF
walk (most pairs of optically thin cells). Both only skip events that cannot happen.

**Stratified events** (§2's stratification over the subpixels, §1's over the repetitions). The
kernel's E = −ln(1 − x), x a 24-bit uniform. With Ls > 1 the x of the S = Ls² subpixel rays of one
(cell, pixel) pair in one repetition form a stratified set: subpixel i takes stratum
v = (π(i) + c) mod S, π a Kensler permutation and c a uniform rotation, both keyed by (cell, pixel,
repetition, seed, volume), and x = ⌊(v·2²⁴ + j)/S⌋·2⁻²⁴ with the ray's own hashed 24 bits j
(``strat24n`` in stream_lib.glsl). With ``sampling="stratified"`` the set is the pair's S·G
(subpixel, repetition) slots of a group of G repetitions, keyed by the group instead. An event
happens when x < α = 1 − e^−τ, so where the S rays see the cell with one α (a cell large against a
pixel: Laine and Karras's fragment), it covers ⌊αS⌋ or ⌈αS⌉ of them, a random subset.

*Exact.* For each slot, x is exactly uniform on the 2⁻²⁴ grid (v is uniform whatever π is, and
(v, j) runs once through [0, S·2²⁴)), and the keys of different cells are independent hashes, so
each ray, in each repetition, sees exactly the independent draw's events: its expectation, and so
each pixel's (the mean of its rays'), is unchanged. Only the correlations between the rays of a
pixel, and with STRATA between the repetitions of a group, change, and with them the variance.
Without STRATA the keys hold the repetition, so repetitions stay independent and the
per-repetition standard error holds; with STRATA the group-based one (streaming.py). The early
rejections compare the same E with bounds τ cannot exceed, so they stay exact. The gain is where
α·S·G ≳ 1: cells far thinner than that (most of an optically thin volume's) keep their variance
(bench/results/grid.md).

**Pairs.** Per camera, each I-PBR cell's pixel bounding box (the projected nodes, widened by 1e-3
subpixel; the whole image when a node is within ``NEAR_DEPTH`` of the eye plane in perspective)
enumerates its (cell, pixel) pairs; an invocation takes one pair and its Ls² subpixel rays. The
records hold each cell's first pair (a prefix sum, split into 16-bit halves, exact in float32),
and the work-group table the first record of every PAIR_GROUP pairs; a group's 64 invocations
stride over its pairs, stepping forward through the records (llvmpipe pays tens of µs per work
group: 64-pair groups cost 60 µs each when empty, measured).

**Hybrid** (§3). A cell is drawn one way or the other, never both: cells are independent and each
method gives its cells' events in expectation (I-PBR exactly, O-PBR as PBVR.md §2), so the union
is exact as each part is: exactly where the particles' finite radius does not matter, and with
O-PBR's own radius blur (second order in r where the image is smooth, first order at opaque edges)
on its cells only. Cells whose box holds no pixel centre always stay particles (no ray crosses
them, but dropping their particles' blur would bias their neighbours'). A cell goes to I-PBR when its pairs cost less than its particles:
``kappa`` · Ls² · pairs_c < λ_c, λ_c its expected candidates per repetition; ``kappa`` counts a ray
test as that many candidates (KAPPA, set from bench/bench_methods.py: the fastest at equal error). With
the automatic radius (half a subpixel), λ_c ≈ (4/π) · (screen area in subpixels) · (optical
thickness A_c·d/u), so a cell goes to I-PBR when it is large on screen and optically thick enough;
tiny cells, which cost a pair each but well under one candidate, stay particles.

**Not done here.** Volumes coloured by another field than their opacity's (``color_nodes``) stay
particles with every method (the colour pass would need the colour field's barycentric value at
the event). Trilinear cells (hexahedra, wedges, pyramids) stay on the particle path with
every method (their I-PBR would need the conforming split with its interior points: a new table;
the split's field is the linear interpolant on each tetrahedron, not the trilinear field).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import window_of
from .transfer_function import MAX_OPACITY, TransferFunction

PAIR_GROUP = 1024  # pairs per work group (64 invocations stride over them)
NEAR_DEPTH = 1e-6  # (relative to the view-space extent) nodes this near the eye plane: whole image
BOX_MARGIN = 1e-3  # subpixels
# the hybrid's threshold: a ray test is counted as KAPPA candidates. The splat kernels alone measure
# 2-4 candidates per ray test (bench/results/methods.md, llvmpipe), but at equal error 0.5 was the
# fastest there (graded_thick: 0.35 s against 0.47 at 1, 0.46 at 0.25; the other cases draw no
# cell by I-PBR at any of them): in optically thick cells a particle also carries the radius blur's
# error, a ray event not
KAPPA = 0.5
MAX_PAIRS = 1 << 30  # pairs per repetition (invocation ids and group ids stay exact)


@dataclass(frozen=True)
class Method:
    """A way the streaming path draws a volume's cells: its name (the command line's ``--method``,
    lower case; the Method setting's, upper case), its label and description in the interface, and
    the passes of the ensemble that draw it (names of ``addon/render/ensemble.py``'s PASSES, in order)."""

    name: str
    label: str
    description: str
    passes: tuple[str, ...]


# every method, in the order the interface lists them: the command line, the Method setting and the
# partitioned path's refusals read them from here, the ensemble runs their passes
METHOD_TABLE = {m.name: m for m in (
    Method("opbr", "Particles (O-PBR)", "Object-space particles: every cell drawn as Poisson particles",
           ("particles",)),
    Method("ipbr", "Image Space (I-PBR)", "Streaming: every tetrahedron drawn as exact per-ray events (its rays' "
                                          "segments, optical depth and depth of the first event), no particles",
           ("particles", "ipbr")),  # the particles draw what I-PBR does not (trilinear cells, colour fields)
    Method("hybrid", "Hybrid", "Streaming: I-PBR for the cells whose rays cost less than their particles (large "
                               "on screen), particles for the rest", ("particles", "ipbr")),
)}
METHODS = tuple(METHOD_TABLE)
DEFAULT_METHOD = "opbr"


class IPBRUnsupported(ValueError):
    pass


def opacity_table(tf: TransferFunction) -> np.ndarray:
    """(n + 1, 4) float32: texel 0 = (n, 1/u, 0, 0) (the pass puts hx, hy in the last two); texel 1 + i = (s'_i, α_i, 1 − α_i, 0), the
    opacity knots with s normalised to the TF range, α capped at 1 − ε and a knot added where α
    crosses the cap (the capped α has a kink there); 1 − α is computed in float64 (exact near
    α = 1). Repeated s are jumps; outside the knots α is held."""
    ox = np.asarray(tf.opacity_x, dtype=np.float64)
    oa = np.asarray(tf.opacity_a, dtype=np.float64)
    xs, as_ = [ox[0]], [oa[0]]
    for i in range(1, len(ox)):
        a0, a1, x0, x1 = oa[i - 1], oa[i], ox[i - 1], ox[i]
        if (a0 - MAX_OPACITY) * (a1 - MAX_OPACITY) < 0 and x1 > x0:
            w = (MAX_OPACITY - a0) / (a1 - a0)
            xs.append(x0 + w * (x1 - x0))
            as_.append(MAX_OPACITY)
        xs.append(x1)
        as_.append(a1)
    lo, hi = tf.scalar_range
    span = hi - lo if hi > lo else 1.0
    a = np.minimum(np.array(as_), MAX_OPACITY)
    out = np.zeros((len(xs) + 1, 4), dtype=np.float64)
    out[0, 0] = len(xs)
    out[0, 1] = 1.0 / float(tf.unit_length)
    out[1:, 0] = (np.array(xs) - lo) / span
    out[1:, 1] = a
    out[1:, 2] = 1.0 - a
    return out.astype(np.float32)


@dataclass
class PairTables:
    """The (cell, pixel) pairs of the I-PBR cells of one volume for one camera."""

    cells: np.ndarray  # (n,) indices into the volume's sorted cells
    records: np.ndarray  # (2·(n + 1), 4) float32: per cell (cell, first pair hi, lo, A_c·edge/u), (x0, y0, bw, A_c)
    groups: np.ndarray  # (n_groups + 1,) float32: first record of each group of PAIR_GROUP pairs; last = n
    pairs: np.ndarray  # (n,) int64 pixels per cell
    n_pairs: int

    @property
    def n_groups(self) -> int:
        return len(self.groups) - 1

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    def resident_bytes(self) -> int:
        return int(self.records.nbytes + 4 * len(self.groups))


def window_matrix(window, ortho: bool) -> np.ndarray:
    """The 4×4 map from (ndc, −1, 0) to the subpixel ray's view-space direction (perspective: the
    window's centre (cx, cy) shifts it, an off-axis frustum) or from (ndc, 0, 1) to its origin
    (orthographic: the window's centre moves the origin); RayMatrix = ModelView⁻¹ · this."""
    hx, hy, cx, cy = window_of(window)
    m = np.diag([hx, hy, 1.0, 1.0])
    if ortho:
        m[0, 3], m[1, 3] = cx, cy
    else:
        m[0, 2], m[1, 2] = -cx, -cy
    return m


def pixel_boxes(vol, cells: np.ndarray, model_view: np.ndarray, half_extent, ortho: bool, width: int,
                height: int, ls: int) -> np.ndarray:
    """(n, 4) int64 pixel boxes (x0, y0, x1, y1), inclusive, of the pixels with a subpixel centre
    inside each cell's projection (x1 < x0 where none); row 0 at the bottom, as the GPU images."""
    mv = np.asarray(model_view, dtype=np.float64)
    hx, hy, cx, cy = window_of(half_extent)
    W, H = width * ls, height * ls
    conn = vol.cell_nodes[cells].astype(np.int64)
    pv = vol.nodes[:, :3].astype(np.float64) @ mv[:3, :3].T + mv[:3, 3]
    p = pv[conn]  # (n, 4, 3)
    depth = -p[..., 2]
    ext = float(np.ptp(pv, axis=0).max()) if len(pv) else 1.0
    if ortho:
        X, Y = p[..., 0], p[..., 1]
        whole = np.zeros(len(cells), dtype=bool)
        behind = depth.max(axis=1) < 0.0
    else:
        near = NEAR_DEPTH * max(ext, 1e-300)
        whole = depth.min(axis=1) <= near
        safe = np.where(depth > near, depth, 1.0)
        X, Y = p[..., 0] / safe, p[..., 1] / safe
        behind = depth.max(axis=1) <= 0.0
    sx = ((X - cx) / hx * 0.5 + 0.5) * W - 0.5  # subpixel i's centre at sx = i
    sy = ((Y - cy) / hy * 0.5 + 0.5) * H - 0.5
    with np.errstate(invalid="ignore", over="ignore"):
        i0 = np.ceil(sx.min(axis=1) - BOX_MARGIN)
        i1 = np.floor(sx.max(axis=1) + BOX_MARGIN)
        j0 = np.ceil(sy.min(axis=1) - BOX_MARGIN)
        j1 = np.floor(sy.max(axis=1) + BOX_MARGIN)
    i0 = np.where(whole, 0, np.clip(i0, -1, W)).astype(np.int64)
    i1 = np.where(whole, W - 1, np.clip(i1, -1, W)).astype(np.int64)
    j0 = np.where(whole, 0, np.clip(j0, -1, H)).astype(np.int64)
    j1 = np.where(whole, H - 1, np.clip(j1, -1, H)).astype(np.int64)
    box = np.stack([np.maximum(i0, 0) // ls, np.maximum(j0, 0) // ls,
                    np.minimum(i1, W - 1) // ls, np.minimum(j1, H - 1) // ls], axis=1)
    empty = behind | (i1 < 0) | (i0 > W - 1) | (j1 < 0) | (j0 > H - 1) | (i1 < i0) | (j1 < j0)
    box[empty, 2] = box[empty, 0] - 1
    return box


def pair_tables(vol, cells: np.ndarray, model_view: np.ndarray, half_extent, ortho: bool, width: int,
                height: int, ls: int) -> PairTables:
    cells = np.asarray(cells, dtype=np.int64)
    box = pixel_boxes(vol, cells, model_view, half_extent, ortho, width, height, ls)
    bw = np.maximum(box[:, 2] - box[:, 0] + 1, 0)
    bh = np.maximum(box[:, 3] - box[:, 1] + 1, 0)
    pairs = bw * bh
    keep = pairs > 0
    cells, box, bw, bh, pairs = cells[keep], box[keep], bw[keep], bh[keep], pairs[keep]
    first = np.concatenate([[0], np.cumsum(pairs)])
    total = int(first[-1])
    if total >= MAX_PAIRS:
        raise IPBRUnsupported(f"{total:,} (cell, pixel) pairs per repetition (at most {MAX_PAIRS:,})")
    n = len(cells)
    rec = np.zeros((n + 1, 2, 4), dtype=np.float64)
    rec[:n, 0, 0] = cells
    rec[:, 0, 1] = first >> 16
    rec[:, 0, 2] = first & 0xFFFF
    # the early rejection's bound, widened past the kernel's float32 log (a few ulp): only a shortcut
    amax = (vol.cell_od[cells] * (1.0 + 1e-5)).astype(np.float32)
    # the bound of any chord's optical depth: A_c times the longest edge (a tetrahedron's diameter)
    xyz = vol.nodes[:, :3].astype(np.float64)[vol.cell_nodes[cells].astype(np.int64)]
    edge = np.zeros(n)
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
        edge = np.maximum(edge, np.linalg.norm(xyz[:, i] - xyz[:, j], axis=1))
    rec[:n, 0, 3] = amax * edge * (1.0 + 1e-5) / float(vol.tf.unit_length)
    rec[:n, 1, 0] = box[:, 0]
    rec[:n, 1, 1] = box[:, 1]
    rec[:n, 1, 2] = bw
    rec[:n, 1, 3] = amax
    ng = -(-total // PAIR_GROUP)
    starts = np.arange(ng, dtype=np.int64) * PAIR_GROUP
    g = np.searchsorted(first, starts, side="right") - 1  # the record holding each group's first pair
    groups = np.append(g, n).astype(np.float32)
    records = rec.reshape(-1, 4).astype(np.float32)
    return PairTables(cells=cells, records=records, groups=groups, pairs=pairs, n_pairs=total)


def candidates_per_cell(vol, view, model_view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(visible cells, λ_c): each visible cell's expected O-PBR candidates per repetition, from its
    view table (A_c·V/(u π r_c²) for tetrahedra, as streaming.view_tables)."""
    mv = np.asarray(model_view, dtype=np.float64)
    s = float(np.cbrt(abs(np.linalg.det(mv[:3, :3])))) or 1.0
    vis = view.slots[:, 0].astype(np.int64)
    rc = view.slots[:, 2].astype(np.float64) / s
    lam = vol.cell_od[vis] * vol.cell_volume[vis] / (vol.tf.unit_length * math.pi * rc ** 2)
    return vis, lam


def choose_cells(vol, view, model_view, half_extent, ortho: bool, width: int, height: int, ls: int,
                 method: str, kappa: float = KAPPA) -> np.ndarray:
    """The visible cells of ``view`` that I-PBR draws: none (opbr), all (ipbr, tetrahedra), or
    those with kappa·Ls²·pairs_c < λ_c (hybrid, see the module docstring)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    vis = view.slots[:, 0].astype(np.int64)
    if method == "opbr" or vol.kind != "tet" or len(vis) == 0:
        return np.zeros(0, dtype=np.int64)
    if method == "ipbr":
        return vis
    vis, lam = candidates_per_cell(vol, view, model_view)
    box = pixel_boxes(vol, vis, model_view, half_extent, ortho, width, height, ls)
    pairs = np.maximum(box[:, 2] - box[:, 0] + 1, 0) * np.maximum(box[:, 3] - box[:, 1] + 1, 0)
    # a cell whose box holds no pixel centre stays a particle cell: no ray crosses it, but its
    # particles' blur (radius r) is what balances its neighbours' (PBVR.md §2); drawn by neither
    # method it would take that mass away (measured: bias z = -7.9 on bluntfin_tet at 96²)
    return vis[(pairs > 0) & (kappa * ls * ls * pairs < lam)]
