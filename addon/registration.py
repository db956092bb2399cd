"""Register and unregister every Blender class of the extension, in dependency order (the
``blender -c pbvr ...`` command: :mod:`.blender_command`, registered by the package with these)."""
import atexit

import bpy

from .. import operators
from ..operators import import_volume
from .render import cpu_device, cycles, engine
from .scene import surfaces, tf_nodes
from .ui import panels, properties, quality_presets, viewport_legend

_registered = False


def _unregister_at_exit():
    # The bpy module of Blender 4.2 frees the space types (and with them our panels' Python
    # classes) in a C++ destructor after Python has shut down, which crashes the process at exit
    # (exit code 139) once a render has run. Unregistering while Python still runs avoids that.
    try:
        unregister()
    except Exception:  # noqa: BLE001 - at exit there is no one to report to
        pass


def register():
    global _registered
    if _registered:
        return
    cpu_device.use_extension_cache(__package__.rpartition(".")[0])  # before the CPU engine's first use
    properties.register()
    for cls in quality_presets.CLASSES + operators.CLASSES + panels.CLASSES:
        bpy.utils.register_class(cls)
    engine.register()
    tf_nodes.register()  # migrates files saved before the graphical TF on load
    surfaces.register()  # surfaces and lines of a time series follow the frame's step
    viewport_legend.register()  # the legend's POST_PIXEL draw handler in the 3D view
    cycles.register()  # an animation render of a Cycles-set-up scene redoes the set-up per frame
    bpy.types.TOPBAR_MT_file_import.append(import_volume.menu_func)
    _registered = True
    if bpy.app.background:
        atexit.register(_unregister_at_exit)


def unregister():
    global _registered
    if not _registered:
        return
    atexit.unregister(_unregister_at_exit)
    bpy.types.TOPBAR_MT_file_import.remove(import_volume.menu_func)
    viewport_legend.unregister()
    surfaces.unregister()
    tf_nodes.unregister()
    cycles.unregister()
    engine.unregister()
    for cls in reversed(quality_presets.CLASSES + operators.CLASSES + panels.CLASSES):
        bpy.utils.unregister_class(cls)
    properties.unregister()
    _registered = False
