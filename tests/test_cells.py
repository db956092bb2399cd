"""Cell types beyond the linear tetrahedron: shape functions against VTK, derivatives, volumes,
proven bounds (field range, |det J|), uniform sampling in physical space for distorted and curved
cells, the constant-density slab per type, gradients, tetrahedralisation, and the real meshes."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from conftest import real_file
from pbvr.addon.core import cells, sampling
from pbvr.addon.core.mesh import MeshError, VolumeMesh, from_pyvista, read_mesh
from pbvr.addon.core.transfer_function import TransferFunction

TYPES = [c for c in cells.CELL_TYPES.values()]
NON_AFFINE = [c for c in TYPES if not c.affine]
QUADRATIC = [c for c in TYPES if not c.linear]
IDS = [c.name for c in TYPES]


def reference_geometry(ct):
    """The nodes of an undistorted cell of type ``ct`` (straight edges, flat faces): the reference
    cell itself, except that a pyramid gets its apex over the base centre (VTK's parametric apex
    (0, 0, 1) stands for the whole collapsed face t = 1)."""
    pc = np.asarray(ct.node_pcoords, float)
    if not ct.collapsed:
        return pc.copy()
    t = pc[:, 2:3]
    return np.column_stack([(1 - t) * pc[:, :2] + t * 0.5, t])


def distorted(ct, rng, n=1, corner=0.08, mid=0.06, affine=True):
    """Cells near the reference geometry of ``ct``: every node moved by up to ``corner``
    (vertices) or ``mid`` (other nodes: curved edges and faces) in reference units, then a random
    affine map (if ``affine``)."""
    k = ct.n_nodes
    nv = {4: 4, 8: 8, 6: 6, 5: 5, 10: 4, 20: 8, 15: 6, 13: 5, 27: 8}[k]
    out = []
    for _ in range(n):
        x = reference_geometry(ct)
        x += np.concatenate([rng.uniform(-corner, corner, (nv, 3)), rng.uniform(-mid, mid, (k - nv, 3))])
        if affine:
            A = np.eye(3) + rng.uniform(-0.3, 0.3, (3, 3))
            x = x @ A.T * rng.uniform(0.5, 2.0) + rng.normal(size=3)
        out.append(x)
    return np.array(out)


def vtk_cell(ct, xyz):
    import pyvista as pv

    g = pv.UnstructuredGrid(np.concatenate([[ct.n_nodes], np.arange(ct.n_nodes)]),
                            np.array([ct.vtk_type], np.uint8), np.asarray(xyz, float))
    return g


def one_cell_mesh(ct, xyz, values=None):
    values = np.zeros(ct.n_nodes) if values is None else np.asarray(values, float)
    return VolumeMesh(points=np.asarray(xyz, float), cells={ct.vtk_type: np.arange(ct.n_nodes)[None]},
                      cell_ids={ct.vtk_type: np.arange(1)}, point_data={"s": values})


# -- slab meshes: a box filled with cells of one type -------------------------------------------
_KUHN = [p for p in itertools.permutations(range(3))]
_HEXC = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])


def _templates(vtk_type):
    """Cells of one unit cube in the cube's corner coordinates ×4 (integers), VTK node order."""
    C = _HEXC * 4
    lin = {
        cells.VTK_HEXAHEDRON: [C],
        cells.VTK_VOXEL: [C[[0, 1, 3, 2, 4, 5, 7, 6]]],
        cells.VTK_TETRA: [],
        # VTK's wedge: the base's right-hand normal points away from the top (vtkWedge.h)
        cells.VTK_WEDGE: [np.array([[0, 0, 0], [4, 4, 0], [4, 0, 0], [0, 0, 4], [4, 4, 4], [4, 0, 4]]),
                          np.array([[0, 0, 0], [0, 4, 0], [4, 4, 0], [0, 0, 4], [0, 4, 4], [4, 4, 4]])],
        cells.VTK_PYRAMID: [np.concatenate([C[f], [[2, 2, 2]]]) for f in
                            ([0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0])],
    }
    for perm in _KUHN:
        cur = np.zeros(3, int)
        ids = [cur.copy()]
        for axis in perm:
            cur[axis] += 4
            ids.append(cur.copy())
        t = np.array(ids)
        if np.linalg.det(t[1:] - t[0]) < 0:
            t = t[[0, 1, 3, 2]]
        lin[cells.VTK_TETRA].append(t)
    base = {cells.VTK_QUADRATIC_TETRA: cells.VTK_TETRA, cells.VTK_QUADRATIC_HEXAHEDRON: cells.VTK_HEXAHEDRON,
            cells.VTK_TRIQUADRATIC_HEXAHEDRON: cells.VTK_HEXAHEDRON, cells.VTK_QUADRATIC_WEDGE: cells.VTK_WEDGE,
            cells.VTK_QUADRATIC_PYRAMID: cells.VTK_PYRAMID}
    if vtk_type in lin:
        return lin[vtk_type]
    ct, lt = cells.CELL_TYPES[vtk_type], cells.CELL_TYPES[base[vtk_type]]
    out = []
    for t in lin[base[vtk_type]]:
        # nodes of the quadratic cell: its linear cell's map at the quadratic node pcoords
        pc = ct.node_pcoords
        N = lt.shape(pc)
        out.append(np.rint(N @ t).astype(int))
    return out


def slab(vtk_type, n=(3, 3, 3), lo=(0, 0, 0), hi=(1.5, 1.2, 0.9), jitter=0.12, curve=0.06, seed=0,
         straight=False):
    """A box of n cubes, each filled with cells of ``vtk_type``; interior vertices moved by up to
    ``jitter`` cube sizes, interior non-vertex nodes (curved edges/faces) by up to ``curve`` (with
    ``straight``, put back where the linear cell through the moved vertices has them); the
    boundary nodes stay on the box, so the volume is exactly the box's. Pyramids, half a cube
    high, get half the displacements. Returns a VolumeMesh."""
    if vtk_type in (cells.VTK_PYRAMID, cells.VTK_QUADRATIC_PYRAMID):
        jitter, curve = jitter / 2, curve / 2
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = np.asarray(n)
    temps = _templates(vtk_type)
    ct = cells.CELL_TYPES[vtk_type]
    ijk = np.stack(np.meshgrid(*[np.arange(m) for m in n], indexing="ij"), -1).reshape(-1, 3)
    allc = np.concatenate([4 * ijk[:, None, :] + t[None] for t in temps])  # (cells, k, 3) integer lattice
    keys, inv = np.unique(allc.reshape(-1, 3), axis=0, return_inverse=True)
    conn = inv.reshape(len(allc), -1)
    h = (hi - lo) / n
    pts = lo + keys / 4.0 * h
    rng = np.random.default_rng(seed)
    inner = np.all((keys > 0) & (keys < 4 * n), axis=1)
    nv = {4: 4, 8: 8, 6: 6, 5: 5, 10: 4, 20: 8, 15: 6, 13: 5, 27: 8}[ct.n_nodes]
    vert = np.zeros(len(keys), bool)
    vert[np.unique(conn[:, :nv])] = True
    amp = np.where(vert, jitter, curve)[:, None] * h
    pts = pts + np.where(inner[:, None], rng.uniform(-1, 1, pts.shape) * amp, 0.0)
    if straight and ct.n_nodes > nv:
        lt = {4: cells.Tetra, 8: cells.Hexahedron, 6: cells.Wedge, 5: cells.Pyramid}[nv]
        N = lt.shape(ct.node_pcoords[nv:])
        pts[conn[:, nv:]] = np.einsum("pk,nkd->npd", N, pts[conn[:, :nv]])
    return VolumeMesh(points=pts, cells={vtk_type: conn}, cell_ids={vtk_type: np.arange(len(conn))},
                      point_data={"s": pts[:, 0] + 0.3 * pts[:, 1] ** 2})


# -- shape functions, derivatives, volumes against VTK ------------------------------------------
@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_shape_functions_match_vtk(ct):
    import vtk

    rng = np.random.default_rng(ct.vtk_type)
    xyz = distorted(ct, rng)[0]
    if ct is cells.Voxel:  # VTK's voxel is axis-aligned (EvaluateLocation assumes it)
        xyz = ct.node_pcoords * [1.5, 0.7, 2.0] + [3, -1, 2]
    c = vtk_cell(ct, xyz).GetCell(0)
    xi, _ = ct.random_reference(40, rng)
    N, x = ct.shape(xi), ct.evaluate(xyz[None].repeat(40, 0), None, xi)[0]
    for i in range(len(xi)):
        w = [0.0] * ct.n_nodes
        c.InterpolateFunctions(list(xi[i]), w)
        assert np.allclose(w, N[i], atol=1e-12, rtol=0)
        p, w2 = [0.0] * 3, [0.0] * ct.n_nodes
        c.EvaluateLocation(vtk.mutable(0), list(xi[i]), p, w2)
        assert np.allclose(p, x[i], atol=1e-12 * np.abs(xyz).max())
    # partition of unity, Kronecker property at the nodes
    assert np.allclose(N.sum(axis=1), 1.0, atol=1e-13)
    assert np.allclose(ct.shape(ct.node_pcoords), np.eye(ct.n_nodes), atol=1e-12)


@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_derivatives_match_finite_differences_and_vtk(ct):
    rng = np.random.default_rng(100 + ct.vtk_type)
    xi, _ = ct.random_reference(200, rng)
    xi = 0.05 + 0.9 * xi if ct.domain == "cube" else xi  # keep the FD stencil off the corners
    dN = ct.dshape(xi)
    eps = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = eps
        fd = (ct.shape(xi + e) - ct.shape(xi - e)) / (2 * eps)
        assert np.allclose(dN[:, :, j], fd, atol=1e-8)
    assert np.allclose(dN.sum(axis=1), 0.0, atol=1e-12)  # derivative of the partition of unity
    c = vtk_cell(ct, ct.node_pcoords).GetCell(0)
    d = [0.0] * (3 * ct.n_nodes)
    c.InterpolateDerivs(list(xi[0]), d)
    d = np.array(d).reshape(3, -1).T
    if ct is cells.QuadraticPyramid:
        # VTK 9's InterpolateDerivs for the 13-node pyramid is not the derivative of its own
        # InterpolateFunctions (checked against finite differences of VTK's functions below);
        # we use the true derivative.
        import vtk

        fd = np.zeros_like(d)
        for j in range(3):
            a, b = xi[0].copy(), xi[0].copy()
            a[j] += eps
            b[j] -= eps
            wa, wb = [0.0] * 13, [0.0] * 13
            c.InterpolateFunctions(list(a), wa)
            c.InterpolateFunctions(list(b), wb)
            fd[:, j] = (np.array(wa) - np.array(wb)) / (2 * eps)
        assert np.allclose(dN[0], fd, atol=1e-7)
        assert not np.allclose(d, fd, atol=1e-3)
    else:
        assert np.allclose(d, dN[0], atol=1e-12)


@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_volume_matches_vtk(ct):
    """VTK's cell size filter triangulates non-linear cells, so it is exact for linear cells
    (any distortion) and for quadratic cells with straight edges (nodes at the linear map's
    image); for curved quadratic cells the Gauss rule is compared with a far finer one."""
    rng = np.random.default_rng(200 + ct.vtk_type)
    # linear: distorted (VTK integrates those exactly); quadratic: affine images only (VTK's size
    # filter triangulates them, exact only for straight edges and flat faces)
    xyz = distorted(ct, rng, n=5, corner=0.15 if ct.linear else 0.0, mid=0.0)
    if ct is cells.Voxel:
        xyz = np.array([ct.node_pcoords * rng.uniform(0.5, 2, 3) + rng.normal(size=3) for _ in range(5)])
    for x in xyz:
        v_vtk = vtk_cell(ct, x).compute_cell_sizes(length=False, area=False)["Volume"][0]
        assert ct.volume(x[None])[0] == pytest.approx(abs(v_vtk), rel=1e-10)
        # the reference geometry is a VTK-oriented cell except for wedges (see cells.IsoCell)
        assert ct.signed_volume(x[None])[0] == pytest.approx(ct.orientation * ct.volume(x[None])[0], rel=1e-12)
    curved = distorted(ct, rng, n=20, corner=0.1, mid=0.05)
    fine, w = ct.det_at_quadrature(curved, order=8)
    assert np.all(fine * np.sign(fine[:, :1]) > 0)  # unfolded, so the Gauss rule is exact
    assert np.allclose(ct.volume(curved), np.abs(fine) @ w, rtol=1e-12)


# -- proven bounds --------------------------------------------------------------------------
@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_bernstein_representations_are_exact(ct):
    """The field's and det J's Bernstein coefficients reproduce them at random points: the degrees
    chosen per type are right, so the convex-hull bounds apply."""
    rng = np.random.default_rng(300 + ct.vtk_type)
    xyz = distorted(ct, rng, n=30, corner=0.12, mid=0.1)
    vals = rng.normal(size=(30, ct.n_nodes))
    xi, _ = ct.random_reference(300, rng)
    B = cells.bernstein_basis(ct.domain, ct.field_degree, xi)
    assert np.allclose((vals @ ct.field_bernstein_matrix().T) @ B.T, vals @ ct.shape(xi).T, atol=1e-11)
    bd = ct.det_bernstein(ct.coefficients(xyz))
    det = cells.det3(np.einsum("nka,qkb->nqab", xyz, ct.dshape(xi)))
    if ct.collapsed:
        det = det / (1 - xi[:, 2]) ** 2
    assert np.allclose(bd @ cells.bernstein_basis(ct.domain, ct.det_degree, xi).T, det, atol=1e-10)


@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_bounds_are_never_below_dense_maxima(ct):
    """Field range bound ⊇ the field's range, and H ≥ max |det J|/q, over dense samples of random
    (quadratic: curved) cells; for quadratic cells the nodal values alone would not do."""
    rng = np.random.default_rng(400 + ct.vtk_type)
    n = 60
    xyz = distorted(ct, rng, n=n, corner=0.12, mid=0.1)
    vals = rng.normal(size=(n, ct.n_nodes))
    lo, hi = ct.field_bounds(vals)
    xi, q = ct.random_reference(4000, rng)
    xi = np.concatenate([xi, ct.node_pcoords, cells.quadrature(ct.domain, 4)[0]])
    q = ct.candidate_density(xi)
    s = vals @ ct.shape(xi).T
    assert np.all(s.min(axis=1) >= lo - 1e-12) and np.all(s.max(axis=1) <= hi + 1e-12)
    if not ct.linear:
        assert np.any(s.max(axis=1) > vals.max(axis=1) + 1e-3)  # nodal max is not a bound
    else:
        assert np.allclose(lo, vals.min(axis=1)) and np.allclose(hi, vals.max(axis=1))
    H = ct.jacobian_bound(xyz)
    ok = q > 1e-9
    h = np.abs(cells.det3(np.einsum("nka,qkb->nqab", xyz, ct.dshape(xi[ok])))) / q[ok]
    assert np.all(h.max(axis=1) <= H)
    assert np.mean(h.max(axis=1) / H) > 0.6  # and not uselessly loose


# -- uniform sampling in physical space ---------------------------------------------------------
def _classify(ct, xi, m):
    """Index of the parametric sub-cell of each point: m³ sub-boxes of the cube; the 8 children of
    the tetrahedron's midpoint split (4 corners, the octahedron as one class); the triangle's 4
    midpoint children × m slabs in t for the wedge."""
    if ct.domain == "tet":
        lam = np.column_stack([1 - xi.sum(axis=1), xi]) * 2
        return np.where(np.any(lam >= 1.0, axis=1), np.argmax(lam >= 1.0, axis=1), 4), 5
    if ct.domain == "wedge":
        lam = np.column_stack([1 - xi[:, 0] - xi[:, 1], xi[:, :2]]) * 2
        tri = np.where(np.any(lam >= 1.0, axis=1), np.argmax(lam >= 1.0, axis=1), 3)
        return tri * m + np.minimum((xi[:, 2] * m).astype(int), m - 1), 4 * m
    ijk = np.minimum((xi * m).astype(int), m - 1)
    return (ijk[:, 0] * m + ijk[:, 1]) * m + ijk[:, 2], m ** 3


def _sub_masses(ct, xyz, m, order=8):
    """Physical volumes ∫|det J| dξ of the sub-cells of :func:`_classify`, each by a Gauss rule
    mapped onto that sub-cell (exact for the polynomial |det J| of an unfolded cell)."""
    Q, w = cells.quadrature(ct.domain, order)
    X = np.broadcast_to(xyz, (len(Q),) + xyz.shape)

    def mass(pts, wts):
        return float(np.sum(wts * np.abs(cells.det3(ct.jacobian(X[:len(pts)], pts)))))

    total = mass(Q, w)
    if ct.domain == "cube":
        out = []
        for i, j, k in itertools.product(range(m), repeat=3):
            out.append(mass((Q + [i, j, k]) / m, w / m ** 3))
        return np.array(out)
    if ct.domain == "tet":
        corners = [mass(0.5 * (Q + v), w / 8) for v in ct.node_pcoords[:4]]
        return np.array(corners + [total - sum(corners)])
    out = np.zeros(4 * m)
    for k in range(m):
        tq = np.column_stack([Q[:, :2], (Q[:, 2] + k) / m])
        layer = mass(tq, w / m)
        corners = [mass(np.column_stack([0.5 * (Q[:, :2] + v[:2]), tq[:, 2]]), w / (4 * m))
                   for v in ct.node_pcoords[:3]]
        out[[0 * m + k, 1 * m + k, 2 * m + k]] = corners
        out[3 * m + k] = layer - sum(corners)
    return out


@pytest.mark.parametrize("ct", NON_AFFINE, ids=[c.name for c in NON_AFFINE])
def test_sampled_points_are_uniform_in_a_distorted_curved_cell(ct):
    """Particles of a constant-density cell, mapped back to ξ, fall into the parametric sub-cells
    in proportion to the sub-cells' physical volumes ∫|det J| (Gauss rules per sub-cell):
    chi-square. The same test on points uniform in ξ (no Jacobian correction) fails."""
    rng = np.random.default_rng(500 + ct.vtk_type)
    xyz = distorted(ct, rng, corner=0.25 if ct.linear else 0.15, mid=0.06, affine=False)[0]
    if ct.collapsed:
        xyz = distorted(ct, rng, corner=0.12, mid=0.06, affine=False)[0]
    Q, _ = cells.quadrature(ct.domain, 16)
    assert cells.det3(ct.jacobian(np.broadcast_to(xyz, (len(Q),) + xyz.shape), Q)).min() > 0  # unfolded
    mesh = one_cell_mesh(ct, xyz)
    tf = TransferFunction.from_colormap("viridis", (-1, 1), opacity=0.5)
    vol = ct.volume(xyz[None])[0]
    r = math.sqrt(-math.log(0.5) * vol / (math.pi * 20_000))  # ~20k particles per repetition
    sampler = sampling.ParticleSampler(mesh, mesh.scalar_field("s"), tf, r)
    assert sampler.n_folded == 0
    p = sampler.generate(2, seed=3)
    assert sampler.n_bound_violations == 0
    X = np.broadcast_to(xyz, (p.count,) + xyz.shape)
    xi, err = _invert_many(ct, X, p.positions.astype(np.float64) + sampler.center)
    assert err < 1e-5
    m = 3
    idx, nb = _classify(ct, xi, m)
    counts = np.bincount(idx, minlength=nb)
    frac = _sub_masses(ct, xyz, m)
    assert frac.sum() == pytest.approx(vol, rel=1e-9)
    expected = frac / frac.sum() * counts.sum()
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    dof = nb - 1
    assert chi2 < dof + 5 * math.sqrt(2 * dof), (chi2, dof)
    # no Jacobian correction: points uniform in the parametric cell
    xi_u, _ = ct.random_reference(counts.sum(), rng)
    if ct.collapsed:
        xi_u[:, 2] = rng.random(len(xi_u))
    bad = np.bincount(_classify(ct, xi_u, m)[0], minlength=nb)
    chi2_bad = float(np.sum((bad - expected) ** 2 / expected))
    assert chi2_bad > dof + 10 * math.sqrt(2 * dof), chi2_bad


SLAB_TYPES = TYPES


@pytest.mark.parametrize("ct", SLAB_TYPES, ids=[c.name for c in SLAB_TYPES])
def test_constant_density_slab_count_and_uniformity(ct):
    """A box of jittered (and, for quadratic types, curved) cells with a constant opacity:
    E[count per repetition] = ρ·V_box within Poisson error, and the counts in 4×4×4 sub-boxes (not
    aligned with the cells) agree with their volumes (chi-square). A sampler without the Jacobian
    correction fails both (emulated below with the same cells)."""
    mesh = slab(ct.vtk_type, seed=ct.vtk_type)
    V = 1.5 * 1.2 * 0.9
    tf = TransferFunction.from_colormap("viridis", (0, 2), opacity=0.4)
    reps = 3
    r = math.sqrt(-math.log(0.6) / (math.pi * 40_000 / V))  # 40k particles per repetition
    sampler = sampling.ParticleSampler(mesh, mesh.scalar_field("s"), tf, r)
    assert sampler.n_inverted == 0 and sampler.n_folded == 0 and sampler.n_degenerate == 0
    rho = -math.log(0.6) * sampling.density_scale(r)
    assert sampler.expected_per_repetition() == pytest.approx(rho * V, rel=1e-9)
    p = sampler.generate(reps, seed=11)
    assert sampler.n_bound_violations == 0
    mean = rho * V
    assert abs(p.count / reps - mean) < 4 * math.sqrt(mean / reps)
    pos = p.positions.astype(np.float64) + sampler.center
    ijk = np.clip((pos / [1.5, 1.2, 0.9] * 4).astype(int), 0, 3)
    counts = np.bincount((ijk[:, 0] * 4 + ijk[:, 1]) * 4 + ijk[:, 2], minlength=64)
    expected = p.count / 64
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    assert chi2 < 63 + 5 * math.sqrt(2 * 63), chi2
    if ct.affine:
        return
    # without the Jacobian correction: (a) candidates at ρ·H all kept → too many particles;
    # (b) Poisson(ρ·V) points uniform in ξ per cell → the right count but a non-uniform density
    ctype = cells.CELL_TYPES[ct.vtk_type]
    xyz = mesh.points[mesh.cells[ct.vtk_type]]
    H = ctype.jacobian_bound(xyz)
    assert rho * H.sum() - mean > 4 * math.sqrt(mean / reps)
    rng = np.random.default_rng(5)
    nper = rng.poisson(rho * ctype.volume(xyz) * reps * 3)
    cell = np.repeat(np.arange(len(xyz)), nper)
    xi = ctype.random_reference(len(cell), rng)[0]
    if ctype.collapsed:
        xi[:, 2] = rng.random(len(xi))
    bad = ctype.evaluate(xyz[cell], None, xi)[0]
    ijk = np.clip((bad / [1.5, 1.2, 0.9] * 4).astype(int), 0, 3)
    c_bad = np.bincount((ijk[:, 0] * 4 + ijk[:, 1]) * 4 + ijk[:, 2], minlength=64)
    e_bad = len(bad) / 64
    assert float(np.sum((c_bad - e_bad) ** 2 / e_bad)) > 63 + 10 * math.sqrt(2 * 63)


@pytest.mark.parametrize("ct", QUADRATIC, ids=[c.name for c in QUADRATIC])
def test_thinning_count_matches_integral_of_varying_density(ct):
    """A curved quadratic cell, a quadratic field and a non-linear opacity: the mean count per
    repetition equals ∫ρ(s(x)) dV (fine Gauss rule) and the expected_per_repetition estimate."""
    rng = np.random.default_rng(600 + ct.vtk_type)
    xyz = distorted(ct, rng, corner=0.15, mid=0.1, affine=False)[0]
    vals = rng.uniform(0, 1, ct.n_nodes)
    mesh = one_cell_mesh(ct, xyz, vals)
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.05), (0.5, 0.9), (1, 0.1)])
    r = 0.02
    sampler = sampling.ParticleSampler(mesh, mesh.scalar_field("s"), tf, r)
    p = sampler.generate(200, seed=2)
    counts = np.diff(p.offsets)
    Q, w = cells.quadrature(ct.domain, 16)
    X = np.broadcast_to(xyz, (len(Q),) + xyz.shape)
    dq = np.abs(cells.det3(ct.jacobian(X, Q)))
    s = ct.shape(Q) @ vals
    expected = float(np.sum(w * dq * tf.extinction(s))) * sampling.density_scale(r)
    assert abs(counts.mean() - expected) < 4 * math.sqrt(expected / len(counts))
    assert sampler.expected_per_repetition() == pytest.approx(expected, rel=0.02)
    assert sampler.n_bound_violations == 0


# -- gradients and normals ------------------------------------------------------------------
@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_gradient_against_finite_differences_of_the_field(ct):
    """∇ₓs = J⁻ᵀ∇_ξ s: its component along any physical displacement x(ξ+εδ) − x(ξ−εδ) equals
    the field's change; and a field linear in x is reproduced with its exact gradient."""
    rng = np.random.default_rng(700 + ct.vtk_type)
    n = 50
    xyz = distorted(ct, rng, n=n, corner=0.15, mid=0.1)
    vals = rng.normal(size=(n, ct.n_nodes))
    xi, _ = ct.random_reference(n, rng)
    xi = 0.1 + 0.8 * xi if ct.domain == "cube" else 0.05 / 3 + 0.95 * xi
    g = ct.gradient_at(xyz, vals, xi)
    eps = 1e-6
    for _ in range(3):
        d = rng.normal(size=(n, 3))
        xp, sp = ct.evaluate(xyz, vals, xi + eps * d)
        xm, sm = ct.evaluate(xyz, vals, xi - eps * d)
        assert np.allclose(np.einsum("nd,nd->n", g, xp - xm), sp - sm, atol=1e-8)
    G = rng.normal(size=3)
    lin = np.einsum("nkd,d->nk", xyz, G) + 2.0
    assert np.allclose(ct.gradient_at(xyz, lin, xi), G, atol=1e-9)


def test_particle_normals_follow_the_gradient_per_particle():
    """s = |x|² on straight-sided quadratic tetrahedra (reproduced exactly by P2): every particle's
    normal is x/|x| at its own position, not one normal per cell."""
    mesh = slab(cells.VTK_QUADRATIC_TETRA, n=(2, 2, 2), lo=(0.5, 0.5, 0.5), hi=(1.5, 1.5, 1.5),
                jitter=0.1, straight=True)
    mesh.point_data["s"] = (mesh.points ** 2).sum(axis=1)
    tf = TransferFunction.from_colormap("viridis", (0, 7), opacity=0.3)
    sampler = sampling.ParticleSampler(mesh, mesh.scalar_field("s"), tf, 0.006)
    p = sampler.generate(1, seed=0)
    x = p.positions.astype(np.float64) + sampler.center
    want = x / np.linalg.norm(x, axis=1, keepdims=True)
    assert p.count > 1000 and np.allclose(p.normals, want, atol=1e-5)


def test_cell_data_is_constant_per_cell_on_hexahedra():
    mesh = slab(cells.VTK_HEXAHEDRON, n=(3, 3, 3))
    nc = len(mesh.cells[cells.VTK_HEXAHEDRON])
    mesh.cell_data["c"] = np.arange(nc, dtype=float) % 5
    tf = TransferFunction.from_colormap("viridis", (0, 4), opacity_points=[(0, 0.0), (0.5, 0.0), (1, 0.5), (4, 0.5)])
    sampler = sampling.ParticleSampler(mesh, mesh.scalar_field("c"), tf, 0.02)
    assert sampler.n_active_cells == int(np.sum(np.arange(nc) % 5 >= 1))
    p = sampler.generate(2, seed=1)
    assert p.count > 0 and set(np.unique(p.values)) <= {1.0, 2.0, 3.0, 4.0}
    assert np.all(p.normals == 0)


# -- tetrahedralisation ----------------------------------------------------------------------
@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_tetrahedralize_conforms_and_keeps_volume(ct):
    """The slab's tetrahedra: all positively oriented, total volume = the box's, values at the
    vertices = the cells' interpolant, and every face shared by exactly two tetrahedra unless it
    lies on the box (bit-identical vertices: the split is watertight)."""
    mesh = slab(ct.vtk_type, n=(2, 2, 2), seed=1)
    conn = mesh.cells[ct.vtk_type]
    xyz = mesh.points[conn]
    vals = mesh.point_data["s"][conn]
    tets, tv = cells.tetrahedralize(ct.vtk_type, xyz, vals)
    T = ct.tets_per_cell()
    assert tets.shape == (len(conn) * T, 4, 3) and tv.shape == (len(conn) * T, 4)
    vol = cells.Tetra.signed_volume(tets)
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(1.5 * 1.2 * 0.9, rel=1e-12)
    faces = np.concatenate([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]])
    keys = np.sort(faces.view(np.dtype((np.void, 24))).reshape(len(faces), 3), axis=1)
    _, counts = np.unique(keys, axis=0, return_counts=True)
    uniq, idx = np.unique(keys, axis=0, return_index=True)
    on_box = np.all(np.isclose(faces[idx][:, :, 0], 0) | np.isclose(faces[idx][:, :, 0], 1.5), axis=1)
    for d, L in ((1, 1.2), (2, 0.9)):
        on_box |= np.all(np.isclose(faces[idx][:, :, d], 0), axis=1) | np.all(np.isclose(faces[idx][:, :, d], L), axis=1)
    on_box |= np.all(np.isclose(faces[idx][:, :, 0], 1.5), axis=1)
    assert np.all(counts[~on_box] == 2) and np.all(counts[on_box] == 1)
    # values at tet vertices equal the field at those points: check against the cells' interpolant
    parent = np.repeat(np.arange(len(conn)), T)
    sel = np.arange(0, len(tets), max(1, len(tets) // 200))
    for j in range(4):
        xi, err = _invert_many(ct, xyz[parent[sel]], tets[sel, j])
        assert err < 1e-9
        s = np.einsum("nk,nk->n", ct.shape(xi), vals[parent[sel]])
        assert np.allclose(s, tv[sel, j], atol=1e-9)


def _invert_many(ct, xyz, x, iters=40):
    """Parametric coordinates of x[i] in cell xyz[i]: Newton's method kept inside the reference
    cell, restarted from other points where it stalls (a pyramid's J is singular at the apex;
    points at a node get that node's coordinates)."""
    at_node = np.linalg.norm(xyz - x[:, None, :], axis=2)
    node = np.argmin(at_node, axis=1)
    is_node = at_node[np.arange(len(x)), node] < 1e-12
    starts = [np.array([0.5, 0.5, 0.25]) if ct.collapsed else np.mean(cells.quadrature(ct.domain, 1)[0], axis=0)]
    starts += [np.array(v) for v in ([0.2, 0.2, 0.1], [0.8, 0.2, 0.1], [0.2, 0.8, 0.1], [0.8, 0.8, 0.1],
                                     [0.5, 0.5, 0.6], [0.3, 0.3, 0.3], [0.1, 0.1, 0.8])]
    hi = np.array([1.0, 1.0, 1.0 - 1e-7 if ct.collapsed else 1.0])
    xi = np.tile(starts[0], (len(x), 1))
    err = np.full(len(x), np.inf)
    for st in starts:
        todo = np.nonzero(err > 2e-6 * (1 + np.abs(x).max()))[0]  # float32 particle positions
        if not len(todo):
            break
        cur = np.tile(st, (len(todo), 1))
        if ct.domain != "cube":
            cur = cur * 0.5
        X, XT = xyz[todo], x[todo]
        for _ in range(iters):
            r = ct.evaluate(X, None, cur)[0] - XT
            J = ct.jacobian(X, cur)
            ok = np.abs(np.linalg.det(J)) > 1e-14
            d = np.zeros_like(cur)
            d[ok] = np.linalg.solve(J[ok], r[ok][:, :, None])[:, :, 0]
            cur = np.clip(cur - d, 0.0, hi)
            if np.abs(d).max() < 1e-12:
                break
        e = np.abs(ct.evaluate(xyz[todo], None, cur)[0] - x[todo]).max(axis=1)
        better = e < err[todo]
        xi[todo[better]] = cur[better]
        err[todo[better]] = e[better]
    xi[is_node] = ct.node_pcoords[node[is_node]]
    return xi, float(np.abs(ct.evaluate(xyz, None, xi)[0] - x).max())


_LINEAR_OF = {4: cells.Tetra, 8: cells.Hexahedron, 6: cells.Wedge, 5: cells.Pyramid}


def _curved(ct, rng, n, corner, mid):
    """Cells with vertices moved by ``corner`` and, for quadratic types, the other nodes put on
    the straight edges/flat faces through them and then moved by ``mid`` edge lengths."""
    nv = {4: 4, 8: 8, 6: 6, 5: 5, 10: 4, 20: 8, 15: 6, 13: 5, 27: 8}[ct.n_nodes]
    x = distorted(ct, rng, n=n, corner=corner, mid=0.0)
    if ct.n_nodes > nv:
        x[:, nv:] = np.einsum("pk,nkd->npd", _LINEAR_OF[nv].shape(ct.node_pcoords[nv:]), x[:, :nv])
        h = np.linalg.norm(x[:, 1] - x[:, 0], axis=1)[:, None, None]
        x[:, nv:] += rng.uniform(-mid, mid, x[:, nv:].shape) * h
    return x


@pytest.mark.parametrize("ct", TYPES, ids=IDS)
def test_tetrahedralize_accuracy(ct):
    """The accuracy cost of the split, measured. Volume: exact for tetrahedra (and for quadratic
    tetrahedra with straight edges); otherwise each cell's volume moves by a few per cent to its
    neighbours (non-planar faces cut into two triangles, curved faces flattened), within 5% for
    vertices moved by 5% and mid-edge nodes by 3% of an edge (the slab test shows the total is
    kept). Field: piecewise-linear interpolation on the sub-cells, a second-order error: halving
    the cells around a fixed point quarters the error of ∫s for a smooth s (s = x² + yz)."""
    rng = np.random.default_rng(800 + ct.vtk_type)
    xyz = _curved(ct, rng, 30, 0.05, 0.0 if ct.linear else 0.03)
    tets, _ = cells.tetrahedralize(ct.vtk_type, xyz, None)
    T = ct.tets_per_cell()
    v_t = cells.Tetra.signed_volume(tets).reshape(30, T).sum(axis=1) * np.sign(ct.signed_volume(xyz))
    assert np.allclose(v_t, ct.volume(xyz), rtol=0.05, atol=0)
    if ct is cells.Tetra:
        assert np.allclose(v_t, ct.volume(xyz), rtol=1e-12)

    def field_error(x):
        sv = x[..., 0] ** 2 + x[..., 1] * x[..., 2]
        tt, tv = cells.tetrahedralize(ct.vtk_type, x, sv)
        approx = (np.abs(cells.Tetra.signed_volume(tt)) * tv.mean(axis=1)).reshape(len(x), T).sum(axis=1)
        Q, w = cells.quadrature(ct.domain, 6)
        dq = np.abs(cells.det3(np.einsum("nka,qkb->nqab", x, ct.dshape(Q))))
        exact = np.sum((sv @ ct.shape(Q).T) * dq * w, axis=1)
        return np.abs(approx - exact) / ct.volume(x)

    # cells around the origin, where ∇s = 0, at two sizes: the error (geometric and of the
    # interpolation) per unit volume falls as h² there
    base = _curved(ct, rng, 30, 0.05, 0.0)
    base -= base.mean(axis=1, keepdims=True)
    e1, e2 = field_error(base), field_error(0.5 * base)
    if ct is cells.Tetra:
        assert np.all(e1 < 1e-12)
    else:
        assert np.median(e1 / np.maximum(e2, 1e-300)) > 3.0  # ≈ 4: second order


# -- mesh reading --------------------------------------------------------------------------------
def test_unsupported_cells_are_counted_and_a_mesh_without_volume_cells_is_an_error():
    import pyvista as pv

    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1],
                    [0.5, 0.5, 1.5]], float)
    cells_ = np.array([8, 0, 1, 2, 3, 4, 5, 6, 7, 4, 0, 1, 2, 3, 3, 4, 5, 8])
    grid = pv.UnstructuredGrid(cells_, np.array([12, 9, 5], np.uint8), pts)
    mesh = from_pyvista(grid)
    assert list(mesh.cells) == [12] and mesh.ignored_cells == {"QUAD": 1, "TRIANGLE": 1}
    with pytest.raises(MeshError, match="QUAD.*TRIANGLE|TRIANGLE.*QUAD"):
        from_pyvista(pv.UnstructuredGrid(cells_[9:], np.array([9, 5], np.uint8), pts))


REAL_VOLUME_FILES = ["CylinderQuadratic.vtk", "QuadraticTetra.vtu", "QuadraticWedge.vtu", "QuadraticPyramid.vtu",
                     "TriQuadraticHexahedron.vtu", "disk_out_ref.vtu", "hexa.vtk", "notch_disp.vtu",
                     "notch_stress_fixed.vtk", "AngularSector.vtk", "can/can_0.vtu"]


@pytest.mark.parametrize("name", REAL_VOLUME_FILES)
def test_real_volume_meshes_load_and_generate(name):
    mesh = read_mesh(real_file(name))
    assert mesh.n_cells > 0
    names = [n for n in mesh.field_names() if n not in ("Coordinates",) and "id" not in n.lower()]
    if names:
        f = mesh.scalar_field(names[0])
    else:  # ids only: a field from the coordinates
        mesh.point_data["r"] = np.linalg.norm(mesh.points - mesh.center, axis=1)
        f = mesh.scalar_field("r")
    lo, hi = f.range
    if hi <= lo:
        hi = lo + 1.0
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity=0.3, unit_length=mesh.default_unit_length())
    b = mesh.bounds
    r = float(np.linalg.norm(b[1] - b[0])) / 300
    sampler = sampling.ParticleSampler(mesh, f, tf, r)
    assert sampler.n_active_cells > 0
    p = sampler.generate(2, seed=0)
    assert p.count > 0 and np.all(np.isfinite(p.positions)) and np.all(np.isfinite(p.normals))
    assert sampler.n_bound_violations == 0
    e = sampler.expected_per_repetition()
    assert abs(p.count / 2 - e) < 0.05 * e + 5 * math.sqrt(e)
    pos = p.positions.astype(np.float64) + sampler.center
    assert np.all(pos >= b[0] - 1e-3 * r) and np.all(pos <= b[1] + 1e-3 * r)


def test_every_type_defines_its_shape_functions():
    """A Lagrange type (as many monomials as nodes) gets its shape functions from the nodes; any other
    type must write them out (_explicit_shape), or it fails loudly at definition time."""
    for ct in cells.CELL_TYPES.values():
        if not hasattr(ct, "exponents") or ct is cells.Tetra:
            continue
        if len(ct.exponents) != ct.n_nodes:
            assert ct._explicit_shape is not cells.IsoCell._explicit_shape, ct.name
        N = ct.shape(np.asarray(ct.node_pcoords, float))
        assert np.allclose(N, np.eye(ct.n_nodes), atol=1e-10), ct.name  # N_i(ξ_j) = δ_ij

    class Broken(cells.IsoCell):
        n_nodes = 2
        exponents = np.zeros((3, 3), dtype=np.int64)

    with pytest.raises(TypeError, match="must be written out"):
        Broken._explicit_shape(np.zeros((1, 3)))
