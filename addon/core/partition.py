"""Partitioned meshes: a mesh split into pieces, rendered piece by piece and
composited exactly per repetition. No ``bpy`` here: the files, the survey, the partitioner, the
per-repetition composite and the accumulation; ``addon/cli/partitioned.py`` renders the pieces.

**Why it is exact.** A repetition of PBVR is a Poisson process of opaque particles with density
ρ(s(x)) over the mesh, and a subpixel shows the nearest particle its centre ray meets (PBVR.md §2).
The pieces own disjoint sets of cells (ghost cells, ``vtkGhostType`` & 1, are dropped when a piece
is read, so no cell is drawn twice); each piece draws its own cells' particles from a stream of its
own (:func:`piece_seed`), so the pieces' processes are independent and their union is the Poisson
process of the whole mesh. The nearest particle of the union, per subpixel, is the nearest of the
pieces' nearest particles: compositing the pieces' per-repetition depth and colour buffers by
"nearest depth wins" (:class:`BlockComposite`) gives exactly a repetition of the whole mesh, in
distribution. Each cell's candidate density (its radius, its thinning bound) depends only on the
cell, the camera and the transfer function, which every piece takes from the whole mesh (the
survey: bounds, centre, field range, cell count). Only the optical-depth cut sees less: a piece
measures the distance to the boundary of its own high-extinction region, whose boundary includes
the cut faces, so it drops fewer cells than the whole mesh would; the cut's bias bound e^−τ_cut
holds for any subset of the truly hidden cells.

The image is therefore the unpartitioned render's in distribution, not bit for bit: the streaming
kernels draw a repetition's candidates from per-block counts over the cells in Morton order, and
those blocks cannot be formed from one piece alone. Within the partitioned path, the same seed
gives the same image bit for bit whatever the number of workers, the grouping of the pieces or
the order in which the pieces' buffers arrive (ties in depth go to the lower piece index, as the
renderer's ties go to the lower candidate id), and a one-piece file gives the plain renderer's
image bit for bit (piece 0 uses the seed itself; the accumulation repeats the shader's float32
arithmetic).

**Files.** A ``.pvtu`` lists its pieces (``<Piece Source=...>``) and a ``.vtm`` its blocks
(``<DataSet file=...>``): both are parsed as XML (:func:`piece_files`) and each piece is read alone,
with the project's reader (:func:`read_piece`, a child process per file), so a worker holds only
its own pieces.

**Data moved per repetition** (:class:`PieceBuffers`): a bit per subpixel (hit or not), and per hit
subpixel its depth (float32 bits) and colour (3 × float32): 16 B per covered subpixel of the piece.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from .accumulation import EnsembleImage, standard_error
from .errors import PBVRError
from .mesh import MeshError, VolumeMesh, from_arrays, read_isolated
from .streaming import morton_order

GHOST = "vtkGhostType"
GLOBAL_IDS = "vtkOriginalCellIds"  # what the partitioner writes (pyvista's extract_cells name)
DUPLICATE_CELL = 1  # vtkDataSetAttributes::DUPLICATECELL: a ghost, owned by another piece
BOOKKEEPING = (GHOST, GLOBAL_IDS, "vtkOriginalPointIds", "GlobalIds", "GlobalCellIds", "GlobalNodeIds")
EMPTY_DEPTH = 0x7F7FFFFF  # the streaming kernels' "no hit" depth bits (FLT_MAX)
NO_HIT_DEPTH = 3.0e38
SUFFIXES = (".pvtu", ".vtm")


class PartitionError(PBVRError):
    """A partitioned file that cannot be rendered (one line)."""


def is_partitioned(path, pieces: bool = False) -> bool:
    """A .pvtu always (its pieces are one mesh); a .vtm when ``pieces`` (``render --pieces``): its
    blocks may be other meshes or surfaces, which the whole-file path selects with ``--block``."""
    p = os.fspath(path).lower()
    return p.endswith(".pvtu") or (pieces and p.endswith(".vtm"))


# -- files --------------------------------------------------------------------------------------
def piece_files(path: str, block: str | None = None) -> list[str]:
    """The piece files of a ``.pvtu`` (its ``Piece Source`` entries) or a ``.vtm`` (every
    ``DataSet file`` entry, nested blocks included; ``block`` a '/'-separated path of block names),
    as absolute paths, in file order. Nothing but the XML is read."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise PartitionError(f"{path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise PartitionError(f"{path}: not a readable XML file ({exc})") from None
    folder = os.path.dirname(path)
    kind = root.get("type", "")
    if path.lower().endswith(".pvtu"):
        if kind != "PUnstructuredGrid":
            raise PartitionError(f"{path}: a .pvtu must be a PUnstructuredGrid, not {kind or 'untyped'}")
        names = [p.get("Source") for p in root.iter("Piece")]
    else:
        if kind != "vtkMultiBlockDataSet":
            raise PartitionError(f"{path}: a .vtm must be a vtkMultiBlockDataSet, not {kind or 'untyped'}")
        node = root.find("vtkMultiBlockDataSet")
        if node is None:
            raise PartitionError(f"{path}: no vtkMultiBlockDataSet element")
        for part in (block.split("/") if block else []):
            kids = [c for c in node if c.get("name") == part]
            if not kids:
                have = [c.get("name") or c.get("index") or "?" for c in node]
                raise PartitionError(f"{path}: no block {part!r}; blocks here: {', '.join(have) or 'none'}")
            node = kids[0]
        names = [d.get("file") for d in node.iter("DataSet") if d.get("file")]
    names = [n for n in names if n]
    if not names:
        raise PartitionError(f"{path}: lists no pieces")
    out = [os.path.normpath(os.path.join(folder, n)) for n in names]
    missing = [p for p in out if not os.path.isfile(p)]
    if missing:
        raise PartitionError(f"{path}: piece {missing[0]} is missing ({len(missing)} of {len(out)} pieces)")
    return out


def read_piece(path: str) -> tuple[VolumeMesh, np.ndarray | None]:
    """One piece, read alone by the project's reader (a child process, not cached: a streamed
    render holds one piece at a time), its ghost cells dropped. Returns (mesh, the global id of
    each kept cell in the order of ``mesh.cells`` types, or None without ``vtkOriginalCellIds``).
    The bookkeeping arrays (ghost flags, global ids) are taken out of the mesh's fields."""
    mesh = from_arrays(read_isolated(path, "arrays"), source=path)  # ghosts dropped by the reader
    gids = mesh.cell_data.get(GLOBAL_IDS)
    for name in BOOKKEEPING:
        mesh.point_data.pop(name, None)
        mesh.cell_data.pop(name, None)
    ids = None
    if gids is not None and mesh.cells:
        ids = np.concatenate([np.asarray(gids).astype(np.int64)[mesh.cell_ids[t]] for t in mesh.cells])
    return mesh, ids


@dataclass
class PieceSummary:
    """What the whole mesh's scene needs from one piece (its owned cells only)."""

    path: str
    n_cells: int  # owned, as the file has them (a polyhedron counts once)
    bounds: np.ndarray | None  # (2, 3) of the points its cells use; None for an empty piece
    field_range: tuple[float, float] | None  # finite min, max of the field; None if none
    non_finite: int
    nbytes: int  # the piece's arrays in memory (points, connectivity, data)
    global_id_sum: int | None = None  # Σ and count of its global ids: the pieces must not overlap
    global_id_count: int = 0
    fields: list = field(default_factory=list)
    cell_counts: dict = field(default_factory=dict)  # type name -> owned cells


def summarise(path: str, field_name: str | None, component=None) -> PieceSummary:
    mesh, gids = read_piece(path)
    nbytes = mesh.points.nbytes + sum(c.nbytes for c in mesh.cells.values()) + \
        sum(np.asarray(v).nbytes for v in list(mesh.point_data.values()) + list(mesh.cell_data.values()))
    if not mesh.cells:
        return PieceSummary(path, 0, None, None, 0, nbytes, fields=mesh.field_names())
    name = field_name or mesh.default_field()
    f = mesh.scalar_field(name, component)
    if f.association == "point":
        used = np.unique(np.concatenate([c.ravel() for c in mesh.cells.values()]))
        vals = f.values[used]
    else:
        vals = f.values[np.concatenate(list(mesh.cell_ids.values()))]
    finite = vals[np.isfinite(vals)]
    rng = (float(finite.min()), float(finite.max())) if finite.size else None
    return PieceSummary(path, mesh.n_source_cells, mesh.bounds, rng, int(vals.size - finite.size), nbytes,
                        None if gids is None else int(gids.sum()), 0 if gids is None else len(gids),
                        mesh.field_names(), mesh.cell_counts())


@dataclass
class Survey:
    """The whole mesh as its pieces describe it: what the unpartitioned scene would take from
    the mesh (bounds, centre, field range, cell count, default unit length)."""

    pieces: list[PieceSummary]
    field: str

    @property
    def bounds(self) -> np.ndarray:
        b = [p.bounds for p in self.pieces if p.bounds is not None]
        if not b:
            raise PartitionError("every piece is empty")
        return np.array([np.min([x[0] for x in b], axis=0), np.max([x[1] for x in b], axis=0)])

    @property
    def center(self) -> np.ndarray:
        b = self.bounds
        return 0.5 * (b[0] + b[1])

    @property
    def n_cells(self) -> int:
        return int(sum(p.n_cells for p in self.pieces))

    @property
    def field_range(self) -> tuple[float, float]:
        r = [p.field_range for p in self.pieces if p.field_range is not None]
        if not r:
            raise MeshError(f"field {self.field!r} has no finite value")
        return float(min(a for a, _ in r)), float(max(b for _, b in r))

    @property
    def cell_counts(self) -> dict:
        out: dict = {}
        for p in self.pieces:
            for k, v in p.cell_counts.items():
                out[k] = out.get(k, 0) + v
        return out

    def default_unit_length(self) -> float:
        """As :meth:`VolumeMesh.default_unit_length` of the whole mesh."""
        b = self.bounds
        diag = float(np.linalg.norm(b[1] - b[0])) or 1.0
        return diag / max(self.n_cells, 1) ** (1.0 / 3.0)

    def check_ownership(self) -> None:
        """With global ids in every piece: no id owned twice (the counts and sums of 0..n−1)."""
        if not all(p.global_id_sum is not None for p in self.pieces if p.n_cells):
            return
        n = sum(p.global_id_count for p in self.pieces)
        s = sum(p.global_id_sum for p in self.pieces if p.global_id_sum is not None)
        if s != n * (n - 1) // 2:
            raise PartitionError(f"the pieces' global cell ids are not 0..{n - 1} once each: a cell is owned by "
                                 f"two pieces (ghost cells without vtkGhostType?) or ids are missing")


def survey(paths: list[str], field_name: str | None, component=None, summaries=None) -> Survey:
    """The pieces summarised one after another (or ``summaries`` made elsewhere, e.g. on workers)."""
    s = summaries if summaries is not None else [summarise(p, field_name, component) for p in paths]
    name = field_name
    if name is None:
        first = next((p for p in s if p.fields), None)
        if first is None:
            raise PartitionError("every piece is empty")
        name = first.fields[0]
    return Survey(s, name)


def piece_seed(seed: int, piece: int) -> int:
    """The stream seed of piece ``piece``: the seed itself for piece 0 (a one-piece file renders
    the plain renderer's image bit for bit), independent 31-bit seeds for the others."""
    if piece == 0:
        return int(seed) & 0x7FFFFFFF
    ss = np.random.SeedSequence(entropy=int(seed) & 0xFFFFFFFF, spawn_key=(int(piece), 0x9A27))
    return int(ss.generate_state(1, np.uint32)[0]) & 0x7FFFFFFF


# -- the partitioner ----------------------------------------------------------------------------
_VTK_TYPES = {np.dtype(np.float32): "Float32", np.dtype(np.float64): "Float64", np.dtype(np.int8): "Int8",
              np.dtype(np.uint8): "UInt8", np.dtype(np.int16): "Int16", np.dtype(np.uint16): "UInt16",
              np.dtype(np.int32): "Int32", np.dtype(np.uint32): "UInt32", np.dtype(np.int64): "Int64",
              np.dtype(np.uint64): "UInt64"}


def split_mesh(source, pieces: int, out: str, ghost_layers: int = 0, fmt: str | None = None) -> list[str]:
    """Split a mesh (a file pyvista reads, or a pyvista grid) into ``pieces`` pieces by cell and
    write ``out`` (``.pvtu`` or ``.vtm``) with the piece ``.vtu`` files in a folder beside it
    (``out`` without its extension). Cells are ordered along a Morton curve of their centroids and
    cut into equal runs, so pieces are compact. Every piece carries ``vtkOriginalCellIds`` (the
    cell's index in the source: a global id); with ``ghost_layers`` = 1 each piece also holds the
    other pieces' cells that share a point with its own, flagged ``vtkGhostType`` = 1 (duplicate
    cells, as VTK's distributed filters write them). Returns the piece paths."""
    import pyvista as pv

    grid = pv.read(source) if isinstance(source, (str, os.PathLike)) else source
    if not isinstance(grid, pv.UnstructuredGrid):
        grid = grid.cast_to_unstructured_grid()
    fmt = fmt or os.path.splitext(out)[1].lstrip(".").lower()
    if fmt not in ("pvtu", "vtm"):
        raise PartitionError(f"{out}: write .pvtu or .vtm, not {fmt!r}")
    n = grid.n_cells
    if not 1 <= pieces <= max(n, 1):
        raise PartitionError(f"cannot split {n} cells into {pieces} pieces")
    order = morton_order(np.asarray(grid.cell_centers().points, dtype=np.float64))
    owner = np.empty(n, dtype=np.int64)
    owner[order] = np.arange(n) * pieces // n
    stem = os.path.splitext(os.path.abspath(out))[0]
    folder = stem
    os.makedirs(folder, exist_ok=True)
    base = os.path.basename(stem)
    offsets = np.asarray(grid.cell_offsets, dtype=np.int64)
    conn = np.asarray(grid.cell_connectivity, dtype=np.int64)
    paths = []
    for p in range(pieces):
        own = owner == p
        ids = np.flatnonzero(own)
        ghost = np.zeros(0, dtype=np.int64)
        if ghost_layers > 0:
            touched = np.zeros(grid.n_points, dtype=bool)
            # points of the piece's own cells, then every other cell with one of them
            seg = np.repeat(own, np.diff(offsets))
            touched[conn[seg]] = True
            hit = np.logical_or.reduceat(touched[conn], offsets[:-1]) if len(conn) else np.zeros(n, bool)
            ghost = np.flatnonzero(hit & ~own)
        piece = grid.extract_cells(np.concatenate([ids, ghost]))
        orig = np.asarray(piece.cell_data["vtkOriginalCellIds"], dtype=np.int64)  # VTK sorts the ids
        piece.cell_data[GLOBAL_IDS] = orig
        piece.cell_data[GHOST] = np.where(owner[orig] == p, 0, DUPLICATE_CELL).astype(np.uint8)
        piece.point_data.pop("vtkOriginalPointIds", None)
        name = f"{base}_{p}.vtu"
        path = os.path.join(folder, name)
        piece.save(path)
        paths.append(path)
    rel = [os.path.join(base, os.path.basename(p)) for p in paths]
    if fmt == "pvtu":
        _write_pvtu(out, pv.read(paths[0]), rel, ghost_layers)
    else:
        _write_vtm(out, rel)
    return paths


def _arrays_xml(tag: str, data) -> str:
    rows = []
    for k in data.keys():
        a = np.asarray(data[k])
        ncomp = 1 if a.ndim == 1 else a.shape[1]
        rows.append(f'      <PDataArray type="{_VTK_TYPES.get(a.dtype, "Float64")}" Name="{k}" '
                    f'NumberOfComponents="{ncomp}"/>')
    return f"    <{tag}>\n" + "\n".join(rows) + f"\n    </{tag}>\n" if rows else ""


def _write_pvtu(out: str, sample, rel: list[str], ghost_layers: int) -> None:
    pts = _VTK_TYPES.get(np.asarray(sample.points).dtype, "Float64")
    text = ('<?xml version="1.0"?>\n<VTKFile type="PUnstructuredGrid" version="1.0" byte_order="LittleEndian" '
            'header_type="UInt64">\n'
            f'  <PUnstructuredGrid GhostLevel="{int(ghost_layers)}">\n'
            + _arrays_xml("PPointData", sample.point_data) + _arrays_xml("PCellData", sample.cell_data)
            + f'    <PPoints>\n      <PDataArray type="{pts}" NumberOfComponents="3"/>\n    </PPoints>\n'
            + "".join(f'    <Piece Source="{r}"/>\n' for r in rel)
            + "  </PUnstructuredGrid>\n</VTKFile>\n")
    with open(out, "w") as f:
        f.write(text)


def _write_vtm(out: str, rel: list[str]) -> None:
    text = ('<?xml version="1.0"?>\n<VTKFile type="vtkMultiBlockDataSet" version="1.0" byte_order="LittleEndian" '
            'header_type="UInt64">\n  <vtkMultiBlockDataSet>\n'
            + "".join(f'    <DataSet index="{i}" name="piece_{i}" file="{r}"/>\n' for i, r in enumerate(rel))
            + "  </vtkMultiBlockDataSet>\n</VTKFile>\n")
    with open(out, "w") as f:
        f.write(text)


# -- per-repetition buffers, their composite and accumulation ------------------------------------
@dataclass
class PieceBuffers:
    """One piece's repetitions [first, first + count) as the streaming renderer leaves them before
    its accumulation: per subpixel (GL orientation, row 0 at the bottom) the nearest particle's
    depth and colour. Stored sparsely: ``hits`` the packed bits of a (count, H, W) mask, then the
    depth bits (uint32) and the colour (float32 RGB; alpha is 1 at every hit) of the hit subpixels
    in mask order."""

    piece: int
    first: int
    count: int
    width: int  # W = w·Ls (subpixels)
    height: int
    hits: np.ndarray  # packbits of (count, H, W) bool
    depth: np.ndarray  # (n_hit,) uint32
    rgb: np.ndarray  # (n_hit, 3) float32
    seconds: float = 0.0
    candidates: int = 0
    expected_particles: float = 0.0  # per repetition
    resident_bytes: int = 0  # the piece's GPU tables (streaming tables and view tables)

    def mask(self) -> np.ndarray:
        n = self.count * self.height * self.width
        return np.unpackbits(self.hits, count=n).astype(bool).reshape(self.count, self.height, self.width)

    @property
    def nbytes(self) -> int:
        """Bytes this part moves from a worker to the client (its arrays)."""
        return int(self.hits.nbytes + self.depth.nbytes + self.rgb.nbytes)


class BlockComposite:
    """Repetitions [first, first + count) of the whole mesh, built from its pieces' buffers in any
    order: per subpixel the nearest depth wins, equal depths go to the lower piece index."""

    def __init__(self, first: int, count: int, width: int, height: int):
        self.first, self.count, self.W, self.H = first, count, width, height
        self.depth = np.full((count, height, width), EMPTY_DEPTH, dtype=np.uint32)
        self.piece = np.full((count, height, width), np.iinfo(np.int32).max, dtype=np.int32)
        self.rgb = np.zeros((count, height, width, 3), dtype=np.float32)
        self.pieces: set[int] = set()
        self.bytes_in = 0

    def add(self, b: PieceBuffers) -> None:
        if (b.first, b.count, b.width, b.height) != (self.first, self.count, self.W, self.H):
            raise PartitionError(f"piece {b.piece}: repetitions [{b.first}, {b.first + b.count}) at {b.width}x{b.height} "
                                 f"do not fit the block [{self.first}, {self.first + self.count}) at {self.W}x{self.H}")
        if b.piece in self.pieces:
            raise PartitionError(f"piece {b.piece} arrived twice for repetitions [{b.first}, {b.first + b.count})")
        self.pieces.add(b.piece)
        self.bytes_in += b.nbytes
        idx = np.flatnonzero(b.mask().ravel())
        d, p = self.depth.reshape(-1), self.piece.reshape(-1)
        cur_d, cur_p = d[idx], p[idx]
        win = (b.depth < cur_d) | ((b.depth == cur_d) & (b.piece < cur_p))
        w = idx[win]
        d[w] = b.depth[win]
        p[w] = b.piece
        self.rgb.reshape(-1, 3)[w] = b.rgb[win]

    def colors(self) -> np.ndarray:
        """(count, H, W, 4) float32: the winner's colour and alpha 1, transparent black elsewhere."""
        out = np.zeros(self.depth.shape + (4,), dtype=np.float32)
        hit = self.depth != EMPTY_DEPTH
        out[..., :3] = self.rgb
        out[..., 3] = hit
        return out


class Accumulator:
    """Welford's update over composited repetitions, in float32 and in the order of operations
    of ``gpu_shaders/stream_accumulate_comp.glsl`` (subpixel sums row by row, then
    δ = x − mean; mean += δ/n; M2 += δ·(x − mean)), so that one piece reproduces the renderer's
    own ensemble bit for bit. Images are kept in GL orientation (row 0 at the bottom) until
    :meth:`image`."""

    def __init__(self, w: int, h: int, ls: int):
        self.w, self.h, self.ls = w, h, int(ls)
        self.mean = np.zeros((h, w, 4), np.float32)
        self.m2 = np.zeros((h, w, 4), np.float32)
        self.subvar = np.zeros((h, w, 4), np.float32)
        self.depth = np.full((h, w), np.float32(NO_HIT_DEPTH), np.float32)
        self.count = 0

    def add(self, block: BlockComposite) -> None:
        ls, n = self.ls, np.float32(self.ls * self.ls)
        cols = block.colors().reshape(block.count, self.h, ls, self.w, ls, 4)
        dep = block.depth.reshape(block.count, self.h, ls, self.w, ls)
        for k in range(block.count):
            s = np.zeros((self.h, self.w, 4), np.float32)
            s2 = np.zeros((self.h, self.w, 4), np.float32)
            for j in range(ls):
                for i in range(ls):
                    c = cols[k, :, j, :, i]
                    s = s + c
                    s2 = s2 + c * c
                    d = dep[k, :, j, :, i]
                    hit = d != EMPTY_DEPTH
                    self.depth = np.where(hit, np.minimum(self.depth, d.view(np.float32)), self.depth)
            x = s / n
            self.count += 1
            if self.count == 1 and ls > 1:
                self.subvar = np.maximum((s2 - s * s / n) / (n - np.float32(1.0)), np.float32(0.0))
            delta = x - self.mean
            self.mean = self.mean + delta / np.float32(self.count)
            self.m2 = self.m2 + delta * (x - self.mean)

    def image(self, meta: dict | None = None):
        mean, m2, sv = self.mean[::-1].copy(), self.m2[::-1].copy(), self.subvar[::-1].copy()
        err = standard_error(m2, sv, self.count, self.ls)
        depth = self.depth[::-1].copy()
        depth[depth >= NO_HIT_DEPTH * 0.5] = np.inf
        stats = {"n": np.full(mean.shape, self.count, np.float32), "mean": mean.copy(), "M2": m2,
                 "subvar": sv if self.ls > 1 else np.zeros_like(m2)}
        return EnsembleImage(rgba=mean, error=err, depth=depth, meta=dict(meta or {}), stats=stats)
