"""Tables for streaming PBVR: particles made and splatted on the GPU, never stored.

The GPU kernels (``gpu_shaders/stream_*.glsl``) draw every candidate of a repetition from these
tables; this module builds them with numpy and has no ``bpy`` import.

**Static tables** (per volume, time step and transfer function), :class:`StreamVolume`:

- ``nodes`` (n_nodes, 4) float32: x, y, z relative to the volume centre and the scalar
  normalised to the TF range, s' = (s − lo)/(hi − lo) (so fields at 1e7 ± 1 or 1e±30 keep their
  precision in float32; the TF knots are normalised the same way);
- ``cell_nodes`` (n_cells, 4) float32: the four node indices of each active tetrahedron as exact
  floats (Blender's Python API uploads float data only; integers below 2²⁴ are exact);
- ``cell_od`` (n_cells,) float64: A_c = −ln(1 − α_max,c), the TF's largest optical depth per
  ``unit_length`` over the cell's scalar range (exact for linear cells: the range is spanned by
  the nodal values);
- ``cell_values`` (n_cells,) float32 for cell data (constant per cell), else None;
- ``color_nodes`` (n_nodes,) float32 when the opacity reads another field than the colour (one
  curve of one field, :func:`opacity_field_of`): the tables above are that field's and curve's,
  and this is the colour field's s', read by the colour pass only (``COLOR_FIELD``);
- ``opacity_nodes`` (n_nodes, 4) float32 for an expression over several curves
  (:meth:`StreamVolume._combined`): the opacity fields' s', with TF rows 3 + j for curve j and the
  expression's GLSL (``OPACITY_EXPR``) evaluated per candidate; A_c from the combined bound.

Active cells are those with A_c > 0 that are neither degenerate nor non-finite (the rule of
:class:`~.sampling.ParticleSampler`); they are sorted along a Morton curve of their centroids, so
that cells drawn together are close in memory and on screen.

**View tables** (per camera), :func:`view_tables`: frustum culling, the particle radius of each
cell and the sampling table.

- *Culling*: a cell whose four nodes all lie more than r_c outside one plane of the view frustum
  (or behind the eye) can cover no pixel centre ray, so it gets λ = 0. Nothing visible is lost.
- *Radius*: with an explicit radius every particle has it; otherwise r_c = k·z_max,c, k = half a
  subpixel per unit view depth (orthographic: half a subpixel), z_max,c the cell's farthest view
  depth. The density in cell c is then ρ = τ(s)/(π r_c²), so ρ π r_c² = τ: exact in expectation for
  any radius, as PBVR.md §2 shows; particles are half a subpixel wide at the far side of their
  cell, a little more nearer the eye, and never the 255-pixel sprites of a fixed radius near the
  eye. Cells behind the eye are culled; cells reaching up to the eye take z_max,c ≥ ``z_floor``.
  A cell that lies mostly behind the eye plane (an eye on one of its nodes, edges or faces, or
  inside it) takes, instead of its farthest depth, half its depth span, z_c = max(z_max,c,
  (z_max,c − z_min,c)/2): where z_max,c → 0 (the eye on a node of cells behind it) the count
  τV/(π r_c²) would grow without bound, yet only the part of the cell within r_c of the eye plane
  can cover a ray. Any radius is exact, so this changes only the cost (it is what an eye a hair
  inside the cells gives); cells in front of the eye keep z_max,c (z_max,c ≥ the span there).
- *Sampling table*: visible cells in Morton order are cut into blocks of consecutive cells with
  about ``block_target`` expected candidates (and at most ``block_cells`` cells). A repetition
  draws, per block, Poisson(Λ_b) candidates (numpy, float64; the sum over blocks is Poisson(Λ),
  the superposition of the cells' independent Poisson(λ_c) counts). A candidate of block b picks
  its cell as the first whose cumulative fraction F_c = Σ_{j≤c} λ_j / Λ_b exceeds u ∈ [0, 1)
  (24 random bits; F in float32 with the last one exactly 1), found from a guide table of n_b
  bins and a short forward scan. Each cell's selection probability is then within 2⁻²³ of
  λ_c/Λ_b (absolute, per block: F rounded to float32 at both ends of the cell's interval, u on a
  2⁻²⁴ grid), for any number of cells (blocks are local, ≤ 256 cells: nothing accumulates over
  10⁷ cells, unlike one float32 cumulative sum, whose last ulp would exceed most cells' λ).
  ``tests/test_streaming.py`` counts these probabilities exactly for 10⁷ cells.

*Optical-depth truncation* (:func:`interior_depths`, per volume and TF): R_L is the union of the
cells where the extinction is at least τ_L everywhere (a few levels τ_L). A ray from the eye that
comes within r of a point x of R_L has, just before, crossed R_L for at least min(d(x), e(x)) − r,
d(x) the distance from x to the boundary of R_L and e(x) the distance from the eye: its last
entry into R_L is at least d(x) away, or it never left R_L since the eye. So a cell whose points
all have τ_L·(min(d, e) − r) > τ_cut for some level is seen by no ray with transmittance above
e^−τ_cut, and is dropped: the bias is at most e^−τ_cut times the largest colour (the default
τ_cut = 9.5 keeps it below 1e-4). d is bounded below on a voxel grid: voxels touching the
boundary faces of R_L (the faces of R_L's cells not shared by two of them) are at step 0, the
26-neighbour dilation numbers the others, and a point in a voxel at step k is at least (k − 1)·h
from the boundary (Chebyshev distance bounds the Euclidean one). Trilinear cells (and wedges and
pyramids, which stream as hexahedra with repeated nodes) take the same bounds: a bilinear face lies
in the box of its four nodes and a trilinear cell in the box of its eight (the convex hull of the
control points), and a trilinear field's least value over a cell is at a node, so A_c,min is exact.

Everything per repetition after that is per candidate on the GPU: a uniform point in the cell
(folded barycentric coordinates), the scalar, thinning by a(s)/A_c with a(s) = −ln(1 − α(s)),
projection and the exact coverage splat (nearest particle by an atomic minimum of the depth bits,
then the smallest candidate id among equal depths; the winner's colour and normal are made again
from its id by the colour pass).

**Stratified repetitions** (``sampling="stratified"``, PBVR.md §7). Repetitions are
taken in groups of G (``strata``, default 16, at most 256): repetition k is position i = k mod G
of group g = ⌊k/G⌋, groups counted from repetition 0 (so a part [K, K + N) of a render draws the
particles one longer render draws for those repetitions, whatever G and K; G does not follow Lr).
Within a group, every random number of a repetition is a Latin hypercube over the G repetitions:

- *block counts* (numpy, :meth:`ViewTables.offsets`): N_b = Q(u) + R with Q the inverse CDF of
  Poisson(λ₀) (λ₀ a tabulated mean just below Λ_b, :class:`PoissonTables`), u = (π_{g,b}(i) +
  v_{k,b})/G, π a uniformly random permutation per (group, block), v uniform per (repetition,
  block), and R ~ Poisson(Λ_b − λ₀) independent (under 2.2% of the mean);
- *per candidate* (GLSL, ``make_candidate``): the strata are indexed by (block b, rank j of the
  candidate within its block in its repetition, dimension d): the cell-choice uniform, the three
  position uniforms and the thinning uniform each take x = ⌊(v·2²⁴ + J)/G⌋ on the 2^-24 grid with
  stratum v = (π(i) + c) mod G, π Kensler's hashed permutation of [0, G) ("Correlated
  Multi-Jittered Sampling", 2013; cycle-walking for any G), its key and the rotation c hashed from
  (seed, volume, g, b, j, d), and J the 24 bits independent sampling would have used (hashed from
  the candidate id and k). Nothing is stored.

Why each repetition stays exactly a Poisson process: for a fixed repetition, each stratum index
π(i) (numpy: π uniform over permutations) or (π(i) + c) mod G (GLSL: c uniform by rejection) is
uniform on [0, G) and independent of the jitter, so each uniform is exactly uniform (over (v, J)
the numerator v·2²⁴ + J runs through [0, G·2²⁴) once, G values for each x); the uniforms of
different blocks, ranks and dimensions of one repetition come from different keys and jitters, so
they are independent as in independent sampling, and the count uniform is independent of the
candidates' uniforms. A repetition's block counts are then Poisson(Λ_b), its candidates iid in
the block, and its particles the same Poisson process as before. Only the repetitions of one
group are dependent (negatively, where the pixel values are monotone in the stratified numbers).
Ranks beyond a repetition's own count are simply unused by it.

What it changes, and where: a pixel's value depends on the candidates near its ray. Stratifying
a block's count or a rank's cell choice over G repetitions only helps a pixel when a sizeable
part of the block (≳ 1/G of its Λ) lands on that pixel: particles large against their block
(large or constant radii, coarse images of fine meshes). With the default radius (half a
subpixel) a block's candidates spread over many pixels and the variance is that of independent
repetitions (bench/results/sampling.md).

The standard error: the repetitions of a group are correlated, so Welford's per-repetition
variance does not give the error of the mean; :func:`grouped_standard_error` takes it from the
spread of the means of the complete groups (the accumulate kernel keeps their Welford state).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from . import cells as cellmod
from .camera import window_of
from .errors import PBVRError
from .mesh import MeshError, ScalarField, VolumeMesh
from .transfer_function import MAX_OPACITY, TransferFunction

TEX_WIDTH = 4096  # every table is a TEX_WIDTH-wide 2-D texture, entry i at (i % W, i // W)
MAX_INDEX = 1 << 24  # float32 holds every integer below this exactly
BLOCK_TARGET = 256.0  # expected candidates per block and repetition
BLOCK_CELLS = 256  # at most this many cells per block (keeps each cell's probability within 2⁻²³)
ID_BITS = 28  # candidate id bits; the volume index takes the 4 above them
MAX_VOLUMES = 15  # ids 0xF....... are the "no particle" marker
NO_ID = 0xFFFFFFFF
# Linear non-tetrahedral cells stream as 8-node trilinear hexahedra: wedges and pyramids with
# repeated nodes (a wedge's triangles as quads with a repeated corner, a pyramid's apex four
# times). The field is then the cell's own linear interpolation of the physical point (the
# degenerate bilinear weights are the triangle's barycentric coordinates), sampling is uniform in
# ξ with |det J| thinning against the trilinear map's proven bound, so each is exact as a volume.
# The node orders come from the cell registry (``stream_kind``/``stream_nodes`` of cells.REGISTRY).
# Polyhedra and prisms arrive as tetrahedra (split when the mesh is read) and stream as such.
HEX_NODE_ORDER = {t: list(c.stream_nodes) for t, c in cellmod.CELL_TYPES.items() if c.stream_kind == "hex"}
STREAM_CELL_TYPES = tuple(t for t, c in cellmod.CELL_TYPES.items() if c.stream_kind == "tet") + tuple(HEX_NODE_ORDER)
# The default budget of a frame is a time bound, not a memory bound (nothing is stored): 2·10⁹
# expected candidates, about 10 minutes on the 2-core llvmpipe machine at the ~3.4 M candidates/s
# of bench/results/streaming.md (1M tets, 256²). Max Particles > 0 replaces it.
DEFAULT_CANDIDATE_BUDGET = 2_000_000_000
OPTICAL_DEPTH_CUT = 9.5  # e^-9.5 = 7.5e-5: the truncation bias is below 1e-4 of the brightest colour
INTERIOR_LEVELS = 3  # extinction levels τ_max, τ_max/4, τ_max/16 of the truncation
INTERIOR_GRID = 128  # at most this many voxels along the longest axis
# repetitions independent, or stratified over groups of G (see the module docstring)
SAMPLINGS = ("independent", "stratified")
DEFAULT_STRATA = 16  # G: repetitions per stratified group
MIN_GROUPS = 2  # complete groups for the group-based standard error (with fewer: the independent formula)
ERROR_POOL = 8  # pixels: the side of the blocks over which the stratification's variance ratio is pooled
MAX_STRATA = 256  # G's range (the setting's; the kernels' strat24n is exact for Ls²·G ≤ 2²⁰)


class StreamingUnsupported(PBVRError):
    """The volume cannot go through the streaming path (the caller falls back to stored particles)."""


def morton_order(points: np.ndarray) -> np.ndarray:
    """Indices sorting ``points`` (n, 3) along a 3-D Morton (Z-order) curve, 10 bits per axis."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-300) * 1023.0).astype(np.uint64)

    def spread(v):
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x09249249)

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def optical_depth(alpha: np.ndarray) -> np.ndarray:
    """a = −ln(1 − α) with α capped at 1 − ε (per unit_length; τ = a/unit_length)."""
    return -np.log1p(-np.minimum(np.asarray(alpha, dtype=np.float64), MAX_OPACITY))


def _min_alpha(tf: TransferFunction, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """min α(s) over s in [lo, hi]: 1 − max(1 − α), by the TF's exact range maximum."""
    flipped = TransferFunction(tf.color_x, tf.color_rgb, tf.opacity_x, 1.0 - tf.opacity_a,
                               unit_length=tf.unit_length)
    return 1.0 - flipped.max_alpha(lo, hi)


def supported(mesh: VolumeMesh) -> str | None:
    """None when every cell of the mesh can stream (the registry gives its cell a ``stream_kind``;
    polyhedra and prisms are tetrahedra by then), else the reason it cannot."""
    other = sorted(cellmod.CELL_TYPES[t].__name__ for t in mesh.cells if t not in STREAM_CELL_TYPES)
    if other and any(not cellmod.CELL_TYPES[t].linear for t in mesh.cells):
        return f"quadratic cells have no GPU sampler yet: {', '.join(other)}"
    if other:
        return f"cell types without a GPU sampler yet: {', '.join(other)}"
    if len(mesh.points) >= MAX_INDEX:
        return f"{len(mesh.points):,} nodes (the streaming tables index at most {MAX_INDEX - 1:,})"
    if mesh.n_cells >= MAX_INDEX:
        return f"{mesh.n_cells:,} cells (the streaming tables index at most {MAX_INDEX - 1:,})"
    return None


TF_BINS = 1024  # bins of the optical-depth bound table (row 2 of the TF texture)


MAX_GPU_CURVES = 3  # curves of a combined opacity the GPU sampler evaluates (TF rows 3, 4, 5)
MAX_GPU_FIELDS = 4  # opacity fields per node (one RGBA texel of t_onodes)


def opacity_field_of(mesh: VolumeMesh, field: ScalarField, tf: TransferFunction):
    """How the GPU sampler renders a TF whose opacity reads other fields (core/opacity.py): None for
    a plain TF; the opacity field (a ScalarField) for one curve ``a`` of one field (the tables are
    that field's, the colour pass reads a colour table); a list of the opacity fields for an
    expression of up to MAX_GPU_CURVES curves on up to MAX_GPU_FIELDS fields (the thinning
    evaluates the curves and the expression, compiled to GLSL, at each candidate). Anything else
    raises StreamingUnsupported (the stored path renders it)."""
    op = getattr(tf, "opacity", None)
    if op is None:
        return None
    ofs = op.fields_on(mesh)
    if any(f.association != "point" for f in ofs) or field.association != "point":
        raise StreamingUnsupported("an opacity field with cell data (or a colour field with cell data) is "
                                   "rendered on the stored path")
    if len(op.curves) == 1 and op.expression.root.op == "var":
        return ofs[0]
    if len(op.curves) > MAX_GPU_CURVES or len(ofs) > MAX_GPU_FIELDS:
        raise StreamingUnsupported(f"the opacity expression {op.expression.text!r} over {len(op.curves)} curves "
                                   f"is rendered on the stored path; the GPU sampler takes at most "
                                   f"{MAX_GPU_CURVES} curves")
    return ofs


def tf_bounds(tf: TransferFunction, bins: int = TF_BINS) -> np.ndarray:
    """(bins, 2) float32 lower and upper bounds of a(s) = −ln(1 − α(s)) over each bin of the
    normalised scalar, [i/bins, (i+1)/bins] widened by 1e-5 of a bin (so that a scalar rounded
    into the neighbouring bin is still inside), rounded outwards. The kernels accept a candidate
    when u·A_c is below the lower bound and reject it when it is at or above the upper one, and
    evaluate the TF only in between: the same decisions as evaluating a(s) every time."""
    lo, hi = tf.scalar_range
    span = hi - lo if hi > lo else 1.0
    e = np.arange(bins + 1) / bins
    widen = 1e-5 / bins
    l = lo + (e[:-1] - widen) * span
    h = lo + (e[1:] + widen) * span
    amin = np.minimum(tf.alpha(l), tf.alpha(h))
    amax = np.maximum(tf.alpha(l), tf.alpha(h))
    for xk, ak in zip(tf.opacity_x, tf.opacity_a):  # extremes of a piecewise-linear α: ends or knots
        inside = (xk > l) & (xk < h)
        amin = np.where(inside, np.minimum(amin, ak), amin)
        amax = np.where(inside, np.maximum(amax, ak), amax)
    out = np.empty((bins, 2), dtype=np.float32)
    out[:, 0] = np.nextafter(optical_depth(amin).astype(np.float32), np.float32(-np.inf))
    out[:, 1] = np.nextafter(optical_depth(amax).astype(np.float32), np.float32(np.inf))
    out[:, 0] = np.maximum(out[:, 0], 0.0)
    return out


def tf_table(tf: TransferFunction) -> np.ndarray:
    """(3, n, 4) float32 table for the kernels: row 0 opacity knots (s', α, 1 − α, 0), row 1
    colour knots (s', r, g, b), s' normalised to the TF range (shorter rows repeat their last
    knot); row 2 the bounds of a(s) per bin (:func:`tf_bounds`, TF_BINS of them)."""
    lo, hi = tf.scalar_range
    span = hi - lo if hi > lo else 1.0
    n = max(len(tf.opacity_x), len(tf.color_x), TF_BINS)
    table = np.zeros((3, n, 4), dtype=np.float64)
    ko, kc = len(tf.opacity_x), len(tf.color_x)
    idx_o = np.minimum(np.arange(n), ko - 1)
    idx_c = np.minimum(np.arange(n), kc - 1)
    table[0, :, 0] = (tf.opacity_x[idx_o] - lo) / span
    table[0, :, 1] = tf.opacity_a[idx_o]
    table[0, :, 2] = 1.0 - tf.opacity_a[idx_o]  # in float64: exact near α = 1, where α would round
    table[1, :, 0] = (tf.color_x[idx_c] - lo) / span
    table[1, :, 1:] = tf.color_rgb[idx_c]
    table = table.astype(np.float32)
    table[2, :TF_BINS, :2] = tf_bounds(tf)
    return table


@dataclass
class StreamGeometry:
    """The part of the tables that only the mesh decides (per time step and kind of cell): the
    non-degenerate cells sorted along a Morton curve of their centroids, the nodes renumbered in
    order of first use by them (so the node fetches of neighbouring candidates hit neighbouring
    texels), volumes and, for trilinear cells, the Jacobian bounds."""

    kind: str
    xyz: np.ndarray  # (n_nodes, 3) float32, relative to the centre, renumbered
    node_order: np.ndarray  # (n_nodes,) original node id of each renumbered node
    cell_nodes: np.ndarray  # (n_cells, 4 or 8) float32 renumbered node ids
    cell_ids: np.ndarray  # (n_cells,) index of each cell in the file (cell data)
    volume: np.ndarray  # (n_cells,) float64
    jacobian: np.ndarray | None  # (n_cells,) hex: H_c ≥ max |det J| over ξ in [0, 1]³
    n_cells_total: int
    n_degenerate: int
    n_inverted: int

    @classmethod
    def build(cls, mesh: VolumeMesh, center: np.ndarray | None = None, kind: str = "tet") -> "StreamGeometry":
        center = mesh.center if center is None else np.asarray(center, dtype=np.float64)
        pts = mesh.points - center
        jac = None
        types = [t for t, c in cellmod.CELL_TYPES.items() if c.stream_kind == kind and t in mesh.cells]
        width = 4 if kind == "tet" else 8
        # each type classified by its own class (the registry's one rule, as the sampler does)
        cl = [cellmod.CELL_TYPES[t].classify(pts[mesh.cells[t]]) for t in types]
        conn = np.concatenate([mesh.cells[t][:, list(cellmod.CELL_TYPES[t].stream_nodes)] for t in types]) \
            if types else np.zeros((0, width), np.int64)
        ids = np.concatenate([mesh.cell_ids[t] for t in types]) if types else np.zeros(0, np.int64)
        vol = np.concatenate([c.volume for c in cl]) if cl else np.zeros(0)
        degenerate = np.concatenate([c.degenerate for c in cl]) if cl else np.zeros(0, bool)
        inverted = np.concatenate([c.inverted for c in cl]) if cl else np.zeros(0, bool)
        xyz = pts[conn]
        if kind != "tet":
            hexc = cellmod.CELL_TYPES[cellmod.VTK_HEXAHEDRON]
            jac = hexc.jacobian_bound(xyz) if len(xyz) else np.zeros(0)
        idx = np.nonzero(~degenerate)[0]
        order = idx[morton_order(xyz[idx].mean(axis=1))] if len(idx) else idx
        sorted_conn = conn[order]
        used, first_use = np.unique(sorted_conn.ravel(), return_index=True)
        node_order = used[np.argsort(first_use, kind="stable")]
        renumber = np.empty(len(pts), dtype=np.int64)
        renumber[node_order] = np.arange(len(node_order))
        return cls(kind=kind, xyz=pts[node_order].astype(np.float32), node_order=node_order,
                   cell_nodes=renumber[sorted_conn].astype(np.float32), cell_ids=np.asarray(ids)[order],
                   volume=vol[order], jacobian=None if jac is None else jac[order], n_cells_total=len(conn),
                   n_degenerate=int(degenerate.sum()), n_inverted=int(inverted.sum()))


@dataclass
class StreamVolume:
    """The static GPU tables of one tetrahedral volume (see the module docstring)."""

    nodes: np.ndarray  # (n_nodes, 4) float32
    cell_nodes: np.ndarray  # (n_cells, 4) float32 node indices
    cell_od: np.ndarray  # (n_cells,) float64 A_c
    cell_od_mean: np.ndarray  # (n_cells,) float64 mean of a(s) over the cell (5-point rule)
    cell_od_min: np.ndarray  # (n_cells,) float64 least a(s) over the cell
    cell_volume: np.ndarray  # (n_cells,) float64
    cell_values: np.ndarray | None  # (n_cells,) float32 normalised scalar for cell data
    tf: TransferFunction
    tf_knots: np.ndarray  # (2, n, 4) float32
    n_cells_total: int = 0
    n_degenerate: int = 0
    n_inverted: int = 0
    kind: str = "tet"  # "tet" (affine, 4 nodes) or "hex" (trilinear, 8 nodes, |det J| thinning)
    cell_jacobian: np.ndarray | None = None  # (n_cells,) hex: H_c ≥ max |det J| over ξ in [0, 1]³
    _interior: tuple | None = None  # (levels τ_L, (n_cells, levels) distance bounds d_L), see interior_depths
    gpu_tables: dict | None = None  # GPU textures of the tables above, set by the first renderer (ensemble.py)
    color_nodes: np.ndarray | None = None  # (n_nodes,) float32 colour field s' when opacity reads another field
    # a combined opacity over several fields' curves: (n_nodes, 4) float32 opacity fields' s', the
    # GLSL of the expression and of the curves' lookups, the curve count, and the rows' knot count
    opacity_nodes: np.ndarray | None = None
    opacity_glsl: tuple | None = None
    knot_count: int = 0

    @classmethod
    def build_all(cls, mesh: VolumeMesh, field: ScalarField, tf: TransferFunction,
                  center: np.ndarray | None = None, geometries: dict | None = None) -> list["StreamVolume"]:
        """One table set per kind of cell the mesh has (tetrahedra, trilinear cells).

        ``geometries`` (kind -> :class:`StreamGeometry`) is a cache the caller keeps per mesh: a
        new TF or field then costs only the per-cell and per-node values, not the sort."""
        why = supported(mesh)
        if why:
            raise StreamingUnsupported(why)
        ofield = opacity_field_of(mesh, field, tf)
        kinds = [k for k in ("tet", "hex")
                 if any(c.stream_kind == k and t in mesh.cells for t, c in cellmod.CELL_TYPES.items())]
        geometries = {} if geometries is None else geometries
        out = []
        for k in kinds:
            if k not in geometries:
                geometries[k] = StreamGeometry.build(mesh, center, k)
            out.append(cls.from_geometry(geometries[k], field, tf, ofield))
        return out

    @classmethod
    def build(cls, mesh: VolumeMesh, field: ScalarField, tf: TransferFunction,
              center: np.ndarray | None = None, kind: str = "tet") -> "StreamVolume":
        why = supported(mesh)
        if why:
            raise StreamingUnsupported(why)
        ofield = opacity_field_of(mesh, field, tf)
        return cls.from_geometry(StreamGeometry.build(mesh, center, kind), field, tf, ofield)

    @classmethod
    def from_geometry(cls, g: "StreamGeometry", field: ScalarField, tf: TransferFunction,
                      opacity_field: ScalarField | None = None) -> "StreamVolume":
        """The TF- and field-dependent tables on a geometry: normalised nodal scalars, per cell the
        largest, least and mean optical depth per unit length (0 where the cell draws nothing).

        With ``opacity_field`` (a TF whose opacity is one curve of another field, core/opacity.py,
        see :func:`opacity_field_of`) the tables are that curve's on that field (nodes' s', A_c,
        rows 0 and 2 of the TF texture: the thinning is unchanged) and ``color_nodes`` holds the
        colour field, normalised to the colour range with row 1's knots, for the colour pass."""
        if isinstance(opacity_field, list):
            return cls._combined(g, field, tf, opacity_field)
        if opacity_field is not None:
            curve = tf.opacity.curves[0]
            otf = TransferFunction(curve.x[[0, -1]], np.zeros((2, 3)), curve.x, curve.a, unit_length=tf.unit_length)
            vol = cls.from_geometry(g, opacity_field, otf)
            clo, chi = tf.scalar_range
            cspan = chi - clo if chi > clo else 1.0
            cv = np.asarray(field.values, dtype=np.float64)[g.node_order]
            with np.errstate(invalid="ignore"):
                vol.color_nodes = np.where(np.isfinite(cv), (cv - clo) / cspan, 0.0).astype(np.float32)
            kc = len(tf.color_x)
            n = max(vol.tf_knots.shape[1], kc)
            table = np.zeros((3, n, 4), dtype=np.float32)
            table[:, :vol.tf_knots.shape[1]] = vol.tf_knots
            table[0, vol.tf_knots.shape[1]:] = vol.tf_knots[0, -1]
            idx = np.minimum(np.arange(n), kc - 1)
            table[1, :, 0] = ((tf.color_x[idx] - clo) / cspan).astype(np.float32)
            table[1, :, 1:] = tf.color_rgb[idx].astype(np.float32)
            vol.tf_knots = table
            # the knot counts of rows 0 and 1, and the unit length (nothing else reads vol.tf)
            vol.tf = TransferFunction(tf.color_x, tf.color_rgb, curve.x, curve.a, unit_length=tf.unit_length)
            return vol
        lo, hi = tf.scalar_range
        span = hi - lo if hi > lo else 1.0
        conn = g.node_order[g.cell_nodes.astype(np.int64)]  # original node ids
        point = field.association == "point"
        if point:
            vals = field.values[conn]
            finite = np.all(np.isfinite(vals), axis=1)
            vmin, vmax = vals.min(axis=1), vals.max(axis=1)
            cvals = None
        else:
            cvals = np.asarray(field.values, dtype=np.float64)[g.cell_ids]
            finite = np.isfinite(cvals)
            vmin = vmax = cvals
        with np.errstate(invalid="ignore"):
            od = optical_depth(tf.max_alpha(np.where(finite, vmin, lo), np.where(finite, vmax, lo)))
            od_min = optical_depth(_min_alpha(tf, np.where(finite, vmin, lo), np.where(finite, vmax, lo)))
            if point:  # E[particles]: vertices and centroid, as ParticleSampler.expected_per_repetition
                v = np.where(finite[:, None], vals, lo)
                od_mean = 0.2 * optical_depth(tf.alpha(v)).mean(axis=1) + 0.8 * optical_depth(tf.alpha(v.mean(axis=1)))
            else:
                od_mean = optical_depth(tf.alpha(np.where(finite, cvals, lo)))
        inactive = ~finite | ~(od > 0)
        od[inactive] = od_mean[inactive] = od_min[inactive] = 0.0
        node_s = np.zeros(len(g.node_order))
        if point:
            fv = field.values[g.node_order]
            with np.errstate(invalid="ignore"):
                node_s = np.where(np.isfinite(fv), (fv - lo) / span, 0.0)
        nodes = np.empty((len(g.node_order), 4), dtype=np.float32)
        nodes[:, :3] = g.xyz
        nodes[:, 3] = node_s
        return cls(
            nodes=nodes, cell_nodes=g.cell_nodes, cell_od=od, cell_od_mean=od_mean, cell_od_min=od_min,
            cell_volume=g.volume,
            cell_values=None if point else np.where(finite, (cvals - lo) / span, 0.0).astype(np.float32),
            tf=tf, tf_knots=tf_table(tf), n_cells_total=g.n_cells_total, n_degenerate=g.n_degenerate,
            n_inverted=g.n_inverted, kind=g.kind, cell_jacobian=g.jacobian,
        )

    @property
    def n_cells(self) -> int:
        return len(self.cell_od)

    @classmethod
    def _combined(cls, g: "StreamGeometry", field: ScalarField, tf: TransferFunction, ofields) -> "StreamVolume":
        """Tables of a combined opacity over several fields' curves (core/opacity.py): nodes' s' is the
        colour field (colour and normals as for one field), ``opacity_nodes`` the opacity fields'
        s' (field i on the span of its curves' knots), TF rows 3 + j curve j's knots on that span;
        A_c, the least and the mean optical depth from the combined opacity and its proven bounds."""
        op = tf.opacity
        vol = cls.from_geometry(g, field, tf)  # nodes (colour s'), colour row, geometry
        conn = g.node_order[g.cell_nodes.astype(np.int64)]
        vals = np.stack([f.values[conn] for f in ofields], axis=-1)  # (n_cells, k, m)
        finite = np.all(np.isfinite(vals), axis=(1, 2)) & (vol.cell_od_mean >= 0)
        cf = np.asarray(field.values, dtype=np.float64)[conn]
        finite &= np.all(np.isfinite(cf), axis=1)
        v = np.where(finite[:, None, None], vals, 0.0)
        with np.errstate(invalid="ignore"):
            od = optical_depth(op.max_alpha(v.min(axis=1), v.max(axis=1)))
            od_min = optical_depth(op.min_alpha(v.min(axis=1), v.max(axis=1)))
            od_mean = (0.2 * optical_depth(op.alpha(v)).mean(axis=1) + 0.8 * optical_depth(op.alpha(v.mean(axis=1))))
        inactive = ~finite | ~(od > 0)
        od[inactive] = od_mean[inactive] = od_min[inactive] = 0.0
        vol.cell_od, vol.cell_od_min, vol.cell_od_mean = od, od_min, od_mean
        spans = []
        onodes = np.zeros((len(g.node_order), 4), dtype=np.float32)
        for i, f in enumerate(ofields):
            k = op.knots_of_field(i)
            lo, hi = float(k[0]), float(k[-1])
            span = hi - lo if hi > lo else 1.0
            spans.append((lo, span))
            fv = f.values[g.node_order]
            with np.errstate(invalid="ignore"):
                onodes[:, i] = np.where(np.isfinite(fv), (fv - lo) / span, 0.0)
        vol.opacity_nodes = onodes
        n = max(vol.tf_knots.shape[1], *(len(c.x) for c in op.curves))
        table = np.zeros((3 + len(op.curves), n, 4), dtype=np.float32)
        table[:3, :vol.tf_knots.shape[1]] = vol.tf_knots
        table[:3, vol.tf_knots.shape[1]:] = vol.tf_knots[:, -1:]
        for j, (c, fi) in enumerate(zip(op.curves, op.field_of)):
            lo, span = spans[fi]
            idx = np.minimum(np.arange(n), len(c.x) - 1)
            table[3 + j, :, 0] = (c.x[idx] - lo) / span
            table[3 + j, :, 1] = c.a[idx]
            table[3 + j, :, 2] = 1.0 - c.a[idx]
        vol.tf_knots = table
        vol.knot_count = max(vol.n_knots, *(len(c.x) for c in op.curves))
        names = {c.name: f"al[{j}]" for j, c in enumerate(op.curves)}
        comps = "xyzw"
        vol.opacity_glsl = (op.expression.to_glsl(names), " ".join(
            f"al[{j}] = tf_lookup({3 + j}, o.{comps[fi]}).y;" for j, fi in enumerate(op.field_of)), len(op.curves))
        return vol

    @property
    def n_knots(self) -> int:
        """Knots in the TF texture's rows (the longest of the opacity, colour and curve lists)."""
        if self.knot_count:
            return self.knot_count
        return max(len(self.tf.opacity_x), len(self.tf.color_x))

    def resident_bytes(self) -> int:
        """GPU bytes of the static tables (the view tables add ``ViewTables.resident_bytes``)."""
        n = self.nodes.nbytes + self.cell_nodes.nbytes + (0 if self.cell_values is None else self.cell_values.nbytes)
        return int(n + self.tf_knots.nbytes)


@dataclass
class ViewTables:
    """Per-camera tables of one volume (see the module docstring)."""

    slots: np.ndarray  # (n_visible, 4) float32: cell index, cumulative fraction in block, r_c (view units), A_c
    groups: np.ndarray  # (n_groups + 1,) first block of each work group's run of blocks (≈ block_target candidates)
    guide: np.ndarray  # (n_visible,) float32: per block, the first local slot of each of its n_b bins
    blocks: np.ndarray  # (n_blocks, 4) float32: first slot, slot count, Λ_b, 0
    block_lambda: np.ndarray  # (n_blocks,) float64 Λ_b (expected candidates per repetition)
    expected_particles: float  # E[particles per repetition] (kept candidates)
    radius_scale: float  # k (view radius per unit view depth) or the constant view radius
    constant_radius: bool
    n_culled: int  # outside the frustum
    unit_length: float
    n_truncated: int = 0  # behind optical depth > the cut (see interior_depths)
    n_clipped: int = 0  # every node beyond one clip plane
    _poisson: "PoissonTables | None" = None  # built on the first stratified offsets

    @property
    def expected_candidates(self) -> float:
        """E[candidates per repetition] = Σ λ_c over the visible cells."""
        return float(self.block_lambda.sum())

    @property
    def n_blocks(self) -> int:
        return len(self.block_lambda)

    @property
    def n_groups(self) -> int:
        return len(self.groups) - 1

    def resident_bytes(self) -> int:
        return int(self.slots.nbytes + self.guide.nbytes + self.blocks.nbytes + 4 * len(self.groups))

    def offsets(self, seed: int, first: int, count: int, volume_index: int = 0,
                sampling: str = "independent", strata: int = DEFAULT_STRATA) -> np.ndarray:
        """(count, n_blocks + 1) int64 prefix sums of the Poisson candidate counts of repetitions
        [first, first + count): repetition k's counts come from its own stream, seeded by
        (seed, k, volume_index), so any range of repetitions gives the same numbers.

        ``sampling="stratified"``: each block's count is Poisson(Λ_b) by the inverse CDF of a
        uniform stratified over the repetitions of each group of ``strata`` (a Latin hypercube,
        :func:`stratified_uniforms`) plus an independent small remainder (:class:`PoissonTables`);
        the streams are keyed by (seed, group or repetition, volume_index), so again any range of
        repetitions gives the same numbers."""
        out = np.zeros((count, self.n_blocks + 1), dtype=np.int64)
        if sampling == "stratified" and self.n_blocks:
            if self._poisson is None:
                self._poisson = PoissonTables.build(self.block_lambda)
            pt = self._poisson
            u = stratified_uniforms(seed, first, count, self.n_blocks, strata, (int(volume_index), 0x5E7))
            n = pt.quantile(u)
            for i in range(count):  # the remainders: independent per repetition
                rng = np.random.default_rng(np.random.SeedSequence(
                    entropy=int(seed) & 0xFFFFFFFF, spawn_key=(int(first + i), int(volume_index), 0x5E7, 3)))
                n[i] += rng.poisson(pt.remainder)
            np.cumsum(n, axis=1, out=out[:, 1:])
        elif sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, not {sampling!r}")
        for i in range(count if sampling == "independent" else 0):
            rng = np.random.default_rng(np.random.SeedSequence(
                entropy=int(seed) & 0xFFFFFFFF, spawn_key=(int(first + i), int(volume_index), 0x5E7)))
            np.cumsum(rng.poisson(self.block_lambda), out=out[i, 1:])
        if out[:, -1].max(initial=0) >= min(MAX_INDEX, 1 << ID_BITS):
            raise StreamingUnsupported(
                f"{int(out[:, -1].max()):,} candidates in one repetition (the streaming ids hold at most "
                f"{min(MAX_INDEX, 1 << ID_BITS) - 1:,}): raise the particle radius or lower the opacity")
        return out


# -- stratified repetitions --------------------------------------------------------
_TAIL_SD, _TAIL_ADD = 10.0, 20.0  # Poisson tables span λ ± (10√λ + 20): tails below 1e-20 are cut


def _stirling_rest(k: np.ndarray) -> np.ndarray:
    """ln k! − (k ln k − k) for k ≥ 1 (float64): a table below 32, else ½ln(2πk) and Stirling's
    series to 1/k⁹ (the next term is below 1e-18 there)."""
    k = np.asarray(k, dtype=np.float64)
    small = np.array([math.lgamma(i + 1.0) - (i * math.log(i) - i) if i else 0.0 for i in range(32)])
    n = np.maximum(k, 32.0)
    r = 1.0 / (n * n)
    big = 0.5 * np.log(2.0 * math.pi * n) + (1.0 / 12.0 - r * (1.0 / 360.0 - r * (1.0 / 1260.0 - r * (
        1.0 / 1680.0 - r / 1188.0)))) / n
    return np.where(k < 32, small[np.clip(k, 0, 31).astype(np.int64)], big)


POISSON_GRID = 32  # tabulated means λ₀ = 2^(j/32): a block's Λ is λ₀ plus a remainder below 2.2% of Λ
POISSON_MIN = 1e-3  # below this a block's count is all remainder (no table)


def _poisson_cdf(lam: float) -> tuple[int, np.ndarray]:
    """(kmin, F(k) for k in [kmin, kmax]) of Poisson(lam), float64, over lam ± (10√lam + 20)
    (the tails cut hold less than 1e-20)."""
    sd = math.sqrt(lam)
    kmin = max(int(math.floor(lam - _TAIL_SD * sd - _TAIL_ADD)), 0)
    k = np.arange(kmin, int(math.ceil(lam + _TAIL_SD * sd + _TAIL_ADD)) + 1, dtype=np.float64)
    kk = np.maximum(k, 1.0)
    # ln p(k) = k ln λ − λ − ln k! = k·ln(λ/k) + (k − λ) − (ln k! − k ln k + k): the large terms
    # cancel before rounding (p to ~1e-14 relative for λ up to 10⁷)
    lp = np.where(k > 0, k * np.log(lam / kk) + (k - lam) - _stirling_rest(kk), -lam)
    return kmin, np.cumsum(np.exp(lp))


@dataclass
class PoissonTables:
    """The stratified count of block b is N_b = Q_λ₀(u) + R_b: Q_λ₀ the inverse CDF of Poisson(λ₀)
    at the stratified uniform u (the least k with F(k) > u, so P(Q = k) = F(k) − F(k − 1)), λ₀ =
    2^(j/32) the largest such mean ≤ Λ_b (0 below 1e-3), and R_b ~ Poisson(Λ_b − λ₀) drawn
    independently per repetition. The sum of independent Poisson counts is Poisson(Λ_b): exact,
    with a few tables shared by all blocks (their Λ_b are all about ``block_target``) instead of
    one per block, and at least 97.8% of the mean (and of the variance) stratified. The tables span
    λ₀ ± (10√λ₀ + 20); the cut tails hold less than 1e-20 (a u beyond the last F gives the last k)."""

    kmin: np.ndarray  # (n_blocks,) int64: the first k of the block's table
    start: np.ndarray  # (n_blocks,) int64: where the block's table starts in cdf
    stop: np.ndarray  # (n_blocks,) int64: one past its end (start = stop: no table, Q = 0)
    cdf: np.ndarray  # the distinct tables, concatenated, float64
    remainder: np.ndarray  # (n_blocks,) Λ_b − λ₀ ≥ 0

    @classmethod
    def build(cls, lam: np.ndarray) -> "PoissonTables":
        lam = np.asarray(lam, dtype=np.float64)
        with np.errstate(divide="ignore"):
            j = np.where(lam >= POISSON_MIN, np.floor(POISSON_GRID * np.log2(np.maximum(lam, POISSON_MIN))), -(1 << 30))
        lam0 = np.where(j > -(1 << 30), np.exp2(j / POISSON_GRID), 0.0)
        over = lam0 > lam  # log2 rounding: step down one grid value
        j = np.where(over, j - 1, j)
        lam0 = np.where(over, np.exp2(j / POISSON_GRID), lam0)
        kmin = np.zeros(len(lam), dtype=np.int64)
        start = np.zeros(len(lam), dtype=np.int64)
        stop = np.zeros(len(lam), dtype=np.int64)
        pieces, at = [], 0
        for jv in np.unique(j[lam0 > 0]):  # a few distinct means per view
            k0, f = _poisson_cdf(float(np.exp2(jv / POISSON_GRID)))
            sel = j == jv
            kmin[sel], start[sel], stop[sel] = k0, at, at + len(f)
            pieces.append(f)
            at += len(f)
        cdf = np.concatenate(pieces) if pieces else np.zeros(1)
        return cls(kmin, start, stop, cdf, np.maximum(lam - lam0, 0.0))

    def quantile(self, u: np.ndarray) -> np.ndarray:
        """(reps, n_blocks) Q_λ₀(u) for (reps, n_blocks) uniforms (the least k with F(k) > u), by a
        binary search of each distinct table for the blocks that share it."""
        u = np.asarray(u, dtype=np.float64)
        out = np.zeros(u.shape, dtype=np.int64)
        for s0 in np.unique(self.start[self.stop > self.start]):
            sel = np.nonzero((self.start == s0) & (self.stop > self.start))[0]
            f = self.cdf[s0:self.stop[sel[0]]]
            k = np.searchsorted(f, u[:, sel], side="right")  # #{F ≤ u}
            out[:, sel] = self.kmin[sel] + np.minimum(k, len(f) - 1)
        return out


def stratified_uniforms(seed: int, first: int, count: int, n: int, strata: int, stream: tuple) -> np.ndarray:
    """(count, n) uniforms for repetitions [first, first + count), each column a Latin hypercube
    over the repetitions of each group of G = ``strata``: repetition k = g·G + i takes
    u = (π(i) + v_k)/G with π a uniformly random permutation of [0, G) per (group, column) and v_k
    uniform per (repetition, column). π(i) is uniform on [0, G), so u is exactly uniform, and the
    columns of one repetition are independent: each repetition is marginally what independent
    sampling draws. ``stream`` keys the random streams (with the seed and the group or the
    repetition), so any range of repetitions gives the same numbers."""
    G = int(strata)
    out = np.empty((count, n), dtype=np.float64)
    ks = np.arange(first, first + count)
    for g in np.unique(ks // G):  # at most count/G + 2 groups per call
        rng = np.random.default_rng(np.random.SeedSequence(int(seed) & 0xFFFFFFFF, spawn_key=(int(g),) + stream + (1,)))
        perm = np.argsort(rng.random((n, G)), axis=1)  # column i: repetition i's stratum, per column
        for k in ks[ks // G == g]:
            rk = np.random.default_rng(np.random.SeedSequence(int(seed) & 0xFFFFFFFF, spawn_key=(int(k),) + stream + (2,)))
            out[k - first] = (perm[:, int(k - g * G)] + rk.random(n)) / G
    return out


def group_counts(first: int, n: int, strata: int) -> tuple[int, int]:
    """(complete groups, repetitions outside them) of repetitions [first, first + n) in groups of G."""
    G = max(int(strata), 1)
    nc = max((first + n) // G - (first + G - 1) // G, 0)
    return nc, n - nc * G


def grouped_standard_error(m2: np.ndarray, gm2: np.ndarray, n: int, complete: int, strata: int,
                           pool: int = ERROR_POOL) -> np.ndarray:
    """The standard error of the mean of n stratified repetitions per pixel and channel (``m2``,
    ``gm2``: (h, w, ...) images; float64 in, float32 out).

    Repetitions of one group are correlated, groups are independent. The mean of all n is
    (Σ_g G·ȳ_g + Σ_rest x)/n over the ``complete`` groups and the r = n − G·complete others, so

        v_G = Var(mean) ≈ (G²·complete·s_G² + r·s²)/n²,  s_G² = gm2/(complete − 1),  s² = m2/(n − 1)

    with gm2 the Welford M2 of the group means and m2 that of the repetitions. s² is the
    per-repetition variance (correlation between repetitions only inflates it: E[m2/(n − 1)] =
    (σ² − Var(mean))·n/(n − 1) ≥ σ² when Var(mean) ≤ σ²/n), and the r repetitions outside complete
    groups are counted as if independent (conservative where stratification helps).

    Per pixel v_G has only complete − 1 degrees of freedom (two groups: one), too few to put ±2 SE
    around a pixel (Student's t: 70% for one, 91% for seven). So the stratification's gain, the
    ratio φ = v_G / v_1 to the independent formula v_1 = s²/n, is pooled over ``pool`` × ``pool``
    pixel blocks, per channel: φ_B = Σ_B v_G / Σ_B v_1, and the estimate is v_1·φ_B, with the
    pixel's own v_1 (n − 1 degrees of freedom) and the block's gain (about pool²·(complete − 1)).
    It is unbiased where the gain is constant over a block, and mixes the gains of a block where
    it is not (tested for coverage in tests/test_stratified.py and tests/test_ipbr.py). With fewer
    than MIN_GROUPS complete groups there is no between-group estimate: v_1 (conservative)."""
    m2 = np.maximum(np.asarray(m2, dtype=np.float64), 0.0)
    v1 = m2 / ((n - 1) * n)
    if complete < MIN_GROUPS:
        return np.sqrt(v1).astype(np.float32)
    G = int(strata)
    r = n - G * complete
    vg = G * G * complete * np.maximum(np.asarray(gm2, dtype=np.float64), 0.0) / (complete - 1)
    if r > 0:
        vg = vg + r * m2 / (n - 1)
    vg /= n * n
    s1, sg = _block_sums(v1, pool), _block_sums(vg, pool)
    phi = np.divide(sg, s1, out=np.ones_like(s1), where=s1 > 0)
    return np.sqrt(v1 * phi).astype(np.float32)


def _block_sums(x: np.ndarray, p: int) -> np.ndarray:
    """x's sums over p × p blocks of its first two axes (the last blocks cut by the edges), each
    sum put back at every element of its block."""
    h, w = x.shape[:2]
    nh, nw = -(-h // p), -(-w // p)
    pad = np.zeros((nh * p, nw * p) + x.shape[2:])
    pad[:h, :w] = x
    sums = pad.reshape((nh, p, nw, p) + x.shape[2:]).sum(axis=(1, 3))
    return np.repeat(np.repeat(sums, p, axis=0), p, axis=1)[:h, :w]


# the faces of a cell by its local nodes: a tetrahedron's triangles; a trilinear hexahedron's
# quads in VTK's order (wedges and pyramids stream as hexahedra with repeated nodes: their
# triangles are quads with a repeated corner, their collapsed faces edges or points)
TET_FACES = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
HEX_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def _boundary_faces(conn: np.ndarray) -> np.ndarray:
    """(m, k) sorted node ids of the faces of the cells ``conn`` (tetrahedra: k = 3; trilinear
    hexahedra, 8 nodes: k = 4) that no other of them shares. Faces are matched by their node sets,
    so a face is taken as shared only where two cells have the same nodes there; any other face is
    boundary, which can only make the distance bounds smaller (safe)."""
    table = HEX_FACES if conn.shape[1] == 8 else TET_FACES
    faces = np.concatenate([conn[:, list(f)] for f in table])
    faces.sort(axis=1)
    order = np.lexsort(faces.T[::-1])
    f = faces[order]
    same = np.all(f[1:] == f[:-1], axis=1)
    single = np.ones(len(f), dtype=bool)
    single[1:] &= ~same
    single[:-1] &= ~same
    return f[single]


def interior_depths(vol: "StreamVolume", levels: int = INTERIOR_LEVELS, grid: int = INTERIOR_GRID):
    """(τ_L per level, (n_cells, levels) lower bounds of the distance from each cell to the boundary
    of R_L), cached on the volume; see the module docstring. Cells outside R_L get 0."""
    if vol._interior is not None:
        return vol._interior
    ul = vol.tf.unit_length
    n = vol.n_cells
    a_max = float(vol.cell_od_min.max(initial=0.0))
    taus = np.array([a_max / ul / 4.0 ** i for i in range(levels)])
    d = np.zeros((n, levels), dtype=np.float32)
    if n == 0 or a_max <= 0:
        vol._interior = (taus, d)
        return vol._interior
    xyz = vol.nodes[:, :3].astype(np.float64)
    conn = vol.cell_nodes.astype(np.int64)
    lo = xyz.min(axis=0)
    ext = float(np.ptp(xyz, axis=0).max()) or 1.0
    cmin = xyz[conn].min(axis=1)
    cmax = xyz[conn].max(axis=1)
    for li, tau in enumerate(taus):
        inside = vol.cell_od_min / ul >= tau
        # no point of the mesh is farther than ext/2 from R_L's boundary: then nothing can be cut
        if not inside.any() or tau * 0.5 * ext <= OPTICAL_DEPTH_CUT:
            continue
        faces = _boundary_faces(conn[inside])
        fx = xyz[faces]
        fmin, fmax = fx.min(axis=1), fx.max(axis=1)
        # voxels of about a third of the largest boundary face (a face's box touches ≤ 4 per
        # axis), no finer than `grid` along the longest axis
        h = max(float(np.max(fmax - fmin)) / 3.0 if len(faces) else 0.0, ext / grid) * (1.0 + 1e-9)
        dims = np.floor((xyz.max(axis=0) - lo) / h).astype(np.int64) + 2
        reached = np.zeros(dims, dtype=bool)
        i0 = np.floor((fmin - lo) / h).astype(np.int64)
        i1 = np.floor((fmax - lo) / h).astype(np.int64)
        span = int((i1 - i0).max(initial=0)) + 1
        for o in itertools.product(range(span), repeat=3):  # every voxel a face's box touches
            ii = i0 + np.array(o)
            ok = np.all(ii <= i1, axis=1)
            reached[ii[ok, 0], ii[ok, 1], ii[ok, 2]] = True
        steps = np.where(reached, 0, np.iinfo(np.int16).max).astype(np.int16)
        # numbered up to twice the depth the cut needs (room for the particle radius, taken per camera)
        k_need = int(math.ceil(2.0 * OPTICAL_DEPTH_CUT / (tau * h))) + 4
        for k in range(1, min(k_need, int(np.max(dims))) + 1):
            grown = reached.copy()
            for ax in range(3):  # separable: the 26-neighbourhood (a Chebyshev ball of radius 1)
                g = grown.copy()
                sl_a = [slice(None)] * 3
                sl_b = [slice(None)] * 3
                sl_a[ax], sl_b[ax] = slice(1, None), slice(None, -1)
                g[tuple(sl_a)] |= grown[tuple(sl_b)]
                g[tuple(sl_b)] |= grown[tuple(sl_a)]
                grown = g
            new = grown & ~reached
            if not new.any():
                break
            steps[new] = k
            reached = grown
        # the least step over the voxels a cell's box touches (cells spanning more than 4 voxels
        # per axis take no bound)
        j0 = np.floor((cmin[inside] - lo) / h).astype(np.int64)
        j1 = np.floor((cmax[inside] - lo) / h).astype(np.int64)
        small = np.all(j1 - j0 <= 3, axis=1)
        kmin = np.full(len(j0), np.iinfo(np.int16).max, dtype=np.int64)
        cspan = int(np.where(small[:, None], j1 - j0, 0).max(initial=0)) + 1
        for o in itertools.product(range(cspan), repeat=3):
            jj = np.minimum(j0 + np.array(o), j1)
            kmin = np.minimum(kmin, steps[jj[:, 0], jj[:, 1], jj[:, 2]])
        kmin = np.where(kmin >= np.iinfo(np.int16).max, 0, kmin)  # unreached: no bound taken
        di = np.where(small, np.maximum(kmin - 1, 0) * h, 0.0)
        d[np.nonzero(inside)[0], li] = di
    vol._interior = (taus, d)
    return vol._interior


def frustum_distances(pv: np.ndarray, half_extent: tuple[float, float], ortho: bool, lens=None) -> np.ndarray:
    """(n, 5) signed distances of view-space points outside the 4 side planes and behind the eye
    plane (positive = outside). ``half_extent``: (hx, hy) or the window (hx, hy, cx, cy) of
    :attr:`.camera.Camera.window` (a shifted, off-axis frustum).

    ``lens`` (a :class:`.camera.Lens`, depth of field): planes that hold every lens point's frustum.
    Through the lens point o (|o| ≤ A) the side x = x1·d becomes x = (x1 − o/F)·d + o, at most
    x1·d + A·|1 − d/F| ≤ (x1 + A/F)·d + A: that plane bounds them all (and likewise the others)."""
    hx, hy, cx, cy = window_of(half_extent)
    x, y, z = pv[:, 0], pv[:, 1], pv[:, 2]
    depth = -z
    if ortho:
        return np.stack([x - (cx + hx), (cx - hx) - x, y - (cy + hy), (cy - hy) - y, -depth], axis=1)
    a, g = (lens.radius, lens.radius / lens.focus) if lens is not None and lens.active else (0.0, 0.0)
    x1, x0, y1, y0 = cx + hx + g, cx - hx - g, cy + hy + g, cy - hy - g  # the side planes x = x1·depth + a, ...
    return np.stack([(x - x1 * depth - a) / math.sqrt(1.0 + x1 * x1), (x0 * depth - a - x) / math.sqrt(1.0 + x0 * x0),
                     (y - y1 * depth - a) / math.sqrt(1.0 + y1 * y1), (y0 * depth - a - y) / math.sqrt(1.0 + y0 * y0),
                     -depth], axis=1)


def view_tables(vol: StreamVolume, model_view: np.ndarray, half_extent: tuple[float, float], ortho: bool,
                width: int, radius: float = 0.0, z_floor: float | None = None,
                block_target: float = BLOCK_TARGET, block_cells: int = BLOCK_CELLS,
                optical_depth_cut: float = OPTICAL_DEPTH_CUT, clip=None, exclude=None, lens=None) -> ViewTables:
    """The sampling table of ``vol`` for one camera.

    ``model_view`` maps the volume's local coordinates (relative to its centre) to view space;
    ``width`` is the image width in subpixels (w·Ls); ``radius`` > 0 fixes every particle's radius,
    0 makes it half a subpixel at the far side of each cell (see the module docstring).
    ``optical_depth_cut`` > 0 drops the cells no ray reaches with transmittance above
    e^−cut (0: keep every visible cell).
    ``clip`` (a :class:`.clipping.ClipRegion` in the volume's local frame, relative to its centre):
    cells with every node beyond one of its planes get λ = 0 (the kernels reject every candidate
    outside the region by position anyway, so this only saves work), and the truncation measures
    the high-extinction region inside the clip region only: a point's distance to that region's
    boundary is at least the least of its distance to R_L's boundary and to each clip plane (the
    boundary of R_L ∩ C lies in ∂R_L ∪ the planes), taken at the cell's nearest node (the signed
    distance is linear).
    ``exclude`` (n_cells,) bool: cells drawn another way (I-PBR, core/ipbr.py) get λ = 0 and are
    not counted as culled.
    ``lens`` (a :class:`.camera.Lens`, depth of field): one table for every lens point. Each lens
    point lies in the eye's plane, so every view depth, and with it the radius rule, is the same
    through all of them; the culling keeps what any of their frusta sees (:func:`frustum_distances`)
    and the truncation measures from the nearest lens point (the distance to the eye less the
    aperture radius), so each repetition's own camera finds every cell it needs.
    """
    mv = np.asarray(model_view, dtype=np.float64)
    hx = window_of(half_extent)[0]
    ul = vol.tf.unit_length
    # local lengths × s = view lengths (a uniform object scale; the optical model is in local units)
    s = float(np.cbrt(abs(np.linalg.det(mv[:3, :3])))) or 1.0
    constant = radius > 0
    k = float(radius) * s if constant else hx / float(width)  # half a subpixel (the plane spans 2·hx)
    pv = vol.nodes[:, :3].astype(np.float64) @ mv[:3, :3].T + mv[:3, 3]
    conn = vol.cell_nodes.astype(np.int64)
    n = len(conn)
    dist = frustum_distances(pv, half_extent, ortho, lens)
    lens_reach = lens.radius if lens is not None and lens.active else 0.0
    depth = -pv[:, 2]
    if n:
        zmax = depth[conn].max(axis=1)
        if constant or ortho:
            rc = np.full(n, k)
        else:
            if z_floor is None:
                ext = np.ptp(vol.nodes[:, :3], axis=0).max() if len(vol.nodes) else 1.0
                z_floor = 1e-4 * max(float(ext) * s, 1e-300)
            zmin = depth[conn].min(axis=1)
            rc = k * np.maximum(np.maximum(zmax, 0.5 * (zmax - zmin)), z_floor)
        # outside one plane by more than the radius, with every node: no centre ray within r_c
        outside = np.any(dist[conn].min(axis=1) > rc[:, None], axis=1)
        n_truncated = n_clipped = 0
        clip_depth = None
        if clip is not None and len(clip):
            local = vol.nodes[:, :3].astype(np.float64)
            cut = np.zeros(n, dtype=bool)
            clip_depth = np.full(n, np.inf)
            for pn, pd in zip(clip.planes[:, :3], clip.planes[:, 3]):
                h = (local @ pn + pd)[conn]
                cut |= h.max(axis=1) < 0.0
                clip_depth = np.minimum(clip_depth, h.min(axis=1))
            clip_depth = np.maximum(clip_depth, 0.0)
            n_clipped = int((cut & ~outside & (vol.cell_od > 0)).sum())
            outside |= cut
        if optical_depth_cut > 0 and vol.cell_od_min.max(initial=0.0) > 0:
            taus, dl = interior_depths(vol)
            if clip_depth is not None:
                dl = np.minimum(dl, clip_depth[:, None])
            if dl.any():
                # distance from the eye to the cell, bounded below (local units: view / s)
                cen = pv[conn].mean(axis=1)
                rad = np.linalg.norm(pv[conn] - cen[:, None], axis=2).max(axis=1)
                if ortho:  # rays start on the camera plane: the depth is the distance along them
                    e = np.maximum(-pv[conn, 2].min(axis=1), 0.0) / s
                else:
                    e = np.maximum(np.linalg.norm(cen, axis=1) - rad - lens_reach, 0.0) / s
                r_loc = rc / s
                hidden = np.zeros(n, dtype=bool)
                for li, tau in enumerate(taus):
                    hidden |= tau * (np.minimum(dl[:, li], e) - r_loc) > optical_depth_cut
                n_truncated = int((hidden & ~outside & (vol.cell_od > 0)).sum())
                outside |= hidden
        vis = np.nonzero(~outside & (vol.cell_od > 0))[0]
        n_excluded = int(np.count_nonzero(exclude[vis])) if exclude is not None else 0
        if exclude is not None:
            vis = vis[~exclude[vis]]
    else:
        vis = np.zeros(0, dtype=np.int64)
        rc = np.zeros(0)
        n_truncated = n_clipped = n_excluded = 0
    return sampling_tables(vol, vis, rc, s, k, constant or ortho,
                           int(n_active_cells(vol) - len(vis) - n_truncated - n_clipped - n_excluded), n_truncated,
                           n_clipped, block_target, block_cells)


def n_active_cells(vol: StreamVolume) -> int:
    return int(np.count_nonzero(vol.cell_od > 0))


def block_fractions(cum: np.ndarray, lam: np.ndarray, first: np.ndarray, counts: np.ndarray,
                    block_lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each visible cell's float32 cumulative fraction F_c within its block (the last one exactly 1)
    and the blocks' guide tables, from cum = cumsum(λ) over the visible cells, the blocks' first
    cells, cell counts and Λ_b."""
    within = cum - np.repeat(cum[first] - lam[first], counts)
    frac = within / np.repeat(np.where(block_lam > 0, block_lam, 1.0), counts)
    frac[first + counts - 1] = 1.0
    frac = np.minimum(frac, 1.0).astype(np.float32)
    # guide table (Chen and Asau's indexed search): for bin g of n_b equal bins of [0, 1),
    # the first cell whose stored F exceeds g/n_b. A candidate with u in bin g starts there
    # and steps forward while F ≤ u: about two reads instead of a binary search. Taken a
    # hair early (never late), so the forward scan always reaches the exact cell.
    block_id = np.repeat(np.arange(len(first)), counts)
    keys = 2.0 * block_id + frac.astype(np.float64)
    g = np.arange(len(lam)) - np.repeat(first, counts)
    query = 2.0 * block_id + g / np.repeat(counts, counts) * (1.0 - 1e-12) - 1e-12
    guide = np.searchsorted(keys, query, side="left") - np.repeat(first, counts)
    guide = np.clip(guide, 0, np.repeat(counts, counts) - 1)
    return frac, guide


def sampling_tables(vol: StreamVolume, vis: np.ndarray, rc: np.ndarray, s: float, k: float, constant: bool,
                    n_culled: int, n_truncated: int = 0, n_clipped: int = 0, block_target: float = BLOCK_TARGET,
                    block_cells: int = BLOCK_CELLS, fractions=None, rates=None, starts=None) -> ViewTables:
    """The view tables from the visible cells ``vis`` (indices, increasing) and every cell's radius
    ``rc`` (view units; s the view's length scale, k the radius scale): each visible cell's λ_c, the
    blocks, cumulative fractions, guide table and work groups (see :func:`view_tables`). Shared by
    the numpy culling of :func:`view_tables` and the CPU engine's compiled one, which passes its
    compiled ``rates`` (λ, A_c, E[particles], the slots with their cell, radius and bound columns),
    ``starts`` (cumsum(λ), the blocks' first cells) and ``fractions`` (see :func:`block_fractions`):
    the same numbers as the numpy below."""
    ul = vol.tf.unit_length
    if rates is not None:
        lam, expected_particles, slots = rates(vol, vis, rc, s)
    else:
        per_od = vol.cell_volume[vis] / (ul * math.pi * (rc[vis] / s) ** 2)
        expected_particles = float(np.sum(vol.cell_od_mean[vis] * per_od))
        thin = vol.cell_od[vis] if vol.kind == "tet" else vol.cell_od[vis] * vol.cell_jacobian[vis]
        # candidates: ρ_max·V (tetrahedra), ρ_max·H over the unit cube of ξ (trilinear cells)
        lam = thin * (per_od if vol.kind == "tet" else 1.0 / (ul * math.pi * (rc[vis] / s) ** 2))
        slots = np.empty((len(vis), 4), dtype=np.float32)
        slots[:, 0] = vis
        slots[:, 2] = rc[vis]
        slots[:, 3] = thin  # A_c, or A_c·H_c: the thinning bound of the kernel
    # blocks: consecutive visible cells, about block_target expected candidates, ≤ block_cells cells
    if len(vis) and starts is not None:
        cum, first = starts(lam, block_target, block_cells)
    elif len(vis):
        cum = np.cumsum(lam)
        key = np.floor((cum - lam) / block_target).astype(np.int64)
        start = np.ones(len(vis), dtype=bool)
        start[1:] = key[1:] != key[:-1]
        group = np.cumsum(start) - 1
        first_of_group = np.flatnonzero(start)
        local = np.arange(len(vis)) - first_of_group[group]
        start |= (local % block_cells) == 0
        first = np.flatnonzero(start)
    if len(vis):
        counts = np.diff(np.append(first, len(vis)))
        block_lam = np.add.reduceat(lam, first)
        frac, guide = (fractions or block_fractions)(cum, lam, first, counts, block_lam)
    else:
        first = counts = np.zeros(0, dtype=np.int64)
        block_lam = np.zeros(0)
        frac = np.zeros(0)
        guide = np.zeros(0, dtype=np.int64)
    slots[:, 1] = frac
    blocks = np.zeros((len(first), 4), dtype=np.float32)
    blocks[:, 0] = first
    blocks[:, 1] = counts
    blocks[:, 2] = block_lam
    # work groups: runs of consecutive blocks with about block_target expected candidates together
    # (blocks are capped at block_cells cells, so where cells are small a block alone would leave
    # most of a group's invocations idle)
    if len(block_lam):
        bcum = np.cumsum(block_lam)
        gkey = np.floor((bcum - block_lam) / block_target).astype(np.int64)
        gstart = np.ones(len(block_lam), dtype=bool)
        gstart[1:] = gkey[1:] != gkey[:-1]
        groups = np.append(np.flatnonzero(gstart), len(block_lam))
    else:
        groups = np.zeros(1, dtype=np.int64)
    return ViewTables(slots, groups, guide.astype(np.float32), blocks, block_lam, expected_particles, k,
                      constant, n_culled, ul, n_truncated, n_clipped)


def nominal_radius(view: ViewTables, model_view: np.ndarray) -> float:
    """The particle radius in local units at the volume centre's view depth (what the stored
    path's automatic radius would be before rounding): reported in the render's meta."""
    mv = np.asarray(model_view, dtype=np.float64)
    s = float(np.cbrt(abs(np.linalg.det(mv[:3, :3])))) or 1.0
    if view.constant_radius:
        return view.radius_scale / s
    return view.radius_scale * max(float(-mv[2, 3]), 1e-300) / s


def texture_layout(a: np.ndarray, width: int = TEX_WIDTH) -> np.ndarray:
    """(n, c) rows to a (rows, width, 4) float32 array for a TEX_WIDTH-wide RGBA32F texture."""
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 1:
        a = a[:, None]
    n, c = a.shape
    rows = max(1, -(-n // width))
    out = np.zeros((rows * width, 4), dtype=np.float32)
    out[:n, :c] = a
    return out.reshape(rows, width, 4)


# -- CPU splat of given particles (the reference the GPU splat is tested against) ----------------
def splat_cpu(view_pos: np.ndarray, radius: np.ndarray, ids: np.ndarray, width: int, height: int,
              half_extent: tuple[float, float], ortho: bool) -> tuple[np.ndarray, np.ndarray]:
    """Nearest particle per subpixel with the exact coverage rule, ties to the smallest id.

    Returns (depth (H, W) float32 bits as uint32, 0x7F7FFFFF where empty; id (H, W) uint32,
    NO_ID where empty); row 0 is the bottom row (GL's convention, as the GPU images)."""
    hx, hy, cx, cy = window_of(half_extent)
    depth_img = np.full((height, width), 0x7F7FFFFF, dtype=np.uint32)
    id_img = np.full((height, width), NO_ID, dtype=np.uint32)
    px = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * hx + cx
    py = ((np.arange(height) + 0.5) / height * 2.0 - 1.0) * hy + cy
    X, Y = np.meshgrid(px, py)
    for c, r, i in zip(np.asarray(view_pos, dtype=np.float64), np.asarray(radius, dtype=np.float64), ids):
        depth = -c[2]
        if not (depth > 0 if ortho else depth > -r):
            continue
        if ortho:
            d2 = (X - c[0]) ** 2 + (Y - c[1]) ** 2
            ok = d2 <= r * r
        else:
            d = np.stack([X, Y, -np.ones_like(X)], axis=-1)
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            cr = np.cross(c, d)
            ok = (np.einsum("hwk,k->hw", d, c) > 0) & (np.einsum("hwk,hwk->hw", cr, cr) <= r * r)
        bits = np.float32(max(depth, 1e-30)).view(np.uint32)
        better = ok & ((bits < depth_img) | ((bits == depth_img) & (np.uint32(i) < id_img)))
        depth_img[better] = bits
        id_img[better] = np.uint32(i)
    return depth_img, id_img
