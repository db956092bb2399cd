"""A volume's opacity from other fields: its settings ↔ the core's combined opacity
(:mod:`.core.opacity`). The settings live on ``Object.pbvr_volume``:

- ``opacity_field`` / ``opacity_component``: colour by the volume's Field, opacity by this one (the
  TF's opacity curve spans this field's data range; empty: the colour field's, as before);
- ``opacity_expression`` with ``opacity_curves``: a multivariate opacity, e.g. ``a*b`` with curves
  ``a=density:0,0,1,0.8; b=vorticity:0,0,5,1`` (``;`` or new lines between curves, knots in data
  units, ``FIELD[COMPONENT]`` picks a component). It takes the place of the opacity field.

Scripts set them with :func:`set_opacity`; renders read them through
:func:`.volumes.settings_opacity`.
"""
from __future__ import annotations

from . import tf_nodes, volumes
from ..core import opacity as core_opacity


def set_opacity(obj, field: str = "", component: str = "", expression: str = "", curves=()) -> None:
    """Set a volume's opacity source: ``field`` (and ``component``), or ``expression`` with
    ``curves`` (specs ``name=FIELD:s0,a0,...`` or :class:`~.core.opacity.OpacityCurve`), or
    nothing (the colour field's own opacity). Checked against the volume's mesh first: a bad
    expression, curve or field name raises and leaves the settings as they were."""
    specs = [c if isinstance(c, str) else _spec(c) for c in (curves or ())]
    s = obj.pbvr_volume
    mesh = volumes.volume_mesh(s)
    core_opacity.build(volumes.transfer_function(s, mesh), mesh, field, component, expression, specs,
                       color_field=volumes.volume_field(s, mesh))  # raises on anything wrong
    s.opacity_field = field or ""
    s.opacity_component = core_opacity.fields.normalize_component(component) or "magnitude" if field else "magnitude"
    s.opacity_expression = expression or ""
    s.opacity_curves = "; ".join(specs)


def _spec(c: core_opacity.OpacityCurve) -> str:
    fld = f"{c.field}[{c.component}]" if c.component else c.field
    return f"{c.name}={fld}:" + ",".join(repr(float(v)) for v in c.describe()["points"])


def add_curve(obj, name: str = "", field: str = "", component: str = "", x=(0.0, 1.0), a=(0.0, 0.5)):
    """A new curve of the volume's opacity expression, with its curve widget: ``name`` (default the
    first free letter), on ``field`` (default the volume's field), knots ``x`` on [0, 1] of the
    field's data range with opacities ``a``. The new item, made the list's active one."""
    s = obj.pbvr_volume
    taken = {c.name for c in s.opacity_curve_list}
    name = name or next(ch for ch in "abcdefghijklmnopqrstuvwxyz" if ch not in taken)
    if name in taken:
        raise core_opacity.OpacityExpressionError(f"the volume already has an opacity curve named {name!r}")
    core_opacity.OpacityCurve(name, field or s.field, component, [0.0, 1.0], [0.0, 0.0])  # checks the name
    item = s.opacity_curve_list.add()
    item.name, item.field = name, field or s.field
    item.component = core_opacity.fields.normalize_component(component) or "magnitude" if component else s.component
    tf_nodes.add_curve_node(obj, item, x, a)
    s.opacity_curve_index = len(s.opacity_curve_list) - 1
    return item


def remove_curve(obj, index: int) -> None:
    """Remove curve ``index`` of the volume's list, and its widget's node."""
    s = obj.pbvr_volume
    if not 0 <= index < len(s.opacity_curve_list):
        return
    tf_nodes.remove_curve_node(s, s.opacity_curve_list[index])
    s.opacity_curve_list.remove(index)
    s.opacity_curve_index = max(0, min(s.opacity_curve_index, len(s.opacity_curve_list) - 1))
