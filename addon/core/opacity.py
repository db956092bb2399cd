"""Opacity over more than one field: colour by one field, opacity by others.

A :class:`CombinedOpacity` is a small expression over named opacity *curves*; each curve is a
piecewise-linear α(v) of one field's scalar v (a field of the same mesh, picked by name and
component as :func:`.fields.scalar` does). At a point x the opacity per ``unit_length`` is

    α(x) = clip(f(α₁(v₁(x)), …, α_m(v_m(x))), 0, 1),     τ(x) = −ln(1 − min(α, 1 − ε)) / unit_length,

the same cap as :mod:`.transfer_function`. The colour still comes from the colour field's TF. Two
cases cover ParaView's "separate opacity array" and the common case of JAEA's transfer-function
synthesizer: ``f = a`` (one opacity field, :func:`separate_opacity`) and products or weighted sums
such as ``a*b`` or ``0.5*a + 0.5*b``.

The expression is parsed with :mod:`ast` against a whitelist (numbers, curve names, ``+ - * /``,
``**`` with a constant exponent, ``min``/``max``), never evaluated by Python: anything else (other
names, attributes, calls, subscripts, comparisons) is a :class:`OpacityExpressionError` naming it.

Why monotone: the particle sampler thins candidates against a per-cell bound, which must be a
*proven* bound of the combined density. On a linear cell each field's range is spanned by its nodal
values, so each curve's maximum over the cell is exact (``TransferFunction.max_alpha``); if f is
non-decreasing in each of its arguments then f(max α₁, …, max α_m) ≥ f(α₁(x), …) everywhere in the
cell, and clip, the cap and −ln(1 − ·) are non-decreasing too. The parser proves monotonicity
structurally (sums and min/max of non-decreasing terms, products of non-negative non-decreasing
terms, non-negative constant factors, division by a positive constant, a non-negative power of a
non-negative term; subtracting a constant is allowed, subtracting a curve is not) and refuses an
expression it cannot prove, e.g. ``1 - a``, with the reason.

Nothing here imports ``bpy``.
"""
from __future__ import annotations

import ast
import math
from dataclasses import dataclass, field as dc_field

import numpy as np

from . import fields
from .transfer_function import MAX_OPACITY, TransferFunction, TransferFunctionError, data_range

MAX_EXPRESSION_LENGTH = 400
MAX_CURVES = 8


class OpacityExpressionError(TransferFunctionError):
    """An opacity expression that is unsafe, malformed or not provably monotone."""


# -- the expression ------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Node:
    """One node of a parsed expression: ``op`` is "num", "var", "+", "-", "*", "/", "**", "neg",
    "min" or "max"; ``increasing`` means non-decreasing in every curve on [0, 1]^m, ``nonneg``
    non-negative there (both proven structurally)."""

    op: str
    args: tuple = ()
    value: float = 0.0
    name: str = ""
    increasing: bool = True
    nonneg: bool = True

    @property
    def constant(self) -> bool:
        return self.op == "num"


def _num(v: float) -> _Node:
    return _Node("num", value=float(v), nonneg=v >= 0)


_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}


def _where(node: ast.AST, text: str) -> str:
    seg = ast.get_source_segment(text, node)
    return f"{seg!r}" if seg else type(node).__name__


class OpacityExpression:
    """A parsed, proven-monotone opacity expression over the curve names ``names``."""

    def __init__(self, text: str, names):
        self.text = str(text).strip()
        self.names = tuple(names)
        if not self.text:
            raise OpacityExpressionError("the opacity expression is empty")
        if len(self.text) > MAX_EXPRESSION_LENGTH:
            raise OpacityExpressionError(f"the opacity expression is longer than {MAX_EXPRESSION_LENGTH} characters")
        try:
            tree = ast.parse(self.text, mode="eval")
        except SyntaxError as exc:
            raise OpacityExpressionError(f"opacity expression {self.text!r}: syntax error ({exc.msg})") from None
        self.root = self._build(tree.body)
        if not self.root.increasing:
            raise OpacityExpressionError(self._not_monotone)
        self.used = sorted({n for n in self._vars(self.root)})
        unused = [n for n in self.names if n not in self.used]
        if unused:
            raise OpacityExpressionError(f"opacity expression {self.text!r} does not use the curve(s) "
                                         f"{', '.join(unused)}")

    _not_monotone = ""

    def _vars(self, n: _Node):
        if n.op == "var":
            yield n.name
        for a in n.args:
            yield from self._vars(a)

    def _refuse(self, node, why: str):
        raise OpacityExpressionError(f"opacity expression {self.text!r}: {why} ({_where(node, self.text)}); "
                                     f"allowed: numbers, the curve names {', '.join(self.names) or '(none)'}, "
                                     f"+ - * / **, min(...), max(...)")

    def _build(self, node: ast.AST) -> _Node:
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                self._refuse(node, "only numbers are allowed as constants")
            if not math.isfinite(node.value):
                self._refuse(node, "a constant must be finite")
            return _num(node.value)
        if isinstance(node, ast.Name):
            if node.id not in self.names:
                self._refuse(node, f"unknown name {node.id!r}")
            return _Node("var", name=node.id)
        if isinstance(node, ast.UnaryOp):
            a = self._build(node.operand)
            if isinstance(node.op, ast.UAdd):
                return a
            if isinstance(node.op, ast.USub):
                if a.constant:
                    return _num(-a.value)
                return self._monotone(node, "a negated curve decreases as its opacity grows")
            self._refuse(node, f"operator {type(node.op).__name__} is not allowed")
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                self._refuse(node, f"operator {type(node.op).__name__} is not allowed")
            a, b = self._build(node.left), self._build(node.right)
            return self._binop(node, op, a, b)
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in ("min", "max"):
                self._refuse(node, "calls are not allowed, except min(...) and max(...)")
            if node.keywords or any(isinstance(x, ast.Starred) for x in node.args):
                self._refuse(node, "min/max take plain arguments")
            if len(node.args) < 2:
                self._refuse(node, f"{node.func.id} needs at least two arguments")
            args = tuple(self._build(x) for x in node.args)
            if all(x.constant for x in args):
                return _num((min if node.func.id == "min" else max)(x.value for x in args))
            nonneg = all(x.nonneg for x in args) if node.func.id == "min" else any(x.nonneg for x in args)
            return _Node(node.func.id, args, increasing=all(x.increasing for x in args), nonneg=nonneg)
        if isinstance(node, ast.Attribute):
            self._refuse(node, "attributes are not allowed")
        if isinstance(node, ast.Subscript):
            self._refuse(node, "subscripts are not allowed")
        self._refuse(node, f"{type(node).__name__} is not allowed")

    def _monotone(self, node, why: str) -> _Node:
        # not refused at once: the message names the sub-expression that breaks monotonicity
        if not self._not_monotone:
            self._not_monotone = (f"opacity expression {self.text!r} is not provably non-decreasing in every "
                                  f"curve ({_where(node, self.text)}: {why}); the particle density bound "
                                  f"needs that (use sums, products, min/max of curves, non-negative weights)")
        return _Node("bad", increasing=False, nonneg=False)

    def _binop(self, node, op: str, a: _Node, b: _Node) -> _Node:
        if a.constant and b.constant:
            try:
                v = {"+": lambda: a.value + b.value, "-": lambda: a.value - b.value, "*": lambda: a.value * b.value,
                     "/": lambda: a.value / b.value, "**": lambda: a.value ** b.value}[op]()
            except (ZeroDivisionError, OverflowError, ValueError):
                self._refuse(node, "a constant sub-expression has no finite value")
            if isinstance(v, complex) or not math.isfinite(v):
                self._refuse(node, "a constant sub-expression has no finite real value")
            return _num(v)
        inc = a.increasing and b.increasing
        if op == "+":
            return _Node("+", (a, b), increasing=inc, nonneg=a.nonneg and b.nonneg)
        if op == "-":
            if not b.constant:
                return self._monotone(node, "subtracting a curve decreases the opacity as that curve grows")
            return _Node("-", (a, b), increasing=a.increasing, nonneg=a.nonneg and b.value <= 0)
        if op == "*":
            for c, x in ((a, b), (b, a)):
                if c.constant:
                    if c.value < 0:
                        return self._monotone(node, "a negative factor")
                    return _Node("*", (a, b), increasing=x.increasing, nonneg=x.nonneg)
            if not (a.nonneg and b.nonneg):
                return self._monotone(node, "a product of terms that may be negative")
            return _Node("*", (a, b), increasing=inc, nonneg=True)
        if op == "/":
            if not b.constant or b.value <= 0:
                return self._monotone(node, "division only by a positive number")
            return _Node("/", (a, b), increasing=a.increasing, nonneg=a.nonneg)
        # op == "**"
        if not b.constant or b.value < 0:
            return self._monotone(node, "a power needs a non-negative constant exponent")
        if not a.nonneg:
            return self._monotone(node, "a power of a term that may be negative")
        return _Node("**", (a, b), increasing=a.increasing, nonneg=True)

    # -- evaluation ------------------------------------------------------------------------------
    def evaluate(self, env: dict) -> np.ndarray:
        """f over numpy arrays (broadcast): ``env`` maps each curve name to its α values."""
        def ev(n: _Node):
            if n.op == "num":
                return n.value
            if n.op == "var":
                return np.asarray(env[n.name], dtype=np.float64)
            v = [ev(a) for a in n.args]
            if n.op == "+":
                return v[0] + v[1]
            if n.op == "-":
                return v[0] - v[1]
            if n.op == "*":
                return v[0] * v[1]
            if n.op == "/":
                return v[0] / v[1]
            if n.op == "**":
                return np.power(np.maximum(v[0], 0.0), v[1])
            out = v[0]
            for x in v[1:]:
                out = np.minimum(out, x) if n.op == "min" else np.maximum(out, x)
            return out

        return np.asarray(ev(self.root), dtype=np.float64)

    def to_glsl(self, names: dict) -> str:
        """The expression in GLSL, ``names`` mapping each curve to a GLSL expression of its α."""
        def g(n: _Node) -> str:
            if n.op == "num":
                return repr(float(n.value))
            if n.op == "var":
                return f"({names[n.name]})"
            v = [g(a) for a in n.args]
            if n.op == "**":
                return f"pow(max({v[0]}, 0.0), {v[1]})"
            if n.op in ("min", "max"):
                out = v[0]
                for x in v[1:]:
                    out = f"{n.op}({out}, {x})"
                return out
            return f"({v[0]} {n.op} {v[1]})"

        return g(self.root)


# -- curves and the combined opacity --------------------------------------------------------------
@dataclass
class OpacityCurve:
    """α(v) piecewise linear in the scalar v of one field (knots in that field's data units)."""

    name: str
    field: str
    component: str
    x: np.ndarray
    a: np.ndarray
    _tf: TransferFunction = dc_field(init=False, repr=False)

    def __post_init__(self):
        if not self.name.isidentifier():
            raise OpacityExpressionError(f"curve name {self.name!r} is not a plain name (letters, digits, _)")
        if self.name in ("min", "max"):
            raise OpacityExpressionError(f"curve name {self.name!r} is taken by the function {self.name}(...)")
        x = np.asarray(self.x, dtype=np.float64).ravel()
        a = np.asarray(self.a, dtype=np.float64).ravel()
        if np.any((a < 0) | (a > 1)):
            raise OpacityExpressionError(f"curve {self.name}: opacities must be in [0, 1]")
        # the α part of a TF: its interpolation and its exact range maximum (sparse table)
        self._tf = TransferFunction(x[[0, -1]] if x.size else x, np.zeros((min(x.size, 2), 3)), x, a)
        self.x, self.a = self._tf.opacity_x, self._tf.opacity_a

    def alpha(self, v) -> np.ndarray:
        return self._tf.alpha(v)

    def max_alpha(self, lo, hi) -> np.ndarray:
        return self._tf.max_alpha(lo, hi)

    def min_alpha(self, lo, hi) -> np.ndarray:
        """min α over [lo, hi]: at an end or at a knot strictly inside (via the max of 1 − α)."""
        flipped = TransferFunction(self._tf.color_x, self._tf.color_rgb, self.x, 1.0 - self.a)
        return 1.0 - flipped.max_alpha(lo, hi)

    def describe(self) -> dict:
        return {"name": self.name, "field": self.field, "component": self.component,
                "points": np.column_stack([self.x, self.a]).ravel().tolist()}


class CombinedOpacity:
    """α = clip(f(α₁(v₁), …), 0, 1) over curves on the fields of one mesh; see the module notes."""

    def __init__(self, expression: str, curves: list[OpacityCurve], unit_length: float = 1.0):
        if not curves:
            raise OpacityExpressionError("an opacity expression needs at least one curve")
        if len(curves) > MAX_CURVES:
            raise OpacityExpressionError(f"at most {MAX_CURVES} opacity curves, not {len(curves)}")
        names = [c.name for c in curves]
        if len(set(names)) != len(names):
            raise OpacityExpressionError(f"curve names repeat: {', '.join(names)}")
        self.curves = list(curves)
        self.expression = OpacityExpression(expression, names)
        if not (math.isfinite(unit_length) and unit_length > 0):
            raise OpacityExpressionError(f"unit_length must be positive, not {unit_length}")
        self.unit_length = float(unit_length)
        # the distinct fields, and which one each curve reads
        self.fields: list[tuple[str, str]] = []
        self.field_of: list[int] = []
        for c in self.curves:
            key = (c.field, c.component or "")
            if key not in self.fields:
                self.fields.append(key)
            self.field_of.append(self.fields.index(key))

    @property
    def n_fields(self) -> int:
        return len(self.fields)

    def _combine(self, per_curve) -> np.ndarray:
        env = {c.name: a for c, a in zip(self.curves, per_curve)}
        return np.clip(self.expression.evaluate(env), 0.0, 1.0)

    def alpha(self, values) -> np.ndarray:
        """Combined α from the fields' values: ``values[i]`` the values of field i (``self.fields``),
        or one array with the fields along its last axis."""
        return self._combine([c.alpha(values[..., i] if isinstance(values, np.ndarray) else values[i])
                              for c, i in zip(self.curves, self.field_of)])

    def extinction_from_alpha(self, a) -> np.ndarray:
        return -np.log1p(-np.minimum(a, MAX_OPACITY)) / self.unit_length

    def extinction(self, values) -> np.ndarray:
        return self.extinction_from_alpha(self.alpha(values))

    def max_alpha(self, lo, hi) -> np.ndarray:
        """A proven upper bound of α over cells where field i spans [lo[i], hi[i]] (f non-decreasing
        in each curve, each curve's maximum exact)."""
        return self._combine([c.max_alpha(_col(lo, i), _col(hi, i)) for c, i in zip(self.curves, self.field_of)])

    def min_alpha(self, lo, hi) -> np.ndarray:
        """A proven lower bound of α over such cells (f at each curve's minimum)."""
        return self._combine([c.min_alpha(_col(lo, i), _col(hi, i)) for c, i in zip(self.curves, self.field_of)])

    def knots_of_field(self, i: int) -> np.ndarray:
        """Every knot of the curves on field i (where α is not linear in that field)."""
        ks = [c.x for c, j in zip(self.curves, self.field_of) if j == i]
        return np.unique(np.concatenate(ks))

    def describe(self) -> dict:
        return {"expression": self.expression.text, "unit_length": self.unit_length,
                "curves": [c.describe() for c in self.curves]}

    def fields_on(self, mesh) -> list:
        """The :class:`.mesh.ScalarField` of each opacity field on ``mesh``."""
        return [mesh.scalar_field(name, comp or None) for name, comp in self.fields]

    def __repr__(self) -> str:
        return f"CombinedOpacity({self.expression.text!r}, {[c.name + '=' + c.field for c in self.curves]})"


def _col(a, i):
    return a[..., i] if isinstance(a, np.ndarray) else a[i]


def separate_opacity(tf: TransferFunction, field: str, component: str, field_range) -> CombinedOpacity:
    """ParaView's separate opacity array: the TF's own opacity curve, moved from the TF's scalar
    range onto ``field_range`` of the opacity field (so presets, whose curves are given over the
    colour range, keep their shape), as the expression ``a``."""
    lo, hi = tf.scalar_range
    olo, ohi = (float(v) for v in field_range)
    span = hi - lo if hi > lo else 1.0
    x = olo + (tf.opacity_x - lo) / span * (ohi - olo)
    return CombinedOpacity("a", [OpacityCurve("a", field, component or "", x, tf.opacity_a)], tf.unit_length)


def with_opacity(tf: TransferFunction, opacity: CombinedOpacity | None) -> TransferFunction:
    """A copy of ``tf`` (its colours) whose opacity is ``opacity`` (None: the TF's own)."""
    out = TransferFunction(tf.color_x, tf.color_rgb, tf.opacity_x, tf.opacity_a, unit_length=tf.unit_length,
                           name=tf.name)
    if opacity is not None and not math.isclose(opacity.unit_length, tf.unit_length):
        opacity = CombinedOpacity(opacity.expression.text, opacity.curves, tf.unit_length)
    out.opacity = opacity
    return out


def opacity_of(tf) -> CombinedOpacity | None:
    """The combined opacity a TF carries (None for the ordinary one-field TF)."""
    return getattr(tf, "opacity", None)


# -- the command-line / settings spelling ---------------------------------------------------------
def parse_curve(spec: str) -> OpacityCurve:
    """``name=FIELD:s0,a0,s1,a1,...`` or ``name=FIELD[COMPONENT]:...`` (knots in data units)."""
    text = str(spec).strip()
    if "=" not in text or ":" not in text:
        raise OpacityExpressionError(f"opacity curve {spec!r}: expected name=FIELD:s0,a0,s1,a1,...")
    name, rest = text.split("=", 1)
    fld, pts = rest.rsplit(":", 1)
    name, fld = name.strip(), fld.strip()
    comp = ""
    if fld.endswith("]") and "[" in fld:
        fld, comp = fld[:-1].split("[", 1)
        fld, comp = fld.strip(), comp.strip()
    if not fld:
        raise OpacityExpressionError(f"opacity curve {spec!r}: no field name")
    try:
        vals = [float(v) for v in pts.split(",") if v.strip()]
    except ValueError:
        raise OpacityExpressionError(f"opacity curve {spec!r}: knots must be numbers s0,a0,s1,a1,...") from None
    if len(vals) < 2 or len(vals) % 2:
        raise OpacityExpressionError(f"opacity curve {spec!r}: give pairs s0,a0,s1,a1,... (at least one)")
    v = np.asarray(vals).reshape(-1, 2)
    order = np.argsort(v[:, 0], kind="stable")
    return OpacityCurve(name, fld, fields.normalize_component(comp), v[order, 0], v[order, 1])


def split_curves(text: str) -> list[str]:
    """Curve specs from one string (a volume setting): separated by ``;`` or new lines."""
    return [c.strip() for c in str(text or "").replace("\n", ";").split(";") if c.strip()]


def build(tf: TransferFunction, mesh, field: str = "", component: str = "", expression: str = "",
          curves=(), color_field=None) -> TransferFunction:
    """The TF to render with, from the opacity settings (the command line's and the volume's):

    - ``expression`` (with ``curves``, specs as :func:`parse_curve`): the combined opacity;
    - else ``field`` (and ``component``): the TF's own opacity curve over that field's data range
      (:func:`separate_opacity`), unless it is the colour field itself;
    - else ``tf`` unchanged.

    Fields are checked against ``mesh`` here, so a wrong name fails before any work."""
    curves = [c if isinstance(c, OpacityCurve) else parse_curve(c) for c in (curves or ())]
    if expression and str(expression).strip():
        if field:
            raise OpacityExpressionError("give an opacity field or an opacity expression with curves, not both")
        op = CombinedOpacity(expression, curves, tf.unit_length)
    elif curves:
        raise OpacityExpressionError("opacity curves need an opacity expression (e.g. \"a*b\") to combine them")
    elif field:
        f = mesh.scalar_field(field, component or None)
        if color_field is not None and (f.name, f.component) == (color_field.name, color_field.component):
            return tf
        op = separate_opacity(tf, f.name, f.component, data_range(*f.range))
    else:
        return tf
    for name, comp in op.fields:
        mesh.scalar_field(name, comp or None)  # an unknown field or component fails here, named
    return with_opacity(tf, op)
