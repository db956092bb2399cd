"""Read a mesh file with pyvista into plain arrays, quietly; runnable as a child process.

VTK's readers can crash the whole process on corrupted input (a bit-flipped binary legacy file
segfaults vtkUnstructuredGridReader; see tests/test_bad_input.py). A crash inside Blender loses
the user's scene, so :func:`pbvr.addon.core.mesh.read_mesh` runs this file as a child process by
default, ``python vtk_read.py MESH OUTDIR``: the child writes the arrays as ``.npy`` files and exits
0, or prints one line and exits 3 for a file VTK refuses. A crash is then only the child's.
``--output grid`` hands over the whole grid (a raw .vtu, for :func:`.geometry.as_grid` of a path)
and ``--output surface`` a file's triangulated surface (:func:`.geometry.surface_from_file`), so
every file the add-on reads goes through this one child (:func:`.mesh.read_isolated`).

This module needs nothing from the package (the child may run outside it): numpy and pyvista.
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

EXIT_REFUSED = 3


try:  # in the package a ReadError is a PBVRError; run as the child script it stands alone
    from .errors import PBVRError as _UserError
except ImportError:
    _UserError = ValueError


class ReadError(_UserError):
    """VTK refused the file (the message is VTK's complaint)."""


def _select_block(data, block: str | None):
    """One volume out of a multi-block file: the named block (a '/'-separated path of block
    names), else Exodus' "Element Blocks" or OpenFOAM's "internalMesh" (side sets and boundary
    patches are surfaces), else everything, merged."""
    import pyvista as pv

    if not isinstance(data, pv.MultiBlock):
        if block:
            raise ReadError(f"block {block!r} asked for, but the file has no blocks")
        return data
    if block:
        node = data
        for part in block.split("/"):
            keys = list(node.keys()) if isinstance(node, pv.MultiBlock) else []
            if part not in keys:
                raise ReadError(f"no block {part!r}; blocks here: {', '.join(map(str, keys)) or 'none'}")
            node = node[part]
        return node
    for name in ("Element Blocks", "internalMesh"):
        if name in data.keys() and data[name] is not None:
            return data[name]
    return data


def _is_abaqus(path: str) -> bool:
    """An Abaqus input deck: ``.inp`` whose first line that is not blank opens with ``*`` (a keyword
    such as ``*Heading`` or ``*Node``; an AVS UCD ``.inp`` opens with numbers or ``#``)."""
    if not path.lower().endswith(".inp"):
        return False
    try:
        with open(path, "rb") as f:
            for line in f:
                if line.strip():
                    return line.lstrip().startswith(b"*")
    except OSError:
        return False
    return False


def block_paths(data, prefix: str = "") -> list[str]:
    """The '/'-separated names of a multi-block dataset's leaf blocks that hold cells (what
    ``block`` may name); [] for a single dataset."""
    import pyvista as pv

    if not isinstance(data, pv.MultiBlock):
        return []
    out = []
    for name in data.keys():
        node = data[name]
        path = f"{prefix}{name}"
        if isinstance(node, pv.MultiBlock):
            out += block_paths(node, path + "/")
        elif node is not None and node.n_cells:
            out.append(path)
    return out


def read_grid(path: str, step: int | None = None, time: float | None = None, block: str | None = None,
              select: bool = True, blocks: list | None = None):
    """Read one time step of a file quietly: (dataset, time values). VTK's errors become one
    ReadError with VTK's complaint. ``select=False`` keeps every block (for surfaces); a list
    given as ``blocks`` receives the file's block names (:func:`block_paths`)."""
    import logging
    import warnings

    import pyvista as pv
    from pyvista.core.utilities.observers import VtkErrorCatcher
    from vtkmodules.vtkCommonCore import vtkLogger

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    logging.disable(logging.CRITICAL)  # pyvista's readers log VTK errors to the root logger
    times: list[float] = []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with VtkErrorCatcher(raise_errors=False, send_to_logging=False) as catcher:
                try:
                    try:
                        reader = None if _is_abaqus(path) else pv.get_reader(path)
                    except ValueError:
                        reader = None
                    if _is_abaqus(path):
                        import meshio  # pyvista's dependency; VTK reads .inp as AVS UCD, not Abaqus

                        grid = pv.from_meshio(meshio.read(path, file_format="abaqus"))
                    elif reader is None:
                        grid = pv.read(path)
                    else:
                        times = [float(t) for t in (getattr(reader, "time_values", None) or [])]
                        if times and (step is not None or time is not None):
                            k = step if step is not None else int(np.argmin(np.abs(np.asarray(times) - time)))
                            if not 0 <= k < len(times):
                                raise ReadError(f"time step {k} does not exist; the file has {len(times)} (0..{len(times) - 1})")
                            reader.set_active_time_value(times[k])
                        elif step not in (None, 0):
                            raise ReadError(f"time step {step} does not exist; the file has no time steps")
                        grid = reader.read()
                    if blocks is not None:
                        blocks.extend(block_paths(grid))
                    grid = _select_block(grid, block) if select else grid
                except ReadError:
                    raise
                except Exception as exc:  # pyvista/VTK raise many kinds; say which file and why
                    raise ReadError(f"{type(exc).__name__}: {exc}") from None
    finally:
        logging.disable(logging.NOTSET)
    errors = [str(e) for e in catcher.events if "ERROR" in str(e).upper()]
    if errors:
        raise ReadError("VTK: " + errors[0].strip().splitlines()[-1].split("): ", 1)[-1].strip())
    if grid is None:
        raise ReadError("the reader returned nothing")
    return grid, times


VTK_POLYHEDRON = 42


def _legacy_cells(stream: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offsets, items) of a legacy VTK cell stream: n₀, n₀ items, n₁, n₁ items, …"""
    stream = np.asarray(stream, dtype=np.int64)
    sizes, starts = [], []
    i = 0
    while i < len(stream):
        n = int(stream[i])
        if n < 0 or i + 1 + n > len(stream):
            raise ReadError("corrupted polyhedron face stream")
        sizes.append(n)
        starts.append(i + 1)
        i += 1 + n
    sizes = np.asarray(sizes, dtype=np.int64)
    idx = np.repeat(np.asarray(starts, dtype=np.int64), sizes) + (
        np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes))
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64), stream[idx]


def polyhedron_arrays(grid, legacy: bool | None = None) -> dict:
    """The face streams of the POLYHEDRON cells as four plain arrays (what crosses from the child
    process): ``polyhedra/face_offsets`` (F + 1) and ``polyhedra/face_connectivity`` (the point
    ids of face f from offset f to f + 1), ``polyhedra/cell_face_offsets`` (n_cells + 1) and
    ``polyhedra/cell_faces`` (the faces of cell c; none for other cells). VTK ≥ 9.4 gives them
    directly; older VTKs (or ``legacy``) through their legacy padded streams."""
    if legacy is None:
        legacy = not hasattr(grid, "polyhedron_face_offsets")
    if not legacy:
        try:
            fo = np.asarray(grid.polyhedron_face_offsets, dtype=np.int64)
            fc = np.asarray(grid.polyhedron_face_connectivity, dtype=np.int64)
            lo = np.asarray(grid.polyhedron_face_location_offsets, dtype=np.int64)
            lc = np.asarray(grid.polyhedron_face_location_connectivity, dtype=np.int64)
        except Exception:  # pyvista.core.errors.VTKVersionError: VTK < 9.4
            legacy = True
    if legacy:
        fo, fc = _legacy_cells(grid.polyhedron_faces)
        lo, lc = _legacy_cells(grid.polyhedron_face_locations)
        if len(lo) == 1 + int(np.count_nonzero(np.asarray(grid.celltypes) == VTK_POLYHEDRON)):
            # VTK < 9.4 lists only the polyhedra: give the other cells no faces
            per = np.zeros(grid.n_cells, dtype=np.int64)
            per[np.asarray(grid.celltypes) == VTK_POLYHEDRON] = np.diff(lo)
            lo = np.concatenate([[0], np.cumsum(per)])
    return {"polyhedra/face_offsets": fo, "polyhedra/face_connectivity": fc,
            "polyhedra/cell_face_offsets": lo, "polyhedra/cell_faces": lc}


def drop_ghost_cells(grid):
    """The grid without its duplicate (ghost) cells, ``vtkGhostType`` & 1, which a partitioned file's
    pieces (.pvtu, .vtm) carry for their neighbours: read whole, every ghost would be drawn twice."""
    if "vtkGhostType" not in grid.cell_data:
        return grid
    ghost = (np.asarray(grid.cell_data["vtkGhostType"]).astype(np.int64) & 1) != 0
    if not ghost.any():
        return grid
    keep = np.flatnonzero(~ghost)
    kept = grid.extract_cells(keep)  # keeps the cells in order; names its maps vtkOriginal*Ids
    points = np.asarray(kept.point_data["vtkOriginalPointIds"], dtype=np.int64)
    for data, old, index in ((kept.point_data, grid.point_data, points), (kept.cell_data, grid.cell_data, keep)):
        for name in ("vtkOriginalPointIds", "vtkOriginalCellIds"):  # the file's own arrays, if it had them
            if name in old:
                data[name] = np.asarray(old[name])[index]
            else:
                data.pop(name, None)
    kept.cell_data.pop("vtkGhostType", None)
    return kept


def grid_arrays(grid) -> dict:
    """The arrays a VolumeMesh is built from: points, cell types, offsets, connectivity, data."""
    import pyvista as pv

    if isinstance(grid, pv.MultiBlock):
        grid = grid.combine(merge_points=False)
    if not isinstance(grid, pv.UnstructuredGrid):
        grid = grid.cast_to_unstructured_grid()
    grid = drop_ghost_cells(grid)
    out = {
        "points": np.asarray(grid.points, dtype=np.float64),
        "celltypes": np.asarray(grid.celltypes),
        "offsets": np.asarray(grid.cell_offsets if hasattr(grid, "cell_offsets") else grid.offset),
        "connectivity": np.asarray(grid.cell_connectivity),
    }
    if np.any(out["celltypes"] == VTK_POLYHEDRON):
        out.update(polyhedron_arrays(grid))
    for prefix, data in (("point_data", grid.point_data), ("cell_data", grid.cell_data)):
        for k in data.keys():
            v = np.asarray(data[k])
            if np.issubdtype(v.dtype, np.number) and v.ndim <= 2:
                out[f"{prefix}/{k}"] = v
    return out


def save_arrays(arrays: dict, folder: str) -> None:
    names = {}
    for i, (k, v) in enumerate(arrays.items()):
        fn = f"a{i}.npy"
        np.save(os.path.join(folder, fn), np.ascontiguousarray(v))
        names[fn] = k
    with open(os.path.join(folder, "index.json"), "w") as f:
        json.dump(names, f)


def load_arrays(folder: str) -> dict:
    with open(os.path.join(folder, "index.json")) as f:
        names = json.load(f)
    return {k: np.load(os.path.join(folder, fn)) for fn, k in names.items()}


def read_arrays(path: str, step: int | None = None, time: float | None = None, block: str | None = None) -> dict:
    blocks: list[str] = []
    grid, times = read_grid(path, step, time, block, blocks=blocks)
    arrays = grid_arrays(grid)
    arrays["meta/time_values"] = np.asarray(times, dtype=np.float64)
    arrays["meta/blocks"] = np.asarray(blocks, dtype=str)
    return arrays


def read_surface(path: str) -> dict:
    """The triangulated surface of everything in a file (all blocks): ``points`` (n, 3) float64
    and ``triangles`` (m, 3) int64 into them (a PolyData's own points, else those of its
    extracted surface)."""
    import pyvista as pv

    data, _ = read_grid(path, select=False)
    if isinstance(data, pv.MultiBlock):
        data = data.combine(merge_points=False)
    poly = (data if isinstance(data, pv.PolyData) else data.extract_surface()).triangulate()
    if poly.GetNumberOfPolys() == 0:
        tri = np.zeros((0, 3), np.int64)
    else:
        tri = np.asarray(poly.regular_faces, np.int64).reshape(-1, 3)
    return {"points": np.asarray(poly.points, np.float64), "triangles": tri}


GRID_FILE = "grid.vtu"


def read_unstructured(path: str, block: str | None = None):
    """The file (its volume block, as :func:`read_grid` picks it) as one pyvista UnstructuredGrid
    with every cell and array VTK read, for the geometry filters."""
    import pyvista as pv

    grid, _ = read_grid(path, block=block)
    if isinstance(grid, pv.MultiBlock):
        grid = grid.combine(merge_points=False)
    if not isinstance(grid, pv.UnstructuredGrid):
        grid = grid.cast_to_unstructured_grid()
    return grid


def save_grid(grid, folder: str) -> None:
    """Raw appended binary .vtu (no compression: it only crosses to the parent process)."""
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridWriter

    w = vtkXMLUnstructuredGridWriter()
    w.SetFileName(os.path.join(folder, GRID_FILE))
    w.SetInputData(grid)
    w.SetDataModeToAppended()
    w.EncodeAppendedDataOff()
    w.SetCompressorTypeToNone()
    if not w.Write():
        raise ReadError("could not hand the grid over")


def main(argv) -> int:
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("path")
    p.add_argument("folder")
    p.add_argument("--step", type=int)
    p.add_argument("--time", type=float)
    p.add_argument("--block")
    p.add_argument("--output", choices=("arrays", "grid", "surface"), default="arrays",
                   help="the volume's arrays, its whole grid (as .vtu) or the file's triangulated surface")
    a = p.parse_args(argv[1:])
    try:
        if a.output == "surface":
            save_arrays(read_surface(a.path), a.folder)
        elif a.output == "grid":
            save_grid(read_unstructured(a.path, a.block), a.folder)
        else:
            save_arrays(read_arrays(a.path, a.step, a.time, a.block), a.folder)
    except ReadError as exc:
        print(str(exc).splitlines()[0] if str(exc) else "unreadable", file=sys.stderr)
        return EXIT_REFUSED
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
