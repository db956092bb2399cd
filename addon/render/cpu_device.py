"""Which device renders the streaming path: the GPU's kernels or the CPU engine (core/cpu_engine.py).

``auto`` takes the CPU engine where the GPU is a software rasteriser (Mesa's llvmpipe, lavapipe or
softpipe, SwiftShader, Microsoft Basic Render Driver) and the scene is one the engine renders, the GPU
otherwise; ``gpu`` and ``cpu`` ask for one (``cpu`` is an error where the engine cannot render the
scene, never a silent fallback). The choice and its reason go into the render's meta (``device``,
``device_reason``: the EXR header's ``pbvr.device``, ``pbvr.device_reason``).

The setting is the scene's Device (``scene.pbvr.device``, ``--device``); the environment variable
``PBVR_DEVICE`` (auto, gpu, cpu), where set, overrides it, so that scripts and tests pick it
without touching the scene. :class:`CpuRenderer` gives the CPU engine the interface of
``ensemble.EnsembleRenderer`` that ``engine.py`` uses; :func:`view_tables` builds the per-camera
tables compiled for both devices.
"""
from __future__ import annotations

import os
import time

from ..core import cpu_engine, streaming
from ..core.errors import PBVRError
from .gpu_renderer import RenderCancelled, RenderStats

DEVICES = ("auto", "gpu", "cpu")
SOFTWARE_RENDERERS = ("llvmpipe", "lavapipe", "softpipe", "swiftshader", "microsoft basic render driver")
ENV = "PBVR_DEVICE"


def use_extension_cache(package: str) -> str | None:
    """Keep the CPU engine's compiled kernels in the extension's user folder (``numba/``), unless
    NUMBA_CACHE_DIR is set; where the package is not an installed extension (a legacy add-on, bpy
    as a Python module), the per-user folder of cpu_engine.default_cache_dir. The folder, or None."""
    if os.environ.get(cpu_engine.CACHE_ENV):
        return os.environ[cpu_engine.CACHE_ENV]
    try:
        import bpy

        path = bpy.utils.extension_path_user(package, path="numba", create=True)
    except Exception:  # noqa: BLE001 - not an extension: ValueError; no bpy.utils here: the fallback
        path = cpu_engine.default_cache_dir()
    return path if cpu_engine.set_cache_dir(path) else None


def requested(setting: str = "gpu") -> str:
    """The device setting: PBVR_DEVICE (auto, gpu or cpu) where it is set, else ``setting`` (the
    scene's)."""
    v = os.environ.get(ENV, "").strip().lower() or setting.lower()
    if v not in DEVICES:
        raise PBVRError(f"{ENV} must be one of {', '.join(DEVICES)}, not {v!r}")
    return v


def gpu_renderer_name() -> str:
    try:
        import gpu

        return str(gpu.platform.renderer_get())
    except Exception:  # no GPU module (bpy without a context): only the CPU engine could render
        return ""


def is_software(renderer: str) -> bool:
    """True for a software rasteriser's renderer string (llvmpipe, lavapipe, SwiftShader, ...)."""
    r = renderer.lower()
    return any(s in r for s in SOFTWARE_RENDERERS)


def choose(want: str, draws, renderer: str, surfaces=(), sampling: str = "independent", features: bool = False,
           method: str = "opbr") -> tuple[str, str]:
    """("gpu" | "cpu", why) for the setting ``want`` and this scene."""
    if want == "gpu":
        return "gpu", "the device setting asks for the GPU"
    why = cpu_engine.unsupported(draws, surfaces, sampling, features, method)
    if want == "cpu":
        if why:
            raise PBVRError(f"the CPU engine cannot render this scene: {why}")
        return "cpu", "the device setting asks for the CPU engine"
    if not is_software(renderer):
        return "gpu", f"auto: a hardware GPU ({renderer or 'unknown'})"
    if why:
        return "gpu", f"auto: the GPU is a software rasteriser ({renderer}), but the CPU engine lacks {why}"
    return "cpu", f"auto: the GPU is a software rasteriser ({renderer})"


def view_tables(vol, model_view, half_extent, ortho: bool, width: int, radius: float = 0.0,
                optical_depth_cut: float = streaming.OPTICAL_DEPTH_CUT, clip=None, lens=None) -> streaming.ViewTables:
    """A camera's view tables, for either device: compiled (cpu_engine.view_tables, the same tables
    bit for bit, several times faster) where numba imports and there is no clip region or lens;
    numpy's otherwise."""
    if (clip is None or not len(clip)) and lens is None and cpu_engine.available() is None:
        return cpu_engine.view_tables(vol, model_view, half_extent, ortho, width, radius, optical_depth_cut)
    return streaming.view_tables(vol, model_view, half_extent, ortho, width, radius,
                                 optical_depth_cut=optical_depth_cut, clip=clip, lens=lens)


class CpuRenderer:
    """The CPU engine behind EnsembleRenderer's interface (render, draws, K, resident_bytes, ...)."""

    sampling, strata, method, ipbr = "independent", 0, "opbr", None

    def __init__(self, draws, cam, subpixel_level: int, shading: str, seed: int, reason: str = ""):
        self.engine = cpu_engine.CpuEngine(draws, cam, subpixel_level, shading=shading, seed=seed)
        self.draws, self.device, self.device_reason = draws, "cpu", reason
        self.K = self.engine.K
        self.first_repetition = 0

    def resident_bytes(self) -> int:
        e = self.engine
        tables = sum(d.volume.resident_bytes() + d.view.resident_bytes() for d in self.draws)
        return int(tables + e.keys.nbytes + e.colimg.nbytes + e.rays.nbytes)

    def render(self, repetition_level: int, target_error: float = 0.0, max_repetitions: int = 1024,
               progress=None, cancelled=None):
        e = self.engine
        e.first_repetition = self.first_repetition
        t0 = time.perf_counter()
        try:
            image, st = e.render(repetition_level, target_error, max_repetitions, progress=progress,
                                 cancelled=cancelled)
        except PBVRError as exc:
            if "cancelled" in str(exc):
                raise RenderCancelled() from None
            raise
        stats = RenderStats(repetitions=st["repetitions"], particles_drawn=st["candidates"],
                            render_s=time.perf_counter() - t0, per_repetition_s=st["per_repetition_s"],
                            rms_error=st["rms_error"])
        target = float(target_error) if target_error and target_error > 0 else 0.0
        stats.reached_target = bool(target) and stats.rms_error <= target
        return image, stats


def streaming_renderer(draws, cam, settings, surfaces, features: bool, make_gpu, lens=None):
    """The renderer of a streaming frame on the chosen device: ``make_gpu()`` builds the GPU's
    (EnsembleRenderer); its ``device`` and ``device_reason`` say which and why. Depth of field
    (``lens``) renders on the GPU."""
    sampling, method = settings.sampling.lower(), settings.method.lower()
    if lens is not None and requested(settings.device) == "cpu":
        raise PBVRError("the CPU engine cannot render this scene: depth of field")
    device, why = (("gpu", "depth of field renders on the GPU") if lens is not None else
                   choose(requested(settings.device), draws, gpu_renderer_name(), surfaces, sampling, features,
                          method))
    if device == "cpu":
        try:
            return CpuRenderer(draws, cam, settings.subpixel_level, settings.shading.lower(), settings.seed, why)
        except streaming.StreamingUnsupported as exc:
            if requested(settings.device) == "cpu":
                raise PBVRError(f"the CPU engine cannot render this scene: {exc}") from None
            why = f"auto: the CPU engine could not start ({exc})"
    r = make_gpu()
    r.device, r.device_reason = "gpu", why
    return r
