"""PBVR for Blender: particle-based volume rendering of unstructured meshes.

This file only registers and unregisters the Blender classes; importing the package does not
import ``bpy`` (the numerical core in ``addon.core`` works without Blender).
"""


def register():
    from .addon import blender_command, registration

    registration.register()
    blender_command.register()  # blender -c pbvr ...


def unregister():
    from .addon import blender_command, registration

    blender_command.unregister()
    registration.unregister()
