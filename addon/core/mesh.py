"""Volume meshes: reading with pyvista, the cell arrays per type, scalar fields, the import cache.

A :class:`VolumeMesh` keeps the points in float64 and the cells as one ``(n_cells, n_nodes)``
connectivity array per VTK cell type, which is the layout every vectorised pass below works on
(all cells of one type at once). Nothing here imports ``bpy``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from . import cells as cellmod


class MeshError(ValueError):
    """A mesh or field problem the user can fix (bad file, unknown field, no volume cells)."""


@dataclass
class ScalarField:
    """A scalar chosen from a mesh array: per point (``association='point'``) or per cell."""

    name: str
    component: str  # "magnitude", "0", "1", ... or "" for a 1-component array
    association: str  # "point" | "cell"
    values: np.ndarray  # float64, (n_points,) or (n_cells_total,)

    @property
    def range(self) -> tuple[float, float]:
        finite = self.values[np.isfinite(self.values)]
        if finite.size == 0:
            raise MeshError(f"field {self.name!r} has no finite value")
        return float(finite.min()), float(finite.max())


@dataclass
class VolumeMesh:
    """An unstructured volume mesh: float64 points, cells grouped by VTK type, data arrays."""

    points: np.ndarray  # (n_points, 3) float64
    cells: dict[int, np.ndarray]  # VTK cell type -> (n_cells, n_nodes) int64
    cell_ids: dict[int, np.ndarray]  # VTK cell type -> index of each cell in the source file
    point_data: dict[str, np.ndarray] = field(default_factory=dict)
    cell_data: dict[str, np.ndarray] = field(default_factory=dict)
    ignored_cells: dict[str, int] = field(default_factory=dict)  # type name -> count
    source: str = ""

    @property
    def n_cells(self) -> int:
        return int(sum(len(c) for c in self.cells.values()))

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): min and max corner of the points used by volume cells."""
        used = np.unique(np.concatenate([c.ravel() for c in self.cells.values()]))
        p = self.points[used]
        return np.array([p.min(axis=0), p.max(axis=0)])

    @property
    def center(self) -> np.ndarray:
        """The float64 centre every GPU coordinate is taken relative to (PBVR.md §7)."""
        b = self.bounds
        return 0.5 * (b[0] + b[1])

    def default_unit_length(self) -> float:
        """About one cell: the box diagonal over the cube root of the cell count (like ParaView's
        default scalar opacity unit distance, which follows the mean cell size)."""
        b = self.bounds
        diag = float(np.linalg.norm(b[1] - b[0])) or 1.0
        return diag / max(self.n_cells, 1) ** (1.0 / 3.0)

    def field_names(self) -> list[str]:
        return sorted(set(self.point_data) | set(self.cell_data))

    def describe_fields(self) -> str:
        parts = []
        for name in self.field_names():
            arr = self.point_data.get(name, self.cell_data.get(name))
            where = "point" if name in self.point_data else "cell"
            ncomp = 1 if arr.ndim == 1 else arr.shape[1]
            parts.append(f"{name} ({where}, {ncomp} component{'s' if ncomp > 1 else ''})")
        return ", ".join(parts) if parts else "none"

    def scalar_field(self, name: str, component: str | int | None = None) -> ScalarField:
        """Pick a scalar: a 1-component array, one component of a vector, or its magnitude."""
        if name in self.point_data:
            arr, assoc = self.point_data[name], "point"
        elif name in self.cell_data:
            arr, assoc = self.cell_data[name], "cell"
        else:
            raise MeshError(f"unknown field {name!r}; available: {self.describe_fields()}")
        arr = np.asarray(arr)
        if not np.issubdtype(arr.dtype, np.number):
            raise MeshError(f"field {name!r} is not numeric")
        arr = arr.astype(np.float64, copy=False)
        comp = "" if component is None else str(component)
        if arr.ndim == 1:
            if comp not in ("", "0", "magnitude"):
                raise MeshError(f"field {name!r} has one component; component {comp!r} does not exist")
            return ScalarField(name, "", assoc, arr)
        ncomp = arr.shape[1]
        if comp in ("", "magnitude"):
            return ScalarField(name, "magnitude", assoc, np.linalg.norm(arr, axis=1))
        if not comp.lstrip("-").isdigit() or not 0 <= int(comp) < ncomp:
            raise MeshError(
                f"field {name!r} has {ncomp} components; use magnitude or 0..{ncomp - 1}, not {comp!r}"
            )
        return ScalarField(name, comp, assoc, np.ascontiguousarray(arr[:, int(comp)]))

    def default_field(self) -> str:
        names = list(self.point_data) + list(self.cell_data)
        if not names:
            raise MeshError("the mesh has no data arrays to render")
        return names[0]


def from_pyvista(grid, source: str = "") -> VolumeMesh:
    """Split a pyvista/VTK dataset into per-type connectivity arrays (vectorised, no cell loop)."""
    import pyvista as pv

    if isinstance(grid, pv.MultiBlock):
        grid = grid.combine(merge_points=False)
    if not isinstance(grid, pv.UnstructuredGrid):
        grid = grid.cast_to_unstructured_grid()
    if grid.n_cells == 0:
        raise MeshError(f"{source or 'mesh'}: the mesh is empty (no cells)")
    types = np.asarray(grid.celltypes)
    offsets = np.asarray(grid.cell_offsets if hasattr(grid, "cell_offsets") else grid.offset)
    conn = np.asarray(grid.cell_connectivity)
    cells: dict[int, np.ndarray] = {}
    cell_ids: dict[int, np.ndarray] = {}
    ignored: dict[str, int] = {}
    for t in np.unique(types):
        t = int(t)
        idx = np.nonzero(types == t)[0]
        ctype = cellmod.CELL_TYPES.get(t)
        if ctype is None:
            ignored[cellmod.vtk_type_name(t)] = int(idx.size)
            continue
        starts = offsets[idx]
        if np.any(offsets[idx + 1] - starts != ctype.n_nodes):
            ignored[cellmod.vtk_type_name(t)] = int(idx.size)
            continue
        cells[t] = conn[starts[:, None] + np.arange(ctype.n_nodes)[None, :]].astype(np.int64)
        cell_ids[t] = idx
    if not cells:
        found = ", ".join(f"{k} ({v})" for k, v in sorted(ignored.items()))
        raise MeshError(
            f"{source or 'mesh'}: no supported volume cells; found {found}; "
            f"supported: {', '.join(c.name for c in cellmod.CELL_TYPES.values())}"
        )
    point_data = {k: np.asarray(grid.point_data[k]) for k in grid.point_data.keys()}
    cell_data = {k: np.asarray(grid.cell_data[k]) for k in grid.cell_data.keys()}
    for d in (point_data, cell_data):
        for k in [k for k, v in d.items() if not np.issubdtype(v.dtype, np.number) or v.ndim > 2]:
            del d[k]
    return VolumeMesh(
        points=np.asarray(grid.points, dtype=np.float64),
        cells=cells,
        cell_ids=cell_ids,
        point_data=point_data,
        cell_data=cell_data,
        ignored_cells=ignored,
        source=source,
    )


def _read_quietly(path: str):
    """pv.read with VTK's errors caught instead of printed: a broken file is one MeshError
    naming the file and VTK's first complaint (truncated XML, bad header, ...)."""
    import logging
    import warnings

    import pyvista as pv
    from pyvista.core.utilities.observers import VtkErrorCatcher
    from vtkmodules.vtkCommonCore import vtkLogger

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    logging.disable(logging.CRITICAL)  # pyvista's readers log VTK errors to the root logger
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with VtkErrorCatcher(raise_errors=False, send_to_logging=False) as catcher:
                try:
                    grid = pv.read(path)
                except Exception as exc:  # pyvista/VTK raise many kinds; say which file and why
                    raise MeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    finally:
        logging.disable(logging.NOTSET)
    errors = [str(e) for e in catcher.events if "ERROR" in str(e).upper()]
    if errors:
        detail = errors[0].strip().splitlines()[-1].split("): ", 1)[-1].strip()
        raise MeshError(f"{path}: cannot read mesh (VTK: {detail})")
    if grid is None:
        raise MeshError(f"{path}: cannot read mesh (the reader returned nothing)")
    return grid


_CACHE: dict[tuple[str, float, int], VolumeMesh] = {}
_CACHE_LIMIT = 4


def read_mesh(path: str | os.PathLike) -> VolumeMesh:
    """Read a volume mesh with pyvista, cached in memory by (absolute path, mtime, size)."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.exists(path):
        raise MeshError(f"{path}: no such file")
    if os.path.isdir(path):
        raise MeshError(f"{path}: is a directory, not a mesh file")
    st = os.stat(path)
    key = (path, st.st_mtime, st.st_size)
    if key in _CACHE:
        return _CACHE[key]
    grid = _read_quietly(path)
    mesh = from_pyvista(grid, source=path)
    for old in [k for k in _CACHE if k[0] == path]:
        del _CACHE[old]
    while len(_CACHE) >= _CACHE_LIMIT:
        del _CACHE[next(iter(_CACHE))]
    _CACHE[key] = mesh
    return mesh


def clear_cache() -> None:
    _CACHE.clear()
