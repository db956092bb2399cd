"""Surfaces and lines of the Blender scene, gathered for the PBVR passes (PBVR.md §6).

Every visible mesh or curve object other than PBVR volumes is drawn into the same
per-repetition buffers as the particles: faces as triangles, loose edges (curves without bevel,
edge-only meshes such as streamlines) as camera-facing ribbons of a width in pixels. Colour and
opacity come from, in this order: the object's ``pbvr_color`` / ``pbvr_opacity`` custom
properties, a ``color`` point attribute, the material (Principled BSDF base colour and alpha, or
the viewport colour), else a light grey. An opacity below 1 is rendered by stochastic
transparency in the fragment shader.
"""
from __future__ import annotations

import zlib

import numpy as np

from ..scene import clip_objects, volumes
from ..core.camera import Camera
from .gpu_renderer import SurfaceDraw

DEFAULT_COLOR = (0.8, 0.8, 0.8)
DEFAULT_LINE_WIDTH = 2.0  # pixels


def _material_color(obj) -> tuple[tuple[float, float, float], float]:
    mat = obj.active_material
    if mat is None:
        return DEFAULT_COLOR, 1.0
    tree = getattr(mat, "node_tree", None)
    if tree is not None:
        for node in tree.nodes:
            if node.type == "BSDF_PRINCIPLED":
                c = node.inputs["Base Color"].default_value
                a = node.inputs["Alpha"].default_value
                return (c[0], c[1], c[2]), float(a)
    c = mat.diffuse_color
    return (c[0], c[1], c[2]), float(c[3])


def _line_colors(obj, n: int) -> np.ndarray | None:
    """(n, k ≥ 3) per-point linear colours of a lines object (streamlines, hyperstreamlines: a
    Curve whose data keeps them as the ID-property attribute ``color``, surfaces.add_lines_object),
    when its mesh has one vertex per stored point, in order (a curve without bevel converts point
    by point); else None."""
    cu = obj.data
    if obj.type != "CURVE" or "pbvr_attributes" not in cu or "color" not in cu["pbvr_attributes"]:
        return None
    k = int(cu["pbvr_components"].get("color", 1)) if "pbvr_components" in cu else 1
    c = np.asarray(cu["pbvr_attributes"]["color"], np.float32)
    if k < 3 or c.size != n * k:
        return None
    return c.reshape(n, k)


def _object_style(obj, me, n: int) -> np.ndarray:
    """(n, 4) per-vertex linear RGB and opacity."""
    base, alpha = _material_color(obj)
    rgba = np.empty((n, 4), np.float32)
    attr = me.attributes.get("color")
    lines = _line_colors(obj, n)
    if attr is not None and attr.domain == "POINT" and attr.data_type in ("FLOAT_COLOR", "BYTE_COLOR"):
        buf = np.empty(n * 4, np.float32)
        attr.data.foreach_get("color", buf)
        rgba[:] = buf.reshape(n, 4)
    elif lines is not None:
        rgba[:, :3] = lines[:, :3]
    else:
        rgba[:, :3] = base
    if "pbvr_color" in obj:
        rgba[:, :3] = tuple(obj["pbvr_color"])[:3]
    rgba[:, 3] = float(obj["pbvr_opacity"]) if "pbvr_opacity" in obj else alpha
    np.clip(rgba, 0.0, 1.0, out=rgba)
    return rgba


def _ribbons(p_view: np.ndarray, edges: np.ndarray, rgba: np.ndarray, cam: Camera, width_px: float,
             framebuffer_width: int):
    """Camera-facing quads (view space) for line segments: 4 vertices and 2 triangles per edge.

    The half width at a point of view depth z is width_px/2 pixels' footprint there:
    (width_px/2)·2·hx·z/W in perspective, (width_px/2)·2·hx/W in orthographic projection.
    """
    a, b = p_view[edges[:, 0]], p_view[edges[:, 1]]
    d = b - a
    mid = 0.5 * (a + b)
    towards = -mid if cam.type == "persp" else np.broadcast_to([0.0, 0.0, 1.0], mid.shape)
    perp = np.cross(d, towards)
    norm = np.linalg.norm(perp, axis=1, keepdims=True)
    ok = norm[:, 0] > 0
    perp = np.where(ok[:, None], perp / np.where(norm > 0, norm, 1.0), 0.0)
    hx = cam.half_extent[0]
    scale = 0.5 * width_px * 2.0 * hx / framebuffer_width

    def half(p):
        return scale * (np.maximum(-p[:, 2], 0.0) if cam.type == "persp" else np.ones(len(p)))

    ha, hb = half(a)[:, None], half(b)[:, None]
    verts = np.stack([a - perp * ha, a + perp * ha, b + perp * hb, b - perp * hb], axis=1).reshape(-1, 3)
    col = np.stack([rgba[edges[:, 0]], rgba[edges[:, 0]], rgba[edges[:, 1]], rgba[edges[:, 1]]], axis=1).reshape(-1, 4)
    base = (np.arange(len(edges)) * 4)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0)
    keep = np.concatenate([ok, ok])
    return verts, col, tris[keep]


def object_key(name: str) -> int:
    """The number an object's stochastic-transparency draws are keyed by: from its name (31 bits)."""
    return zlib.crc32(name.encode("utf-8")) & 0x7FFFFFFF


def collect(depsgraph, scene, cam: Camera, view: np.ndarray, subpixel_level: int) -> tuple[list, dict]:
    """SurfaceDraw list for the scene's surfaces and lines, and counts for the summary."""
    draws, counts = [], {"surfaces": 0, "triangles": 0, "lines": 0, "line_segments": 0}
    fb_width = cam.width * subpixel_level
    # in the order of their names, each keyed by its name: the stochastic transparency's draws of an
    # object do not depend on the order the depsgraph happens to list the objects in
    for obj_eval in sorted(depsgraph.objects, key=lambda o: o.name):
        if obj_eval.type not in ("MESH", "CURVE"):
            continue
        obj = obj_eval.original
        inst_id = object_key(obj.name)
        if volumes.is_volume(obj) or obj.hide_render or clip_objects.is_clip_object(scene, obj):
            continue  # a clip box's mesh cuts the volume, it is not drawn
        me = obj_eval.to_mesh()
        try:
            n = len(me.vertices)
            if n == 0:
                continue
            co = np.empty(n * 3, np.float32)
            me.vertices.foreach_get("co", co)
            co = co.reshape(n, 3).astype(np.float64)
            rgba = _object_style(obj, me, n)
            m = np.array(obj_eval.matrix_world, dtype=np.float64)
            me.calc_loop_triangles()
            nt = len(me.loop_triangles)
            if nt:
                tris = np.empty(nt * 3, np.int32)
                me.loop_triangles.foreach_get("vertices", tris)
                nor = np.empty(n * 3, np.float32)
                me.vertex_normals.foreach_get("vector", nor)
                draws.append(SurfaceDraw(co, nor.reshape(n, 3), rgba, tris.reshape(nt, 3), view @ m,
                                         object_id=inst_id))
                counts["surfaces"] += 1
                counts["triangles"] += nt
            ne = len(me.edges)
            if ne and not nt:
                edges = np.empty(ne * 2, np.int32)
                me.edges.foreach_get("vertices", edges)
                edges = edges.reshape(ne, 2)
                p_view = (co @ m[:3, :3].T + m[:3, 3]) @ view[:3, :3].T + view[:3, 3]
                width = float(obj.get("pbvr_line_width", DEFAULT_LINE_WIDTH)) * subpixel_level
                verts, col, tris = _ribbons(p_view, edges, rgba, cam, width, fb_width)
                draws.append(SurfaceDraw(verts, np.zeros_like(verts), col, tris, np.eye(4), object_id=inst_id))
                splines = getattr(obj.data, "splines", None)
                counts["lines"] += len(splines) if splines is not None else 1
                counts["line_segments"] += ne
        finally:
            obj_eval.to_mesh_clear()
    return draws, counts
