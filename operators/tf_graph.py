"""Operators of the graphical transfer function (addon/scene/tf_nodes.py): make the node group of a volume
saved before it existed, compute the histogram behind the opacity curve, keyframe the curve."""
import bpy

from ..addon.scene import tf_nodes, volumes
from .common import VolumeOperator


class PBVR_OT_tf_graph_create(VolumeOperator, bpy.types.Operator):
    """Make the active volume's color ramp and opacity curve from its color map and opacity points"""

    bl_idname = "pbvr.tf_graph_create"
    bl_label = "Create Graphical TF"

    def run(self, context, obj):
        tf_nodes.ensure_tree(obj)


class PBVR_OT_histogram(VolumeOperator, bpy.types.Operator):
    """Histogram of the active volume's field over the transfer function's range (shown above the opacity curve)"""

    bl_idname = "pbvr.histogram"
    bl_label = "Histogram"
    bl_options = {"REGISTER"}

    def run(self, context, obj):
        h = tf_nodes.make_histogram(obj, volumes.field_histogram(obj))
        extra = f", {h.below} below and {h.above} above the range" if h.below or h.above else ""
        return f"{int(h.counts.sum())} values in {h.bins} bins{extra}"


class PBVR_OT_keyframe_opacity_curve(VolumeOperator, bpy.types.Operator):
    """Keyframe every point of the active volume's opacity curve at the current frame"""

    bl_idname = "pbvr.keyframe_opacity_curve"
    bl_label = "Keyframe Opacity Curve"

    def run(self, context, obj):
        n = tf_nodes.keyframe_curve(obj, context.scene.frame_current)
        return f"{n} keys at frame {context.scene.frame_current}"


CLASSES = (PBVR_OT_tf_graph_create, PBVR_OT_histogram, PBVR_OT_keyframe_opacity_curve)
