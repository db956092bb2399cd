"""Clip planes and clip boxes: the volume cut exactly by half-spaces.

A clip region is the intersection of half-spaces ``n·x + d ≥ 0`` ("keep the side the normal points
to"); a box is six of them, several planes and boxes together are all of theirs. The region is
convex, so every ray meets it in one interval [t_lo, t_hi] (possibly empty).

Why rejecting particles by position is exact: the clipped volume has the extinction τ(x)·1_C(x),
1_C the region's indicator. The particles of one repetition are a Poisson process of density
ρ(s(x)) (PBVR.md §2); keeping those whose centre lies in C thins it by position, which leaves a
Poisson process of density ρ(s(x))·1_C(x), exactly the process of the clipped extinction (ρπr² = τ
still holds inside, 0 outside). So every ray's expected colour is the emission–absorption integral
of the clipped volume, cut cells included; only the finite-radius blur of PBVR.md §2 (a particle
centred just inside reaches r beyond the plane sideways) remains, as at any opacity step.

The exact reference (:mod:`.reference`, :mod:`.reference_cells`) clips each ray segment to the
ray's interval [t_lo, t_hi]: along a segment the scalar is linear (tetrahedra) or smooth (other
cells), so the part inside is integrated as before.

Planes are (k, 4) float64 rows (nx, ny, nz, d) with unit normals. :meth:`ClipRegion.transformed`
carries them to another frame: with x = M·y (4×4 affine), the row P·(x, 1) ≥ 0 becomes
(P·M)·(y, 1) ≥ 0 (renormalised). Nothing here imports ``bpy``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import PBVRError
from .sampling import Particles


class ClipError(PBVRError):
    """A clip plane or box that does not describe a half-space (zero normal, empty box, NaN)."""


def _normalised(planes: np.ndarray) -> np.ndarray:
    p = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
    if not np.all(np.isfinite(p)):
        raise ClipError("a clip plane has non-finite coefficients")
    n = np.linalg.norm(p[:, :3], axis=1)
    if np.any(n <= 0):
        raise ClipError("a clip plane has a zero normal")
    return p / n[:, None]


def _finite_vectors(a, b, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` as float64 3-vectors, or a ClipError: ``what`` (formatted with both) is not finite."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ClipError(what.format(a.tolist(), b.tolist()) + " is not finite")
    return a, b


@dataclass
class ClipRegion:
    """The intersection of the half-spaces ``planes[:, :3]·x + planes[:, 3] ≥ 0``."""

    planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def __post_init__(self):
        self.planes = _normalised(self.planes) if len(np.asarray(self.planes).reshape(-1)) else np.zeros((0, 4))

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def plane(cls, point, normal) -> "ClipRegion":
        """Keep the side of the plane through ``point`` that ``normal`` points to."""
        p, n = _finite_vectors(point, normal, "clip plane point {} / normal {}")
        if not np.linalg.norm(n) > 0:
            raise ClipError(f"clip plane normal {n.tolist()} is zero")
        return cls(np.concatenate([n, [-float(n @ p)]])[None])

    @classmethod
    def box(cls, lo, hi) -> "ClipRegion":
        """Keep the axis-aligned box [lo, hi] (xmin ≤ x ≤ xmax, ...)."""
        lo, hi = _finite_vectors(lo, hi, "clip box {} .. {}")
        if np.any(hi <= lo):
            raise ClipError(f"clip box {lo.tolist()} .. {hi.tolist()} needs min < max on every axis")
        rows = []
        for a in range(3):
            e = np.zeros(3)
            e[a] = 1.0
            rows.append(np.concatenate([e, [-lo[a]]]))  # x_a ≥ lo_a
            rows.append(np.concatenate([-e, [hi[a]]]))  # x_a ≤ hi_a
        return cls(np.array(rows))

    @classmethod
    def local_box(cls, matrix, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0)) -> "ClipRegion":
        """The box [lo, hi] of an object's local coordinates, placed by its 4×4 ``matrix`` (any
        rotation, scale or shear: a parallelepiped)."""
        return cls.box(lo, hi).transformed(np.linalg.inv(np.asarray(matrix, dtype=np.float64)))

    @classmethod
    def local_plane(cls, matrix) -> "ClipRegion":
        """The plane through an object's origin with normal its local +Z, placed by ``matrix``:
        keep local z ≥ 0."""
        return cls(np.array([[0.0, 0.0, 1.0, 0.0]])).transformed(np.linalg.inv(np.asarray(matrix, dtype=np.float64)))

    @classmethod
    def combine(cls, regions) -> "ClipRegion":
        rows = [r.planes for r in regions if r is not None and len(r)]
        return cls(np.concatenate(rows)) if rows else cls()

    # -- frames --------------------------------------------------------------------------------
    def transformed(self, matrix) -> "ClipRegion":
        """The same region in coordinates y with x = matrix·y (4×4 affine, or 3×3 linear)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape == (3, 3):
            m4 = np.eye(4)
            m4[:3, :3] = m
            m = m4
        if not len(self):
            return ClipRegion()
        return ClipRegion(self.planes @ m)

    def translated(self, origin) -> "ClipRegion":
        """The region in coordinates relative to ``origin`` (y = x − origin)."""
        m = np.eye(4)
        m[:3, 3] = np.asarray(origin, dtype=np.float64).reshape(3)
        return self.transformed(m)

    # -- queries ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.planes)

    def __bool__(self) -> bool:
        return len(self) > 0

    def signed(self, points) -> np.ndarray:
        """(n, k) signed distances of ``points`` (n, 3) to the planes (≥ 0 inside)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.planes[:, :3].T + self.planes[:, 3]

    def contains(self, points) -> np.ndarray:
        """(n,) True for the points inside every half-space (on a plane counts as inside)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(self):
            return np.ones(len(p), dtype=bool)
        keep = np.ones(len(p), dtype=bool)
        for n, d in zip(self.planes[:, :3], self.planes[:, 3]):  # no (n, k) temporary
            keep &= p @ n + d >= 0.0
        return keep

    def ray_interval(self, origin, direction) -> tuple[np.ndarray, np.ndarray]:
        """(t_lo, t_hi) of the rays x(t) = origin + t·direction inside the region (broadcast over
        rows of (n, 3) or (3,)); empty where t_hi ≤ t_lo. No clip: (−inf, inf)."""
        o = np.asarray(origin, dtype=np.float64)
        dvec = np.asarray(direction, dtype=np.float64)
        shape = np.broadcast_shapes(o.shape, dvec.shape)[:-1]
        lo = np.full(shape, -np.inf)
        hi = np.full(shape, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for n, d in zip(self.planes[:, :3], self.planes[:, 3]):
                a = o @ n + d  # value at t = 0
                b = dvec @ n  # rate along t
                t = -a / b
                lo = np.where(b > 0, np.maximum(lo, t), lo)
                hi = np.where(b < 0, np.minimum(hi, t), hi)
                # parallel to the plane: all inside or all outside
                out = (b == 0) & (a < 0)
                lo = np.where(out, np.inf, lo)
                hi = np.where(out, -np.inf, hi)
        return lo, hi

    def cells_outside(self, xyz) -> np.ndarray:
        """(n,) True for the cells whose nodes ``xyz`` (n, m, 3) all lie strictly outside one plane:
        a cell inside the convex hull of its nodes then has no point in the region."""
        xyz = np.asarray(xyz, dtype=np.float64)
        out = np.zeros(len(xyz), dtype=bool)
        for n, d in zip(self.planes[:, :3], self.planes[:, 3]):
            out |= (xyz @ n + d).max(axis=1) < 0.0
        return out

    def to_list(self) -> list:
        return self.planes.round(12).tolist()


def filter_particles(particles, region: ClipRegion | None):
    """The stored particles (:class:`.sampling.Particles`, positions relative to their centre) whose
    centre lies in ``region`` (in the same frame), repetition offsets recounted. Without a region
    the same object comes back."""
    if region is None or not len(region) or particles.count == 0:
        return particles
    keep = region.contains(particles.positions)
    if keep.all():
        return particles
    rep = np.repeat(np.arange(particles.repetition_level), np.diff(particles.offsets))
    counts = np.bincount(rep[keep], minlength=particles.repetition_level)
    return Particles(positions=particles.positions[keep], values=particles.values[keep],
                     colors=particles.colors[keep], normals=particles.normals[keep],
                     offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), radius=particles.radius,
                     center=particles.center, seed=particles.seed, first_repetition=particles.first_repetition)


def parse_cli(planes=None, boxes=None) -> ClipRegion:
    """The region of ``--clip-plane PX PY PZ NX NY NZ`` (repeatable) and ``--clip-box XMIN XMAX
    YMIN YMAX ZMIN ZMAX`` (repeatable) values, in the mesh's coordinates."""
    regions = []
    for v in planes or []:
        regions.append(ClipRegion.plane(v[:3], v[3:6]))
    for v in boxes or []:
        regions.append(ClipRegion.box([v[0], v[2], v[4]], [v[1], v[3], v[5]]))
    return ClipRegion.combine(regions)
