"""What the add-on keeps between renders in one Blender process, in one object (:data:`STATE`):

- the last PBVR render of each scene and the error that ended a failed one (``api.render`` reads
  them back after ``bpy.ops.render.render``, which returns neither);
- the particle cache and the streaming tables (bounded, least recently used first out);
- what panels show about a volume's file (its number of time steps, or why it cannot be read), so
  that ``draw()`` reads no file: the read happens outside drawing and a failed read is kept too;
- what the viewport's legend shows (the TF, title and time of the scene's last render or
  viewport ensemble), so that its draw handler reads no file either;
- the render in progress: the depsgraph its transfer functions are evaluated in, and the command
  line's progress hook.

No bpy here: the state is plain Python, tested on its own (tests/test_render_state.py).
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass

from ..core.errors import user_message

CACHE_LIMIT = 4  # particle sets, streaming volumes, streaming geometries kept


class BoundedCache:
    """A mapping that keeps at most ``limit`` entries, dropping the least recently used."""

    def __init__(self, limit: int = CACHE_LIMIT):
        self.limit = int(limit)
        self._d: OrderedDict = OrderedDict()

    def get(self, key, default=None):
        if key not in self._d:
            return default
        self._d.move_to_end(key)
        return self._d[key]

    def put(self, key, value):
        self._d[key] = value
        self._d.move_to_end(key)
        while len(self._d) > self.limit:
            self._d.popitem(last=False)
        return value

    def setdefault(self, key, factory):
        """The entry of ``key``, made by ``factory()`` and stored when missing."""
        value = self.get(key)
        return self.put(key, factory()) if value is None else value

    def __contains__(self, key) -> bool:
        return key in self._d

    def __len__(self) -> int:
        return len(self._d)

    def keys(self):
        return list(self._d.keys())

    def values(self):
        return list(self._d.values())

    def clear(self) -> None:
        self._d.clear()


@dataclass(frozen=True)
class FileInfo:
    """What a panel shows about a volume's file: its time steps and field names, or the error
    reading it."""

    n_steps: int = 0
    fields: tuple = ()
    error: str | None = None


def file_key(path: str, block: str = "") -> tuple:
    """(path, block, mtime, size): a new key when the file changes. A ``stat``, not a read."""
    try:
        st = os.stat(path)
        return (path, block, st.st_mtime_ns, st.st_size)
    except OSError:
        return (path, block, None, None)


class RenderState:
    def __init__(self, cache_limit: int = CACHE_LIMIT):
        self.results: dict = {}  # scene name -> the last EnsembleImage of that scene
        self.view_results: dict = {}  # scene name -> {view name: EnsembleImage} of a multiview render
        self.errors: dict[str, str] = {}  # scene name -> why its last render made no image
        self.particles = BoundedCache(cache_limit)  # particle key -> sampling.Particles
        self.stream_volumes = BoundedCache(cache_limit)  # field+TF key -> [StreamVolume]
        self.stream_geometry = BoundedCache(cache_limit)  # mesh key -> {kind: StreamGeometry}
        self.file_infos: dict[tuple, FileInfo] = {}
        self.file_reads = 0  # reads done by read_file_info (tests count them)
        self.legend_sources: dict = {}  # scene name -> (TF, title, time label) of its last render
        self.eval_depsgraph = None  # the depsgraph of the render in progress (volumes.evaluated_in)
        self.progress_hook = None  # hook(fraction or None, status or None): the command line's bar

    # -- results and errors ---------------------------------------------------------------------
    def begin(self, scene_name: str) -> None:
        """A render of the scene starts: no result and no error until it ends."""
        self.results.pop(scene_name, None)
        self.errors.pop(scene_name, None)

    def succeed(self, scene_name: str, image, views: dict | None = None) -> None:
        """``image``: the render (a multiview render's first view); ``views``: each view's image by
        its name (a multiview render), else None."""
        self.results[scene_name] = image
        self.view_results[scene_name] = views
        self.errors.pop(scene_name, None)

    def fail(self, scene_name: str, message: str) -> None:
        self.results.pop(scene_name, None)
        self.errors[scene_name] = message

    def result(self, scene_name: str):
        return self.results.get(scene_name)

    def view_result(self, scene_name: str) -> dict | None:
        """Each view's image of the scene's last multiview render, by view name (None otherwise)."""
        return self.view_results.get(scene_name) if scene_name in self.results else None

    def error(self, scene_name: str) -> str | None:
        return self.errors.get(scene_name)

    def take_error(self, scene_name: str) -> str | None:
        return self.errors.pop(scene_name, None)

    def forget(self, scene_name: str) -> None:
        """Drop the scene's result and error (its data changed: the next export renders again)."""
        self.results.pop(scene_name, None)
        self.errors.pop(scene_name, None)

    # -- what panels show -----------------------------------------------------------------------
    def file_info(self, path: str, block: str = "") -> FileInfo | None:
        """The cached FileInfo of a file (None: not read yet). Reads nothing."""
        return self.file_infos.get(file_key(path, block))

    def read_file_info(self, path: str, block: str, read) -> FileInfo:
        """``read()`` → (number of time steps, field names), kept under the file's key; an
        exception is kept as the FileInfo's error, so a failing file is read once, not at every
        redraw."""
        key = file_key(path, block)
        info = self.file_infos.get(key)
        if info is not None:
            return info
        self.file_reads += 1
        try:
            n_steps, fields = read()
            info = FileInfo(n_steps=int(n_steps), fields=tuple(fields))
        except Exception as exc:  # noqa: BLE001  (shown in the panel, the operators report it)
            info = FileInfo(error=user_message(exc) or f"{type(exc).__name__}: {exc}")
        self.file_infos[key] = info
        return info

    # -- everything -----------------------------------------------------------------------------
    def clear_caches(self) -> None:
        self.particles.clear()
        self.stream_volumes.clear()
        self.stream_geometry.clear()
        self.file_infos.clear()
        self.legend_sources.clear()

    def clear(self) -> None:
        self.results.clear()
        self.view_results.clear()
        self.errors.clear()
        self.clear_caches()


STATE = RenderState()
