"""PBVR > Export EXR: the last PBVR render (mean, depth, standard error) as OpenEXR."""
import bpy
from bpy.props import BoolProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from .common import NeedsVolume, reports_errors
from ..addon.scene import render_state
from ..addon.render import rendering


class PBVR_OT_export_exr(NeedsVolume, bpy.types.Operator, ExportHelper):
    """Write the last PBVR render to OpenEXR (R G B A Z error.*), rendering first if needed"""

    bl_idname = "pbvr.export_exr"
    bl_label = "Export EXR"
    bl_options = {"REGISTER"}

    filename_ext = ".exr"
    filter_glob: StringProperty(default="*.exr", options={"HIDDEN"})
    png: BoolProperty(name="PNG Preview", default=False, description="Also write an 8-bit PNG beside it")
    rerender: BoolProperty(name="Render Again", default=False, description="Render now even if a result exists")

    @reports_errors
    def execute(self, context):
        if self.rerender:
            render_state.STATE.forget(context.scene.name)
        png = self.filepath[:-4] + ".png" if self.png and self.filepath.lower().endswith(".exr") else None
        image = rendering.export_exr(self.filepath, context.scene, png=png)
        self.report({"INFO"}, f"wrote {self.filepath} ({image.width}x{image.height}, "
                    f"{image.meta.get('repetition_level')} repetitions)")
        return {"FINISHED"}


CLASSES = (PBVR_OT_export_exr,)
