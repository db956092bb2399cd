"""PBVR > Generate Particles: the volume's particles as a point cloud object."""
import bpy
from bpy.props import BoolProperty

from ..addon.scene import compat, pointcloud, volumes
from .common import NeedsVolume, ProgressBar, reports_errors


class PBVR_OT_generate_particles(NeedsVolume, bpy.types.Operator):
    """Generate the particles of the active PBVR volume (or of all volumes) into point clouds"""

    bl_idname = "pbvr.generate_particles"
    bl_label = "Generate Particles"
    bl_options = {"REGISTER", "UNDO"}

    all_volumes: BoolProperty(name="All Volumes", default=False,
                              description="Generate for every PBVR volume in the scene")

    @reports_errors
    def execute(self, context):
        scene = context.scene
        if self.all_volumes or not volumes.is_volume(context.active_object):
            targets = volumes.volumes(scene, render_only=False)
        else:
            targets = [context.active_object]
        if not targets:
            self.report({"ERROR"}, "no PBVR volume: import one first")
            return {"CANCELLED"}
        total = 0
        with ProgressBar(context) as bar:
            for i, obj in enumerate(targets):
                pc = pointcloud.generate_particles(obj, scene, progress=lambda f, i=i: bar((i + f) / len(targets)))
                total += compat.point_count(pc.data)
        self.report({"INFO"}, f"{total:,} particles in {len(targets)} point cloud(s)")
        return {"FINISHED"}


CLASSES = (PBVR_OT_generate_particles,)
