"""One definition of components, tensor magnitudes, von Mises stress and eigenvalues (issue 10 §4):
the volumes (mesh.scalar_field), isosurfaces, boundary surfaces, streamlines and hyperstreamlines
all pick their scalars through addon/core/fields.py; checked against independent numpy formulas."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import box_tets, save_tets

from pbvr.addon.core import fields as F
from pbvr.addon.core import geometry as G


def _six(m):
    return np.column_stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], m[:, 0, 1], m[:, 1, 2], m[:, 0, 2]])


def _expected(sym, comp):
    """Independent numpy value of a component of symmetric matrices (n, 3, 3)."""
    if comp in ("", "magnitude"):
        return np.sqrt(np.einsum("nij,nij->n", sym, sym))  # Frobenius norm of the full tensor
    if comp == "von_mises":  # from the principal stresses
        s = np.linalg.eigvalsh(sym)
        return np.sqrt(0.5 * ((s[:, 0] - s[:, 1]) ** 2 + (s[:, 1] - s[:, 2]) ** 2 + (s[:, 2] - s[:, 0]) ** 2))
    if comp.startswith("eigen_"):
        return np.linalg.eigvalsh(sym)[:, {"eigen_min": 0, "eigen_mid": 1, "eigen_max": 2}[comp]]
    return _six(sym)[:, int(comp)]


def test_known_tensors():
    sigma, tau, p = 3.0, 2.0, 5.0
    uniaxial = np.array([[sigma, 0, 0, 0, 0, 0]], float)
    shear = np.array([[0, 0, 0, tau, 0, 0]], float)
    hydro = np.array([[p, p, p, 0, 0, 0]], float)
    assert F.scalar(uniaxial, "s", "von_mises")[1] == pytest.approx([sigma])
    assert F.scalar(shear, "s", "von_mises")[1] == pytest.approx([np.sqrt(3) * tau])
    assert F.scalar(hydro, "s", "von_mises")[1] == pytest.approx([0.0], abs=1e-12)
    assert F.scalar(shear, "s", "magnitude")[1] == pytest.approx([np.sqrt(2) * tau])  # Txy and Tyx
    assert F.scalar(shear, "s", "eigen_max")[1] == pytest.approx([tau])
    assert F.scalar(shear, "s", "eigen_mid")[1] == pytest.approx([0.0], abs=1e-12)
    assert F.scalar(shear, "s", "eigen_min")[1] == pytest.approx([-tau])
    # the tensor 1..6 of VTK's order: Frobenius √(1+4+9 + 2(16+25+36)) whether stored as 6 or 9
    t6 = np.array([[1.0, 2, 3, 4, 5, 6]])
    t9 = G.symmetric_matrices(t6).reshape(-1, 9)
    assert F.scalar(t6, "t")[1] == pytest.approx([np.sqrt(168.0)]) == F.scalar(t9, "t")[1]


@pytest.mark.parametrize("ncomp", [6, 9])
def test_every_tensor_component_against_numpy(ncomp):
    rng = np.random.default_rng(1)
    m = rng.normal(size=(200, 3, 3))
    sym = 0.5 * (m + m.transpose(0, 2, 1))
    arr = _six(sym) if ncomp == 6 else sym.reshape(-1, 9)
    for comp in F.components_of(ncomp):
        got_comp, got = F.scalar(arr, "T", comp)
        assert got_comp == comp
        want = arr[:, int(comp)] if comp.isdigit() else _expected(sym, comp)
        assert np.allclose(got, want), comp


def test_aliases_and_errors():
    v = np.arange(12.0).reshape(4, 3)
    for alias, index in (("x", "0"), ("Y", "1"), (" z ", "2"), (2, "2")):
        comp, values = F.scalar(v, "v", alias)
        assert comp == index and np.array_equal(values, v[:, int(index)])
    assert F.scalar(v, "v", None)[0] == "magnitude" and F.scalar(np.ones(3), "s", "magnitude")[0] == ""
    with pytest.raises(F.FieldError, match="needs a tensor field"):
        F.scalar(v, "v", "von_mises")
    with pytest.raises(F.FieldError, match="use magnitude or 0..2, not '3'"):
        F.scalar(v, "v", 3)
    with pytest.raises(F.FieldError, match="use magnitude, von_mises, eigen_max, eigen_mid, eigen_min or 0..5"):
        F.scalar(np.ones((2, 6)), "T", "-1")
    with pytest.raises(F.FieldError, match="one component"):
        F.scalar(np.ones(3), "s", "1")
    # geometry's and the mesh's errors keep their own classes and texts
    from pbvr.addon.core.mesh import MeshError

    with pytest.raises(G.GeometryError, match="needs a tensor field"):
        G.scalar_of(v, "v", "eigen_max")
    assert issubclass(MeshError, F.PBVRError) and issubclass(G.GeometryError, F.PBVRError)


# -- every component the volumes accept, on surfaces and lines -----------------------------------
def _tensor_mesh(tmp_path, ncomp=6, general=True):
    """A tet box with a tensor T, a vector v, a scalar s. ``general``: a random smooth symmetric
    tensor; else T has only xy = f = 2 + x + y, so every scalar of it is linear in space (magnitude
    √2 f, von Mises √3 f, eigenvalues f, 0, −f) and interpolation keeps it exact."""
    from pbvr.addon.core.mesh import read_mesh

    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (4, 4, 4), jitter=0.2, seed=3)
    x, y, z = pts.T
    if general:
        m = np.stack([np.stack([1 + x, y * z, x - y], -1), np.stack([y * z, 2 - y, 0.5 * z], -1),
                      np.stack([x - y, 0.5 * z, z * x - 1], -1)], 1)
    else:
        m = np.zeros((len(pts), 3, 3))
        m[:, 0, 1] = m[:, 1, 0] = 2 + x + y
    t = _six(m) if ncomp == 6 else m.reshape(-1, 9)
    path = save_tets(tmp_path / f"t{ncomp}.vtu", pts, tets,
                     point_data={"T": t, "v": np.tile([1.0, 0.2, 0.1], (len(pts), 1)), "s": z})
    return read_mesh(path), m


def _linear_expected(points, comp, ncomp):
    f = 2 + points[:, 0] + points[:, 1]
    xy = ("3",) if ncomp == 6 else ("1", "3")  # where Txy is stored
    return {"magnitude": np.sqrt(2) * f, "von_mises": np.sqrt(3) * f, "eigen_max": f,
            "eigen_mid": 0 * f, "eigen_min": -f}.get(comp, f if comp in xy else 0 * f)


@pytest.mark.parametrize("ncomp", [6, 9])
def test_volume_and_geometry_agree_on_every_component(tmp_path, ncomp):
    mesh, m = _tensor_mesh(tmp_path, ncomp)
    grid = G.as_grid(mesh)
    for comp in F.components_of(ncomp):
        vol = mesh.scalar_field("T", comp)
        label, values = G.point_scalar(grid, "T", comp)
        assert label == f"T_{comp}" and np.allclose(values, vol.values), comp
        want = mesh.point_data["T"][:, int(comp)] if comp.isdigit() else _expected(m, comp)
        assert np.allclose(vol.values, want), comp


@pytest.mark.parametrize("ncomp", [6, 9])
def test_boundary_colour_for_every_component(tmp_path, ncomp):
    """Boundary vertices are mesh nodes: their colour scalar is the numpy value at that node."""
    mesh, m = _tensor_mesh(tmp_path, ncomp)
    index = {tuple(p): i for i, p in enumerate(np.round(mesh.points, 12))}
    for comp in F.components_of(ncomp):
        tm = G.boundary_surface(mesh, color_by="T", color_component=comp)
        nodes = np.array([index[tuple(p)] for p in np.round(tm.vertices, 12)])
        want = mesh.point_data["T"][nodes, int(comp)] if comp.isdigit() else _expected(m[nodes], comp)
        assert np.allclose(tm.scalars[f"T_{comp}"], want), comp


@pytest.mark.parametrize("ncomp", [6, 9])
def test_isosurface_of_and_coloured_by_every_component(tmp_path, ncomp):
    mesh, _ = _tensor_mesh(tmp_path, ncomp, general=False)
    for comp in F.components_of(ncomp):
        tm = G.isosurface(mesh, "s", 0.4, color_by="T", color_component=comp)
        assert tm.n_triangles > 0
        assert np.allclose(tm.scalars[f"T_{comp}"], _linear_expected(tm.vertices, comp, ncomp), atol=1e-9), comp
    # the isosurface of a von Mises stress is where √3 (2 + x + y) equals the value
    tm = G.isosurface(mesh, "T", 3 * np.sqrt(3), component="von_mises")
    assert tm.n_triangles > 0
    assert np.allclose(tm.vertices[:, 0] + tm.vertices[:, 1], 1.0, atol=1e-9)


@pytest.mark.parametrize("ncomp", [6, 9])
def test_line_colours_for_every_component(tmp_path, ncomp):
    """Lines carry the interpolated tensor; each component of it is the numpy value there."""
    mesh, _ = _tensor_mesh(tmp_path, ncomp, general=False)
    seeds = G.line_seeds((0.1, 0.2, 0.1), (0.1, 0.8, 0.9), 5)
    lines = G.streamlines(mesh, "v", seeds, fields=["T"])
    assert lines.n_lines == 5
    for comp in F.components_of(ncomp):
        label, values = G.scalar_of(lines.attributes["T"], "T", comp)
        assert label == f"T_{comp}"
        assert np.allclose(values, _linear_expected(lines.points, comp, ncomp), atol=1e-6), comp
    general, _ = _tensor_mesh(tmp_path, ncomp)
    hyper = G.hyperstreamlines(general, "T", seeds[1:4], max_steps=20)
    t = hyper.attributes["T"]
    sym = G.symmetric_matrices(t)
    for comp in F.components_of(ncomp):
        want = t[:, int(comp)] if comp.isdigit() else _expected(sym, comp)
        if comp == "magnitude" and ncomp == 9:
            want = np.linalg.norm(t, axis=1)  # the stored (interpolated) matrix, as for volumes
        assert np.allclose(G.scalar_of(t, "T", comp)[1], want), comp


def test_objects_coloured_by_a_von_mises_volume(scene, blender, tmp_path):
    """The volume's own field is the default colour of every surface and line object: a volume
    showing a von Mises stress colours them by it (geometry used to reject the component)."""
    from pbvr.addon import api
    from pbvr.addon.scene import surfaces

    mesh, _ = _tensor_mesh(tmp_path, 6)
    vol = api.import_volume(mesh.source, field="T", component="von_mises")
    assert vol.pbvr_volume.component == "von_mises"
    tf = api.transfer_function(vol.pbvr_volume)
    b = surfaces.boundary_surface_object(vol)
    assert b["pbvr_color_field"] == "T_von_mises"
    iso = surfaces.isosurface_object(vol, [])  # the middle of the von Mises range
    assert iso["pbvr_field"] == "T_von_mises"
    core = G.isosurface(mesh, "T", list(iso["pbvr_values"]), component="von_mises")
    attr = iso.data.attributes["color"]
    rgba = np.empty(4 * len(attr.data), np.float32)
    attr.data.foreach_get("color", rgba)
    assert np.allclose(rgba.reshape(-1, 4)[:, :3], tf.color(core.scalars["T_von_mises"]), atol=1e-5)
    seeds = G.line_seeds((0.1, 0.2, 0.1), (0.1, 0.8, 0.9), 4)
    for make, field in ((surfaces.streamlines_object, "v"), (surfaces.hyperstreamlines_object, "T")):
        obj = make(vol, field, seeds)
        assert obj["pbvr_color_field"] == "T_von_mises" and obj.type == "CURVE"


def test_command_line_takes_axis_names(tmp_path):
    from conftest import DEMO, run_cli

    rc, _, stderr = run_cli("reference", DEMO, "--field", "gradient", "--component", "z", "--size", 8, 8,
                            "--out", tmp_path / "z.exr")
    assert rc == 0, stderr
    rc, _, stderr = run_cli("reference", DEMO, "--field", "gradient", "--component", "von_mises", "--size", 8, 8,
                            "--out", tmp_path / "vm.exr")
    assert rc == 2 and "von_mises needs a tensor field" in stderr
