"""The graphical transfer function (issue 11 §2): the colour ramp and opacity curve of a volume's
hidden node group, the colour maps and presets through them, old files, the histogram, and
keyframes evaluated at the rendered frame (checked against the exact reference)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import RecordingLayout, animation_frames, box_tets, save_tets
from test_hard_cases import assert_agrees, cam_persp, reference, small_radius


# -- core: ramp fitting and the histogram (no Blender) -----------------------------------------
def test_colormaps_fit_32_ramp_elements_with_the_stated_error():
    """The ramp's 32 elements are chosen by the error as displayed (sRGB-encoded): the returned
    error is the largest at the map's own knots, and between them it is hardly larger."""
    from pbvr.addon.core import colormaps, tf_graph
    from pbvr.addon.core.colormaps import colormap_knots, linear_to_display

    for name, stated in tf_graph.COLORMAP_RAMP_ERROR.items():
        x, rgb = colormap_knots(name)
        idx, err = colormaps.ramp_fit(x, rgb)
        assert len(idx) <= 32 and idx[0] == 0 and idx[-1] == len(x) - 1
        at_knots = np.abs(linear_to_display(tf_graph.interp_rows(x, x[idx], rgb[idx])) - linear_to_display(rgb)).max()
        assert at_knots == pytest.approx(err, abs=1e-12)
        dense = np.linspace(0.0, 1.0, 20001)
        between = np.abs(linear_to_display(tf_graph.interp_rows(dense, x[idx], rgb[idx]))
                         - linear_to_display(tf_graph.interp_rows(dense, x, rgb))).max()
        assert between <= err + 0.05 / 255, (name, between * 255, err * 255)
        assert err * 255 <= stated, (name, err * 255)
    for name in ("viridis", "plasma", "magma", "coolwarm"):
        assert tf_graph.COLORMAP_RAMP_ERROR[name] < 1.0  # under one 8-bit step as displayed
    x = np.linspace(0, 1, 10)
    assert tf_graph.reduce_knots(x, np.c_[x, x, x])[1] == 0.0  # few knots: kept as they are


def test_histogram_counts_log_scale_and_image():
    from pbvr.addon.core import tf_graph

    rng = np.random.default_rng(5)
    v = np.concatenate([rng.normal(0.5, 0.2, 5000), [np.nan, np.inf, -3.0, 7.0, 1.0, 0.0]])
    h = tf_graph.histogram(v, 0.0, 1.0, bins=20)
    f = v[np.isfinite(v)]
    ref, edges = np.histogram(f[(f >= 0) & (f <= 1)], bins=20, range=(0.0, 1.0))
    assert np.array_equal(h.counts, ref) and np.allclose(h.edges, edges)
    assert h.below == int(np.sum(f < 0)) and h.above == int(np.sum(f > 1)) and h.non_finite == 2
    assert h.counts.sum() + h.below + h.above + h.non_finite == v.size
    lin = tf_graph.histogram_heights(h.counts)
    log = tf_graph.histogram_heights(h.counts, log=True)
    assert lin.max() == 1.0 and np.allclose(lin, h.counts / h.counts.max())
    assert np.allclose(log, np.log10(1 + h.counts) / np.log10(1 + h.counts.max()))
    assert np.all(log >= lin - 1e-12)  # the log scale lifts the small bins
    img = tf_graph.histogram_image(lin, width=40, height=10)
    assert img.shape == (10, 40, 4) and img.dtype == np.float32
    filled = (img[..., 0] > 0.3).sum(axis=0)  # bar pixels per column, bottom-up rows
    assert np.array_equal(filled, np.floor(lin[np.arange(40) // 2] * 10 + 0.5).astype(int))
    assert np.all(img[0, :, 0][filled > 0] > 0.3)  # bars stand on the bottom row (row 0)
    assert np.all(tf_graph.histogram_heights(np.zeros(4)) == 0)


# -- Blender: the node group ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def boxfile(tmp_path_factory):
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(4, 4, 4), jitter=0.25, seed=2)
    s = 0.5 + 0.25 * (pts[:, 0] + pts[:, 1] * pts[:, 2])
    return save_tets(tmp_path_factory.mktemp("tfg") / "box.vtu", pts, tets, point_data={"s": s}), s


def _legacy_tf(s, lo, hi):
    """The TF exactly as api.transfer_function computed it from the properties before the node group."""
    from pbvr.addon.core.colormaps import colormap_knots
    from pbvr.addon.core.transfer_function import TransferFunction

    if s.colormap == "CUSTOM" and s.custom_colors:
        k = np.asarray(json.loads(s.custom_colors), float).reshape(-1, 4)
        cx, rgb = lo + (hi - lo) * k[:, 0], k[:, 1:]
    else:
        x01, rgb = colormap_knots(s.colormap)
        cx = lo + (hi - lo) * x01
    pts = sorted(((p.position, p.alpha) for p in s.opacity_points), key=lambda pa: pa[0])
    ox = lo + (hi - lo) * np.array([p[0] for p in pts])
    return TransferFunction(cx, rgb, ox, np.array([p[1] for p in pts]), unit_length=s.unit_length)


def _tree_tf(s, lo, hi):
    """The TF read from the ramp and the curve themselves (what renders once they are edited)."""
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core.transfer_function import TransferFunction

    (cx, rgb), (ox, oa) = tf_nodes.tree_knots(s)
    return TransferFunction(lo + (hi - lo) * cx, rgb, lo + (hi - lo) * ox, oa, unit_length=s.unit_length)


def _same_tf(a, b):
    return (np.array_equal(a.color_x, b.color_x) and np.array_equal(a.color_rgb, b.color_rgb)
            and np.array_equal(a.opacity_x, b.opacity_x) and np.array_equal(a.opacity_a, b.opacity_a)
            and a.unit_length == b.unit_length)


def _tf_distance(a, b, lo, hi):
    """The largest colour difference as displayed (sRGB-encoded, [0, 1]) and opacity difference."""
    from pbvr.addon.core.colormaps import linear_to_display

    s = np.linspace(lo, hi, 20001)
    dc = np.abs(linear_to_display(a.color(s)) - linear_to_display(b.color(s))).max()
    return float(dc), float(np.abs(a.alpha(s) - b.alpha(s)).max())


RAMP_SLACK = 0.05 / 255  # between the map's knots the displayed ramp errs a little more (test above)


def test_import_makes_a_hidden_node_group_and_renders_the_tf_as_before(scene, boxfile):
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core.tf_graph import COLORMAP_RAMP_ERROR

    vol = api.import_volume(boxfile[0], field="s", colormap="inferno", opacity_points=[(0.3, 0.0), (0.9, 0.4)],
                            scalar_range=(0.0, 1.0))
    s = vol.pbvr_volume
    tree = s.tf_tree
    assert tree is not None and tree.name == ".PBVR TF box" and tree.use_fake_user and tree.name in bpy_groups()
    ramp = tree.nodes[tf_nodes.COLOR_NODE].color_ramp
    pts = tree.nodes[tf_nodes.OPACITY_NODE].mapping.curves[0].points
    assert len(ramp.elements) == 32 and ramp.interpolation == "LINEAR"
    assert [tuple(round(v, 6) for v in p.location) for p in pts] == [(0.3, 0.0), (0.9, 0.4)]
    assert all(p.handle_type == "VECTOR" for p in pts)
    tf = api.transfer_function(s)
    assert _same_tf(tf, _legacy_tf(s, 0.0, 1.0))  # untouched ramp and curve: bit for bit the properties' TF
    dc, da = _tf_distance(_tree_tf(s, 0, 1), tf, 0, 1)
    assert dc <= COLORMAP_RAMP_ERROR["inferno"] / 255 + RAMP_SLACK and da < 1e-6
    # the colour-map menu loads the map into the ramp; the numeric points rewrite the curve
    s.colormap = "plasma"
    s.opacity_points[1].alpha = 0.7
    assert _same_tf(api.transfer_function(s), _legacy_tf(s, 0.0, 1.0))
    dc, da = _tf_distance(_tree_tf(s, 0, 1), api.transfer_function(s), 0, 1)
    assert dc <= COLORMAP_RAMP_ERROR["plasma"] / 255 + RAMP_SLACK and da < 1e-6
    assert pts[1].location[1] == pytest.approx(0.7)
    # an edited ramp is the TF
    ramp.elements[0].color = (1.0, 0.0, 0.0, 1.0)
    tf2 = api.transfer_function(s)
    assert np.allclose(tf2.color(0.0), [1.0, 0.0, 0.0]) and len(tf2.color_x) == 32


def bpy_groups():
    import bpy

    return bpy.data.node_groups.keys()


def _preset(n_colors, sharp=True):
    x = np.linspace(-2.0, 6.0, n_colors)
    rgb = np.c_[0.5 + 0.5 * np.sin(3 * x), 0.5 + 0.5 * np.cos(2 * x), np.linspace(0, 1, n_colors)]
    pts = [-2.0, 0.0, 0.5, 0.0, 1.0, 0.6, 0.3, 0.4, 3.0, 0.1, 0.5, 0.0, 6.0, 0.8, 0.5, 0.0] if sharp else \
        [-2.0, 0.0, 0.5, 0.0, 6.0, 0.8, 0.5, 0.0]
    return {"Name": f"test{n_colors}", "ColorSpace": "RGB", "RGBPoints": np.c_[x, rgb].ravel().tolist(), "Points": pts}


@pytest.mark.parametrize("n_colors", [7, 100])
def test_paraview_preset_round_trip_through_ramp_and_curve(scene, boxfile, tmp_path, n_colors):
    """preset → ramp and curve → core TF equals the preset's TF (7 colours: to float32; 100 colours:
    within the 32-element fit's own stated error); and a TF saved from an edited ramp reloads equal."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core import colormaps
    from pbvr.addon.core.transfer_function import TransferFunction

    vol = api.import_volume(boxfile[0], field="s")
    bpy.context.view_layer.objects.active = vol
    path = tmp_path / "p.json"
    path.write_text(json.dumps([_preset(n_colors)]))
    assert bpy.ops.pbvr.load_preset(filepath=str(path)) == {"FINISHED"}
    s = vol.pbvr_volume
    lo, hi = api.tf_range(s)
    want = TransferFunction.load_paraview(path, unit_length=s.unit_length, scalar_range=(lo, hi))
    assert len(want.opacity_x) > 4  # midpoint/sharpness resampled into linear pieces
    x01 = (want.color_x - lo) / (hi - lo)
    fit = colormaps.ramp_fit(x01, want.color_rgb)[1]
    assert (fit == 0.0) == (n_colors <= 32)
    dc, da = _tf_distance(_tree_tf(s, lo, hi), want, lo, hi)
    # float32 knots (properties and Blender's ramp and curve) times the curves' steepest slopes
    assert dc <= fit + (RAMP_SLACK if fit else 2e-5) and da <= 2e-5, (dc, da, fit)
    assert _tf_distance(api.transfer_function(s), want, lo, hi)[0] <= 1e-6  # unedited: the preset's own knots
    # save from an edited ramp: what is saved is the ramp
    ramp = s.tf_tree.nodes["Color Map"].color_ramp
    ramp.elements[1].color = (0.0, 0.0, 1.0, 1.0)
    out = tmp_path / "out.json"
    assert bpy.ops.pbvr.save_preset(filepath=str(out)) == {"FINISHED"}
    back = TransferFunction.load_paraview(out)
    dc, da = _tf_distance(back, _tree_tf(s, lo, hi), lo, hi)
    assert dc < 1e-6 and da < 1e-6
    assert np.allclose(back.color(lo + (hi - lo) * ramp.elements[1].position), [0.0, 0.0, 1.0], atol=1e-6)


def test_curve_with_smooth_handles_is_sampled_as_blender_evaluates_it(scene, boxfile):
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes

    vol = api.import_volume(boxfile[0], field="s", scalar_range=(0.0, 1.0), opacity_points=[(0, 0.1), (1, 0.5)])
    s = vol.pbvr_volume
    m = s.tf_tree.nodes[tf_nodes.OPACITY_NODE].mapping
    c = m.curves[0]
    c.points.new(0.4, 0.7)
    c.points.new(0.7, 0.2)
    for p in c.points:
        p.handle_type = "AUTO"
    m.update()
    tf = api.transfer_function(s)
    assert len(tf.opacity_x) == 257
    x = np.random.default_rng(1).uniform(0, 1, 400)
    m.initialize()
    blender = np.array([m.evaluate(c, float(t)) for t in x])
    assert np.abs(tf.alpha(x) - blender).max() < 2e-6
    assert tf.alpha(0.4) > 0.65  # the bump is there


def test_file_saved_with_numeric_points_opens_migrated_and_renders_the_same(scene, boxfile, tmp_path):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core.tf_graph import COLORMAP_RAMP_ERROR

    vol = api.import_volume(boxfile[0], field="s", colormap="magma",
                            opacity_points=[(0.1, 0.0), (0.5, 0.3), (0.5, 0.05), (0.9, 0.6)])
    s = vol.pbvr_volume
    bpy.data.node_groups.remove(s.tf_tree)  # as a file from before the node group: properties only
    assert s.tf_tree is None and tf_nodes.tree_of(s) is None
    before = api.transfer_function(s)
    lo, hi = api.tf_range(s)
    assert _same_tf(before, _legacy_tf(s, lo, hi))
    path = str(tmp_path / "old.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    vol = bpy.data.objects["box"]
    s = vol.pbvr_volume
    assert tf_nodes.tree_of(s) is not None  # made on load from colormap and opacity_points
    assert [(round(p.position, 6), round(p.alpha, 6)) for p in s.opacity_points] == \
        [(round(float((x - lo) / (hi - lo)), 6), round(float(a), 6)) for x, a in zip(before.opacity_x, before.opacity_a)]
    assert _same_tf(api.transfer_function(s), before)  # renders the same, bit for bit
    dc, da = _tf_distance(_tree_tf(s, lo, hi), before, lo, hi)
    assert dc <= COLORMAP_RAMP_ERROR["magma"] / 255 + RAMP_SLACK
    # the step at 0.5 is a 1e-6 wide ramp in the curve (the knot after it moves by 1e-6): away from
    # it the opacities agree to that shift times the next piece's slope (1.4)
    sv = np.linspace(lo, hi, 5001)
    away = np.abs(sv - (lo + 0.5 * (hi - lo))) > 1e-5 * (hi - lo)
    assert np.abs(_tree_tf(s, lo, hi).alpha(sv) - before.alpha(sv))[away].max() < 1.5 * tf_nodes.STEP_GAP + 1e-7


def test_keyframed_ramp_and_settings_evaluate_at_the_frame(scene, boxfile):
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes

    vol = api.import_volume(boxfile[0], field="s", scalar_range=(0.0, 1.0), opacity=0.2)
    s = vol.pbvr_volume
    e0 = s.tf_tree.nodes[tf_nodes.COLOR_NODE].color_ramp.elements[0]
    e0.color = (1.0, 0.0, 0.0, 1.0)
    e0.keyframe_insert("color", frame=1)
    e0.color = (0.0, 0.0, 1.0, 1.0)
    e0.keyframe_insert("color", frame=3)
    s.unit_length = 0.5
    s.keyframe_insert("unit_length", frame=1)
    s.unit_length = 2.0
    s.keyframe_insert("unit_length", frame=3)
    scene.frame_set(1)
    tf1 = api.transfer_function(s)
    scene.frame_set(3)
    tf3 = api.transfer_function(s)
    assert np.allclose(tf1.color(0.0), [1, 0, 0]) and np.allclose(tf3.color(0.0), [0, 0, 1])
    assert tf1.unit_length == pytest.approx(0.5) and tf3.unit_length == pytest.approx(2.0)


def test_viewport_fingerprint_follows_the_curve(scene, boxfile):
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.render import viewport

    vol = api.import_volume(boxfile[0], field="s", opacity=0.2)
    a = viewport.fingerprint(scene)
    vol.pbvr_volume.tf_tree.nodes[tf_nodes.OPACITY_NODE].mapping.curves[0].points[1].location = (1.0, 0.9)
    assert viewport.fingerprint(scene) != a


def test_histogram_operator_counts_the_field_over_the_tf_range(scene, boxfile):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core import tf_graph

    vol = api.import_volume(boxfile[0], field="s", scalar_range=(0.4, 0.6))
    bpy.context.view_layer.objects.active = vol
    vol.pbvr_volume.histogram_log = True
    assert bpy.ops.pbvr.histogram() == {"FINISHED"}
    key, h, name = tf_nodes.HISTOGRAMS[vol.name]
    v = boxfile[1]
    lo, hi = api.tf_range(vol.pbvr_volume)  # 0.4 and 0.6 as float32 properties
    assert (lo, hi) == pytest.approx((0.4, 0.6))
    assert np.array_equal(h.counts, np.histogram(v[(v >= lo) & (v <= hi)], bins=64, range=(lo, hi))[0])
    assert h.below == int(np.sum(v < lo)) and h.above == int(np.sum(v > hi)) and h.counts.sum() > 20
    pv = tf_nodes._previews[name]
    px = np.array(pv.image_pixels_float[:]).reshape(64, 256, 4)
    want = tf_graph.histogram_image(tf_graph.histogram_heights(h.counts, log=True), 256, 64)
    assert np.abs(px - want).max() <= 0.5 / 255 + 1e-6  # previews keep 8 bits per channel


# -- a keyframed opacity change, rendered at frames 1 and 2 against the exact reference --------------
def test_keyframed_opacity_curve_renders_each_frame_against_the_reference(scene, boxfile, tmp_path):
    """Curve points keyed at frame 1 (opacity rising 0.05 → 0.6) and frame 2 (falling 0.6 → 0.05):
    each frame's render agrees with the exact reference of that frame's TF within statistics; the two
    differ; a render of frame 2 reached by setting frame_current alone (as ``-f 2`` does, the render's
    own depsgraph evaluates it) is the same image bit for bit, and so are the frames of an animation
    render (``-a``: frames 1 and 2 written as EXR)."""
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    path = boxfile[0]
    keys = {1: (0.05, 0.6), 2: (0.6, 0.05)}
    vol = api.import_volume(path, field="s", colormap="viridis", scalar_range=(0.0, 1.0), unit_length=0.5,
                            opacity_points=[(0.0, 0.3), (1.0, 0.3)], recenter=True)
    pts = vol.pbvr_volume.tf_tree.nodes[tf_nodes.OPACITY_NODE].mapping.curves[0].points
    for frame, (a0, a1) in keys.items():
        pts[0].location, pts[1].location = (0.0, a0), (1.0, a1)
        assert tf_nodes.keyframe_curve(vol, frame) == 4
    cam = cam_persp([3.0, -3.6, 2.2], size=32)
    api.set_scene_camera(scene, cam, offset=read_mesh(path).center)
    st = scene.pbvr
    st.repetition_level, st.subpixel_level, st.seed, st.shading = 64, 2, 3, "NONE"
    st.particle_radius = small_radius(cam)
    images = {}
    for frame, (a0, a1) in keys.items():
        scene.frame_set(frame)
        tf = TransferFunction.from_colormap("viridis", (0.0, 1.0), opacity_points=[(0.0, a0), (1.0, a1)],
                                            unit_length=0.5)
        got = api.transfer_function(vol.pbvr_volume)
        assert np.allclose(got.opacity_a, [a0, a1], atol=1e-7) and np.allclose(got.opacity_x, [0, 1])
        img = api.render(scene)
        assert_agrees(img, reference(path, "s", tf, cam, ls=2))
        images[frame] = img
    d = np.abs(images[1].rgba - images[2].rgba)
    se = np.sqrt(images[1].error ** 2 + images[2].error ** 2)
    covered = images[1].rgba[..., 3] > 0.01
    assert np.mean(d[covered] > 4 * se[covered] + 1e-6) > 0.3  # the frames differ, far beyond their noise
    scene.frame_set(1)
    scene.frame_current = 2  # no frame_set: the render's depsgraph evaluates frame 2
    again = api.render(scene)
    assert np.array_equal(again.rgba, images[2].rgba)
    for frame, got in animation_frames(scene, tmp_path, 1, 2).items():
        assert np.array_equal(got, images[frame].rgba), frame


def test_render_reads_the_tf_evaluated_in_its_depsgraph(scene, boxfile):
    """Inside ``api.evaluated_in(depsgraph)`` (what the engine's render does) the TF is the volume as
    evaluated there, not the original data: a change to the original that no depsgraph has seen yet
    is not what renders, the evaluated frame is."""
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes

    vol = api.import_volume(boxfile[0], field="s", scalar_range=(0.0, 1.0), opacity=0.2)
    pts = vol.pbvr_volume.tf_tree.nodes[tf_nodes.OPACITY_NODE].mapping.curves[0].points
    for frame, a in ((1, 0.1), (2, 0.5)):
        pts[1].location = (1.0, a)
        tf_nodes.keyframe_curve(vol, frame)
    scene.frame_set(2)
    dg = scene.view_layers[0].depsgraph
    pts[1].location = (1.0, 0.9)  # the original, not evaluated yet
    assert api.transfer_function(vol.pbvr_volume).alpha(1.0) == pytest.approx(0.9)
    with api.evaluated_in(dg):
        assert api.transfer_function(vol.pbvr_volume).alpha(1.0) == pytest.approx(0.5)


def test_volume_panel_draws_the_ramp_histogram_and_curve(scene, boxfile):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.ui import panels
    from pbvr.addon.scene import tf_nodes

    vol = api.import_volume(boxfile[0], field="s")
    calls = []
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    names = [c[0] for c in calls]
    assert "template_color_ramp" in names and "template_curve_mapping" in names and "template_icon" not in names
    bpy.context.view_layer.objects.active = vol
    assert bpy.ops.pbvr.histogram() == {"FINISHED"}
    calls.clear()
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    assert "template_icon" in [c[0] for c in calls]
    vol.pbvr_volume.histogram_log = not vol.pbvr_volume.histogram_log  # another histogram: compute it again
    calls.clear()
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    assert "template_icon" not in [c[0] for c in calls]
    # a volume without a node group (an old file before its load handler): numeric points and the button
    bpy.data.node_groups.remove(vol.pbvr_volume.tf_tree)
    calls.clear()
    panels.draw_volume_settings(RecordingLayout(calls), vol)
    ops = [c[1][0] for c in calls if c[0] == "operator"]
    assert "pbvr.tf_graph_create" in ops and "template_color_ramp" not in [c[0] for c in calls]
    assert bpy.ops.pbvr.tf_graph_create() == {"FINISHED"} and tf_nodes.tree_of(vol.pbvr_volume) is not None
    assert bpy.ops.pbvr.keyframe_opacity_curve() == {"FINISHED"}


def test_keyed_curve_and_ramp_survive_save_and_reopen(scene, boxfile, tmp_path):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes

    vol = api.import_volume(boxfile[0], field="s", scalar_range=(0.0, 1.0), opacity=0.2)
    tree = vol.pbvr_volume.tf_tree
    pts = tree.nodes[tf_nodes.OPACITY_NODE].mapping.curves[0].points
    e1 = tree.nodes[tf_nodes.COLOR_NODE].color_ramp.elements[-1]
    for frame, a, rgb in ((1, 0.1, (1.0, 0.0, 0.0, 1.0)), (4, 0.7, (0.0, 1.0, 0.0, 1.0))):
        pts[0].location = (0.0, a)
        tf_nodes.keyframe_curve(vol, frame)
        e1.color = rgb
        e1.keyframe_insert("color", frame=frame)
    path = str(tmp_path / "keyed.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    s = bpy.data.objects["box"].pbvr_volume
    assert s.tf_tree.name == ".PBVR TF box"
    for frame, a, rgb in ((1, 0.1, (1, 0, 0)), (4, 0.7, (0, 1, 0)), (2, 0.3, (20 / 27, 7 / 27, 0))):
        bpy.context.scene.frame_set(frame)
        tf = api.transfer_function(s)
        assert tf.alpha(0.0) == pytest.approx(a, abs=1e-6), frame  # linear keys: frame 2 is a third of the way
        # the ramp's keys have Blender's default Bezier easing: 3t² − 2t³ = 7/27 at t = 1/3
        assert np.allclose(tf.color(1.0), rgb, atol=1e-5), frame
