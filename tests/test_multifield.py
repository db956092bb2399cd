"""Transfer functions over more than one field (issue 16 §2): colour by one field, opacity by another
(ParaView's separate opacity array), and a multivariate opacity (an expression over per-field curves).
The combined opacity's per-cell bound must stay a proven bound (thinning stays exact): checked on
random cells and curves; the render is checked against the analytic slab and the exact reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import box_tets, save_tets


def _curve(name, field, pts, comp=""):
    from pbvr.addon.core.opacity import OpacityCurve

    pts = np.asarray(pts, float).reshape(-1, 2)
    return OpacityCurve(name, field, comp, pts[:, 0], pts[:, 1])


# -- the expression: safe, monotone, vectorised -----------------------------------------------------
@pytest.mark.parametrize("text, why", [
    ("a*c", "unknown name 'c'"),
    ("__import__('os').system('true')", "calls are not allowed"),
    ("a.real", "attributes are not allowed"),
    ("exp(a)", "calls are not allowed"),
    ("a[0]", "subscripts are not allowed"),
    ("lambda: a", "Lambda is not allowed"),
    ("a if b else 1", "IfExp is not allowed"),
    ("a < b", "Compare is not allowed"),
    ("'a'", "only numbers"),
    ("min(a)", "at least two arguments"),
    ("1 - a", "not provably non-decreasing"),
    ("-a + b", "not provably non-decreasing"),
    ("a * -0.5 + b", "not provably non-decreasing"),
    ("a / b", "not provably non-decreasing"),
    ("a ** b", "not provably non-decreasing"),
    ("a +", "syntax error"),
    ("a", "does not use the curve(s) b"),
])
def test_expression_parser_refuses_unsafe_or_non_monotone_input(text, why):
    from pbvr.addon.core.opacity import OpacityExpression, OpacityExpressionError

    with pytest.raises(OpacityExpressionError) as exc:
        OpacityExpression(text, ["a", "b"])
    assert why in str(exc.value), str(exc.value)


def test_expression_evaluates_like_numpy_and_compiles_to_glsl():
    from pbvr.addon.core.opacity import OpacityExpression

    rng = np.random.default_rng(0)
    a, b = rng.random(1000), rng.random(1000)
    cases = {"a*b": a * b, "0.5*a+0.5*b": 0.5 * a + 0.5 * b, "min(a, b)": np.minimum(a, b),
             "max(a, 0.2*b, 0.1)": np.maximum(np.maximum(a, 0.2 * b), 0.1), "(a + b)**2 / 4": (a + b) ** 2 / 4,
             "a*b - 0.1": a * b - 0.1, "+a * (2 - 1) * b": a * b}
    for text, want in cases.items():
        e = OpacityExpression(text, ["a", "b"])
        assert np.allclose(e.evaluate({"a": a, "b": b}), want, rtol=0, atol=1e-15), text
    assert OpacityExpression("0.5*a + min(a, b)", ["a", "b"]).to_glsl({"a": "A", "b": "B"}) == \
        "((0.5 * (A)) + min((A), (B)))"


# -- the bound: no point of a cell exceeds it ---------------------------------------------------------
def test_combined_bound_holds_on_random_cells_and_curves():
    """Random tetrahedra (4 nodal values of 3 fields), random curves (4–7 knots, some steps), several
    expressions: α at 200 random points of every cell ≤ the cell's bound ≥ ... ≥ the lower bound,
    and the bound is attained at a node where the fields' maxima coincide (not a loose bound)."""
    from pbvr.addon.core.opacity import CombinedOpacity

    rng = np.random.default_rng(7)
    n, m = 400, 200
    for trial in range(6):
        curves = []
        for name, fld in zip("abc", ("p", "q", "p")):
            k = int(rng.integers(4, 8))
            x = np.sort(rng.uniform(-1, 1, k))
            x[1] = x[0]  # a step
            curves.append(_curve(name, fld, np.column_stack([x, rng.random(k)])))
        for expr in ("a*b*c", "0.3*a + 0.7*b*c", "max(a, b) * c", "min(a, b, c) + 0.2", "(a*b)**0.5 + c"):
            op = CombinedOpacity(expr, curves, 0.5)
            nodal = rng.uniform(-1.2, 1.2, (n, 4, op.n_fields))  # 2 distinct fields: p, q
            bound = op.max_alpha(nodal.min(axis=1), nodal.max(axis=1))
            low = op.min_alpha(nodal.min(axis=1), nodal.max(axis=1))
            w = rng.dirichlet(np.ones(4), (n, m))  # barycentric points
            vals = np.einsum("nmk,nkf->nmf", w, nodal)
            alpha = op.alpha(vals)
            assert np.all(alpha <= bound[:, None] + 1e-15), (trial, expr)
            assert np.all(alpha >= low[:, None] - 1e-15), (trial, expr)
            assert np.all(op.extinction(vals) <= op.extinction_from_alpha(bound)[:, None] + 1e-12)
    # tight where it can be: a constant-field cell's bound is its value
    const = np.full((5, 2), 0.3)
    assert np.allclose(op.max_alpha(const, const), op.alpha(const))


def test_sampler_candidates_never_exceed_their_bound_and_count_matches():
    """The stored sampler with a product over two fields, on tetrahedra and on quadratic hexahedra
    (Bernstein field bounds): no candidate denser than its cell's ρ_max, and the mean particle count
    over repetitions equals ∫ρ dV (a fine midpoint quadrature of the combined density)."""
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.opacity import CombinedOpacity, with_opacity
    from pbvr.addon.core.sampling import ParticleSampler
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4), jitter=0.25, seed=1)
    p = 0.5 + 0.4 * np.sin(1.3 * pts[:, 0] + pts[:, 1])
    q = 0.5 + 0.45 * pts[:, 2] * pts[:, 0]
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": pts[:, 1], "p": p, "q": q})
    tf = TransferFunction.from_colormap("viridis", (-1, 1), unit_length=0.5)
    op = CombinedOpacity("a*b", [_curve("a", "p", [0.2, 0, 0.6, 0.9, 1, 0.4]),
                                 _curve("b", "q", [0, 0.1, 0.5, 0.1, 0.5, 1, 1, 1])], 0.5)
    sampler = ParticleSampler(mesh, mesh.scalar_field("s"), with_opacity(tf, op), radius=0.05)
    parts = sampler.generate(range(24), seed=3)
    assert sampler.n_density_violations == 0
    counts = np.diff(parts.offsets)
    # ∫ρ dV by many uniform points per tetrahedron (independent of the sampler's 5-point estimate)
    rng = np.random.default_rng(0)
    xyz = pts[tets]
    vol = np.abs(np.einsum("nd,nd->n", np.cross(xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0]),
                           xyz[:, 3] - xyz[:, 0])) / 6
    w = rng.dirichlet(np.ones(4), (len(tets), 400))
    vals = np.stack([np.einsum("nmk,nk->nm", w, f[tets]) for f in (p, q)], axis=-1)
    want = float(np.sum(op.extinction(vals).mean(axis=1) * vol)) / (math.pi * 0.05 ** 2)
    assert abs(counts.mean() - want) < 4 * math.sqrt(want / len(counts)) + 0.002 * want, (counts.mean(), want)
    assert abs(sampler.expected_per_repetition() - want) < 0.05 * want  # a budget estimate (5 points per cell)
    # the colour is the colour field's (s = y at the particle), not the opacity fields'
    y = parts.positions[:, 1] + parts.center[1]
    assert np.allclose(parts.values, y, atol=1e-5)


def test_sampler_on_quadratic_cells_respects_the_bound():
    from pbvr.addon.core import cells as cellmod
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.opacity import CombinedOpacity, with_opacity
    from pbvr.addon.core.sampling import ParticleSampler
    from pbvr.addon.core.transfer_function import TransferFunction

    ctype = cellmod.CELL_TYPES[25]  # quadratic hexahedron: 20 nodes
    rng = np.random.default_rng(2)
    ref_nodes = np.asarray(ctype.node_pcoords, float)
    n = 30
    shift = rng.uniform(-3, 3, (n, 1, 3))
    pts = (ref_nodes[None] * 1.0 + 0.04 * rng.standard_normal((n, len(ref_nodes), 3)) + shift).reshape(-1, 3)
    conn = np.arange(len(pts)).reshape(n, -1)
    p = rng.random(len(pts))
    q = rng.random(len(pts))
    mesh = VolumeMesh(points=pts, cells={25: conn}, cell_ids={25: np.arange(n)},
                      point_data={"s": p, "p": p, "q": q})
    tf = TransferFunction.from_colormap("viridis", (0, 1), unit_length=0.5)
    op = CombinedOpacity("0.5*a + 0.5*b", [_curve("a", "p", [0, 0, 1, 1]), _curve("b", "q", [0.3, 0, 0.4, 1])], 0.5)
    sampler = ParticleSampler(mesh, mesh.scalar_field("s"), with_opacity(tf, op), radius=0.2)
    sampler.generate(range(8), seed=1)
    assert sampler.n_density_violations == 0 and sampler.n_bound_violations == 0


# -- the reference ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def box(tmp_path_factory):
    """Jittered tets on [-1, 1]³; colour field s, opacity fields p (smooth) and q (a ramp in z)."""
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.3, seed=3)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    p = 0.5 + 0.4 * np.sin(1.5 * pts[:, 1] + 0.5 * pts[:, 0])
    q = 0.5 + 0.5 * pts[:, 2]
    path = save_tets(tmp_path_factory.mktemp("mf") / "box.vtu", pts, tets, point_data={"s": s, "p": p, "q": q})
    return path


def test_reference_of_one_curve_on_the_colour_field_is_the_reference(box):
    """With the expression ``a`` whose curve is the TF's own opacity on the colour field, the
    combined-opacity reference (Gauss–Legendre on knot-split pieces) is the exact one-field reference;
    with max(a, 0.3) (a kink inside pieces) it matches the one-field TF with that kink as a knot."""
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.opacity import CombinedOpacity, with_opacity
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = read_mesh(box)
    f = mesh.scalar_field("s")
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.05), (0.4, 0.5), (1, 0.6)],
                                        unit_length=0.5)
    cam = Camera("persp", position=[3, 2, 2], target=[0, 0, 0], up=[0, 0, 1], fov_deg=35, width=24, height=24)
    want = render_reference(mesh, f, tf, cam)
    one = with_opacity(tf, CombinedOpacity("a", [_curve("a", "s", np.column_stack([tf.opacity_x, tf.opacity_a]))],
                                           0.5))
    got = render_reference(mesh, f, one, cam)
    assert got.meta["renderer"] == "reference (combined opacity)"
    assert want.rgba[..., 3].mean() > 0.3
    assert np.abs(got.rgba - want.rgba).max() < 1e-5
    assert np.allclose(got.depth[np.isfinite(want.depth)], want.depth[np.isfinite(want.depth)], atol=1e-5)
    xc = 0.4 * 0.25 / 0.45  # where the curve crosses 0.3
    kinked = TransferFunction(tf.color_x, tf.color_rgb, [0, xc, 0.4, 1], [0.3, 0.3, 0.5, 0.6], unit_length=0.5)
    got = render_reference(mesh, f, with_opacity(tf, CombinedOpacity("max(a, 0.3)", one.opacity.curves, 0.5)), cam)
    assert np.abs(got.rgba - render_reference(mesh, f, kinked, cam).rgba).max() < 1e-5
