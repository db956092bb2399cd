"""The add-on's application handlers (``bpy.app.handlers``): each added once on register and
removed on unregister, whatever the order and count of those calls."""
from __future__ import annotations

import bpy


def add(event: str, fn) -> None:
    """``fn`` in ``bpy.app.handlers.<event>`` (load_post, frame_change_pre, ...), once."""
    handlers = getattr(bpy.app.handlers, event)
    if fn not in handlers:
        handlers.append(fn)


def remove(event: str, fn) -> None:
    """``fn`` out of ``bpy.app.handlers.<event>``, if it is there."""
    handlers = getattr(bpy.app.handlers, event)
    if fn in handlers:
        handlers.remove(fn)
