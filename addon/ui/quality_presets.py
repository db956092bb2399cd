"""Quality presets of the render settings (repetition level, subpixel level, target error and its
cap) through Blender's preset popover: the render panel's header shows it; the bundled Preview, Final
and Publication (``presets/quality/``) come first, then the user's own, saved with the menu's +
(``operators/presets.py``) into Blender's user presets (``presets/pbvr/quality``)."""
from __future__ import annotations

import os

import bpy
from bl_ui.utils import PresetPanel

PRESET_SUBDIR = "pbvr/quality"
BUNDLED = os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets", "quality")
# what a preset sets: the settings that trade time for noise
PRESET_VALUES = ("scene.pbvr.repetition_level", "scene.pbvr.subpixel_level", "scene.pbvr.target_error",
                 "scene.pbvr.max_repetitions")


def preset_dirs() -> list[str]:
    """Where the menu looks: the bundled presets, then the user's."""
    return [BUNDLED] + [p for p in bpy.utils.preset_paths(PRESET_SUBDIR) if os.path.abspath(p) != BUNDLED]


class PBVR_PT_quality_presets(PresetPanel, bpy.types.Panel):
    """Render quality: repetitions, subpixels and the target error at once (the header's preset
    popover of Render Properties > PBVR, as Blender's own Format presets)"""

    bl_label = "Quality Presets"
    preset_subdir = PRESET_SUBDIR
    preset_operator = "script.execute_preset"
    preset_add_operator = "pbvr.quality_preset_add"

    def draw(self, context):
        layout = self.layout
        layout.emboss = "PULLDOWN_MENU"
        layout.operator_context = "EXEC_DEFAULT"
        self.path_menu(preset_dirs(), self.preset_operator, props_default={"menu_idname": self.bl_idname},
                       filter_ext=lambda ext: ext.lower() == ".py", add_operator=self.preset_add_operator,
                       display_name=lambda name: bpy.path.display_name(name, title_case=False))


CLASSES = (PBVR_PT_quality_presets,)
