"""The extension's code, in layers; each imports only from the layers below it:

- ``core/``: the numerical core (meshes, cells, transfer functions, sampling, the streaming tables,
  the exact reference, the CPU engine, EXR); no ``bpy``.
- ``scene/``: Blender objects ↔ core objects: volumes and their settings, the camera and light,
  surfaces and lines, clip objects, the particle store and point clouds, the transfer-function
  node groups, and what the add-on keeps between renders.
- ``render/``: frame preparation, the GPU renderers and their passes, the CPU device, the render
  engine, the viewport, Cycles and the denoiser.
- ``ui/``: properties, panels and the viewport's legend (operators, one file per kind, are in the
  package's ``operators/``, above ``ui/``).
- ``registration.py``: registers every class, from the layers above.
- ``cli/``: the command line: shared code (errors, progress, checks, scene options) at the bottom,
  the subcommands above it.

``api.py`` is the facade for users' scripts; nothing in the package imports it.
"""
