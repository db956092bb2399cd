"""PBVR > Set Up Cycles: path-traced PBVR (addon/render/cycles.py) from the UI."""
import bpy
from bpy.props import EnumProperty, IntProperty

from ..addon.render import cycles
from .common import NeedsVolume, ProgressBar, reports_errors


class PBVR_OT_setup_cycles(NeedsVolume, bpy.types.Operator):
    """Generate every PBVR volume's particles for Lr repetitions as a point cloud with a material that
    is opaque with weight 1/Lr, and set Cycles up to render them exactly (samples, seed, transparent
    bounces); press F12 afterwards"""

    bl_idname = "pbvr.setup_cycles"
    bl_label = "Set Up Cycles PBVR"
    bl_options = {"REGISTER", "UNDO"}

    repetitions: IntProperty(name="Repetition Level", default=0, min=0, max=1024,
                             description="Lr: particles of Lr repetitions, each opaque with weight 1/Lr "
                                         "(0: the scene's PBVR Repetition Level)")
    samples: IntProperty(name="Samples", default=16, min=1, max=1 << 20, description="Cycles samples per pixel")
    look: EnumProperty(name="Look", default="EMISSION", items=(
        ("EMISSION", "Emission", "The transfer-function colour emitted: the PBVR engine's look (its Shading)"),
        ("DIFFUSE", "Diffuse", "The transfer-function colour as diffuse albedo: lit by the scene's lights, "
                               "casting and receiving shadows")))
    pixel_filter: EnumProperty(name="Pixel Filter", default="box", items=(
        ("box", "Box", "Cycles' one-pixel box filter (the limit of the PBVR engine's Ls box filter)"),
        ("center", "Pixel Centre", "One ray through each pixel centre (the PBVR engine at Subpixel Level 1)")))

    @reports_errors
    def execute(self, context):
        scene = context.scene
        with ProgressBar(context) as bar:
            rep = cycles.setup(scene, lr=self.repetitions or None, samples=self.samples, look=self.look,
                               pixel_filter=self.pixel_filter, film_transparent=scene.render.film_transparent
                               if self.look == "DIFFUSE" else True, progress=bar)
        for w in rep["warnings"]:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"{rep['particles']:,} particles (Lr {rep['lr']}), "
                              f"{rep['transparent_bounces']} transparent bounces, {rep['samples']} samples: "
                              f"render with F12")
        return {"FINISHED"}


CLASSES = (PBVR_OT_setup_cycles,)
