"""What the import dialog shows about the file chosen in the file browser: its cells, time steps,
blocks and fields with their ranges, read on a worker thread (the reader's child process), never in
``draw()``. :func:`info` answers from the cache at once and starts the read of a path it has not
seen; a timer on the main thread redraws the windows when a read finishes."""
from __future__ import annotations

import os
import threading

import bpy

from ..core import mesh as mesh_mod
from ..core.errors import user_message

_INFO: dict = {}  # (path, mtime, size) -> the file's summary, or {"error": text}
_READING: dict = {}  # the same key -> its worker thread
_LOCK = threading.Lock()
_LIMIT = 16  # files kept (a browsing session looks at a few)


def _key(path: str):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (os.path.abspath(path), st.st_mtime, st.st_size)


def _read(key) -> None:
    try:
        mesh = mesh_mod.read_mesh(key[0])
        out = {"cells": mesh.n_cells, "points": len(mesh.points), "time_steps": max(1, len(mesh.time_values)),
               "blocks": list(mesh.blocks), "fields": mesh.field_table()}
    except Exception as exc:  # noqa: BLE001 - shown in the dialog instead of the summary
        out = {"error": user_message(exc, first_line=True) or f"{type(exc).__name__}: {exc}"}
    with _LOCK:
        while len(_INFO) >= _LIMIT:
            del _INFO[next(iter(_INFO))]
        _INFO[key] = out
        _READING.pop(key, None)


def _redraw_when_read():
    """Timer: while reads run, check again shortly; when one has finished, redraw every area."""
    with _LOCK:
        running = any(t.is_alive() for t in _READING.values())
    if running:
        return 0.2
    for window in getattr(bpy.context.window_manager, "windows", ()):
        for area in window.screen.areas:
            area.tag_redraw()
    return None


def info(path: str) -> dict | None:
    """The summary of ``path`` (a file, or a numbered series ``name_#.vtu``), or None while it is
    being read (the read starts now if it had not)."""
    series = mesh_mod.series_files(path) if "#" in os.path.basename(path) else []
    probe = series[0] if series else path  # a series: its first file stands for it
    key = _key(probe)
    if key is None or os.path.isdir(probe):
        return None
    key = (os.path.abspath(path),) + key[1:]
    with _LOCK:
        if key in _INFO:
            return _INFO[key]
        if key in _READING:
            return None
        t = _READING[key] = threading.Thread(target=_read, args=(key,), name="pbvr-file-preview", daemon=True)
    t.start()
    if not bpy.app.timers.is_registered(_redraw_when_read):
        bpy.app.timers.register(_redraw_when_read, first_interval=0.2)
    return None


def wait(path: str, timeout: float = 60.0) -> dict | None:
    """:func:`info` once its read has finished (for scripts and tests)."""
    out = info(path)
    with _LOCK:
        t = next((t for k, t in _READING.items() if k[0] == os.path.abspath(path)), None)
    if t is not None:
        t.join(timeout)
        out = info(path)
    return out


def field_names(path: str) -> list[str]:
    """The fields of ``path`` as far as they are known now ([] while it is being read)."""
    summary = info(path) or {}
    return [f["name"] for f in summary.get("fields", ())]


def block_names(path: str) -> list[str]:
    """The blocks of ``path`` as far as they are known now ([] while it is being read, or for a
    file without blocks)."""
    return list((info(path) or {}).get("blocks", ()))
