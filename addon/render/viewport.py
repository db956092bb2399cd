"""The live viewport (Rendered shading): a stepper over the streaming :class:`EnsembleRenderer`.

Blender calls the engine's ``view_update`` when data, transfer functions or settings change (a
depsgraph update) and ``view_draw`` on every redraw, also when only the view moved. The rules:

* ``view_update`` → :meth:`ViewportSession.data_changed` if the update touches what PBVR draws
  (:func:`relevant_update`): the scene's settings, a volume, a surface object or its data, the frame.
  The ensemble is rebuilt on the next draw, and the scene's data are prepared there (mesh, field,
  streaming tables: cached per mesh and step, see ``particle_store.stream_volume_for``).
* ``view_draw`` compares the fingerprint as well (a property set from a script tags no depsgraph
  update), then :meth:`ViewportSession.sync` with the region's camera: a new view matrix,
  projection or region size starts a new ensemble (view tables are per camera). While the view keeps
  changing the ensemble runs at 1/``viewport_divisor`` of the resolution; the first draw with the
  same view as the last one restarts it at full resolution.
* then :meth:`ViewportSession.step` adds repetitions for about ``SLICE_S`` seconds (the GPU work of
  the kernels, nothing generated on the CPU), the running mean is drawn, and the engine asks for
  another redraw until the repetition level (or the target error) is reached.

Only the streaming path runs in the viewport: a scene that needs stored particles (quadratic cells,
*Path: Stored*) shows a message and renders with F12. Nothing here opens a window: the tests drive
the same session inside ``RenderEngine.render()`` (or ``gpu_context.run``) with a region-like
camera, and the reset rules with real depsgraph updates.
"""
from __future__ import annotations

import time

import numpy as np

from ..scene import clip_objects, tf_nodes, volumes
from . import rendering
from . import frame as frame_mod
from ..core import camera as camera_mod
from ..scene.render_state import STATE

SLICE_S = 0.03  # GPU time per redraw, about one display frame


def region_camera(region_data, width: int, height: int) -> camera_mod.Camera:
    """The core camera of a 3D view region (``context.region_data`` and the region's size)."""
    return camera_mod.from_view_projection(np.array(region_data.view_matrix, dtype=np.float64),
                                           np.array(region_data.window_matrix, dtype=np.float64), width, height)


def bpy_types_node_tree():
    import bpy

    return bpy.types.NodeTree


def relevant_update(update, scene) -> bool:
    """Whether one ``DepsgraphUpdate`` changes what PBVR draws (selection and UI changes do not)."""
    idb = update.id
    kind = type(idb).__name__
    if kind == "Scene":
        return True  # settings, frame, world: the fingerprint decides (ViewportSession.data_changed)
    if isinstance(idb, bpy_types_node_tree()):
        return True  # a volume's colour ramp or opacity curve (addon/scene/tf_nodes.py): the fingerprint decides
    if kind == "Object":
        obj = getattr(idb, "original", idb)
        vol = getattr(obj, "pbvr_volume", None)
        if vol is not None and vol.enabled:
            return True
        if clip_objects.is_clip_object(scene, obj):  # a clip plane or box moved
            return True
        return obj.type in ("MESH", "CURVE", "LIGHT") and (update.is_updated_transform or update.is_updated_geometry
                                                          or update.is_updated_shading)
    return kind in ("Mesh", "Curve", "Light", "Material", "NodeTree", "Collection")


def on_depsgraph_update(session, scene, updates) -> bool:
    """What ``view_update`` does with a depsgraph's updates (none: a frame change or a first
    evaluation): mark the session if they may change the image and its fingerprint moved."""
    updates = list(updates)
    if not updates or any(relevant_update(u, scene) for u in updates):
        return session.data_changed(scene)
    return False


def _props(group) -> tuple:
    """The values of a PropertyGroup's properties (collections expanded), for fingerprints."""
    out = []
    for p in group.bl_rna.properties:
        if p.identifier == "rna_type":
            continue
        v = getattr(group, p.identifier)
        if p.type == "COLLECTION":
            v = tuple(_props(x) for x in v)
        elif p.type == "POINTER":
            v = getattr(v, "name", None)
        elif hasattr(v, "__len__") and not isinstance(v, str):
            v = tuple(v)
        out.append((p.identifier, v))
    return tuple(out)


def fingerprint(scene) -> tuple:
    """What a viewport ensemble depends on besides the view: render settings, frame, volumes
    (settings, placement) and the visible objects' placements and data names."""
    objs = []
    for o in scene.objects:
        if o.hide_render or o.type not in ("MESH", "CURVE", "LIGHT", "EMPTY"):
            continue
        vol = getattr(o, "pbvr_volume", None)
        vol_props = _props(vol) if vol is not None and vol.enabled else None
        if vol_props is not None:  # the colour ramp and opacity curve (addon/scene/tf_nodes.py) are part of the TF
            vol_props = (vol_props, tf_nodes.state(vol))
        objs.append((o.name, o.type, tuple(np.array(o.matrix_world).ravel().round(12)),
                     getattr(o.data, "name", None), vol_props,
                     tuple(sorted((k, str(o[k])) for k in o.keys() if k.startswith("pbvr_") and k != "pbvr_import_report"))))
    try:  # the clip region itself: clip objects may be hidden, or meshes PBVR does not draw
        clip = tuple(map(tuple, clip_objects.scene_region(scene).to_list()))
    except Exception as exc:  # a degenerate clip object: the render reports it
        clip = str(exc)
    return (_props(scene.pbvr), scene.frame_current, tuple(objs), len(volumes.volumes(scene)), clip)


class ViewportSession:
    """One viewport's ensemble. Call :meth:`data_changed` from ``view_update``, then per draw
    :meth:`sync` (the region's camera) and :meth:`step`; :meth:`image` is the running mean."""

    def __init__(self):
        self.renderer = None
        self.frame = None
        self.key = None  # (camera matrices, size) of the running ensemble
        self.last_key = None  # of the last sync: the view is still when they agree
        self.divisor = 1
        self.fingerprint = None
        self.dirty = True
        self.message = ""
        self.rebuilds = 0
        self.step_s = 0.0

    # -- change tracking ---------------------------------------------------------------------
    def data_changed(self, scene=None) -> bool:
        """A depsgraph update: mark the ensemble for a rebuild if the scene's fingerprint moved
        (always when ``scene`` is None). Returns whether it did."""
        if scene is not None:
            fp = fingerprint(scene)
            if fp == self.fingerprint:
                return False
            self.fingerprint = fp
        self.dirty = True
        return True

    @staticmethod
    def _camera_key(cam: camera_mod.Camera) -> tuple:
        return (cam.type, tuple(np.round(cam.view_matrix().ravel(), 12)), round(cam.fov_deg, 12),
                round(cam.ortho_scale, 12), cam.width, cam.height)

    def sync(self, scene, depsgraph, cam: camera_mod.Camera, status=None) -> bool:
        """Bring the ensemble to ``cam`` (full size): rebuild it if the data changed or the view did.
        Returns True if a new ensemble was started."""
        key = self._camera_key(cam)
        moving = self.last_key is not None and key != self.last_key
        self.last_key = key
        divisor = max(1, int(scene.pbvr.viewport_divisor)) if moving else 1
        if not self.dirty and key == self.key and divisor == self.divisor:
            return False
        if not self.dirty and key == self.key and self.renderer is not None and divisor > self.divisor:
            return False  # a finer ensemble of this very view is running: keep it
        self._build(scene, depsgraph, cam, divisor, status)
        self.key, self.divisor, self.dirty = key, divisor, False
        return True

    def _build(self, scene, depsgraph, cam, divisor, status):
        self.renderer, self.frame, self.message = None, None, ""
        self.rebuilds += 1
        small = cam.with_size(max(1, cam.width // divisor), max(1, cam.height // divisor))
        frame = frame_mod.prepare_frame(scene, depsgraph, small)
        # what the legend's draw handler shows (addon/ui/viewport_legend.py): made again when the data,
        # TF or settings changed, not when only the view moved
        if scene.pbvr.legend and (self.dirty or scene.name not in STATE.legend_sources):
            with volumes.evaluated_in(depsgraph):
                rendering.legend_source(scene)
        if frame.path != "streaming":
            self.message = f"the viewport shows streaming volumes only ({frame.reason}); render with F12"
            return
        self.frame = frame
        self.renderer, _ = frame_mod.streaming_renderer(scene, frame, status)

    # -- repetitions ---------------------------------------------------------------------------
    def done(self, scene) -> bool:
        r = self.renderer
        if r is None:
            return True
        s = scene.pbvr
        if s.target_error > 0 and r.repetitions >= 1:
            return r.rms_error() <= s.target_error or r.repetitions >= max(s.max_repetitions, s.repetition_level)
        return r.repetitions >= s.repetition_level

    def needs_redraw(self, scene) -> bool:
        """More to do: repetitions left, or a reduced-resolution ensemble to refine."""
        return self.renderer is not None and (not self.done(scene) or self.divisor > 1)

    def step(self, scene, budget_s: float = SLICE_S) -> bool:
        """Repetitions for about ``budget_s`` seconds (at least one); True when the ensemble is done."""
        r = self.renderer
        if r is None or self.done(scene):
            return True
        t0 = time.perf_counter()
        while not self.done(scene):
            r.step(1)
            if time.perf_counter() - t0 >= budget_s:
                break
        self.step_s += time.perf_counter() - t0
        return self.done(scene)

    def image(self):
        return None if self.renderer is None else self.renderer.image()

    def status(self, scene) -> str:
        if self.renderer is None:
            return self.message or "nothing to show"
        r, s = self.renderer, scene.pbvr
        size = f" at 1/{self.divisor} resolution" if self.divisor > 1 else ""
        err = r.rms_error() if r.repetitions else float("nan")
        goal = s.repetition_level if s.target_error <= 0 else max(s.repetition_level, s.max_repetitions)
        return f"{r.repetitions}/{goal} repetitions, RMS error {err:.4f}{size}"


def upscale(rgba: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour enlargement of a reduced-resolution viewport image to the region size."""
    h, w = rgba.shape[:2]
    rows = np.minimum((np.arange(height) * h) // height, h - 1)
    cols = np.minimum((np.arange(width) * w) // width, w - 1)
    return rgba[rows][:, cols]
