"""Volume meshes: reading with pyvista, the cell arrays per type, scalar fields, the import cache.

A :class:`VolumeMesh` keeps the points in float64 and the cells as one ``(n_cells, n_nodes)``
connectivity array per VTK cell type, which is the layout every vectorised pass below works on
(all cells of one type at once). Nothing here imports ``bpy``.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field

import numpy as np

from . import cells as cellmod
from . import fields
from .errors import PBVRError


class MeshError(PBVRError):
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


TENSOR_SCALARS = fields.TENSOR_SCALARS
COORDINATES = "Coordinates"  # a point field every mesh has: the node positions
tensor_matrices = fields.symmetric_matrices  # the definitions live in fields.py, shared with geometry
tensor_scalar = fields.tensor_scalar


@dataclass
class VolumeMesh:
    """An unstructured volume mesh: float64 points, cells grouped by VTK type, data arrays."""

    points: np.ndarray  # (n_points, 3) float64
    cells: dict[int, np.ndarray]  # VTK cell type -> (n_cells, n_nodes) int64
    cell_ids: dict[int, np.ndarray]  # VTK cell type -> index of each cell in the source file
    point_data: dict[str, np.ndarray] = field(default_factory=dict)
    cell_data: dict[str, np.ndarray] = field(default_factory=dict)
    ignored_cells: dict[str, int] = field(default_factory=dict)  # type name -> count
    # polyhedra and prisms split into tetrahedra when read (type name -> cells, tetrahedra,
    # degenerate, inverted, folded): their tetrahedra are in cells[TETRA]
    decomposed: dict[str, dict] = field(default_factory=dict)
    source: str = ""
    time_values: list = field(default_factory=list)  # of the file, when it has time steps
    step: int = 0  # the time step these arrays are
    blocks: list = field(default_factory=list)  # a multi-block file's block names ('/'-separated)

    @property
    def n_cells(self) -> int:
        return int(sum(len(c) for c in self.cells.values()))

    @property
    def n_source_cells(self) -> int:
        """Cells as the file has them (a decomposed polyhedron counts once)."""
        return self.n_cells - sum(d["tetrahedra"] - d["cells"] for d in self.decomposed.values())

    def cell_counts(self) -> dict[str, int]:
        """Cells per VTK type name as the file has them (polyhedra and prisms as themselves)."""
        out = {cellmod.vtk_type_name(t): len(c) for t, c in self.cells.items()}
        tet = cellmod.vtk_type_name(cellmod.VTK_TETRA)
        for k, d in self.decomposed.items():
            out[tet] -= d["tetrahedra"]
            out[k] = d["cells"]
        return {k: v for k, v in out.items() if v}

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
        return diag / max(self.n_source_cells, 1) ** (1.0 / 3.0)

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

    def field_table(self) -> list[dict]:
        """Every field with where it lives, its component count and the range of each scalar it
        gives (:func:`.fields.components_of`: the value, or magnitude, components and tensor
        scalars), non-finite values left out; a component without a finite value has no range."""
        rows = []
        for name in self.field_names():
            arr = self.point_data.get(name, self.cell_data.get(name))
            ncomp = 1 if arr.ndim == 1 else int(arr.shape[1])
            ranges = {}
            for comp in fields.components_of(ncomp):
                try:
                    ranges[comp or "value"] = [float(v) for v in self.scalar_field(name, comp or None).range]
                except (MeshError, ValueError):  # no finite value
                    ranges[comp or "value"] = None
            rows.append({"name": name, "association": "point" if name in self.point_data else "cell",
                         "components": ncomp, "ranges": ranges})
        return rows

    def scalar_field(self, name: str, component: str | int | None = None) -> ScalarField:
        """Pick a scalar: a 1-component array, one component of a vector or tensor, its magnitude,
        or a tensor's von Mises stress or eigenvalue (:func:`.fields.scalar`)."""
        if name in self.point_data:
            arr, assoc = self.point_data[name], "point"
        elif name in self.cell_data:
            arr, assoc = self.cell_data[name], "cell"
        else:
            raise MeshError(f"unknown field {name!r}; available: {self.describe_fields()}")
        comp, values = fields.scalar(arr, name, component, error=MeshError)
        return ScalarField(name, comp, assoc, values)

    def default_field(self) -> str:
        names = [n for n in list(self.point_data) + list(self.cell_data) if n != COORDINATES] or [COORDINATES]
        if not names:
            raise MeshError("the mesh has no data arrays to render")
        return names[0]


def from_pyvista(grid, source: str = "") -> VolumeMesh:
    """Split a pyvista/VTK dataset into per-type connectivity arrays (vectorised, no cell loop)."""
    from .vtk_read import grid_arrays

    return from_arrays(grid_arrays(grid), source)


def from_arrays(arrays: dict, source: str = "") -> VolumeMesh:
    """A VolumeMesh from the plain arrays of :func:`vtk_read.grid_arrays`, validated: corrupted
    connectivity (indices out of range, bad offsets) is a MeshError, never an IndexError."""
    name = source or "mesh"
    points = np.asarray(arrays["points"], dtype=np.float64).reshape(-1, 3)
    types = np.asarray(arrays["celltypes"])
    offsets = np.asarray(arrays["offsets"], dtype=np.int64)
    conn = np.asarray(arrays["connectivity"], dtype=np.int64)
    if len(types) == 0:
        raise MeshError(f"{name}: the mesh is empty (no cells)")
    if (len(offsets) != len(types) + 1 or offsets[0] != 0 or offsets[-1] != len(conn)
            or np.any(np.diff(offsets) < 0)):
        raise MeshError(f"{name}: corrupted cell offsets")
    if len(conn) and (conn.min() < 0 or conn.max() >= len(points)):
        raise MeshError(f"{name}: corrupted connectivity (point index out of range 0..{len(points) - 1})")
    cells: dict[int, np.ndarray] = {}
    cell_ids: dict[int, np.ndarray] = {}
    ignored: dict[str, int] = {}
    polytopes = []  # (type, file ids, face offsets, face nodes, cell of each face)
    for t in np.unique(types):
        t = int(t)
        idx = np.nonzero(types == t)[0]
        ctype = cellmod.REGISTRY.get(t)
        if ctype is None:
            ignored[cellmod.vtk_type_name(t)] = int(idx.size)
            continue
        if t == cellmod.VTK_POLYHEDRON:
            faces = _polyhedron_faces(arrays, idx, len(types), name)
            if faces is None:
                ignored[cellmod.vtk_type_name(t) + " (no face stream)"] = int(idx.size)
            else:
                polytopes.append((t, idx) + faces)
            continue
        starts = offsets[idx]
        if np.any(offsets[idx + 1] - starts != ctype.n_nodes):
            ignored[cellmod.vtk_type_name(t)] = int(idx.size)
            continue
        c = conn[starts[:, None] + np.arange(ctype.n_nodes)[None, :]]
        if ctype.decomposed_at_load:
            polytopes.append((t, idx) + ctype.face_stream(c))
            continue
        cells[t] = c
        cell_ids[t] = idx
    point_data, cell_data = {}, {}
    for k, v in arrays.items():
        kind, _, field_name = k.partition("/")
        if kind == "point_data" and len(v) == len(points):
            point_data[field_name] = v
        elif kind == "cell_data" and len(v) == len(types):
            cell_data[field_name] = v
    decomposed: dict[str, dict] = {}
    if polytopes:
        points, point_data = _decompose_polytopes(polytopes, points, point_data, cells, cell_ids, decomposed, name)
    if not cells:
        found = ", ".join(f"{k} ({v})" for k, v in sorted(ignored.items()))
        raise MeshError(
            f"{name}: no supported volume cells; found {found}; "
            f"supported: {', '.join(cellmod.supported_type_names())}"
        )
    # the node coordinates are always a field, for files with ids only (components x, y, z; the
    # magnitude is the distance from the origin)
    point_data.setdefault(COORDINATES, points)
    return VolumeMesh(points=points, cells=cells, cell_ids=cell_ids, point_data=point_data,
                      cell_data=cell_data, ignored_cells=ignored, source=source, decomposed=decomposed)


def _polyhedron_faces(arrays: dict, idx: np.ndarray, n_types: int, name: str):
    """(face offsets, face nodes, cell of each face) of the POLYHEDRON cells ``idx`` from the face
    streams of :func:`vtk_read.polyhedron_arrays`; None when the arrays carry none."""
    keys = ("polyhedra/face_offsets", "polyhedra/face_connectivity", "polyhedra/cell_face_offsets",
            "polyhedra/cell_faces")
    if not all(k in arrays for k in keys):
        return None
    fo, fc, lo, lc = (np.asarray(arrays[k], dtype=np.int64).reshape(-1) for k in keys)
    F = len(fo) - 1
    if (F < 0 or len(lo) != n_types + 1 or lo[0] != 0 or lo[-1] != len(lc) or np.any(np.diff(lo) < 0)
            or fo[0] != 0 or fo[-1] != len(fc) or np.any(np.diff(fo) < 0)
            or (len(lc) and (lc.min() < 0 or lc.max() >= F))):
        raise MeshError(f"{name}: corrupted polyhedron face stream")
    nf = lo[idx + 1] - lo[idx]
    fids = lc[np.repeat(lo[idx], nf) + np.arange(int(nf.sum())) - np.repeat(np.cumsum(nf) - nf, nf)]
    size = fo[fids + 1] - fo[fids]
    nodes = fc[np.repeat(fo[fids], size) + np.arange(int(size.sum())) - np.repeat(np.cumsum(size) - size, size)]
    return np.concatenate([[0], np.cumsum(size)]), nodes, np.repeat(np.arange(len(idx)), nf)


def _decompose_polytopes(polytopes, points, point_data, cells, cell_ids, decomposed, name):
    """Polyhedra and prisms into tetrahedra about their centroids (:func:`cells.decompose`), all
    together so that faces they share get one face-centroid point: the tetrahedra join the mesh's
    TETRA cells (with the file index of their cell), the face and cell centroids its points, and
    every point array gets the means of the nodes at them."""
    offs, nodes, fcells, ids = [np.zeros(1, np.int64)], [], [], []
    n = 0
    for t, idx, off, fconn, fcell in polytopes:
        offs.append(off[1:] + offs[-1][-1])
        nodes.append(fconn)
        fcells.append(fcell + n)
        ids.append(idx)
        n += len(idx)
    try:
        d = cellmod.decompose(points, np.concatenate(offs), np.concatenate(nodes), np.concatenate(fcells), n)
    except ValueError as exc:
        raise MeshError(f"{name}: {exc}") from None
    file_ids = np.concatenate(ids)
    start = 0
    for t, idx, *_ in polytopes:
        sel = (d.parent >= start) & (d.parent < start + len(idx))
        cl = d.classes
        part = slice(start, start + len(idx))
        decomposed[cellmod.vtk_type_name(t)] = {
            "cells": int(len(idx)), "tetrahedra": int(sel.sum()),
            "degenerate": int(cl.degenerate[part].sum()), "inverted": int(cl.inverted[part].sum()),
            "folded": int(cl.folded[part].sum())}
        start += len(idx)
    t = cellmod.VTK_TETRA
    cells[t] = np.concatenate([cells[t], d.tets]) if t in cells else d.tets
    cell_ids[t] = np.concatenate([cell_ids[t], file_ids[d.parent]]) if t in cell_ids else file_ids[d.parent]
    point_data = {k: d.extend(v) for k, v in point_data.items()}
    return np.concatenate([points, d.new_points]), point_data


def read_isolated(path: str, output: str = "arrays", step=None, time=None, block=None):
    """Read a file with :mod:`vtk_read` in a child process (see its docstring): a VTK crash is the
    child's alone. ``output``: ``"arrays"`` (a volume's plain arrays, :func:`from_arrays`),
    ``"grid"`` (a pyvista UnstructuredGrid of everything VTK read) or ``"surface"`` (``points`` and
    ``triangles`` of the file's triangulated surface). A file VTK refuses or crashes on is a
    MeshError naming it; ``PBVR_READ_IN_PROCESS=1`` reads trusted files in this process."""
    import subprocess
    import sys
    import tempfile

    from . import vtk_read

    if os.environ.get("PBVR_READ_IN_PROCESS") == "1":  # trusted files, no child process
        try:
            if output == "surface":
                return vtk_read.read_surface(path)
            if output == "grid":
                return vtk_read.read_unstructured(path, block)
            return vtk_read.read_arrays(path, step, time, block)
        except vtk_read.ReadError as exc:
            raise MeshError(f"{path}: cannot read mesh ({exc})") from None
    with tempfile.TemporaryDirectory(prefix="pbvr-read-") as folder:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        args = [_python(), vtk_read.__file__, path, folder, "--output", output]
        for flag, value in (("--step", step), ("--time", time), ("--block", block)):
            if value is not None:
                args += [flag, str(value)]
        proc = subprocess.run(args, capture_output=True, text=True, env=env)
        if proc.returncode == vtk_read.EXIT_REFUSED:
            msg = (proc.stderr.strip().splitlines() or ["unreadable"])[-1]
            raise MeshError(f"{path}: cannot read mesh ({msg})")
        if proc.returncode != 0:
            how = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit code {proc.returncode}"
            raise MeshError(f"{path}: the mesh reader crashed on this file ({how}): it is corrupted "
                            f"or not the format its extension says")
        if output == "grid":
            import pyvista as pv

            return pv.read(os.path.join(folder, vtk_read.GRID_FILE))  # written by VTK just now
        return vtk_read.load_arrays(folder)


def _read_in_child(path: str, step=None, time=None, block=None) -> dict:
    return read_isolated(path, "arrays", step, time, block)


def _python() -> str:
    """The Python to run the child with: Blender's bundled interpreter inside Blender."""
    import sys

    exe = sys.executable
    if os.path.basename(exe).lower().startswith("blender"):  # old Blenders: sys.executable is Blender
        import glob

        found = glob.glob(os.path.join(sys.prefix, "bin", "python3*"))
        exe = found[0] if found else exe
    return exe


_CACHE: dict[tuple, VolumeMesh] = {}
_TIMES: dict[tuple, list] = {}  # (path, mtime, size, block) -> time values, once a step was read
_CACHE_LIMIT = 4
_LOCK = threading.Lock()


def series_pattern(paths) -> str | None:
    """The numbered-series name (``name_#.vtu``) of several files that differ only in one run of
    digits at the same place (name_0.vtu, name_1.vtu, ...), or None when they do not form one."""
    import re

    paths = [os.path.abspath(os.fspath(p)) for p in paths]
    if len(paths) < 2:
        return None
    folders = {os.path.dirname(p) for p in paths}
    parts = [re.fullmatch(r"(.*?)(\d+)(\D*)", os.path.basename(p)) for p in paths]
    if len(folders) != 1 or not all(parts):
        return None
    heads = {(m.group(1), m.group(3)) for m in parts}
    if len(heads) != 1 or len({int(m.group(2)) for m in parts}) != len(paths):
        return None
    head, tail = heads.pop()
    return os.path.join(folders.pop(), f"{head}#{tail}")


def series_files(pattern: str) -> list[str]:
    """The files of a numbered series: ``name_#.vtu`` (or ``*``) matches name_0.vtu, name_1.vtu, ...,
    sorted by the number."""
    import glob
    import re

    folder, base = os.path.split(pattern)
    token = "#" if "#" in base else "*"
    head, _, tail = base.partition(token)
    tail = tail.lstrip(token)
    rx = re.compile(re.escape(head) + r"(\d+)" + re.escape(tail) + "$")
    found = []
    for f in glob.glob(os.path.join(glob.escape(folder), glob.escape(head) + "*" + glob.escape(tail))):
        m = rx.match(os.path.basename(f))
        if m:
            found.append((int(m.group(1)), f))
    return [f for _, f in sorted(found)]


def read_mesh(path: str | os.PathLike, step: int | None = None, time: float | None = None,
              block: str | None = None, keep_steps: int | None = None) -> VolumeMesh:
    """Read a volume mesh (one time step of it) with pyvista, in a child process (see
    :mod:`vtk_read`), cached in memory by (path, mtime, size, step, block).

    Time series: files with time steps (PVD collections, Exodus, OpenFOAM) take ``step`` (an index)
    or ``time`` (the nearest time value); a numbered series is named with ``#`` or ``*`` in place of
    the number (``can_#.vtu``). ``keep_steps`` bounds how many steps of this path stay cached.
    """
    path = os.path.abspath(os.fspath(path))
    series = None
    if any(t in os.path.basename(path) for t in "#*") and not os.path.exists(path):
        series = series_files(path)
        if not series:
            raise MeshError(f"{path}: no files match this numbered series")
        k = step if step is not None else 0
        if time is not None:
            k = int(np.clip(round(time), 0, len(series) - 1))
        if not 0 <= k < len(series):
            raise MeshError(f"{path}: time step {k} does not exist; the series has {len(series)} (0..{len(series) - 1})")
        file, step, time = series[k], k, None
    else:
        file = path
    if not os.path.exists(file):
        raise MeshError(f"{file}: no such file")
    if os.path.isdir(file):
        raise MeshError(f"{file}: is a directory, not a mesh file")
    st = os.stat(file)
    tkey = (path, st.st_mtime, st.st_size, block)
    known = _TIMES.get(tkey)
    if known and series is None:  # normalise the key: None -> step 0, a time -> its nearest step
        if time is not None:
            step, time = int(np.argmin(np.abs(np.asarray(known) - time))), None
        elif step is None:
            step = 0
    key = (path, st.st_mtime, st.st_size, step, time, block)
    if key in _CACHE:
        return _CACHE[key]
    child_step = None if series else step
    arrays = read_isolated(file, "arrays", child_step, time, block)
    mesh = from_arrays(arrays, source=file)
    mesh.blocks = [str(b) for b in arrays.get("meta/blocks", [])]
    times = arrays.get("meta/time_values")
    mesh.time_values = [float(t) for t in times] if times is not None and len(times) else []
    if series:
        mesh.time_values = [float(i) for i in range(len(series))]
    if series is None and mesh.time_values and step is None:
        k = 0 if time is None else int(np.argmin(np.abs(np.asarray(mesh.time_values) - time)))
        step, time = k, None
        key = (path, st.st_mtime, st.st_size, step, None, block)
    mesh.step = step if step is not None else 0
    _TIMES[tkey] = mesh.time_values
    with _LOCK:  # a series' range may be read on a worker thread while the UI reads steps too
        same = [k for k in _CACHE if k[0] == path and k[1:3] != key[1:3]]  # the file changed on disk
        for old in same:
            del _CACHE[old]
        limit = keep_steps if keep_steps else _CACHE_LIMIT
        mine = [k for k in _CACHE if k[0] == path]
        while len(mine) >= limit:
            del _CACHE[mine.pop(0)]
        while len(_CACHE) >= max(_CACHE_LIMIT, limit):
            del _CACHE[next(iter(_CACHE))]
        _CACHE[key] = mesh
    return mesh


def clear_cache() -> None:
    _CACHE.clear()
    _TIMES.clear()


def cached_steps(path: str) -> list:
    """The time steps of ``path`` held in memory now (for tests and the UI)."""
    path = os.path.abspath(path)
    return sorted(k[3] for k in _CACHE if k[0] == path and k[3] is not None)
