"""Transfer functions over more than one field (issue 16 §2): colour by one field, opacity by another
(ParaView's separate opacity array), and a multivariate opacity (an expression over per-field curves).
The combined opacity's per-cell bound must stay a proven bound (thinning stays exact): checked on
random cells and curves; the render is checked against the analytic slab and the exact reference."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import box_tets, run_cli, save_tets
from test_hard_cases import assert_agrees, small_radius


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
    # a clip region cuts the segments the same way (every field interpolated at the cut)
    from pbvr.addon.core.clipping import ClipRegion

    clip = ClipRegion.plane(mesh.center + [0.1, 0.0, 0.0], [-0.6, 0.75, -0.3])
    want = render_reference(mesh, f, tf, cam, clip=clip)
    got = render_reference(mesh, f, one, cam, clip=clip)
    assert 0.05 < want.rgba[..., 3].mean() < render_reference(mesh, f, tf, cam).rgba[..., 3].mean() - 0.05
    assert np.abs(got.rgba - want.rgba).max() < 1e-5


# -- PBVR renders ----------------------------------------------------------------------------------
@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_slab_coloured_by_one_field_with_constant_opacity_field_is_analytic(scene, tmp_path, path_kind):
    """A slab z ∈ [0, L] seen from above: colour field s = x varies, opacity field o is constant, so
    the alpha is 1 − (1 − α)^(L/u) everywhere whatever the colour; the colour follows s. Set through
    the Python API (opacity_settings.set_opacity), on both paths."""
    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.transfer_function import TransferFunction

    L, u, alpha = 1.0, 0.5, 0.4
    pts, tets = box_tets((-1, -1, 0), (1, 1, L), n=(4, 4, 2), jitter=0.2, seed=4)
    path = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": pts[:, 0], "o": np.full(len(pts), 7.0)})
    # the TF's opacity over the colour range [−1, 1] is 0 at −1: wrong for the colour field, and
    # moved onto o's range [6.5, 7.5] (a constant field gets ±½·max(|v|, 1)) it is α at 7
    tf = TransferFunction([-1, 1], [[1, 0, 0], [0, 0, 1]], [-1, 0, 1], [0.0, alpha, 2 * alpha - 0.0], unit_length=u)
    obj = api.import_volume(path, field="s", tf=tf, unit_length=u)
    opacity_settings.set_opacity(obj, field="o")
    cam = Camera("ortho", position=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0], ortho_scale=1.2, width=24, height=24)
    api.set_scene_camera(scene, cam)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.shading, s.seed, s.render_path = 48, 2, "NONE", 5, path_kind
    img = api.render(scene)
    assert img.meta["path"] == path_kind.lower()
    want = 1 - (1 - alpha) ** (L / u)
    a, se = img.rgba[..., 3].astype(np.float64), img.error[..., 3].astype(np.float64)
    assert abs(a.mean() - want) < 4 * math.sqrt(np.mean(se ** 2) / se.size) + 1e-5, (a.mean(), want)
    assert 0.85 < np.mean(np.abs(a - want) <= 2 * np.maximum(se, 1 / 192)) < 0.995
    # colour: red on the left (x < 0), blue on the right; premultiplied, so compare per unit alpha
    left, right = img.rgba[:, :8, :3].mean(axis=(0, 1)), img.rgba[:, -8:, :3].mean(axis=(0, 1))
    assert left[0] > 2 * left[2] and right[2] > 2 * right[0]


@pytest.mark.parametrize("path_kind", ["STREAMING", "STORED"])
def test_two_field_product_matches_the_reference(scene, box, path_kind):
    """Colour by s, opacity a(p)·b(q) with steps and ramps: PBVR on both paths (the GPU sampler
    evaluates both curves and the product, compiled to GLSL, at each candidate) against the exact
    combined-opacity reference within its own statistical error."""
    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.opacity import build
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction
    from test_hard_cases import cam_persp

    mesh = read_mesh(box)
    tf = TransferFunction.from_colormap("plasma", (0, 1), unit_length=0.5)
    curves = ["a=p:0.1,0,0.5,0.9,0.9,0.6", "b=q:0,0.2,0.5,0.2,0.5,1,1,1"]
    cam = cam_persp([3.2, 2.4, 2.0], size=20)
    tfc = build(tf, mesh, expression="a*b", curves=curves)
    ls = 2
    ref = render_reference(mesh, mesh.scalar_field("s"), tfc, cam.with_size(20 * ls, 20 * ls), shading="none")
    ref.rgba = box_filter(ref.rgba, ls)
    assert 0.1 < ref.rgba[..., 3].mean() < 0.9

    obj = api.import_volume(box, field="s", tf=tf, unit_length=0.5, recenter=True)
    opacity_settings.set_opacity(obj, expression="a*b", curves=curves)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading, s.render_path = 48, ls, 1, "NONE", path_kind
    s.particle_radius = small_radius(cam, ls)
    img = api.render(scene)
    assert img.meta["path"] == path_kind.lower()
    assert_agrees(img, ref)
    # not the image of the colour field's own opacity (the setting took effect)
    plain = render_reference(mesh, mesh.scalar_field("s"), tf, cam.with_size(40, 40), shading="none")
    assert abs(box_filter(plain.rgba, 2)[..., 3].mean() - img.rgba[..., 3].mean()) > 0.05


def test_cli_reference_with_opacity_field_and_expression(tmp_path, box, capsys):
    """The command line's options (in process: the reference command needs no Blender)."""
    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import exr

    def run(*args):
        rc = cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return rc, out, err

    out = tmp_path / "r.exr"
    base = ["reference", box, "--field", "s", "--size", 16, 16, "--unit-length", 0.5, "--out", out, "-q"]
    rc, stdout, stderr = run(*base, "--opacity-expr", "a*b", "--opacity-curve", "a=p:0,0,1,1",
                             "--opacity-curve", "b=q:0,0.5,1,0.5")
    assert rc == 0, stderr
    a_expr = json.loads(stdout.strip().splitlines()[-1])["alpha_mean"]
    rc, stdout, stderr = run(*base, "--opacity-field", "p", "--opacity", 0.5)
    assert rc == 0, stderr
    a_field = json.loads(stdout.strip().splitlines()[-1])["alpha_mean"]
    assert 0.05 < a_expr < a_field < 0.99  # α·0.5 per unit length is less opaque than 0.5
    chans, _ = exr.read_exr(str(out))
    assert abs(chans["A"].mean() - a_field) < 1e-6
    rc, stdout, stderr = run(*base, "--opacity-expr", "__import__('os')", "--opacity-curve", "a=p:0,0,1,1")
    assert rc == 2 and "calls are not allowed" in stderr and len(stderr.strip().splitlines()) == 1
    rc, stdout, stderr = run(*base, "--opacity-expr", "a", "--opacity-curve", "a=nope:0,0,1,1")
    assert rc == 2 and "nope" in stderr


def test_cli_render_with_an_opacity_field_matches_its_reference(tmp_path, box, capsys):
    """``render --opacity-field``: the streaming path runs it, and the mean alpha is the
    combined-opacity reference's within the ensemble's error; ``--path streaming`` refuses a product
    of four curves (the GPU sampler takes at most three)."""
    base = [box, "--field", "s", "--size", 24, 24, "--unit-length", 0.5, "--opacity-points", "0,0.05,1,0.7",
            "--opacity-field", "p", "--camera", tmp_path / "cam.json", "-q"]
    (tmp_path / "cam.json").write_text(json.dumps({"type": "persp", "position": [3.2, 2.4, 2.0],
                                                   "target": [0, 0, 0], "up": [0, 0, 1], "fov_deg": 35.0}))
    rc, stdout, stderr = run_cli("render", *base, "--lr", 32, "--ls", 2, "--seed", 4, "--shading", "none",
                                 "--out", tmp_path / "p.exr")
    assert rc == 0, stderr
    got = json.loads(stdout.strip().splitlines()[-1])
    assert got["path"] == "streaming"
    from pbvr.addon.cli import main as cli

    assert cli.main([str(a) for a in ["reference", *base, "--shading", "none", "--out", tmp_path / "r.exr"]]) == 0
    want = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["alpha_mean"]
    from pbvr.addon.core import exr

    chans, _ = exr.read_exr(str(tmp_path / "p.exr"))
    se = float(np.sqrt(np.mean(chans["error.A"].astype(np.float64) ** 2) / chans["error.A"].size))
    assert 0 < se < 0.01 and 0.1 < want < 0.9
    # 4 SE, plus the finite-radius blur of the automatic radius at the silhouette (PBVR.md §2)
    assert abs(got["alpha_mean"] - want) < 4 * se + 0.005, (got["alpha_mean"], want, se)
    prod = [a for a in base if a not in ("--opacity-field", "p")] + [
        "--opacity-expr", "a*b*c*d", "--opacity-curve", "a=p:0,0,1,1", "--opacity-curve", "b=q:0,0.2,1,1",
        "--opacity-curve", "c=p:0,1,1,1", "--opacity-curve", "d=q:0,1,1,1"]
    assert cli.main([str(a) for a in ["render", *prod, "--path", "streaming", "--out", tmp_path / "s.exr"]]) == 2
    assert "stored path" in capsys.readouterr().err


def test_volume_panel_shows_the_opacity_settings(scene, box):
    from conftest import RecordingLayout

    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.ui import panels

    vol = api.import_volume(box, field="s")
    calls = []
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    props = [c[1][1] for c in calls if c[0] == "prop"]
    assert "opacity_field" in props and "opacity_expression" in props and "opacity_curves" not in props
    opacity_settings.set_opacity(vol, expression="a*b", curves=["a=p:0,0,1,1", "b=q[magnitude]:0,0,1,1"])
    assert vol.pbvr_volume.opacity_curves == "a=p:0,0,1,1; b=q[magnitude]:0,0,1,1"
    calls.clear()
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    assert "opacity_curves" in [c[1][1] for c in calls if c[0] == "prop"]
    tf = api.volume_inputs(vol)[2]
    assert tf.opacity is not None and tf.opacity.expression.text == "a*b"
    # a bad setting raises and leaves the settings as they were
    with pytest.raises(Exception, match="unknown name"):
        opacity_settings.set_opacity(vol, expression="a*c", curves=["a=p:0,0,1,1"])
    assert vol.pbvr_volume.opacity_expression == "a*b"
    opacity_settings.set_opacity(vol)  # back to the colour field's own opacity
    assert getattr(api.volume_inputs(vol)[2], "opacity", None) is None


@pytest.mark.parametrize("method", ["OPBR", "IPBR"])
def test_streaming_opacity_field_with_lambert_matches_the_reference(scene, box, method):
    """One opacity field on the GPU sampler (t_nodes' s' = the opacity field, the colour pass reads
    the colour field's table): colour by s, opacity by p, Lambert shading by the colour field's
    gradient, against the exact combined-opacity reference shaded the same way. With method I-PBR
    such a volume's cells stay particles (the I-PBR colour pass reads one field)."""
    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.opacity import build
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction
    from test_hard_cases import cam_persp

    mesh = read_mesh(box)
    tf = TransferFunction.from_colormap("plasma", (0, 1), opacity_points=[(0, 0.0), (0.45, 0.0), (0.5, 0.6), (1, 0.9)],
                                        unit_length=0.5)
    cam = cam_persp([3.2, 2.4, 2.0], size=24)
    ls = 2
    tfc = build(tf, mesh, field="p")
    ref = render_reference(mesh, mesh.scalar_field("s"), tfc, cam.with_size(24 * ls, 24 * ls), shading="lambert")
    ref.rgba = box_filter(ref.rgba, ls)
    plain = render_reference(mesh, mesh.scalar_field("s"), tfc, cam.with_size(48, 48), shading="none")
    assert np.abs(box_filter(plain.rgba, 2)[..., :3] - ref.rgba[..., :3]).mean() > 0.1 * ref.rgba[..., :3].mean()
    obj = api.import_volume(box, field="s", tf=tf, unit_length=0.5, recenter=True)
    opacity_settings.set_opacity(obj, field="p")
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading, s.method = 64, ls, 2, "LAMBERT", method
    s.particle_radius = small_radius(cam, ls)
    img = api.render(scene)
    assert img.meta["path"] == "streaming" and img.meta["method"] == method.lower() and img.meta["ipbr_cells"] == 0
    assert_agrees(img, ref)


@pytest.mark.parametrize("how", ["field", "sum"])
def test_streaming_and_stored_agree_on_hexahedra_with_an_opacity_field(scene, tmp_path, how):
    """Trilinear cells: the GPU colour pass's trilinear colour and gradient of the colour field
    against the stored sampler's (Jacobian thinning by the opacity field on both), within the two
    ensembles' errors."""
    import pyvista as pv

    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.core.transfer_function import TransferFunction
    from test_hard_cases import cam_persp

    grid = pv.ImageData(dimensions=(6, 6, 6), spacing=(0.4, 0.4, 0.4), origin=(-1, -1, -1)).cast_to_unstructured_grid()
    rng = np.random.default_rng(3)
    pts = np.asarray(grid.points) + rng.uniform(-0.06, 0.06, grid.points.shape)
    grid.points = pts
    grid.point_data["s"] = pts[:, 0] + 0.5 * pts[:, 1] * pts[:, 2]
    grid.point_data["p"] = 0.5 + 0.45 * np.sin(2 * pts[:, 2] + pts[:, 0])
    path = str(tmp_path / "hex.vtu")
    grid.save(path)
    tf = TransferFunction.from_colormap("viridis", (-1.5, 1.5), opacity_points=[(-1.5, 0.05), (1.5, 0.8)],
                                        unit_length=0.6)
    cam = cam_persp([3.0, -2.6, 2.2], size=20)
    obj = api.import_volume(path, field="s", tf=tf, unit_length=0.6, recenter=True)
    if how == "field":
        opacity_settings.set_opacity(obj, field="p")
    else:  # two curves on two fields (one of them the colour field), weighted
        opacity_settings.set_opacity(obj, expression="0.7*a + 0.3*max(b, 0.2)",
                                     curves=["a=p:0,0,0.5,0.9,1,0.2", "b=s:-1,0,1,1"])
    api.set_scene_camera(scene, cam, offset=np.asarray(obj.pbvr_volume.offset))
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading, s.particle_radius = 48, 2, 7, "LAMBERT", 0.02
    imgs = {}
    for kind in ("STREAMING", "STORED"):
        s.render_path = kind
        imgs[kind] = api.render(scene)
        assert imgs[kind].meta["path"] == kind.lower()
    a, b = imgs["STREAMING"], imgs["STORED"]
    d = a.rgba.astype(np.float64) - b.rgba
    se = np.sqrt(a.error.astype(np.float64) ** 2 + b.error.astype(np.float64) ** 2)
    assert b.rgba[..., 3].mean() > 0.1
    for c in range(4):
        se_mean = math.sqrt(np.mean(se[..., c] ** 2) / se[..., c].size)
        assert abs(d[..., c].mean()) < 4 * se_mean + 1e-5, (c, d[..., c].mean(), se_mean)
    covered = (a.rgba[..., 3] > 0) | (b.rgba[..., 3] > 0)
    z = np.abs(d[covered]) / np.maximum(se[covered], 1.0 / 256)
    assert 0.85 < float(np.mean(z <= 2.0)) < 0.995


def test_a_preset_s_opacity_curve_moves_onto_the_opacity_field(tmp_path, box, capsys):
    """``--tf PRESET.json --opacity-field p``: the preset's opacity curve (over the colour range)
    keeps its shape on p's data range; the image is the reference of exactly that curve on p."""
    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import exr
    from pbvr.addon.core.camera import frame_bounds
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.opacity import CombinedOpacity, with_opacity
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction

    preset = tmp_path / "p.json"
    TransferFunction([0, 1], [[1, 0, 0], [0, 0, 1]], [0, 0.3, 0.6, 1], [0, 0.8, 0.1, 0.5], unit_length=0.5,
                     name="mine").save_paraview(preset)
    out = tmp_path / "r.exr"
    assert cli.main([str(a) for a in ["reference", box, "--field", "s", "--tf", preset, "--opacity-field", "p",
                                      "--size", 16, 16, "--unit-length", 0.5, "--shading", "none", "--out", out,
                                      "-q"]]) == 0
    capsys.readouterr()
    mesh = read_mesh(box)
    s, p = mesh.scalar_field("s"), mesh.scalar_field("p")
    (slo, shi), (plo, phi) = s.range, p.range
    tf = TransferFunction.load_paraview(preset, unit_length=0.5, scalar_range=(slo, shi))
    x = plo + np.array([0, 0.3, 0.6, 1]) * (phi - plo)
    want_tf = with_opacity(tf, CombinedOpacity("a", [_curve("a", "p", np.column_stack([x, [0, 0.8, 0.1, 0.5]]))], 0.5))
    want = render_reference(mesh, s, want_tf, frame_bounds(mesh.bounds, 16, 16), shading="none")
    chans, _ = exr.read_exr(str(out))
    assert want.rgba[..., 3].mean() > 0.05
    assert np.abs(chans["A"] - want.rgba[..., 3]).max() < 1e-6
    assert np.abs(chans["R"] - want.rgba[..., 0]).max() < 1e-6


def test_more_curves_than_the_gpu_takes_fall_back_to_stored_particles(scene, box):
    from pbvr.addon import api
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.core.transfer_function import TransferFunction
    from test_hard_cases import cam_persp

    tf = TransferFunction.from_colormap("plasma", (0, 1), unit_length=0.5)
    obj = api.import_volume(box, field="s", tf=tf, unit_length=0.5, recenter=True)
    opacity_settings.set_opacity(obj, expression="min(a, b) * c * d", curves=[
        "a=p:0,0,1,1", "b=q:0,0.3,1,1", "c=p:0,1,1,1", "d=s:0,1,1,1"])
    api.set_scene_camera(scene, cam_persp([3.2, 2.4, 2.0], size=8))
    scene.pbvr.repetition_level = 2
    img = api.render(scene)
    assert img.meta["path"] == "stored" and "at most 3 curves" in img.meta["path_reason"]


def test_streaming_product_with_a_clip_plane_matches_the_clipped_reference(scene, box):
    """A clip plane (issue 11 §5) rejects candidates by position whatever their opacity: the GPU
    product of two fields' curves, clipped, against the clipped combined-opacity reference."""
    from pbvr.addon import api
    from pbvr.addon.scene import clip_objects, opacity_settings
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.clipping import ClipRegion
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.opacity import build
    from pbvr.addon.core.reference import render_reference
    from pbvr.addon.core.transfer_function import TransferFunction
    from test_hard_cases import cam_persp

    mesh = read_mesh(box)
    tf = TransferFunction.from_colormap("viridis", (0, 1), unit_length=0.5)
    curves = ["a=p:0.1,0.1,0.9,0.9", "b=q:0,0.3,1,1"]
    cam = cam_persp([3.2, 2.4, 2.0], size=20)
    normal = np.array([-0.6, 0.75, -0.3])
    ref = render_reference(mesh, mesh.scalar_field("s"), build(tf, mesh, expression="a*b", curves=curves),
                           cam.with_size(40, 40), shading="none", clip=ClipRegion.plane(mesh.center, normal))
    ref.rgba = box_filter(ref.rgba, 2)
    obj = api.import_volume(box, field="s", tf=tf, unit_length=0.5, recenter=True)
    opacity_settings.set_opacity(obj, expression="a*b", curves=curves)
    clip_objects.add_clip_plane((0.0, 0.0, 0.0), normal, scene)  # the mesh centre, recentred
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = 48, 2, 3, "NONE"
    s.particle_radius = small_radius(cam, 2)
    img = api.render(scene)
    assert img.meta["path"] == "streaming" and img.meta["clipped_cells"] > 0
    assert_agrees(img, ref)
