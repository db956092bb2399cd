"""What the command line shows on a terminal (no bpy): a progress bar, and Blender's driver lines
kept out of a clean run.

- :class:`Progress` draws one line ``label [#####.....]  42%  3.1 s`` on the terminal's file
  descriptor, redrawn in place with ``\\r`` at most every 0.1 s, and finished with a newline. It
  draws nothing when that descriptor is not a terminal (a pipe, a file, CI), or when quiet.
- :class:`DriverLines` runs a block with file descriptors 1 and 2 sent to temporary files and
  writes the captured text back to the real stdout and stderr afterwards, less the lines that Mesa's
  EGL prints while Blender creates its GPU context (``EGL Error (0x3009): EGL_BAD_MATCH ...``:
  Blender tries several context configurations and Mesa reports each refused one; the context it
  keeps works, so they are noise) and Blender 5.3's note on stdout that it found no Vulkan driver
  before falling back to OpenGL, and Blender 4.x's render status lines (``Fra:1 Mem:...``). Everything else Blender or Python printed meanwhile is written
  back, in order.
  With ``keep=True`` (``--verbose``) nothing is filtered or redirected.
"""
from __future__ import annotations

import os
import re
import sys
import tempfile
import time

# Mesa's EGL while Blender picks a context configuration, Blender 5.3's note (on stdout) that no
# Vulkan driver is there before it falls back to OpenGL, and the render status lines that Blender
# 4.x prints on stdout in the background ("Fra:1 Mem:10.93M (Peak 10.93M) | Time:00:00.35 | ...").
DRIVER_LINE = re.compile(rb"^(EGL Error \(0x[0-9A-Fa-f]+\)|libEGL warning:|MESA-LOADER:"
                         rb"|[0-9:.]+ +gpu\.vulkan +\| WARNING Unable to initialize a Vulkan"
                         rb"|Fra:[0-9]+ Mem:[0-9.]+[KMG]? \(Peak [0-9.]+[KMG]?\) \|).*$")


class Progress:
    """A one-line progress bar on file descriptor ``fd`` (default: a duplicate of stderr made now)."""

    WIDTH = 30
    INTERVAL_S = 0.1

    def __init__(self, fd: int | None = None, enabled: bool | None = None):
        self.fd = os.dup(2) if fd is None else fd
        self.enabled = os.isatty(self.fd) if enabled is None else bool(enabled)
        self.label = ""
        self._t0 = self._last = 0.0
        self._fraction = 0.0
        self._open = False
        self.draws = 0

    def start(self, label: str) -> None:
        if self._open:
            self.finish()
        self.label, self._t0, self._last, self._fraction = label, time.perf_counter(), 0.0, 0.0
        self._open = True
        self._draw(0.0, force=True)

    def update(self, fraction: float, label: str | None = None) -> None:
        if not self._open:
            self.start(label or self.label or "working")
        elif label and label != self.label:
            self.label = label
        self._fraction = min(max(float(fraction), 0.0), 1.0)
        self._draw(self._fraction)

    def finish(self) -> None:
        if self._open:
            self._draw(self._fraction, force=True)
            self._write("\n")
            self._open = False

    def line(self, fraction: float) -> str:
        n = int(round(self.WIDTH * fraction))
        return (f"{self.label} [{'#' * n}{'.' * (self.WIDTH - n)}] {100.0 * fraction:5.1f}%"
                f"  {time.perf_counter() - self._t0:6.1f} s")

    def _draw(self, fraction: float, force: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (not force and now - self._last < self.INTERVAL_S):
            return
        self._last = now
        self.draws += 1
        self._write("\r" + self.line(fraction) + "\x1b[K")

    def _write(self, text: str) -> None:
        if self.enabled:
            try:
                os.write(self.fd, text.encode("utf-8", "replace"))
            except OSError:
                self.enabled = False


class DriverLines:
    """``with DriverLines():`` fds 1 and 2 go to temporary files; on exit the captured text, less
    the driver's lines (DRIVER_LINE), goes back to the real stdout and stderr. ``dropped`` counts
    the lines left out."""

    def __init__(self, keep: bool = False):
        self.keep = keep
        self.dropped = 0
        self._saved: dict[int, tuple[int, object]] = {}

    def __enter__(self):
        if self.keep:
            return self
        for fd, stream in ((1, sys.stdout), (2, sys.stderr)):
            stream.flush()
            tmp = tempfile.TemporaryFile(prefix="pbvr-capture-")
            self._saved[fd] = (os.dup(fd), tmp)
            os.dup2(tmp.fileno(), fd)
        return self

    def __exit__(self, *exc):
        for fd, stream in ((1, sys.stdout), (2, sys.stderr)):
            if fd not in self._saved:
                continue
            try:
                stream.flush()
            except Exception:
                pass
            saved, tmp = self._saved.pop(fd)
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            data = tmp.read()
            tmp.close()
            kept = []
            for ln in data.splitlines(keepends=True):
                if DRIVER_LINE.match(ln.rstrip(b"\r\n")):
                    self.dropped += 1
                else:
                    kept.append(ln)
            if kept:
                os.write(fd, b"".join(kept))
        return False
