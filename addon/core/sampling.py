"""Particle density and object-space particle generation (PBVR.md §2 and §4).

Number density of opaque particles of radius r for a TF opacity α(s) per ``unit_length`` u:

    ρ(s) = −ln(1 − α(s)) / (π r² u)

Generation is exact Poisson thinning, all cells of a type at once:

1. per cell, ρ_max from the TF's maximum opacity over the cell's scalar range (for linear cells
   the range is spanned by the nodal values, so the bound is exact);
2. Poisson(ρ_max·V) candidates uniform in the cell;
3. keep each with probability ρ(s(x))/ρ_max.

The kept points are a Poisson process of intensity ρ(s(x)) exactly (no centroid density, no
Metropolis correlation).

Non-affine cells (every type but the linear tetrahedron, see :mod:`cells`) add the Jacobian to the
same thinning: with a candidate density q(ξ) on the reference cell, h(ξ) = |det J(ξ)|/q(ξ) and a
proven per-cell bound H ≥ max h, a cell gets Poisson(ρ_max·H) candidates ξ ~ q, each kept with
probability h(ξ)·ρ(s(ξ))/(H·ρ_max). The kept ξ form a Poisson process of intensity ρ(s)·|det J| in
ξ, i.e. ρ(s(x)) per physical volume: exact, whatever the distortion or curvature, as long as the
map is one-to-one (a folded cell, det J changing sign, is counted in ``n_folded``). ρ_max comes from
a proven bound of the scalar over the cell (nodal min/max for linear cells, Bernstein coefficients
for quadratic ones), and the normal of each particle is the physical gradient J⁻ᵀ∇_ξ s at that
particle (per particle, not per cell, for non-affine cells).

Cells with ρ_max = 0 or V = 0 are dropped once, up front, and cost nothing afterwards. Repetition k draws from its own stream,
``SeedSequence(seed, spawn_key=(k,))``: repetitions never share random numbers, and the same seed
gives the same particles bit for bit, whatever range of repetitions is asked for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import cells as cellmod
from .cells import quadrature
from .errors import PBVRError
from .mesh import MeshError, ScalarField, VolumeMesh
from .opacity import opacity_of
from .transfer_function import TransferFunction

CANDIDATES_PER_CHUNK = 2_000_000  # bounds the transient memory of one generation step
ISO_PIECE = 8192  # candidates per vectorised step for non-affine cells (cache-sized arrays)


class ParticleBudgetError(PBVRError):
    """The particle count would exceed the budget; raised before anything large is allocated."""

    def __init__(self, expected: int, budget: int, repetitions: int, radius: float):
        self.expected, self.budget = int(expected), int(budget)
        super().__init__(
            f"about {self.expected:,} particles would be generated ({repetitions} repetitions at "
            f"radius {radius:.4g}), over the budget of {self.budget:,}; raise the particle radius, "
            f"lower the repetition level or the opacity, or raise max particles"
        )


BYTES_PER_PARTICLE_BUDGET = 160  # CPU arrays, GPU buffer and the transient generation arrays


def default_particle_budget() -> int:
    """The budget without an explicit one: a quarter of the available memory at ~160 B/particle."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            import os

            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 4 << 30
    return max(1_000_000, avail // 4 // BYTES_PER_PARTICLE_BUDGET)


def density_scale(radius: float) -> float:
    """1/(π r²): multiplies the extinction τ(s) into the particle density ρ(s)."""
    if not (math.isfinite(radius) and radius > 0):
        raise PBVRError(f"particle radius must be positive, not {radius}")
    return 1.0 / (math.pi * radius * radius)


@dataclass
class Particles:
    positions: np.ndarray  # (n, 3) float32, relative to ``center``
    values: np.ndarray  # (n,) float32 scalar at the particle
    colors: np.ndarray  # (n, 3) float32 TF colour, evaluated in float64
    normals: np.ndarray  # (n, 3) float32 unit gradient direction, 0 where the gradient is 0
    offsets: np.ndarray  # (Lr + 1,) int64; repetition k is [offsets[k], offsets[k+1])
    radius: float
    center: np.ndarray  # (3,) float64
    seed: int
    first_repetition: int = 0

    @property
    def count(self) -> int:
        return int(self.offsets[-1])

    @property
    def repetition_level(self) -> int:
        return len(self.offsets) - 1

    @property
    def repetition(self) -> np.ndarray:
        counts = np.diff(self.offsets)
        return np.repeat(np.arange(self.first_repetition, self.first_repetition + len(counts),
                                   dtype=np.int32), counts)

    def nbytes_per_particle(self) -> int:
        return 12 + 4 + 12 + 12

    @classmethod
    def concatenate(cls, parts: list["Particles"]) -> "Particles":
        p0 = parts[0]
        counts = np.concatenate([np.diff(p.offsets) for p in parts])
        return cls(
            positions=np.concatenate([p.positions for p in parts]),
            values=np.concatenate([p.values for p in parts]),
            colors=np.concatenate([p.colors for p in parts]),
            normals=np.concatenate([p.normals for p in parts]),
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            radius=p0.radius, center=p0.center, seed=p0.seed, first_repetition=p0.first_repetition,
        )


@dataclass
class _CellBatch:
    """The active cells of one type, prepared once: everything generation needs per cell."""

    ctype: type
    xyz: np.ndarray  # (n, k, 3) float64 relative to center
    values: np.ndarray  # (n, k) nodal values, or (n, 1) for cell data
    volume: np.ndarray  # (n,)
    rho_max: np.ndarray  # (n,)
    normal: np.ndarray  # (n, 3) for linear cells (constant gradient)
    cum_lambda: np.ndarray | None = None  # cumulative ρ_max·V, built on first use
    ovalues: np.ndarray | None = None  # (n, k, m) nodal values of the opacity fields (core/opacity.py)


@dataclass
class _IsoBatch:
    """The active cells of one non-affine type: monomial coefficients of position and field."""

    ctype: type
    coef: np.ndarray  # (n, m, 4): x, y, z and the field (0 for cell data) over the monomials
    cell_values: np.ndarray | None  # (n,) for cell data, else None
    volume: np.ndarray  # (n,)
    rho_max: np.ndarray  # (n,)
    bound: np.ndarray  # (n,) H ≥ max |det J|/q
    expected: float | None = None  # ∫ρ dV over the batch per repetition, once computed
    cum_lambda: np.ndarray | None = None  # cumulative ρ_max·H, built on first use
    ocoef: np.ndarray | None = None  # (n, m_mono, m): the opacity fields over the monomials


class ParticleSampler:
    """Builds the per-cell bounds once; :meth:`generate` then draws any range of repetitions."""

    def __init__(self, mesh: VolumeMesh, field: ScalarField, tf: TransferFunction, radius: float,
                 center: np.ndarray | None = None):
        self.tf = tf
        # opacity from other fields: ρ from the combined α of those fields' values,
        # ρ_max from its proven per-cell bound (CombinedOpacity.max_alpha); colour from ``field``
        self.opacity = opacity_of(tf)
        self._ofields = self.opacity.fields_on(mesh) if self.opacity is not None else []
        self.radius = float(radius)
        self.scale = density_scale(self.radius)
        self.center = mesh.center if center is None else np.asarray(center, dtype=np.float64)
        self.batches: list[_CellBatch | _IsoBatch] = []
        self.n_cells = mesh.n_cells
        self.n_degenerate = 0
        self.n_inverted = 0
        self.n_density_violations = 0  # candidates with ρ > ρ_max of their cell (combined opacity): a bound bug
        self.n_folded = 0  # cells whose det J changes sign (not one-to-one; sampled by |det J|)
        self.n_bound_violations = 0  # candidates with h > H: a bound bug, never expected
        self._expected: float | None = None
        self._points_T = None  # (3, n_points) relative to center, for the non-affine cells
        for vtk_type, conn in mesh.cells.items():
            ctype = cellmod.CELL_TYPES[vtk_type]  # the cell registry (polytopes are tetrahedra by now)
            if not ctype.affine:
                self._add_iso(ctype, mesh, vtk_type, conn, field)
                continue
            xyz = mesh.points[conn] - self.center
            if field.association == "point":
                vals = field.values[conn]
            else:
                vals = field.values[mesh.cell_ids[vtk_type]][:, None]
            cl = ctype.classify(xyz)  # the registry's one rule (cells.classify_volumes)
            vol, degenerate = cl.volume, cl.degenerate
            self.n_degenerate += int(degenerate.sum())
            self.n_inverted += int(cl.inverted.sum())
            finite = np.all(np.isfinite(vals), axis=1)
            ovals = self._nodal_opacity_values(mesh, vtk_type, conn)
            if ovals is None:
                lo, hi = vals.min(axis=1), vals.max(axis=1)
                rho_max = tf.extinction_from_alpha(tf.max_alpha(lo, hi)) * self.scale
            else:  # each field's range over a linear cell is spanned by its nodal values
                finite &= np.all(np.isfinite(ovals), axis=(1, 2))
                ov = np.where(finite[:, None, None], ovals, 0.0)
                rho_max = self.opacity.extinction_from_alpha(
                    self.opacity.max_alpha(ov.min(axis=1), ov.max(axis=1))) * self.scale
            active = (rho_max > 0) & ~degenerate & finite
            if not active.any():
                continue
            xyz, vals, vol, rho_max = xyz[active], vals[active], vol[active], rho_max[active]
            ovals = None if ovals is None else ovals[active]
            if vals.shape[1] == ctype.n_nodes:
                g = ctype.gradient(xyz, vals)
            else:
                g = np.zeros((len(xyz), 3))
            gn = np.linalg.norm(g, axis=1, keepdims=True)
            normal = np.where(gn > 0, g / np.where(gn > 0, gn, 1.0), 0.0)
            self.batches.append(_CellBatch(ctype, xyz, vals, vol, rho_max, normal, ovalues=ovals))

    def _nodal_opacity_values(self, mesh: VolumeMesh, vtk_type: int, conn: np.ndarray) -> np.ndarray | None:
        """(n, k, m) nodal values of the opacity fields over cells ``conn`` (cell data repeated on
        the nodes: constant on the cell), or None without a combined opacity."""
        if self.opacity is None:
            return None
        cols = []
        for f in self._ofields:
            if f.association == "point":
                cols.append(f.values[conn])
            else:
                cols.append(np.repeat(f.values[mesh.cell_ids[vtk_type]][:, None], conn.shape[1], axis=1))
        return np.stack(cols, axis=-1).astype(np.float64)

    def _add_iso(self, ctype, mesh: VolumeMesh, vtk_type: int, conn: np.ndarray, field: ScalarField) -> None:
        """Prepare a non-affine cell type: volumes, orientation, scalar and Jacobian bounds.

        Works on node-major, cells-last arrays (k, ·, n): long contiguous rows for numpy."""
        tf = self.tf
        n, k = conn.shape
        if self._points_T is None:
            self._points_T = np.ascontiguousarray((mesh.points - self.center).T)
        point = field.association == "point"
        nodalT = np.empty((k, 4, n))
        nodalT[:, :3] = self._points_T[:, conn.T].transpose(1, 0, 2)  # (k, 3, n)
        if point:
            valsT = field.values[conn.T]  # (k, n)
            finite = np.all(np.isfinite(valsT), axis=0)
            nodalT[:, 3] = valsT if finite.all() else np.where(finite, valsT, 0.0)
        else:
            cvals = np.asarray(field.values, dtype=np.float64)[mesh.cell_ids[vtk_type]]
            finite = np.isfinite(cvals)
            nodalT[:, 3] = 0.0
        xyzT = nodalT[:, :3]
        ext = (xyzT.max(axis=0) - xyzT.min(axis=0)).max(axis=0)
        A = ctype.coefficient_matrix()
        coefT = (A @ nodalT.reshape(k, 4 * n)).reshape(len(A), 4, n)  # x, y, z, s over the monomials
        bound = detq = None
        if ctype.cheap_det():  # one det J evaluation: bound, volume, sign, E[count] weights
            # E[count] by the exact-volume Gauss rule, one order higher for quadratic fields
            Qe, we = quadrature(ctype.domain, ctype.quad_order + (0 if ctype.linear else 1))
            signed, vol, folded, bound, detq = ctype.geometry(coefT, Qe, transposed=True)
        else:
            det_q, w = ctype.det_at_quadrature(None, coefT=coefT)
            signed = ctype.orientation * (det_q @ w)
            vol = np.abs(det_q) @ w
            tol = cellmod.DEGENERATE_VOLUME * np.maximum(ext, 1e-300) ** 3
            folded = (det_q.max(axis=1) > tol) & (det_q.min(axis=1) < -tol)
        # the registry's one rule (the volumes from the coefficients computed here anyway, as
        # ctype.classify would compute them from the nodes)
        cl = cellmod.classify_volumes(signed, vol, ext, folded)
        degenerate = cl.degenerate
        self.n_degenerate += int(degenerate.sum())
        self.n_inverted += int(cl.inverted.sum())
        self.n_folded += int(cl.folded.sum())
        ocoefT = None
        if self.opacity is not None:  # proven bounds of each opacity field (Bernstein for quadratic cells)
            onodal = self._nodal_opacity_values(mesh, vtk_type, conn).transpose(1, 2, 0)  # (k, m, n)
            finite &= np.all(np.isfinite(onodal), axis=(0, 1))
            onodal = np.where(finite[None, None, :], onodal, 0.0)
            m = onodal.shape[1]
            bl = [ctype.field_bounds(np.ascontiguousarray(onodal[:, j]), transposed=True) for j in range(m)]
            olo, ohi = np.stack([b[0] for b in bl], -1), np.stack([b[1] for b in bl], -1)
            rho_max = self.opacity.extinction_from_alpha(self.opacity.max_alpha(olo, ohi)) * self.scale
            ocoefT = (A @ onodal.reshape(k, m * n)).reshape(len(A), m, n)
        elif point:
            lo, hi = ctype.field_bounds(nodalT[:, 3], transposed=True)
        else:
            lo = hi = np.where(finite, cvals, 0.0)
        if ocoefT is None:
            rho_max = tf.extinction_from_alpha(tf.max_alpha(lo, hi)) * self.scale
        active = (rho_max > 0) & ~degenerate & finite
        if not active.any():
            return
        del nodalT, xyzT
        idx = np.nonzero(active)[0]
        coefT = coefT[:, :, idx]
        coef = np.ascontiguousarray(coefT.transpose(2, 0, 1))  # (n, m, 4): gathered per candidate
        bound = ctype.jacobian_bound(None, coef) if bound is None else bound[idx]
        batch = _IsoBatch(ctype, coef, None if point else cvals[idx].copy(), vol[idx], rho_max[idx], bound)
        if ocoefT is not None:
            batch.ocoef = np.ascontiguousarray(ocoefT[:, :, idx].transpose(2, 0, 1))  # (n, m_mono, m)
        if detq is not None:  # E[count] = ∫ρ(s)|det J| dξ
            if ocoefT is not None:
                o = np.einsum("qM,Mjn->qnj", ctype.monomials(Qe), ocoefT[:, :, idx])
                tau = self.opacity.extinction(o)  # (q, n)
            elif point:
                tau = tf.extinction(ctype.monomials(Qe) @ coefT[:, 3])  # (q, n)
            else:
                tau = tf.extinction(cvals[idx])[None, :]
            batch.expected = float(np.sum(tau * detq[:, idx] * we[:, None])) * self.scale
        self.batches.append(batch)

    def _iso_expected(self, b: _IsoBatch) -> float:
        """∫ρ(s)|det J| dξ over a batch by a Gauss rule one order above the exact-volume one."""
        ctype = b.ctype
        order = ctype.quad_order + 1
        Q, wq = quadrature(ctype.domain, order)
        mono = ctype.monomials(Q).T
        total = 0.0
        for i in range(0, len(b.volume), cellmod.PREP_CHUNK):
            c = b.coef[i:i + cellmod.PREP_CHUNK]
            d, _ = ctype.det_at_quadrature(c, order, coef=c)
            if b.ocoef is not None:
                tau = self.opacity.extinction(np.einsum("nMj,Mq->nqj", b.ocoef[i:i + cellmod.PREP_CHUNK], mono))
            elif b.cell_values is None:
                tau = self.tf.extinction(c[:, :, 3] @ mono)
            else:
                tau = self.tf.extinction(b.cell_values[i:i + cellmod.PREP_CHUNK])[:, None]
            total += float(np.sum(tau * np.abs(d) * wq))
        return total * self.scale

    @property
    def n_active_cells(self) -> int:
        return sum(len(b.volume) for b in self.batches)

    def expected_per_repetition(self) -> float:
        """E[particles per repetition] = Σ ∫ρ dV: a 5-point rule per tetrahedron (vertices +
        centroid), a Gauss rule of ρ(s)|det J| for the other cells."""
        if self._expected is not None:
            return self._expected
        total = 0.0
        for b in self.batches:
            if isinstance(b, _IsoBatch):
                if b.expected is None:
                    b.expected = self._iso_expected(b)
                total += b.expected
                continue
            v = b.values
            if b.ovalues is not None:
                o = b.ovalues
                tau = 0.2 * self.opacity.extinction(o).mean(axis=1) + 0.8 * self.opacity.extinction(o.mean(axis=1))
            elif v.shape[1] == 1:
                tau = self.tf.extinction(v[:, 0])
            else:
                tau = 0.2 * self.tf.extinction(v).mean(axis=1) + 0.8 * self.tf.extinction(v.mean(axis=1))
            total += float(np.sum(tau * b.volume)) * self.scale
        self._expected = total
        return total

    def candidate_bound_per_repetition(self) -> float:
        """E[candidates per repetition]: Σ ρ_max·V (tetrahedra), Σ ρ_max·H (other cells)."""
        return float(sum(np.sum(b.rho_max * (b.bound if isinstance(b, _IsoBatch) else b.volume))
                         for b in self.batches))

    def check_budget(self, repetitions: int, max_particles: int) -> int:
        expected = int(math.ceil(self.expected_per_repetition() * repetitions))
        if max_particles and expected > max_particles:
            raise ParticleBudgetError(expected, max_particles, repetitions, self.radius)
        return expected

    def generate(self, repetitions: range | int, seed: int = 0, progress=None) -> Particles:
        if isinstance(repetitions, int):
            repetitions = range(repetitions)
        pos, val, col, nor, counts = [], [], [], [], []
        for i, k in enumerate(repetitions):
            rng = np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(int(k),)))
            n0 = sum(len(v) for v in val)
            for b in self.batches:
                gen = self._generate_iso if isinstance(b, _IsoBatch) else self._generate_batch
                for p, s, n in gen(b, rng):
                    pos.append(p), val.append(s), nor.append(n)
            counts.append(sum(len(v) for v in val) - n0)
            if progress is not None:
                progress((i + 1) / len(repetitions))
        if val:
            values64 = np.concatenate(val)
            positions = np.concatenate(pos).astype(np.float32)
            normals = np.concatenate(nor).astype(np.float32)
        else:
            values64, positions, normals = np.zeros(0), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        return Particles(
            positions=positions,
            values=values64.astype(np.float32),
            colors=self.tf.color(values64).astype(np.float32).reshape(-1, 3),
            normals=normals,
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            radius=self.radius, center=self.center, seed=int(seed),
            first_repetition=repetitions.start if len(repetitions) else 0,
        )

    @staticmethod
    def _candidate_cells(lam: np.ndarray, cum: np.ndarray, rng: np.random.Generator):
        """Chunks of candidate cell indices: Poisson(λ_c) candidates per cell (see
        :meth:`_generate_batch`)."""
        total = float(cum[-1])
        if total > len(lam):
            cells = np.repeat(np.arange(len(lam)), rng.poisson(lam))
            for i in range(0, len(cells), CANDIDATES_PER_CHUNK):
                yield cells[i:i + CANDIDATES_PER_CHUNK]
            return
        remaining = int(rng.poisson(total))
        while remaining > 0:
            n = min(remaining, CANDIDATES_PER_CHUNK)
            remaining -= n
            cell = np.searchsorted(cum, rng.random(n) * total, side="right")
            np.minimum(cell, len(lam) - 1, out=cell)
            yield cell

    def _generate_iso(self, b: _IsoBatch, rng: np.random.Generator):
        """Thinning with the Jacobian over one non-affine batch: candidates ξ ~ q, kept with
        probability (|det J|/q)·ρ(s) / (H·ρ_max); per-particle normals J⁻ᵀ∇_ξ s."""
        lam = b.rho_max * b.bound
        if b.cum_lambda is None:
            b.cum_lambda = np.cumsum(lam)
        ctype = b.ctype
        for big in self._candidate_cells(lam, b.cum_lambda, rng):
            # cache-sized pieces: the (n, 4, m) monomial arrays stay in cache
            ps, ss, ns = [], [], []
            for i in range(0, len(big), ISO_PIECE):
                p, s, nrm = self._iso_piece(b, big[i:i + ISO_PIECE], rng)
                ps.append(p), ss.append(s), ns.append(nrm)
            yield np.concatenate(ps), np.concatenate(ss), np.concatenate(ns)

    def _iso_piece(self, b: _IsoBatch, cell: np.ndarray, rng: np.random.Generator):
        """One piece of candidates (cell indices): ξ ~ q, position, field, Jᵀ and ∇_ξ s by one
        batched product of the monomials and their derivatives with the cells' coefficients."""
        ctype = b.ctype
        n = len(cell)
        xi, q = ctype.random_reference(n, rng)
        u = rng.random(n)
        md = ctype.monomials_and_derivatives(xi)  # (n, 4, m)
        R = np.matmul(md, b.coef[cell])  # (n, 4, 4): row 0 = (x, s), rows 1-3 = (∂x/∂ξ_j, ∂s/∂ξ_j)
        F = np.ascontiguousarray(R.reshape(n, 16).T)  # (16, n): long contiguous rows from here on
        x, y, z, s, xr, yr, zr, vr, xs, ys, zs, vs, xt, yt, zt, vt = F
        c1 = ys * zt - zs * yt  # (∂x/∂s × ∂x/∂t)ₓ
        c2 = zs * xt - xs * zt
        c3 = xs * yt - ys * xt
        det = xr * c1 + yr * c2 + zr * c3
        h = np.abs(det)
        with np.errstate(divide="ignore", invalid="ignore"):
            h /= q
        H = b.bound[cell]
        self.n_bound_violations += int(np.count_nonzero(h > H))
        if b.ocoef is not None:  # the opacity fields at ξ: monomials (row 0 of md) × coefficients
            rho = self.opacity.extinction(np.einsum("nM,nMj->nj", md[:, 0, :], b.ocoef[cell]))
            rho *= self.scale
            self.n_density_violations += int(np.count_nonzero(rho > b.rho_max[cell] * (1 + 1e-12)))
            keep = u * H * b.rho_max[cell] < h * rho
            if b.cell_values is not None:
                s = b.cell_values[cell]
        elif b.cell_values is None:
            rho = self.tf.extinction(s)
            rho *= self.scale
            keep = u * H * b.rho_max[cell] < h * rho
        else:
            s = b.cell_values[cell]
            keep = u * H < h
        idx = np.nonzero(keep)[0]
        p = np.column_stack([x[idx], y[idx], z[idx]])
        if b.cell_values is not None:
            return p, s[idx], np.zeros((len(idx), 3))
        # ∇ₓs = J⁻ᵀ∇_ξ s = (Jᵀ)⁻¹∇_ξ s = [s_r (X_s × X_t) + s_s (X_t × X_r) + s_t (X_r × X_s)] / det;
        # only its direction is needed
        F = F[4:, idx]
        xr, yr, zr, vr, xs, ys, zs, vs, xt, yt, zt, vt = F
        gx = vr * c1[idx] + vs * (yt * zr - zt * yr) + vt * (yr * zs - zr * ys)
        gy = vr * c2[idx] + vs * (zt * xr - xt * zr) + vt * (zr * xs - xr * zs)
        gz = vr * c3[idx] + vs * (xt * yr - yt * xr) + vt * (xr * ys - yr * xs)
        gn = np.sqrt(gx * gx + gy * gy + gz * gz)
        sc = np.where(gn > 0, np.sign(det[idx]) / np.where(gn > 0, gn, 1.0), 0.0)
        return p, s[idx], np.column_stack([gx * sc, gy * sc, gz * sc])

    def _generate_batch(self, b: _CellBatch, rng: np.random.Generator):
        """Thinning over one cell batch, in chunks that bound the candidate memory.

        Independent Poisson(λ_c) counts per cell are drawn as their superposition: one
        Poisson(Λ = Σλ_c) total, each candidate's cell chosen with probability λ_c/Λ (the same
        process exactly). The cost per repetition is O(N log n_cells) in the candidate count N,
        not O(n_cells): a repetition with few particles on a huge mesh stays cheap.
        """
        lam = b.rho_max * b.volume
        if b.cum_lambda is None:
            b.cum_lambda = np.cumsum(lam)
        total = float(b.cum_lambda[-1])
        if total > len(lam):
            # dense: per-cell counts and a repeat are O(n_cells + N), cheaper than N searches
            cells = np.repeat(np.arange(len(lam)), rng.poisson(lam))
            chunks = [cells[i:i + CANDIDATES_PER_CHUNK] for i in range(0, len(cells), CANDIDATES_PER_CHUNK)]
        else:
            chunks = None
            remaining = int(rng.poisson(total))
        while True:
            if chunks is not None:
                if not chunks:
                    return
                cell = chunks.pop(0)
            else:
                if remaining <= 0:
                    return
                n = min(remaining, CANDIDATES_PER_CHUNK)
                remaining -= n
                cell = np.searchsorted(b.cum_lambda, rng.random(n) * total, side="right")
                np.minimum(cell, len(lam) - 1, out=cell)
            n = len(cell)
            xyz = b.xyz[cell]
            w, inside = b.ctype.random_weights(xyz, rng)
            p = np.einsum("nk,nkd->nd", w, xyz)
            u = rng.random(n)
            if b.ovalues is not None:
                s = np.einsum("nk,nk->n", w, b.values[cell]) if b.values.shape[1] > 1 else b.values[cell, 0]
                rho = self.opacity.extinction(np.einsum("nk,nkj->nj", w, b.ovalues[cell])) * self.scale
                # a candidate denser than its cell's bound would be kept too rarely: counted, never expected
                self.n_density_violations += int(np.count_nonzero(rho[inside] > b.rho_max[cell][inside] * (1 + 1e-12)))
                keep = inside & (u * b.rho_max[cell] < rho)
            elif b.values.shape[1] == 1:
                s = b.values[cell, 0]
                keep = inside
            else:
                s = np.einsum("nk,nk->n", w, b.values[cell])
                rho = self.tf.extinction(s) * self.scale
                keep = inside & (u * b.rho_max[cell] < rho)
            yield p[keep], s[keep], b.normal[cell[keep]]
