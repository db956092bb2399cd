"""Generation speed per cell type (issue 4): particles/s, cells/s and memory per particle, on a
generated mesh of each type with ≥ 1M cells (tests/test_cells.py's slab builder: a jittered box
of cubes filled with cells of one type, curved interior nodes for quadratic types) and on the
real files. One process, Poisson thinning with the Jacobian correction; the opacity is a ramp
over the field so the thinning does real work. Writes bench/results/cells.{md,json}.

Run: ``.venv/bin/python bench/bench_cells.py [--quick]`` (--quick: ~50k cells per type).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))
from common import REAL, machine, save, table  # noqa: E402

CUBES_PER_TYPE = {  # cubes per axis so that the cell count is ≥ 1M (cells per cube in brackets)
    "TETRA": 56, "HEXAHEDRON": 100, "VOXEL": 100, "WEDGE": 80, "PYRAMID": 56,  # 6, 1, 1, 2, 6
    "QUADRATIC_TETRA": 56, "QUADRATIC_HEXAHEDRON": 100, "QUADRATIC_WEDGE": 80, "QUADRATIC_PYRAMID": 56,
    "TRIQUADRATIC_HEXAHEDRON": 100,
}
REAL_FILES = [("bluntfin_tet.vtu", "Density"), ("CylinderQuadratic.vtk", "pressure"), ("hexa.vtk", "scalars"),
              ("disk_out_ref.vtu", "Temp"), ("notch_disp.vtu", "Nodal Displacement"),
              ("AngularSector.vtk", "Coordinates"), ("TriQuadraticHexahedron.vtu", "Coordinates"),
              ("QuadraticPyramid.vtu", "DistanceToCenter"), ("QuadraticWedge.vtu", "DistanceToCenter")]
REPS = 4


def measure(label, mesh, field, target_per_rep=2_000_000):
    from pbvr.addon.core import sampling
    from pbvr.addon.core.transfer_function import TransferFunction

    f = mesh.scalar_field(field)
    lo, hi = f.range
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.05), (hi, 0.5)], unit_length=1.0)
    # radius for about target_per_rep particles per repetition: E[n] ∝ 1/r²
    probe = sampling.ParticleSampler(mesh, f, tf, 1.0)
    e1 = probe.expected_per_repetition()
    r = float(np.sqrt(e1 / target_per_rep)) if e1 > 0 else 1.0
    t0 = time.perf_counter()
    sampler = sampling.ParticleSampler(mesh, f, tf, r)
    prep = time.perf_counter() - t0
    t0 = time.perf_counter()
    p = sampler.generate(REPS, seed=1)
    gen = time.perf_counter() - t0
    n_cells = mesh.n_cells
    return {"mesh": label, "types": ",".join(sorted({__import__("pbvr.addon.core.cells", fromlist=["x"]).vtk_type_name(t)
                                                      for t in mesh.cells})),
            "cells": n_cells, "particles/rep": p.count / REPS, "prepare s": prep, "generate s": gen,
            "particles/s": p.count / gen, "cells/s": REPS * n_cells / gen,
            "bytes/particle": p.nbytes_per_particle(), "load": os.getloadavg()[0]}


def main():
    from pbvr.addon.core import cells
    from pbvr.addon.core.mesh import read_mesh
    from test_cells import slab

    quick = "--quick" in sys.argv
    rows = []
    for name, n in CUBES_PER_TYPE.items():
        vtk_type = getattr(cells, f"VTK_{name}")
        if vtk_type not in cells.CELL_TYPES:
            continue
        m = max(4, n // 8) if quick else n
        t0 = time.perf_counter()
        mesh = slab(vtk_type, n=(m, m, m), hi=(1.0, 1.0, 1.0))
        build = time.perf_counter() - t0
        row = measure(f"generated {name}", mesh, "s")
        row["build s"] = build
        rows.append(row)
        print(row, flush=True)
        del mesh
    for fname, field in REAL_FILES:
        path = os.path.join(REAL, fname)
        if os.path.exists(path):
            rows.append(measure(fname, read_mesh(path), field, target_per_rep=500_000))
            print(rows[-1], flush=True)
    mach = machine()
    cols = ["mesh", "types", "cells", "particles/rep", "prepare s", "generate s", "particles/s", "cells/s",
            "bytes/particle", "load"]
    md = (f"# Particle generation per cell type\n\nMachine: {mach['cpu']}, {mach['cores']} cores, one process; "
          f"{mach['date']}{' (quick run)' if quick else ''}. {REPS} repetitions; the radius is set for ~2M "
          "particles per repetition on the generated meshes (~0.5M on the real files); cells/s counts every cell "
          "once per repetition; 'prepare' is the per-cell bound pass (scalar range, |det J| bound, volume), paid "
          "once per transfer function. Bytes/particle: float32 position, value, colour and normal.\n\n"
          + table(rows, cols) + "\n")
    save("cells", {"machine": mach, "rows": rows, "quick": quick}, md)
    print(md)


if __name__ == "__main__":
    main()
