"""What every PBVR operator shares: turning expected failures into reports."""
from __future__ import annotations

import functools

from ..addon import api
from ..addon.core import sampling


def reports_errors(execute):
    """Run ``execute``; a user-facing error becomes ``report({'ERROR'})`` and ``{'CANCELLED'}``."""

    @functools.wraps(execute)
    def wrapper(self, context):
        try:
            return execute(self, context)
        except (api.PBVRError, sampling.ParticleBudgetError, OSError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}

    return wrapper


class ProgressBar:
    """``wm.progress_*`` as a context manager (a no-op without a window manager)."""

    def __init__(self, context, steps: int = 1000):
        self.wm = getattr(context, "window_manager", None)
        self.steps = steps

    def __enter__(self):
        if self.wm is not None:
            self.wm.progress_begin(0, self.steps)
        return self

    def __call__(self, fraction: float) -> None:
        if self.wm is not None:
            self.wm.progress_update(int(fraction * self.steps))

    def __exit__(self, *exc):
        if self.wm is not None:
            self.wm.progress_end()
        return False
