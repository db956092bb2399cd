"""Input checks that turn bad data into clear answers before any rendering.

- Non-finite field values (NaN, ±inf) are an error by default that names the field and the count;
  with the ``skip`` policy the cells touching them are left out (the sampler and the reference
  renderer both drop cells with non-finite data) and counted.
- Degenerate (zero-volume: collinear or coplanar nodes) and inverted (negatively oriented) cells
  are counted for the import report. Degenerate cells produce no particles; inverted cells are
  rendered like correctly oriented ones (volumes are taken unsigned).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import cells as cellmod
from .mesh import MeshError, ScalarField, VolumeMesh

NAN_POLICIES = ("error", "skip")


@dataclass
class MeshReport:
    cells: dict[str, int] = field(default_factory=dict)
    ignored_cells: dict[str, int] = field(default_factory=dict)
    degenerate: int = 0
    inverted: int = 0
    folded: int = 0
    nonfinite_values: int = 0
    skipped_cells: int = 0
    duplicate_points: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def summary(self) -> str:
        parts = [", ".join(f"{n:,} {t}" for t, n in self.cells.items())]
        if self.ignored_cells:
            parts.append("ignored " + ", ".join(f"{n:,} {t}" for t, n in self.ignored_cells.items()))
        for key in ("degenerate", "inverted", "folded", "skipped_cells", "duplicate_points"):
            v = getattr(self, key)
            if v:
                parts.append(f"{v:,} {key.replace('_', ' ')}")
        return "; ".join(parts)


def nonfinite_cells(mesh: VolumeMesh, f: ScalarField) -> tuple[int, int]:
    """(non-finite values in the field, volume cells touching one)."""
    bad = ~np.isfinite(f.values)
    n_values = int(bad.sum())
    if not n_values:
        return 0, 0
    n_cells = 0
    for vtk_type, conn in mesh.cells.items():
        if f.association == "point":
            n_cells += int(np.any(bad[conn], axis=1).sum())
        else:
            n_cells += int(bad[mesh.cell_ids[vtk_type]].sum())
    return n_values, n_cells


def check_field(mesh: VolumeMesh, f: ScalarField, nan_policy: str = "error") -> tuple[int, int]:
    """Apply the non-finite policy: raise for ``error``, return the counts for ``skip``."""
    if nan_policy not in NAN_POLICIES:
        raise MeshError(f"nan policy must be one of {', '.join(NAN_POLICIES)}, not {nan_policy!r}")
    n_values, n_cells = nonfinite_cells(mesh, f)
    if n_values and nan_policy == "error":
        raise MeshError(
            f"field {f.name!r} has {n_values:,} non-finite value{'s' if n_values > 1 else ''} "
            f"(NaN or inf) touching {n_cells:,} cell{'s' if n_cells != 1 else ''}; "
            f"use the skip policy (--nan-policy skip) to leave those cells out"
        )
    return n_values, n_cells


def mesh_report(mesh: VolumeMesh, f: ScalarField | None = None, nan_policy: str = "skip") -> MeshReport:
    rep = MeshReport(cells=mesh.cell_counts(), ignored_cells=dict(mesh.ignored_cells))
    split = sum(d["tetrahedra"] for d in mesh.decomposed.values())
    for vtk_type, conn in mesh.cells.items():
        ctype = cellmod.CELL_TYPES[vtk_type]
        if vtk_type == cellmod.VTK_TETRA and split:  # the file's own tetrahedra (the split's follow)
            conn = conn[:len(conn) - split]
        cl = ctype.classify(mesh.points[conn] - mesh.center)  # the registry's one rule
        rep.degenerate += int(cl.degenerate.sum())
        rep.inverted += int(cl.inverted.sum())
        rep.folded += int(cl.folded.sum())
    for d in mesh.decomposed.values():  # polyhedra and prisms, classified as cells when split
        rep.degenerate += d["degenerate"]
        rep.inverted += d["inverted"]
        rep.folded += d["folded"]
    used = np.unique(np.concatenate([c.ravel() for c in mesh.cells.values()]))
    rep.duplicate_points = int(len(used) - len(np.unique(mesh.points[used], axis=0)))
    if f is not None:
        rep.nonfinite_values, rep.skipped_cells = check_field(mesh, f, nan_policy)
    return rep
