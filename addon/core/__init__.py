"""The numerical core of PBVR: no ``bpy`` import anywhere below this package.

Modules, one concept each:

- :mod:`.mesh`               volume meshes read with pyvista, fields, the import cache
- :mod:`.cells`              cell types: volume, uniform random points, interpolation, gradient
- :mod:`.transfer_function`  colour map + opacity curve, ParaView JSON presets
- :mod:`.sampling`           particle density and Poisson-thinning particle generation
- :mod:`.camera`             camera model, matrices, pixel rays, particle radius choice
- :mod:`.accumulation`       ensemble statistics (Welford) and the final image layout
- :mod:`.reference`          the exact emission-absorption reference renderer
- :mod:`.exr`                OpenEXR output (and PNG preview)
"""
