"""Cell types: one class per VTK cell type, written for all cells of that type at once.

Every method takes the node coordinates of a batch of cells, ``xyz`` of shape ``(n, k, 3)``
(k nodes per cell, VTK node order), and works on whole arrays. Samplers and the reference
renderer are written against this interface only (the KVS design: one class per cell type).
"""
from __future__ import annotations

import numpy as np

# VTK cell type ids (vtkCellType.h)
VTK_TETRA = 10
VTK_NAMES = {
    1: "VERTEX", 2: "POLY_VERTEX", 3: "LINE", 4: "POLY_LINE", 5: "TRIANGLE", 6: "TRIANGLE_STRIP",
    7: "POLYGON", 8: "PIXEL", 9: "QUAD", 10: "TETRA", 11: "VOXEL", 12: "HEXAHEDRON", 13: "WEDGE",
    14: "PYRAMID", 15: "PENTAGONAL_PRISM", 16: "HEXAGONAL_PRISM", 21: "QUADRATIC_EDGE",
    22: "QUADRATIC_TRIANGLE", 23: "QUADRATIC_QUAD", 24: "QUADRATIC_TETRA", 25: "QUADRATIC_HEXAHEDRON",
    26: "QUADRATIC_WEDGE", 27: "QUADRATIC_PYRAMID", 28: "BIQUADRATIC_QUAD",
    29: "TRIQUADRATIC_HEXAHEDRON", 42: "POLYHEDRON",
}


def vtk_type_name(t: int) -> str:
    return VTK_NAMES.get(int(t), f"VTK type {int(t)}")


def det3(m: np.ndarray) -> np.ndarray:
    """Determinants of a stack of 3×3 matrices (explicit: far faster than LAPACK per tiny matrix)."""
    return (m[:, 0, 0] * (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1])
            - m[:, 0, 1] * (m[:, 1, 0] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 0])
            + m[:, 0, 2] * (m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]))


def adjugate3(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Adjugates and determinants of a stack of 3×3 matrices: inv(m) = adj / det."""
    a = np.empty_like(m)
    a[:, 0, 0] = m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1]
    a[:, 0, 1] = m[:, 0, 2] * m[:, 2, 1] - m[:, 0, 1] * m[:, 2, 2]
    a[:, 0, 2] = m[:, 0, 1] * m[:, 1, 2] - m[:, 0, 2] * m[:, 1, 1]
    a[:, 1, 0] = m[:, 1, 2] * m[:, 2, 0] - m[:, 1, 0] * m[:, 2, 2]
    a[:, 1, 1] = m[:, 0, 0] * m[:, 2, 2] - m[:, 0, 2] * m[:, 2, 0]
    a[:, 1, 2] = m[:, 0, 2] * m[:, 1, 0] - m[:, 0, 0] * m[:, 1, 2]
    a[:, 2, 0] = m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]
    a[:, 2, 1] = m[:, 0, 1] * m[:, 2, 0] - m[:, 0, 0] * m[:, 2, 1]
    a[:, 2, 2] = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    det = m[:, 0, 0] * a[:, 0, 0] + m[:, 0, 1] * a[:, 1, 0] + m[:, 0, 2] * a[:, 2, 0]
    return a, det


class Tetra:
    """Linear 4-node tetrahedron: barycentric interpolation, constant gradient."""

    vtk_type = VTK_TETRA
    name = "TETRA"
    n_nodes = 4
    linear = True  # the field's range over the cell is spanned by the nodal values

    @staticmethod
    def edge_matrix(xyz: np.ndarray) -> np.ndarray:
        """(n, 3, 3): columns x1-x0, x2-x0, x3-x0 (the Jacobian of the reference map)."""
        return np.stack([xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0], xyz[:, 3] - xyz[:, 0]], axis=2)

    @classmethod
    def signed_volume(cls, xyz: np.ndarray) -> np.ndarray:
        return det3(cls.edge_matrix(xyz)) / 6.0

    @classmethod
    def volume(cls, xyz: np.ndarray) -> np.ndarray:
        """Unsigned volume: an inverted (negatively oriented) cell holds the same particles."""
        return np.abs(cls.signed_volume(xyz))

    @staticmethod
    def random_barycentric(n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 4) barycentric weights uniform over a tetrahedron.

        Normalised exponential spacings: (E₀..E₃)/ΣE with Eᵢ ~ Exp(1) is Dirichlet(1, 1, 1, 1),
        the uniform distribution on the simplex, i.e. uniform in any (affine) tetrahedron.
        """
        e = rng.standard_exponential((n, 4))
        e /= e.sum(axis=1, keepdims=True)
        return e

    @classmethod
    def random_weights(cls, xyz: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Interpolation weights (n, k) of one point uniform in physical space per given cell,
        and a mask of accepted points (cells that need |det J| rejection reject some; a
        tetrahedron is affine, so all are accepted)."""
        return cls.random_barycentric(len(xyz), rng), np.ones(len(xyz), dtype=bool)

    @classmethod
    def gradient_matrix(cls, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3, 3) inverse-transpose Jacobian J⁻ᵀ and a mask of non-degenerate cells.

        The physical gradient of s = s0 + Σ ξ_i (s_i − s0) is J⁻ᵀ ∇_ξ s.
        """
        J = cls.edge_matrix(xyz)
        adj, det = adjugate3(J)
        scale = np.maximum(np.abs(J).max(axis=(1, 2)), 1e-300) ** 3
        ok = np.abs(det) > 1e-12 * scale
        inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        return adj.transpose(0, 2, 1) * inv_det[:, None, None], ok

    @classmethod
    def gradient(cls, xyz: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(n, 3) physical gradient of the linear field (zero for degenerate cells)."""
        Jinv_T, _ = cls.gradient_matrix(xyz)
        ds = values[:, 1:] - values[:, :1]
        return np.einsum("nij,nj->ni", Jinv_T, ds)


CELL_TYPES: dict[int, type] = {Tetra.vtk_type: Tetra}
