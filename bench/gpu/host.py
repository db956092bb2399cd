"""The Blender host of the streaming kernels (addon/render/ensemble.py) on a moderngl EGL context.

:func:`setup` creates the context, installs the ``gpu``/``mathutils`` stand-ins of gpu_shim.py and
loads the repository's ``addon`` folder as a package under an alias (the folder on a GPU machine
need not be called pbvr, and ``addon/__init__.py``'s parent package, which registers the Blender
add-on, is never imported). Only numpy-only modules come in: ``ensemble`` → ``gpu_renderer``,
``core.{streaming, cells, mesh, colormaps, transfer_function, camera, accumulation, sampling}``;
:func:`setup` fails if bpy, pyvista or vtk were pulled in.
"""
from __future__ import annotations

import importlib
import os
import sys
import types

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ADDON_DIR = os.path.join(ROOT, "addon")
SHADER_DIR = os.path.join(ROOT, "gpu_shaders")
ALIAS = "pbvr_gpu_bench_addon"

sys.path.insert(0, HERE)
import gpu_shim  # noqa: E402


class Host:
    """ctx, the ensemble module, the core modules (as attributes) and the GL strings."""

    def __init__(self, ctx, ensemble, core: dict):
        self.ctx, self.ensemble = ctx, ensemble
        for k, v in core.items():
            setattr(self, k, v)
        i = ctx.info
        self.renderer = str(i.get("GL_RENDERER", "?"))
        self.vendor = str(i.get("GL_VENDOR", "?"))
        self.version = str(i.get("GL_VERSION", "?"))
        self.max_texture_size = int(i.get("GL_MAX_TEXTURE_SIZE", 0))

    @property
    def software(self) -> bool:
        r = self.renderer.lower()
        return any(k in r for k in ("llvmpipe", "softpipe", "swrast", "lavapipe", "software"))


def create_context(require: int = 430):
    import moderngl

    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=require)
    except Exception as first:  # glcontext finds libGL/libEGL with ctypes.util.find_library: try the sonames
        ctx = None
        for libgl in ("libGL.so.1", "libOpenGL.so.0"):
            try:
                ctx = moderngl.create_standalone_context(backend="egl", require=require, libgl=libgl,
                                                         libegl="libEGL.so.1")
                break
            except Exception:
                continue
        if ctx is None:
            raise first
    try:
        ctx.gc_mode = "auto"  # textures the host drops (offsets per dispatch) are freed
    except AttributeError:
        pass
    return ctx


def load_addon():
    if ALIAS not in sys.modules:
        pkg = types.ModuleType(ALIAS)
        pkg.__path__ = [ADDON_DIR]
        pkg.__file__ = os.path.join(ADDON_DIR, "__init__.py")
        pkg.__package__ = ALIAS
        sys.modules[ALIAS] = pkg
    ensemble = importlib.import_module(f"{ALIAS}.render.ensemble")
    core = {name: importlib.import_module(f"{ALIAS}.core.{name}")
            for name in ("cells", "mesh", "colormaps", "transfer_function", "streaming", "camera")}
    heavy = [m for m in ("bpy", "pyvista", "vtk", "vtkmodules") if m in sys.modules]
    if heavy:
        raise RuntimeError(f"loading addon/render/ensemble.py pulled in {', '.join(heavy)}")
    return ensemble, core


def setup() -> Host:
    ctx = create_context()
    gpu_shim.install(ctx, SHADER_DIR)
    ensemble, core = load_addon()
    return Host(ctx, ensemble, core)
