"""PBVR > Surfaces and Lines: the operators that make the boundary surface, isosurfaces,
streamlines and hyperstreamlines of the active volume. What they make, and how, is
:mod:`addon.scene.surfaces` (also the command line's and scripts' way in)."""
from __future__ import annotations

import bpy
from bpy.props import (EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       StringProperty)

from ..addon.ui.properties import COMPONENT_ITEMS
from ..addon.scene.surfaces import (SEED_TYPES, boundary_surface_object, hyperstreamlines_object,
                                    isosurface_object, seed_points, streamlines_object)
from .common import ProgressBar, VolumeOperator


# -- operators ----------------------------------------------------------------------------------
def _select_only(context, obj):
    """``obj`` selected alone and active; returned."""
    for o in context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


def _triangles_report(context, obj, at: str = "") -> str:
    _select_only(context, obj)
    return f"{obj.name}: {len(obj.data.polygons):,} triangles{at}"


def _lines_report(context, obj) -> str:
    _select_only(context, obj)
    return f"{obj.name}: {len(obj.data.splines):,} lines from {obj['pbvr_seed_count']:,} seeds"


class _ColorProps:
    color_field: StringProperty(name="Colour By", default="",
                                description="Field the transfer-function colour is taken from "
                                            "(empty: the volume's field)")
    color_component: EnumProperty(name="Colour Component", items=COMPONENT_ITEMS, default="magnitude")
    opacity: FloatProperty(name="Opacity", default=1.0, min=0.0, max=1.0,
                           description="Opacity in the PBVR render (stochastic transparency)")


class _LineProps(_ColorProps):
    seed_type: EnumProperty(name="Seeds", items=SEED_TYPES, default="LINE")
    seed_count: IntProperty(name="Seed Count", default=100, min=1, soft_max=10000,
                            description="Number of seeds (a plane uses round(√n)² of them)")
    seed_center: FloatVectorProperty(name="Seed Centre", size=3, default=(0.0, 0.0, 0.0), subtype="XYZ",
                                     description="Centre of the seed source in the volume's local coordinates")
    seed_direction: FloatVectorProperty(name="Seed Direction", size=3, default=(1.0, 0.0, 0.0),
                                        subtype="XYZ", description="Direction of the line, normal of the plane")
    seed_size: FloatProperty(name="Seed Size", default=0.0, min=0.0,
                             description="Line length, plane edge or sphere diameter; 0 = from the mesh size")
    seed_object: StringProperty(name="Seed Object", default="",
                                description="Object whose vertices are the seeds (seed type Object)")
    seed: IntProperty(name="Random Seed", default=0, min=0)
    direction: EnumProperty(name="Direction", default="both", items=[
        ("both", "Both", "Integrate forward and backward from each seed"),
        ("forward", "Forward", "Along the field"),
        ("backward", "Backward", "Against the field"),
    ])
    max_length: FloatProperty(name="Max Length", default=0.0, min=0.0,
                              description="Longest line per direction, mesh units; 0 = four box diagonals")
    max_steps: IntProperty(name="Max Steps", default=2000, min=1)
    tube_radius: FloatProperty(name="Tube Radius", default=0.0, min=0.0,
                               description="Bevel depth of the curve (a tube in Blender's renderers); 0 = lines")
    line_width: FloatProperty(name="Line Width", default=2.0, min=0.1, soft_max=20.0,
                              description="Width of the lines in the PBVR render, pixels")

    def seeds(self, volume):
        return seed_points(volume, self.seed_type, self.seed_count, self.seed_center, self.seed_direction,
                           self.seed_size, self.seed_object, self.seed)


class PBVR_OT_boundary_surface(VolumeOperator, bpy.types.Operator, _ColorProps):
    """Make the boundary surface of the active PBVR volume (a mesh object, child of the volume)"""

    bl_idname = "pbvr.boundary_surface"
    bl_label = "Boundary Surface"

    def run(self, context, volume):
        return _triangles_report(context, boundary_surface_object(volume, self.color_field, self.color_component,
                                                                  self.opacity))


class PBVR_OT_isosurface(VolumeOperator, bpy.types.Operator, _ColorProps):
    """Make isosurfaces of a field of the active PBVR volume (a mesh object, child of the volume)"""

    bl_idname = "pbvr.isosurface"
    bl_label = "Isosurface"

    values: StringProperty(name="Values", default="",
                           description="Iso values, comma separated (empty: the middle of the field's range)")
    field: StringProperty(name="Field", default="", description="Field to contour (empty: the volume's field)")
    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="magnitude")

    def run(self, context, volume):
        obj = isosurface_object(volume, self.values, self.field, self.component, self.color_field,
                                self.color_component, self.opacity)
        return _triangles_report(context, obj, f" at {', '.join(f'{v:g}' for v in obj['pbvr_values'])}")


class PBVR_OT_streamlines(VolumeOperator, bpy.types.Operator, _LineProps):
    """Trace streamlines of a vector field of the active PBVR volume (a curve object, child of the volume)"""

    bl_idname = "pbvr.streamlines"
    bl_label = "Streamlines"

    vector_field: StringProperty(name="Vector Field", default="",
                                 description="3-component field (empty: the first one in the file)")
    integrator: EnumProperty(name="Integrator", default="RK45", items=[
        ("RK45", "Runge-Kutta 4-5", "Adaptive step (error-controlled)"),
        ("RK4", "Runge-Kutta 4", "Fixed step (the initial step)"),
        ("RK2", "Runge-Kutta 2", "Fixed step, second order"),
    ])
    initial_step: FloatProperty(name="Initial Step", default=0.2, min=1e-6, description="In cell lengths")
    min_step: FloatProperty(name="Min Step", default=0.01, min=1e-6, description="In cell lengths")
    max_step: FloatProperty(name="Max Step", default=0.5, min=1e-6, description="In cell lengths")
    terminal_speed: FloatProperty(name="Terminal Speed", default=1e-12, min=0.0,
                                  description="A line stops where the speed falls below this")
    locator: EnumProperty(name="Cell Search", default="cell", items=[
        ("cell", "Cell Locator", "A static cell locator: robust on concave meshes"),
        ("point", "Point Walk", "Jump and walk from the nearest point (ParaView's default)"),
    ])

    def run(self, context, volume):
        with ProgressBar(context) as bar:
            bar(0.0)
            obj = streamlines_object(
                volume, self.vector_field, self.seeds(volume), integrator=self.integrator,
                direction=self.direction, initial_step=self.initial_step, min_step=self.min_step,
                max_step=max(self.max_step, self.initial_step), max_length=self.max_length,
                max_steps=self.max_steps, terminal_speed=self.terminal_speed, locator=self.locator,
                color_field=self.color_field,
                color_component=self.color_component, tube_radius=self.tube_radius,
                line_width=self.line_width, opacity=self.opacity)
            bar(1.0)
        return _lines_report(context, obj)


class PBVR_OT_hyperstreamlines(VolumeOperator, bpy.types.Operator, _LineProps):
    """Trace lines along an eigenvector of a tensor field of the active PBVR volume (a curve object)"""

    bl_idname = "pbvr.hyperstreamlines"
    bl_label = "Hyperstreamlines"

    tensor_field: StringProperty(name="Tensor Field", default="",
                                 description="Symmetric tensor: 6 components xx yy zz xy yz xz, or 9 "
                                             "(empty: the first one in the file)")
    eigen: EnumProperty(name="Eigenvector", default="major", items=[
        ("major", "Major", "Eigenvector of the largest eigenvalue"),
        ("medium", "Medium", "Eigenvector of the middle eigenvalue"),
        ("minor", "Minor", "Eigenvector of the smallest eigenvalue"),
    ])
    step_length: FloatProperty(name="Step", default=0.2, min=1e-4, description="RK4 step, in median cell lengths")
    degenerate_tolerance: FloatProperty(name="Degenerate Tolerance", default=1e-3, min=0.0, max=1.0,
                                        description="Stop where the eigenvalue gap is below this times max |λ|")

    def run(self, context, volume):
        with ProgressBar(context) as bar:
            obj = hyperstreamlines_object(
                volume, self.tensor_field, self.seeds(volume), self.eigen, direction=self.direction,
                step_length=self.step_length, max_length=self.max_length, max_steps=self.max_steps,
                degenerate_tolerance=self.degenerate_tolerance, color_field=self.color_field,
                color_component=self.color_component, tube_radius=self.tube_radius,
                line_width=self.line_width, opacity=self.opacity, progress=bar)
        return _lines_report(context, obj)


CLASSES = (PBVR_OT_boundary_surface, PBVR_OT_isosurface, PBVR_OT_streamlines, PBVR_OT_hyperstreamlines)
