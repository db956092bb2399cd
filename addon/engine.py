"""The PBVR render engine: F12, ``bpy.ops.render.render()`` and ``blender -b file.blend -f 1``.

``bl_use_gpu_context = True`` is what makes Blender's ``gpu`` module usable inside ``render()``
in background mode. The engine gathers the volumes, gets their particles (cache, point cloud or
fresh generation: no Blender data is created inside a render), runs the GPU repetition loop and
writes the Combined, Depth and "PBVR Error" passes.
"""
from __future__ import annotations

import time

import bpy
import numpy as np

from . import api, gpu_renderer
from .core import sampling

ERROR_PASS = "PBVR Error"
NO_HIT_Z = 1.0e10  # Blender's background depth in render results (EXR files get +inf)


class PBVRRenderEngine(bpy.types.RenderEngine):
    bl_idname = "PBVR"
    bl_label = "PBVR"
    bl_use_gpu_context = True
    bl_use_preview = False
    bl_use_postprocess = True

    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        self.register_pass(scene, renderlayer, "Depth", 1, "Z", "VALUE")
        self.register_pass(scene, renderlayer, ERROR_PASS, 4, "RGBA", "COLOR")

    def render(self, depsgraph):
        scene = depsgraph.scene.original if hasattr(depsgraph.scene, "original") else depsgraph.scene
        api.LAST_ERROR.pop(scene.name, None)
        try:
            image = render_scene(scene, depsgraph, progress=self.update_progress, cancelled=self.test_break,
                                 status=lambda msg: self.update_stats("PBVR", msg))
        except (api.PBVRError, sampling.ParticleBudgetError) as exc:
            api.LAST_ERROR[scene.name] = str(exc)
            self.report({"ERROR"}, str(exc))
            return
        except (gpu_renderer.RenderCancelled, KeyboardInterrupt) as exc:
            # nothing was written to the scene: particles live in the cache, results only on success
            api.LAST_ERROR[scene.name] = "interrupted" if isinstance(exc, KeyboardInterrupt) else "render cancelled"
            return
        except Exception as exc:  # a bug, not a user error: say so instead of "no image"
            import traceback

            traceback.print_exc()
            api.LAST_ERROR[scene.name] = f"internal error in the PBVR render: {type(exc).__name__}: {exc}"
            self.report({"ERROR"}, api.LAST_ERROR[scene.name])
            return
        api.LAST_RESULT[scene.name] = image
        h, w = image.height, image.width
        result = self.begin_result(0, 0, w, h)
        layer = result.layers[0]
        # render results are bottom-up; the EnsembleImage is top-down
        layer.passes["Combined"].rect = image.rgba[::-1].reshape(-1, 4)
        z = np.where(np.isfinite(image.depth), image.depth, NO_HIT_Z).astype(np.float32)
        try:
            layer.passes["Depth"].rect = z[::-1].reshape(-1, 1)
        except KeyError:
            pass
        try:
            layer.passes[ERROR_PASS].rect = image.error[::-1].reshape(-1, 4)
        except KeyError:
            pass
        self.end_result(result)


def render_scene(scene, depsgraph=None, progress=None, cancelled=None, status=None):
    """Everything one render does, in a GPU context: particles, the GPU loop, the EnsembleImage."""
    from . import scene_geometry

    settings = scene.pbvr
    vols = api.volumes(scene)
    cam = api.camera_from_blender(scene)
    view = cam.view_matrix()
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    surfaces, counts = scene_geometry.collect(depsgraph, scene, cam, view, settings.subpixel_level)
    if not vols and not surfaces:
        raise api.PBVRError("nothing to render: import a volume first (PBVR > Import Volume)")
    light_world = api.light_direction(scene, cam)
    draws, gen_s, n_particles, radii = [], 0.0, 0, []
    near_far = []
    lr = settings.repetition_level
    for i, obj in enumerate(vols):
        if status:
            status(f"particles for {obj.name}")
        p, sampler, dt = api.particles_for(
            obj, scene, cam,
            progress=(lambda f, i=i: progress(0.5 * (i + f) / len(vols))) if progress else None)
        gen_s += dt
        n_particles += p.count
        radii.append(p.radius)
        m = np.array(obj.matrix_world, dtype=np.float64)
        rot = m[:3, :3]
        light_obj = np.linalg.solve(rot, light_world) if abs(np.linalg.det(rot)) > 0 else light_world
        light_obj = light_obj / (np.linalg.norm(light_obj) or 1.0)

        def more(k, sampler=sampler, seed=settings.seed, block=max(8, lr // 2)):
            return sampler.generate(range(k, k + block), seed=seed)

        draws.append(gpu_renderer.VolumeDraw(p, view @ m, light_obj, more=more))
        draws[-1].upload(p)
        mesh = api.volume_mesh(obj.pbvr_volume, scene.frame_current)
        local = mesh.bounds - api.volume_center(obj.pbvr_volume, mesh)
        corners = np.array([[local[a][0], local[b][1], local[c][2]] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        world = corners @ m[:3, :3].T + m[:3, 3]
        near_far.append(cam.clip_range(np.array([world.min(0), world.max(0)])))
    for sf in surfaces:
        p = sf.positions @ sf.model_view[:3, :3].T + sf.model_view[:3, 3]  # view space
        depth = -p[:, 2]
        near_far.append((float(depth.min()), float(depth.max())))
    near = min(n for n, _ in near_far)
    far = max(f for _, f in near_far)
    far = far + 0.01 * abs(far) + 1e-9
    if cam.type == "persp":
        near = max(near - 0.01 * abs(near), far * 1e-5)
    else:  # nothing behind the camera plane is seen, as for the reference's rays (t ≥ 0)
        near = max(near - 0.01 * (far - near), 0.0)
    if not radii:
        radii = [1.0]
    if len(set(radii)) > 1:
        # one radius per draw call would be easy; one uniform keeps the shader state minimal
        raise api.PBVRError("volumes with different particle radii: set one Particle Radius for the scene")
    if status:
        status(f"{n_particles:,} particles, rendering")
    t0 = time.perf_counter()
    image, stats = gpu_renderer.render_ensemble(
        draws, cam, near, far, settings.repetition_level, settings.subpixel_level, radii[0],
        shading=settings.shading.lower(), target_error=settings.target_error,
        max_repetitions=settings.max_repetitions,
        progress=(lambda f: progress(0.5 + 0.5 * f)) if progress else None, cancelled=cancelled,
        surfaces=surfaces, light_view=view[:3, :3] @ light_world, seed=settings.seed)
    render_s = time.perf_counter() - t0
    image.meta.update({
        "renderer": "pbvr", "repetition_level": stats.repetitions, "subpixel_level": settings.subpixel_level,
        "particle_radius": float(radii[0]), "particles": int(stats.particles_drawn), "seed": settings.seed,
        "generate_s": gen_s, "render_s": render_s, "per_repetition_s": stats.per_repetition_s,
        "rms_error": stats.rms_error, "target_error": settings.target_error,
        "reached_target": bool(stats.reached_target), "shading": settings.shading.lower(),
        "depth": "view z (distance along the camera axis)", **counts,
    })
    if progress:
        progress(1.0)
    return image


def _compatible_panels():
    """Blender's own panels that make sense with this engine (output, dimensions, camera...)."""
    wanted = ("RENDER_PT_format", "RENDER_PT_frame_range", "RENDER_PT_output", "RENDER_PT_encoding",
              "RENDER_PT_stamp", "RENDER_PT_post_processing", "DATA_PT_camera", "DATA_PT_lens",
              "DATA_PT_camera_display", "DATA_PT_light", "DATA_PT_context_light", "DATA_PT_sunlight",
              "RENDER_PT_dimensions", "RENDER_PT_format_presets", "RENDER_PT_time_stretching")
    for name in wanted:
        panel = getattr(bpy.types, name, None)
        if panel is not None and hasattr(panel, "COMPAT_ENGINES"):
            yield panel


def register():
    bpy.utils.register_class(PBVRRenderEngine)
    for panel in _compatible_panels():
        panel.COMPAT_ENGINES.add(PBVRRenderEngine.bl_idname)


def unregister():
    for panel in _compatible_panels():
        panel.COMPAT_ENGINES.discard(PBVRRenderEngine.bl_idname)
    bpy.utils.unregister_class(PBVRRenderEngine)
