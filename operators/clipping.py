"""Add Clip Plane, Add Clip Box (an Empty around the active volume, or the active object itself)
and Remove: the operators of the Clipping panel (the regions: ``addon/scene/clip_objects.py``)."""
import bpy
import numpy as np

from ..addon.core.clipping import ClipError
from ..addon.scene import clip_objects, volumes


def _volume_box(context):
    """World centre and half size of the active volume's box (or of the first volume), or None."""
    obj = context.active_object if volumes.is_volume(context.active_object) else next(iter(volumes.volumes(context.scene)), None)
    if obj is None:
        return None
    c = np.array([tuple(v) for v in obj.bound_box], dtype=np.float64)
    m = clip_objects.object_matrix(obj)
    w = c @ m[:3, :3].T + m[:3, 3]
    return 0.5 * (w.min(0) + w.max(0)), 0.5 * (w.max(0) - w.min(0))


class PBVR_OT_clip_add(bpy.types.Operator):
    """Add a clip plane or box: a new Empty at the volume (a plane keeps the side its arrow points
    to), or the active object itself"""

    bl_idname = "pbvr.clip_add"
    bl_label = "Add Clip"
    bl_options = {"REGISTER", "UNDO"}

    kind: bpy.props.EnumProperty(name="Kind", items=[
        ("PLANE", "Plane", "A new Empty (arrow): the plane through its origin, keeping the side +Z points to"),
        ("BOX", "Box", "A new Empty (cube) around the volume: keep what is inside"),
        ("ACTIVE", "Active Object", "The active Empty or mesh (an Empty: plane, or box with Cube display; a mesh: "
                                    "its bounding box)"),
    ], default="PLANE")

    def execute(self, context):
        scene = context.scene
        try:
            if self.kind == "ACTIVE":
                obj = context.active_object
                if obj is None or volumes.is_volume(obj) or obj.type not in ("EMPTY", "MESH"):
                    raise ClipError("select an Empty or a mesh (not a PBVR volume) to clip with")
                if clip_objects.is_clip_object(scene, obj):
                    raise ClipError(f"{obj.name!r} already clips the scene")
                clip_objects.register_clip(scene, obj, "AUTO")
                scene.pbvr.clip_objects_index = len(scene.pbvr.clip_objects) - 1
                return {"FINISHED"}
            box = _volume_box(context)
            centre, half = box if box is not None else (np.zeros(3), np.ones(3))
            half = np.maximum(half, 1e-6 * max(float(half.max()), 1e-30))
            if self.kind == "PLANE":
                clip_objects.add_clip_plane(centre, (1.0, 0.0, 0.0), scene)
            else:
                clip_objects.add_clip_box(centre - 0.75 * half, centre + 0.75 * half, scene)
        except ClipError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        scene.pbvr.clip_objects_index = len(scene.pbvr.clip_objects) - 1  # the new entry is the list's active one
        return {"FINISHED"}


class PBVR_OT_clip_remove(bpy.types.Operator):
    """Stop clipping with this entry (the object itself stays in the scene)"""

    bl_idname = "pbvr.clip_remove"
    bl_label = "Remove Clip"
    bl_options = {"REGISTER", "UNDO"}

    index: bpy.props.IntProperty(default=0, min=0)

    def execute(self, context):
        clips = context.scene.pbvr.clip_objects
        if self.index >= len(clips):
            return {"CANCELLED"}
        clips.remove(self.index)
        s = context.scene.pbvr
        s.clip_objects_index = max(0, min(s.clip_objects_index, len(clips) - 1))
        return {"FINISHED"}


CLASSES = (PBVR_OT_clip_add, PBVR_OT_clip_remove)
