"""Transfer-function presets in ParaView's JSON format, both ways; saving a render-quality preset."""
import bpy
from bl_operators.presets import AddPresetBase
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..addon.core.transfer_function import TransferFunction
from .common import NeedsActiveVolume, reports_errors
from ..addon.scene import opacity_settings, volumes
from ..addon.ui import quality_presets


class PBVR_OT_load_preset(NeedsActiveVolume, bpy.types.Operator, ImportHelper):
    """Load a ParaView colour/opacity preset (JSON) into the active volume's transfer function"""

    bl_idname = "pbvr.load_preset"
    bl_label = "Load ParaView Preset"
    bl_options = {"REGISTER", "UNDO"}
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @reports_errors
    def execute(self, context):
        obj = volumes.active_volume(context)
        s = obj.pbvr_volume
        lo, hi = volumes.transfer_function(s).scalar_range
        tf = TransferFunction.load_paraview(self.filepath, unit_length=s.unit_length, scalar_range=(lo, hi))
        auto = s.use_auto_range
        volumes.set_transfer_function(obj, tf)
        s.use_auto_range = auto
        self.report({"INFO"}, f"loaded preset {tf.name!r}")
        return {"FINISHED"}


class PBVR_OT_save_preset(NeedsActiveVolume, bpy.types.Operator, ExportHelper):
    """Save the active volume's transfer function as a ParaView preset (JSON)"""

    bl_idname = "pbvr.save_preset"
    bl_label = "Save ParaView Preset"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @reports_errors
    def execute(self, context):
        obj = volumes.active_volume(context)
        volumes.transfer_function(obj.pbvr_volume).save_paraview(self.filepath)
        self.report({"INFO"}, f"saved {self.filepath}")
        return {"FINISHED"}


class _OpacityPointOperator(NeedsActiveVolume):
    """An edit of the active volume's numeric opacity points (``change``), undoable."""

    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        self.change(volumes.active_volume(context).pbvr_volume.opacity_points)
        return {"FINISHED"}


class PBVR_OT_opacity_point_add(_OpacityPointOperator, bpy.types.Operator):
    """Add a point to the opacity curve"""

    bl_idname = "pbvr.opacity_point_add"
    bl_label = "Add Opacity Point"

    def change(self, points):
        p = points.add()
        p.position, p.alpha = 0.5, 0.05


class PBVR_OT_opacity_point_remove(_OpacityPointOperator, bpy.types.Operator):
    """Remove the last point of the opacity curve"""

    bl_idname = "pbvr.opacity_point_remove"
    bl_label = "Remove Opacity Point"

    def change(self, points):
        if len(points) > 1:
            points.remove(len(points) - 1)


class _OpacityCurveOperator(NeedsActiveVolume):
    """An edit of the active volume's list of opacity-expression curves (``change``), undoable."""

    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        self.change(volumes.active_volume(context))
        return {"FINISHED"}


class PBVR_OT_opacity_curve_add(_OpacityCurveOperator, bpy.types.Operator):
    """Add a curve to the opacity expression, on the volume's field, with its own curve widget"""

    bl_idname = "pbvr.opacity_curve_add"
    bl_label = "Add Opacity Curve"

    def change(self, obj):
        opacity_settings.add_curve(obj)


class PBVR_OT_opacity_curve_remove(_OpacityCurveOperator, bpy.types.Operator):
    """Remove the selected curve of the opacity expression"""

    bl_idname = "pbvr.opacity_curve_remove"
    bl_label = "Remove Opacity Curve"

    def change(self, obj):
        opacity_settings.remove_curve(obj, obj.pbvr_volume.opacity_curve_index)


class PBVR_OT_quality_preset_add(AddPresetBase, bpy.types.Operator):
    """Save the render quality settings (repetitions, subpixels, target error) as a preset, or remove one"""

    bl_idname = "pbvr.quality_preset_add"
    bl_label = "Add Quality Preset"
    preset_menu = "PBVR_PT_quality_presets"
    preset_defines = ["scene = bpy.context.scene"]
    preset_values = list(quality_presets.PRESET_VALUES)
    preset_subdir = quality_presets.PRESET_SUBDIR


CLASSES = (PBVR_OT_quality_preset_add, PBVR_OT_load_preset, PBVR_OT_save_preset, PBVR_OT_opacity_point_add,
           PBVR_OT_opacity_point_remove, PBVR_OT_opacity_curve_add, PBVR_OT_opacity_curve_remove)
