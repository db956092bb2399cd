"""Path-traced PBVR in Cycles.

A volume's particles for Lr repetitions together (a Poisson process of Lr times the one-repetition
density ρ) are stored as a PointCloud that Cycles renders as spheres of radius r, with a material
that mixes a Transparent BSDF (weight 1 − 1/Lr) with the transfer-function colour (weight 1/Lr) as
an Emission (the unshaded or Lambert look of the PBVR engine) or a Diffuse BSDF (lit scenes). The
colour (the 'pbvr_color' attribute: emission colour or albedo) is the TF's, scene-linear, as Cycles
takes it.

Why it is exact. Along one ray the parent particles crossed are N ~ Poisson(Lr·T), T = ∫ρπr² dt
the optical depth of the PBVR model. Cycles weights the transparent closure by 1 − p (p = 1/Lr)
at each crossing (in diffuse mode it picks the transparent closure with probability 1 − p, the
same in expectation), so a ray's transmittance is (1 − p)^N and E[(1 − p)^N] = exp(−Lr·T·p) =
e^−T; the emission of the crossing at t is weighted by p·(1 − p)^N(0,t), whose expectation is
ρπr²·c(t)·e^−T(t) dt (Campbell/Slivnyak): the emission–absorption integral, the thinning theorem
per path. Shadow rays attenuate the same way, so shadows are the volume's e^−T too. What Cycles'
samples average out is the pixel filter and the lights; the particle set itself is one draw, so
the image keeps a particle-set variance that no sample count removes: Var(E[X | set]), which for a
pixel's alpha is e^−2T(e^{T/Lr} − 1) ≈ e^−2T·T/Lr, less than the e^−T(1 − e^−T)/Lr of Lr
independent PBVR repetitions. Estimate it from renders with other seeds (``seed`` draws the
particles and seeds Cycles).

Transparent bounces. A path that meets its transparent-bounce limit B is cut off; its remaining
contribution is at most the probability that it is still going after B crossings, which is
bounded two ways: (1 − p)^B (B transparent events in a row), and P(N > B) for N ~ Poisson(Lr·T_max),
T_max = τ_max·(the box diagonal), the largest optical depth any straight ray through the volume can
collect. B is the smallest bound that makes either ≤ ``epsilon`` (default 1e-4, about the PBVR
engine's optical-depth cut e^−9.5), within Cycles' hard limit of 1024; past it the setup warns with
the bias bound it reaches. Paths that scatter (diffuse mode) share one transparent-bounce count
over their segments, so shadow rays after many crossings get fewer: the warning's bound is for
camera and first shadow rays.

The Cycles settings made exact: no adaptive sampling, no denoising, no clamping, no glossy
filter, transparent bounces with no Russian roulette (min = max), a fixed seed.
"""
from __future__ import annotations

import math
import os
import tempfile
import time

import bpy
import numpy as np

from ..scene import app_handlers, clip_objects, compat, particle_store, pointcloud, camera as scene_camera, volumes
from . import rendering
from ..core import camera as camera_mod
from ..core import sampling
from ..core.clipping import filter_particles
from ..core.errors import PBVRError

EPSILON = 1e-4  # truncation bias bound per path that the transparent bounces are chosen for
MAX_TRANSPARENT_BOUNCES = 1024  # Cycles' hard maximum of transparent_max_bounces
LOOKS = ("EMISSION", "DIFFUSE")
TAG = "pbvr_cycles"  # custom property on the point clouds this module makes


def poisson_quantile(mean: float, epsilon: float, limit: int = MAX_TRANSPARENT_BOUNCES) -> int | None:
    """The smallest B with P(N > B) ≤ epsilon for N ~ Poisson(mean), or None when B > limit."""
    if mean <= 0:
        return 0
    logp = -mean  # log P(N = 0)
    cdf = 0.0
    for k in range(limit + 1):
        if k:
            logp += math.log(mean) - math.log(k)
        cdf += math.exp(logp)
        if 1.0 - cdf <= epsilon:
            return k
    return None


def transparent_bounces(lr: int, max_optical_depth: float, epsilon: float = EPSILON) -> dict:
    """Transparent bounces B for Lr and the largest optical depth a ray can collect (see the module
    docstring), with both bounds, the bias bound reached at the chosen B and whether it is cut."""
    p = 1.0 / lr
    mean = lr * max_optical_depth
    if lr == 1:
        geometric = 1  # every particle is opaque: the first crossing ends the path
    else:
        geometric = int(math.ceil(math.log(epsilon) / math.log1p(-p)))
    poisson = poisson_quantile(mean, epsilon)
    needed = min(geometric, poisson) if poisson is not None else geometric
    bounces = max(1, min(needed, MAX_TRANSPARENT_BOUNCES))
    bias = (1.0 - p) ** bounces if lr > 1 else 0.0
    if poisson is None or poisson > bounces:  # the Poisson tail at B, when it is the tighter one
        tail = _poisson_tail(mean, bounces)
        bias = min(bias, tail)
    else:
        bias = min(bias, epsilon)
    return {"bounces": bounces, "needed": needed, "geometric_bound": geometric, "poisson_bound": poisson,
            "max_expected_crossings": mean, "truncation_bias_bound": bias,
            "truncated": needed > MAX_TRANSPARENT_BOUNCES}


def _poisson_tail(mean: float, b: int) -> float:
    if mean <= 0:
        return 0.0
    logp, cdf = -mean, 0.0
    for k in range(b + 1):
        if k:
            logp += math.log(mean) - math.log(k)
        cdf += math.exp(logp)
    return max(0.0, 1.0 - cdf)


def cycles_radius(obj, scene, cam: camera_mod.Camera, depsgraph=None) -> float:
    """r in the volume's local units: the volume's or the scene's Particle Radius when set, else half
    a pixel of the Cycles camera at the volume (auto_radius at the render size, Ls = 1)."""
    r = particle_store.radius_setting(obj, scene)
    if r > 0:
        return r
    return particle_store.auto_local_radius(obj, scene, cam, 1, depsgraph)


def _material(name: str, lr: int, look: str, light_local=None):
    """Transparent (1 − 1/Lr) mixed with the 'pbvr_color' attribute as Emission or Diffuse (1/Lr). With
    ``light_local`` (a unit vector in the volume's frame) the emission strength is the PBVR engine's
    Lambert factor 0.25 + 0.75·|n·l| of the 'normal' attribute (1 where the normal is 0)."""
    mat = bpy.data.materials.new(name)
    nt = compat.material_node_tree(mat)
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 1.0 / lr
    transparent = nt.nodes.new("ShaderNodeBsdfTransparent")
    transparent.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    color = nt.nodes.new("ShaderNodeAttribute")
    color.attribute_type, color.attribute_name = "GEOMETRY", "pbvr_color"
    if look == "EMISSION":
        shader = nt.nodes.new("ShaderNodeEmission")
        shader.inputs["Strength"].default_value = 1.0
        if light_local is not None:
            normal = nt.nodes.new("ShaderNodeAttribute")
            normal.attribute_type, normal.attribute_name = "GEOMETRY", "normal"
            dot = nt.nodes.new("ShaderNodeVectorMath")
            dot.operation = "DOT_PRODUCT"
            dot.inputs[1].default_value = [float(v) for v in light_local]
            length = nt.nodes.new("ShaderNodeVectorMath")
            length.operation = "LENGTH"
            nt.links.new(normal.outputs["Vector"], dot.inputs[0])
            nt.links.new(normal.outputs["Vector"], length.inputs[0])
            absolute = nt.nodes.new("ShaderNodeMath")
            absolute.operation = "ABSOLUTE"
            nt.links.new(dot.outputs["Value"], absolute.inputs[0])
            lam = nt.nodes.new("ShaderNodeMath")
            lam.operation = "MULTIPLY_ADD"
            lam.use_clamp = False
            nt.links.new(absolute.outputs[0], lam.inputs[0])
            lam.inputs[1].default_value, lam.inputs[2].default_value = 0.75, 0.25
            # unit normals (or 0: unshaded, factor 1): length 0 → 1, length 1 → the Lambert factor
            zero = nt.nodes.new("ShaderNodeMath")
            zero.operation = "LESS_THAN"
            zero.inputs[1].default_value = 0.5
            nt.links.new(length.outputs["Value"], zero.inputs[0])
            pick = nt.nodes.new("ShaderNodeMath")
            pick.operation = "MAXIMUM"
            nt.links.new(lam.outputs[0], pick.inputs[0])
            nt.links.new(zero.outputs[0], pick.inputs[1])
            nt.links.new(pick.outputs[0], shader.inputs["Strength"])
    else:
        shader = nt.nodes.new("ShaderNodeBsdfDiffuse")
    nt.links.new(color.outputs["Color"], shader.inputs["Color"])
    nt.links.new(transparent.outputs[0], mix.inputs[1])
    nt.links.new(shader.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    if hasattr(mat, "emission_sampling"):
        mat.emission_sampling = "NONE"  # the particles are not lights for other objects
    mat[TAG] = True
    return mat


def remove_cycles_particles(obj) -> None:
    """Remove the Cycles point clouds (and their materials) made for the volume ``obj``."""
    for child in list(obj.children):
        if child.get(TAG):
            data = child.data
            mats = [m for m in getattr(data, "materials", []) if m is not None]
            bpy.data.objects.remove(child)
            compat.remove_data(data)
            for m in mats:
                if m.users == 0:
                    bpy.data.materials.remove(m)


def setup(scene=None, lr: int | None = None, samples: int = 16, seed: int | None = None,
          look: str = "EMISSION", shading: str | None = None, pixel_filter: str = "box",
          epsilon: float = EPSILON, film_transparent: bool = True, progress=None, depsgraph=None,
          per_frame: bool = True) -> dict:
    """Set the scene up for path-traced PBVR in Cycles: for every PBVR volume a point cloud of its
    particles for Lr repetitions together (radius: :func:`cycles_radius`; clip objects applied),
    the mixed material, and the Cycles settings (samples, seed, transparent bounces, pixel filter,
    exactness switches). ``pixel_filter``: "box", Cycles' one-pixel box (its Box filter has no
    width), the limit of the PBVR engine's Ls×Ls box filter; or "center", the pixel-centre ray
    (a Gaussian of 0.01 px), the PBVR engine's Ls = 1 and the reference's rays. Lr and the seed default to the scene's
    PBVR settings, shading (EMISSION look only: NONE or LAMBERT, a headlight or the scene's sun)
    too. Returns a report (particles, radius, bounces, bias bound, warnings).

    ``depsgraph``: take the camera, the sun, the volumes and clip objects as it evaluates them (an
    animation render's own). ``per_frame``: an animation render (``-a``) runs this set-up again at
    every frame with the same settings (:func:`_on_frame`: the step of a series, moved cameras and
    volumes, keyframed TFs), so each frame equals the still render of that frame."""
    scene = scene or bpy.context.scene
    look = look.upper()
    if look not in LOOKS:
        raise PBVRError(f"look must be one of {', '.join(LOOKS)}, not {look!r}")
    lr = int(lr or scene.pbvr.repetition_level)
    seed = int(scene.pbvr.seed if seed is None else seed)
    shading = (shading or scene.pbvr.shading).upper()
    if pixel_filter not in ("box", "center"):
        raise PBVRError(f"pixel filter must be box or center, not {pixel_filter!r}")
    if lr < 1 or samples < 1:
        raise PBVRError(f"Lr and the sample count must be ≥ 1, not {lr} and {samples}")
    vols = volumes.volumes(scene)
    if not vols:
        raise PBVRError("no PBVR volume to render: import one first")
    if depsgraph is None:
        for layer in scene.view_layers:  # objects just made or moved from a script: their matrix_world
            layer.update()
    cam = scene_camera.camera_from_blender(scene, depsgraph=depsgraph)
    t0 = time.perf_counter()
    total, radii, max_depth, warnings = 0, [], 0.0, []
    for i, obj in enumerate(vols):
        mesh, field, tf = volumes.volume_inputs(obj, scene.frame_current)
        center = volumes.volume_center(obj.pbvr_volume, mesh)
        radius = cycles_radius(obj, scene, cam, depsgraph)
        sampler = sampling.ParticleSampler(mesh, field, tf, radius, center=center)
        sampler.check_budget(lr, scene.pbvr.max_particles or sampling.default_particle_budget())
        p = sampler.generate(range(lr), seed=seed,
                             progress=(lambda f, i=i: progress((i + f) / len(vols))) if progress else None)
        m = np.array(scene_camera.evaluated(obj, depsgraph).matrix_world, dtype=np.float64)
        p = _clip(scene, p, m, depsgraph)
        # the longest optical depth of a straight ray: the largest extinction over the box diagonal
        try:
            tau_max = float(tf.extinction_from_alpha(tf.max_alpha(*map(float, field.range))))
        except (TypeError, ValueError):
            tau_max = tf.max_extinction
        if not math.isfinite(tau_max):
            tau_max = tf.max_extinction
        diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
        max_depth = max(max_depth, tau_max * diag)
        remove_cycles_particles(obj)
        pc_obj = pointcloud.pointcloud_from_arrays(f"{obj.name} cycles particles",
                                             p.positions if p.count else np.zeros((0, 3)), scene.collection)
        pc = pc_obj.data
        if p.count:
            pointcloud.set_attribute(pc, "value", "FLOAT", p.values)
            # Cycles' Attribute node reads nothing from an attribute named 'color' (checked in bpy
            # 5.0.1; 'normal' reads fine), hence pbvr_color
            pointcloud.set_attribute(pc, "normal", "FLOAT_VECTOR", p.normals)
            pointcloud.set_attribute(pc, "pbvr_color", "FLOAT_COLOR", np.column_stack([p.colors, np.ones(p.count, np.float32)]))
            pointcloud.set_attribute(pc, "repetition", "INT", p.repetition.astype(np.int32))
            pointcloud.set_attribute(pc, "radius", "FLOAT", np.full(p.count, p.radius, np.float32))
        light_local = None
        if look == "EMISSION" and shading == "LAMBERT":
            l_world = scene_camera.light_direction(scene, cam, depsgraph)
            v = m[:3, :3].T @ l_world  # uniform scale: the local frame's light direction
            light_local = v / np.linalg.norm(v)
        compat.set_points_material(pc_obj, _material(f"{obj.name} PBVR Cycles", lr, look, light_local))
        pc_obj.parent = obj
        pc_obj[TAG] = True
        pc_obj["pbvr_radius"] = float(p.radius)
        pc_obj["pbvr_repetition_level"] = lr
        pc_obj.hide_render = False
        total += p.count
        radii.append(p.radius)
    b = transparent_bounces(lr, max_depth, epsilon)
    if b["truncated"]:
        warnings.append(f"Lr = {lr} needs {b['needed']} transparent bounces for a truncation bias ≤ {epsilon:g}; "
                        f"Cycles allows {MAX_TRANSPARENT_BOUNCES}: paths may be cut, bias ≤ "
                        f"{b['truncation_bias_bound']:.3g} (use Lr ≤ {int(-MAX_TRANSPARENT_BOUNCES / math.log(epsilon))})")
    _settings(scene, samples, seed, b["bounces"], pixel_filter, film_transparent, look)
    report = {"renderer": "cycles", "look": look.lower(), "shading": shading.lower() if look == "EMISSION" else "lit",
              "lr": lr, "samples": samples, "seed": seed, "particles": total,
              "radius": float(radii[0]) if radii else 0.0, "transparent_bounces": b["bounces"],
              "bounces_needed": b["needed"], "max_expected_crossings": round(b["max_expected_crossings"], 3),
              "truncation_bias_bound": b["truncation_bias_bound"], "pixel_filter": pixel_filter,
              "pointcloud_bytes": total * (12 + 4 + 12 + 16 + 4 + 4), "generate_s": time.perf_counter() - t0,
              "warnings": warnings}
    scene["pbvr_cycles_report"] = {k: v for k, v in report.items() if k != "warnings"}
    scene["pbvr_cycles_setup"] = {"lr": lr, "samples": int(samples), "seed": seed, "look": look, "shading": shading,
                                  "pixel_filter": pixel_filter, "epsilon": float(epsilon),
                                  "film_transparent": bool(film_transparent), "per_frame": bool(per_frame),
                                  "frame": int(scene.frame_current)}
    return report


@bpy.app.handlers.persistent
def _on_frame(scene, depsgraph=None):
    """frame_change_post: in an animation render (its depsgraph is in RENDER mode) of a scene set up
    by :func:`setup` with per_frame, the set-up again for this frame, as that depsgraph evaluates
    the camera, sun, volumes and clip objects (the originals do not move in an animation render)."""
    args = scene.get("pbvr_cycles_setup")
    if not args or not args.get("per_frame") or scene.render.engine != "CYCLES":
        return
    if depsgraph is None or getattr(depsgraph, "mode", "") != "RENDER":
        return
    a = dict(args)
    setup(scene, lr=a["lr"], samples=a["samples"], seed=a["seed"], look=a["look"], shading=a["shading"],
          pixel_filter=a["pixel_filter"], epsilon=a["epsilon"], film_transparent=a["film_transparent"],
          depsgraph=depsgraph)


def register():
    app_handlers.add("frame_change_post", _on_frame)


def unregister():
    app_handlers.remove("frame_change_post", _on_frame)


def _clip(scene, p, m, depsgraph=None):
    region = clip_objects.scene_region(scene, depsgraph)
    return filter_particles(p, region.transformed(m) if region else None)


def _settings(scene, samples, seed, bounces, pixel_filter, film_transparent, look) -> None:
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed) % 2147483647
    c.use_animated_seed = False
    c.transparent_max_bounces = c.min_transparent_bounces = int(bounces)  # no roulette on crossings
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    c.blur_glossy = 0.0
    if pixel_filter == "box":
        c.pixel_filter_type = "BOX"  # one pixel whatever filter_width says (checked)
    else:
        c.pixel_filter_type, c.filter_width = "GAUSSIAN", 0.01  # the pixel-centre ray
    scene.render.film_transparent = bool(film_transparent)
    if look == "EMISSION":  # the PBVR engine's look: linear colours, the Standard transform
        rendering.set_view_transform(scene)


def render(scene=None, filepath: str | None = None):
    """Render the scene with Cycles (after :func:`setup`) and return the linear premultiplied
    RGBA (h, w, 4) float32, rows top-down, with the render time."""
    import OpenEXR

    scene = scene or bpy.context.scene
    r = scene.render
    st = r.image_settings
    old = (r.filepath, st.file_format, st.color_depth, st.color_mode)
    with tempfile.TemporaryDirectory() as tmp:
        path = filepath or os.path.join(tmp, "cycles.exr")
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_depth = "32"
        r.image_settings.color_mode = "RGBA"
        r.filepath = path
        t0 = time.perf_counter()
        try:
            bpy.ops.render.render(write_still=True)
        finally:
            r.filepath = old[0]
        dt = time.perf_counter() - t0
        with OpenEXR.File(path, separate_channels=True) as f:
            ch = f.channels()
            rgba = np.stack([np.asarray(ch[k].pixels, dtype=np.float32) for k in "RGBA"], axis=-1)
    for name, value in zip(("file_format", "color_depth", "color_mode"), old[1:]):
        try:  # the scene's own output settings back
            setattr(st, name, value)
        except (TypeError, ValueError):
            pass
    return rgba, dt
