"""Render quality presets through Blender's preset popover: the bundled Preview, Final and
Publication set the repetitions, subpixels and target error they name; the menu's + saves the
scene's own, which loads back."""
from __future__ import annotations

import os

import pytest

EXPECTED = {"Preview": (16, 1, 0.0, 256), "Final": (128, 2, 0.005, 1024), "Publication": (512, 3, 0.002, 4096)}


def _values(scene):
    s = scene.pbvr
    return (s.repetition_level, s.subpixel_level, pytest.approx(s.target_error, abs=1e-9), s.max_repetitions)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bundled_presets_set_what_they_name(scene, name):
    import bpy

    from pbvr.addon.ui import quality_presets

    path = os.path.join(quality_presets.BUNDLED, f"{name}.py")
    assert quality_presets.preset_dirs()[0] == quality_presets.BUNDLED
    assert bpy.ops.script.execute_preset(filepath=path, menu_idname="PBVR_PT_quality_presets") == {"FINISHED"}
    lr, ls, err, cap = EXPECTED[name]
    assert _values(scene) == (lr, ls, pytest.approx(err, abs=1e-9), cap)
    assert bpy.types.PBVR_PT_quality_presets.bl_label == name  # the menu shows the preset in use


def test_a_saved_preset_loads_back_and_is_listed(scene):
    import bpy

    from pbvr.addon.ui import quality_presets

    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.target_error, s.max_repetitions = 77, 4, 0.0125, 999
    name = "pbvr test preset"
    assert bpy.ops.pbvr.quality_preset_add(name=name) == {"FINISHED"}
    folder = bpy.utils.user_resource("SCRIPTS", path=os.path.join("presets", quality_presets.PRESET_SUBDIR))
    path = os.path.join(folder, "pbvr_test_preset.py")
    try:
        assert os.path.isfile(path), os.listdir(folder)
        assert os.path.abspath(folder) in [os.path.abspath(p) for p in quality_presets.preset_dirs()]
        s.repetition_level, s.subpixel_level, s.target_error, s.max_repetitions = 1, 1, 0.0, 1
        assert bpy.ops.script.execute_preset(filepath=path, menu_idname="PBVR_PT_quality_presets") == {"FINISHED"}
        assert _values(scene) == (77, 4, pytest.approx(0.0125, abs=1e-9), 999)
    finally:
        if os.path.exists(path):
            os.remove(path)


def test_the_render_panel_header_offers_the_preset_menu(scene):
    import bpy

    from conftest import RecordingLayout
    from pbvr.addon.ui import panels

    calls = []
    holder = type("Header", (), {"layout": RecordingLayout(calls)})()
    panels.PBVR_PT_render.draw_header_preset(holder, bpy.context)
    assert [c[2].get("panel") for c in calls if c[0] == "popover"] == ["PBVR_PT_quality_presets"]
