"""Point-cloud I/O: a volume's particles stored as a Blender PointCloud object (attributes
``value``, ``normal``, ``color``, ``repetition``, ``radius``) and read back from one."""
from __future__ import annotations

import bpy
import numpy as np

from . import compat
from ..core import camera as camera_mod
from ..core.errors import PBVRError
from .particle_store import particle_key, particles_for
from .camera import camera_from_blender
from .volumes import is_volume, volume_inputs, volume_mesh


def pointcloud_from_arrays(name: str, positions: np.ndarray, collection):
    """A point-cloud object from numpy positions (see :func:`compat.points_object`)."""
    return compat.points_object(name, positions, collection)


def set_attribute(pc, name: str, kind: str, values: np.ndarray) -> None:
    attr = pc.attributes.get(name) or pc.attributes.new(name, kind, "POINT")
    key = {"FLOAT": "value", "INT": "value", "FLOAT_VECTOR": "vector", "FLOAT_COLOR": "color"}[kind]
    attr.data.foreach_set(key, np.ascontiguousarray(values).ravel())


def generate_particles(obj, scene=None, progress=None):
    """Generate the volume's particles and store them as a PointCloud object (child of the volume,
    hidden from other renderers), with attributes ``value``, ``normal``, ``color``, ``repetition``
    and ``radius``. Returns the point cloud object."""
    scene = scene or bpy.context.scene
    if not is_volume(obj):
        raise PBVRError(f"{getattr(obj, 'name', obj)!r} is not a PBVR volume")
    cam = camera_from_blender(scene) if scene.camera else None
    if cam is None and scene.pbvr.particle_radius <= 0:
        raise PBVRError("no scene camera to choose the particle radius from; add a camera or set a radius")
    if cam is None:
        cam = camera_mod.frame_bounds(volume_mesh(obj.pbvr_volume).bounds)
    p, _, _ = particles_for(obj, scene, cam, progress=progress)
    mesh, field, tf = volume_inputs(obj, scene.frame_current)
    key = particle_key(obj, tf, p.radius, p.repetition_level, scene.pbvr.seed, mesh.step)
    old = obj.pbvr_volume.particles
    name = f"{obj.name} particles"
    pc_obj = pointcloud_from_arrays(name, p.positions if p.count else np.zeros((0, 3)), scene.collection)
    pc = pc_obj.data
    if p.count:
        set_attribute(pc, "value", "FLOAT", p.values)
        set_attribute(pc, "normal", "FLOAT_VECTOR", p.normals)
        set_attribute(pc, "color", "FLOAT_COLOR", np.column_stack([p.colors, np.ones(p.count, np.float32)]))
        set_attribute(pc, "repetition", "INT", p.repetition.astype(np.int32))
        set_attribute(pc, "radius", "FLOAT", np.full(p.count, p.radius, np.float32))
    pc_obj["pbvr_radius"] = float(p.radius)
    pc_obj["pbvr_repetition_level"] = int(p.repetition_level)
    pc_obj.parent = obj
    pc_obj.hide_render = True
    if old is not None and old.name in bpy.data.objects and old != pc_obj:
        data = old.data
        bpy.data.objects.remove(old)
        compat.remove_data(data)
    obj.pbvr_volume.particles = pc_obj
    obj.pbvr_volume.particles_key = key
    return pc_obj
