"""Where the PBVR panels sit, once: mixins for ``bpy.types.Panel`` subclasses (the panels live in
panels.py, clip_objects.py and operators/cycles.py)."""
from __future__ import annotations


class RenderPropertiesPanel:
    """A panel of the Render Properties, shown while the PBVR engine is the scene's."""

    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    COMPAT_ENGINES = {"PBVR"}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES


class SidebarPanel:
    """A panel of the 3D Viewport's sidebar, in its PBVR tab."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PBVR"
