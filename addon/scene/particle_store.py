"""The particle store: a volume's particles for a scene's settings (from the cache of
:data:`.render_state.STATE`, from its stored point cloud, or generated), their key, the particle
radius, and the streaming tables of a volume (cached per mesh, and per field and TF)."""
from __future__ import annotations

import hashlib
import json
import os
import time

import numpy as np

from . import compat
from ..core import camera as camera_mod
from ..core import sampling, streaming
from ..core.transfer_function import TransferFunction
from .render_state import STATE
from .camera import evaluated
from .volumes import abspath, volume_center, volume_inputs, volume_mesh


def volume_radius(obj, scene, cam: camera_mod.Camera) -> float:
    """The particle radius r in the volume's local units: the volume's setting, else the scene's,
    else automatic.

    Automatic r is half a subpixel at the volume (camera.auto_radius), rounded to a power of √2
    (camera.quantize_radius) so that small camera moves reuse the particles already made.
    """
    r = radius_setting(obj, scene)
    if r > 0:
        return r
    # where the render's depsgraph puts the volume (an animation render moves only evaluated copies)
    return camera_mod.quantize_radius(auto_local_radius(obj, scene, cam, scene.pbvr.subpixel_level,
                                                        STATE.eval_depsgraph))


def radius_setting(obj, scene) -> float:
    """The radius set for this volume (its own, else the scene's); 0: automatic."""
    return float(obj.pbvr_volume.particle_radius or scene.pbvr.particle_radius)


def auto_local_radius(obj, scene, cam: camera_mod.Camera, subpixel_level: int, depsgraph=None) -> float:
    """Half a subpixel of ``cam`` at the volume (camera.auto_radius over its world box, the object
    as ``depsgraph`` evaluates it), in the volume's local units."""
    m = np.array(evaluated(obj, depsgraph).matrix_world, dtype=np.float64)
    mesh = volume_mesh(obj.pbvr_volume, scene.frame_current)
    local = mesh.bounds - volume_center(obj.pbvr_volume, mesh)
    corners = np.array([[local[i][0], local[j][1], local[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    world = corners @ m[:3, :3].T + m[:3, 3]
    r_world = camera_mod.auto_radius(cam, np.array([world.min(0), world.max(0)]), subpixel_level)
    scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3])))) or 1.0
    return r_world / scale


def particle_key(obj, tf: TransferFunction, radius: float, repetitions: int, seed: int, step=0, first: int = 0) -> str:
    s = obj.pbvr_volume
    path = abspath(s.filepath)
    st = os.stat(path) if os.path.exists(path) else None
    d = {"path": path, "mtime": st.st_mtime if st else 0, "size": st.st_size if st else 0,
         "field": s.field, "component": s.component, "tf": tf.to_paraview(), "radius": repr(float(radius)),
         "repetitions": int(repetitions), "seed": int(seed), "step": step, "block": s.block}
    if first:  # repetitions [first, first + repetitions) of a part (whole renders keep their old keys)
        d["first_repetition"] = int(first)
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()



def particles_for(obj, scene, cam: camera_mod.Camera, repetitions: int | None = None,
                  progress=None, first: int = 0,
                  seed: int | None = None) -> tuple[sampling.Particles, sampling.ParticleSampler, float]:
    """The particles of a volume for this scene's settings: from the in-memory cache, from the
    volume's point cloud when its key matches (e.g. after reopening a .blend), or generated.
    ``seed``: in place of the scene's (a stereo render's other view).

    Returns the particles, the sampler (for further repetitions) and the generation time.
    """
    settings = scene.pbvr
    seed = settings.seed if seed is None else int(seed)
    lr = int(repetitions or settings.repetition_level)
    mesh, field, tf = volume_inputs(obj, scene.frame_current)
    center = volume_center(obj.pbvr_volume, mesh)
    radius = volume_radius(obj, scene, cam)
    key = particle_key(obj, tf, radius, lr, seed, mesh.step, first=first)
    sampler = None
    t0 = time.perf_counter()
    p = STATE.particles.get(key)
    if p is None and obj.pbvr_volume.particles_key == key and obj.pbvr_volume.particles is not None:
        p = particles_from_pointcloud(obj.pbvr_volume.particles, center, radius, seed)
    if p is None:
        sampler = sampling.ParticleSampler(mesh, field, tf, radius, center=center)
        sampler.check_budget(lr, settings.max_particles or sampling.default_particle_budget())
        p = sampler.generate(range(first, first + lr), seed=seed, progress=progress)
    STATE.particles.put(key, p)
    if sampler is None:
        sampler = _LazySampler(mesh, field, tf, radius, center)
    return p, sampler, time.perf_counter() - t0


def particles_from_pointcloud(pc_obj, center, radius: float, seed: int) -> sampling.Particles | None:
    """The particles a volume's point cloud (:mod:`.pointcloud`) holds, or None if it holds none."""
    pc = pc_obj.data
    n = compat.point_count(pc)
    if n is None or "repetition" not in pc.attributes:
        return None
    pos = np.empty(n * 3, np.float32)
    pc.attributes["position"].data.foreach_get("vector", pos)
    vals = np.empty(n, np.float32)
    pc.attributes["value"].data.foreach_get("value", vals)
    nor = np.empty(n * 3, np.float32)
    pc.attributes["normal"].data.foreach_get("vector", nor)
    col = np.empty(n * 4, np.float32)
    pc.attributes["color"].data.foreach_get("color", col)
    rep = np.empty(n, np.int32)
    pc.attributes["repetition"].data.foreach_get("value", rep)
    lr = int(pc_obj.get("pbvr_repetition_level", rep.max() + 1 if n else 1))
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rep, minlength=lr))]).astype(np.int64)
    return sampling.Particles(pos.reshape(-1, 3), vals, col.reshape(-1, 4)[:, :3].copy(), nor.reshape(-1, 3),
                              offsets, float(radius), np.asarray(center), int(seed))


def stream_volume_for(obj, scene) -> list:
    """The streaming tables of a volume at the scene's frame, one per kind of cell (cached per file,
    field, TF and step), or a :class:`~.core.streaming.StreamingUnsupported` with the reason it
    cannot stream."""
    mesh, field, tf = volume_inputs(obj, scene.frame_current)
    center = volume_center(obj.pbvr_volume, mesh)
    s = obj.pbvr_volume
    path = abspath(s.filepath)
    st = os.stat(path) if os.path.exists(path) else None
    mesh_key = {"path": path, "mtime": st.st_mtime if st else 0, "size": st.st_size if st else 0,
                "step": mesh.step, "block": s.block, "center": np.asarray(center).tolist()}
    gkey = hashlib.sha1(json.dumps(mesh_key, sort_keys=True).encode()).hexdigest()
    key = hashlib.sha1(json.dumps({**mesh_key, "field": s.field, "component": s.component, "tf": tf.to_paraview(),
                                   "nan": s.nan_policy}, sort_keys=True).encode()).hexdigest()
    vol = STATE.stream_volumes.get(key)
    if vol is None:
        geometries = STATE.stream_geometry.setdefault(gkey, dict)  # survives TF and field changes
        vol = STATE.stream_volumes.put(
            key, streaming.StreamVolume.build_all(mesh, field, tf, center=center, geometries=geometries))
    return vol


class _LazySampler:
    """Builds the sampler only when more repetitions are needed (error-driven rendering)."""

    def __init__(self, *args):
        self._args, self._sampler = args, None

    def generate(self, *a, **kw):
        if self._sampler is None:
            self._sampler = sampling.ParticleSampler(*self._args)
        return self._sampler.generate(*a, **kw)

