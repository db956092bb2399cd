"""Surfaces and lines made from a volume mesh, to be drawn beside the particles (PBVR.md §6).

Everything here returns plain numpy arrays in the mesh's own (float64) coordinates:

- :func:`boundary_surface` and :func:`isosurface` give a :class:`TriangleMesh` (vertices,
  triangles, unit vertex normals, per-vertex scalars);
- :func:`streamlines` (VTK's stream tracer) and :func:`hyperstreamlines` (our own vectorised RK4
  along an eigenvector field of a symmetric tensor) give :class:`Polylines` (points, offsets of each
  line into them, per-point and per-line attributes);
- :func:`line_seeds`, :func:`plane_seeds`, :func:`sphere_seeds` and :func:`cell_seeds` make seed
  points; any ``(n, 3)`` array (a point cloud) is a seed set too.

A mesh argument may be a :class:`~.mesh.VolumeMesh`, any pyvista/VTK data set, or a file path (read
with pyvista, cached). Only 3-D cells are used: boundary faces stored in a file (Exodus side sets)
are dropped, so the boundary surface is the external faces of the volume cells. Every cell type VTK
handles works, quadratic ones included (VTK subdivides them linearly: one level for surfaces). Nothing
here imports ``bpy``.
"""
from __future__ import annotations

import contextlib
import functools
import os
import weakref
from dataclasses import dataclass, field

import numpy as np

from . import fields as fields_mod
from . import mesh as mesh_mod
from .errors import PBVRError


class GeometryError(PBVRError):
    """A geometry request the user can fix (wrong field kind, bad seeds, no 3-D cells)."""


# Termination reasons per line end: VTK's vtkStreamTracer codes, plus DEGENERATE for
# hyperstreamlines (two eigenvalues meet, so the chosen eigenvector is not defined). 0: this end
# was not integrated (single-direction lines).
NOT_INTEGRATED = 0
OUT_OF_DOMAIN = 1
NOT_INITIALIZED = 2
UNEXPECTED_VALUE = 3
OUT_OF_LENGTH = 4
OUT_OF_STEPS = 5
STAGNATION = 6
DEGENERATE = 8
TERMINATION_NAMES = {
    NOT_INTEGRATED: "not integrated", OUT_OF_DOMAIN: "left the mesh", NOT_INITIALIZED: "not initialised",
    UNEXPECTED_VALUE: "unexpected value", OUT_OF_LENGTH: "maximum length", OUT_OF_STEPS: "maximum steps",
    STAGNATION: "zero velocity", DEGENERATE: "degenerate eigenvalues",
}

# Tensor layouts, components and scalars are defined once, in fields.py (shared with the volumes):
# VTK's order of a 6-component symmetric tensor is xx, yy, zz, xy, yz, xz (notch_stress_fixed.vtk's
# `Nodal Stress` fits it; tests/test_geometry.py checks both); 9 components are the full matrix.
SYMMETRIC_ORDER = fields_mod.SYMMETRIC_ORDER
EIGEN_INDEX = fields_mod.EIGEN_INDEX


# -- results ------------------------------------------------------------------------------------
@dataclass
class TriangleMesh:
    """A triangle surface: per-vertex unit normals and scalars, in mesh coordinates."""

    vertices: np.ndarray  # (n, 3) float64
    triangles: np.ndarray  # (m, 3) int64, counter-clockwise seen from where the normals point
    normals: np.ndarray  # (n, 3) float64, unit
    scalars: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (n,) float64

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def triangle_areas(self) -> np.ndarray:
        v, t = self.vertices, self.triangles
        return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)

    @property
    def area(self) -> float:
        return float(self.triangle_areas().sum())


@dataclass
class Polylines:
    """Lines as one point array: line i is ``points[offsets[i]:offsets[i + 1]]``.

    ``attributes`` are per point, ``(n,)`` or ``(n, k)``; ``line_attributes`` per line (``seed_id``
    into the seed array, ``termination_backward`` / ``termination_forward`` reason codes). With both
    directions a line runs from its backward end through the seed to its forward end, and
    ``integration_time`` is negative before the seed.
    """

    points: np.ndarray  # (n, 3) float64
    offsets: np.ndarray  # (k + 1,) int64
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    line_attributes: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_lines(self) -> int:
        return int(len(self.offsets) - 1)

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    def line(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    def line_index(self) -> np.ndarray:
        """(n,) the line each point belongs to."""
        return np.repeat(np.arange(self.n_lines), np.diff(self.offsets))

    def lengths(self) -> np.ndarray:
        """(k,) arc length of each line."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        seg[self.offsets[1:-1] - 1] = 0.0  # no segment from one line's end to the next line's start
        c = np.concatenate([[0.0], np.cumsum(seg)])
        return c[np.maximum(self.offsets[1:] - 1, 0)] - c[self.offsets[:-1]]


def empty_triangle_mesh() -> TriangleMesh:
    return TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), {})


@contextlib.contextmanager
def _vtk_quiet():
    """VTK's console output caught, not printed (yields pyvista's VtkErrorCatcher)."""
    import logging
    import warnings

    from pyvista.core.utilities.observers import VtkErrorCatcher
    from vtkmodules.vtkCommonCore import vtkLogger

    previous = logging.root.manager.disable
    logging.disable(logging.CRITICAL)  # pyvista forwards VTK errors to the root logger
    stderr_level = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)  # and VTK's own logger prints them
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with VtkErrorCatcher(raise_errors=False, send_to_logging=False) as catcher:
                yield catcher
    finally:
        vtkLogger.SetStderrVerbosity(vtkLogger.ConvertToVerbosity(int(stderr_level)))
        logging.disable(previous)


def _quietly(func):
    """Run a VTK pipeline without VTK's console output: degenerate cells make vtkGradientFilter
    and the cell locators print one "Jacobian inverse not found" per cell (bluntfin_tet.vtu has
    such cells); they are harmless here (those cells get no gradient) and would flood the log."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _vtk_quiet():
            return func(*args, **kwargs)

    return wrapper


def _read_file(path: str, output: str = "grid"):
    """A file read by the crash-isolated child reader (:func:`.mesh.read_isolated`, the one the
    volumes use): its grid, or its triangulated surface; a refused or crashing file is one
    GeometryError naming it."""
    try:
        return mesh_mod.read_isolated(path, output)
    except mesh_mod.MeshError as exc:
        raise GeometryError(str(exc)) from None


# -- grids and fields ---------------------------------------------------------------------------
_GRID_OF_MESH: dict[int, tuple[weakref.ref, object]] = {}
_GRID_OF_FILE: dict[tuple[str, float, int], object] = {}
_CACHE_LIMIT = 4


def as_grid(source):
    """The pyvista UnstructuredGrid of 3-D cells behind ``source`` (VolumeMesh, data set or path).

    Rebuilt grids and read files are cached (a VolumeMesh by identity, a file by path, mtime and
    size): several surfaces and lines from one volume read it once.
    """
    import pyvista as pv

    if isinstance(source, mesh_mod.VolumeMesh):
        hit = _GRID_OF_MESH.get(id(source))
        if hit is not None and hit[0]() is source:
            return hit[1]
        grid = _grid_from_volume_mesh(source)
        for k in [k for k, (ref, _) in _GRID_OF_MESH.items() if ref() is None]:
            del _GRID_OF_MESH[k]
        while len(_GRID_OF_MESH) >= _CACHE_LIMIT:
            del _GRID_OF_MESH[next(iter(_GRID_OF_MESH))]
        _GRID_OF_MESH[id(source)] = (weakref.ref(source), grid)
        return grid
    if isinstance(source, (str, os.PathLike)):
        path = os.path.abspath(os.fspath(source))
        if not os.path.isfile(path):
            raise GeometryError(f"{path}: no such file")
        st = os.stat(path)
        key = (path, st.st_mtime, st.st_size)
        if key not in _GRID_OF_FILE:
            data = _read_file(path)
            for old in [k for k in _GRID_OF_FILE if k[0] == path]:
                del _GRID_OF_FILE[old]
            while len(_GRID_OF_FILE) >= _CACHE_LIMIT:
                del _GRID_OF_FILE[next(iter(_GRID_OF_FILE))]
            _GRID_OF_FILE[key] = _volume_cells(data, path)
        return _GRID_OF_FILE[key]
    return _volume_cells(pv.wrap(source), getattr(source, "source", "") or "mesh")


def _grid_from_volume_mesh(mesh):
    import pyvista as pv

    types = list(mesh.cells)
    grid = pv.UnstructuredGrid({t: mesh.cells[t] for t in types}, np.asarray(mesh.points, np.float64))
    for k, v in mesh.point_data.items():
        grid.point_data[k] = v
    if mesh.cell_data:
        order = np.concatenate([mesh.cell_ids[t] for t in types])  # grid cell -> cell in the file
        for k, v in mesh.cell_data.items():
            grid.cell_data[k] = np.asarray(v)[order]
    return grid


def _volume_cells(data, source: str):
    """An UnstructuredGrid holding only the 3-D cells of ``data``."""
    import pyvista as pv
    from vtkmodules.vtkCommonDataModel import vtkCellTypeUtilities

    if isinstance(data, pv.MultiBlock):
        data = data.combine(merge_points=False)
    if not isinstance(data, pv.UnstructuredGrid):
        data = data.cast_to_unstructured_grid()
    types = np.asarray(data.celltypes)
    dims = {int(t): vtkCellTypeUtilities.GetDimension(int(t)) for t in np.unique(types)}
    keep = np.isin(types, [t for t, d in dims.items() if d == 3])
    if not keep.any():
        raise GeometryError(f"{source}: no 3-D cells (found {data.n_cells} cells of dimension "
                            f"{sorted(set(dims.values()))})")
    if not keep.all():
        data = data.extract_cells(np.nonzero(keep)[0])
        for name in ("vtkOriginalCellIds", "vtkOriginalPointIds"):
            data.cell_data.pop(name, None)
            data.point_data.pop(name, None)
    return data


def _bare(grid):
    """A shallow copy of the grid's geometry without data arrays (arrays added to it stay local)."""
    g = grid.copy(deep=False)
    g.clear_data()
    return g


def _describe(grid) -> str:
    parts = []
    for where, data in (("point", grid.point_data), ("cell", grid.cell_data)):
        for name in data.keys():
            a = np.asarray(data[name])
            parts.append(f"{name} ({where}, {1 if a.ndim == 1 else a.shape[1]})")
    return ", ".join(parts) or "none"


def field_array(grid, name: str) -> np.ndarray:
    """A named array as per-point float64 values, ``(n,)`` or ``(n, k)``; a cell array is averaged
    to the points (VTK's vtkCellDataToPointData)."""
    if name in grid.point_data.keys():
        arr = np.asarray(grid.point_data[name])
    elif name in grid.cell_data.keys():
        tmp = _bare(grid)
        tmp.cell_data["_v"] = np.asarray(grid.cell_data[name])
        arr = np.asarray(tmp.cell_data_to_point_data().point_data["_v"])
    else:
        raise GeometryError(f"unknown field {name!r}; available: {_describe(grid)}")
    if not np.issubdtype(arr.dtype, np.number):
        raise GeometryError(f"field {name!r} is not numeric")
    return arr.astype(np.float64, copy=False)


field_label = fields_mod.label


def scalar_of(arr: np.ndarray, name: str, component: str | int | None = None) -> tuple[str, np.ndarray]:
    """(label, (n,) float64) from an (n,) or (n, k) array: every component the volumes accept
    (:func:`.fields.scalar`: values, an index or x/y/z, magnitude, von Mises, eigenvalues);
    ``magnitude`` of a 1-component field is itself."""
    comp, values = fields_mod.scalar(arr, name, component, error=GeometryError)
    return field_label(name, comp), values


def point_scalar(grid, name: str, component: str | int | None = None) -> tuple[str, np.ndarray]:
    """(label, (n_points,) float64): a scalar of a grid field at the grid's points."""
    return scalar_of(field_array(grid, name), name, component)


def fields_with_components(grid, counts: tuple[int, ...]) -> list[str]:
    """Names of the point/cell arrays with one of the given component counts (point arrays first)."""
    out = []
    for data in (grid.point_data, grid.cell_data):
        for name in data.keys():
            a = np.asarray(data[name])
            if np.issubdtype(a.dtype, np.number) and (a.shape[1] if a.ndim == 2 else 1) in counts:
                out.append(name)
    return out


def _cell_arrays(grid) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (n_cells + 1,), connectivity) of the grid's cells."""
    return np.asarray(grid.cell_offsets, np.int64), np.asarray(grid.cell_connectivity, np.int64)


def cell_centroids(grid, ids: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) mean of each cell's nodes, for all cells or the cells ``ids``."""
    off, conn = _cell_arrays(grid)
    pts = np.asarray(grid.points, np.float64)
    if ids is None:
        return np.add.reduceat(pts[conn], off[:-1], axis=0) / np.diff(off)[:, None]
    ids = np.asarray(ids, np.int64)
    sizes = off[ids + 1] - off[ids]
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    nodes = conn[np.repeat(off[ids] - start, sizes) + np.arange(int(sizes.sum()))]
    return np.add.reduceat(pts[nodes], start, axis=0) / sizes[:, None] if len(ids) else np.zeros((0, 3))


def cell_length(grid) -> float:
    """The median cell diagonal (bounding box of the cell's nodes): VTK's 'cell length' unit."""
    off, conn = _cell_arrays(grid)
    p = np.asarray(grid.points, np.float64)[conn]
    d = np.maximum.reduceat(p, off[:-1], axis=0) - np.minimum.reduceat(p, off[:-1], axis=0)
    return float(np.median(np.linalg.norm(d, axis=1)))


# -- surfaces -----------------------------------------------------------------------------------
def _triangles_of(poly):
    """((m, 3) int64 triangles, the triangulated PolyData)."""
    poly = poly.triangulate()
    if poly.GetNumberOfPolys() == 0:
        return np.zeros((0, 3), np.int64), poly
    return np.asarray(poly.regular_faces, np.int64).reshape(-1, 3), poly


def _face_normals(v: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(m, 3) cross products: normal times twice the triangle's area."""
    return np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])


def _vertex_normals(v: np.ndarray, tri: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted mean of the adjacent face normals, unit; ``fallback`` where that is zero."""
    fn = _face_normals(v, tri)
    n = np.stack([np.bincount(tri.ravel(), weights=np.repeat(fn[:, c], 3), minlength=len(v))
                  for c in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1)
    bad = length <= 0
    if bad.any() and fallback is not None:
        n[bad] = fallback[bad]
        length = np.linalg.norm(n, axis=1)
        bad = length <= 0
    n[bad] = (0.0, 0.0, 1.0)
    length[bad] = 1.0
    return n / length[:, None]


def _drop_degenerate(v, tri, arrays: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """Remove triangles with a repeated vertex, then vertices no triangle uses."""
    ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[ok]
    used = np.zeros(len(v), bool)
    used[tri.ravel()] = True
    if used.all():
        return v, tri, arrays
    new_index = np.cumsum(used) - 1
    return v[used], new_index[tri], {k: a[used] for k, a in arrays.items()}


def _all_linear(grid) -> bool:
    from vtkmodules.vtkCommonDataModel import vtkCellTypeUtilities

    return all(vtkCellTypeUtilities.IsLinear(int(t)) for t in np.unique(np.asarray(grid.celltypes)))


def _mostly_inverted(grid) -> bool:
    signed = np.asarray(grid.compute_cell_sizes(length=False, area=False, volume=True).cell_data["Volume"])
    return int(np.sum(signed < 0)) > int(np.sum(signed > 0))


@_quietly
def boundary_surface(mesh, color_by: str | None = None, color_component: str | int | None = None,
                     nonlinear_subdivision: int = 1) -> TriangleMesh:
    """The external faces of the volume cells, triangulated, with outward normals.

    With linear cells each face is oriented away from the centroid of the cell it bounds, so
    inverted cells do not flip it; with quadratic cells (faces subdivided
    ``nonlinear_subdivision`` times) VTK's winding is kept, flipped as a whole when most cells are
    inverted. ``scalars`` holds the colouring field when one is given.
    """
    grid = as_grid(mesh)
    work = _bare(grid)
    label = None
    if color_by:
        label, values = point_scalar(grid, color_by, color_component)
        work.point_data[label] = values
    surf = work.extract_surface(pass_pointid=False, pass_cellid=True, algorithm=None,
                                nonlinear_subdivision=nonlinear_subdivision)
    tri, surf = _triangles_of(surf)
    if len(tri) == 0:
        return empty_triangle_mesh()
    v = np.asarray(surf.points, np.float64)
    if _all_linear(grid):
        # each face away from the centroid of the cell it bounds: right even for inverted cells
        owner = np.asarray(surf.cell_data["vtkOriginalCellIds"], np.int64)[: len(tri)]
        cells, which = np.unique(owner, return_inverse=True)
        outward = v[tri].mean(axis=1) - cell_centroids(grid, cells)[which]
        flip = np.einsum("ij,ij->i", _face_normals(v, tri), outward) < 0
        tri[flip] = tri[flip][:, ::-1]
    elif _mostly_inverted(grid):
        # VTK's subdivided faces of non-linear cells come with ids of intermediate faces, not of
        # cells, so there the winding is VTK's (outward for positively oriented cells), flipped
        # as a whole when most cells are inverted (a file written with the other node order)
        tri = tri[:, ::-1].copy()
    arrays = {label: np.asarray(surf.point_data[label], np.float64)} if label else {}
    v, tri, arrays = _drop_degenerate(v, tri, arrays)
    return TriangleMesh(v, tri, _vertex_normals(v, tri), arrays)


@_quietly
def isosurface(mesh, field_name: str, values, component: str | int | None = None,
               color_by: str | None = None, color_component: str | int | None = None) -> TriangleMesh:
    """The surfaces where the field equals each of ``values`` (VTK's contour filter, on every cell
    type it handles; a cell field is averaged to the points first).

    Normals point towards decreasing field values, i.e. out of the region above the value (out of
    a density blob), taken from the field's gradient (vtkGradientFilter); triangles are wound to
    match. ``scalars`` holds the contoured field and, if given, the colouring field.
    """
    vals = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    if vals.size == 0 or not np.all(np.isfinite(vals)):
        raise GeometryError(f"isosurface values must be finite numbers, not {list(vals)}")
    grid = as_grid(mesh)
    label, f = point_scalar(grid, field_name, component)
    work = _bare(grid)
    work.point_data["_iso"] = f
    work = work.compute_derivative(scalars="_iso", gradient="_grad")
    color_label = None
    if color_by:
        color_label, cvals = point_scalar(grid, color_by, color_component)
        if color_label != label:
            work.point_data[color_label] = cvals
    surf = work.contour(isosurfaces=[float(x) for x in vals], scalars="_iso", compute_scalars=True,
                        method="contour")
    tri, surf = _triangles_of(surf)
    if len(tri) == 0:
        return empty_triangle_mesh()
    v = np.asarray(surf.points, np.float64)
    grad = np.asarray(surf.point_data["_grad"], np.float64)
    flip = np.einsum("ij,ij->i", _face_normals(v, tri), grad[tri].sum(axis=1)) > 0
    tri[flip] = tri[flip][:, ::-1]
    arrays = {label: np.asarray(surf.point_data["_iso"], np.float64), "_grad": grad}
    if color_label and color_label != label:
        arrays[color_label] = np.asarray(surf.point_data[color_label], np.float64)
    v, tri, arrays = _drop_degenerate(v, tri, arrays)
    grad = arrays.pop("_grad")
    return TriangleMesh(v, tri, _vertex_normals(v, tri, fallback=-grad), arrays)


# -- seeds --------------------------------------------------------------------------------------
def _vec3(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeometryError(f"{what} must be 3 finite numbers, not {x!r}")
    return a


def _count(count) -> int:
    if int(count) < 1:
        raise GeometryError(f"the seed count must be at least 1, not {count}")
    return int(count)


def check_seeds(seeds) -> np.ndarray:
    """A point cloud as seeds: ``(n, 3)`` finite float64."""
    s = np.asarray(seeds, dtype=np.float64)
    if s.ndim == 1 and s.size == 3:
        s = s[None, :]
    if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
        raise GeometryError(f"seeds must be an (n, 3) array of points, not shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise GeometryError("seeds must be finite")
    return s


def line_seeds(p0, p1, count: int) -> np.ndarray:
    """``count`` points evenly spaced from p0 to p1 (both ends included)."""
    p0, p1 = _vec3(p0, "the line start"), _vec3(p1, "the line end")
    n = _count(count)
    t = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    return p0 + t[:, None] * (p1 - p0)


def _basis(normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, n): unit n and two unit axes across it, u × v = n; for an axis-aligned n the other
    two axes in cyclic order (n = z gives u = x, v = y)."""
    n = _vec3(normal, "the normal")
    length = np.linalg.norm(n)
    if length == 0:
        raise GeometryError("the normal must not be zero")
    n = n / length
    e = np.eye(3)[(int(np.argmax(np.abs(n))) + 1) % 3]
    u = e - (e @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u), n


def plane_seeds(center, normal, size, count: int) -> np.ndarray:
    """A k × k grid (k = round(√count), so k² points) on the square of edge ``size`` centred at
    ``center`` across ``normal``; ``size`` may be (width along u, height along v) of
    :func:`_basis` (for normal z: along x and y)."""
    c = _vec3(center, "the plane centre")
    u, v, _ = _basis(normal)
    w, h = (float(size), float(size)) if np.ndim(size) == 0 else map(float, size)
    k = max(1, int(round(np.sqrt(_count(count)))))
    t = (np.arange(k) + 0.5) / k - 0.5
    a, b = np.meshgrid(t * w, t * h, indexing="ij")
    return c + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v


def sphere_seeds(center, radius: float, count: int, seed: int = 0, surface: bool = False) -> np.ndarray:
    """``count`` points uniform in the ball (or on its surface), reproducibly from ``seed`` (like
    ParaView's point-cloud seed source)."""
    c = _vec3(center, "the sphere centre")
    if not float(radius) > 0:
        raise GeometryError(f"the sphere radius must be positive, not {radius}")
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((_count(count), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = float(radius) * (1.0 if surface else rng.random(len(d))[:, None] ** (1.0 / 3.0))
    return c + r * d


def cell_seeds(mesh, count: int, seed: int = 0) -> np.ndarray:
    """The centroids of ``count`` cells drawn at random (without repeats while there are enough)."""
    centroids = cell_centroids(as_grid(mesh))
    rng = np.random.default_rng(seed)
    n = _count(count)
    idx = rng.choice(len(centroids), size=n, replace=n > len(centroids))
    return centroids[np.sort(idx)]


# -- lines: shared ------------------------------------------------------------------------------
def _join_directions(points, seed_id, time, reason_backward, reason_forward, attributes) -> Polylines:
    """Polylines from point records (seed, signed time), one line per seed ordered by time.

    Backward points carry negative times, so sorting by (seed, time) lays each line out from its
    backward end through the seed to its forward end; the seed, present in both halves, is kept once.
    """
    order = np.lexsort((time, seed_id))
    s, t = seed_id[order], time[order]
    dup = np.zeros(len(order), bool)
    dup[1:] = (s[1:] == s[:-1]) & (t[1:] == t[:-1])
    order, s = order[~dup], s[~dup]
    starts = np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]])) if len(s) else np.zeros(0, np.int64)
    offsets = np.concatenate([starts, [len(s)]]).astype(np.int64)
    sizes = np.diff(offsets)
    keep_line = sizes >= 2
    if not keep_line.all():  # a seed that could not move makes no line
        keep_pt = np.repeat(keep_line, sizes)
        order, s = order[keep_pt], s[keep_pt]
        offsets = np.concatenate([[0], np.cumsum(sizes[keep_line])]).astype(np.int64)
    line_seed = s[offsets[:-1]]
    return Polylines(
        points=np.asarray(points, np.float64)[order],
        offsets=offsets,
        attributes={k: np.asarray(a)[order] for k, a in attributes.items()},
        line_attributes={"seed_id": line_seed.astype(np.int64),
                         "termination_backward": reason_backward[line_seed].astype(np.int64),
                         "termination_forward": reason_forward[line_seed].astype(np.int64)},
    )


def _directions(direction: str) -> tuple[bool, bool]:
    d = direction.lower()
    if d not in ("both", "forward", "backward"):
        raise GeometryError(f"direction must be both, forward or backward, not {direction!r}")
    return d in ("both", "backward"), d in ("both", "forward")


def _max_length(grid, max_length) -> float:
    if max_length is None or max_length <= 0:
        return 4.0 * float(grid.length)  # pyvista's default: four box diagonals per direction
    return float(max_length)


# -- streamlines --------------------------------------------------------------------------------
INTEGRATORS = {"RK2": 2, "RK4": 4, "RK45": 45}


@_quietly
def streamlines(mesh, vector_name: str, seeds, *, integrator: str = "RK45", direction: str = "both",
                initial_step: float = 0.2, min_step: float = 0.01, max_step: float = 0.5,
                step_unit: str = "cell", max_length: float | None = None, max_steps: int = 2000,
                terminal_speed: float = 1e-12, max_error: float = 1e-6, locator: str = "cell",
                fields: list[str] | None = None) -> Polylines:
    """Streamlines of a 3-component field through VTK's stream tracer (vtkStreamTracer via pyvista
    ``streamlines_from_source``). Cells are found with a static cell locator (``locator='cell'``,
    robust on concave meshes) or by jump-and-walk from the nearest point (``'point'``, ParaView's
    default; the lines agree to 0.03% in total length on bluntfin_tet and disk_out_ref, it is
    2.6× faster on the first and 1.4× slower on the second).

    Steps are in cell lengths (``step_unit='cell'``, VTK's unit: the local cell diagonal) or in
    mesh units (``'length'``); RK45 adapts the step between ``min_step`` and ``max_step`` to
    ``max_error``. A line ends when it leaves the mesh, its speed falls below ``terminal_speed``,
    or after ``max_length`` (per direction; default four box diagonals) or ``max_steps``. Seeds
    outside the mesh make no line. Attributes: the vector, ``<vector>_magnitude``,
    ``integration_time`` and every other point field (or those in ``fields``), interpolated.
    """
    import pyvista as pv

    grid = as_grid(mesh)
    seeds = check_seeds(seeds)
    vec = field_array(grid, vector_name)
    if vec.ndim != 2 or vec.shape[1] != 3:
        raise GeometryError(f"field {vector_name!r} is not a 3-component vector field; vector fields: "
                            f"{', '.join(fields_with_components(grid, (3,))) or 'none'}")
    if integrator.upper() not in INTEGRATORS:
        raise GeometryError(f"integrator must be one of {', '.join(INTEGRATORS)}, not {integrator!r}")
    unit = {"cell": "cl", "length": "l"}.get(step_unit)
    if unit is None:
        raise GeometryError(f"step_unit must be cell or length, not {step_unit!r}")
    if locator not in ("cell", "point"):
        raise GeometryError(f"locator must be cell or point, not {locator!r}")
    if not 0 < min_step <= initial_step <= max_step:
        raise GeometryError(f"steps must satisfy 0 < min ({min_step}) <= initial ({initial_step}) "
                            f"<= max ({max_step})")
    if int(max_steps) < 1:
        raise GeometryError(f"max_steps must be at least 1, not {max_steps}")
    backward, forward = _directions(direction)
    work = _bare(grid)
    work.point_data[vector_name] = vec
    names = [n for n in (fields if fields is not None else grid.point_data.keys()) if n != vector_name]
    for n in names:
        work.point_data[n] = field_array(grid, n)
    out = work.streamlines_from_source(
        pv.PolyData(seeds), vectors=vector_name, integrator_type=INTEGRATORS[integrator.upper()],
        integration_direction=direction.lower(), initial_step_length=float(initial_step),
        step_unit=unit, min_step_length=float(min_step), max_step_length=float(max_step),
        max_steps=int(max_steps), terminal_speed=float(terminal_speed), max_error=float(max_error),
        compute_vorticity=False, interpolator_type=locator, max_length=_max_length(grid, max_length))
    n_seeds = len(seeds)
    none = np.full(n_seeds, NOT_INTEGRATED, np.int64)
    if out.n_points == 0 or out.n_lines == 0:
        return _join_directions(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), none, none,
                                {vector_name: np.zeros((0, 3)), f"{vector_name}_magnitude": np.zeros(0),
                                 "integration_time": np.zeros(0)})
    from vtkmodules.util.numpy_support import vtk_to_numpy

    lines = out.GetLines()
    off = vtk_to_numpy(lines.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(lines.GetConnectivityArray()).astype(np.int64)
    sizes = np.diff(off)
    time = np.asarray(out.point_data["IntegrationTime"], np.float64)
    cell_seed = np.asarray(out.cell_data["SeedIds"], np.int64)[: len(sizes)]
    cell_reason = np.asarray(out.cell_data["ReasonForTermination"], np.int64)[: len(sizes)]
    nonempty = sizes > 0
    tmin = np.full(len(sizes), 0.0)
    tmin[nonempty] = np.minimum.reduceat(time[conn], off[:-1][nonempty]) if nonempty.any() else 0.0
    is_back = tmin < 0 if forward else np.ones(len(sizes), bool)
    reason_b, reason_f = none.copy(), none.copy()
    reason_b[cell_seed[is_back]] = cell_reason[is_back]
    reason_f[cell_seed[~is_back]] = cell_reason[~is_back]
    # a half line VTK did not output (it could not take one step) keeps NOT_INTEGRATED
    pt_seed = np.repeat(cell_seed, sizes)
    attributes = {vector_name: np.asarray(out.point_data[vector_name], np.float64)[conn]}
    attributes[f"{vector_name}_magnitude"] = np.linalg.norm(attributes[vector_name], axis=1)
    attributes["integration_time"] = time[conn]
    for n in names:
        if n in out.point_data.keys():
            attributes[n] = np.asarray(out.point_data[n], np.float64)[conn]
    pts = np.asarray(out.points, np.float64)[conn]
    return _join_directions(pts, pt_seed, time[conn], reason_b, reason_f, attributes)


# -- tensors ------------------------------------------------------------------------------------
def symmetric_matrices(t: np.ndarray) -> np.ndarray:
    """(n, 3, 3) symmetric matrices from (n, 6) or (n, 9) tensors (:func:`.fields.symmetric_matrices`)."""
    return fields_mod.symmetric_matrices(t, error=GeometryError)


eigen = fields_mod.eigen


class PointProbe:
    """Interpolate a grid's point arrays at many points in one VTK call (vtkProbeFilter with a
    static cell locator built once), for integrators that move every seed at each step."""

    def __init__(self, grid, names: list[str]):
        from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator
        from vtkmodules.vtkFiltersCore import vtkProbeFilter

        self.names = list(names)
        self.source = _bare(grid)
        for n in self.names:
            self.source.point_data[n] = field_array(grid, n)
        self.locator = vtkStaticCellLocator()
        self.locator.SetDataSet(self.source)
        self.locator.BuildLocator()
        self.filter = vtkProbeFilter()
        self.filter.SetSourceData(self.source)
        self.filter.SetCellLocator(self.locator)
        self.filter.PassPointArraysOff()
        self.filter.PassCellArraysOff()
        self.filter.PassFieldArraysOff()

    def __call__(self, points: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """({name: (n,) or (n, k) float64}, (n,) bool inside a cell)."""
        from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkPolyData

        p = np.ascontiguousarray(points, dtype=np.float64)
        if len(p) == 0:
            return {n: np.zeros((0,) + np.asarray(self.source.point_data[n]).shape[1:]) for n in self.names}, \
                np.zeros(0, bool)
        vp = vtkPoints()
        vp.SetData(numpy_to_vtk(p, deep=False))
        pd = vtkPolyData()
        pd.SetPoints(vp)
        self.filter.SetInputData(pd)
        self.filter.Update()
        out = self.filter.GetOutput().GetPointData()
        valid = vtk_to_numpy(out.GetArray(self.filter.GetValidPointMaskArrayName())).astype(bool)
        values = {n: vtk_to_numpy(out.GetArray(n)).astype(np.float64) for n in self.names}
        self.filter.SetInputData(vtkPolyData())  # drop the reference to p
        return values, valid


# -- hyperstreamlines ---------------------------------------------------------------------------
@_quietly
def hyperstreamlines(mesh, tensor_name: str, seeds, eigen_vector: str = "major", *,
                     direction: str = "both", step_length: float = 0.2, step_unit: str = "cell",
                     max_length: float | None = None, max_steps: int = 2000,
                     degenerate_tolerance: float = 1e-3, max_turn: float = 45.0,
                     fields: list[str] | None = None, progress=None) -> Polylines:
    """Lines tangent to one eigenvector field of a symmetric 3×3 tensor (hyperstreamlines without
    the tube cross-section): classic RK4 on the unit eigenvector, all seeds and both directions at
    once, the tensor interpolated with one vtkProbeFilter call per stage.

    Eigenvectors have no sign, so each stage's eigenvector is flipped to agree with the previous
    step's direction. A step that leaves the mesh is halved (down to 1/16 of the step, which brings
    the line to within that of the boundary) before the line ends there; a line also ends where the
    chosen eigenvalue is within ``degenerate_tolerance`` × max|λ| of a neighbour (the direction is
    undefined there). Sorted eigenvalues only touch, so a line usually steps across such a point
    instead of onto it, and the eigenvector it follows jumps there: a step in which some stage's
    eigenvector turns by more than ``max_turn`` degrees from the previous direction is halved like
    one that leaves the mesh, and the line ends (DEGENERATE) when it still turns at 1/16 of the
    step. It also ends at ``max_length`` (per direction; default four box diagonals) or after
    ``max_steps``. ``step_length`` is in median cell diagonals (``step_unit='cell'``) or in mesh
    units (``'length'``). ``integration_time`` is the signed arc length from the seed.

    Attributes: the tensor, ``eigenvalue`` (the chosen one), ``eigenvalues`` (λ1 ≥ λ2 ≥ λ3),
    ``eigenvector`` (unit, along the line), ``integration_time`` and the other point fields.
    """
    if eigen_vector not in EIGEN_INDEX:
        raise GeometryError(f"eigen must be major, medium or minor, not {eigen_vector!r}")
    grid = as_grid(mesh)
    seeds = check_seeds(seeds)
    tensor = field_array(grid, tensor_name)
    if tensor.ndim != 2 or tensor.shape[1] not in (6, 9):
        raise GeometryError(f"field {tensor_name!r} is not a tensor (6 or 9 components); tensor fields: "
                            f"{', '.join(fields_with_components(grid, (6, 9))) or 'none'}")
    backward, forward = _directions(direction)
    if step_unit not in ("cell", "length"):
        raise GeometryError(f"step_unit must be cell or length, not {step_unit!r}")
    if not step_length > 0:
        raise GeometryError(f"step_length must be positive, not {step_length}")
    if int(max_steps) < 1:
        raise GeometryError(f"max_steps must be at least 1, not {max_steps}")
    h0 = float(step_length) * (cell_length(grid) if step_unit == "cell" else 1.0)
    h_min = h0 / 16.0
    cos_turn = float(np.cos(np.radians(max_turn)))
    length_cap = _max_length(grid, max_length)
    which = EIGEN_INDEX[eigen_vector]
    probe = PointProbe(grid, [tensor_name])

    def direction_at(x, ref):
        """Aligned unit eigenvector, usable mask (inside, finite, no sharp turn from ref), outside
        mask, degenerate mask at points x."""
        vals, inside = probe(x)
        t = vals[tensor_name]
        finite = np.all(np.isfinite(t), axis=1)
        t = np.where(finite[:, None], t, 0.0)
        w, v = eigen(t)
        e = v[:, :, which]
        cos = np.einsum("ij,ij->i", e, ref)
        e = np.where((cos < 0)[:, None], -e, e)
        scale = np.abs(w).max(axis=1)
        gaps = np.abs(np.diff(w, axis=1))  # λ1-λ2, λ2-λ3
        gap = {0: gaps[:, 0], 1: gaps.min(axis=1), 2: gaps[:, 1]}[which]
        degenerate = (scale <= 0) | (gap <= degenerate_tolerance * scale)
        outside = ~(inside & finite)
        return e, ~outside & (np.abs(cos) >= cos_turn), outside, degenerate

    n_seeds = len(seeds)
    e0, _, outside0, degenerate0 = direction_at(seeds, np.tile([1.0, 0.0, 0.0], (n_seeds, 1)))
    inside0 = ~outside0
    start = inside0 & ~degenerate0
    reason = {True: np.full(n_seeds, NOT_INTEGRATED, np.int64), False: np.full(n_seeds, NOT_INTEGRATED, np.int64)}
    reason[True][inside0 & degenerate0] = reason[False][inside0 & degenerate0] = DEGENERATE
    reason[True][~inside0] = reason[False][~inside0] = OUT_OF_DOMAIN
    # tracers: one per seed and direction; sign -1 integrates backward
    signs = [s for s, on in ((-1.0, backward), (1.0, forward)) if on]
    tr_seed = np.concatenate([np.flatnonzero(start)] * len(signs))
    tr_sign = np.concatenate([np.full(int(start.sum()), s) for s in signs])
    x = seeds[tr_seed].copy()
    k1 = e0[tr_seed] * tr_sign[:, None]
    ref = k1.copy()
    h = np.full(len(x), h0)
    arc = np.zeros(len(x))
    steps = np.zeros(len(x), np.int64)
    alive = np.ones(len(x), bool)
    end_reason = np.full(len(x), NOT_INTEGRATED, np.int64)
    rec_tracer = [np.arange(len(x))]  # the seed point of every tracer (duplicates merge on joining)
    rec_x, rec_arc, rec_dir = [x.copy()], [np.zeros(len(x))], [k1.copy()]

    iteration, max_iterations = 0, 8 * int(max_steps) + 64
    while alive.any() and iteration < max_iterations:
        iteration += 1
        a = np.flatnonzero(alive)
        xa, ka, ra = x[a], k1[a], ref[a]
        hh = np.minimum(h[a], length_cap - arc[a])[:, None]
        k2, ok2, out2, _ = direction_at(xa + 0.5 * hh * ka, ra)
        k3, ok3, out3, _ = direction_at(xa + 0.5 * hh * k2, ra)
        k4, ok4, out4, _ = direction_at(xa + hh * k3, ra)
        step = (ka + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        step_norm = np.linalg.norm(step, axis=1)
        cand = xa + hh * step
        new_dir = step / np.maximum(step_norm, 1e-300)[:, None]
        kc, okc, outc, degc = direction_at(cand, ra)
        ok = ok2 & ok3 & ok4 & okc
        left = out2 | out3 | out4 | outc
        # rejected steps (leaving the mesh, or turning sharply): halve, or end there
        bad = ~ok
        h[a[bad]] *= 0.5
        gone = bad & (h[a] < h_min)
        ended = a[gone]
        alive[ended] = False
        end_reason[ended] = np.where(left[gone], OUT_OF_DOMAIN, DEGENERATE)
        good = ok
        g = a[good]
        x[g], k1[g], ref[g] = cand[good], kc[good], new_dir[good]
        arc[g] += hh[good, 0]  # the parameter of a unit direction field is the arc length
        steps[g] += 1
        h[g] = np.minimum(2.0 * h[g], h0)
        rec_tracer.append(g)
        rec_x.append(cand[good])
        rec_arc.append(arc[g].copy())
        rec_dir.append(kc[good])
        for mask, why in ((degc[good], DEGENERATE), (arc[g] >= length_cap * (1 - 1e-12), OUT_OF_LENGTH),
                          (steps[g] >= max_steps, OUT_OF_STEPS)):
            end = g[mask & alive[g]]
            alive[end], end_reason[end] = False, why
        if progress is not None:
            progress(max(float(steps.max(initial=0)) / max_steps, 1.0 - alive.mean() if len(alive) else 1.0))
    alive_left = np.flatnonzero(alive)
    end_reason[alive_left] = OUT_OF_STEPS

    for s in signs:
        sel = tr_sign == s
        reason[s > 0][tr_seed[sel]] = end_reason[sel]
    t_idx = np.concatenate(rec_tracer)
    pts = np.concatenate(rec_x) if rec_x else np.zeros((0, 3))
    sgn = tr_sign[t_idx]
    signed_arc = np.concatenate(rec_arc) * sgn
    along = np.concatenate(rec_dir) * sgn[:, None]  # eigenvector pointing along the joined line
    lines = _join_directions(pts, tr_seed[t_idx], signed_arc, reason[False], reason[True],
                             {"integration_time": signed_arc, "eigenvector": along})
    # attributes at the final points: one probe of everything
    names = [n for n in (fields if fields is not None else grid.point_data.keys()) if n != tensor_name]
    values, _ = PointProbe(grid, [tensor_name] + names)(lines.points)
    w, _ = eigen(values[tensor_name]) if lines.n_points else (np.zeros((0, 3)), None)
    lines.attributes[tensor_name] = values[tensor_name]
    lines.attributes["eigenvalues"] = w
    lines.attributes["eigenvalue"] = w[:, which].copy()
    for n in names:
        lines.attributes[n] = values[n]
    return lines


def surface_from_file(path: str) -> TriangleMesh:
    """A triangle surface from any file pyvista reads (its surface, triangulated, read and
    triangulated in the child reader: a file that crashes VTK is an error, not a crash), for
    ``python -m pbvr render --surface FILE``: vertices in the file's coordinates, area-weighted
    vertex normals."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise GeometryError(f"{path}: no such file")
    arrays = _read_file(path, "surface")
    tri = np.asarray(arrays["triangles"], np.int64).reshape(-1, 3)
    if len(tri) == 0:
        raise GeometryError(f"{path}: no surface triangles")
    v = np.asarray(arrays["points"], dtype=np.float64).reshape(-1, 3)
    return TriangleMesh(vertices=v, triangles=tri, normals=_vertex_normals(v, tri))
