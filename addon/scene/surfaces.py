"""Surfaces and lines of a volume (PBVR > Surfaces and Lines, ``--boundary``/``--isosurface``/
``--streamlines`` on the command line, and scripts): the boundary surface, isosurfaces, streamlines and hyperstreamlines of
the active volume, as ordinary Blender objects for the PBVR passes (PBVR.md §6) and any renderer.

The geometry comes from :mod:`addon.core.geometry`; this module only turns it into Blender data.
Every object is a child of its volume, with its coordinates in the volume's local frame
(mesh coordinates − ``pbvr_volume.center``), so it moves with the volume and a recentred import
(``recenter=True``) keeps float32 precision. What is stored, for the renderer and for scripts
(:func:`read_triangle_mesh` and :func:`read_polylines` read it back):

- a surface is a Mesh object: triangles, per-vertex normals as the ``custom_normal`` point attribute,
  each scalar as a FLOAT point attribute, and the transfer-function colour as the FLOAT_COLOR point
  attribute ``color`` (its material reads that attribute, so Cycles/EEVEE show the same colours);
- lines are a Curve object, one POLY spline per line (w = 1), a tube when ``bevel_depth`` > 0.
  Legacy curves have no generic attributes, so the per-point values live in ID-property arrays on
  the curve data, which are saved in the .blend, restored by undo and read in bulk (buffer
  protocol): ``curve["pbvr_offsets"]`` (int32, k + 1), ``curve["pbvr_attributes"][name]`` (float32,
  flat) with ``curve["pbvr_components"][name]`` components, ``curve["pbvr_line_attributes"]``. This
  round-trips better than a mesh of edges (no tubes, no curve tools) or a hair Curves object (no
  bevel), at the cost that editing the curve's points by hand leaves the arrays stale, which
  :func:`read_polylines` detects from the offsets.

Every object carries the custom properties ``pbvr_kind`` ("surface" | "lines"), ``pbvr_opacity``
(stochastic-transparency opacity, default 1) and ``pbvr_line_width`` (pixels), plus ``pbvr_source``
(which operator made it) and ``pbvr_color_field``.

Time series: each object also keeps how it was made (``pbvr_recipe``: the function and its
arguments, seeds included) and the step it shows (``pbvr_step``). On a frame change
(:func:`follow_frame`, a ``frame_change_pre`` handler, so the viewport and ``-a`` renders alike) an
object of a series volume whose frame shows another step gets that step's geometry: made again
from the recipe the first time, then kept as a data block per step (``pbvr_step_data``), so going
back to a step swaps data without recomputing. The object itself, its transform, materials and
PBVR properties stay; a step where the recipe finds nothing (an iso value outside that step's
range, seeds outside the moved mesh) shows an empty object.
"""
from __future__ import annotations

import functools
import inspect
import json

import bpy
import numpy as np

from . import app_handlers, compat, volumes
from ..core import geometry
from ..core.errors import PBVRError, about
from .volumes import volume_of  # noqa: F401  (surfaces.volume_of: the volume a surface belongs to)

# attribute names Blender gives a meaning to (or keeps for itself) on meshes
_RESERVED = {"position", "color", "custom_normal", "sharp_face", "sharp_edge", "material_index",
             "normal", "id", "radius", "UVMap"}
_MAX_NAME = 60  # Blender truncates attribute and ID-property names at 63 bytes


# -- volumes and fields -------------------------------------------------------------------------
def volume_mesh(volume):
    """The volume's VolumeMesh (the reading and cache its particles use), errors naming the volume."""
    with about(volume.name):
        return volumes.volume_mesh(volume.pbvr_volume)


def volume_grid(volume):
    """The volume's cells as a pyvista grid (rebuilt once per VolumeMesh, cached by geometry)."""
    return geometry.as_grid(volume_mesh(volume))


def _center(volume) -> np.ndarray:
    return volumes.volume_center(volume.pbvr_volume)  # the exact float64 origin of local coordinates


def _finite_range(values: np.ndarray, name: str) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        raise PBVRError(f"field {name!r} has no finite value")
    return float(finite.min()), float(finite.max())


def color_field_of(volume, color_field: str = "", color_component: str = "") -> tuple[str, str]:
    """(field, component) to colour by: the given one, else the volume's own field."""
    s = volume.pbvr_volume
    if color_field:
        return color_field, color_component or "magnitude"
    return s.field, s.component


def transfer_colors(volume, grid, field: str, component: str, values: np.ndarray) -> np.ndarray:
    """(n, 4) float32 RGBA: the volume's TF colour map; on the volume's own field in the TF's range,
    on another field stretched over that field's range on the grid. Alpha is 1 (the opacity of the
    object is ``pbvr_opacity``). Non-finite values get the colour of the range minimum."""
    s = volume.pbvr_volume
    mesh = volume_mesh(volume)
    with about(volume.name):
        tf = volumes.transfer_function(s, mesh=mesh)
    own_label = geometry.point_scalar(grid, s.field, s.component)[0]
    label = geometry.point_scalar(grid, field, component)[0]
    v = np.asarray(values, dtype=np.float64)
    if label != own_label:
        lo, hi = _finite_range(geometry.point_scalar(grid, field, component)[1], field)
        t0, t1 = tf.color_x[0], tf.color_x[-1]
        # the same colour knots, moved from the TF's range onto [lo, hi]
        v = t0 + (v - lo) * ((t1 - t0) / (hi - lo) if hi > lo else 0.0)
    v = np.where(np.isfinite(v), v, tf.color_x[0])
    rgba = np.ones((len(v), 4), np.float32)
    rgba[:, :3] = tf.color(v)
    return rgba


# -- Blender data -------------------------------------------------------------------------------
def _attribute_name(name: str, taken) -> str:
    name = name[:_MAX_NAME]
    if name in _RESERVED or name.startswith(".") or name in taken:
        name = f"field_{name}"[:_MAX_NAME]
    return name


def _link(obj, volume, props: dict) -> None:
    collections = volume.users_collection or (bpy.context.scene.collection,)
    collections[0].objects.link(obj)
    obj.parent = volume  # identity parent inverse: the object's local frame is the volume's
    for k, v in props.items():
        obj[k] = v


def _attribute_material(name: str, opacity: float):
    """A material whose base colour is the ``color`` attribute (for Cycles/EEVEE/Workbench)."""
    mat = bpy.data.materials.new(name)
    tree = compat.material_node_tree(mat)
    bsdf = next((n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is not None:
        attr = tree.nodes.new("ShaderNodeAttribute")
        attr.attribute_name = "color"
        attr.location = (bsdf.location.x - 250, bsdf.location.y)
        tree.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
        bsdf.inputs["Alpha"].default_value = float(opacity)
    if opacity < 1.0:
        mat.surface_render_method = "DITHERED"  # EEVEE's stochastic transparency, like PBVR's
    return mat


def add_surface_object(volume, tm: geometry.TriangleMesh, name: str, colors: np.ndarray,
                       opacity: float = 1.0, props: dict | None = None):
    """A Mesh object from a TriangleMesh (mesh coordinates), parented to the volume; bulk writes."""
    n, m = tm.n_vertices, tm.n_triangles
    me = bpy.data.meshes.new(name)
    me.vertices.add(n)
    me.vertices.foreach_set("co", (tm.vertices - _center(volume)).astype(np.float32).ravel())
    me.loops.add(3 * m)
    me.loops.foreach_set("vertex_index", tm.triangles.astype(np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    me.update(calc_edges=True)
    me.attributes.new("custom_normal", "FLOAT_VECTOR", "POINT").data.foreach_set(
        "vector", tm.normals.astype(np.float32).ravel())
    names = {}
    for label, values in tm.scalars.items():
        attr_name = _attribute_name(label, me.attributes)
        me.attributes.new(attr_name, "FLOAT", "POINT").data.foreach_set(
            "value", np.asarray(values, np.float32))
        names[label] = attr_name
    me.attributes.new("color", "FLOAT_COLOR", "POINT").data.foreach_set(
        "color", np.ascontiguousarray(colors, np.float32).ravel())
    me.shade_smooth()
    me.materials.append(_attribute_material(name, opacity))
    obj = bpy.data.objects.new(name, me)
    _link(obj, volume, {"pbvr_kind": "surface", "pbvr_opacity": float(opacity), "pbvr_line_width": 1.0,
                        **(props or {})})
    return obj


def add_lines_object(volume, lines: geometry.Polylines, name: str, colors: np.ndarray,
                     opacity: float = 1.0, line_width: float = 2.0, tube_radius: float = 0.0,
                     props: dict | None = None):
    """A Curve object of POLY splines from Polylines (mesh coordinates), parented to the volume.

    One ``foreach_set`` per spline (Blender has no call that fills several splines at once); the
    attributes go to ID-property arrays on the curve data in one assignment each.
    """
    cu = bpy.data.curves.new(name, "CURVE")
    cu.dimensions = "3D"
    cu.bevel_depth = float(tube_radius)
    cu.bevel_resolution = 2
    cu.use_fill_caps = True
    co = np.ones((lines.n_points, 4), np.float32)
    co[:, :3] = lines.points - _center(volume)
    off = lines.offsets
    for i in range(lines.n_lines):
        spline = cu.splines.new("POLY")
        spline.points.add(int(off[i + 1] - off[i]) - 1)
        spline.points.foreach_set("co", co[off[i]:off[i + 1]].ravel())
    attributes = {(f"field_{k}" if k == "color" else k): v for k, v in lines.attributes.items()}
    attributes["color"] = np.asarray(colors, np.float32)
    cu["pbvr_offsets"] = off.astype(np.int32)
    cu["pbvr_attributes"] = {}
    cu["pbvr_components"] = {}
    for label, values in attributes.items():
        a = np.asarray(values, np.float32)
        key = label[:_MAX_NAME]
        cu["pbvr_attributes"][key] = np.ascontiguousarray(a).ravel()
        cu["pbvr_components"][key] = 1 if a.ndim == 1 else int(a.shape[1])
    cu["pbvr_line_attributes"] = {}
    for label, values in lines.line_attributes.items():
        cu["pbvr_line_attributes"][label[:_MAX_NAME]] = np.asarray(values, np.int32)
    obj = bpy.data.objects.new(name, cu)
    _link(obj, volume, {"pbvr_kind": "lines", "pbvr_opacity": float(opacity),
                        "pbvr_line_width": float(line_width), **(props or {})})
    return obj


def read_triangle_mesh(obj) -> geometry.TriangleMesh:
    """A surface object back as a TriangleMesh in mesh coordinates (any polygons are triangulated
    by Blender's loop triangles; scalars are the FLOAT point attributes)."""
    me = obj.data
    n = len(me.vertices)
    co = np.empty(3 * n, np.float32)
    me.vertices.foreach_get("co", co)
    me.calc_loop_triangles()
    tri = np.empty(3 * len(me.loop_triangles), np.int32)
    me.loop_triangles.foreach_get("vertices", tri)
    nor = np.empty(3 * n, np.float32)
    if "custom_normal" in me.attributes and me.attributes["custom_normal"].domain == "POINT":
        me.attributes["custom_normal"].data.foreach_get("vector", nor)
    else:
        me.vertex_normals.foreach_get("vector", nor)
    scalars = {}
    for a in me.attributes:
        if a.domain == "POINT" and a.data_type == "FLOAT" and not a.name.startswith("."):
            v = np.empty(n, np.float32)
            a.data.foreach_get("value", v)
            scalars[a.name] = v.astype(np.float64)
    volume = volume_of(obj)
    center = _center(volume) if volume is not None else np.zeros(3)
    return geometry.TriangleMesh(co.reshape(-1, 3).astype(np.float64) + center,
                                 tri.reshape(-1, 3).astype(np.int64), nor.reshape(-1, 3).astype(np.float64),
                                 scalars)


def read_polylines(obj) -> geometry.Polylines:
    """A lines object back as Polylines in mesh coordinates. The attribute arrays are returned only
    while the splines still have the point counts they were made with."""
    cu = obj.data
    counts = np.array([len(s.points) for s in cu.splines], np.int64)
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    co = np.empty((int(off[-1]), 4), np.float32)
    for i, s in enumerate(cu.splines):
        s.points.foreach_get("co", co[off[i]:off[i + 1]].reshape(-1))
    volume = volume_of(obj)
    center = _center(volume) if volume is not None else np.zeros(3)
    lines = geometry.Polylines(co[:, :3].astype(np.float64) + center, off)
    stored = np.asarray(cu["pbvr_offsets"]) if "pbvr_offsets" in cu else None
    if stored is not None and np.array_equal(stored, off):
        comps = cu["pbvr_components"]
        for key, arr in cu["pbvr_attributes"].items():
            a = np.asarray(arr, dtype=np.float32).astype(np.float64)
            k = int(comps.get(key, 1))
            lines.attributes[key] = a if k == 1 else a.reshape(-1, k)
        for key, arr in cu.get("pbvr_line_attributes", {}).items():
            lines.line_attributes[key] = np.asarray(arr).astype(np.int64)
    return lines


# -- the scripting API --------------------------------------------------------------------------
def boundary_surface_object(volume, color_field: str = "", color_component: str = "",
                            opacity: float = 1.0):
    """The volume's boundary surface as a Mesh object coloured by the TF."""
    grid = volume_grid(volume)
    field, comp = color_field_of(volume, color_field, color_component)
    label = geometry.point_scalar(grid, field, comp)[0]
    tm = geometry.boundary_surface(grid, color_by=field, color_component=comp)
    colors = transfer_colors(volume, grid, field, comp, tm.scalars[label])
    return add_surface_object(volume, tm, f"{volume.name} boundary", colors, opacity,
                              {"pbvr_source": "boundary_surface", "pbvr_color_field": label})


def parse_values(text) -> list[float]:
    """Iso values from "0.2, 0.5 0.8" or a sequence of numbers."""
    if isinstance(text, str):
        parts = [p for p in text.replace(",", " ").replace(";", " ").split() if p]
        try:
            return [float(p) for p in parts]
        except ValueError:
            raise PBVRError(f"iso values must be numbers separated by commas, not {text!r}") from None
    return [float(v) for v in np.atleast_1d(text)]


def isosurface_object(volume, values, field: str = "", component: str = "", color_field: str = "",
                      color_component: str = "", opacity: float = 1.0):
    """Isosurfaces of ``field`` (default: the volume's field) at ``values`` (default: the middle
    of its range) as one Mesh object coloured by the TF."""
    s = volume.pbvr_volume
    grid = volume_grid(volume)
    field, component = (field, component or "magnitude") if field else (s.field, s.component)
    label, f = geometry.point_scalar(grid, field, component)
    lo, hi = _finite_range(f, field)
    vals = parse_values(values) or [0.5 * (lo + hi)]
    cfield, ccomp = color_field_of(volume, color_field, color_component)
    tm = geometry.isosurface(grid, field, vals, component=component, color_by=cfield,
               color_component=ccomp)
    if tm.n_triangles == 0:
        raise PBVRError(f"no isosurface of {label} at {', '.join(f'{v:g}' for v in vals)} "
                            f"(its range is {lo:g} .. {hi:g})")
    clabel = geometry.point_scalar(grid, cfield, ccomp)[0]
    colors = transfer_colors(volume, grid, cfield, ccomp, tm.scalars[clabel])
    obj = add_surface_object(volume, tm, f"{volume.name} isosurface", colors, opacity,
                             {"pbvr_source": "isosurface", "pbvr_color_field": clabel,
                              "pbvr_field": label})
    obj["pbvr_values"] = [float(v) for v in vals]
    return obj


SEED_TYPES = [
    ("LINE", "Line", "Evenly spaced points on a segment through the centre along the direction"),
    ("PLANE", "Plane", "A square grid of points across the direction (the plane's normal)"),
    ("SPHERE", "Sphere", "Random points in a ball (reproducible from the seed)"),
    ("CELLS", "Random Cells", "Centroids of randomly chosen cells"),
    ("OBJECT", "Object", "The vertices of another object (a mesh or point cloud)"),
]


def seed_points(volume, seed_type: str = "LINE", count: int = 100, center=(0.0, 0.0, 0.0),
                direction=(1.0, 0.0, 0.0), size: float = 0.0, seed_object=None, seed: int = 0) -> np.ndarray:
    """Seeds in mesh coordinates. ``center`` is in the volume's local coordinates (0 = the mesh
    centre); ``size`` is the line length, the plane's edge or the sphere's diameter (0: half the
    box diagonal for lines and planes, a quarter for spheres)."""
    grid = volume_grid(volume)
    b = np.array(grid.bounds, dtype=np.float64).reshape(3, 2)
    diag = float(np.linalg.norm(b[:, 1] - b[:, 0])) or 1.0
    c = np.asarray(center, np.float64) + _center(volume)
    d = np.asarray(direction, np.float64)
    if seed_type in ("LINE", "PLANE") and not np.linalg.norm(d) > 0:
        raise PBVRError("the seed direction must not be zero")
    if seed_type == "LINE":
        half = 0.5 * (size or 0.5 * diag) * d / np.linalg.norm(d)
        return geometry.line_seeds(c - half, c + half, count)
    if seed_type == "PLANE":
        return geometry.plane_seeds(c, d, size or 0.5 * diag, count)
    if seed_type == "SPHERE":
        return geometry.sphere_seeds(c, 0.5 * (size or 0.25 * diag), count, seed=seed)
    if seed_type == "CELLS":
        return geometry.cell_seeds(grid, count, seed=seed)
    if seed_type == "OBJECT":
        obj = bpy.data.objects.get(seed_object) if isinstance(seed_object, str) else seed_object
        if obj is None:
            raise PBVRError(f"no seed object {seed_object!r}")
        world = _object_points(obj)
        inv = np.array(volume.matrix_world.inverted(), dtype=np.float64)
        return world @ inv[:3, :3].T + inv[:3, 3] + _center(volume)
    raise PBVRError(f"unknown seed type {seed_type!r}; use {', '.join(t[0] for t in SEED_TYPES)}")


def _object_points(obj) -> np.ndarray:
    """An object's points in world coordinates (mesh vertices or point-cloud points)."""
    data = obj.data
    if obj.type == "MESH":
        p = np.empty(3 * len(data.vertices), np.float32)
        data.vertices.foreach_get("co", p)
    elif obj.type == "POINTCLOUD":
        p = np.empty(3 * len(data.points), np.float32)
        data.attributes["position"].data.foreach_get("vector", p)
    else:
        raise PBVRError(f"seed object {obj.name!r} is a {obj.type.lower()}; use a mesh or point cloud")
    if p.size == 0:
        raise PBVRError(f"seed object {obj.name!r} has no points")
    m = np.array(obj.matrix_world, dtype=np.float64)
    return p.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]


def _default_field(grid, counts, what: str) -> str:
    names = geometry.fields_with_components(grid, counts)
    if not names:
        raise PBVRError(f"the mesh has no {what} field ({'/'.join(map(str, counts))} components)")
    return names[0]


def _line_colors(volume, grid, lines, cfield, ccomp) -> tuple[str, np.ndarray]:
    label, values = geometry.scalar_of(lines.attributes[cfield], cfield, ccomp)
    return label, transfer_colors(volume, grid, cfield, ccomp, values)


def _fields_for(grid, cfield) -> list[str]:
    names = list(grid.point_data.keys())
    return names + ([cfield] if cfield not in names else [])


def streamlines_object(volume, vector_field: str = "", seeds=None, *, integrator: str = "RK45",
                       direction: str = "both", initial_step: float = 0.2, min_step: float = 0.01,
                       max_step: float = 0.5, max_length: float = 0.0, max_steps: int = 2000,
                       terminal_speed: float = 1e-12, locator: str = "cell", color_field: str = "",
                       color_component: str = "", tube_radius: float = 0.0, line_width: float = 2.0,
                       opacity: float = 1.0):
    """Streamlines of ``vector_field`` (default: the first 3-component field) from ``seeds``
    (mesh coordinates; default: 100 seeds on a line through the centre) as a Curve object."""
    grid = volume_grid(volume)
    vector_field = vector_field or _default_field(grid, (3,), "vector")
    if seeds is None:
        seeds = seed_points(volume, "LINE", 100)
    cfield, ccomp = color_field_of(volume, color_field, color_component)
    geometry.point_scalar(grid, cfield, ccomp)  # fail on a bad colour field before integrating
    lines = geometry.streamlines(grid, vector_field, seeds, integrator=integrator,
                  direction=direction, initial_step=initial_step, min_step=min_step, max_step=max_step,
                  max_length=max_length or None, max_steps=max_steps, terminal_speed=terminal_speed,
                  locator=locator, fields=_fields_for(grid, cfield))
    return _seeded_lines_object(volume, grid, lines, "streamline", f"where {vector_field!r} is non-zero", seeds,
                                (cfield, ccomp), opacity, line_width, tube_radius, {"pbvr_field": vector_field})


def hyperstreamlines_object(volume, tensor_field: str = "", seeds=None, eigen: str = "major", *,
                            direction: str = "both", step_length: float = 0.2, max_length: float = 0.0,
                            max_steps: int = 2000, degenerate_tolerance: float = 1e-3,
                            color_field: str = "", color_component: str = "", tube_radius: float = 0.0,
                            line_width: float = 2.0, opacity: float = 1.0, progress=None):
    """Lines along the ``eigen`` eigenvector of ``tensor_field`` (default: the first 6/9-component
    field) from ``seeds`` (mesh coordinates) as a Curve object; colour by default: the volume's field."""
    grid = volume_grid(volume)
    tensor_field = tensor_field or _default_field(grid, (6, 9), "tensor")
    if seeds is None:
        seeds = seed_points(volume, "LINE", 100)
    cfield, ccomp = color_field_of(volume, color_field, color_component)
    geometry.point_scalar(grid, cfield, ccomp)
    lines = geometry.hyperstreamlines(grid, tensor_field, seeds, eigen.lower(), direction=direction,
                  step_length=step_length, max_length=max_length or None, max_steps=max_steps,
                  degenerate_tolerance=degenerate_tolerance, fields=_fields_for(grid, cfield),
                  progress=progress)
    return _seeded_lines_object(volume, grid, lines, "hyperstreamline",
                                f"at a non-degenerate point of {tensor_field!r}", seeds, (cfield, ccomp), opacity,
                                line_width, tube_radius, {"pbvr_field": tensor_field, "pbvr_eigen": eigen.lower()})


def _seeded_lines_object(volume, grid, lines, kind: str, where: str, seeds, color, opacity, line_width, tube_radius,
                         props: dict):
    """The Curve object of ``lines`` traced from ``seeds`` (``kind``: streamline, hyperstreamline),
    coloured by ``color`` (field, component); an error saying ``where`` the seeds found nothing."""
    if lines.n_lines == 0:
        raise PBVRError(f"no {kind}: none of the {len(seeds)} seeds is inside the mesh {where}")
    label, colors = _line_colors(volume, grid, lines, *color)
    obj = add_lines_object(volume, lines, f"{volume.name} {kind}s", colors, opacity, line_width, tube_radius,
                           {"pbvr_source": f"{kind}s", "pbvr_color_field": label, **props})
    obj["pbvr_seed_count"] = int(len(seeds))
    return obj


# -- time series: surfaces and lines that follow the frame's step --------------------------------
_RECIPES: dict = {}  # pbvr_recipe["kind"] -> the unrecorded function that makes such an object


def _recorded(fn):
    """Record on the object ``fn`` makes how it was made (its arguments but the volume, seeds as
    arrays of numbers) and the step it shows, for :func:`follow_frame`."""
    sig = inspect.signature(fn)
    _RECIPES[fn.__name__] = fn

    @functools.wraps(fn)
    def wrapper(volume, *args, **kwargs):
        obj = fn(volume, *args, **kwargs)
        bound = sig.bind(volume, *args, **kwargs)
        kw = {k: (np.asarray(v, np.float64).tolist() if k == "seeds" and v is not None else v)
              for k, v in bound.arguments.items() if k not in ("volume", "progress")}
        obj["pbvr_recipe"] = json.dumps({"kind": fn.__name__, "kwargs": kw},
                                        default=lambda v: np.asarray(v).tolist())  # numpy values
        step = volumes.volume_step(volume.pbvr_volume)
        obj["pbvr_step"] = -1 if step is None else int(step)
        return obj

    return wrapper


boundary_surface_object = _recorded(boundary_surface_object)
isosurface_object = _recorded(isosurface_object)
streamlines_object = _recorded(streamlines_object)
hyperstreamlines_object = _recorded(hyperstreamlines_object)


def _step_data(obj, volume, step: int):
    """The data block of ``obj`` at ``step``: the kept one, or made from the recipe now (an empty
    one where the recipe finds nothing at this step)."""
    kept = dict(obj.get("pbvr_step_data", {}))
    pool = bpy.data.meshes if obj.type == "MESH" else bpy.data.curves
    name = kept.get(str(step))
    if name and name in pool:
        return pool[name]
    recipe = json.loads(obj["pbvr_recipe"])
    kw = dict(recipe["kwargs"])
    if kw.get("seeds") is not None:
        kw["seeds"] = np.asarray(kw["seeds"], np.float64)
    try:
        made = _RECIPES[recipe["kind"]](volume, **kw)
    except PBVRError as exc:  # nothing at this step: an empty object, and why on the console
        print(f"PBVR: {obj.name} at step {step}: {exc}")
        data = bpy.data.meshes.new(obj.name) if obj.type == "MESH" else bpy.data.curves.new(obj.name, "CURVE")
    else:
        data = made.data
        bpy.data.objects.remove(made)
        for m in list(data.materials):  # the object's own materials are kept, not the new one's
            if m is not None and m.users == 1:
                bpy.data.materials.remove(m)
        data.materials.clear()
    for m in obj.data.materials:
        data.materials.append(m)
    if obj.type != "MESH":
        for attr in ("dimensions", "bevel_depth", "bevel_resolution", "use_fill_caps"):
            setattr(data, attr, getattr(obj.data, attr))
    data.name = f"{obj.name} step {step}"
    return data


def follow_frame(scene) -> int:
    """Give every surface or line object of a series volume the geometry of the step the scene's
    current frame shows; the number of objects that changed."""
    changed = 0
    for obj in list(scene.objects):
        if "pbvr_recipe" not in obj or not volumes.is_volume(obj.parent):
            continue
        volume = obj.parent
        step = volumes.volume_step(volume.pbvr_volume, scene.frame_current)
        if step is None or step == obj.get("pbvr_step", -1):
            continue
        old = obj.data
        kept = dict(obj.get("pbvr_step_data", {}))
        kept[str(obj.get("pbvr_step", -1))] = old.name
        old.use_fake_user = True  # kept for its step while another step shows
        with about(obj.name):
            data = _step_data(obj, volume, step)
        data.use_fake_user = True
        kept[str(step)] = data.name
        obj.data = data
        obj["pbvr_step"], obj["pbvr_step_data"] = int(step), kept
        changed += 1
    return changed


@bpy.app.handlers.persistent
def _on_frame_change(scene, depsgraph=None):
    follow_frame(scene)


def register():
    app_handlers.add("frame_change_pre", _on_frame_change)


def unregister():
    app_handlers.remove("frame_change_pre", _on_frame_change)
