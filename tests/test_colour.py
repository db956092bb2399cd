"""Colours as the user picked them: colour maps and presets are display (sRGB) values converted to
scene-linear once, so an opaque region of one colour comes out of the PNG as matplotlib's bytes
(both render paths, through the properties and through the ColorRamp, in Blender and on the
command line); presets go through the ramp and back unchanged; the legend's bar is matplotlib's
colour bar; old files' display-valued ramps become linear once; Blender's Standard view transform
saves the same bytes as the core's PNG writer."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import box_tets, run_cli

# matplotlib's table entries (their centres, x = (i + ½)/256): the TF holds them exactly there
ENTRIES = (12, 70, 128, 185, 243)
VALUES = [(i + 0.5) / 256 for i in ENTRIES]
PATHS = ["AUTO", "STORED"]


def _mpl_bytes(name, v):
    import matplotlib

    return np.asarray(matplotlib.colormaps[name](np.asarray(v), bytes=True))[..., :3].astype(int)


# -- core: the door and the maps -------------------------------------------------------------------
def test_display_to_linear_is_the_srgb_curve_and_inverts():
    from pbvr.addon.core.colormaps import display_to_linear, linear_to_display

    assert display_to_linear(0.5) == pytest.approx(0.21404114, abs=1e-8)
    assert display_to_linear(0.04045) == pytest.approx(0.04045 / 12.92)
    assert display_to_linear(1.0) == 1.0 and linear_to_display(1.0) == 1.0 and linear_to_display(0.0) == 0.0
    c = np.linspace(0.0, 1.0, 1001)
    assert np.abs(linear_to_display(display_to_linear(c)) - c).max() < 1e-12
    assert np.all(np.diff(display_to_linear(c)) > 0)


def test_every_matplotlib_colour_map_by_name_shows_matplotlibs_bytes():
    """All of matplotlib's maps (the reversed ones too), by name, at every table entry's centre:
    the TF's linear colour, displayed, is matplotlib's to KNOT_TOLERANCE_8BIT, and rounded as the
    PNG writer does, matplotlib's ``to_rgba(..., bytes=True)`` within 1 (matplotlib truncates)."""
    import matplotlib

    from pbvr.addon.core import colormaps
    from pbvr.addon.core.transfer_function import TransferFunction

    names = set(colormaps.names())
    assert set(matplotlib.colormaps) <= names and len(names) > 170
    assert {"twilight_shifted", "viridis_r", "tab10", "grayscale"} <= names
    worst = 0
    for name in matplotlib.colormaps:
        cm = matplotlib.colormaps[name]
        tf = TransferFunction.from_colormap(name, (-1.0, 3.0), opacity=1.0)
        x = (np.arange(cm.N) + 0.5) / cm.N
        shown = colormaps.linear_to_display(tf.color(-1.0 + 4.0 * x))
        assert np.abs(shown - cm(x)[:, :3]).max() * 255 <= colormaps.KNOT_TOLERANCE_8BIT + 1e-9, name
        worst = max(worst, int(np.abs(np.floor(shown * 255 + 0.5).astype(int) - _mpl_bytes(name, x)).max()))
    assert worst <= 1, worst
    with pytest.raises(Exception, match="twilight_shifted"):
        TransferFunction.from_colormap("twilight_shiftd", (0, 1))  # a close name is suggested


def test_interpolation_in_linear_against_display_space_is_as_stated():
    """Between two knots the TF interpolates linear values, ParaView and matplotlib's segment data
    display values. Over matplotlib's smooth maps (the striped ones apart) the difference is under
    TABLE_SPACING_ERROR_8BIT 8-bit steps at the spacing of matplotlib's table (viridis, plasma: under
    0.1), and the TF as built (the kept knots) is within INTERPOLATION_ERROR_8BIT of matplotlib's
    table interpolated in display values."""
    import matplotlib

    from pbvr.addon.core import colormaps
    from pbvr.addon.core.tf_graph import interp_rows

    striped = {"flag", "prism", "gist_stern", "gist_earth", "gist_ncar", "nipy_spectral", "gnuplot2", "gnuplot"}
    s = np.linspace(0.0, 1.0, 8193)
    spacing, built = {}, {}
    for name in colormaps.names():
        cm = matplotlib.colormaps[colormaps.ALIASES.get(name, name)]
        if cm.N < colormaps.MIN_SMOOTH:
            continue  # qualitative maps are steps: no interpolation
        x = np.concatenate([[0.0], (np.arange(cm.N) + 0.5) / cm.N, [1.0]])
        lut = cm(np.arange(cm.N))[:, :3]
        table = np.concatenate([lut[:1], lut, lut[-1:]])  # display values at the entries' centres
        disp = interp_rows(s, x, table)
        lin = colormaps.linear_to_display(interp_rows(s, x, colormaps.display_to_linear(table)))
        spacing[name] = float(np.abs(lin - disp).max() * 255)
        kx, krgb = colormaps.colormap_knots(name)
        built[name] = float(np.abs(colormaps.linear_to_display(interp_rows(s, kx, krgb)) - disp).max() * 255)
        assert len(kx) <= len(x)

    def smooth(d):
        return max(e for n, e in d.items() if n.removesuffix("_r") not in striped)

    print("display vs linear interpolation, 8-bit steps: at the table's spacing max", round(smooth(spacing), 3),
          {n: round(spacing[n], 3) for n in ("viridis", "plasma", "inferno", "magma", "coolwarm", "jet", "turbo")},
          "striped up to", round(max(spacing.values()), 1), "; the TF as built, max", round(smooth(built), 3))
    assert smooth(spacing) <= colormaps.TABLE_SPACING_ERROR_8BIT
    assert smooth(built) <= colormaps.INTERPOLATION_ERROR_8BIT
    assert spacing["viridis"] < 0.1 and spacing["plasma"] < 0.1


def test_preset_colours_enter_linear_and_leave_as_they_came():
    from pbvr.addon.core.colormaps import display_to_linear
    from pbvr.addon.core.transfer_function import TransferFunction

    preset = _preset3()
    tf = TransferFunction.from_paraview(preset)
    rgb = np.asarray(preset["RGBPoints"]).reshape(-1, 4)[:, 1:]
    assert np.allclose(tf.color_rgb, display_to_linear(rgb), atol=1e-15)
    back = np.asarray(tf.to_paraview()["RGBPoints"]).reshape(-1, 4)
    assert np.abs(back - np.asarray(preset["RGBPoints"]).reshape(-1, 4)).max() < 1e-12


def test_legend_bar_is_matplotlibs_colour_bar():
    """The legend's bar rows, written as the PNG is, against the colour bar matplotlib itself draws
    for the same map and range at the same height (Agg): within 1 in 99 % of the rows, within 2
    (one entry's step) in all."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from pbvr.addon.core import exr, legend
    from pbvr.addon.core.transfer_function import TransferFunction

    for name, (lo, hi) in (("plasma", (0.0, 2.5)), ("viridis", (-40.0, 90.0))):
        tf = TransferFunction.from_colormap(name, (lo, hi), opacity=0.3)
        lg = legend.draw_legend(200, 300, tf, "density", size=0.6)
        bx0, by0, bx1, by1 = lg.bar
        ours = exr.to_srgb8(lg.rgba[by0 - lg.y0:by1 - lg.y0, bx0 - lg.x0:bx1 - lg.x0])[:, (bx1 - bx0) // 2].astype(int)
        h = by1 - by0
        fig = Figure(figsize=(1.0, h / 100.0), dpi=100)
        cax = fig.add_axes([0, 0, 1, 1])
        cb = fig.colorbar(ScalarMappable(Normalize(lo, hi), matplotlib.colormaps[name]), cax=cax)
        cb.outline.set_visible(False)
        cax.set_axis_off()
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        theirs = np.asarray(canvas.buffer_rgba())[:, 50, :3].astype(int)
        assert theirs.shape[0] == h
        diff = np.abs(ours - theirs).max(axis=1)
        mine = np.abs(ours - _mpl_bytes(name, (lg.bar_values - lo) / (hi - lo))).max(axis=1)
        print(name, "bar rows vs matplotlib's colour bar, rows per difference:", np.bincount(diff),
              "vs to_rgba at the rows' values:", np.bincount(mine))
        # matplotlib's bar steps from entry to entry (1.4 entries a row here), ours is linear between
        # entry centres: a row whose centre is near an entry boundary may differ by up to one step
        assert np.mean(diff <= 1) >= 0.99 and diff.max() <= 2, np.bincount(diff)
        assert np.mean(mine <= 1) >= 0.95 and mine.max() <= 2, np.bincount(mine)


def test_legend_ticks_are_round_numbers_in_the_range():
    from pbvr.addon.core import legend
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = TransferFunction.from_colormap("plasma", (0.013, 0.987), opacity=0.3)
    lg = legend.draw_legend(200, 300, tf, "pressure (Pa)")
    assert [t for _, t, _ in lg.ticks] == ["0.2", "0.4", "0.6", "0.8"] and lg.title == "pressure (Pa)"
    assert legend.tick_labels(legend.tick_values(-40.0, 90.0)) == ["-25", "0", "25", "50", "75"]


# -- Blender: opaque regions of one colour ---------------------------------------------------------
def _boxes(path, values):
    """One separate box (0.3 × 0.3 × 0.5, 48 tetrahedra) per value, side by side along x, each
    with that value at every node: an opaque region of one colour each, in a 100 × 40 view."""
    from conftest import save_tets

    pts, tets, vals = [], [], []
    k = len(values)
    for i, v in enumerate(values):
        cx = (i - (k - 1) / 2) * 0.4
        p, t = box_tets((cx - 0.15, -0.15, 0.0), (cx + 0.15, 0.15, 0.5), n=(2, 2, 2))
        tets.append(t + sum(len(q) for q in pts))
        pts.append(p)
        vals.append(np.full(len(p), v))
    return save_tets(path, np.concatenate(pts), np.concatenate(tets), point_data={"s": np.concatenate(vals)})


def _camera(k):
    from pbvr.addon.core.camera import Camera

    return Camera("ortho", position=[0, 0, 5], target=[0, 0, 0.25], up=[0, 1, 0], ortho_scale=0.4 * k,
                  width=20 * k, height=40)


def _centres(png, k):
    """The PNG's colour at each box's centre pixel (boxes left to right)."""
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    cols = [int(10 + 20 * i) for i in range(k)]
    return a[20, cols]


def _render_png(scene, tmp_path, render_path, through_ramp=False, lr=8):
    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes

    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed, s.shading = lr, 1, 3, "NONE"
    s.render_path = render_path
    if through_ramp:  # the TF read from the ramp, as once it is edited
        tree = api.volumes(scene)[0].pbvr_volume.tf_tree
        tree[tf_nodes.RAMP_SIG] = "edited"
    image = api.render(scene)
    assert image.meta["path"] == ("stored" if render_path == "STORED" else "streaming")
    assert image.rgba[20, 10::20, 3].min() > 0.999  # opaque
    png = str(tmp_path / "out.png")
    api.export_exr(str(tmp_path / "out.exr"), scene, png=png)
    return _centres(png, len(VALUES))


def _import_boxes(scene, tmp_path, values=VALUES, **kw):
    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    path = _boxes(tmp_path / "boxes.vtu", values)
    vol = api.import_volume(path, field="s", opacity=1.0, scalar_range=(0.0, 1.0), unit_length=0.5,
                            recenter=True, **kw)
    api.set_scene_camera(scene, _camera(len(values)), offset=read_mesh(path).center)
    return vol


@pytest.mark.parametrize("through_ramp", [False, True], ids=["properties", "ramp"])
@pytest.mark.parametrize("render_path", PATHS)
def test_opaque_plasma_regions_are_matplotlibs_bytes(scene, tmp_path, render_path, through_ramp):
    """Opaque boxes of one field value each, TF plasma: the PNG's pixel is matplotlib's
    ``to_rgba(v, bytes=True)`` within 1 on both render paths, from the volume's colour map and
    from its ColorRamp (32 elements fitted by their displayed error)."""
    from pbvr.addon import api

    vol = _import_boxes(scene, tmp_path, colormap="plasma")
    assert vol.pbvr_volume.colormap == "plasma"
    got = _render_png(scene, tmp_path, render_path, through_ramp)
    want = _mpl_bytes("plasma", VALUES)
    assert np.abs(got - want).max() <= 1, (got.tolist(), want.tolist())
    if through_ramp:
        ramp = vol.pbvr_volume.tf_tree.nodes["Color Map"].color_ramp
        assert len(ramp.elements) == 32 and api.transfer_function(vol.pbvr_volume).color_x.size == 32


@pytest.mark.parametrize("render_path", PATHS)
def test_cli_png_of_opaque_plasma_regions_is_matplotlibs_bytes(tmp_path, render_path):
    path = _boxes(tmp_path / "boxes.vtu", VALUES)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(_camera(len(VALUES)).to_dict()))
    png = tmp_path / "out.png"
    rc, out, err = run_cli("render", path, "--field", "s", "--colormap", "plasma", "--opacity", 1, "--range", 0, 1,
                           "--unit-length", 0.5, "--camera", cam, "--size", 20 * len(VALUES), 40, "--lr", 8, "--ls",
                           1, "--shading", "none", "--path", render_path.lower().replace("auto", "streaming"),
                           "--out", tmp_path / "out.exr", "--png", png, "-q")
    assert rc == 0, err
    got = _centres(png, len(VALUES))
    assert np.abs(got - _mpl_bytes("plasma", VALUES)).max() <= 1, got.tolist()


def _preset3():
    """Three knots whose colours are exact bytes (display values k/255), data range [-2, 6]."""
    b = np.array([[250, 30, 90], [20, 140, 60], [90, 40, 230]], float)
    x = np.array([-2.0, 1.0, 6.0])
    return {"Name": "three", "ColorSpace": "RGB", "RGBPoints": np.c_[x, b / 255].ravel().tolist(),
            "Points": [-2.0, 1.0, 0.5, 0.0, 6.0, 1.0, 0.5, 0.0]}


@pytest.mark.parametrize("render_path", PATHS)
def test_preset_with_three_knots_round_trips_through_the_ramp_and_renders_its_bytes(scene, tmp_path, render_path):
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import tf_nodes
    from pbvr.addon.core.transfer_function import TransferFunction

    # the knots at 0, 3/8 and 1 of the range: boxes at those values show the preset's own bytes
    vol = _import_boxes(scene, tmp_path, values=[0.0, 0.375, 1.0, 0.375, 0.0])
    bpy.context.view_layer.objects.active = vol
    preset = tmp_path / "three.json"
    preset.write_text(json.dumps([_preset3()]))
    assert bpy.ops.pbvr.load_preset(filepath=str(preset)) == {"FINISHED"}
    s = vol.pbvr_volume
    assert (s.range_min, s.range_max) == (0.0, 1.0)
    (cx, rgb), _ = tf_nodes.tree_knots(s)  # the ramp itself, saved again as a preset
    lo, hi = api.tf_range(s)
    tf = api.transfer_function(s)
    back = TransferFunction(lo + (hi - lo) * cx, rgb, tf.opacity_x, tf.opacity_a).to_paraview()["RGBPoints"]
    want = np.asarray(_preset3()["RGBPoints"]).reshape(-1, 4)[:, 1:]
    assert np.abs(np.asarray(back).reshape(-1, 4)[:, 1:] - want).max() < 2e-6  # float32 ramp colours
    bytes_ = np.rint(want * 255).astype(int)
    got = _render_png(scene, tmp_path, render_path, through_ramp=True)
    assert np.abs(got - bytes_[[0, 1, 2, 1, 0]]).max() <= 1, got.tolist()
    out = tmp_path / "saved.json"
    assert bpy.ops.pbvr.save_preset(filepath=str(out)) == {"FINISHED"}
    saved = np.asarray(json.loads(out.read_text())[0]["RGBPoints"]).reshape(-1, 4)[:, 1:]
    assert np.abs(saved - want).max() < 2e-6


# -- Blender: old files, colour management ---------------------------------------------------------
def test_old_display_valued_ramp_becomes_linear_once(scene, tmp_path):
    """A file whose ramp and custom colours hold display values (as earlier versions wrote them,
    no colour-version stamp) opens with them linear; saved and opened again it stays so."""
    import bpy

    from pbvr.addon import api
    from pbvr.addon.scene import compat, tf_nodes
    from pbvr.addon.core.colormaps import display_to_linear

    vol = _import_boxes(scene, tmp_path, colormap="plasma")
    s = vol.pbvr_volume
    old = np.array([[0.0, 0.9, 0.2, 0.1], [0.5, 0.5, 0.5, 0.5], [1.0, 0.05, 0.3, 0.95]])
    with tf_nodes.syncing():
        s.custom_colors, s.colormap = json.dumps(old.ravel().tolist()), "CUSTOM"
    tf_nodes.write_tree(vol, colors=(old[:, 0], old[:, 1:]))  # display values in the ramp
    tree = s.tf_tree
    del tree[tf_nodes.COLOR_VERSION_KEY]
    el = tree.nodes[tf_nodes.COLOR_NODE].color_ramp.elements[1]
    el.keyframe_insert("color", frame=1)  # a keyframed display value too
    el.color = (0.2, 0.7, 0.9, 1.0)
    el.keyframe_insert("color", frame=9)
    el.color = (0.5, 0.5, 0.5, 1.0)
    path = str(tmp_path / "old.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)

    def opened():
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.wm.open_mainfile(filepath=path)
        s = bpy.data.objects["boxes"].pbvr_volume
        ramp = s.tf_tree.nodes[tf_nodes.COLOR_NODE]
        els = np.array([tuple(e.color)[:3] for e in ramp.color_ramp.elements])
        custom = np.asarray(json.loads(s.custom_colors)).reshape(-1, 4)[:, 1:]
        return s, els, custom, ramp

    def keys(s):
        fcs = compat.action_fcurves(s.tf_tree.animation_data)
        return {(fc.array_index, round(k.co[0])): k.co[1] for fc in fcs for k in fc.keyframe_points}

    s, els, custom, ramp = opened()
    k = keys(s)
    assert len(k) == 8  # r, g, b, a at frames 1 and 9
    for frame, rgb in ((1, (0.5, 0.5, 0.5)), (9, (0.2, 0.7, 0.9))):
        assert np.allclose([k[(c, frame)] for c in range(3)], display_to_linear(rgb), atol=1e-6), frame
        assert k[(3, frame)] == 1.0  # alpha is not a colour
    lin = display_to_linear(old[:, 1:])
    assert np.abs(els - lin).max() < 1e-6 and np.abs(custom - lin).max() < 1e-8
    assert s.tf_tree[tf_nodes.COLOR_VERSION_KEY] == tf_nodes.COLOR_VERSION
    assert tf_nodes.ramp_signature(ramp) == s.tf_tree[tf_nodes.RAMP_SIG]  # untouched: still the properties' TF
    assert np.abs(api.transfer_function(s).color_rgb - lin).max() < 1e-8
    bpy.ops.wm.save_as_mainfile(filepath=path)
    s, els2, custom2, _ = opened()
    assert np.array_equal(els2, els) and np.array_equal(custom2, custom) and keys(s) == k  # once only


def test_blender_standard_view_saves_the_core_png_bytes(scene, tmp_path):
    from PIL import Image

    from pbvr.addon import api
    from pbvr.addon.core import exr

    rng = np.random.default_rng(4)
    rgba = rng.random((12, 20, 4)).astype(np.float32)
    rgba[..., :3] *= rgba[..., 3:]  # premultiplied
    api.set_view_transform(scene, "Standard")
    from pbvr.addon.render.rendering import save_png_viewed

    save_png_viewed(str(tmp_path / "b.png"), rgba, scene)
    exr.write_png(str(tmp_path / "c.png"), rgba)
    b, c = (np.asarray(Image.open(tmp_path / n)).astype(int) for n in ("b.png", "c.png"))
    assert np.array_equal(b, c)
    scene.view_settings.view_transform = "AgX"
    save_png_viewed(str(tmp_path / "a.png"), rgba, scene)
    assert np.abs(np.asarray(Image.open(tmp_path / "a.png")).astype(int) - c).max() > 20


def test_import_sets_standard_view_and_panels_show_colour_management(scene, tmp_path):
    import bpy

    from pbvr.addon import api

    path = _boxes(tmp_path / "boxes.vtu", VALUES)
    assert scene.view_settings.view_transform == "AgX"  # Blender's default
    assert api.view_warning(scene) == "AgX: colors will not match the color map (use Standard)"
    assert bpy.ops.pbvr.import_volume(filepath=path, standard_view=False) == {"FINISHED"}
    assert scene.view_settings.view_transform == "AgX"
    assert bpy.ops.pbvr.import_volume(filepath=path, colormap="twilight_shifted") == {"FINISHED"}
    assert scene.view_settings.view_transform == "Standard" and api.view_warning(scene) is None
    assert bpy.context.active_object.pbvr_volume.colormap == "twilight_shifted"
    assert "PBVR" in bpy.types.RENDER_PT_color_management.COMPAT_ENGINES
    scene.render.engine = "PBVR"
    assert bpy.types.RENDER_PT_color_management.poll(bpy.context)
