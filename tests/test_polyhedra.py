"""Polyhedra and prisms (issue 10 §3) and the one cell registry (§4).

POLYHEDRON (VTK 42), PENTAGONAL_PRISM (15) and HEXAGONAL_PRISM (16) are split into tetrahedra
about their centroids when read (cells.decompose: faces fanned about their face centroids, the
centroids' values the means of their nodes, ParaView's approximation), so the sampler, the
streaming kernel and the reference all see tetrahedra. Here: the split is conforming and keeps
the volume, face streams survive the child-process reader, slabs of such cells give the analytic
transmittance (reference, stored and streaming paths), a polyhedral copy of a hexahedral mesh
renders like it, OpenFOAM cases render, and the registry covers every supported type with one
classification that every user applies."""
from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np
import pytest

from conftest import assert_uniform_alpha, box_tets, real_file
from pbvr.addon.core import cells
from pbvr.addon.core.camera import Camera
from pbvr.addon.core.mesh import from_arrays, from_pyvista, read_mesh
from pbvr.addon.core.transfer_function import TransferFunction

HEX_FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]


# -- meshes -----------------------------------------------------------------------------------
def _hex_box(n=4, jitter=0.3, seed=0, lo=(-1, -1, -1), hi=(1, 1, 1)):
    """A box of n³ hexahedra, interior nodes jittered (boundary faces stay planar)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.linspace(lo[d], hi[d], n + 1) for d in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    inner = np.all((pts > lo + 1e-9) & (pts < hi - 1e-9), axis=1)
    pts[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, (inner.sum(), 3)) * (hi - lo) / n
    i, j, k = [a.ravel() for a in np.meshgrid(*[np.arange(n)] * 3, indexing="ij")]
    node = lambda a, b, c: (a * (n + 1) + b) * (n + 1) + c  # noqa: E731
    hexes = np.stack([node(i, j, k), node(i + 1, j, k), node(i + 1, j + 1, k), node(i, j + 1, k),
                      node(i, j, k + 1), node(i + 1, j, k + 1), node(i + 1, j + 1, k + 1), node(i, j + 1, k + 1)], 1)
    return pts, hexes


def _polyhedra_grid(pts, cell_faces):
    """A pyvista grid of POLYHEDRON cells, each given as a list of faces (node lists)."""
    import pyvista as pv

    cells_ = []
    for faces in cell_faces:
        st = [len(faces)] + [x for f in faces for x in [len(f), *f]]
        cells_ += [len(st)] + st
    return pv.UnstructuredGrid(np.array(cells_), np.full(len(cell_faces), 42, np.uint8), np.asarray(pts, float))


def _hex_grid(pts, hexes):
    import pyvista as pv

    return pv.UnstructuredGrid(np.column_stack([np.full(len(hexes), 8), hexes]).ravel(),
                               np.full(len(hexes), 12, np.uint8), np.asarray(pts, float))


def _prism_slab(nx=4, ny=4, nz=2, size=(2.0, 2.0, 1.0)):
    """A box of pentagonal and hexagonal prisms: cell (i, j) is the square [x_i, x_i+1] × [y_j,
    y_j+1] with its bottom and top edges split at the midpoint (collinear nodes, shared with the
    row below and above): a hexagon inside, a pentagon in the first and last rows; nz layers."""
    import pyvista as pv

    X, Y, Z = size
    xs = np.linspace(-X / 2, X / 2, 2 * nx + 1)  # corners and midpoints
    ys = np.linspace(-Y / 2, Y / 2, ny + 1)
    zs = np.linspace(0.0, Z, nz + 1)
    ids = {}

    def node(a, b, c):
        return ids.setdefault((a, b, c), len(ids))

    cells_, types = [], []
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                ring = [(2 * i, j)]
                if j > 0:
                    ring.append((2 * i + 1, j))
                ring += [(2 * i + 2, j), (2 * i + 2, j + 1)]
                if j < ny - 1:
                    ring.append((2 * i + 1, j + 1))
                ring.append((2 * i, j + 1))
                bottom = [node(a, b, k) for a, b in ring]
                top = [node(a, b, k + 1) for a, b in ring]
                cells_ += [len(ring) * 2, *bottom, *top]
                types.append(16 if len(ring) == 6 else 15)
    pts = np.array([(xs[a], ys[b], zs[c]) for (a, b, c) in ids], float)
    return pv.UnstructuredGrid(np.array(cells_), np.array(types, np.uint8), pts)


def _render_ref(mesh, field, tf, cam, split=False):
    """The exact reference of a mesh: render_reference, or (``split``, or for the cell types it
    does not take) the registry's tetrahedral split (cells.tetrahedralize) through
    render_tetrahedra."""
    from pbvr.addon.core.reference import ReferenceRenderError, render_reference, render_tetrahedra

    if not split:
        try:
            return render_reference(mesh, field, tf, cam)
        except ReferenceRenderError:
            pass
    xs, vs = [], []
    for t, conn in mesh.cells.items():
        v = field.values[conn] if field.association == "point" else field.values[mesh.cell_ids[t]]
        x, w = cells.tetrahedralize(t, mesh.points[conn], v)
        xs.append(x), vs.append(w)
    return render_tetrahedra(np.concatenate(xs), np.concatenate(vs), tf, cam, center=mesh.center)


def _constant_tf(alpha, unit, lo=0.0, hi=2.0):
    return TransferFunction.from_colormap("grayscale", (lo, hi), opacity=alpha, unit_length=unit)


# -- the split itself ---------------------------------------------------------------------------
def _tet_faces(tets):
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]])
    f = np.sort(f, axis=1)
    _, counts = np.unique(f, axis=0, return_counts=True)
    return f, counts


@pytest.mark.parametrize("kind", ["polyhedra", "prisms"])
def test_split_is_conforming_and_keeps_the_volume(kind):
    """Every face of the tetrahedra is shared by exactly two of them or lies on the box's
    boundary (watertight: neighbours fan shared faces alike), the tetrahedra are positively
    oriented, and they fill the box exactly; the centroids carry the means of their nodes."""
    if kind == "polyhedra":
        pts, hexes = _hex_box(3, jitter=0.3)
        grid = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes])
        box = (-1, 1, -1, 1, -1, 1)
    else:
        grid = _prism_slab(3, 3, 2)
        box = (-1, 1, -1, 1, 0, 1)
    grid.point_data["s"] = grid.points @ np.array([0.3, -0.2, 0.5]) + 1.0
    mesh = from_pyvista(grid)
    assert list(mesh.cells) == [cells.VTK_TETRA]
    tets = mesh.cells[cells.VTK_TETRA]
    x = mesh.points[tets]
    sv = cells.Tetra.signed_volume(x)
    vol = np.prod(np.diff(np.reshape(box, (3, 2)), axis=1))
    assert sv.min() > 0 and abs(sv.sum() - vol) < 1e-12 * vol
    faces, counts = _tet_faces(tets)
    assert counts.max() == 2
    single = np.unique(faces, axis=0, return_counts=True)
    outer = single[0][single[1] == 1]
    p = mesh.points[outer]
    on_box = np.zeros(len(outer), bool)
    for ax in range(3):
        for b in box[2 * ax:2 * ax + 2]:
            on_box |= np.all(np.abs(p[:, :, ax] - b) < 1e-12, axis=1)
    assert on_box.all()
    # the added points carry the means of the nodes: a linear field stays exactly linear
    assert np.allclose(mesh.point_data["s"], mesh.points @ np.array([0.3, -0.2, 0.5]) + 1.0, atol=1e-13)
    counts = mesh.cell_counts()
    assert sum(counts.values()) == grid.n_cells and cells.vtk_type_name(cells.VTK_TETRA) not in counts
    assert mesh.n_source_cells == grid.n_cells


def test_prism_volumes_and_orientation_agree_with_vtk():
    """Prism volumes from the split equal VTK's (vtkCellSizeFilter) for sheared regular prisms
    (planar faces: both are exact); a prism listed with its top and bottom exchanged is inverted, and still renders as
    its mirror image (positive tetrahedra)."""
    import pyvista as pv

    rng = np.random.default_rng(4)
    for t, k in ((15, 5), (16, 6)):
        ang = np.arange(k) * 2 * np.pi / k
        base = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(k)])
        xyz = np.concatenate([base, base + [0.1, -0.2, 1.3]])
        xyz = xyz @ (np.eye(3) + rng.uniform(-0.3, 0.3, (3, 3))).T  # sheared: faces stay planar
        grid = pv.UnstructuredGrid(np.array([2 * k, *range(2 * k)]), np.array([t], np.uint8), xyz)
        vtk_vol = float(grid.compute_cell_sizes().cell_data["Volume"][0])
        cl = cells.REGISTRY[t].classify(xyz[None])
        assert abs(cl.signed[0] - vtk_vol) < 1e-12 * vtk_vol
        assert not cl.inverted[0] and not cl.folded[0] and not cl.degenerate[0]
        flipped = xyz[list(range(k, 2 * k)) + list(range(k))]
        cl = cells.REGISTRY[t].classify(flipped[None])
        assert cl.inverted[0] and not cl.degenerate[0]
        tets, _ = cells.tetrahedralize(t, flipped[None])
        assert cells.Tetra.signed_volume(tets).min() > 0
        # planar faces: exact volume of the regular prism
        reg = np.concatenate([base, base + [0, 0, 1.0]])
        assert abs(cells.REGISTRY[t].classify(reg[None]).volume[0] - k / 2 * np.sin(2 * np.pi / k)) < 1e-12


def test_polyhedra_with_inconsistent_or_inward_faces():
    """Readers do not all wind polyhedron faces alike: a face listed inwards is turned round; a
    cell whose faces all point inwards is inverted (and renders); a non-star-shaped cell is
    folded; a flat one degenerate."""
    pts, hexes = _hex_box(1, jitter=0.0, lo=(0, 0, 0), hi=(1, 1, 1))
    h = hexes[0]
    faces = [list(h[f]) for f in HEX_FACES]

    def dec(fs, p=pts):
        off = np.concatenate([[0], np.cumsum([len(f) for f in fs])])
        return cells.decompose(p, off, np.concatenate(fs), np.zeros(len(fs), np.int64), 1)

    ok = dec(faces)
    assert ok.classes.counts() == {"degenerate": 0, "inverted": 0, "folded": 0}
    assert abs(ok.classes.volume[0] - 1.0) < 1e-14
    mixed = [f[::-1] if i in (1, 2) else f for i, f in enumerate(faces)]  # two neighbouring faces inwards
    d = dec(mixed)
    assert d.classes.counts() == {"degenerate": 0, "inverted": 0, "folded": 0}
    assert cells.Tetra.signed_volume(np.concatenate([pts, d.new_points])[d.tets]).min() > 0
    d = dec([f[::-1] for f in faces])
    assert d.classes.counts() == {"degenerate": 1 - 1, "inverted": 1, "folded": 0}
    flat = pts.copy()
    flat[:, 2] = 0.0
    assert dec(faces, flat).classes.degenerate[0]
    # a U-shaped prism: its node mean lies in the notch, so it is not star-shaped about it
    ring = np.array([(0, 0), (3, 0), (3, 3), (2, 3), (2, 1), (1, 1), (1, 3), (0, 3)], float)
    up = np.concatenate([np.column_stack([ring, np.zeros(8)]), np.column_stack([ring, np.ones(8)])])
    u_faces = [list(range(7, -1, -1)), list(range(8, 16))] + [[i, (i + 1) % 8, (i + 1) % 8 + 8, i + 8] for i in range(8)]
    d = dec(u_faces, up)
    assert d.classes.folded[0] and not d.classes.inverted[0] and abs(d.classes.signed[0] - 7.0) < 1e-12


def test_face_streams_survive_the_child_process_reader(tmp_path):
    """read_mesh (VTK in a child process, arrays handed over as .npy files) gives the same
    decomposed mesh as reading in this process, for .vtu and legacy .vtk, with mixed cells; the
    legacy padded stream (VTK < 9.4) parses to the same arrays."""
    import pyvista as pv

    from pbvr.addon.core import vtk_read

    pts, hexes = _hex_box(2, jitter=0.2)
    grid = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes[:-1]])
    hexc = pv.UnstructuredGrid(np.array([8, *hexes[-1]]), np.array([12], np.uint8), pts)
    both = pv.merge([grid, hexc], merge_points=True)
    both.point_data["s"] = both.points[:, 0] + 2.0
    both.cell_data["c"] = np.arange(both.n_cells, dtype=float)
    a = vtk_read.grid_arrays(both)
    legacy = vtk_read.polyhedron_arrays(both, legacy=True)
    for k, v in legacy.items():
        assert np.array_equal(a[k], v), k
    here = from_arrays(a)
    for ext in ("vtu", "vtk"):
        path = str(tmp_path / f"poly.{ext}")
        both.save(path)
        m = read_mesh(path)
        assert m.cell_counts() == {"POLYHEDRON": 7, "HEXAHEDRON": 1}
        assert m.decomposed["POLYHEDRON"]["cells"] == 7 and not m.ignored_cells
        assert np.array_equal(m.cells[10], here.cells[10]) and np.array_equal(m.cell_ids[10], here.cell_ids[10])
        assert np.allclose(m.points, here.points) and np.allclose(m.point_data["s"], m.points[:, 0] + 2.0)
        assert np.array_equal(m.scalar_field("c").values, np.arange(8.0))


# -- rendering ------------------------------------------------------------------------------------
SLAB_CAM = dict(position=[0.03, -0.02, 5.0], target=[0.03, -0.02, 0.5], up=[0, 1, 0], ortho_scale=1.7,
                width=24, height=24)


@pytest.mark.parametrize("kind", ["polyhedra", "prisms"])
def test_polyhedral_slab_matches_analytic_transmittance_reference(kind):
    """A constant-opacity slab of thickness L built from polyhedral cells (jittered, non-planar
    faces) or from pentagonal and hexagonal prisms: the reference gives 1 − (1 − α)^(L/u) at every
    pixel to its precision (1e-4): the split is watertight and fills the slab exactly."""
    from pbvr.addon.core.reference import render_reference

    if kind == "polyhedra":
        pts, hexes = _hex_box(4, jitter=0.3, lo=(-1, -1, 0), hi=(1, 1, 1))
        grid = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes])
    else:
        grid = _prism_slab(4, 4, 2)
    grid.point_data["s"] = np.ones(grid.n_points)
    mesh = from_pyvista(grid)
    alpha, unit = 0.3, 0.5
    tf = _constant_tf(alpha, unit)
    cam = Camera("ortho", **SLAB_CAM)
    img = render_reference(mesh, mesh.scalar_field("s"), tf, cam)
    expect = 1.0 - (1.0 - alpha) ** (1.0 / unit)
    assert np.abs(img.rgba[..., 3] - expect).max() < 1e-4


@pytest.mark.parametrize("path", ["STREAMING", "STORED"])
def test_polyhedral_slab_pbvr_paths(scene, tmp_path, path):
    """The same slab, prisms and polyhedra in one file, through api.render on the streaming and the
    stored path: the alpha is the analytic one within the image's own standard error."""
    import pyvista as pv

    from pbvr.addon import api

    pts, hexes = _hex_box(4, jitter=0.3, lo=(-1, -1, 0), hi=(1, 1, 0.5))
    poly = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes])
    prisms = _prism_slab(4, 4, 1, size=(2.0, 2.0, 0.5))
    prisms.points[:, 2] += 0.5  # on top of the polyhedra: one slab of thickness 1
    grid = pv.merge([poly, prisms], merge_points=True)
    grid.point_data["s"] = np.ones(grid.n_points)
    file = str(tmp_path / "slab.vtu")
    grid.save(file)
    alpha, unit = 0.3, 0.5
    api.import_volume(file, field="s", tf=_constant_tf(alpha, unit), unit_length=unit)
    api.set_scene_camera(scene, Camera("ortho", **SLAB_CAM))
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading, s.render_path = 32, 1, 5, "NONE", path
    image = api.render(scene)
    assert image.meta["path"] == path.lower()
    expect = 1.0 - (1.0 - alpha) ** (1.0 / unit)
    assert_uniform_alpha(image, expect)


def test_polyhedral_copy_of_a_hexahedral_mesh_renders_like_it():
    """A jittered hexahedral mesh and its copy with every hexahedron written as a 6-face
    polyhedron. With a linear field both are exact (the field is linear on every tetrahedron of
    either split and the boundary is the same), so the images agree to the reference's precision.
    With a bilinear term the two splits differ by the stated approximation, O(h²·|∂²s/∂x∂y|):
    here h = 0.5 and s_xy = 0.8, so the scalars differ by up to about h²·s_xy/8 = 0.025 (of a TF
    range of 3), and the images by the same order (measured: max 0.022, mean 0.002 of the RGBA;
    bounds 0.04 and 0.004)."""
    pts, hexes = _hex_box(4, jitter=0.25)
    hgrid = _hex_grid(pts, hexes)
    pgrid = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes])
    cam = Camera("persp", position=[2.6, -3.1, 2.2], target=[0, 0, 0], up=[0, 0, 1], fov_deg=36.0,
                 width=28, height=28)
    tf = TransferFunction.from_colormap("viridis", (-1.0, 2.0), opacity_points=[(-1.0, 0.05), (2.0, 0.9)],
                                        unit_length=0.8)
    for name, f, tol_max, tol_mean in (("linear", lambda p: 0.5 + 0.3 * p[:, 0] - 0.4 * p[:, 1] + 0.2 * p[:, 2], 2e-4, 5e-5),
                                       ("bilinear", lambda p: 0.5 + 0.8 * p[:, 0] * p[:, 1] + 0.3 * p[:, 2], 0.04, 0.004)):
        hgrid.point_data["s"] = f(hgrid.points)
        pgrid.point_data["s"] = f(pgrid.points)
        hm, pm = from_pyvista(hgrid), from_pyvista(pgrid)
        assert np.allclose(pm.point_data["s"][:len(pts)], f(pts))
        a = _render_ref(hm, hm.scalar_field("s"), tf, cam).rgba.astype(np.float64)
        b = _render_ref(pm, pm.scalar_field("s"), tf, cam).rgba.astype(np.float64)
        assert a[..., 3].mean() > 0.2
        d = np.abs(a - b)
        assert d.max() < tol_max and d.mean() < tol_mean, (name, d.max(), d.mean())


# -- OpenFOAM -------------------------------------------------------------------------------------
def _foam_header(cls, obj):
    return ("FoamFile\n{\n    version 2.0;\n    format ascii;\n    class " + cls + ";\n    object " + obj
            + ";\n}\n")


def _write_refined_foam_case(folder):
    """An OpenFOAM case (ASCII polyMesh) of [0, 2] × [0, 1] × [0, 1]: 2 × 2 coarse cells left of
    x = 1, 4 × 4 fine cells right of it, one layer in z. The coarse cells at x = 1 have hanging
    nodes (split side faces, pentagonal top and bottom): polyhedra; the others are hexahedra.
    A cell field p = x of the cell centre, a point field by the reader's interpolation."""
    coarse = [(x, y) for x in np.linspace(0, 1, 3) for y in np.linspace(0, 1, 3)]
    fine = [(x, y) for x in np.linspace(1, 2, 5) for y in np.linspace(0, 1, 5)]
    nodes2 = sorted(set((round(x, 9), round(y, 9)) for x, y in coarse + fine))
    index2 = {p: i for i, p in enumerate(nodes2)}
    n2 = len(nodes2)
    rects = [(x, x + 0.5, y, y + 0.5) for x in (0.0, 0.5) for y in (0.0, 0.5)]
    rects += [(x, x + 0.25, y, y + 0.25) for x in np.arange(4) * 0.25 + 1 for y in np.arange(4) * 0.25]
    cell_faces = []
    for x0, x1, y0, y1 in rects:
        on = [p for p in nodes2 if x0 - 1e-9 <= p[0] <= x1 + 1e-9 and y0 - 1e-9 <= p[1] <= y1 + 1e-9
              and (abs(p[0] - x0) < 1e-9 or abs(p[0] - x1) < 1e-9 or abs(p[1] - y0) < 1e-9 or abs(p[1] - y1) < 1e-9)]
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        ring = [index2[p] for p in sorted(on, key=lambda p: math.atan2(p[1] - cy, p[0] - cx))]  # CCW
        faces = [ring[::-1], [i + n2 for i in ring]]  # bottom (−z), top (+z)
        for a, b in zip(ring, ring[1:] + ring[:1]):
            faces.append([a, b, b + n2, a + n2])
        cell_faces.append(faces)
    owner, where = {}, {}
    internal, boundary = [], []
    for c, faces in enumerate(cell_faces):
        for f in faces:
            key = frozenset(f)
            if key in owner:
                internal.append((owner[key], c, where[key]))
                del owner[key]
            else:
                owner[key], where[key] = c, f
    boundary = [(c, where[k]) for k, c in owner.items()]
    internal.sort(key=lambda t: (t[0], t[1]))
    boundary.sort(key=lambda t: t[0])
    faces = [f for _, _, f in internal] + [f for _, f in boundary]
    own = [o for o, _, _ in internal] + [o for o, _ in boundary]
    nei = [n for _, n, _ in internal]
    pts = [(x, y, 0.0) for x, y in nodes2] + [(x, y, 1.0) for x, y in nodes2]
    poly = os.path.join(folder, "constant", "polyMesh")
    os.makedirs(poly)
    os.makedirs(os.path.join(folder, "system"))
    os.makedirs(os.path.join(folder, "0"))
    with open(os.path.join(poly, "points"), "w") as fh:
        fh.write(_foam_header("vectorField", "points") + f"{len(pts)}\n(\n"
                 + "".join(f"({x:.12g} {y:.12g} {z:.12g})\n" for x, y, z in pts) + ")\n")
    with open(os.path.join(poly, "faces"), "w") as fh:
        fh.write(_foam_header("faceList", "faces") + f"{len(faces)}\n(\n"
                 + "".join(f"{len(f)}({' '.join(map(str, f))})\n" for f in faces) + ")\n")
    for name, vals in (("owner", own), ("neighbour", nei)):
        with open(os.path.join(poly, name), "w") as fh:
            fh.write(_foam_header("labelList", name) + f"{len(vals)}\n(\n" + "\n".join(map(str, vals)) + "\n)\n")
    with open(os.path.join(poly, "boundary"), "w") as fh:
        fh.write(_foam_header("polyBoundaryMesh", "boundary") + "1\n(\n    walls\n    {\n        type wall;\n"
                 f"        nFaces {len(boundary)};\n        startFace {len(internal)};\n    }}\n)\n")
    with open(os.path.join(folder, "system", "controlDict"), "w") as fh:
        fh.write(_foam_header("dictionary", "controlDict") + "application icoFoam;\nstartFrom startTime;\n"
                 "startTime 0;\nstopAt endTime;\nendTime 1;\ndeltaT 1;\nwriteControl timeStep;\n"
                 "writeInterval 1;\n")
    centres = [(x0 + x1) / 2 for x0, x1, _, _ in rects]
    with open(os.path.join(folder, "0", "p"), "w") as fh:
        fh.write(_foam_header("volScalarField", "p") + "dimensions [0 2 -2 0 0 0 0];\n"
                 f"internalField nonuniform List<scalar> {len(centres)}\n(\n" + "\n".join(f"{c:.12g}" for c in centres)
                 + "\n);\nboundaryField\n{\n    walls\n    {\n        type zeroGradient;\n    }\n}\n")
    path = os.path.join(folder, "case.foam")
    open(path, "w").close()
    return path, len(rects)


FOAM_CAM = dict(position=[1.0, 0.5, 5.0], target=[1.0, 0.5, 0.5], up=[0, 1, 0], ortho_scale=0.9, width=24, height=24)


@pytest.mark.parametrize("decompose", [False, True])
def test_openfoam_polyhedral_case_renders(tmp_path, decompose):
    """A hand-written OpenFOAM case with polyhedral cells (hanging nodes), read through the child
    process: without the reader's decomposition (VTK ≥ 9.3 has none, its polyhedra arrive as
    POLYHEDRON) our split renders them; with it (older VTKs: the reader's option; here, where it is
    gone, VTK's own tetrahedral split of the read cells) they arrive as ordinary cells. Either way
    the constant-opacity slab gives the analytic alpha."""
    import pyvista as pv

    path, n_cells = _write_refined_foam_case(str(tmp_path / "refined"))
    reader = pv.OpenFOAMReader(path)
    if decompose:
        if hasattr(reader.reader, "SetDecomposePolyhedra"):  # VTK < 9.3: the reader's own split
            reader.reader.SetDecomposePolyhedra(True)
            grid = reader.read()["internalMesh"]
        else:  # VTK >= 9.3 dropped it: VTK's decomposition of the read cells (vtkDataSetTriangleFilter)
            grid = reader.read()["internalMesh"].triangulate()
        mesh = from_pyvista(grid)
        assert cells.VTK_TETRA in mesh.cells and 42 not in mesh.cells
    else:
        mesh = read_mesh(path)  # the child process, the reader's own default
        assert mesh.cell_counts() == {"POLYHEDRON": 2, "HEXAHEDRON": n_cells - 2}
        assert mesh.decomposed["POLYHEDRON"]["folded"] == 0
    p = mesh.scalar_field("p")
    alpha, unit = 0.4, 0.5
    tf = _constant_tf(alpha, unit, 0.0, 2.0)
    img = _render_ref(mesh, p, tf, Camera("ortho", **FOAM_CAM))
    expect = 1.0 - (1.0 - alpha) ** (1.0 / unit)
    assert np.abs(img.rgba[..., 3] - expect).max() < 1e-4
    if not decompose:  # the polyhedra's tetrahedra carry their cell's value (p = 0.75 at x ∈ [0.5, 1])
        vals = np.asarray(mesh.cell_data["p"], float)[mesh.cell_ids[cells.VTK_TETRA]]
        assert np.allclose(vals, 0.75)


def test_openfoam_cavity_renders(tmp_path):
    """The real OpenFOAM cavity (hexahedra, 6 time steps), unzipped into a temporary folder, read
    through the child process and rendered: its 400 cells, a finite image with opacity where the
    pressure field is opaque, the same through the polyhedral copy of its cells."""
    zpath = real_file("openfoam_cavity.zip")
    with zipfile.ZipFile(zpath) as z:
        z.extractall(tmp_path)
    path = str(tmp_path / "OpenFOAM" / "cavity" / "case.foam")
    mesh = read_mesh(path, step=2)
    assert mesh.cell_counts() == {"HEXAHEDRON": 400} and len(mesh.time_values) == 6
    f = mesh.scalar_field("p")
    lo, hi = f.range
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.1), (hi, 0.8)],
                                        unit_length=0.02)
    b = mesh.bounds
    c = (b[0] + b[1]) / 2
    cam = Camera("ortho", position=[c[0], c[1], 1.0], target=list(c), up=[0, 1, 0],
                 ortho_scale=float(np.ptp(b[:, :2], axis=0).max()) * 0.9, width=20, height=20)
    a = _render_ref(mesh, f, tf, cam)
    assert np.all(np.isfinite(a.rgba)) and a.rgba[..., 3].min() > 0.05
    # the cavity's hexahedra as polyhedra (face streams through the child reader) render alike:
    # exactly for the cell field (constant per cell, planar faces), within the split's
    # approximation for the point field
    from pbvr.addon.core.mesh import ScalarField

    hexes = mesh.cells[cells.VTK_HEXAHEDRON]
    pgrid = _polyhedra_grid(mesh.points, [[list(h[f_]) for f_ in HEX_FACES] for h in hexes])
    cvals = np.asarray(mesh.cell_data["p"], float)[mesh.cell_ids[cells.VTK_HEXAHEDRON]]
    pgrid.cell_data["pc"] = cvals
    pgrid.point_data["p"] = np.asarray(mesh.point_data["p"], float)
    pfile = str(tmp_path / "cavity_poly.vtu")
    pgrid.save(pfile)
    pm = read_mesh(pfile)
    assert pm.cell_counts() == {"POLYHEDRON": 400}
    assert f.association == "point"
    b_point = _render_ref(pm, pm.scalar_field("p"), tf, cam).rgba
    d = np.abs(b_point - a.rgba)
    assert d.max() < 0.05 and d.mean() < 0.005, (d.max(), d.mean())
    hex_cell = ScalarField("p", "", "cell", np.asarray(mesh.cell_data["p"], float))
    a_cell = _render_ref(mesh, hex_cell, tf, cam, split=True).rgba
    b_cell = _render_ref(pm, pm.scalar_field("pc"), tf, cam).rgba
    assert a_cell[..., 3].min() > 0.05 and np.abs(b_cell - a_cell).max() < 1e-4


# -- the registry -----------------------------------------------------------------------------------
def test_registry_covers_every_supported_type_and_all_users_agree(tmp_path):
    """`python -m pbvr info` lists every registry type as supported and nothing else; every type
    has a class with its split, classification and bounds; the split keeps the classified volume;
    the sampler, the streaming tables and the reference count the same degenerate and inverted
    cells by the one rule; the streaming node orders are the registry's."""
    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import sampling, streaming
    from pbvr.addon.core.reference import render_reference

    grid = _prism_slab(2, 3, 1)
    grid.point_data["s"] = np.ones(grid.n_points)
    path = str(tmp_path / "prisms.vtu")
    grid.save(path)
    info = cli.cmd_info(cli.build_parser().parse_args(["info", path]))
    assert info["supported_cell_types"] == [c.name for c in cells.REGISTRY.values()]
    assert set(info["cells"]) == {"PENTAGONAL_PRISM", "HEXAGONAL_PRISM"} and not info["ignored_cells"]
    assert info["decomposed"]["HEXAGONAL_PRISM"]["cells"] == info["cells"]["HEXAGONAL_PRISM"] == 2
    for name in ("POLYHEDRON", "PENTAGONAL_PRISM", "HEXAGONAL_PRISM"):
        assert name in info["supported_cell_types"]
    rng = np.random.default_rng(1)
    for t, c in cells.REGISTRY.items():
        assert c.vtk_type == t and c.name == cells.vtk_type_name(t)
        for attr in ("tetrahedralize", "classify", "field_bounds"):
            assert callable(getattr(c, attr))
        assert c.stream_kind in (None, "tet", "hex") and (c.stream_kind is None) == (c.stream_nodes is None)
        if c is cells.Polyhedron:
            continue
        if c.decomposed_at_load:
            k = c.n_nodes // 2
            ang = np.arange(k) * 2 * np.pi / k
            base = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(k)])
            xyz = np.concatenate([base, base + [0, 0, 1.0]])[None]
        else:  # an affine image of the reference cell: every split is exact in volume
            A = np.eye(3) + rng.uniform(-0.2, 0.2, (3, 3))
            xyz = (c._geometric(c.node_pcoords) @ A.T + [0.3, -0.1, 2.0])[None]
        cl = c.classify(xyz)
        tets, _ = cells.tetrahedralize(t, xyz)
        assert not (cl.degenerate[0] or cl.folded[0]), c.name
        # VTK's wedges are upright with their base's normal pointing away from the top
        assert cl.inverted[0] == (getattr(c, "orientation", 1) < 0), c.name
        assert abs(cells.Tetra.volume(tets).sum() - cl.volume[0]) < 1e-10 * cl.volume[0], c.name
        lo, hi = c.field_bounds(np.linspace(0, 1, xyz.shape[1])[None])
        assert lo[0] <= 1e-12 and hi[0] >= 1.0 - 1e-12
    assert streaming.HEX_NODE_ORDER == {t: list(c.stream_nodes) for t, c in cells.CELL_TYPES.items() if c.stream_kind == "hex"}
    # one rule: a mesh of tetrahedra, hexahedra and wedges with degenerate and inverted cells
    import pyvista as pv

    tp, tt = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3), jitter=0.2)
    tt = tt.copy()
    tt[:7, [2, 3]] = tt[:7, [3, 2]]  # 7 inverted tetrahedra
    flat = np.array([[0, 1, 2, 2]]) + 0  # a degenerate tetrahedron (repeated node)
    hp, hx = _hex_box(2, jitter=0.2, lo=(2, -1, -1), hi=(4, 1, 1))
    hx = hx.copy()
    hx[:3] = hx[:3][:, [4, 5, 6, 7, 0, 1, 2, 3]]  # 3 inverted hexahedra
    flat_hex = hx[3:4].copy()
    flat_hex[0, 4:] = flat_hex[0, :4]  # a flat hexahedron
    wedge = np.array([[hx[4, 0], hx[4, 1], hx[4, 2], hx[4, 4], hx[4, 5], hx[4, 6]]]) + len(tp)
    wedge_inv = wedge[:, [3, 4, 5, 0, 1, 2]]
    cells_ = np.concatenate([np.column_stack([np.full(len(tt), 4), tt]).ravel(), [4, *flat[0]],
                             np.column_stack([np.full(len(hx), 8), hx + len(tp)]).ravel(), [8, *(flat_hex[0] + len(tp))],
                             [6, *wedge[0]], [6, *wedge_inv[0]]])
    types = np.concatenate([np.full(len(tt) + 1, 10), np.full(len(hx) + 1, 12), [13, 13]]).astype(np.uint8)
    g = pv.UnstructuredGrid(cells_, types, np.vstack([tp, hp]))
    g.point_data["s"] = np.ones(g.n_points)
    mesh = from_pyvista(g)
    f = mesh.scalar_field("s")
    tf = _constant_tf(0.3, 0.5)
    sampler = sampling.ParticleSampler(mesh, f, tf, 0.05)
    assert (sampler.n_degenerate, sampler.n_inverted) == (2, 7 + 3 + 1)
    geo = {k: streaming.StreamGeometry.build(mesh, kind=k) for k in ("tet", "hex")}
    assert sum(g_.n_degenerate for g_ in geo.values()) == sampler.n_degenerate
    assert sum(g_.n_inverted for g_ in geo.values()) == sampler.n_inverted
    per_type = {t: cells.CELL_TYPES[t].classify(mesh.points[c]) for t, c in mesh.cells.items()}
    assert sum(c.degenerate.sum() for c in per_type.values()) == 2
    tet_only = type(mesh)(points=mesh.points, cells={10: mesh.cells[10]}, cell_ids={10: mesh.cell_ids[10]},
                          point_data=mesh.point_data)
    cam = Camera("ortho", position=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=2.0, width=8, height=8)
    ref = render_reference(tet_only, tet_only.scalar_field("s"), tf, cam)
    assert ref.meta["degenerate_cells"] == per_type[10].degenerate.sum() == 1
    assert json.dumps(info)  # info stays plain JSON


def test_import_report_counts_polytopes_as_cells():
    """The import report (validation.mesh_report) lists polyhedra and prisms as the file has them
    and classifies them as cells by the same rule: an inverted prism and a flat polyhedron are
    counted once each, not per tetrahedron."""
    import pyvista as pv

    from pbvr.addon.core.validation import mesh_report

    grid = _prism_slab(2, 3, 1)
    conn = np.asarray(grid.cell_connectivity).reshape(-1)
    off = np.asarray(grid.cell_offsets)
    k = (off[1] - off[0]) // 2
    first = conn[off[0]:off[1]]
    conn[off[0]:off[1]] = np.concatenate([first[k:], first[:k]])  # cell 0 upside down: inverted
    cells_ = np.concatenate([[off[i + 1] - off[i], *conn[off[i]:off[i + 1]]] for i in range(grid.n_cells)])
    g = pv.UnstructuredGrid(cells_, np.asarray(grid.celltypes), np.asarray(grid.points))
    pts, hexes = _hex_box(1, jitter=0.0, lo=(3, 0, 0), hi=(4, 1, 0))  # flat: zero height
    flat = _polyhedra_grid(pts, [[list(hexes[0][f]) for f in HEX_FACES]])
    both = pv.merge([g, flat], merge_points=False)
    both.point_data["s"] = np.ones(both.n_points)
    mesh = from_pyvista(both)
    rep = mesh_report(mesh, mesh.scalar_field("s"))
    assert rep.cells == {"PENTAGONAL_PRISM": 4, "HEXAGONAL_PRISM": 2, "POLYHEDRON": 1}
    assert (rep.inverted, rep.degenerate, rep.folded) == (1, 1, 0)
    assert "1 inverted" in rep.summary() and "1 degenerate" in rep.summary()


def test_surfaces_of_polyhedral_meshes(tmp_path):
    """The boundary surface and an isosurface of a polyhedral mesh, from the read VolumeMesh (its
    tetrahedra) and from the file (VTK's own polyhedra): the unit cube's area 6 and the plane
    x = 0.5's area 1, both ways."""
    from pbvr.addon.core import geometry

    pts, hexes = _hex_box(3, jitter=0.0, lo=(0, 0, 0), hi=(1, 1, 1))
    grid = _polyhedra_grid(pts, [[list(h[f]) for f in HEX_FACES] for h in hexes])
    grid.point_data["s"] = grid.points[:, 0]
    path = str(tmp_path / "cube.vtu")
    grid.save(path)
    for src in (read_mesh(path), path):
        b = geometry.boundary_surface(src)
        iso = geometry.isosurface(src, "s", [0.5])
        assert abs(b.area - 6.0) < 1e-12 and abs(iso.area - 1.0) < 1e-12
        assert np.allclose(iso.vertices[:, 0], 0.5)
