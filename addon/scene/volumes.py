"""Volume settings (``obj.pbvr_volume``) and the core objects they stand for: the mesh at a frame,
its field, centre and ranges, the transfer function (as evaluated in the render's depsgraph), and
importing a file as a volume object. Also which object is the active volume (one rule for every
operator: the volume itself, or the volume a PBVR surface or line set belongs to).
"""
from __future__ import annotations

import json
import os
import threading

import bpy
import numpy as np

from . import tf_nodes
from ..core import mesh as mesh_mod
from ..core import colormaps
from ..core import opacity as opacity_mod
from ..core import series
from ..core import tf_graph
from ..core.errors import PBVRError, about
from ..core.transfer_function import TransferFunction, check_range, data_range
from ..core.validation import check_field, mesh_report
from .render_state import STATE


def abspath(path: str) -> str:
    """A settings path (``//`` relative to the .blend) as an absolute path ("" stays "")."""
    return os.path.abspath(bpy.path.abspath(path)) if path else ""


def is_volume(obj) -> bool:
    return obj is not None and getattr(obj, "pbvr_volume", None) is not None and obj.pbvr_volume.enabled


def volumes(scene=None, render_only=True) -> list:
    scene = scene or bpy.context.scene
    return [o for o in scene.objects if is_volume(o) and not (render_only and o.hide_render)]


def volume_of(obj):
    """The PBVR volume an object stands for: itself, or the parent of a PBVR surface or line set."""
    if is_volume(obj):
        return obj
    if obj is not None and "pbvr_kind" in obj and is_volume(obj.parent):
        return obj.parent
    return None


NO_ACTIVE_VOLUME = "select a PBVR volume first (import one with PBVR > Import Volume)"


def active_volume(context):
    """The volume the operators act on: the active object's (:func:`volume_of`), else an error."""
    vol = volume_of(context.active_object)
    if vol is None:
        raise PBVRError(NO_ACTIVE_VOLUME)
    return vol


def volume_step(settings, frame: int | None = None) -> int | None:
    """The time step a scene frame shows (None for a file without time steps)."""
    first = mesh_mod.read_mesh(abspath(settings.filepath), step=None, block=settings.block or None,
                               keep_steps=settings.keep_steps)
    times = first.time_values
    if len(times) <= 1:
        return None
    n = len(times)
    if settings.time_mapping == "FIXED":
        return int(min(settings.time_step, n - 1))
    if frame is None:
        frame = bpy.context.scene.frame_current
    f = frame - settings.frame_offset
    if settings.time_per_frame <= 0:
        return int(np.clip(f, 0, n - 1))
    t = times[0] + f * settings.time_per_frame
    tv = np.asarray(times)
    if settings.time_mapping == "NEAREST":
        return int(np.argmin(np.abs(tv - t)))
    return int(np.clip(np.searchsorted(tv, t + 1e-12 * max(1.0, abs(t)), side="right") - 1, 0, n - 1))


def volume_mesh(settings, frame: int | None = None) -> mesh_mod.VolumeMesh:
    """The volume's mesh at a scene frame: time steps are loaded lazily, at most
    ``keep_steps`` of one file stay in memory."""
    step = volume_step(settings, frame)
    return mesh_mod.read_mesh(abspath(settings.filepath), step=step, block=settings.block or None,
                              keep_steps=settings.keep_steps)


def volume_center(settings, mesh=None) -> np.ndarray:
    """The float64 origin of the volume's local coordinates (fixed at import, so a moving mesh moves)."""
    if settings.center_exact:
        return np.asarray(json.loads(settings.center_exact), dtype=np.float64)
    return (mesh or volume_mesh(settings)).center


def volume_field(settings, mesh=None) -> mesh_mod.ScalarField:
    mesh = mesh or volume_mesh(settings)
    f = mesh.scalar_field(settings.field, settings.component)
    check_field(mesh, f, settings.nan_policy)
    return f


def series_range(settings, store: bool = False) -> tuple[float, float] | None:
    """The field's range over every time step of a volume's file (None without time steps): the
    stored ``series_range`` while its key (files, field, component, block) still matches, else
    read once through the child reader (:func:`.core.series.series_range`, cached in memory) and,
    with ``store``, written back to the settings (not from inside a render)."""
    path, block = abspath(settings.filepath), settings.block or None
    if series.step_count(path, block) <= 1:
        return None
    key = series.range_key(path, settings.field, settings.component, block)
    if settings.series_range_key == key:
        return float(settings.series_range[0]), float(settings.series_range[1])
    lo, hi = series.series_range(path, settings.field, settings.component, block, keep_steps=settings.keep_steps)
    if store:
        settings.series_range = (lo, hi)
        settings.series_range_key = key
    return lo, hi


def needs_series_range(settings) -> bool:
    """Whether an auto-ranged series volume's range over every step is still to be read."""
    path, block = abspath(settings.filepath), settings.block or None
    return (settings.use_auto_range and series.step_count(path, block) > 1
            and settings.series_range_key != series.range_key(path, settings.field, settings.component, block))


def auto_range(settings, mesh=None) -> tuple[float, float]:
    """The data range an auto-ranged TF spans: over the whole series (``range_mode`` SERIES, the
    default: an animation's colours hold still) or the shown step's (STEP)."""
    if settings.range_mode == "SERIES":
        r = series_range(settings)
        if r is not None:
            return r
    return volume_field(settings, mesh).range


# The depsgraph of the render in progress (engine.render: ``with evaluated_in(depsgraph)``), kept
# as ``STATE.eval_depsgraph``: TFs are read from the volume evaluated in it, so keyframed ramps,
# curves and settings take the value of the frame being rendered (also in ``-f N`` / ``-a``, whose
# render depsgraph is not the active one).
class evaluated_in:
    """``with evaluated_in(depsgraph):`` transfer functions come from the volumes as evaluated there."""

    def __init__(self, depsgraph):
        self.depsgraph = depsgraph

    def __enter__(self):
        self.prev, STATE.eval_depsgraph = STATE.eval_depsgraph, self.depsgraph
        return self

    def __exit__(self, *exc):
        STATE.eval_depsgraph = self.prev


def _evaluated_settings(settings):
    dg = STATE.eval_depsgraph
    obj = getattr(settings, "id_data", None)
    if dg is None or not isinstance(obj, bpy.types.Object) or getattr(obj, "is_evaluated", False):
        return settings
    try:
        return obj.evaluated_get(dg).pbvr_volume
    except (RuntimeError, ReferenceError, AttributeError):  # not in that depsgraph
        return settings


def tf_range(settings, mesh=None) -> tuple[float, float]:
    """The scalar range the TF's [0, 1] spans: Auto Range (the data's) or Min/Max."""
    if settings.use_auto_range:
        return data_range(*auto_range(settings, mesh))
    return check_range((settings.range_min, settings.range_max))


def field_histogram(obj, bins: int = 64):
    """The volume's field counted over its TF range (a core/tf_graph Histogram)."""
    s = obj.pbvr_volume
    mesh = volume_mesh(s)
    lo, hi = tf_range(s, mesh)
    return tf_graph.histogram(volume_field(s, mesh).values, lo, hi, bins)


def transfer_function(settings, mesh=None) -> TransferFunction:
    """The TF of a volume: colour knots and opacity curve on [min, max], from its colour ramp and
    opacity curve (addon/scene/tf_nodes.py: the numeric properties while those are as last written), as
    evaluated in the render's depsgraph during a render."""
    settings = _evaluated_settings(settings)
    lo, hi = tf_range(settings, mesh)
    (cx, rgb), (ox, oa) = tf_nodes.normalized_knots(settings)
    return TransferFunction(lo + (hi - lo) * cx, rgb, lo + (hi - lo) * ox, oa, unit_length=settings.unit_length,
                            name=settings.colormap)


def set_transfer_function(obj, tf: TransferFunction, colormap: str | None = None) -> None:
    """Store a TF on a volume object (range, colour knots, opacity curve, unit length): in the
    numeric properties and in its colour ramp and opacity curve."""
    s = obj.pbvr_volume
    lo, hi = tf.scalar_range
    if not hi > lo:
        raise PBVRError("the transfer function's range has zero width")
    with tf_nodes.syncing():
        s.use_auto_range = False
        s.range_min, s.range_max = lo, hi
        if colormap is not None and colormaps.is_colormap(colormap):
            s.colormap = colormap
            s.custom_colors = ""
        else:
            knots = np.column_stack([(tf.color_x - lo) / (hi - lo), tf.color_rgb])
            s.custom_colors = json.dumps(knots.ravel().round(9).tolist())
            s.colormap = "CUSTOM"
        s.opacity_points.clear()
        for x, a in zip(tf.opacity_x, tf.opacity_a):
            p = s.opacity_points.add()
            p.position, p.alpha = float((x - lo) / (hi - lo)), float(a)
        s.unit_length = tf.unit_length
    tf_nodes.sync_from_properties(obj)


def _box_mesh(name: str, lo: np.ndarray, hi: np.ndarray):
    corners = [(x, y, z) for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])]
    edges = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(corners, edges, [])
    return me


def import_volume(filepath: str, field: str | None = None, component: str | None = None,
                  colormap: str = "viridis", opacity: float | None = None,
                  opacity_points: list[tuple[float, float]] | None = None,
                  scalar_range: tuple[float, float] | None = None, unit_length: float | None = None,
                  tf: TransferFunction | None = None, recenter: bool = False, name: str | None = None,
                  collection=None, nan_policy: str = "error", block: str | None = None,
                  step: int | None = None, relative: bool = False, series_range_now: bool = True):
    """Read a volume mesh and create the object that stands for it (a bounding-box wireframe).

    The cells stay in the in-memory mesh cache (keyed by file and modification time), not in
    Blender. The object sits at the mesh centre and its local coordinates are relative to it;
    with ``recenter`` it sits at the world origin instead (for meshes far from the origin, whose
    world coordinates float32 cannot hold), and ``offset`` records the removed translation.
    ``opacity_points`` are (s, α) in data units; everything is validated before anything is
    created, so a failure leaves the scene as it was. With ``relative`` the path is stored relative
    to the .blend (``//...``) where the .blend is saved. A series' range over every step is read
    here unless ``series_range_now`` is False (the import operator reads it without blocking the
    UI: :class:`SeriesRangeJob`).
    """
    path = os.path.abspath(filepath)
    # the core's errors are PBVRErrors (core/errors.py): they reach the caller as they are
    mesh = mesh_mod.read_mesh(path, step=step, block=block)
    field = field or mesh.default_field()
    sf = mesh.scalar_field(field, component)
    report = mesh_report(mesh, sf, nan_policy)
    lo, hi = check_range(scalar_range if scalar_range is not None else data_range(*sf.range))
    ul = unit_length if unit_length is not None else (tf.unit_length if tf else mesh.default_unit_length())
    built_here = tf is None
    if tf is None:
        colormaps.check_name(colormap)
        tf = TransferFunction.from_colormap(colormap, (lo, hi), opacity_points=opacity_points,
                                            opacity=opacity, unit_length=ul)
    else:
        tf = TransferFunction(tf.color_x, tf.color_rgb, tf.opacity_x, tf.opacity_a, unit_length=ul, name=tf.name)
    center = mesh.center
    b = mesh.bounds - center
    name = name or os.path.splitext(os.path.basename(path))[0]
    obj = bpy.data.objects.new(name, _box_mesh(name, b[0], b[1]))
    obj.display_type = "WIRE"
    obj.hide_render = False
    if not recenter:
        obj.location = center.tolist()
    s = obj.pbvr_volume
    s.enabled = True
    s.filepath = bpy.path.relpath(path) if relative and bpy.data.is_saved else path
    s.field = field
    s.component = sf.component if sf.component else "magnitude"
    s.nan_policy = nan_policy
    s.block = block or ""
    if step is not None:
        s.time_mapping, s.time_step = "FIXED", int(step)
    s.center = center.tolist()
    s.center_exact = json.dumps(center.tolist())
    s.offset = center.tolist() if recenter else (0.0, 0.0, 0.0)
    set_transfer_function(obj, tf, colormap if tf.name == colormap else None)
    if built_here and scalar_range is None and opacity_points is None:
        s.use_auto_range = True  # follows the data range, as ParaView does by default
    if mesh.time_values and len(mesh.time_values) > 1 and series_range_now:
        series_range(s, store=True)  # every step's range, once, kept in the .blend
    (collection or bpy.context.scene.collection).objects.link(obj)
    for layer in bpy.context.scene.view_layers:
        layer.use_pass_z = True  # the Depth pass, for depth compositing with other renders
    obj["pbvr_import_report"] = report.summary()
    # what the panel shows, from the mesh read above (reading again could bring step 0 back
    # into the step cache beside the series range's last steps)
    STATE.read_file_info(abspath(s.filepath), s.block, lambda: (len(mesh.time_values), mesh.field_names()))
    return obj


def volume_inputs(obj, frame: int | None = None) -> tuple[mesh_mod.VolumeMesh, mesh_mod.ScalarField, TransferFunction]:
    s = obj.pbvr_volume
    with about(obj.name):
        mesh = volume_mesh(s, frame)
        field = volume_field(s, mesh)
        tf = settings_opacity(s, mesh, field, transfer_function(s, mesh))
    return mesh, field, tf



def settings_opacity(settings, mesh, field, tf):
    """The TF a volume renders with: ``tf`` (its colours) with the opacity its settings give (the
    opacity from other fields of :mod:`.opacity_settings`)."""
    expr = getattr(settings, "opacity_expression", "")
    ofield = getattr(settings, "opacity_field", "")
    if not expr and not ofield:
        return tf
    comp = settings.opacity_component if ofield else ""
    return opacity_mod.build(tf, mesh, ofield if not expr else "", comp, expr, opacity_curves(settings, mesh),
                              color_field=field)


def opacity_curves(settings, mesh) -> list[str]:
    """The opacity expression's curves: those typed in ``opacity_curves`` and those of the curve
    list (one curve widget each); a listed curve takes the place of a typed one of its name."""
    listed = tf_nodes.curve_list_specs(settings, mesh)
    names = {c.split("=", 1)[0].strip() for c in listed}
    typed = [c for c in opacity_mod.split_curves(settings.opacity_curves) if c.split("=", 1)[0].strip() not in names]
    return typed + listed


def file_info(settings):
    """What panels show about the volume's file (a :class:`.render_state.FileInfo`: its number of
    time steps and its fields, or why it cannot be read), from the cache only: None while it has not been read.
    Reads no file (a ``stat`` for the key), so ``draw()`` may call it."""
    return STATE.file_info(abspath(settings.filepath), settings.block)


def read_file_info(settings):
    """Read the volume's file for :func:`file_info` (outside ``draw()``), keeping the answer, a
    failure included, until the file, its path or its block change."""
    path, block = abspath(settings.filepath), settings.block

    def read():
        if not path:
            raise PBVRError("no mesh file")
        mesh = mesh_mod.read_mesh(path, step=None, block=block or None, keep_steps=settings.keep_steps)
        return len(mesh.time_values), mesh.field_names()

    return STATE.read_file_info(path, block, read)


def set_frame_range(scene, obj, frames_per_step: int = 1) -> tuple[int, int] | None:
    """Make the scene's frame range show every time step of a series volume, ``frames_per_step``
    frames each (from the volume's First Frame; with more than one frame per step the volume's Time
    per Frame becomes the mean step over ``frames_per_step``, exact for evenly spaced steps).
    Returns the (start, end) set, or None for a volume without time steps (nothing changes)."""
    s = obj.pbvr_volume
    times = mesh_mod.read_mesh(abspath(s.filepath), step=None, block=s.block or None,
                               keep_steps=s.keep_steps).time_values
    n, k = len(times), max(1, int(frames_per_step))
    if n <= 1:
        return None
    s.time_per_frame = 0.0 if k == 1 else (times[-1] - times[0]) / ((n - 1) * k)
    start = int(s.frame_offset)
    scene.frame_start, scene.frame_end = start, start + n * k - 1
    return scene.frame_start, scene.frame_end


class SeriesRangeJob:
    """A series' range over every step, read on a worker thread (each step in the reader's child
    process), so that the UI stays live: :meth:`poll` from a timer or a modal operator gives the
    fraction done and, on the main thread, stores the range in the volume's settings when it is
    complete; :meth:`cancel` stops it after the step being read (nothing is stored)."""

    class Cancelled(Exception):
        pass

    def __init__(self, obj):
        s = obj.pbvr_volume
        self.obj_name = obj.name
        self.args = (abspath(s.filepath), s.field, s.component, s.block or None, s.keep_steps)
        self.key = series.range_key(self.args[0], s.field, s.component, self.args[3])
        self.fraction, self.result, self.error, self.cancelled = 0.0, None, None, False
        self.thread = threading.Thread(target=self._run, name="pbvr-series-range", daemon=True)
        self.thread.start()

    def _progress(self, fraction):
        if self.cancelled:
            raise self.Cancelled()
        self.fraction = fraction

    def _run(self):
        path, field, component, block, keep = self.args
        try:
            self.result = series.series_range(path, field, component, block, keep_steps=keep,
                                              progress=self._progress)
        except self.Cancelled:
            pass
        except Exception as exc:  # noqa: BLE001 - handed to the main thread by poll()
            self.error = exc

    def cancel(self) -> None:
        self.cancelled = True
        self.thread.join()

    def poll(self) -> float | None:
        """The fraction done while running; None once finished (the range stored, if it was read
        and the object still exists). An error while reading is raised here."""
        if self.thread.is_alive():
            return self.fraction
        if self.error is not None:
            raise self.error
        obj = bpy.data.objects.get(self.obj_name)
        if self.result is not None and obj is not None and not self.cancelled:
            s = obj.pbvr_volume
            s.series_range, s.series_range_key = self.result, self.key
        return None
