"""What every PBVR operator shares: turning expected failures into reports."""
from __future__ import annotations

import functools

from ..addon.scene import volumes
from ..addon.core import errors


def reports_errors(execute):
    """Run ``execute``; an error becomes ``report({'ERROR'})`` and ``{'CANCELLED'}``: a user error
    with its own text (core/errors.user_message, as the engine and the command line say it), a bug
    as an internal error (its traceback printed)."""

    @functools.wraps(execute)
    def wrapper(self, context):
        try:
            return execute(self, context)
        except Exception as exc:
            msg = errors.user_message(exc)
            if msg is None:
                import traceback

                traceback.print_exc()
                msg = errors.internal_message(exc, f"PBVR ({getattr(self, 'bl_label', 'operator')})")
            self.report({"ERROR"}, msg)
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


def _poll_message(cls, text: str) -> None:
    if hasattr(cls, "poll_message_set"):
        cls.poll_message_set(text)


class NeedsActiveVolume:
    """Mixin: the operator is available when the active object is a PBVR volume (or one of its
    surfaces or line sets)."""

    @classmethod
    def poll(cls, context):
        if volumes.volume_of(getattr(context, "active_object", None)) is not None:
            return True
        _poll_message(cls, volumes.NO_ACTIVE_VOLUME)
        return False


class NeedsVolume:
    """Mixin: the operator is available when the scene has a PBVR volume."""

    @classmethod
    def poll(cls, context):
        if context.scene is not None and volumes.volumes(context.scene, render_only=False):
            return True
        _poll_message(cls, "the scene has no PBVR volume: import one first (File > Import > Volume Mesh for PBVR)")
        return False


class VolumeOperator(NeedsActiveVolume):
    """Mixin of an operator on the active PBVR volume: ``run(context, volume)`` does the work and
    returns the line to report (or None); errors are reported as by :func:`reports_errors`."""

    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        text = self.run(context, volumes.active_volume(context))
        if text:
            self.report({"INFO"}, text)
        return {"FINISHED"}
