"""Blender objects ↔ core objects: volumes, camera and light, surfaces and lines, clip objects,
the particle store and point clouds, the transfer-function node groups, the state kept between
renders. Imports only ``core`` and Blender."""
