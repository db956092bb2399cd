"""Clip planes and clip boxes given by Blender objects.

The scene's ``scene.pbvr.clip_objects`` lists objects that cut every PBVR volume; each entry
(``PBVRClipObject``: object, kind, enabled) is saved in the .blend:

* an Empty (any display but Cube), or kind *Plane*: the plane through the object's origin with
  normal its local +Z, keeping the side +Z points to (the Single Arrow display shows it);
* an Empty with Cube display, or kind *Box*: the cube [−size, size]³ of its local coordinates
  (``empty_display_size``), placed by its matrix (rotated, scaled, even sheared: a parallelepiped);
* a mesh (kind *Auto* or *Box*): its local bounding box, placed by its matrix.

Several entries keep the intersection of their regions. The region is taken in world space here
(:func:`scene_region`) and carried into each volume's local frame by the engine
(``ClipRegion.transformed(volume matrix)``); the numerical part is :mod:`.core.clipping`. Objects
in the list are left out of the surfaces PBVR draws (``scene_geometry.collect``).

Also here: the scripting functions :func:`add_clip_plane` / :func:`add_clip_box` the command line
and the operators (``operators/clipping.py``) use; the Clipping panel is in ``addon/ui/panels.py``.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import volumes
from ..core.clipping import ClipError, ClipRegion


def object_matrix(obj) -> np.ndarray:
    return np.array(obj.matrix_world, dtype=np.float64)


def object_kind(obj, kind: str = "AUTO") -> str:
    """"PLANE" or "BOX" for an entry's object and kind setting."""
    if kind in ("PLANE", "BOX"):
        return kind
    if obj.type == "EMPTY":
        return "BOX" if obj.empty_display_type == "CUBE" else "PLANE"
    return "BOX"


def object_region(obj, kind: str = "AUTO") -> ClipRegion:
    """The world-space region one object keeps (see the module docstring)."""
    m = object_matrix(obj)
    if abs(np.linalg.det(m[:3, :3])) < 1e-300:
        raise ClipError(f"clip object {obj.name!r} has a zero scale (its matrix cannot be inverted)")
    k = object_kind(obj, kind)
    if k == "PLANE":
        return ClipRegion.local_plane(m)
    if obj.type == "EMPTY":
        s = float(obj.empty_display_size)
        lo, hi = (-s, -s, -s), (s, s, s)
    else:
        corners = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
    return ClipRegion.local_box(m, lo, hi)


def active_entries(scene) -> list:
    return [e for e in scene.pbvr.clip_objects if e.enabled and e.object is not None]


def scene_region(scene, depsgraph=None) -> ClipRegion:
    """The intersection of the regions of the scene's enabled clip objects (world space); an empty
    region (no planes) when there are none. With a ``depsgraph`` (a render's), each object as
    evaluated there: a keyframed clip object takes the place of the frame being rendered, also in
    ``-f N`` and ``-a``, whose render depsgraph is not the one that updates the original objects."""
    regions = []
    for e in active_entries(scene):
        obj = e.object
        if depsgraph is not None:
            try:
                obj = obj.evaluated_get(depsgraph)
            except (RuntimeError, ReferenceError):  # not in that depsgraph (another scene): as it is
                obj = e.object
        try:
            regions.append(object_region(obj, e.kind))
        except ClipError as exc:
            raise ClipError(f"{exc} (Render Properties > PBVR > Clipping)") from None
    return ClipRegion.combine(regions)


def is_clip_object(scene, obj) -> bool:
    orig = getattr(obj, "original", obj)
    return any(e.object is not None and e.object == orig for e in scene.pbvr.clip_objects)


def register_clip(scene, obj, kind: str):
    e = scene.pbvr.clip_objects.add()
    e.object, e.kind, e.enabled = obj, kind, True
    return e


def add_clip_plane(point, normal, scene=None, name: str = "PBVR Clip Plane"):
    """An Empty (Single Arrow display) at ``point`` whose local +Z is ``normal`` (world space),
    listed as a clip plane of the scene: the volume is kept on the side the normal points to."""
    from mathutils import Vector

    scene = scene or bpy.context.scene
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    if not np.linalg.norm(n) > 0 or not np.all(np.isfinite(n)):
        raise ClipError(f"clip plane normal {n.tolist()} is zero or not finite")
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "SINGLE_ARROW"
    obj.location = [float(v) for v in np.asarray(point, dtype=np.float64).reshape(3)]
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = Vector([float(v) for v in n]).to_track_quat("Z", "Y")
    scene.collection.objects.link(obj)
    register_clip(scene, obj, "PLANE")
    return obj


def add_clip_box(lo, hi, scene=None, name: str = "PBVR Clip Box"):
    """An Empty (Cube display) spanning the world box [lo, hi], listed as a clip box of the scene."""
    scene = scene or bpy.context.scene
    lo = np.asarray(lo, dtype=np.float64).reshape(3)
    hi = np.asarray(hi, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi <= lo):
        raise ClipError(f"clip box {lo.tolist()} .. {hi.tolist()} needs min < max on every axis")
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "CUBE"
    obj.empty_display_size = 1.0
    obj.location = [float(v) for v in 0.5 * (lo + hi)]
    obj.scale = [float(v) for v in 0.5 * (hi - lo)]
    scene.collection.objects.link(obj)
    register_clip(scene, obj, "BOX")
    return obj
