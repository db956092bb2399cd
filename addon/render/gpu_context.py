"""Run a function inside a GPU context without a scene to render (tests, benchmarks, scripts).

Blender's ``gpu`` module works in background mode only inside ``RenderEngine.render()`` of an
engine with ``bl_use_gpu_context = True`` (BLENDER_NOTES.md). :func:`run` renders a scratch scene
(4×4 pixels, a camera and nothing else) with such an engine, whose ``render()`` calls the function,
and hands back its result or its exception. The user's scene is not touched.
"""
from __future__ import annotations

import bpy

_CALL: dict = {}


class PBVRGPUContextEngine(bpy.types.RenderEngine):
    bl_idname = "PBVR_GPU_CONTEXT"
    bl_label = "PBVR GPU context"
    bl_use_gpu_context = True
    bl_use_preview = False

    def render(self, depsgraph):
        fn = _CALL.pop("fn", None)
        if fn is None:
            return
        _CALL["engine"] = self
        try:
            _CALL["result"] = fn()
        except BaseException as exc:  # handed back to run()
            _CALL["error"] = exc
        finally:
            _CALL.pop("engine", None)


def current_engine():
    """The RenderEngine whose render() runs the function of :func:`run` (None outside it): for
    tests that call engine methods such as ``bind_display_space_shader``."""
    return _CALL.get("engine")


def run(fn):
    """fn() in a GPU context; returns its result or raises its exception."""
    if not PBVRGPUContextEngine.is_registered:
        bpy.utils.register_class(PBVRGPUContextEngine)
    scene = bpy.data.scenes.get("PBVR GPU context") or bpy.data.scenes.new("PBVR GPU context")
    if scene.camera is None:
        cam = bpy.data.objects.new("PBVR GPU context camera", bpy.data.cameras.new("PBVR GPU context camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
    scene.render.engine = PBVRGPUContextEngine.bl_idname
    scene.render.resolution_x = scene.render.resolution_y = 4
    scene.render.resolution_percentage = 100
    _CALL.clear()
    _CALL["fn"] = fn
    bpy.ops.render.render(scene=scene.name)
    if "error" in _CALL:
        raise _CALL.pop("error")
    if "result" not in _CALL:
        raise RuntimeError("the GPU context render did not run")
    return _CALL.pop("result")
