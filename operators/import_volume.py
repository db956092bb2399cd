"""PBVR > Import Volume: read a mesh file and create the volume object."""
import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..addon.render import rendering
from ..addon.scene import volumes
from ..addon.core import colormaps
from ..addon.ui.properties import COMPONENT_ITEMS, map_items
from .common import reports_errors


class PBVR_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import an unstructured volume mesh (VTU, VTK, ...) as a PBVR volume"""

    bl_idname = "pbvr.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default="*.vtu;*.vtk;*.pvtu;*.vtm;*.pvd;*.ex2;*.exo;*.e;*.cgns;*.case",
                                options={"HIDDEN"})
    field: StringProperty(name="Field", description="Scalar field (empty: the first array in the file)")
    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="magnitude")
    colormap: EnumProperty(name="Colour Map", items=map_items, default=colormaps.LEGACY_NUMBERS["viridis"],
                           description="Colour map, any of matplotlib's")
    opacity: FloatProperty(name="Max Opacity", default=0.1, min=0.0, max=1.0,
                           description="The opacity ramp rises linearly from 0 to this over the range")
    unit_length: FloatProperty(name="Unit Length", default=0.0, min=0.0,
                               description="Opacity unit length; 0 = about one cell")
    nan_policy: EnumProperty(name="Non-finite Values", default="error", items=[
        ("error", "Error", "Refuse a field with NaN or inf values"),
        ("skip", "Skip Cells", "Leave out the cells touching non-finite values"),
    ])
    standard_view: BoolProperty(name="Standard View Transform", default=True,
                                description="Set the scene's view transform to Standard, so that colors show as "
                                            "the color map defines them (AgX and Filmic change them)")

    @reports_errors
    def execute(self, context):
        obj = volumes.import_volume(
            self.filepath, field=self.field or None, component=self.component,
            colormap=self.colormap, opacity_points=None, unit_length=self.unit_length or None,
            nan_policy=self.nan_policy)
        s = obj.pbvr_volume
        s.opacity_points.clear()
        for x, a in ((0.0, 0.0), (1.0, self.opacity)):
            p = s.opacity_points.add()
            p.position, p.alpha = x, a
        if self.standard_view:
            rendering.set_view_transform(context.scene)
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"imported {obj.name}: {obj['pbvr_import_report']}")
        return {"FINISHED"}


def menu_func(self, context):
    self.layout.operator(PBVR_OT_import_volume.bl_idname, text="Volume Mesh for PBVR (.vtu, .vtk)")


CLASSES = (PBVR_OT_import_volume,)
