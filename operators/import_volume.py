"""PBVR > Import Volume: read mesh files and create the volume objects; drag and drop onto the 3D
view or the Outliner (a file handler) imports the same way."""
import os

import bpy
from bpy.props import BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ImportHelper, poll_file_object_drop

from ..addon.render import rendering
from ..addon.scene import file_preview, volumes
from ..addon.core import colormaps
from ..addon.core import mesh as mesh_mod
from ..addon.ui.properties import COMPONENT_ITEMS, map_items
from .common import reports_errors


# The files the reader takes (VTK's readers, and meshio's for Gmsh and Abaqus).
EXTENSIONS = (".vtu", ".vtk", ".pvtu", ".vtm", ".pvd", ".ex2", ".exo", ".e", ".cgns", ".case", ".msh", ".inp")


class PBVR_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import an unstructured volume mesh (VTU, VTK, ...) as a PBVR volume"""

    bl_idname = "pbvr.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: StringProperty(default=";".join("*" + e for e in EXTENSIONS), options={"HIDDEN"})
    directory: StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    field: StringProperty(name="Field", description="Scalar field (empty: the first array in the file)",
                          search=lambda self, context, text: [n for n in file_preview.field_names(self.filepath)
                                                              if text.lower() in n.lower()])
    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="magnitude")
    block: StringProperty(name="Block", default="",
                          description="Block of a multi-block file ('/'-separated names); empty: the volume blocks",
                          search=lambda self, context, text: [b for b in file_preview.block_names(self.filepath)
                                                              if text.lower() in b.lower()])
    colormap: EnumProperty(name="Color Map", items=map_items, default=colormaps.LEGACY_NUMBERS["viridis"],
                           description="Color map, any of matplotlib's")
    opacity: FloatProperty(name="Max Opacity", default=0.1, min=0.0, max=1.0,
                           description="The opacity ramp rises linearly from 0 to this over the range")
    unit_length: FloatProperty(name="Unit Length", default=0.0, min=0.0,
                               description="Opacity unit length; 0 = about one cell")
    nan_policy: EnumProperty(name="Non-finite Values", default="error", items=[
        ("error", "Error", "Refuse a field with NaN or inf values"),
        ("skip", "Skip Cells", "Leave out the cells touching non-finite values"),
    ])
    relative_path: BoolProperty(name="Relative Path", default=True,
                                description="Store the file's path relative to the .blend file (where it is saved)")
    as_series: BoolProperty(name="Numbered Files as One Series", default=True,
                            description="Several files that differ only in a number (name_0.vtu, name_1.vtu, ...) "
                                        "become one volume whose time steps they are")
    set_frame_range: BoolProperty(name="Set Frame Range", default=True,
                                  description="Set the scene's frame range to show every time step of a series")
    frames_per_step: IntProperty(name="Frames per Step", default=1, min=1, soft_max=100,
                                 description="Scene frames each time step of a series is shown for")
    recenter: BoolProperty(name="Recenter", default=False,
                           description="Place the volume at the world origin instead of at its own coordinates "
                                       "(for meshes far from the origin)")
    standard_view: BoolProperty(name="Standard View Transform", default=True,
                                description="Set the scene's view transform to Standard, so that colors show as "
                                            "the color map defines them (AgX and Filmic change them)")

    _job = None
    _timer = None
    _pending: list = []

    def invoke(self, context, event):
        return self.invoke_popup(context)  # dropped files: a dialog with the options; else the file browser

    def draw(self, context):
        """The chosen file's summary (read on a worker thread: "Reading" until it is there), then
        the options."""
        layout = self.layout
        paths = self.paths()
        box = layout.box()
        if len(paths) != 1:
            box.label(text=f"{len(paths)} files: one volume each" if paths else "Choose a mesh file", icon="FILE")
        else:
            draw_file_summary(box, paths[0])
        for name in ("field", "component", "block", "colormap", "opacity", "unit_length", "nan_policy", "recenter",
                     "relative_path", "as_series", "set_frame_range", "frames_per_step", "standard_view"):
            layout.prop(self, name)

    def paths(self) -> list[str]:
        """The files to import: the browser's or the drop's selection, else ``filepath``;
        numbered files that form one series become that series' ``name_#`` path."""
        names = [f.name for f in self.files if f.name]
        paths = [os.path.join(self.directory, n) for n in names] if names and self.directory else [self.filepath]
        paths = [p for p in paths if p]
        series = mesh_mod.series_pattern(paths) if self.as_series else None
        return [series] if series else paths

    @reports_errors
    def execute(self, context):
        paths = self.paths()
        if not paths:
            self.report({"ERROR"}, "no file chosen")
            return {"CANCELLED"}
        # a window's import reads a series' range over every step without blocking the UI (modal)
        interactive = context.window is not None and not bpy.app.background
        objs = [self.import_one(context, p, interactive) for p in paths]
        for o in context.view_layer.objects:
            o.select_set(False)
        for obj in objs:
            obj.select_set(True)
        context.view_layer.objects.active = objs[-1]
        if self.standard_view:
            rendering.set_view_transform(context.scene)
        series = [o for o in objs if self.set_frame_range and volumes.set_frame_range(context.scene, o, self.frames_per_step)]
        text = "; ".join(f"imported {o.name}: {o['pbvr_import_report']}" for o in objs)
        if series:
            text += f" (frames {context.scene.frame_start}-{context.scene.frame_end})"
        self.report({"INFO"}, text)
        self._pending = [o.name for o in objs if interactive and volumes.needs_series_range(o.pbvr_volume)]
        if not self._pending:
            return {"FINISHED"}
        self._job = volumes.SeriesRangeJob(bpy.data.objects[self._pending.pop(0)])
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def import_one(self, context, path, interactive):
        obj = volumes.import_volume(
            path, field=self.field or None, component=self.component,
            colormap=self.colormap, opacity_points=None, unit_length=self.unit_length or None,
            nan_policy=self.nan_policy, block=self.block or None, recenter=self.recenter, relative=self.relative_path,
            series_range_now=not interactive)
        s = obj.pbvr_volume
        s.opacity_points.clear()
        for x, a in ((0.0, 0.0), (1.0, self.opacity)):
            p = s.opacity_points.add()
            p.position, p.alpha = x, a
        return obj

    def modal(self, context, event):
        """While a series' range is read: progress in the status bar; Esc stops the read (the
        volume stays, ranged by the steps read on demand)."""
        if event.type == "ESC":
            self._job.cancel()
            self._finish(context)
            self.report({"WARNING"}, "stopped reading the series' range; the volume is ranged per step until "
                                     "it is read (Render Properties > PBVR renders read it)")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            fraction = self._job.poll()
        except Exception as exc:  # noqa: BLE001 - the read's error, reported
            self._finish(context)
            self.report({"ERROR"}, f"reading the series' range: {exc}")
            return {"CANCELLED"}
        if fraction is None and self._pending:  # the next series volume of a drop of several
            obj = bpy.data.objects.get(self._pending.pop(0))
            self._job, fraction = (volumes.SeriesRangeJob(obj), 0.0) if obj is not None else (self._job, None)
        if fraction is not None:
            context.window_manager.progress_update(int(1000 * fraction))
            context.workspace.status_text_set(f"PBVR: reading the series' range ({100 * fraction:.0f}%, Esc stops)")
            return {"PASS_THROUGH"}
        self._finish(context)
        return {"FINISHED"}

    def _finish(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)


def draw_file_summary(layout, path: str) -> None:
    """Cells, steps, blocks and each field's range (its first scalar: the value or magnitude)."""
    summary = file_preview.info(path)
    if summary is None:
        layout.label(text="Reading the file...", icon="TIME")
        return
    if "error" in summary:
        layout.label(text=summary["error"], icon="ERROR")
        return
    layout.label(text=f"{summary['cells']:,} cells, {summary['time_steps']} time "
                      f"step{'s' if summary['time_steps'] > 1 else ''}", icon="MESH_DATA")
    col = layout.column(align=True)

    def rng(r):
        return "no finite value" if r is None else f"{r[0]:.4g} .. {r[1]:.4g}"

    for f in summary["fields"]:
        scalars = list(f["ranges"].items())
        comp, r = scalars[0]
        what = f"{f['components']} comp., {comp}" if f["components"] > 1 else f["association"]
        col.label(text=f"{f['name']} ({what}): {rng(r)}")
        for comp, r in scalars[1:]:  # each component and tensor scalar the Component menu offers
            col.label(text=f"      {comp}: {rng(r)}")
    if summary["blocks"]:
        col = layout.column(align=True)
        col.label(text="Blocks:")
        for b in summary["blocks"]:
            col.label(text=f"  {b}")


class PBVR_FH_volume(bpy.types.FileHandler):
    """Drag and drop of mesh files onto the 3D view or the Outliner: PBVR > Import Volume."""

    bl_idname = "PBVR_FH_volume"
    bl_label = "PBVR Volume Mesh"
    bl_import_operator = "pbvr.import_volume"
    bl_file_extensions = ";".join(EXTENSIONS)

    @classmethod
    def poll_drop(cls, context):
        return poll_file_object_drop(context)


def menu_func(self, context):
    self.layout.operator(PBVR_OT_import_volume.bl_idname, text="Volume Mesh for PBVR (.vtu, .vtk, ...)")


CLASSES = (PBVR_OT_import_volume, PBVR_FH_volume)
