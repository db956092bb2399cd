"""Partial renders in Blender: the scene identity a merge checks, and the functions a
render-farm task calls (Flamenco's ``--python-expr``, ``addon/farm/flamenco/pbvr.js``).

A part renders repetitions [K, K + N) of the seed's streams: ``scene.pbvr.first_repetition = K``
and ``scene.pbvr.repetition_level = N``. Its EXR carries the ensemble's count, mean, M2 and
subpixel variance per pixel and channel (``core/merge.py``) and, in the header, the scene's
identity: ``pbvr.scene_hash`` (SHA-256 of everything below) and its pieces ``pbvr.id.*`` so that a
refused merge can say what differs.
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from . import rendering
from ..scene import volumes
from ..core import exr, merge, settings

_FILE_HASHES: dict[tuple, str] = {}


def file_sha256(path: str) -> str:
    """SHA-256 of a file's bytes (cached per path, size and mtime)."""
    try:
        st = os.stat(path)
    except OSError:
        return "missing"
    key = (os.path.abspath(path), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        _FILE_HASHES[key] = h.hexdigest()
    return _FILE_HASHES[key]


def _short(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _arrays_hash(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def identity(scene, frame) -> dict:
    """Meta entries of a render of ``scene`` through ``frame`` (engine.prepare_frame): its first
    repetition, the scene hash and the identity's pieces (``id.input``, ``id.field``, ``id.tf``,
    ``id.camera``, ``id.size``, and the settings of core/settings.py's table: ``id.ls``, ``id.seed``,
    ``id.radius``, ...)."""
    o = frame.options
    vols = []
    for obj in frame.vols:
        v = obj.pbvr_volume
        mesh, field, tf = volumes.volume_inputs(obj, scene.frame_current)
        path = volumes.abspath(v.filepath)
        data = file_sha256(path) if os.path.isfile(path) else "no single file"
        if mesh.time_values or not os.path.isfile(path):  # a step of a series: that step's data too
            data += ":" + _arrays_hash([mesh.points, field.values])
        vols.append({"input": data,
                     "field": [field.name, v.component, v.block, v.nan_policy, mesh.step],
                     "tf": tf.to_paraview(),
                     "placement": np.asarray(obj.matrix_world, dtype=np.float64).round(12).tolist()
                     + np.asarray(volumes.volume_center(v, mesh), dtype=np.float64).tolist()})
    cam = frame.cam
    ident = {
        "input": _short([x["input"] for x in vols]),
        "field": _short([x["field"] for x in vols]),
        "tf": _short([x["tf"] for x in vols]),
        "placement": _short([x["placement"] for x in vols]),
        "camera": _short(cam.to_dict()),
        "size": f"{cam.width}x{cam.height}",
        **settings.identity_of(o, frame.path),
        "path": frame.path,
        "light": _short(np.asarray(frame.light_world, dtype=np.float64).round(12).tolist()),
        "surfaces": _arrays_hash([a for sf in frame.surfaces for a in
                                  (sf.positions, sf.normals, sf.colors, sf.triangles, sf.model_view,
                                   np.array([sf.object_id]))]),
        "frame": int(scene.frame_current),
    }
    if getattr(frame, "clip", None):  # clip planes and boxes; absent without, as before
        ident["clip"] = _short(frame.clip.to_list())
    lens = getattr(frame, "lens", None)
    if lens is not None:  # depth of field; absent without, as before
        ident["lens"] = _short([lens.radius, lens.focus, lens.blades, lens.rotation, lens.ratio])
    out = {f"id.{k}": v for k, v in ident.items()}
    out["scene_hash"] = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
    out["input_sha256"] = vols[0]["input"] if len(vols) == 1 else ident["input"]
    out["first_repetition"] = int(o.first_repetition)
    return out


def render_part(out: str, first: int, repetitions: int, frame: int | None = None, scene=None,
                png: str | None = None) -> dict:
    """Render repetitions [first, first + repetitions) of the open .blend's scene (at ``frame``)
    and write them, merge channels included, to ``out`` (what a farm task runs in Blender)."""
    import bpy
    scene = scene or bpy.context.scene
    if frame is not None:
        scene.frame_set(int(frame))
    s = scene.pbvr
    s.first_repetition, s.repetition_level = int(first), int(repetitions)
    s.target_error = 0.0  # a part has a fixed range of repetitions
    image = rendering.render(scene)
    os.makedirs(os.path.dirname(volumes.abspath(out)), exist_ok=True)  # a farm's parts/ folder
    exr.write_exr(volumes.abspath(out), image, stats=True)
    if png:
        exr.write_png(volumes.abspath(png), image.rgba)
    return {"out": out, "first_repetition": int(first), "repetitions": int(repetitions),
            "frame": int(scene.frame_current), "rms_error": image.meta.get("rms_error")}


def merge_parts(paths: list[str], out: str, png: str | None = None, expect: tuple[int, int] | None = None,
                remove: bool = False) -> dict:
    """Merge part files into ``out`` (no Blender needed: a farm's merge task)."""
    image = merge.merge_files(list(paths), expect)
    exr.write_exr(out, image, stats=True)
    if png:
        exr.write_png(png, image.rgba)
    if remove:
        for p in paths:
            os.unlink(p)
    return {"out": out, "repetitions": image.meta["repetition_level"], "parts": len(paths),
            "rms_error": image.meta["rms_error"]}
