"""Operators: thin wrappers that read their properties, call the scene and render layers, and report."""
from . import clipping, cycles, export_exr, generate_particles, import_volume, presets, surfaces, tf_graph

MODULES = (import_volume, generate_particles, clipping, cycles, export_exr, presets, surfaces, tf_graph)
CLASSES = tuple(cls for m in MODULES for cls in m.CLASSES)
