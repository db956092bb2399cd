"""The PBVR render engine: F12, ``bpy.ops.render.render()`` and ``blender -b file.blend -f 1``.

``bl_use_gpu_context = True`` is what makes Blender's ``gpu`` module usable inside ``render()``
in background mode. The engine gathers the volumes, gets their particles (cache, point cloud or
fresh generation: no Blender data is created inside a render), runs the GPU repetition loop and
writes the Combined, Depth and "PBVR Error" passes.
"""
from __future__ import annotations

import math
import time

import bpy
import numpy as np

from . import denoise, gpu_renderer, rendering, viewport
from ..scene import camera as scene_camera, render_state, volumes
from . import frame as frame_mod
from ..core import errors
from .frame import Frame, prepare_frame, render_scene, streaming_renderer  # noqa: F401  (engine.render_scene, ...)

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
        if scene is not None and frame_mod.wants_features(scene):  # the denoiser's passes (addon/render/denoise.py)
            self.register_pass(scene, renderlayer, denoise.ALBEDO_PASS, 3, "RGB", "COLOR")
            self.register_pass(scene, renderlayer, denoise.NORMAL_PASS, 3, "XYZ", "VECTOR")

    # -- the viewport (Rendered shading): addon/render/viewport.py -----------------------------------------
    def view_update(self, context, depsgraph):
        scene = depsgraph.scene.original if hasattr(depsgraph.scene, "original") else depsgraph.scene
        viewport.on_depsgraph_update(_viewport_session(self), scene, depsgraph.updates)

    def view_draw(self, context, depsgraph):
        import gpu
        from gpu_extras.presets import draw_texture_2d

        session = _viewport_session(self)
        scene = depsgraph.scene.original if hasattr(depsgraph.scene, "original") else depsgraph.scene
        region = context.region
        try:
            cam = viewport.region_camera(context.region_data, region.width, region.height)
            session.data_changed(scene)  # properties set from Python tag no depsgraph update
            session.sync(scene, depsgraph, cam)
            session.step(scene)
            image = session.image()
        except Exception as exc:  # shown in the viewport's status, never a traceback per redraw
            msg = errors.user_message(exc) or errors.internal_message(exc, "the PBVR viewport")
            session.renderer, session.message = None, msg
            self.update_stats("PBVR", msg)
            return
        self.update_stats("PBVR", session.status(scene))
        if image is None:
            return
        rgba = viewport.upscale(image.rgba, region.width, region.height)[::-1]  # GPU rows are bottom-up
        tex = gpu.types.GPUTexture((region.width, region.height), format="RGBA16F",
                                   data=gpu.types.Buffer("FLOAT", rgba.size, np.ascontiguousarray(rgba, np.float32).ravel()))
        gpu.state.blend_set("ALPHA_PREMULT")
        self.bind_display_space_shader(scene)
        draw_texture_2d(tex, (0, 0), region.width, region.height)
        self.unbind_display_space_shader()
        gpu.state.blend_set("NONE")
        if session.needs_redraw(scene):
            self.tag_redraw()

    def render(self, depsgraph):
        scene = depsgraph.scene.original if hasattr(depsgraph.scene, "original") else depsgraph.scene
        render_state.STATE.begin(scene.name)
        hook = render_state.STATE.progress_hook  # the command line's progress bar (None in Blender)

        def progress(fraction):
            self.update_progress(fraction)
            if hook is not None:
                hook(fraction, None)

        def status(msg):
            self.update_stats("PBVR", msg)
            if hook is not None:
                hook(None, msg)

        try:
            with volumes.evaluated_in(depsgraph):  # TFs (ramp, curve, settings) as evaluated at this frame
                rendering.check_legend(scene)  # a legend that cannot fit stops the render before it runs
                images = {}
                views = self._views(scene)  # [""] without multiview, else the result's views (left, right)
                for i, name in enumerate(views):
                    eye = self._eye(scene, name) if name else None
                    n, share = len(views), (lambda f, i=i: progress((i + f) / len(views)))
                    image = frame_mod.render_scene(scene, depsgraph, progress=share if n > 1 else progress,
                                                   cancelled=self.test_break, status=status, eye=eye, view_index=i)
                    rendering.add_legend(scene, image)  # the colour legend into Combined, when the scene asks for it
                    if name:
                        image.meta["view"] = name
                    images[name] = image
        except (gpu_renderer.RenderCancelled, KeyboardInterrupt) as exc:
            # nothing was written to the scene: particles live in the cache, results only on success
            render_state.STATE.fail(scene.name, "interrupted" if isinstance(exc, KeyboardInterrupt) else "render cancelled")
            return
        except Exception as exc:  # a user error (core/errors.py) is reported; a bug is said to be one
            msg = errors.user_message(exc)
            if msg is None:
                import traceback

                traceback.print_exc()
                msg = errors.internal_message(exc, "the PBVR render")
            render_state.STATE.fail(scene.name, msg)
            self.report({"ERROR"}, msg)
            return
        first = next(iter(images.values()))
        render_state.STATE.succeed(scene.name, first, views=images if len(images) > 1 else None)
        for warning in first.meta.get("warnings", ()):
            self.report({"WARNING"}, warning)
        for name, image in images.items():
            self._write(image, name)

    def _views(self, scene) -> list[str]:
        """The views this render draws: Blender's views of the render result with multiview on
        (Stereo 3D: left and right), else the one unnamed view."""
        if not scene.render.use_multiview:
            return [""]
        w, h = scene_camera.render_size(scene)
        probe = self.begin_result(0, 0, w, h)
        names = [v.name for v in probe.views]
        self.end_result(probe, cancel=True, do_merge_results=False)
        return names or [""]

    def _eye(self, scene, name: str):
        """The scene camera's (model matrix, shift_x) for view ``name``, as Blender computes them for
        the active view (the convergence mode, interocular and convergence distances, pivot)."""
        self.active_view_set(name)
        m = self.camera_model_matrix(scene.camera, use_spherical_stereo=False)
        return np.array(m, dtype=np.float64), float(self.camera_shift_x(scene.camera, use_spherical_stereo=False))

    def _write(self, image, view: str = "") -> None:
        """The image's passes into the render result (of view ``view``)."""
        h, w = image.height, image.width
        result = self.begin_result(0, 0, w, h, view=view)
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
        if image.features is not None:
            for name, key in ((denoise.ALBEDO_PASS, "albedo"), (denoise.NORMAL_PASS, "normal")):
                try:
                    layer.passes[name].rect = np.ascontiguousarray(image.features[key][::-1, :, :3]).reshape(-1, 3)
                except KeyError:
                    pass
        self.end_result(result)


def _viewport_session(engine):
    """The engine instance's viewport session (Blender makes one engine instance per viewport)."""
    if getattr(engine, "_session", None) is None:
        engine._session = viewport.ViewportSession()
    return engine._session


def _compatible_panels():
    """Blender's own panels that make sense with this engine (output, dimensions, camera, colour
    management: the render is scene-linear and shown through the scene's view transform)."""
    wanted = ("RENDER_PT_format", "RENDER_PT_frame_range", "RENDER_PT_output", "RENDER_PT_encoding",
              "RENDER_PT_stamp", "RENDER_PT_post_processing", "DATA_PT_camera", "DATA_PT_lens",
              "DATA_PT_camera_display", "DATA_PT_light", "DATA_PT_context_light", "DATA_PT_sunlight",
              "RENDER_PT_dimensions", "RENDER_PT_format_presets", "RENDER_PT_time_stretching",
              "RENDER_PT_color_management", "RENDER_PT_color_management_curves",
              "RENDER_PT_color_management_white_balance", "RENDER_PT_color_management_working_space",
              "RENDER_PT_color_management_advanced", "RENDER_PT_output_color_management")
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
