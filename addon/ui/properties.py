"""Settings saved in the .blend: per volume object (``Object.pbvr_volume``) and per scene
(``Scene.pbvr``). Names follow PBVR.md (repetition_level, subpixel_level, particle_radius,
unit_length); every one can be keyframed or driven like any Blender property."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..core import colormaps, settings
from ..scene import compat

_MAP_ITEMS: list = []  # Blender needs a dynamic enum's strings kept alive: built once, kept here


def map_items(self=None, context=None) -> list:
    """Every colour map (matplotlib's, read when a menu first needs them), numbered stably."""
    if not _MAP_ITEMS:
        for n in colormaps.names():
            what = f"matplotlib's {colormaps.ALIASES[n]}" if n in colormaps.ALIASES else f"matplotlib's {n}"
            _MAP_ITEMS.append((n, n, f"The {what} colour map", "NONE", colormaps.enum_number(n)))
    return _MAP_ITEMS


_COLORMAP_ITEMS: list = []


def colormap_items(self=None, context=None) -> list:
    """:func:`map_items` and Custom (colour knots from a preset or a script)."""
    if not _COLORMAP_ITEMS:
        _COLORMAP_ITEMS.extend(map_items())
        _COLORMAP_ITEMS.append(("CUSTOM", "Custom", "Colour knots loaded from a ParaView preset (scene-linear)",
                                "NONE", colormaps.LEGACY_NUMBERS["CUSTOM"]))
    return _COLORMAP_ITEMS


COMPONENT_ITEMS = [("magnitude", "Magnitude", "Euclidean norm of a vector, Frobenius norm of a tensor")] + [
    (str(i), str(i), f"Component {i}") for i in range(9)
] + [
    ("von_mises", "von Mises", "von Mises equivalent stress of a symmetric tensor"),
    ("eigen_max", "Max Eigenvalue", "Largest eigenvalue of a symmetric tensor"),
    ("eigen_mid", "Mid Eigenvalue", "Middle eigenvalue of a symmetric tensor"),
    ("eigen_min", "Min Eigenvalue", "Smallest eigenvalue of a symmetric tensor"),
]


def _field_search(self, context, edit_text):
    from ..scene import volumes

    info = volumes.read_file_info(self)  # cached with the panel's: a broken file is read once
    return [n for n in info.fields if edit_text.lower() in n.lower()]


def _curve_field_search(self, context, edit_text):  # an opacity curve's field: its volume's fields
    return _field_search(self.id_data.pbvr_volume, context, edit_text)


def _denoise_changed(self, context):  # the compositor's Denoise node on or off (addon/render/denoise.py)
    from ..render import denoise

    denoise.on_denoise_changed(self, context)


def _opacity_changed(self, context):  # the numeric points rewrite the graphical curve (addon/scene/tf_nodes.py)
    from ..scene import tf_nodes

    tf_nodes.on_opacity_changed(self, context)


def _colors_changed(self, context):  # a colour map or preset loads into the graphical ramp
    from ..scene import tf_nodes

    tf_nodes.on_colors_changed(self, context)


class PBVROpacityPoint(bpy.types.PropertyGroup):
    position: FloatProperty(name="Position", description="Place in the scalar range, 0 = min, 1 = max",
                            default=0.0, min=0.0, max=1.0, subtype="FACTOR", update=_opacity_changed)
    alpha: FloatProperty(name="Opacity", description="Opacity of a slab of one unit length",
                         default=0.0, min=0.0, max=1.0, subtype="FACTOR", update=_opacity_changed)


class PBVROpacityCurve(bpy.types.PropertyGroup):
    """One curve of the opacity expression: its name in the expression, the field it reads, and a
    curve widget (a node of the volume's transfer-function node group) over that field's range."""

    name: StringProperty(name="Name", default="a", description="The curve's name in the opacity expression")
    field: StringProperty(name="Field", default="", search=_curve_field_search, description="The field the curve reads")
    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="magnitude",
                            description="Component of the field")
    node: StringProperty(name="Curve Node", default="", options={"HIDDEN"},
                         description="The curve's node in the transfer-function node group")


class PBVRVolumeSettings(bpy.types.PropertyGroup):
    enabled: BoolProperty(name="PBVR Volume", description="This object stands for a PBVR volume",
                          default=False)
    filepath: StringProperty(name="Mesh File", subtype="FILE_PATH", options=compat.BLEND_RELATIVE_PATH,
                             description="Unstructured volume mesh (.vtu, .vtk, ...) read with pyvista")
    field: StringProperty(name="Field", description="Scalar field to render", search=_field_search)
    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="magnitude",
                            description="Component of a vector or tensor field, or its magnitude")
    use_auto_range: BoolProperty(name="Auto Range", default=True,
                                 description="Use the field's data range for the transfer function")
    range_min: FloatProperty(name="Min", default=0.0, description="Scalar mapped to the start of the TF")
    range_max: FloatProperty(name="Max", default=1.0, description="Scalar mapped to the end of the TF")
    range_mode: EnumProperty(name="Range over Time", default="SERIES", items=[
        ("SERIES", "Whole Series", "Auto range over every time step, computed once and stored: colours hold still"),
        ("STEP", "Per Step", "Auto range of the time step shown: colours re-range at every step"),
    ], description="For a time series with Auto Range: one range for all steps, or each step's own")
    series_range: bpy.props.FloatVectorProperty(name="Series Range", size=2, default=(0.0, 1.0),
                                                description="Field range over every time step (computed once)")
    series_range_key: StringProperty(name="Series Range Key", default="",
                                     description="File, field and component the series range was computed for")
    colormap: EnumProperty(name="Colour Map", items=colormap_items, default=colormaps.LEGACY_NUMBERS["viridis"],
                           update=_colors_changed,
                           description="Colour map, any of matplotlib's (choosing one loads it into the colour ramp)")
    custom_colors: StringProperty(name="Custom Colours", default="", update=_colors_changed,
                                  description="JSON [x, r, g, b, ...] on [0, 1], scene-linear colours (a loaded "
                                              "preset's, converted from its display values)")
    opacity_points: CollectionProperty(type=PBVROpacityPoint, name="Opacity Curve")
    tf_tree: PointerProperty(name="Transfer Function Nodes", type=bpy.types.NodeTree,
                             description="Hidden node group with the colour ramp and the opacity curve "
                                         "(addon/scene/tf_nodes.py); none in files saved before it existed")
    histogram_log: BoolProperty(name="Log Histogram", default=False,
                                description="Histogram bar heights as log10(1 + count)")
    particle_radius: FloatProperty(name="Particle Radius", default=0.0, min=0.0, precision=6, subtype="DISTANCE",
                                   description="This volume's particle radius r in its local units; 0 = the "
                                               "scene's Particle Radius (or automatic). Overlapping volumes "
                                               "with different radii fuse exactly")
    opacity_field: StringProperty(name="Opacity Field", default="", search=_field_search,
                                  description="Field the opacity curve reads (ParaView's separate opacity "
                                              "array); empty: the colour field. The curve spans its data range")
    opacity_component: EnumProperty(name="Opacity Component", items=COMPONENT_ITEMS, default="magnitude",
                                    description="Component of the opacity field")
    opacity_expression: StringProperty(name="Opacity Expression", default="",
                                       description="Multivariate opacity over the named curves below, e.g. a*b "
                                                   "or 0.5*a + 0.5*b (+ - * / **, min, max; non-decreasing in "
                                                   "each curve); replaces the opacity field")
    opacity_curves: StringProperty(name="Opacity Curves", default="",
                                   description="The expression's curves as text, ';'-separated: "
                                               "a=FIELD:s0,a0,s1,a1,... (data units; FIELD[COMPONENT]); a curve "
                                               "of the list below takes the place of one of its name")
    opacity_curve_list: CollectionProperty(type=PBVROpacityCurve, name="Opacity Curves",
                                           description="The expression's curves, each with a curve widget")
    opacity_curve_index: IntProperty(name="Active Opacity Curve", default=0, min=0,
                                     description="The curve shown in the widget")
    unit_length: FloatProperty(name="Unit Length", default=1.0, min=1e-30, soft_min=1e-6,
                               precision=5, subtype="DISTANCE",
                               description="Thickness (world units) of the slab the opacity is given for")
    center: bpy.props.FloatVectorProperty(name="Centre", size=3, default=(0.0, 0.0, 0.0),
                                          description="Mesh centre the object's local coordinates start from")
    offset: bpy.props.FloatVectorProperty(name="Offset", size=3, default=(0.0, 0.0, 0.0),
                                          description="World offset removed on import (recentred imports)")
    nan_policy: EnumProperty(name="Non-finite Values", default="error", items=[
        ("error", "Error", "A field with NaN or inf values is an error naming the field and the count"),
        ("skip", "Skip Cells", "Leave out the cells touching non-finite values (they are counted)"),
    ])
    block: StringProperty(name="Block", default="",
                          description="Block of a multi-block file ('/'-separated names); empty: the volume blocks")
    time_mapping: EnumProperty(name="Time Steps", default="HOLD", items=[
        ("FIXED", "Fixed", "Always the time step given below"),
        ("HOLD", "Hold", "Each frame shows the latest time step at or before its time"),
        ("NEAREST", "Nearest", "Each frame shows the time step nearest to its time"),
    ], description="How scene frames map to the file's time steps")
    time_step: IntProperty(name="Step", default=0, min=0, description="Time step shown with Fixed mapping")
    frame_offset: IntProperty(name="First Frame", default=1,
                              description="Scene frame that shows the first time step")
    time_per_frame: FloatProperty(name="Time per Frame", default=0.0, min=0.0, precision=6,
                                  description="Data time per scene frame; 0 = one time step per frame")
    keep_steps: IntProperty(name="Steps in Memory", default=2, min=1,
                            description="Most time steps of this file kept in memory (loaded lazily)")
    center_exact: StringProperty(name="Centre (exact)", default="",
                                 description="float64 centre of the local coordinates, as JSON")
    particles: PointerProperty(name="Particles", type=bpy.types.Object,
                               description="Point cloud holding the generated particles")
    particles_key: StringProperty(name="Particle Key", default="",
                                  description="Settings the point cloud's particles were made with")


class PBVRClipObject(bpy.types.PropertyGroup):
    """One clip plane or box of the scene (addon/scene/clip_objects.py)."""
    object: PointerProperty(name="Clip Object", type=bpy.types.Object,
                            description="Empty: the plane through its origin with normal its local +Z (a box with "
                                        "Cube display); mesh: its bounding box")
    kind: EnumProperty(name="Kind", default="AUTO", items=[
        ("AUTO", "Auto", "Empty: a plane, or a box with Cube display; mesh: its bounding box"),
        ("PLANE", "Plane", "The plane through the object's origin, keeping the side its local +Z points to"),
        ("BOX", "Box", "The object's local box (Empty: ±display size; mesh: its bounding box): keep the inside"),
    ])
    enabled: BoolProperty(name="Enabled", default=True, description="Clip the volumes with this object")


_UPDATES = {"denoise": _denoise_changed}  # the settings whose change does more than store the value


def blender_property(st: settings.Setting):
    """The Blender property of a render setting of the table (core/settings.py)."""
    kw = {"name": st.label, "description": st.help, "default": st.default}
    for k in ("min", "max", "soft_min", "soft_max", "precision", "subtype", "unit"):
        if getattr(st, k) is not None:
            kw[k] = getattr(st, k)
    if st.name in _UPDATES:
        kw["update"] = _UPDATES[st.name]
    if st.kind == "enum":
        kw["items"] = [tuple(i) for i in st.items]
        if not st.help:
            del kw["description"]
    return {"int": IntProperty, "float": FloatProperty, "bool": BoolProperty, "enum": EnumProperty}[st.kind](**kw)


class PBVRRenderSettings(bpy.types.PropertyGroup):
    """The scene's render settings (``Scene.pbvr``): every one of core/settings.py's table, and the
    clip objects."""
    # as text, evaluated by Blender when the class registers (what ``from __future__ import
    # annotations`` makes of the other classes' annotations): Blender 4.2's bpy module crashes at
    # exit when a registered class still holds a property with an update function
    __annotations__ = {st.name: f"blender_property(settings.BY_NAME[{st.name!r}])" for st in settings.RENDER}
    clip_objects: CollectionProperty(type=PBVRClipObject, name="Clip Objects",
                                     description="Planes and boxes that cut every PBVR volume exactly")
    clip_objects_index: IntProperty(name="Active Clip Object", default=0, min=0,
                                    description="The clip object selected in the Clipping list")


CLASSES = (PBVROpacityPoint, PBVROpacityCurve, PBVRVolumeSettings, PBVRClipObject, PBVRRenderSettings)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.pbvr_volume = PointerProperty(type=PBVRVolumeSettings)
    bpy.types.Scene.pbvr = PointerProperty(type=PBVRRenderSettings)


def unregister():
    del bpy.types.Scene.pbvr
    del bpy.types.Object.pbvr_volume
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
