"""The scripting API: plain functions over Blender data, used by the operators, the render engine
and the command line alike (operators stay thin; scripts call these directly).

    import bpy, pbvr
    pbvr.register()                         # once per process, outside an installed extension
    from pbvr.addon import api
    vol = api.import_volume("mesh.vtu", field="Density", colormap="plasma", opacity=0.2)
    api.generate_particles(vol)             # optional: rendering makes them when missing
    image = api.render()                    # EnsembleImage: rgba, error, depth
    api.export_exr("out.exr", png="out.png")

Colour maps are matplotlib's, by name (``api.colormap_names()``: viridis, plasma, twilight_shifted,
the reversed *_r ones, ...). Colours are scene-linear everywhere in PBVR; colour maps and presets
hold display (sRGB) values, converted once by ``api.display_to_linear`` (and back by
``api.linear_to_display``).

This module only gathers the public names; they live in

- :mod:`.core.colormaps`: colour maps by name and the display ↔ linear conversion;

- :mod:`.volumes`: volume settings and the core objects they stand for (mesh, field, ranges, TF),
  importing a volume, the active volume;
- :mod:`.scene_camera`: the camera and the light from Blender;
- :mod:`.particle_store`: the particles of a volume (cached), their key and radius, the streaming
  tables;
- :mod:`.pointcloud`: particles stored as (and read from) a PointCloud object;
- :mod:`.rendering`: render, legend, EXR/PNG export;
- :mod:`.render_state`: :data:`STATE`, the last results and errors per scene and the caches;
- :mod:`.surfaces`: boundary surfaces, isosurfaces, streamlines and hyperstreamlines as objects
  (``from pbvr.addon.scene import surfaces``; the PBVR > Surfaces and Lines operators call it).
"""
from __future__ import annotations

from .core.colormaps import colormap_knots, display_to_linear, linear_to_display  # noqa: F401
from .core.colormaps import names as colormap_names  # noqa: F401
from .core.errors import PBVRError, about, user_message  # noqa: F401
from .scene.particle_store import (particle_key, particles_for, particles_from_pointcloud, stream_volume_for,
                                   volume_radius)
from .scene.pointcloud import generate_particles, pointcloud_from_arrays, set_attribute  # noqa: F401
from .scene.render_state import STATE  # noqa: F401
from .render.rendering import add_legend, export_exr, legend_for, render, set_view_transform, view_warning
from .scene.camera import camera_from_blender, evaluated, light_direction, render_size, set_scene_camera
from .scene.volumes import (abspath, active_volume, auto_range, evaluated_in, import_volume, is_volume,
                            series_range, set_transfer_function, tf_range, transfer_function, volume_center,
                            volume_field, volume_inputs, volume_mesh, volume_of, volume_step, volumes)
