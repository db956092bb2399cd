"""The scene's render settings, each defined once (no ``bpy``).

:data:`RENDER` lists every render setting of ``Scene.pbvr`` with what each layer needs of it: its
name and type, default, range, subtype and tooltip (the PropertyGroup of ``addon/ui/properties.py``
and the rows of the Render panel, ``addon/ui/panels.py``), its command-line flag and help (the
argparse options and their checks, ``addon/cli/common.py``), which paths accept a value other than
its default (``paths``; the partitioned path: ``partitioned``), the key it is recorded under in
the render's meta (the EXR header's ``pbvr.*`` and the command line's summary), and whether it is
part of a part's identity (``addon/render/parts.py``). The renderers read the settings through one
:class:`Options` object (:func:`options_of`), never the Blender properties one by one.

A new setting is one :class:`Setting` here plus the code that does something with it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .ipbr import DEFAULT_METHOD, METHOD_TABLE
from .streaming import DEFAULT_STRATA, MAX_STRATA, OPTICAL_DEPTH_CUT

BOTH = ("streaming", "stored")
STREAMING = ("streaming",)
_SAME = object()  # cli_default: the default's command-line form


@dataclass(frozen=True)
class Setting:
    """One render setting. ``kind``: "int", "float", "bool" or "enum" (``items``: Blender's
    (identifier, label, description); the command line takes the identifiers in lower case, "_" as
    "-"). ``needs``: (another setting, its value; None: any value but off) without which this one
    does nothing: the panel greys the row out (``panel="enabled"``) or hides it (``"shown"``), the
    command line checks the value only then; ``panel="header"``: the row is the sub-panel's header
    checkbox. ``group``: the Render panel's sub-panel it stands in (:data:`GROUPS`; "basics": the
    panel itself). ``unit``: Blender's unit of a float (``LENGTH``). ``paths``: the paths that accept a value other than the
    default (the command line refuses it with ``--path stored`` otherwise); ``partitioned``: whether
    the partitioned path accepts it. ``meta``: the render meta's key (None: not recorded by this
    table); ``summary``: the command line summary's key (None: not in it); ``identity``: a part's
    identity key (``id.<identity>``; "+strata" appended to an enum's: its value carries the strata,
    and it is left out at its default); ``zero_is_off``: 0 means off (the summary says None)."""

    name: str
    kind: str
    default: Any
    label: str
    help: str
    min: float | None = None
    max: float | None = None
    soft_min: float | None = None
    soft_max: float | None = None
    precision: int | None = None
    subtype: str | None = None
    items: tuple = ()
    flag: str | None = None
    cli_help: str = ""
    cli_default: Any = _SAME
    cli_group: str = "render"
    metavar: str | None = None
    needs: tuple | None = None
    panel: str | None = "row"
    group: str = "basics"
    unit: str | None = None
    paths: tuple = BOTH
    partitioned: bool = True
    meta: str | None = None
    summary: str | None = None
    identity: str | None = None
    zero_is_off: bool = False

    @property
    def dest(self) -> str:
        """The argparse attribute of the flag (``--max-particles``: max_particles)."""
        return self.flag.lstrip("-").replace("-", "_")

    @property
    def choices(self) -> tuple[str, ...]:
        """The command line's values of an enum."""
        return tuple(cli_value(i[0]) for i in self.items)

    def option(self, value):
        """A value (Blender's or the command line's) as :class:`Options` holds it: enums lower case
        with "_", numbers and flags as Python's."""
        if self.kind == "enum":
            return str(value).lower().replace("-", "_")
        return {"int": int, "float": float, "bool": bool}[self.kind](value)

    def blender(self, value):
        """A value as the Blender property holds it (enums upper case)."""
        return self.option(value).upper() if self.kind == "enum" else self.option(value)

    @property
    def cli_default_value(self):
        if self.cli_default is not _SAME:
            return self.cli_default
        return cli_value(self.default) if self.kind == "enum" else self.default

    def bounds_text(self) -> str | None:
        lo, hi = self.min, self.max
        if lo is not None and hi is not None:
            return f"in {_num(lo)}..{_num(hi)}"
        if lo is not None:
            return f"≥ {_num(lo)}"
        if hi is not None:
            return f"≤ {_num(hi)}"
        return None

    def in_bounds(self, value) -> bool:
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def cli_value(identifier: str) -> str:
    return identifier.lower().replace("_", "-")


RENDER: tuple[Setting, ...] = (
    Setting("repetition_level", "int", 32, "Repetition Level", "Lr: independent particle sets averaged per image",
            min=1, soft_max=1024, flag="--lr", cli_help="repetition level Lr", meta="repetition_level",
            summary="lr"),
    Setting("subpixel_level", "int", 2, "Subpixel Level", "Ls: each pixel is averaged over Ls×Ls subpixels",
            min=1, max=8, flag="--ls", cli_help="subpixel level Ls", meta="subpixel_level", summary="ls",
            identity="ls"),
    Setting("particle_radius", "float", 0.0, "Particle Radius",
            "World radius r of a particle; 0 = half a subpixel at the volume", min=0.0, precision=6,
            flag="--radius", cli_help="particle radius (default: half a subpixel)", meta="particle_radius",
            summary="radius", identity="radius", group="sampling", subtype="DISTANCE"),
    Setting("seed", "int", 0, "Seed", "The same seed gives the same image", min=0, flag="--seed",
            cli_help="random seed: the same seed gives the same image", meta="seed", summary="seed",
            identity="seed", group="sampling"),
    Setting("sampling", "enum", "INDEPENDENT", "Sampling", "How the repetitions' random numbers relate", items=(
        ("INDEPENDENT", "Independent", "Independent repetitions"),
        ("STRATIFIED", "Stratified", "Repetitions in groups of Strata drawn as a Latin hypercube (streaming path; "
                                     "each repetition still exact; lowers the error of I-PBR's ray events, and of "
                                     "particles only where they are large against their cells' blocks)"),
    ), flag="--sampling", paths=STREAMING, partitioned=False, meta="sampling", summary="sampling",
        identity="sampling+strata",
        cli_help="stratified: repetitions in groups of --strata drawn as a Latin hypercube, each still exact, the "
                 "error from the spread between groups (streaming path only; it lowers the error of I-PBR's ray "
                 "events, and of particles only where they are large against their cells' blocks)", group="sampling"),
    Setting("strata", "int", DEFAULT_STRATA, "Strata",
            "G: repetitions per stratified group; the error comes from the spread between groups",
            min=1, max=MAX_STRATA, flag="--strata", cli_help="repetitions per stratified group G (1..256)",
            needs=("sampling", "stratified"), panel="shown", paths=STREAMING, meta="strata", summary="strata", group="sampling"),
    Setting("first_repetition", "int", 0, "First Repetition",
            "Render repetitions [this, this + Repetition Level) of the seed's streams: a part of a bigger "
            "render, merged exactly by 'python -m pbvr merge' (0: a whole render)", min=0,
            flag="--first-repetition", metavar="K", cli_group="parts", summary="first_repetition",
            cli_help="render repetitions [K, K + N) of the seed's streams: a part, merged exactly by 'merge'", group="farm"),
    Setting("viewport_divisor", "int", 4, "Viewport Divisor",
            "While the view moves the viewport renders at 1/this of its resolution, refined to full "
            "resolution when it stops", min=1, max=16, group="performance"),
    Setting("shading", "enum", "LAMBERT", "Shading", "", items=(
        ("NONE", "None", "Transfer-function colour only"),
        ("LAMBERT", "Lambert", "Diffuse shading from the field gradient and the scene's sun"),
    ), flag="--shading", cli_group="scene", meta="shading", identity="shading",
        cli_help="Lambert shading by the field's gradient under a headlight (default), or none"),
    Setting("target_error", "float", 0.0, "Target Error",
            "Add repetitions until the RMS standard error is at most this; 0 = off", min=0.0, precision=5,
            flag="--target-error", partitioned=False, meta="target_error", summary="target_error",
            zero_is_off=True,
            cli_help="add repetitions until the RMS standard error is at most this"),
    Setting("max_repetitions", "int", 1024, "Max Repetitions", "Cap on repetitions when a target error is set",
            min=1, needs=("target_error", None), panel="enabled", flag="--max-repetitions",
            cli_help="cap for --target-error"),
    Setting("max_particles", "int", 0, "Max Particles",
            "Budget of expected particles (streaming: candidates) per frame, checked before any work; 0 = the "
            "path's default (streaming: a time bound, stored: tied to free memory)", min=0,
            flag="--max-particles",
            cli_help="budget of expected particles (streaming: candidates) per frame, checked before any work "
                     "(default: streaming 2e9 candidates, a time bound; stored: tied to free memory)", group="performance"),
    Setting("render_path", "enum", "AUTO", "Path", "How particles are made and drawn; every render reports the "
            "path it took", items=(
                ("AUTO", "Automatic", "Streaming where every volume's cells have a GPU sampler, else stored particles"),
                ("STREAMING", "Streaming", "Particles made and drawn on the GPU per repetition, never stored "
                                           "(tetrahedra)"),
                ("STORED", "Stored Particles", "Particles generated on the CPU, stored, uploaded and drawn as point "
                                               "sprites"),
            ), flag="--path",
            cli_help="streaming (particles made and drawn on the GPU, tetrahedra), stored particles, or auto: "
                     "streaming where the mesh allows it; the summary's 'path' says which ran", group="performance"),
    Setting("method", "enum", DEFAULT_METHOD.upper(), "Method",
            "How the streaming path draws tetrahedra; every method converges to the same exact image",
            items=tuple((m.name.upper(), m.label, m.description) for m in METHOD_TABLE.values()),
            flag="--method", paths=STREAMING, partitioned=False, meta="method", summary="method",
            cli_help="streaming path: object-space particles (opbr, the default), image-space exact ray events per "
                     "tetrahedron (ipbr), or per cell the cheaper (hybrid: faster where cells are optically thick, "
                     "O-PBR elsewhere; bench/results/methods.md)", group="performance"),
    Setting("device", "enum", "GPU", "Device",
            "Which device renders the streaming path (the environment variable PBVR_DEVICE, where set, "
            "overrides it)", items=(
                ("AUTO", "Automatic", "The CPU engine where the GPU is a software rasteriser (such as llvmpipe) "
                                      "and the engine renders the scene, else the GPU"),
                ("GPU", "GPU", "The GPU's kernels"),
                ("CPU", "CPU", "The CPU engine (numba); an error where it cannot render the scene"),
            ), flag="--device", cli_default=None, paths=STREAMING, summary="device",
            cli_help="streaming path: the GPU's kernels, the CPU engine (numba), or auto: the CPU engine where the "
                     "GPU is a software rasteriser such as llvmpipe (default: PBVR_DEVICE, else gpu)", group="performance"),
    Setting("optical_depth_cut", "float", OPTICAL_DEPTH_CUT, "Optical Depth Cut",
            "Streaming: leave out cells that every ray reaches only through more optical depth than this (bias "
            "≤ e^-cut of the brightest colour: 9.5 gives < 1e-4); 0 = off", min=0.0, soft_max=30.0,
            paths=STREAMING, meta="optical_depth_cut", identity="optical_depth_cut", group="debug"),
    Setting("denoise", "bool", False, "Denoise",
            "Also write the Denoising Albedo and Denoising Normal passes and denoise the render in the "
            "compositor (a Denoise node, OpenImageDenoise); biased: it can smear thin structures and sharp "
            "colour steps", flag="--denoise", partitioned=False, summary="denoised",
            cli_help="denoise in Blender's compositor (Denoise node, OpenImageDenoise, with the Denoising Albedo and "
                     "Normal passes; alpha by a second node): R G B A are then the denoised image (biased: it can "
                     "smear thin structures and sharp TF steps), raw.R/G/B/A the render as without --denoise, "
                     "albedo.* and normal.* the passes; --png shows the denoised image"),
    Setting("legend", "bool", False, "Colour Legend",
            "Composite a scalar bar of the first volume's transfer function into the Combined pass (field, range, "
            "ticks, data time of a series)", flag="--legend", cli_group="legend", partitioned=False,
            cli_help="draw a scalar bar (field, range, ticks, data time)", group="legend", panel="header"),
    Setting("legend_position", "enum", "TOP_RIGHT", "Legend Position", "", items=(
        ("TOP_LEFT", "Top Left", ""), ("TOP_RIGHT", "Top Right", ""),
        ("BOTTOM_LEFT", "Bottom Left", ""), ("BOTTOM_RIGHT", "Bottom Right", ""),
    ), needs=("legend", None), panel="enabled", flag="--legend-position", cli_group="legend",
        cli_help="the image corner the bar stands in", group="legend"),
    Setting("legend_size", "float", 0.4, "Legend Size", "Height of the colour bar as a fraction of the image height",
            min=0.05, max=1.0, subtype="FACTOR", needs=("legend", None), panel="enabled",
            flag="--legend-size", metavar="F", cli_group="legend",
            cli_help="bar height as a fraction of the image height (default 0.4)", group="legend"),
)
BY_NAME = {s.name: s for s in RENDER}
# the Render panel's sub-panels, in order (the basics stand in the panel itself, open; the rest closed)
GROUPS = (("basics", "PBVR"), ("sampling", "Sampling"), ("performance", "Performance"), ("legend", "Colour Legend"),
          ("farm", "Farm"), ("debug", "Debug"))
FLAGGED = tuple(s for s in RENDER if s.flag)

Options = dataclasses.make_dataclass(
    "Options", [(s.name, Any, dataclasses.field(default=s.option(s.default))) for s in RENDER], frozen=True)
Options.__doc__ = ("The render settings as the renderers read them (enums lower case): one object from "
                   "the scene's settings (:func:`options_of`) or the defaults (``Options()``).")
Options.__module__ = __name__


def options_of(settings, **override) -> Options:
    """The :class:`Options` of an object with the settings as attributes (``Scene.pbvr``, an
    argparse namespace by name), ``override`` replacing some."""
    values = {s.name: s.option(getattr(settings, s.name)) for s in RENDER if hasattr(settings, s.name)}
    values.update({k: BY_NAME[k].option(v) for k, v in override.items()})
    return Options(**values)


def needs_met(setting: Setting, values) -> bool:
    """Whether the setting it needs (``setting.needs``) has the value that makes this one matter;
    ``values``: an object with the settings (Blender's or :class:`Options`) as attributes."""
    if setting.needs is None:
        return True
    other, want = setting.needs
    v = BY_NAME[other].option(getattr(values, other))
    return bool(v) if want is None else v == want


def meta_of(options: Options, path: str) -> dict:
    """The render meta's entries of the settings (the EXR header's ``pbvr.*``) on ``path``: the
    settings with a meta key that ``path`` accepts (the strata only with stratified sampling)."""
    out = {}
    for s in RENDER:
        if s.meta and path in s.paths and needs_met(s, options):
            out[s.meta] = getattr(options, s.name)
    return out


def summary_of(meta: dict, options: Options) -> dict:
    """The command line summary's entries of the settings: what the render's meta recorded (the
    repetitions done, the radius, the method and device taken), else the setting's value where the
    path taken accepts it (None otherwise, and for a setting at 0 that means off)."""
    out = {}
    for s in RENDER:
        if not s.summary:
            continue
        key = s.meta or s.name
        if key in meta:
            v = meta[key]
        else:  # not recorded: the setting, where the path taken accepts it
            v = getattr(options, s.name) if meta.get("path") in s.paths and needs_met(s, options) else None
        out[s.summary] = None if s.zero_is_off and not v else v
    return out


def identity_of(options: Options, path: str) -> dict:
    """A part's identity entries of the settings (``id.<key>``, core/merge.py: parts merge only with
    the same): numbers as exact text or integers, enums by name; an enum whose key carries
    "+strata" is left out at its default or on a path that does not accept it."""
    out = {}
    for s in RENDER:
        if not s.identity:
            continue
        key, _, extra = s.identity.partition("+")
        v = getattr(options, s.name)
        if extra:
            if v == s.option(s.default) or path not in s.paths:
                continue
            out[key] = f"{v}/{int(getattr(options, extra))}"
        elif s.kind == "float":
            out[key] = repr(float(v))
        else:
            out[key] = v
    return out


def refused_on_partitioned() -> tuple[Setting, ...]:
    """The flagged settings a partitioned render refuses at a value other than their default."""
    return tuple(s for s in FLAGGED if not s.partitioned)
