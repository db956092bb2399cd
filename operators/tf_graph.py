"""Operators of the graphical transfer function (addon/tf_nodes.py): make the node group of a volume
saved before it existed, compute the histogram behind the opacity curve, keyframe the curve."""
import bpy

from ..addon import tf_nodes, volumes
from .common import reports_errors


class PBVR_OT_tf_graph_create(bpy.types.Operator):
    """Make the active volume's colour ramp and opacity curve from its colour map and opacity points"""

    bl_idname = "pbvr.tf_graph_create"
    bl_label = "Create Graphical TF"
    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        tf_nodes.ensure_tree(volumes.active_volume(context))
        return {"FINISHED"}


class PBVR_OT_histogram(bpy.types.Operator):
    """Histogram of the active volume's field over the transfer function's range (shown above the opacity curve)"""

    bl_idname = "pbvr.histogram"
    bl_label = "Histogram"

    @reports_errors
    def execute(self, context):
        obj = volumes.active_volume(context)
        h = tf_nodes.make_histogram(obj, volumes.field_histogram(obj))
        extra = f", {h.below} below and {h.above} above the range" if h.below or h.above else ""
        self.report({"INFO"}, f"{int(h.counts.sum())} values in {h.bins} bins{extra}")
        return {"FINISHED"}


class PBVR_OT_keyframe_opacity_curve(bpy.types.Operator):
    """Keyframe every point of the active volume's opacity curve at the current frame"""

    bl_idname = "pbvr.keyframe_opacity_curve"
    bl_label = "Keyframe Opacity Curve"
    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        n = tf_nodes.keyframe_curve(volumes.active_volume(context), context.scene.frame_current)
        self.report({"INFO"}, f"{n} keys at frame {context.scene.frame_current}")
        return {"FINISHED"}


CLASSES = (PBVR_OT_tf_graph_create, PBVR_OT_histogram, PBVR_OT_keyframe_opacity_curve)
