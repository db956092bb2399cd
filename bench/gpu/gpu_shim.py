"""Blender's ``gpu`` and ``mathutils`` modules, the part addon/render/ensemble.py uses, on moderngl.

With :func:`install`, ``import gpu`` and ``import mathutils`` inside addon/render/ensemble.py get these
stand-ins, so the harness runs the Blender host code itself (``EnsembleRenderer``: its passes, their
order, dispatch sizes, texture slots, uniform values and the exact-id re-run) on an EGL context,
and the GLSL is the project's own files as ensemble.py assembles them. What differs from Blender is
only how the interface is declared: a ``GPUShaderCreateInfo`` becomes GLSL text here, as
Blender's OpenGL backend does it —

- ``sampler(slot, type, name)``        -> ``layout(binding = slot) uniform sampler2D name;``
- ``image(slot, fmt, type, name, q)``  -> ``layout(binding = slot, fmt) uniform [readonly|writeonly] image2D name;``
- ``push_constant(type, name)``        -> ``uniform type name;`` (what push constants are on OpenGL)
- ``define(k, v)``                     -> ``#define k v`` ahead of the declarations;

and every ``gpu.compute.dispatch`` is followed by the barrier Blender's Python dispatch issues
(``GPU_BARRIER_TEXTURE_FETCH | GPU_BARRIER_SHADER_IMAGE_ACCESS``, gpu_py_compute.cc); texture
reads, clears and uploads are preceded by a texture-update barrier. Anything of the API not emulated raises
NotImplementedError with its name, so a new call in ensemble.py shows up here at once.

Optional instrumentation: :data:`STATS` counts dispatches per kernel and, while ``timing`` is on,
times every dispatch alone (:func:`collect_timing`).
"""
from __future__ import annotations

import sys
import time
import types

import numpy as np

_CTX = None
DISPATCH_BARRIER = 0x08 | 0x20  # GL_TEXTURE_FETCH_BARRIER_BIT | GL_SHADER_IMAGE_ACCESS_BARRIER_BIT
UPDATE_BARRIER = 0x100  # GL_TEXTURE_UPDATE_BARRIER_BIT
_PROGRAMS = {}
SHADER_DIR = ""  # set by install(): names the kernels in STATS
STATS = {"dispatches": {}, "timing": False, "pending": []}

_SAMPLER = {"FLOAT_2D": "sampler2D", "UINT_2D": "usampler2D", "INT_2D": "isampler2D"}
_IMAGE = {"FLOAT_2D": "image2D", "UINT_2D": "uimage2D", "INT_2D": "iimage2D"}
_PUSH = {"MAT4": "mat4", "MAT3": "mat3", "VEC4": "vec4", "VEC3": "vec3", "VEC2": "vec2", "FLOAT": "float",
         "IVEC4": "ivec4", "IVEC3": "ivec3", "IVEC2": "ivec2", "INT": "int", "UINT": "uint", "BOOL": "bool"}
# texture format -> (components, moderngl dtype, numpy dtype)
_FORMATS = {"R32UI": (1, "u4", np.uint32), "R32I": (1, "i4", np.int32), "R32F": (1, "f4", np.float32),
            "RG32F": (2, "f4", np.float32), "RGBA32F": (4, "f4", np.float32), "RGBA16F": (4, "f2", np.float16)}
_BUFFER_TYPES = {"FLOAT": np.float32, "UINT": np.uint32, "INT": np.int32, "UBYTE": np.uint8}


def _not_emulated(module: str):
    def getattr_(name):
        raise NotImplementedError(f"bench/gpu/gpu_shim.py does not emulate {module}.{name}")
    return getattr_


def context():
    if _CTX is None:
        raise RuntimeError("gpu_shim.install(ctx) first")
    return _CTX


# -- gpu.types ---------------------------------------------------------------------------------------
class Buffer:
    """gpu.types.Buffer: a typed array with settable ``dimensions``; numpy reads it via __array__."""

    def __init__(self, format: str, dimensions, data=None):
        dt = _BUFFER_TYPES[format]
        shape = (dimensions,) if isinstance(dimensions, int) else tuple(dimensions)
        if data is None:
            self._a = np.zeros(shape, dtype=dt)
        else:
            self._a = np.ascontiguousarray(np.asarray(data, dtype=dt)).reshape(shape)
        self.format = format

    @property
    def dimensions(self):
        return list(self._a.shape)

    @dimensions.setter
    def dimensions(self, value):
        shape = (value,) if isinstance(value, int) else tuple(value)
        self._a = self._a.reshape(shape)

    def __array__(self, dtype=None, copy=None):
        return self._a if dtype is None else self._a.astype(dtype, copy=False)

    def __len__(self):
        return len(self._a)

    def to_list(self):
        return self._a.tolist()


class GPUTexture:
    """gpu.types.GPUTexture(size, format=..., data=Buffer): a 2-D moderngl texture, nearest filtering."""

    def __init__(self, size, layers=0, is_cubemap=False, format="RGBA8", data=None):
        import moderngl

        if layers or is_cubemap:
            raise NotImplementedError("gpu_shim: GPUTexture layers/cubemaps")
        if format not in _FORMATS:
            raise NotImplementedError(f"gpu_shim: texture format {format}")
        self.width, self.height = int(size[0]), int(size[1])
        self.format = format
        comp, dt, self._np = _FORMATS[format]
        raw = None
        if data is not None:
            raw = np.ascontiguousarray(np.asarray(data), dtype=self._np).tobytes()
        self._tex = context().texture((self.width, self.height), comp, raw, dtype=dt)
        self._tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._tex.repeat_x = self._tex.repeat_y = False
        self.components = comp

    def clear(self, format="FLOAT", value=(0.0, 0.0, 0.0, 1.0)):
        v = np.asarray(value, dtype=self._np).ravel()
        row = np.resize(v, self.components) if len(v) != self.components else v
        context().memory_barrier(UPDATE_BARRIER)
        self._tex.write(np.broadcast_to(row, (self.height, self.width, self.components)).astype(self._np).tobytes())

    def read(self):
        context().memory_barrier(UPDATE_BARRIER)
        a = np.frombuffer(self._tex.read(), dtype=self._np).reshape(self.height, self.width, self.components)
        fmt = {np.float32: "FLOAT", np.uint32: "UINT", np.int32: "INT"}.get(self._np, "FLOAT")
        return Buffer(fmt, list(a.shape), a)

    @property
    def nbytes(self) -> int:
        return self.width * self.height * self.components * np.dtype(self._np).itemsize

    def release(self):
        if self._tex is not None:
            self._tex.release()
            self._tex = None

    def __del__(self):
        try:
            self.release()
        except Exception:
            pass


class GPUShaderCreateInfo:
    def __init__(self):
        self.defines, self.samplers, self.images, self.push = [], [], [], []
        self.local = (1, 1, 1)
        self.compute = None

    def define(self, key, value=""):
        self.defines.append((key, value))

    def sampler(self, slot, type, name):
        self.samplers.append((int(slot), type, name))

    def image(self, slot, format, type, name, qualifiers=frozenset({"READ", "WRITE"})):
        self.images.append((int(slot), format, type, name, frozenset(qualifiers)))

    def push_constant(self, type, name, size=0):
        if size:
            raise NotImplementedError("gpu_shim: push-constant arrays")
        self.push.append((type, name))

    def local_group_size(self, x, y=1, z=1):
        self.local = (int(x), int(y), int(z))

    def compute_source(self, source):
        self.compute = source

    def __getattr__(self, name):
        raise NotImplementedError(f"bench/gpu/gpu_shim.py does not emulate GPUShaderCreateInfo.{name}")

    def glsl(self) -> str:
        lx, ly, lz = self.local
        lines = ["#version 430", f"layout(local_size_x = {lx}, local_size_y = {ly}, local_size_z = {lz}) in;"]
        lines += [f"#define {k} {v}" for k, v in self.defines]
        for slot, typ, name in self.samplers:
            lines.append(f"layout(binding = {slot}) uniform {_SAMPLER[typ]} {name};")
        for slot, fmt, typ, name, q in self.images:
            access = "" if q >= {"READ", "WRITE"} else ("writeonly " if "WRITE" in q else "readonly ")
            lines.append(f"layout(binding = {slot}, {fmt.lower()}) uniform {access}{_IMAGE[typ]} {name};")
        for typ, name in self.push:
            lines.append(f"uniform {_PUSH[typ]} {name};")
        return "\n".join(lines) + "\n" + self.compute + "\n"


def _kernel_name(source: str) -> str:
    """The kernel file (gpu_shaders/*_comp.glsl) that ``source`` ends with, else "compute"."""
    import glob
    import os

    for path in sorted(glob.glob(os.path.join(SHADER_DIR, "*_comp.glsl"))):
        with open(path) as f:
            body = f.read()
        if body and source.rstrip().endswith(body.rstrip()):
            return os.path.basename(path)[:-len("_comp.glsl")]
    return "compute"


class GPUShader:
    def __init__(self, info: GPUShaderCreateInfo, name: str = ""):
        self.info = info
        self.source = info.glsl()
        self.name = name
        key = (id(context()), self.source)
        if key not in _PROGRAMS:  # one program per source: EnsembleRenderer compiles its kernels per render
            _PROGRAMS[key] = context().compute_shader(self.source)
        self.prog = _PROGRAMS[key]
        self._samplers = {n: s for s, _, n in info.samplers}
        self._images = {n: (s, q) for s, _, _, n, q in info.images}
        self._push = {n: t for t, n in info.push}

    def bind(self):
        pass

    def uniform_sampler(self, name, texture):
        texture._tex.use(location=self._samplers[name])

    def image(self, name, texture):
        slot, q = self._images[name]
        texture._tex.bind_to_image(slot, read="READ" in q, write="WRITE" in q)

    def _member(self, name):
        if name not in self._push:
            raise KeyError(f"gpu_shim: {name} is no push constant of this shader")
        try:
            return self.prog[name]
        except KeyError:  # declared but optimised away by the GLSL compiler
            return None

    def uniform_int(self, name, value):
        m = self._member(name)
        if m is not None:
            m.value = int(value) if np.isscalar(value) else tuple(int(v) for v in value)

    def uniform_float(self, name, value):
        m = self._member(name)
        if m is None:
            return
        if isinstance(value, Matrix):  # rows -> GL's column-major
            m.write(np.asarray(value._m, dtype=np.float32).T.tobytes())
        elif np.isscalar(value):
            m.value = float(value)
        else:
            m.value = tuple(float(v) for v in value)

    def __getattr__(self, name):
        raise NotImplementedError(f"bench/gpu/gpu_shim.py does not emulate GPUShader.{name}")


def _create_from_info(info: GPUShaderCreateInfo) -> GPUShader:
    return GPUShader(info, _kernel_name(info.compute or ""))


def _dispatch(shader: GPUShader, x, y, z=1):
    ctx = context()
    name = shader.name
    STATS["dispatches"][name] = STATS["dispatches"].get(name, 0) + 1
    if STATS["timing"]:  # serialised: finish, then the dispatch inside a time query, then finish
        ctx.finish()
        t0 = time.perf_counter()
        q = ctx.query(time=True)
        with q:
            shader.prog.run(int(x), int(y), int(z))
            ctx.memory_barrier(DISPATCH_BARRIER)
        ctx.finish()
        STATS["pending"].append((name, q, time.perf_counter() - t0))
    else:
        shader.prog.run(int(x), int(y), int(z))
        ctx.memory_barrier(DISPATCH_BARRIER)


def collect_timing() -> tuple[dict, str]:
    """Per-kernel seconds of the timed dispatches since reset_stats(): GL time-elapsed queries, or
    wall time around each finished dispatch where the driver's queries read 0 (llvmpipe)."""
    gl, wall = {}, {}
    for name, q, w in STATS["pending"]:
        gl[name] = gl.get(name, 0.0) + q.elapsed * 1e-9
        wall[name] = wall.get(name, 0.0) + w
    STATS["pending"] = []
    if sum(gl.values()) > 0.01 * sum(wall.values()):
        return gl, "GL time-elapsed queries"
    return wall, "wall time around each finished dispatch (the driver's time queries read 0)"


def reset_stats():
    STATS["dispatches"], STATS["pending"] = {}, []


# -- mathutils ---------------------------------------------------------------------------------------
class Matrix:
    def __init__(self, rows=None):
        self._m = np.eye(4) if rows is None else np.asarray(rows, dtype=np.float64)

    def __getitem__(self, i):
        return self._m[i]


def install(ctx, shader_dir: str = "") -> None:
    """Put the stand-ins into sys.modules as ``gpu`` and ``mathutils`` (refuses if real ones are there)."""
    global _CTX, SHADER_DIR
    SHADER_DIR = shader_dir
    for name in ("gpu", "mathutils"):
        mod = sys.modules.get(name)
        if mod is not None and not getattr(mod, "__pbvr_shim__", False):
            raise RuntimeError(f"a real {name} module is loaded: the shim would shadow it")
    _CTX = ctx
    gpu = types.ModuleType("gpu")
    gpu.__pbvr_shim__ = True
    gpu.types = types.ModuleType("gpu.types")
    gpu.types.Buffer, gpu.types.GPUTexture, gpu.types.GPUShaderCreateInfo = Buffer, GPUTexture, GPUShaderCreateInfo
    gpu.types.__getattr__ = _not_emulated("gpu.types")
    gpu.shader = types.ModuleType("gpu.shader")
    gpu.shader.create_from_info = _create_from_info
    gpu.shader.unbind = lambda: None  # each dispatch here uses its shader's own program
    gpu.shader.__getattr__ = _not_emulated("gpu.shader")
    gpu.compute = types.ModuleType("gpu.compute")
    gpu.compute.dispatch = _dispatch
    gpu.compute.__getattr__ = _not_emulated("gpu.compute")
    gpu.capabilities = types.ModuleType("gpu.capabilities")
    gpu.capabilities.max_texture_size_get = lambda: int(ctx.info["GL_MAX_TEXTURE_SIZE"])
    gpu.capabilities.max_work_group_count_get = lambda i: int(ctx.info["GL_MAX_COMPUTE_WORK_GROUP_COUNT"][i])
    gpu.capabilities.__getattr__ = _not_emulated("gpu.capabilities")
    gpu.platform = types.ModuleType("gpu.platform")
    gpu.platform.backend_type_get = lambda: "OPENGL"
    gpu.platform.renderer_get = lambda: ctx.info.get("GL_RENDERER", "?")
    gpu.platform.vendor_get = lambda: ctx.info.get("GL_VENDOR", "?")
    gpu.platform.version_get = lambda: ctx.info.get("GL_VERSION", "?")
    gpu.platform.__getattr__ = _not_emulated("gpu.platform")
    gpu.__getattr__ = _not_emulated("gpu")
    mathutils = types.ModuleType("mathutils")
    mathutils.__pbvr_shim__ = True
    mathutils.Matrix = Matrix
    mathutils.__getattr__ = _not_emulated("mathutils")
    sys.modules["gpu"] = gpu
    for sub in ("types", "shader", "compute", "capabilities", "platform"):
        sys.modules[f"gpu.{sub}"] = getattr(gpu, sub)
    sys.modules["mathutils"] = mathutils
