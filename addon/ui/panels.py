"""UI: render settings (Properties > Render, with the Clipping sub-panel), volume settings
(Properties > Object) and a PBVR tab in the 3D view's sidebar (with PBVR in Cycles).

``draw()`` reads no file: what a panel shows about a volume's file (its time steps, or why it
cannot be read) comes from the render state's cache (``volumes.file_info``); when it is missing,
drawing schedules the read on a timer, which runs after the redraw and redraws again. A failed
read is kept too, so a broken file is not read at every redraw."""
import functools

import bpy

from ..core import settings
from ..render import rendering
from ..scene import tf_nodes, volumes
from . import quality_presets
from .panel_base import RenderPropertiesPanel, SidebarPanel

_PENDING: dict = {}  # volume object name -> its scheduled read (a bpy.app.timers function)


def _read_later(name):
    """Timer: read the file of volume ``name`` into the cache (outside draw()), then redraw."""
    _PENDING.pop(name, None)
    obj = bpy.data.objects.get(name)
    if obj is not None and volumes.is_volume(obj):
        volumes.read_file_info(obj.pbvr_volume)
        for window in getattr(bpy.context.window_manager, "windows", ()):
            for area in window.screen.areas:
                area.tag_redraw()
    return None  # once


def volume_file_info(obj):
    """The cached FileInfo of a volume's file for drawing (None: not read yet; its read is then
    scheduled on a timer, once per volume)."""
    info = volumes.file_info(obj.pbvr_volume)
    if info is None and obj.name not in _PENDING:
        fn = _PENDING[obj.name] = functools.partial(_read_later, obj.name)
        bpy.app.timers.register(fn, first_interval=0.0)
    return info


class PBVR_PT_render(RenderPropertiesPanel, bpy.types.Panel):
    bl_label = "PBVR"

    def draw_header_preset(self, context):
        quality_presets.PBVR_PT_quality_presets.draw_panel_header(self.layout)

    def draw(self, context):
        s = context.scene.pbvr
        warning = rendering.view_warning(context.scene)
        if warning:
            self.layout.label(text=warning, icon="ERROR")
        draw_settings(self.layout, s, "basics")


def draw_settings(layout, s, group: str) -> None:
    """The rows of one group of the settings table (core/settings.py), in its order: a row greyed
    out or hidden while the setting it needs is off (``needs``); the header checkbox is not a row."""
    col = layout.column(align=True)
    col.use_property_split = True
    for st in settings.RENDER:
        if st.group != group or st.panel in (None, "header") or (st.panel == "shown" and not settings.needs_met(st, s)):
            continue
        row = col
        if st.panel == "enabled":
            row = col.column()
            row.enabled = settings.needs_met(st, s)
        row.prop(s, st.name)
        if st.name == "subpixel_level":
            col.label(text=f"Samples per pixel M = Lr·Ls² = {s.repetition_level * s.subpixel_level ** 2}")


class SettingsSubPanel(RenderPropertiesPanel):
    """A closed sub-panel of Render Properties > PBVR with one group of the settings table; a
    setting of the group with ``panel="header"`` is its header's checkbox."""

    bl_parent_id = "PBVR_PT_render"
    bl_options = {"DEFAULT_CLOSED"}
    group = ""

    def draw_header(self, context):
        head = next((st for st in settings.RENDER if st.group == self.group and st.panel == "header"), None)
        if head is not None:
            self.layout.prop(context.scene.pbvr, head.name, text="")

    def draw(self, context):
        draw_settings(self.layout, context.scene.pbvr, self.group)


SETTINGS_SUBPANELS = tuple(
    type(f"PBVR_PT_render_{group}", (SettingsSubPanel, bpy.types.Panel), {"bl_label": label, "group": group})
    for group, label in settings.GROUPS[1:])


class PBVR_UL_opacity_curves(bpy.types.UIList):
    """The opacity expression's curves: the name the expression uses, the field and component."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "name", text="", emboss=False)
        row.prop(item, "field", text="")
        row.prop(item, "component", text="")


def draw_opacity_curves(layout, obj) -> None:
    """The list of the expression's curves with + and -, and the active one's curve widget (x over
    its field's data range, opacity up)."""
    s = obj.pbvr_volume
    row = layout.row()
    row.template_list("PBVR_UL_opacity_curves", "", s, "opacity_curve_list", s, "opacity_curve_index", rows=2)
    col = row.column(align=True)
    col.operator("pbvr.opacity_curve_add", icon="ADD", text="")
    col.operator("pbvr.opacity_curve_remove", icon="REMOVE", text="")
    if 0 <= s.opacity_curve_index < len(s.opacity_curve_list):
        node = tf_nodes.curve_node(s, s.opacity_curve_list[s.opacity_curve_index])
        if node is not None:
            layout.template_curve_mapping(node, "mapping")


def draw_volume_settings(layout, obj):
    s = obj.pbvr_volume
    col = layout.column()
    col.use_property_split = True
    col.prop(s, "filepath")
    col.prop(s, "field")
    col.prop(s, "component")
    sub = col.column()
    sub.enabled = not s.opacity_expression
    sub.prop(s, "opacity_field")
    if s.opacity_field:
        sub.prop(s, "opacity_component")
    col.prop(s, "opacity_expression")
    if s.opacity_expression:
        draw_opacity_curves(layout, obj)
        if s.opacity_curves:  # curves typed as text (scripts, older files)
            col = layout.column()
            col.use_property_split = True
            col.prop(s, "opacity_curves")
        col = layout.column()
        col.use_property_split = True
    col.prop(s, "unit_length")
    col.prop(s, "particle_radius")
    col.prop(s, "nan_policy")
    col.prop(s, "block")
    info = volume_file_info(obj)  # from the cache: draw() reads no file
    if info is None:
        col.label(text="Reading the mesh file...", icon="TIME")
    elif info.error:
        col.label(text=info.error.splitlines()[0], icon="ERROR")
    n_steps = info.n_steps if info is not None else 0
    if n_steps > 1:
        tbox = layout.box()
        tbox.label(text=f"Time series: {n_steps} steps")
        tbox.prop(s, "time_mapping")
        if s.time_mapping == "FIXED":
            tbox.prop(s, "time_step")
        else:
            tbox.prop(s, "frame_offset")
            tbox.prop(s, "time_per_frame")
        tbox.prop(s, "keep_steps")
        tbox.prop(s, "range_mode")
        if s.range_mode == "SERIES" and s.series_range_key:
            tbox.label(text=f"Range over all steps: {s.series_range[0]:.6g} .. {s.series_range[1]:.6g}")
    box = layout.box()
    box.label(text="Transfer Function")
    box.prop(s, "colormap")
    row = box.row(align=True)
    row.prop(s, "use_auto_range")
    sub = row.row(align=True)
    sub.enabled = not s.use_auto_range
    sub.prop(s, "range_min")
    sub.prop(s, "range_max")
    draw_graphical_tf(box, obj)
    r = box.row(align=True)
    r.operator("pbvr.load_preset", icon="IMPORT")
    r.operator("pbvr.save_preset", icon="EXPORT")
    layout.operator("pbvr.generate_particles", icon="PARTICLES")
    geo = layout.box()
    geo.label(text="Surfaces and Lines")
    row = geo.row(align=True)
    row.operator("pbvr.boundary_surface", icon="MESH_CUBE", text="Boundary")
    row.operator("pbvr.isosurface", icon="SURFACE_DATA", text="Isosurface")
    row = geo.row(align=True)
    row.operator("pbvr.streamlines", icon="FORCE_WIND", text="Streamlines")
    row.operator("pbvr.hyperstreamlines", icon="OUTLINER_DATA_CURVES", text="Hyperstreamlines")
    if s.particles is not None:
        layout.label(text=f"Particles: {s.particles.name}")


def draw_graphical_tf(box, obj):
    """The colour ramp, the histogram and the opacity curve of the volume's node group
    (addon/scene/tf_nodes.py); the numeric points for a volume that has none yet."""
    s = obj.pbvr_volume
    tree = tf_nodes.tree_of(s)
    if tree is None:
        box.operator("pbvr.tf_graph_create", icon="NODETREE")
        box.label(text="Opacity curve (position in range, opacity per unit length):")
        for p in s.opacity_points:
            r = box.row(align=True)
            r.prop(p, "position", text="")
            r.prop(p, "alpha", text="")
        r = box.row(align=True)
        r.operator("pbvr.opacity_point_add", icon="ADD", text="")
        r.operator("pbvr.opacity_point_remove", icon="REMOVE", text="")
        return
    box.label(text="Colour (x: min to max of the range)")
    box.template_color_ramp(tree.nodes[tf_nodes.COLOR_NODE], "color_ramp", expand=True)
    box.label(text="Opacity per unit length (x: min to max)")
    icon = tf_nodes.histogram_icon(obj)  # computed by the operator: draw() reads no files
    if icon is not None:
        box.template_icon(icon_value=icon, scale=5.0)
    r = box.row(align=True)
    r.operator("pbvr.histogram", icon="SEQ_HISTOGRAM")
    r.prop(s, "histogram_log", text="Log")
    box.template_curve_mapping(tree.nodes[tf_nodes.OPACITY_NODE], "mapping")
    box.operator("pbvr.keyframe_opacity_curve", icon="KEY_HLT")


class PBVR_PT_volume(bpy.types.Panel):
    bl_label = "PBVR Volume"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return volumes.is_volume(context.object)

    def draw(self, context):
        draw_volume_settings(self.layout, context.object)


class PBVR_PT_sidebar(SidebarPanel, bpy.types.Panel):
    bl_label = "PBVR"

    def draw(self, context):
        layout = self.layout
        layout.operator("pbvr.import_volume", icon="IMPORT")
        obj = context.active_object
        if volumes.is_volume(obj):
            draw_volume_settings(layout, obj)
        layout.separator()
        layout.operator("pbvr.export_exr", icon="IMAGE_DATA")
        if context.engine != "PBVR":
            layout.label(text="Set Render Engine to PBVR to render volumes", icon="INFO")


class PBVR_UL_clip_objects(bpy.types.UIList):
    """The scene's clip objects: on/off, the object and how it clips."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "enabled", text="")
        row.prop(item, "object", text="", emboss=False)
        row.prop(item, "kind", text="")


class PBVR_PT_clipping(RenderPropertiesPanel, bpy.types.Panel):
    bl_label = "Clipping"
    bl_parent_id = "PBVR_PT_render"

    def draw(self, context):
        layout = self.layout
        s = context.scene.pbvr
        row = layout.row()
        row.template_list("PBVR_UL_clip_objects", "", s, "clip_objects", s, "clip_objects_index", rows=3)
        col = row.column(align=True)
        col.operator("pbvr.clip_add", icon="EMPTY_SINGLE_ARROW", text="").kind = "PLANE"
        col.operator("pbvr.clip_add", icon="CUBE", text="").kind = "BOX"
        col.operator("pbvr.clip_add", icon="OBJECT_DATA", text="").kind = "ACTIVE"
        col.separator()
        remove = col.column()
        remove.enabled = 0 <= s.clip_objects_index < len(s.clip_objects)
        remove.operator("pbvr.clip_remove", icon="REMOVE", text="").index = s.clip_objects_index
        if s.clip_objects:
            layout.label(text="The volume is kept inside every enabled plane and box", icon="INFO")


class PBVR_PT_cycles(SidebarPanel, bpy.types.Panel):
    bl_label = "PBVR in Cycles"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.operator("pbvr.setup_cycles", icon="SHADING_RENDERED")
        rep = context.scene.get("pbvr_cycles_report")
        if rep:
            col = layout.column(align=True)
            col.label(text=f"{int(rep['particles']):,} particles, Lr {int(rep['lr'])}")
            col.label(text=f"{int(rep['transparent_bounces'])} transparent bounces, {int(rep['samples'])} samples")


CLASSES = (PBVR_UL_clip_objects, PBVR_UL_opacity_curves, PBVR_PT_render) + SETTINGS_SUBPANELS + (PBVR_PT_clipping, PBVR_PT_volume, PBVR_PT_sidebar,
                                                          PBVR_PT_cycles)
