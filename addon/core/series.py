"""Time series: the field's range over every step, so that an animation's colours hold still.

:func:`series_range` reads each step once through :func:`.mesh.read_mesh` (so through the
crash-isolated child reader, and with at most ``keep_steps`` steps held in memory at once) and
returns the smallest minimum and the largest maximum of the chosen scalar over all steps. The
result is cached in memory by :func:`source_signature` (the files' sizes and modification times),
field, component and block; the Blender layer also stores it in the .blend
(``PBVRVolumeSettings.series_range``), so it is computed once per file.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .mesh import read_mesh, series_files

_RANGES: dict[str, tuple[float, float]] = {}


def source_signature(path: str) -> list:
    """(file, mtime, size) of a file, or of each file of a numbered series (``name_#.vtu``)."""
    path = os.path.abspath(path)
    files = [path] if os.path.exists(path) else series_files(path)
    out = []
    for f in files:
        st = os.stat(f)
        out.append([f, st.st_mtime, st.st_size])
    return out


def range_key(path: str, field: str, component, block=None) -> str:
    return json.dumps({"source": source_signature(path), "field": field, "component": str(component or ""),
                       "block": block or ""}, sort_keys=True)


def step_count(path: str, block=None) -> int:
    return max(1, len(read_mesh(path, step=None, block=block).time_values))


def series_range(path: str, field: str, component=None, block=None, keep_steps: int | None = None,
                 progress=None) -> tuple[float, float]:
    """(min, max) of the scalar ``field``/``component`` over every time step of ``path`` (one
    step for a file without time steps). Non-finite values are left out, as for one step."""
    key = range_key(path, field, component, block)
    if key in _RANGES:
        return _RANGES[key]
    n = step_count(path, block)
    lo, hi = np.inf, -np.inf
    for k in range(n):
        mesh = read_mesh(path, step=k if n > 1 else None, block=block, keep_steps=keep_steps)
        a, b = mesh.scalar_field(field, component).range
        lo, hi = min(lo, a), max(hi, b)
        if progress is not None:
            progress((k + 1) / n)
    _RANGES[key] = (float(lo), float(hi))
    return _RANGES[key]


def clear_cache() -> None:
    _RANGES.clear()
