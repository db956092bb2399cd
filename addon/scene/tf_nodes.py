"""The graphical transfer function: per volume a hidden node group
``.PBVR TF <object>`` (a ShaderNodeTree in ``bpy.data.node_groups`` with a fake user, pointed to by
``pbvr_volume.tf_tree``) holding a ColorRamp (``ShaderNodeValToRGB``, node "Color Map") and an opacity
curve (``ShaderNodeFloatCurve``, node "Opacity"), drawn in the volume panel with
``template_color_ramp`` and ``template_curve_mapping``.

Mapping. The ramp's and the curve's x in [0, 1] span the TF's scalar range [min, max] (Auto Range
or Min/Max); the ramp gives the colour (its RGB scene-linear, as Blender's ramps hold colours and as
the TF uses them: a colour map enters through :func:`.core.colormaps.display_to_linear`, so the
widget shows the map as matplotlib draws it; its alpha is not used), the curve's y the opacity α
per unit length (``unit_length``).

Reading them into the core's piecewise-linear TF:

- ramp, interpolation Linear in RGB: its elements are the colour knots, exactly (float32);
  any other interpolation is sampled with ``ColorRamp.evaluate`` at 257 points (error: that of a
  piecewise-linear fit at spacing 1/256);
- curve, every point with Vector handles (what loading writes): its points are the opacity knots
  exactly, held flat outside them (Extend Horizontal; Extrapolated adds end knots on the end
  segments' lines). Points with Auto handles: ``CurveMapping.evaluate`` (after ``update()``) at 257
  points of [0, 1]; Blender's own evaluation is linear between the 257 samples of its table over the
  clip range, so the knots reproduce ``evaluate`` exactly (to float32; tested). With vector handles
  ``evaluate`` itself differs from the point polyline by up to the table resolution at kinks: PBVR
  uses the polyline.

Writing: a colour map with more than 32 knots (Blender's limit on ramp elements) is reduced to 32
with :func:`.core.colormaps.ramp_fit`, by the error as displayed (viridis, plasma, magma, coolwarm:
under one 8-bit step; :data:`.core.tf_graph.COLORMAP_RAMP_ERROR`); opacity knots go into the curve
as Vector-handle points (coincident x, a step, are pulled 1e-6 apart).

Exactness and old files. The numeric properties (``colormap``, ``custom_colors``,
``opacity_points``) stay and are kept in step: whatever writes them (the colour-map menu, a preset,
``api.set_transfer_function``, scripts) rewrites the ramp/curve, and the node group records the
signature of what it wrote. While the ramp (or the curve) still has that signature the TF is
taken from the properties, bit for bit as before this node group existed (plasma keeps its 57
knots); once it is edited, keyframed to another value or animated, it is taken from the
ramp (curve). A volume without a node group (a file saved before it existed) renders from its
properties as it did, and gets its node group when the file is opened (a ``load_post`` handler) or
with *Create Graphical TF*.

Colour space of old files. Files saved before the colours were converted at the door hold display
(sRGB-encoded) values in their ramps and in ``custom_colors`` (a loaded preset's ``RGBPoints`` as
they were), taken as linear. The node group carries :data:`COLOR_VERSION` under
:data:`COLOR_VERSION_KEY`; a file opened whose node group has none (or a volume without a node
group) is migrated once (:func:`migrate_colors`): ramp elements, their keyframes and
``custom_colors`` become linear, the signature is recorded again if the ramp was untouched, and the
stamp is set, so opening it again changes nothing.

Keyframes. Ramp elements' ``position`` and ``color`` take keyframes the usual way (I over the
field). Blender cannot keyframe curve-mapping points (``keyframe_insert`` on
``points[i].location`` fails: "could not make path"), but F-Curves on the node group with the
path ``nodes["Opacity"].mapping.curves[0].points[i].location`` are evaluated by the animation system:
:func:`keyframe_curve` (operator *Keyframe Opacity Curve*) writes them for every point at the
current frame. A render reads the node group evaluated in its own depsgraph at the frame being
rendered (``api.evaluated_in``), so ``-f N`` and ``-a`` see the frame's TF.
"""
from __future__ import annotations

import json

import bpy
import numpy as np

from . import app_handlers, compat
from ..core import tf_graph
from ..core import colormaps

TREE_PREFIX = ".PBVR TF "
COLOR_NODE = "Color Map"
OPACITY_NODE = "Opacity"
RAMP_SIG = "pbvr_ramp_signature"
COLOR_VERSION_KEY = "pbvr_color_version"
COLOR_VERSION = 1  # 1: the ramp and custom_colors hold scene-linear colours
CURVE_SIG = "pbvr_curve_signature"
STEP_GAP = 1e-6  # coincident opacity knots (a step) are pulled this far apart in the curve
_syncing = 0  # > 0 while this module writes properties: their update callbacks do nothing


# -- the node group -----------------------------------------------------------------------------
def tree_of(settings):
    """The volume's node group, or None (none yet, or one without the two nodes)."""
    tree = getattr(settings, "tf_tree", None)
    if tree is None or tree.nodes.get(COLOR_NODE) is None or tree.nodes.get(OPACITY_NODE) is None:
        return None
    return tree


def ensure_tree(obj):
    """The volume's node group, made from its numeric properties when it has none (migration)."""
    s = obj.pbvr_volume
    tree = tree_of(s)
    if tree is not None:
        return tree
    tree = bpy.data.node_groups.new(TREE_PREFIX + obj.name, "ShaderNodeTree")
    tree.use_fake_user = True
    ramp = tree.nodes.new("ShaderNodeValToRGB")
    ramp.name = ramp.label = COLOR_NODE
    curve = tree.nodes.new("ShaderNodeFloatCurve")
    curve.name = curve.label = OPACITY_NODE
    curve.location = (0.0, -300.0)
    tree[COLOR_VERSION_KEY] = COLOR_VERSION  # made from the properties, which are linear by now
    s.tf_tree = tree
    sync_from_properties(obj)
    return tree


# -- numeric properties ↔ knots on [0, 1] ------------------------------------------------------
def property_colors(s) -> tuple[np.ndarray, np.ndarray]:
    """Colour knots (x on [0, 1], rgb) of the numeric properties (as the TF always read them)."""
    if s.colormap == "CUSTOM" and s.custom_colors:
        knots = np.asarray(json.loads(s.custom_colors), dtype=np.float64).reshape(-1, 4)
        return knots[:, 0], knots[:, 1:]
    name = s.colormap if colormaps.is_colormap(s.colormap) else "viridis"
    return colormaps.colormap_knots(name)


def property_opacity(s) -> tuple[np.ndarray, np.ndarray]:
    """Opacity knots (x on [0, 1], α) of ``opacity_points`` (stable sort by position)."""
    pts = sorted(((p.position, p.alpha) for p in s.opacity_points), key=lambda pa: pa[0])
    if not pts:
        pts = [(0.0, 0.0), (1.0, 0.1)]
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])


# -- ramp -----------------------------------------------------------------------------------------
def ramp_signature(node) -> str:
    cr = node.color_ramp
    return json.dumps([cr.interpolation, cr.color_mode, cr.hue_interpolation,
                       [[e.position, *e.color] for e in cr.elements]])


def write_ramp(node, x, rgb) -> float:
    """Scene-linear colour knots into the ramp (Linear, RGB: Blender's ramps hold scene-linear
    colours), reduced to 32; returns the reduction's max error in display values."""
    x = np.asarray(x, dtype=np.float64)
    rgb = np.asarray(rgb, dtype=np.float64).reshape(-1, 3)
    idx, err = colormaps.ramp_fit(x, rgb)
    cr = node.color_ramp
    cr.color_mode = "RGB"
    cr.interpolation = "LINEAR"
    els = cr.elements
    while len(els) > 1:
        els.remove(els[len(els) - 1])
    els[0].position = float(np.clip(x[idx[0]], 0.0, 1.0))
    els[0].color = (*rgb[idx[0]].tolist(), 1.0)
    for i in idx[1:]:  # increasing positions: each new element is the last one
        e = els.new(float(np.clip(x[i], 0.0, 1.0)))
        e.color = (*rgb[i].tolist(), 1.0)
    return err


def read_ramp(node) -> tuple[np.ndarray, np.ndarray]:
    cr = node.color_ramp
    if cr.interpolation == "LINEAR" and cr.color_mode == "RGB":
        els = sorted(((e.position, tuple(e.color)[:3]) for e in cr.elements), key=lambda pc: pc[0])
        x = np.array([p for p, _ in els], dtype=np.float64)
        rgb = np.array([c for _, c in els], dtype=np.float64)
        return x, rgb
    xs = np.linspace(0.0, 1.0, tf_graph.CURVE_SAMPLES)
    return xs, np.array([tuple(cr.evaluate(float(t)))[:3] for t in xs], dtype=np.float64)


# -- curve ----------------------------------------------------------------------------------------
def curve_signature(node) -> str:
    m = node.mapping
    return json.dumps([m.extend, m.use_clip, m.clip_min_x, m.clip_max_x, m.clip_min_y, m.clip_max_y,
                       [[*p.location, p.handle_type] for p in m.curves[0].points]])


def write_curve(node, x, a) -> None:
    """Opacity knots into the curve: Vector-handle points, Extend Horizontal, clipped to [0, 1]²."""
    x = np.clip(np.asarray(x, dtype=np.float64).ravel(), 0.0, 1.0)
    a = np.clip(np.asarray(a, dtype=np.float64).ravel(), 0.0, 1.0)
    if len(x) == 1:
        x, a = np.array([x[0], x[0]]), np.array([a[0], a[0]])
    order = np.argsort(x, kind="stable")
    x, a = x[order].copy(), a[order]
    for i in range(1, len(x)):  # a step: pull coincident knots apart (keeping their order)
        if x[i] <= x[i - 1]:
            x[i] = x[i - 1] + STEP_GAP
    if x[-1] > 1.0:  # steps at the end of the range: shift the run back inside
        x = x - (x[-1] - 1.0)
    m = node.mapping
    m.use_clip = True
    m.clip_min_x, m.clip_max_x, m.clip_min_y, m.clip_max_y = 0.0, 1.0, 0.0, 1.0
    m.extend = "HORIZONTAL"
    pts = m.curves[0].points
    while len(pts) > 2:
        pts.remove(pts[len(pts) - 1])
    pts[0].location = (float(x[0]), float(a[0]))
    pts[1].location = (float(x[-1]), float(a[-1]))
    for xi, ai in zip(x[1:-1], a[1:-1]):
        pts.new(float(xi), float(ai))
    for p in pts:
        p.handle_type = "VECTOR"
    m.update()


def read_curve(node) -> tuple[np.ndarray, np.ndarray]:
    m = node.mapping
    c = m.curves[0]
    pts = sorted(((p.location[0], p.location[1], p.handle_type) for p in c.points), key=lambda q: q[0])
    lo_y, hi_y = (m.clip_min_y, m.clip_max_y) if m.use_clip else (0.0, 1.0)
    if all(h == "VECTOR" for _, _, h in pts):
        x = np.array([p[0] for p in pts], dtype=np.float64)
        y = np.array([p[1] for p in pts], dtype=np.float64)
        if m.extend == "EXTRAPOLATED" and len(x) >= 2:
            x0, x1 = min(m.clip_min_x, 0.0), max(m.clip_max_x, 1.0)
            ends = []
            if x[1] > x[0] and x0 < x[0]:
                ends.append((0, x0, y[0] + (y[1] - y[0]) * (x0 - x[0]) / (x[1] - x[0])))
            if x[-1] > x[-2] and x1 > x[-1]:
                ends.append((len(x), x1, y[-1] + (y[-1] - y[-2]) * (x1 - x[-1]) / (x[-1] - x[-2])))
            for pos, xe, ye in reversed(ends):
                x, y = np.insert(x, pos, xe), np.insert(y, pos, ye)
        return x, np.clip(y, max(lo_y, 0.0), min(hi_y, 1.0))
    m.update()  # handles and table after an edit or an animated point
    m.initialize()
    xs = np.linspace(m.clip_min_x, m.clip_max_x, tf_graph.CURVE_SAMPLES)
    ys = np.array([m.evaluate(c, float(t)) for t in xs], dtype=np.float64)
    return xs, np.clip(ys, 0.0, 1.0)


# -- properties → tree, tree → knots --------------------------------------------------------------
def write_tree(obj, colors=None, opacity=None) -> None:
    """Write colour knots and/or opacity knots (x on [0, 1]) into the volume's node group and
    record what was written (the properties hold the same TF)."""
    tree = ensure_tree(obj)
    if colors is not None:
        node = tree.nodes[COLOR_NODE]
        write_ramp(node, *colors)
        tree[RAMP_SIG] = ramp_signature(node)
    if opacity is not None:
        node = tree.nodes[OPACITY_NODE]
        write_curve(node, *opacity)
        tree[CURVE_SIG] = curve_signature(node)


def sync_from_properties(obj, colors: bool = True, opacity: bool = True) -> None:
    s = obj.pbvr_volume
    write_tree(obj, property_colors(s) if colors else None, property_opacity(s) if opacity else None)


def normalized_knots(settings):
    """((colour x, rgb), (opacity x, α)) on [0, 1] for a volume's settings (original or evaluated):
    from the ramp/curve where they differ from what was last written, else from the properties."""
    colors, opacity = property_colors(settings), property_opacity(settings)
    tree = tree_of(settings)
    if tree is not None:
        ramp, curve = tree.nodes[COLOR_NODE], tree.nodes[OPACITY_NODE]
        if ramp_signature(ramp) != tree.get(RAMP_SIG):
            colors = read_ramp(ramp)
        if curve_signature(curve) != tree.get(CURVE_SIG):
            opacity = read_curve(curve)
    return colors, opacity


def tree_knots(settings):
    """((colour x, rgb), (opacity x, α)) read from the ramp and the curve themselves (None without
    a node group): what the TF is once they are edited."""
    tree = tree_of(settings)
    if tree is None:
        return None
    return read_ramp(tree.nodes[COLOR_NODE]), read_curve(tree.nodes[OPACITY_NODE])


def state(settings) -> tuple:
    """The ramp's and curve's current values, for the viewport's fingerprint."""
    tree = tree_of(settings)
    if tree is None:
        return ()
    return ramp_signature(tree.nodes[COLOR_NODE]), curve_signature(tree.nodes[OPACITY_NODE])


# -- property update callbacks (properties.py) --------------------------------------------------------
def _owner(struct):
    obj = getattr(struct, "id_data", None)
    return obj if isinstance(obj, bpy.types.Object) and tree_of(obj.pbvr_volume) is not None else None


def on_colors_changed(self, context):
    """``colormap`` / ``custom_colors`` set: load them into the ramp."""
    obj = _owner(self)
    if obj is not None and not _syncing:
        sync_from_properties(obj, colors=True, opacity=False)


def on_opacity_changed(self, context):
    """An ``opacity_points`` value set: rewrite the curve from the points."""
    obj = _owner(self)
    if obj is not None and not _syncing:
        sync_from_properties(obj, colors=False, opacity=True)


class syncing:
    """``with syncing():`` property writes do not rewrite the node group on each value."""

    def __enter__(self):
        global _syncing
        _syncing += 1

    def __exit__(self, *exc):
        global _syncing
        _syncing -= 1


# -- keyframes on the curve -------------------------------------------------------------------------
def keyframe_curve(obj, frame: float | None = None) -> int:
    """Keyframe every point of the volume's opacity curve (x and y) at ``frame`` (default: the
    current frame) through F-Curves on the node group; returns the number of keys set. Keys belong
    to point indices: keep the number of points once it is keyed."""
    tree = ensure_tree(obj)
    frame = float(bpy.context.scene.frame_current if frame is None else frame)
    pts = tree.nodes[OPACITY_NODE].mapping.curves[0].points
    n = 0
    for i, p in enumerate(pts):
        path = f'nodes["{OPACITY_NODE}"].mapping.curves[0].points[{i}].location'
        for j in (0, 1):
            fc = compat.fcurve_ensure(tree, path, j)
            k = fc.keyframe_points.insert(frame, float(p.location[j]))  # or replaces the key there
            k.interpolation = "LINEAR"
            n += 1
    return n


# -- the histogram preview -------------------------------------------------------------------------
_previews = None
HISTOGRAMS: dict[str, tuple] = {}  # object name -> (key, core Histogram, preview name)


def histogram_key(obj) -> str:
    """What a histogram depends on, from the settings alone (draw() reads no files)."""
    s = obj.pbvr_volume
    return json.dumps([obj.name, bpy.path.abspath(s.filepath), s.field, s.component, s.block, s.use_auto_range,
                       s.range_mode, s.range_min, s.range_max, s.histogram_log, bpy.context.scene.frame_current])


def make_histogram(obj, h, width: int = 256, height: int = 64):
    """Put the bars of ``h``, the volume's core Histogram (``volumes.field_histogram``), into a
    preview image (``bpy.utils.previews``); returns ``h``."""
    import bpy.utils.previews

    global _previews
    s = obj.pbvr_volume
    img = tf_graph.histogram_image(tf_graph.histogram_heights(h.counts, s.histogram_log), width, height)
    if _previews is None:
        _previews = bpy.utils.previews.new()
    name = "hist:" + obj.name
    pv = _previews.get(name) or _previews.new(name)
    pv.image_size = (width, height)
    pv.image_pixels_float = img.ravel().tolist()
    HISTOGRAMS[obj.name] = (histogram_key(obj), h, name)
    return h


def histogram_icon(obj) -> int | None:
    """The icon id of the volume's histogram preview while it matches the volume's settings (None:
    compute it with *Histogram*; panels never read files in draw())."""
    entry = HISTOGRAMS.get(obj.name)
    if entry is None or _previews is None or entry[2] not in _previews or entry[0] != histogram_key(obj):
        return None
    return _previews[entry[2]].icon_id


# -- opening files saved before the node group, or before linear colours ----------------------
_RAMP_COLOR_PATH = f'nodes["{COLOR_NODE}"].color_ramp.elements['


def migrate_colors(obj) -> bool:
    """Make an old volume's colours linear, once (see the module's docstring): its
    ``custom_colors`` and, when it has a node group without the colour-version stamp, the ramp's
    elements and their keyframes. Returns whether anything was migrated."""
    from ..core.colormaps import display_to_linear

    s = obj.pbvr_volume
    tree = tree_of(s)
    if tree is not None and tree.get(COLOR_VERSION_KEY, 0) >= COLOR_VERSION:
        return False
    with syncing():
        if s.custom_colors:
            knots = np.asarray(json.loads(s.custom_colors), dtype=np.float64).reshape(-1, 4)
            knots[:, 1:] = display_to_linear(knots[:, 1:])
            s.custom_colors = json.dumps(knots.ravel().round(9).tolist())
    if tree is not None:
        ramp = tree.nodes[COLOR_NODE]
        untouched = ramp_signature(ramp) == tree.get(RAMP_SIG)
        for e in ramp.color_ramp.elements:
            e.color = (*display_to_linear(tuple(e.color)[:3]).tolist(), e.color[3])
        for fc in compat.action_fcurves(tree.animation_data):
            if fc.data_path.startswith(_RAMP_COLOR_PATH) and fc.data_path.endswith("].color") and fc.array_index < 3:
                for k in fc.keyframe_points:
                    k.co[1] = float(display_to_linear(k.co[1]))
                    k.handle_left[1] = float(display_to_linear(k.handle_left[1]))
                    k.handle_right[1] = float(display_to_linear(k.handle_right[1]))
                fc.update()
        if untouched:
            tree[RAMP_SIG] = ramp_signature(ramp)
        tree[COLOR_VERSION_KEY] = COLOR_VERSION
    return True


@bpy.app.handlers.persistent
def migrate_on_load(*_args):
    HISTOGRAMS.clear()  # another file: its volumes' histograms are computed again
    for obj in bpy.data.objects:
        s = getattr(obj, "pbvr_volume", None)
        if s is not None and s.enabled:
            migrate_colors(obj)
            if tree_of(s) is None:
                ensure_tree(obj)


def register():
    app_handlers.add("load_post", migrate_on_load)


def unregister():
    global _previews
    app_handlers.remove("load_post", migrate_on_load)
    if _previews is not None:
        bpy.utils.previews.remove(_previews)
        _previews = None
    HISTOGRAMS.clear()


# -- the opacity expression's curves, one curve widget each ---------------------------------------
CURVE_NODE_PREFIX = "Opacity Curve "


def curve_node(settings, item):
    """The Float Curve node of one of the volume's opacity-expression curves (None: none yet)."""
    tree = tree_of(settings)
    return tree.nodes.get(item.node) if tree is not None and item.node else None


def add_curve_node(obj, item, x=(0.0, 1.0), a=(0.0, 0.5)) -> None:
    """Give a curve item its node in the volume's node group: knots (x on [0, 1] of the field's
    data range, opacity a)."""
    tree = ensure_tree(obj)
    node = tree.nodes.new("ShaderNodeFloatCurve")
    node.name = node.label = CURVE_NODE_PREFIX + item.name
    node.location = (300.0, -300.0 * len([n for n in tree.nodes if n.name.startswith(CURVE_NODE_PREFIX)]))
    item.node = node.name
    write_curve(node, x, a)


def remove_curve_node(settings, item) -> None:
    node = curve_node(settings, item)
    if node is not None:
        node.id_data.nodes.remove(node)


def curve_list_specs(settings, mesh) -> list[str]:
    """The opacity curves of the volume's curve list as specs (``name=FIELD[COMPONENT]:s0,a0,...``
    in data units): each widget's knots on [0, 1] spread over its field's data range on ``mesh``."""
    from ..core.transfer_function import data_range

    specs = []
    for item in settings.opacity_curve_list:
        node = curve_node(settings, item)
        if node is None:
            continue
        sf = mesh.scalar_field(item.field, item.component or None)
        lo, hi = data_range(*sf.range)
        x, a = read_curve(node)
        pts = ",".join(f"{lo + float(xi) * (hi - lo)!r},{float(ai)!r}" for xi, ai in zip(x, a))
        fld = f"{sf.name}[{sf.component}]" if sf.component else sf.name
        specs.append(f"{item.name}={fld}:{pts}")
    return specs
