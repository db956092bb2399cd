"""Blender layer of PBVR (engine, properties, panels, API) and, in ``core``, the bpy-free numerics."""
