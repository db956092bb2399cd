"""The camera and the light from Blender: the scene camera as a core Camera (and back), the render
size, objects as a depsgraph evaluates them, and the light direction."""
from __future__ import annotations

import math

import bpy
import numpy as np

from ..core import camera as camera_mod
from ..core.errors import PBVRError


PANORAMA_TYPES = {"EQUIRECTANGULAR": "equirectangular", "FISHEYE_EQUIDISTANT": "fisheye_equidistant",
                  "FISHEYE_EQUISOLID": "fisheye_equisolid"}  # Blender's panorama types the core draws
CLIP_START_MIN = 1e-6
CLIP_END_MAX = 1e30


def render_size(scene) -> tuple[int, int]:
    r = scene.render
    return (max(1, int(r.resolution_x * r.resolution_percentage / 100)),
            max(1, int(r.resolution_y * r.resolution_percentage / 100)))


def evaluated(obj, depsgraph=None):
    """``obj`` as the depsgraph evaluates it (its animated transform and data at the depsgraph's
    frame), or ``obj`` itself without one. An animation render (``-a``) moves only the evaluated
    copies, not the original objects."""
    return obj.evaluated_get(depsgraph) if depsgraph is not None and obj is not None else obj


def camera_from_blender(scene, width: int | None = None, height: int | None = None,
                        depsgraph=None, eye=None, panorama: bool = False) -> camera_mod.Camera:
    """The scene camera as a core Camera (world space; fov and ortho scale along the width), as
    evaluated in ``depsgraph`` if given: Blender's view plane (sensor fit, lens shift, pixel
    aspect, as Cycles reads them) and its clipping range. ``eye``: (model matrix, shift_x) of one
    view of a stereo render, as the render engine gives them for its active view
    (``RenderEngine.camera_model_matrix`` and ``camera_shift_x``: Blender's convergence mode,
    interocular and convergence distances and pivot), in place of the camera's own. ``panorama``:
    a panoramic camera (equirectangular, equidistant or equisolid fisheye) as a core panoramic
    Camera (without, the render paths' reading: a perspective one, which camera_warnings names)."""
    cam = evaluated(scene.camera, depsgraph)
    if cam is None:
        raise PBVRError("the scene has no camera")
    w0, h0 = render_size(scene)
    w, h = width or w0, height or h0
    m = np.array(cam.matrix_world if eye is None else eye[0], dtype=np.float64)
    pos = m[:3, 3]
    forward = -m[:3, 2] / np.linalg.norm(m[:3, 2])
    up = m[:3, 1] / np.linalg.norm(m[:3, 1])
    d, r = cam.data, scene.render
    ycor = r.pixel_aspect_y / r.pixel_aspect_x  # a pixel's height / width
    # Blender's view plane: the fitted dimension (width, or height × ycor) spans the sensor (or the
    # orthographic scale); the shift is in units of that dimension
    fit = d.sensor_fit
    horizontal = fit == "HORIZONTAL" or (fit == "AUTO" and r.pixel_aspect_x * w >= r.pixel_aspect_y * h)
    viewfac = w if horizontal else ycor * h
    shift_x = d.shift_x if eye is None else float(eye[1])
    extra = dict(width=w, height=h, shift_x=shift_x * viewfac / w, shift_y=d.shift_y * viewfac / w,
                 pixel_aspect=ycor, clip_start=max(float(d.clip_start), 0.0), clip_end=float(d.clip_end))
    if panorama and d.type == "PANO" and d.panorama_type in PANORAMA_TYPES:
        return camera_mod.Camera("pano", pos, pos + forward, up, width=w, height=h, pixel_aspect=ycor,
                                 panorama=PANORAMA_TYPES[d.panorama_type], fisheye_fov=float(d.fisheye_fov),
                                 fisheye_lens=float(d.fisheye_lens), sensor_width=float(
                                     d.sensor_height if fit == "VERTICAL" else d.sensor_width) * w / viewfac,
                                 longitude_min=float(d.longitude_min), longitude_max=float(d.longitude_max),
                                 latitude_min=float(d.latitude_min), latitude_max=float(d.latitude_max))
    if d.type == "ORTHO":
        return camera_mod.Camera("ortho", pos, pos + forward, up, ortho_scale=d.ortho_scale * w / viewfac, **extra)
    sensor = d.sensor_height if fit == "VERTICAL" else d.sensor_width
    tan_half = sensor * w / (2.0 * d.lens * viewfac)
    fov = math.degrees(2.0 * math.atan(tan_half))
    return camera_mod.Camera("persp", pos, pos + forward, up, fov_deg=fov, **extra)


def lens_from_blender(scene, depsgraph=None) -> camera_mod.Lens | None:
    """The scene camera's depth of field as a core Lens (Cycles' reading: aperture radius
    lens·10⁻³ / (2·f-stop) scene units, blades, rotation, ratio; the focus object's view depth or
    the focus distance), or None without depth of field or for a camera that is not perspective."""
    obj = evaluated(scene.camera, depsgraph)
    if obj is None or obj.type != "CAMERA":
        return None
    d = obj.data
    dof = getattr(d, "dof", None)
    if dof is None or not dof.use_dof or d.type != "PERSP":
        return None
    radius = d.lens * 1e-3 / (2.0 * max(float(dof.aperture_fstop), 1e-5))
    focus = float(dof.focus_distance)
    if dof.focus_object is not None:
        m = np.array(obj.matrix_world, dtype=np.float64)
        target = np.array(evaluated(dof.focus_object, depsgraph).matrix_world, dtype=np.float64)[:3, 3]
        axis = m[:3, 2] / np.linalg.norm(m[:3, 2])
        focus = abs(float(axis @ (target - m[:3, 3])))
    return camera_mod.Lens(radius, max(focus, 1e-6), blades=int(dof.aperture_blades),
                           rotation=float(dof.aperture_rotation), ratio=float(dof.aperture_ratio))


def camera_warnings(scene, depsgraph=None, method: str = "opbr") -> list[str]:
    """One line for each setting of the scene camera (as ``depsgraph`` evaluates it) and render that
    PBVR does not draw, so that such a render says how it differs instead of being silently wrong.
    ``method``: the render's volume method (depth of field is drawn by the particles only)."""
    obj = evaluated(scene.camera, depsgraph)
    if obj is None or obj.type != "CAMERA":
        return []
    d, r = obj.data, scene.render
    out = []
    if d.type == "PANO" and d.panorama_type not in PANORAMA_TYPES:
        name = d.bl_rna.properties["panorama_type"].enum_items[d.panorama_type].name
        out.append(f"Panoramic camera ({name}) drawn as a perspective one: the image is not the panorama "
                   "(Equirectangular and the equidistant and equisolid fisheyes are drawn)")
    elif d.type == "PANO" and getattr(scene, "pbvr", None) is not None and scene.pbvr.method.lower() != "opbr":
        out.append("Panoramic cameras are drawn by the Particles method: the I-PBR and hybrid methods are not used")
    if getattr(d, "dof", None) is not None and d.dof.use_dof:
        if d.type != "PERSP":
            out.append("Depth of field is rendered for perspective cameras only: the image is in focus everywhere")
        elif method != "opbr":
            out.append("Depth of field is not rendered by the I-PBR and hybrid methods: the image is in focus "
                       "everywhere (use the Particles method)")
    if r.use_motion_blur:
        out.append("Motion blur is not rendered: the image is the frame's instant")
    if r.use_multiview and r.views_format != "STEREO_3D":
        out.append("Multiview with a camera per view is not rendered: every view shows the scene camera")
    elif r.use_multiview and d.type == "PANO":
        out.append("Stereo panoramas are rendered from two eye points, not as spherical stereo")
    return out


def set_scene_camera(scene, cam: camera_mod.Camera, offset=None):
    """Create (or reuse) the scene camera from a core Camera; ``offset`` is subtracted (recentring)."""
    from mathutils import Matrix

    off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
    obj = scene.camera
    if obj is None or obj.type != "CAMERA":
        data = bpy.data.cameras.new("PBVR Camera")
        obj = bpy.data.objects.new("PBVR Camera", data)
        scene.collection.objects.link(obj)
        scene.camera = obj
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = cam.right, cam.true_up, -cam.forward
    m[:3, 3] = cam.position - off
    obj.matrix_world = Matrix(m.tolist())
    d = obj.data
    d.sensor_fit = "HORIZONTAL"  # the shift is then in image widths, as the core's
    if cam.type == "ortho":
        d.type = "ORTHO"
        d.ortho_scale = cam.ortho_scale
    elif cam.type == "pano":
        d.type = "PANO"
        d.panorama_type = {v: k for k, v in PANORAMA_TYPES.items()}[cam.panorama]
        d.fisheye_fov, d.fisheye_lens, d.sensor_width = cam.fisheye_fov, cam.fisheye_lens, cam.sensor_width
        d.longitude_min, d.longitude_max = cam.longitude_min, cam.longitude_max
        d.latitude_min, d.latitude_max = cam.latitude_min, cam.latitude_max
    else:
        d.type = "PERSP"
        d.angle = math.radians(cam.fov_deg)
    d.shift_x, d.shift_y = cam.shift_x, cam.shift_y
    # Blender's clipping range starts at 10⁻⁶ at least; an unbounded end is as far as it goes
    d.clip_start = max(cam.clip_start, CLIP_START_MIN)
    d.clip_end = min(cam.clip_end, CLIP_END_MAX)
    scene.render.resolution_x, scene.render.resolution_y = cam.width, cam.height
    scene.render.resolution_percentage = 100
    pa = cam.pixel_aspect  # each of Blender's two is at least 1
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = (1.0, pa) if pa >= 1.0 else (1.0 / pa, 1.0)
    return obj


def light_direction(scene, cam: camera_mod.Camera, depsgraph=None) -> np.ndarray:
    """Unit vector towards the light: the first visible sun, else a headlight from the camera."""
    for o in scene.objects:
        if o.type == "LIGHT" and o.data.type == "SUN" and not o.hide_render:
            z = np.array(evaluated(o, depsgraph).matrix_world, dtype=np.float64)[:3, 2]
            return z / np.linalg.norm(z)
    return -cam.forward
