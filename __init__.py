"""PBVR for Blender: particle-based volume rendering of unstructured meshes.

This file only registers and unregisters the Blender classes; importing the package does not
import ``bpy`` (the numerical core in ``addon.core`` works without Blender).
"""


def register():
    from .addon.cli import blender_command
    from .addon import registration

    registration.register()
    blender_command.register()  # blender -c pbvr ...


def unregister():
    from .addon.cli import blender_command
    from .addon import registration

    blender_command.unregister()
    registration.unregister()
