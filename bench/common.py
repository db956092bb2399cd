"""Shared benchmark helpers: the machine description, medians, Markdown tables."""
from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REAL = os.path.join(os.path.dirname(ROOT), "shared", "data", "real")
RESULTS = os.path.join(ROOT, "bench", "results")


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = float("nan")
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M")}


def commit() -> str:
    """The commit measured: bench/.commit (a snapshot made by git archive), else git's HEAD (+dirty)."""
    path = os.path.join(ROOT, "bench", ".commit")
    if os.path.exists(path):
        with open(path) as f:
            return f.read().strip() + " (clean snapshot)"
    try:
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return head + (" + uncommitted changes" if dirty else "")
    except OSError:
        return "unknown"


def load() -> float:
    return round(os.getloadavg()[0], 2)


def gpu_renderer() -> str:
    try:
        import gpu

        return f"{gpu.platform.renderer_get()} ({gpu.platform.backend_type_get()})"
    except Exception:
        return "unknown"


def median_time(fn, repeat: int = 3):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def table(rows: list[dict], cols: list[str]) -> str:
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save(name: str, data: dict, markdown: str, folder: str = RESULTS) -> None:
    """``folder``/NAME.json (floats as JSON numbers) and ``folder``/NAME.md."""
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, name + ".json"), "w") as f:
        json.dump(data, f, indent=1, default=float)
    with open(os.path.join(folder, name + ".md"), "w") as f:
        f.write(markdown)


def machine_text(m: dict, memory: bool = True) -> str:
    """The machine of :func:`machine` in a results file's words: CPU, cores (and memory)."""
    return f"{m['cpu']}, {m['cores']} cores" + (f", {m['memory_gib']} GiB" if memory else "")


def pbvr_scene(path: str, field: str, tf, cam, center, lr: int, ls: int = 1, radius: float = 0.0,
               seed: int = 1, shading: str = "LAMBERT"):
    """A fresh Blender scene with one recentred PBVR volume and the camera: what the command line
    builds. Returns (scene, volume object)."""
    import bpy

    from pbvr.addon import api

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    vol = api.import_volume(path, field=field, tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.particle_radius, s.seed, s.shading = lr, ls, radius, seed, shading
    return scene, vol


def load_span(run: dict) -> str:
    """"X, Y, Z at the start, X, Y, Z at the end": a run's load averages (its load_start, load_end)."""
    def avg(v):
        return ", ".join(f"{x:.2f}" for x in v)

    return f"{avg(run['load_start'])} at the start, {avg(run['load_end'])} at the end"
