"""Make ``assets/demo.vtu``: the bundled demo volume (data made by this project, not copied).

A box [-1, 1]³ on an n³ grid, each hexahedron split into 6 tetrahedra (Freudenthal/Kuhn split,
conformal across faces), interior nodes jittered so the mesh is genuinely unstructured, with an
analytic point field ``density``: two Gaussian blobs and a faint torus::

    density = exp(-|x - a|²/0.18) + 0.8 exp(-|x - b|²/0.08) + 0.35 exp(-((√(x²+y²) - 0.6)² + z²)/0.01)

and its gradient vector ``gradient``. Run: ``python assets/make_demo.py [n] [out.vtu]``.
"""
from __future__ import annotations

import os
import sys

import numpy as np

A = np.array([-0.35, -0.2, 0.1])
B = np.array([0.45, 0.35, -0.25])


def density(p: np.ndarray) -> np.ndarray:
    ra = np.sum((p - A) ** 2, axis=1)
    rb = np.sum((p - B) ** 2, axis=1)
    rt = (np.hypot(p[:, 0], p[:, 1]) - 0.6) ** 2 + p[:, 2] ** 2
    return np.exp(-ra / 0.18) + 0.8 * np.exp(-rb / 0.08) + 0.35 * np.exp(-rt / 0.01)


def gradient(p: np.ndarray, h: float = 1e-5) -> np.ndarray:
    return np.stack([(density(p + h * e) - density(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)


def kuhn_tets(n: int) -> np.ndarray:
    """Connectivity (6 n³, 4) of the Kuhn split of an n³ grid of cubes with (n+1)³ nodes."""
    i, j, k = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    base = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    node = lambda ijk: (ijk[:, 0] * (n + 1) + ijk[:, 1]) * (n + 1) + ijk[:, 2]
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        cur = base.copy()
        ids = [node(cur)]
        for axis in perm:  # walk from corner (0,0,0) to (1,1,1) along the permuted axes
            cur = cur.copy()
            cur[:, axis] += 1
            ids.append(node(cur))
        tets.append(np.stack(ids, axis=1))
    return np.concatenate(tets)


def make(n: int = 14, seed: int = 7):
    import pyvista as pv

    g = np.linspace(-1.0, 1.0, n + 1)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    interior = np.all(np.abs(pts) < 1.0 - 1e-9, axis=1)
    rng = np.random.default_rng(seed)
    pts[interior] += rng.uniform(-0.2, 0.2, (interior.sum(), 3)) * (2.0 / n)
    tets = kuhn_tets(n)
    # orient every tetrahedron positively
    e = pts[tets[:, 1:]] - pts[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3], tets[neg, 2].copy()
    cells = np.column_stack([np.full(len(tets), 4), tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(tets), 10, np.uint8), pts)
    grid.point_data["density"] = density(pts).astype(np.float32)
    grid.point_data["gradient"] = gradient(pts).astype(np.float32)
    return grid


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 14
    out = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(os.path.abspath(__file__)), "demo.vtu")
    grid = make(n)
    grid.save(out, binary=True)
    print(f"{out}: {grid.n_points} points, {grid.n_cells} tetrahedra")
