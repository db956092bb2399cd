"""The opacity expression's curves as a list, each with a curve widget (a Float Curve node of the
volume's transfer-function node group) over its field's data range, instead of typed knots: the
render's opacity is the one of the equivalent typed curves."""
from __future__ import annotations

import types

import numpy as np
import pytest

from conftest import box_tets, save_tets


@pytest.fixture
def two_field_volume(scene, tmp_path):
    from pbvr.addon import api

    pts, tets = box_tets((0.0, 0.0, 0.0), (1.0, 1.0, 0.5), n=(3, 3, 2), jitter=0.1)
    path = str(tmp_path / "two.vtu")
    save_tets(path, pts, tets, point_data={"s": 2.0 + 3.0 * pts[:, 0], "t": pts[:, 1] - 1.0})
    vol = api.import_volume(path, field="s", opacity=0.5, unit_length=0.1)
    import bpy

    bpy.context.view_layer.objects.active = vol
    return vol, pts


def test_a_widget_curve_is_the_typed_curve_over_its_field_range(two_field_volume):
    import bpy

    from pbvr.addon.core import opacity as core_opacity
    from pbvr.addon.scene import opacity_settings, tf_nodes, volumes

    vol, pts = two_field_volume
    s = vol.pbvr_volume
    s.opacity_expression = "a*b"
    assert bpy.ops.pbvr.opacity_curve_add() == {"FINISHED"}  # "a" on the volume's field
    b = opacity_settings.add_curve(vol, field="t", x=(0.0, 0.25, 1.0), a=(0.1, 0.9, 0.4))
    a = s.opacity_curve_list[0]
    assert (a.name, a.field, b.name, s.opacity_curve_index) == ("a", "s", "b", 1)
    tf_nodes.write_curve(tf_nodes.curve_node(s, a), [0.0, 0.5, 1.0], [0.0, 0.7, 1.0])  # as the widget edits it
    mesh = volumes.volume_mesh(s)
    specs = volumes.opacity_curves(s, mesh)
    s_lo, s_hi = mesh.scalar_field("s").range
    t_lo, t_hi = mesh.scalar_field("t").range
    want = {"a": ("s", [s_lo, s_lo + 0.5 * (s_hi - s_lo), s_hi], [0.0, 0.7, 1.0]),
            "b": ("t", [t_lo, t_lo + 0.25 * (t_hi - t_lo), t_hi], [0.1, 0.9, 0.4])}
    for spec in specs:
        c = core_opacity.parse_curve(spec)
        fld, x, al = want[c.name]
        assert c.field == fld
        np.testing.assert_allclose(c.x, x, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(c.a, al, atol=1e-6)
    # the TF the render uses is that of the same curves typed as text
    field = volumes.volume_field(s, mesh)
    tf = volumes.transfer_function(s, mesh)
    from_list = volumes.settings_opacity(s, mesh, field, tf)
    typed = core_opacity.build(tf, mesh, "", "", "a*b", specs, color_field=field)
    assert from_list.opacity.describe() == typed.opacity.describe()
    # a listed curve takes the place of a typed one of its name
    s.opacity_curves = "a=t:0,1,1,1; c=s:0,0,9,1"
    names = sorted(core_opacity.parse_curve(c).name for c in volumes.opacity_curves(s, mesh))
    assert names == ["a", "b", "c"]
    assert bpy.ops.pbvr.opacity_curve_remove() == {"FINISHED"}  # the active one: b, and its node
    assert [c.name for c in s.opacity_curve_list] == ["a"] and s.opacity_curve_index == 0
    assert not [n for n in s.tf_tree.nodes if n.name == tf_nodes.CURVE_NODE_PREFIX + "b"]


def test_the_panel_lists_the_curves_and_shows_the_active_widget(two_field_volume):
    from conftest import RecordingLayout
    from pbvr.addon.scene import opacity_settings
    from pbvr.addon.ui import panels

    vol, _ = two_field_volume
    vol.pbvr_volume.opacity_expression = "a"
    opacity_settings.add_curve(vol)
    calls = []
    panels.draw_opacity_curves(RecordingLayout(calls), vol)
    names = [c[0] for c in calls]
    assert "template_list" in names and "template_curve_mapping" in names
    tl = next(c for c in calls if c[0] == "template_list")
    assert tl[1][0] == "PBVR_UL_opacity_curves" and tl[1][3] == "opacity_curve_list"
    item_calls = []
    panels.PBVR_UL_opacity_curves.draw_item(None, None, RecordingLayout(item_calls), vol.pbvr_volume,
                                            vol.pbvr_volume.opacity_curve_list[0], 0, vol.pbvr_volume,
                                            "opacity_curve_index", 0)
    assert [c[1][1] for c in item_calls if c[0] == "prop"] == ["name", "field", "component"]
    with pytest.raises(Exception, match="already has an opacity curve named 'a'"):
        opacity_settings.add_curve(vol, name="a")
