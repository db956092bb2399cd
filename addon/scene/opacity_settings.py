"""A volume's opacity from other fields (issue 16 §2): its settings ↔ the core's combined opacity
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

from . import volumes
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
