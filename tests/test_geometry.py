"""Surfaces and lines from volume meshes (addon/core/geometry.py) and the operators that make them
Blender objects (addon/scene/surfaces.py): exact geometry on synthetic meshes, field-following on
real data, and the objects, attributes and error behaviour in Blender."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import DEMO, box_tets, real_file, save_tets
from pbvr.addon.core import geometry as G
from pbvr.addon.core import mesh as mesh_mod


def tet_grid(lo, hi, n, jitter=0.0, seed=0, **point_fields):
    """A pyvista grid of box_tets with point fields given as functions of the points."""
    import pyvista as pv

    pts, tets = box_tets(lo, hi, n, jitter=jitter, seed=seed)
    grid = pv.UnstructuredGrid(np.column_stack([np.full(len(tets), 4), tets]).ravel(),
                               np.full(len(tets), 10, np.uint8), pts)
    for name, f in point_fields.items():
        grid.point_data[name] = f(pts)
    return grid


def edge_counts(tri):
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    _, directed = np.unique(e, axis=0, return_counts=True)
    _, undirected = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    return directed, undirected


def enclosed_volume(tm):
    v, t = tm.vertices, tm.triangles
    return np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6.0


def interior_tangents(lines):
    """Central-difference unit tangents at the points that are not a line's end."""
    inner = np.ones(lines.n_points, bool)
    inner[lines.offsets[:-1]] = False
    inner[lines.offsets[1:] - 1] = False
    i = np.flatnonzero(inner)
    t = lines.points[i + 1] - lines.points[i - 1]
    length = np.linalg.norm(t, axis=1)
    ok = length > 0
    return i[ok], t[ok] / length[ok, None]


# -- surfaces ------------------------------------------------------------------------------------
def test_boundary_of_a_box_is_closed_outward_with_the_box_area():
    lo, hi = np.array([0.0, -1.0, 0.5]), np.array([2.0, 0.5, 3.5])
    pts, tets = box_tets(lo, hi, (4, 3, 5), jitter=0.3, seed=1)
    mesh = mesh_mod.VolumeMesh(pts, {10: tets}, {10: np.arange(len(tets))}, point_data={"x": pts[:, 0]})
    tm = G.boundary_surface(mesh, color_by="x")
    a, b, c = hi - lo
    assert tm.area == pytest.approx(2 * (a * b + b * c + c * a), rel=1e-12)
    directed, undirected = edge_counts(tm.triangles)
    assert set(undirected) == {2} and set(directed) == {1}  # closed and consistently wound
    assert enclosed_volume(tm) == pytest.approx(a * b * c, rel=1e-12)  # wound outward
    assert np.allclose(np.linalg.norm(tm.normals, axis=1), 1.0)
    assert np.all(np.any(np.isclose(tm.vertices, lo) | np.isclose(tm.vertices, hi), axis=1))
    assert np.allclose(tm.scalars["x"], tm.vertices[:, 0])
    # corner-free face points have the face's normal
    on_top = np.isclose(tm.vertices[:, 2], hi[2]) & np.all(
        (tm.vertices[:, :2] > lo[:2] + 1e-9) & (tm.vertices[:, :2] < hi[:2] - 1e-9), axis=1)
    assert on_top.any() and np.allclose(tm.normals[on_top], [0, 0, 1])


def test_boundary_orientation_survives_inverted_cells():
    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (3, 3, 3))
    flipped = tets.copy()
    flipped[::2, [2, 3]] = flipped[::2, [3, 2]]  # half the cells negatively oriented
    mesh = mesh_mod.VolumeMesh(pts, {10: flipped}, {10: np.arange(len(tets))})
    tm = G.boundary_surface(mesh)
    assert enclosed_volume(tm) == pytest.approx(1.0, rel=1e-12)


def test_volume_mesh_cell_data_follows_its_cells():
    """A VolumeMesh keeps cell data in file order and cells per type: the rebuilt grid pairs them."""
    import pyvista as pv

    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (2, 2, 2))
    grid = pv.UnstructuredGrid(np.column_stack([np.full(len(tets), 4), tets]).ravel(),
                               np.full(len(tets), 10, np.uint8), pts)
    grid.cell_data["cx"] = grid.cell_centers().points[:, 0]
    order = np.random.default_rng(0).permutation(len(tets))  # mesh cell j is file cell order[j]
    mesh = mesh_mod.VolumeMesh(pts, {10: tets[order]}, {10: order}, cell_data={"cx": np.asarray(grid.cell_data["cx"])})
    rebuilt = G.as_grid(mesh)
    assert rebuilt is G.as_grid(mesh)  # cached
    assert np.allclose(rebuilt.cell_data["cx"], rebuilt.cell_centers().points[:, 0])
    tm = G.isosurface(mesh, "cx", 0.5)  # a cell field is averaged to the points first
    assert tm.n_triangles > 0 and np.abs(tm.vertices[:, 0] - 0.5).max() < 0.2


def test_isosurface_of_a_linear_field_is_the_plane():
    grid = tet_grid((0, 0, 0), (2, 1, 3), (5, 4, 6), jitter=0.3, seed=2, x=lambda p: p[:, 0])
    values = [0.37, 1.3]
    tm = G.isosurface(grid, "x", values)
    d = np.min(np.abs(tm.vertices[:, :1] - np.array(values)[None, :]), axis=1)
    assert tm.n_triangles > 0 and d.max() < 1e-6
    assert tm.area == pytest.approx(2 * 1 * 3, rel=1e-9)
    assert np.allclose(tm.normals, [-1, 0, 0], atol=1e-9)  # towards decreasing x
    assert np.allclose(tm.scalars["x"], tm.vertices[:, 0])
    assert G.isosurface(grid, "x", [5.0]).n_triangles == 0  # outside the range: empty, no error


def test_isosurface_of_the_radius_is_a_sphere():
    grid = tet_grid((-1, -1, -1), (1, 1, 1), (16, 16, 16), jitter=0.2, seed=3,
                    r=lambda p: np.linalg.norm(p, axis=1), z=lambda p: p[:, 2])
    r = 0.6
    tm = G.isosurface(grid, "r", r, color_by="z")
    assert tm.area == pytest.approx(4 * np.pi * r * r, rel=0.03)  # chords of a 16³ mesh: ~1% short
    radius = np.linalg.norm(tm.vertices, axis=1)
    assert np.abs(radius - r).max() < 0.02
    directed, undirected = edge_counts(tm.triangles)
    assert set(undirected) == {2} and set(directed) == {1}
    assert enclosed_volume(tm) == pytest.approx(-4 / 3 * np.pi * r ** 3, rel=0.05)  # inward: r decreases
    radial = np.einsum("ij,ij->i", tm.normals, tm.vertices / radius[:, None])
    assert radial.max() < -0.95
    assert np.allclose(tm.scalars["z"], tm.vertices[:, 2], atol=1e-9)


@pytest.mark.parametrize("name", ["AngularSector.vtk", "notch_stress_fixed.vtk", "QuadraticWedge.vtu"])
def test_surfaces_on_other_cell_types(name):
    """Hexahedra, pyramids, wedges and quadratic cells: closed boundaries and exact planes of x."""
    import pyvista as pv

    grid = G.as_grid(real_file(name)).copy()
    grid.point_data["x"] = grid.points[:, 0]
    b = G.boundary_surface(grid)
    directed, undirected = edge_counts(b.triangles)
    assert set(undirected) == {2} and set(directed) == {1}
    # vtkCellSizeFilter counts notch's 4 wedges (VTK-inverted) negative; its tetra split does not
    expected = abs(grid.volume) if name == "QuadraticWedge.vtu" else grid.triangulate().volume
    assert enclosed_volume(b) == pytest.approx(expected, rel=1e-5)  # warped quads split either way
    lo, hi = grid.bounds[0], grid.bounds[1]
    v = lo + 0.37 * (hi - lo)
    tm = G.isosurface(grid, "x", v)
    assert tm.n_triangles > 0 and np.abs(tm.vertices[:, 0] - v).max() < 1e-6 * max(1.0, abs(hi - lo))
    assert isinstance(grid, pv.UnstructuredGrid)


def test_fields_components_and_errors():
    grid = tet_grid((0, 0, 0), (1, 1, 1), (2, 2, 2), v=lambda p: p * [1.0, 2.0, 3.0])
    label, m = G.point_scalar(grid, "v", None)
    assert label == "v_magnitude" and np.allclose(m, np.linalg.norm(grid.points * [1, 2, 3], axis=1))
    assert G.point_scalar(grid, "v", 2)[0] == "v_2"
    with pytest.raises(G.GeometryError, match="unknown field 'w'.*v \\(point, 3\\)"):
        G.isosurface(grid, "w", 0.5)
    with pytest.raises(G.GeometryError, match="3 components"):
        G.point_scalar(grid, "v", 5)
    with pytest.raises(G.GeometryError, match="finite"):
        G.isosurface(grid, "v", [np.nan])
    with pytest.raises(G.GeometryError, match="integrator"):
        G.streamlines(grid, "v", [[0.5, 0.5, 0.5]], integrator="RK9")
    grid.point_data["s"] = grid.points[:, 0]
    with pytest.raises(G.GeometryError, match="not a 3-component vector"):
        G.streamlines(grid, "s", [[0.5, 0.5, 0.5]])
    with pytest.raises(G.GeometryError, match="not a tensor"):
        G.hyperstreamlines(grid, "v", [[0.5, 0.5, 0.5]])
    with pytest.raises(G.GeometryError, match=r"\(n, 3\)"):
        G.streamlines(grid, "v", np.zeros((4, 2)))


def test_seed_sources():
    s = G.line_seeds((0, 0, 0), (1, 2, 3), 5)
    assert s.shape == (5, 3) and np.allclose(s[0], 0) and np.allclose(s[-1], [1, 2, 3])
    p = G.plane_seeds((1, 1, 1), (0, 0, 2), 2.0, 50)
    assert p.shape == (49, 3) and np.allclose(p[:, 2], 1) and np.abs(p[:, :2] - 1).max() <= 1.0
    q = G.plane_seeds((0, 0, 0), (1, 1, 0), 1.0, 16)
    assert np.allclose(q @ np.array([1, 1, 0]) / np.sqrt(2), 0)
    b = G.sphere_seeds((1, 0, 0), 0.5, 400, seed=4)
    assert b.shape == (400, 3) and np.linalg.norm(b - [1, 0, 0], axis=1).max() <= 0.5
    assert np.array_equal(b, G.sphere_seeds((1, 0, 0), 0.5, 400, seed=4))
    assert np.allclose(np.linalg.norm(G.sphere_seeds((0, 0, 0), 2, 10, surface=True), axis=1), 2)
    grid = tet_grid((0, 0, 0), (1, 1, 1), (2, 2, 2))
    c = G.cell_seeds(grid, 10)
    assert c.shape == (10, 3) and np.all((c > 0) & (c < 1))
    with pytest.raises(G.GeometryError):
        G.line_seeds((0, 0, 0), (1, 1, 1), 0)


# -- streamlines ---------------------------------------------------------------------------------
def test_streamlines_of_a_uniform_field_are_straight_and_stop_at_the_boundary():
    grid = tet_grid((0, 0, 0), (2, 1, 1), (6, 3, 3), jitter=0.25, seed=5,
                    u=lambda p: np.tile([1.0, 0.0, 0.0], (len(p), 1)), y=lambda p: p[:, 1])
    seeds = G.plane_seeds((1.0, 0.5, 0.5), (1, 0, 0), 0.6, 9)
    lines = G.streamlines(grid, "u", seeds, integrator="RK4")
    assert lines.n_lines == 9 and np.array_equal(lines.line_attributes["seed_id"], np.arange(9))
    idx = lines.line_index()
    assert np.allclose(lines.points[:, 1:], seeds[idx, 1:], atol=1e-9)  # straight along x
    # from wall to wall; VTK stops at the last step inside (RK4: 0.2 cell lengths, cells ≤ 0.7 across)
    ends = np.concatenate([lines.points[lines.offsets[:-1], 0], 2.0 - lines.points[lines.offsets[1:] - 1, 0]])
    assert np.all((ends >= 0) & (ends < 0.15))
    assert set(lines.line_attributes["termination_forward"]) == {G.OUT_OF_DOMAIN}
    assert set(lines.line_attributes["termination_backward"]) == {G.OUT_OF_DOMAIN}
    t = lines.attributes["integration_time"]
    for i in range(lines.n_lines):  # backward end → seed (t = 0, once) → forward end
        ti = t[lines.line(i)]
        assert np.all(np.diff(ti) > 0) and np.sum(ti == 0) == 1
    assert np.allclose(lines.attributes["u_magnitude"], 1.0)
    assert np.allclose(lines.attributes["y"], lines.points[:, 1], atol=1e-9)
    outside = G.streamlines(grid, "u", [[5.0, 5.0, 5.0]])
    assert outside.n_lines == 0 and outside.points.shape == (0, 3)


def test_streamlines_on_disk_out_ref_stay_inside_and_follow_the_field():
    path = real_file("disk_out_ref.vtu")
    grid = G.as_grid(path)
    seeds = G.sphere_seeds(np.array(grid.center), 2.0, 60, seed=1)
    lines = G.streamlines(path, "V", seeds, max_steps=1000)
    assert lines.n_lines >= 20 and lines.n_points > 2000
    walked = G.streamlines(path, "V", seeds, max_steps=1000, locator="point")
    assert walked.lengths().sum() == pytest.approx(lines.lengths().sum(), rel=0.01)
    values, inside = G.PointProbe(grid, ["V"])(lines.points)
    assert inside.all()
    i, tangent = interior_tangents(lines)
    v = values["V"][i]
    speed = np.linalg.norm(v, axis=1)
    ok = speed > 1e-9 * speed.max()
    cos = np.einsum("ij,ij->i", tangent[ok], v[ok]) / speed[ok]
    assert np.mean(np.abs(cos)) > 0.99 and np.mean(cos) > 0.99  # along the flow, not against it
    assert {"V", "V_magnitude", "integration_time", "Temp"} <= set(lines.attributes)
    assert np.allclose(lines.attributes["V"], values["V"], rtol=1e-3, atol=1e-3 * speed.max())


# -- hyperstreamlines ----------------------------------------------------------------------------
def test_symmetric_tensor_order_is_vtks():
    # VTK (vtkMath::TensorFromSymmetricTensor): xx, yy, zz, xy, yz, xz
    m = G.symmetric_matrices(np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]]))[0]
    assert np.array_equal(m, [[1, 4, 6], [4, 2, 5], [6, 5, 3]])
    full = np.array([[1.0, 4.0, 6.0, 4.0, 2.0, 5.0, 6.0, 5.0, 3.0]])
    assert np.array_equal(G.symmetric_matrices(full)[0], m)
    w, v = G.eigen(np.array([[3.0, 1.0, 2.0, 0.0, 0.0, 0.0]]))
    assert np.allclose(w[0], [3, 2, 1]) and np.allclose(np.abs(v[0]), [[1, 0, 0], [0, 0, 1], [0, 1, 0]])


def test_notch_stress_is_read_as_vtk_reads_it():
    """On notch_stress_fixed.vtk's `Nodal Stress`: our eigen-decomposition equals VTK's own
    vtkTensorPrincipalInvariants (σ1 ≥ σ2 ≥ σ3 and their directions), and the components fit the
    xx, yy, zz, xy, yz, xz reading physically: a thin plate (0.4 × 0.1 × 0.01) in plane stress has
    zz, yz, xz ≈ 0 while the in-plane shear xy is not (in the Voigt order xx, yy, zz, yz, xz, xy
    the large 4th component would be an out-of-plane shear)."""
    import pyvista as pv
    from vtkmodules.vtkFiltersTensor import vtkTensorPrincipalInvariants

    grid = G.as_grid(real_file("notch_stress_fixed.vtk"))
    s = np.asarray(grid.point_data["Nodal Stress"])
    rms = np.sqrt(np.mean(s ** 2, axis=0))
    assert max(rms[2], rms[4], rms[5]) < 0.05 * min(rms[0], rms[1], rms[3])
    f = vtkTensorPrincipalInvariants()
    src = G._bare(grid)
    src.point_data["S"] = s
    f.SetInputData(src)
    f.Update()
    out = pv.wrap(f.GetOutput()).point_data
    w, v = G.eigen(s)
    scale = np.abs(w).max()
    for k in range(3):
        assert np.allclose(out[f"S - Sigma {k + 1}"], w[:, k], atol=1e-9 * scale)
        sep = np.min(np.abs(np.delete(w, k, axis=1) - w[:, k:k + 1]), axis=1) > 1e-6 * scale
        cos = np.abs(np.einsum("ij,ij->i", out[f"S - Sigma {k + 1} (Vector)"], v[:, :, k]))
        assert np.allclose(cos[sep], 1.0, atol=1e-6)


def _rotation(seed=0):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q


@pytest.mark.parametrize("eigen_vector,axis", [("major", 0), ("medium", 1), ("minor", 2)])
def test_hyperstreamlines_of_a_constant_tensor_are_straight(eigen_vector, axis):
    """A constant tensor with eigenvectors R[:, k]: each line is straight along the chosen one,
    even though eigh's sign is arbitrary from point to point (noise flips it)."""
    r = _rotation(1)
    t = r @ np.diag([3.0, 1.0, -2.0]) @ r.T
    rng = np.random.default_rng(2)

    def tensor(p):
        noise = 1e-9 * rng.standard_normal((len(p), 6))
        return np.tile([t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[1, 2], t[0, 2]], (len(p), 1)) + noise

    grid = tet_grid((-1, -1, -1), (1, 1, 1), (5, 5, 5), jitter=0.2, seed=3, T=tensor)
    seeds = G.sphere_seeds((0, 0, 0), 0.3, 6, seed=5)
    lines = G.hyperstreamlines(grid, "T", seeds, eigen_vector, step_length=0.3)
    assert lines.n_lines == 6
    e = r[:, axis]
    for i in range(lines.n_lines):
        p = lines.points[lines.line(i)]
        s = seeds[lines.line_attributes["seed_id"][i]]
        off_axis = (p - s) - np.outer((p - s) @ e, e)
        assert np.abs(off_axis).max() < 1e-6
        assert np.all(np.diff(lines.attributes["integration_time"][lines.line(i)]) > 0)
    assert np.allclose(lines.attributes["eigenvalue"], [3.0, 1.0, -2.0][axis], atol=1e-6)
    assert np.allclose(np.abs(lines.attributes["eigenvector"] @ e), 1.0)
    assert set(lines.line_attributes["termination_forward"]) == {G.OUT_OF_DOMAIN}
    # the same from the 9-component form
    grid.point_data["T9"] = G.symmetric_matrices(grid.point_data["T"]).reshape(-1, 9)
    lines9 = G.hyperstreamlines(grid, "T9", seeds, eigen_vector, step_length=0.3)
    assert np.allclose(lines9.points, lines.points, atol=1e-6)


def test_hyperstreamlines_stop_at_degenerate_points():
    grid = tet_grid((-1, -1, -1), (1, 1, 1), (3, 3, 3),
                    T=lambda p: np.tile([2.0, 2.0, 2.0, 0.0, 0.0, 0.0], (len(p), 1)))
    lines = G.hyperstreamlines(grid, "T", [[0.1, 0.2, 0.3]])
    assert lines.n_lines == 0
    # λ = (x + 2, 2 - x, 0 …) crosses: major and medium swap at x = 0
    grid.point_data["S"] = np.column_stack([grid.points[:, 0] + 2, 2 - grid.points[:, 0],
                                           np.zeros((grid.n_points, 4))])
    lines = G.hyperstreamlines(grid, "S", [[0.5, 0.1, 0.1]], "major", step_length=0.2)
    assert lines.n_lines == 1
    assert lines.line_attributes["termination_backward"][0] == G.DEGENERATE
    assert lines.points[:, 0].min() == pytest.approx(0.0, abs=0.05)
    assert lines.points[:, 0].max() == pytest.approx(1.0, abs=0.05)  # forward: out of the mesh
    assert lines.line_attributes["termination_forward"][0] == G.OUT_OF_DOMAIN


def test_hyperstreamlines_on_notch_stress_follow_eigenvectors():
    path = real_file("notch_stress_fixed.vtk")
    grid = G.as_grid(path)
    b = np.array(grid.bounds).reshape(3, 2)
    seeds = G.plane_seeds(b.mean(axis=1), (0, 0, 1), [0.8 * (b[0, 1] - b[0, 0]), 0.8 * (b[1, 1] - b[1, 0])], 36)
    for eigen_vector in ("major", "minor"):
        lines = G.hyperstreamlines(path, "Nodal Stress", seeds, eigen_vector)
        assert lines.n_lines >= 20
        values, inside = G.PointProbe(grid, ["Nodal Stress"])(lines.points)
        assert inside.all()
        w, v = G.eigen(values["Nodal Stress"])
        k = G.EIGEN_INDEX[eigen_vector]
        i, tangent = interior_tangents(lines)
        cos = np.abs(np.einsum("ij,ij->i", tangent, v[i, :, k]))
        assert cos.mean() > 0.98
        lam = lines.attributes["eigenvalue"]
        assert np.allclose(lam, w[:, k], rtol=1e-6, atol=1e-6 * np.abs(w).max())
        assert np.all(w[:, 0] >= w[:, 1]) and np.all(w[:, 1] >= w[:, 2])
        if eigen_vector == "major":
            assert np.all(lam >= w[:, 1] - 1e-9 * np.abs(w).max())
        else:
            assert np.all(lam <= w[:, 1] + 1e-9 * np.abs(w).max())
        assert lines.attributes["Nodal Stress"].shape == (lines.n_points, 6)


# -- Blender -------------------------------------------------------------------------------------
@pytest.fixture
def demo_volume(scene):
    from pbvr.addon import api

    vol = api.import_volume(DEMO, field="density")
    scene.view_layers[0].objects.active = vol
    return vol


def _point_attr(me, name, width=1, key="value"):
    a = me.attributes[name]
    out = np.empty(len(a.data) * width, np.float32)
    a.data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def test_boundary_and_isosurface_operators(demo_volume, blender):
    bpy = blender
    from pbvr.addon import api

    bpy.ops.pbvr.boundary_surface()
    b = bpy.data.objects[f"{demo_volume.name} boundary"]
    core = G.boundary_surface(DEMO, color_by="density")
    me = b.data
    assert (len(me.vertices), len(me.polygons)) == (core.n_vertices, core.n_triangles)
    assert b.parent == demo_volume and b["pbvr_kind"] == "surface" and b["pbvr_opacity"] == 1.0
    assert "pbvr_line_width" in b
    center = np.array(demo_volume.pbvr_volume.center)
    co = np.empty(3 * len(me.vertices), np.float32)
    me.vertices.foreach_get("co", co)
    assert np.allclose(co.reshape(-1, 3), core.vertices - center, atol=1e-6)
    world = np.array(b.matrix_world)
    assert np.allclose(co.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3], core.vertices, atol=1e-5)
    assert np.allclose(_point_attr(me, "density"), core.scalars["density"], atol=1e-6)
    tf = api.transfer_function(demo_volume.pbvr_volume)
    assert np.allclose(_point_attr(me, "color", 4, "color")[:, :3], tf.color(core.scalars["density"]), atol=1e-6)
    assert np.allclose(_point_attr(me, "custom_normal", 3, "vector"), core.normals, atol=1e-6)
    assert me.attributes["color"].data_type == "FLOAT_COLOR" and me.attributes["color"].domain == "POINT"

    bpy.context.view_layer.objects.active = b  # a PBVR child stands for its volume
    bpy.ops.pbvr.isosurface(values="0.3, 0.6", color_field="gradient", color_component="2", opacity=0.5)
    iso = bpy.data.objects[f"{demo_volume.name} isosurface"]
    core = G.isosurface(DEMO, "density", [0.3, 0.6], color_by="gradient", color_component="2")
    assert len(iso.data.polygons) == core.n_triangles and iso["pbvr_opacity"] == 0.5
    assert list(iso["pbvr_values"]) == [0.3, 0.6] and iso["pbvr_color_field"] == "gradient_2"
    assert np.allclose(_point_attr(iso.data, "gradient_2"), core.scalars["gradient_2"], atol=1e-5)
    from pbvr.addon.scene import surfaces

    back = surfaces.read_triangle_mesh(iso)
    assert np.allclose(back.vertices, core.vertices, atol=1e-5) and np.array_equal(back.triangles, core.triangles)


def test_operators_leave_the_scene_unchanged_on_error(demo_volume, blender):
    bpy = blender
    n = len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.curves)
    for call, kw in ((bpy.ops.pbvr.isosurface, {"field": "nope"}),
                     (bpy.ops.pbvr.isosurface, {"values": "7.5"}),
                     (bpy.ops.pbvr.isosurface, {"values": "a, b"}),
                     (bpy.ops.pbvr.boundary_surface, {"color_field": "nope"}),
                     (bpy.ops.pbvr.streamlines, {"vector_field": "density"}),
                     (bpy.ops.pbvr.streamlines, {"vector_field": "gradient", "color_field": "nope"}),
                     (bpy.ops.pbvr.streamlines, {"seed_type": "OBJECT", "seed_object": "missing"}),
                     (bpy.ops.pbvr.hyperstreamlines, {})):
        with pytest.raises(RuntimeError):
            call(**kw)
        assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.curves)) == n
    bpy.context.view_layer.objects.active = None
    with pytest.raises(RuntimeError, match="select a PBVR volume"):
        bpy.ops.pbvr.boundary_surface()


def test_streamlines_operator_makes_a_curve_with_attributes(demo_volume, blender, tmp_path):
    bpy = blender
    from pbvr.addon.scene import surfaces

    bpy.ops.pbvr.streamlines(vector_field="gradient", seed_type="SPHERE", seed_count=30, max_steps=200,
                             tube_radius=0.01, line_width=3.0, color_field="gradient")
    obj = bpy.data.objects[f"{demo_volume.name} streamlines"]
    assert obj.type == "CURVE" and obj.parent == demo_volume
    assert obj["pbvr_kind"] == "lines" and obj["pbvr_line_width"] == 3.0 and obj.data.bevel_depth == pytest.approx(0.01)
    assert all(s.type == "POLY" for s in obj.data.splines)
    seeds = surfaces.seed_points(demo_volume, "SPHERE", 30)
    f32 = lambda x: float(np.float32(x))  # noqa: E731  (the operator's float properties are float32)
    core = G.streamlines(DEMO, "gradient", seeds, max_steps=200, initial_step=f32(0.2), min_step=f32(0.01),
                         max_step=f32(0.5), terminal_speed=f32(1e-12))
    assert len(obj.data.splines) == core.n_lines
    lines = surfaces.read_polylines(obj)
    assert np.array_equal(lines.offsets, core.offsets)
    assert np.allclose(lines.points, core.points, atol=1e-5)
    assert np.allclose(lines.attributes["gradient"], core.attributes["gradient"], rtol=1e-5, atol=1e-5)
    assert lines.attributes["color"].shape == (core.n_points, 4)
    assert np.array_equal(lines.line_attributes["seed_id"], core.line_attributes["seed_id"])
    w = np.empty(4 * len(obj.data.splines[0].points), np.float32)
    obj.data.splines[0].points.foreach_get("co", w)
    assert np.all(w.reshape(-1, 4)[:, 3] == 1.0)
    # the attributes survive a save and reopen
    name, path = obj.name, str(tmp_path / "lines.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    again = surfaces.read_polylines(bpy.data.objects[name])
    assert np.array_equal(again.attributes["gradient_magnitude"], lines.attributes["gradient_magnitude"])


def test_hyperstreamlines_operator_on_a_recentred_volume(scene, blender, tmp_path):
    bpy = blender
    from pbvr.addon import api
    from pbvr.addon.scene import surfaces

    far = np.array([1000.0, -2000.0, 500.0])
    pts, tets = box_tets(far - 1, far + 1, (4, 4, 4), jitter=0.2)
    r = _rotation(4)
    t = r @ np.diag([2.0, 1.0, 0.5]) @ r.T
    path = save_tets(tmp_path / "tensor.vtu", pts, tets, point_data={
        "s": pts[:, 2] - far[2], "T": np.tile([t[0, 0], t[1, 1], t[2, 2], t[0, 1], t[1, 2], t[0, 2]], (len(pts), 1))})
    vol = api.import_volume(path, field="s", recenter=True)
    scene.view_layers[0].objects.active = vol
    bpy.ops.pbvr.hyperstreamlines(seed_type="LINE", seed_count=5, seed_size=1.0, seed_direction=(0, 0, 1))
    obj = bpy.data.objects[f"{vol.name} hyperstreamlines"]
    assert len(obj.data.splines) == 5 and obj["pbvr_kind"] == "lines" and obj.parent == vol
    lines = surfaces.read_polylines(obj)
    assert np.all(np.abs(lines.points - far) <= 1 + 1e-3)  # mesh coordinates back
    local = np.empty(4 * len(obj.data.splines[0].points), np.float32)
    obj.data.splines[0].points.foreach_get("co", local)
    assert np.abs(local.reshape(-1, 4)[:, :3]).max() <= 1.0 + 1e-4  # stored small, near the origin
    assert np.allclose(np.abs(lines.attributes["eigenvector"] @ r[:, 0]), 1.0, atol=1e-5)
    assert np.allclose(lines.attributes["eigenvalue"], 2.0, atol=1e-5)
