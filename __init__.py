"""PBVR for Blender: particle-based volume rendering of unstructured meshes.

This file only registers and unregisters the Blender classes; importing the package does not
import ``bpy`` (the numerical core in ``addon.core`` works without Blender).
"""


def register():
    from .addon import registration

    registration.register()


def unregister():
    from .addon import registration

    registration.unregister()
