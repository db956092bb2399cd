"""The differences between the Blender versions PBVR supports (4.2 LTS to 5.3), in one place.

Every function here tests for the feature it needs (an attribute, a socket), never for a version
string, so a Blender between the tested ones, or a later one that keeps an API, takes the right
branch by itself. What differs:

- **The compositor.** 4.2 to 4.5: the scene owns one node tree (``scene.node_tree`` after
  ``scene.use_nodes = True``) ending in a Composite node. 5.0 to 5.2: the scene points at a
  compositor node group (``scene.compositing_node_group``) ending in a Group Output. 5.3: the scene
  holds a stack of compositor effects (``scene.compositor_effects``), each with a node group (5.3
  keeps ``compositing_node_group`` with a warning that it goes away in 6.0).
- **The Set Alpha node's mode**: a ``mode`` property before 5.0, a ``Type`` menu socket after.
- **F-Curves of an action**: layered actions with slots and channel bags, reached through
  ``bpy_extras.anim_utils`` from 5.0; ``action.fcurves`` before (4.4 and 4.5 have slots, and their
  ``action.fcurves`` reaches the first slot's channel bag).
- **A new material's node tree**: ``None`` before 5.0 until ``use_nodes`` is set (5.0 always has
  one and deprecates ``use_nodes``).
- **Point clouds from Python**: a mesh converts to a PointCloud object where the Convert operator
  offers that target (5.0 has it, 4.2 not); elsewhere the points stay a mesh's vertices, drawn as
  points by a Geometry Nodes modifier (Mesh to Points, radius from the ``radius`` attribute). Both
  keep the same point attributes (``position``, ``value``, ...).
- **Command-line commands of an extension** (``blender -c pbvr ...``): ``bpy.utils.register_cli_command``
  from 4.2 on.
"""
from __future__ import annotations

import bpy

#: The custom property that marks a compositor node tree as PBVR's (its value is the group's name):
#: before 5.0 the scene's own tree cannot be renamed or swapped, so ownership is a tag on it.
OWNER_KEY = "pbvr_compositor"


# -- the compositor ------------------------------------------------------------------------------
def _effects(scene):
    return getattr(scene, "compositor_effects", None)


def compositor(scene):
    """The node tree that composites ``scene``'s renders now, or None."""
    effects = _effects(scene)
    if effects is not None:
        active = effects.active
        return active.node_group if active is not None else None
    if hasattr(scene, "compositing_node_group"):
        return scene.compositing_node_group
    return scene.node_tree if scene.use_nodes else None


def compositor_owner(tree) -> str | None:
    """The name under which :func:`new_compositor` made ``tree`` (None for a tree of the user's)."""
    if tree is None:
        return None
    if tree.get(OWNER_KEY):
        return str(tree[OWNER_KEY])
    return None


def new_compositor(scene, name: str):
    """An empty compositor tree named ``name``, in use for ``scene``, and its output node:
    ``(tree, output)``. The output node's first input takes the final image."""
    if _effects(scene) is not None or hasattr(scene, "compositing_node_group"):
        tree = bpy.data.node_groups.get(name)
        if tree is None or tree.bl_idname != "CompositorNodeTree":
            tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
        tree.nodes.clear()
        tree.links.clear()
        if not any(getattr(i, "in_out", None) == "OUTPUT" for i in tree.interface.items_tree):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        effects = _effects(scene)
        if effects is not None:
            effect = next((e for e in effects if e.node_group is tree), None) or effects.new(name=name)
            effect.node_group = tree
            effects.active = effect
        else:
            scene.compositing_node_group = tree
        out = tree.nodes.new("NodeGroupOutput")
    else:  # one tree per scene, ending in a Composite node
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        tree.links.clear()
        out = tree.nodes.new("CompositorNodeComposite")
    tree[OWNER_KEY] = name
    return tree, out


def remove_compositor(scene, name: str) -> None:
    """Stop compositing ``scene`` with the tree :func:`new_compositor` made as ``name`` (a
    compositor of the user's stays)."""
    effects = _effects(scene)
    if effects is not None:
        for effect in [e for e in effects if compositor_owner(e.node_group) == name]:
            effects.remove(effect)
    elif hasattr(scene, "compositing_node_group"):
        if compositor_owner(scene.compositing_node_group) == name:
            scene.compositing_node_group = None
    elif scene.use_nodes and compositor_owner(scene.node_tree) == name:
        scene.node_tree.nodes.clear()
        del scene.node_tree[OWNER_KEY]
        scene.use_nodes = False


def set_alpha_replace(node) -> None:
    """A Set Alpha node in its Replace Alpha mode."""
    if "Type" in node.inputs:
        node.inputs["Type"].default_value = "Replace Alpha"
    else:
        node.mode = "REPLACE_ALPHA"


# -- animation -----------------------------------------------------------------------------------
def fcurve_ensure(id_data, path: str, index: int):
    """The F-Curve of ``id_data``'s action for (path, index), made if missing (with the action, and
    its slot where actions have slots)."""
    ad = id_data.animation_data or id_data.animation_data_create()
    if ad.action is None:
        ad.action = bpy.data.actions.new(id_data.name + " Action")
    from bpy_extras import anim_utils

    if hasattr(ad, "action_slot") and hasattr(anim_utils, "action_ensure_channelbag_for_slot"):
        # 5.0+: channel bags per slot (4.4 and 4.5 have slots, but their action.fcurves still
        # reaches the first slot's channel bag and their anim_utils lacks these helpers)
        if ad.action_slot is None:
            slot = next((sl for sl in ad.action.slots if sl.target_id_type == id_data.id_type), None)
            ad.action_slot = slot or ad.action.slots.new(id_type=id_data.id_type, name=id_data.name)
        fcurves = anim_utils.action_ensure_channelbag_for_slot(ad.action, ad.action_slot).fcurves
    else:
        fcurves = ad.action.fcurves
    fc = fcurves.find(path, index=index) or fcurves.new(path, index=index)
    if getattr(ad, "action_slot", "none") is None and len(ad.action.slots):  # 4.4, 4.5: the slot that
        ad.action_slot = ad.action.slots[0]  # action.fcurves made, else the curves are not evaluated
    return fc


def action_fcurves(ad) -> list:
    """The F-Curves of an ID's action (none where ``ad`` or its action is None): in its slot's
    channel bag where actions have slots (4.4 on), else the action's own."""
    if ad is None or ad.action is None:
        return []
    from bpy_extras import anim_utils

    if not (hasattr(ad, "action_slot") and hasattr(anim_utils, "action_get_channelbag_for_slot")):
        return list(ad.action.fcurves)
    if ad.action_slot is None:
        return []
    bag = anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot)
    return list(bag.fcurves) if bag is not None else []


# -- materials -----------------------------------------------------------------------------------
def material_node_tree(mat):
    """``mat``'s shader node tree, switched on where a new material has none (before 5.0)."""
    if mat.node_tree is None:
        mat.use_nodes = True
    return mat.node_tree


# -- point clouds --------------------------------------------------------------------------------
MESH_TO_POINTS = "PBVR Mesh to Points"


def _converts_to_point_clouds() -> bool:
    target = bpy.ops.object.convert.get_rna_type().properties["target"]
    return "POINTCLOUD" in target.enum_items.keys()


def _mesh_to_points_group():
    """The Geometry Nodes group Mesh to Points (radius: the ``radius`` attribute, material: the
    modifier's input), made once per file."""
    ng = bpy.data.node_groups.get(MESH_TO_POINTS)
    if ng is not None and ng.bl_idname == "GeometryNodeTree":
        return ng
    ng = bpy.data.node_groups.new(MESH_TO_POINTS, "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Material", in_out="INPUT", socket_type="NodeSocketMaterial")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = ng.nodes, ng.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    m2p = nodes.new("GeometryNodeMeshToPoints")
    radius = nodes.new("GeometryNodeInputNamedAttribute")
    radius.data_type = "FLOAT"
    radius.inputs["Name"].default_value = "radius"
    setmat = nodes.new("GeometryNodeSetMaterial")
    links.new(gin.outputs[0], m2p.inputs["Mesh"])
    links.new(radius.outputs["Attribute"], m2p.inputs["Radius"])
    links.new(m2p.outputs["Points"], setmat.inputs["Geometry"])
    links.new(gin.outputs[1], setmat.inputs["Material"])
    links.new(setmat.outputs["Geometry"], gout.inputs[0])
    return ng


def points_object(name: str, positions, collection):
    """An object of ``len(positions)`` points (float32 (n, 3) in its own frame) linked to
    ``collection``, whose data takes point attributes (``data.attributes.new(name, type, "POINT")``):
    a PointCloud where a mesh converts to one, else a mesh drawn as points (see the module doc)."""
    import numpy as np

    me = bpy.data.meshes.new(name)
    me.vertices.add(len(positions))
    me.vertices.foreach_set("co", np.ascontiguousarray(positions, dtype=np.float32).ravel())
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    if not _converts_to_point_clouds():
        mod = obj.modifiers.new("Points", "NODES")
        mod.node_group = _mesh_to_points_group()
        return obj
    view_layer = bpy.context.view_layer
    with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=[obj],
                                   selected_editable_objects=[obj]):
        prev = view_layer.objects.active
        view_layer.objects.active = obj
        obj.select_set(True)  # the operator's poll wants the active base selected
        bpy.ops.object.convert(target="POINTCLOUD")
        obj.select_set(False)
        view_layer.objects.active = prev
    if me.users == 0:
        bpy.data.meshes.remove(me)
    return obj


def set_points_material(obj, mat) -> None:
    """Give the points of :func:`points_object` the material ``mat``."""
    obj.data.materials.append(mat)
    mod = obj.modifiers.get("Points")
    if mod is not None and mod.type == "NODES":  # the Set Material node's input
        ident = next(i.identifier for i in mod.node_group.interface.items_tree
                     if getattr(i, "in_out", None) == "INPUT" and i.socket_type == "NodeSocketMaterial")
        mod[ident] = mat


def point_count(data) -> int | None:
    """The number of points of a :func:`points_object`'s data (None for other data)."""
    if isinstance(data, bpy.types.Mesh):
        return len(data.vertices)
    points = getattr(data, "points", None)
    return None if points is None else len(points)


def remove_data(data) -> None:
    """Remove a :func:`points_object`'s data block once nothing uses it."""
    if data is None or data.users:
        return
    if isinstance(data, bpy.types.Mesh):
        bpy.data.meshes.remove(data)
    else:
        bpy.data.pointclouds.remove(data)


# -- command-line commands -----------------------------------------------------------------------
def register_cli_command(name: str, fn):
    """``blender -c NAME ARGS...`` runs ``fn(ARGS)`` (its return value is the exit code); the handle
    to unregister, or None where this Blender has no extension commands."""
    register = getattr(bpy.utils, "register_cli_command", None)
    return register(name, fn) if register is not None else None


def unregister_cli_command(handle) -> None:
    if handle is not None:
        bpy.utils.unregister_cli_command(handle)


# -- properties -----------------------------------------------------------------------------------
# The options of a file-path StringProperty that may hold a path relative to the .blend (``//...``):
# Blender 4.5+ warns when such a path is stored in a property without the flag; 4.2 has no flag.
BLEND_RELATIVE_PATH = ({"PATH_SUPPORTS_BLEND_RELATIVE"}
                       if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else set())
