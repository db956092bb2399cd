"""Denoising PBVR renders with Blender's compositor.

With ``scene.pbvr.denoise`` on, the engine also writes the two passes Blender's Denoise node
(OpenImageDenoise) takes, averaged over the repetitions like Combined:

- ``Denoising Albedo``: the first hit's unshaded transfer-function colour (scene-linear, as the
  TF holds it), so per pixel E[c(s_first) · 1{hit}] (a slab of constant colour c reads c · P(hit));
  0 where nothing is hit, as Cycles writes for a transparent background (checked in bpy 5.0.1);
- ``Denoising Normal``: the first hit's gradient direction, turned to face the eye (the view
  direction where the gradient is zero), in the space Cycles writes this pass in: its camera space
  (x right, y up, z into the view; checked in bpy 5.0.1: a sphere's centre reads (0, 0, −1)),
  averaged like the albedo (so its length is about P(hit)); 0 where nothing is hit.

Surfaces and lines drawn with the volume give, on the stored path, their own colour and normal; on
the streaming path their shaded colour and a normal facing the camera axis.

:func:`setup_compositor` gives the scene the node group Render Layers → Denoise (image, albedo,
normal), with the alpha denoised by a second Denoise node → Group Output; the command line's
``--denoise`` uses it and reads the composited result
back (:func:`denoised_rgba`). Denoising is biased: bench/bench_denoise.py measures by how much.
"""
from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

from ..scene import compat
from ..core import exr

ALBEDO_PASS = "Denoising Albedo"
NORMAL_PASS = "Denoising Normal"
GROUP_NAME = "PBVR Denoise"


def setup_compositor(scene, force: bool = False):
    """The node group Render Layers → Denoise (image, albedo, normal) → Set Alpha (alpha: Render
    Layers' Alpha → Denoise) → Group Output as the scene's compositor (returned).
    A compositor the scene already has that is not ours is left alone unless ``force``. The scene's
    engine becomes PBVR unless it is PBVR or Cycles (whose own passes are then switched on)."""
    current = compat.compositor(scene)
    if current is not None and compat.compositor_owner(current) != GROUP_NAME and not force:
        return None
    if scene.render.engine == "CYCLES":  # Cycles writes the same passes when asked to
        for vl in scene.view_layers:
            vl.cycles.denoising_store_passes = True
    elif scene.render.engine != "PBVR":  # the Render Layers node's outputs follow the engine
        scene.render.engine = "PBVR"
    ng, out = compat.new_compositor(scene, GROUP_NAME)
    rl = ng.nodes.new("CompositorNodeRLayers")
    rl.scene = scene
    rl.location = (-300, 0)
    dn = ng.nodes.new("CompositorNodeDenoise")
    out.location = (300, 0)
    ng.links.new(rl.outputs["Image"], dn.inputs["Image"])
    for name, socket in ((ALBEDO_PASS, "Albedo"), (NORMAL_PASS, "Normal")):
        if name not in rl.outputs:
            raise RuntimeError(f"the Render Layers node has no '{name}' output: is the scene's PBVR Denoise on?")
        ng.links.new(rl.outputs[name], dn.inputs[socket])
    # alpha: a second Denoise node on it alone (no guide fits a coverage), put back by Set Alpha's
    # Replace Alpha, which leaves the colour as the first node gave it (checked bit for bit)
    da = ng.nodes.new("CompositorNodeDenoise")
    da.location = (0, -250)
    ng.links.new(rl.outputs["Alpha"], da.inputs["Image"])
    sa = ng.nodes.new("CompositorNodeSetAlpha")
    sa.location = (150, 0)
    compat.set_alpha_replace(sa)
    ng.links.new(dn.outputs["Image"], sa.inputs["Image"])
    ng.links.new(da.outputs["Image"], sa.inputs["Alpha"])
    ng.links.new(sa.outputs["Image"], out.inputs[0])
    scene.render.use_compositing = True
    return ng


def remove_compositor(scene) -> None:
    """Take our node group off the scene (a compositor of the user's own stays)."""
    compat.remove_compositor(scene, GROUP_NAME)


def on_denoise_changed(settings, context) -> None:
    """The Denoise setting's update: our compositor on or off (the passes follow the setting)."""
    scene = settings.id_data
    if settings.denoise:
        setup_compositor(scene)
    else:
        remove_compositor(scene)


def denoised_rgba(scene) -> np.ndarray:
    """The composited Render Result of the last render (h, w, 4) float32, rows top-down: saved as a
    32-bit EXR (linear: no view transform) and read back."""
    img = bpy.data.images.get("Render Result")
    if img is None:
        raise RuntimeError("no Render Result to read the denoised image from")
    st = scene.render.image_settings
    saved = (st.file_format, st.color_depth, st.color_mode)
    fd, path = tempfile.mkstemp(suffix=".exr", prefix="pbvr-denoise-")
    os.close(fd)
    try:
        st.file_format, st.color_depth, st.color_mode = "OPEN_EXR", "32", "RGBA"
        img.save_render(path, scene=scene)
        chans, _ = exr.read_exr(path)
    finally:
        st.file_format, st.color_depth, st.color_mode = saved
        os.unlink(path)
    return np.stack([chans[c] for c in "RGBA"], axis=-1).astype(np.float32)
