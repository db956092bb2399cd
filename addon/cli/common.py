"""The command line's shared pieces, at the bottom of its modules: the error (:class:`CLIError`) and
the parser class, the progress bar and ``--verbose`` notes, the checks of sizes, output paths and
part options, the render settings' options, checks and copy into the scene (from
``core/settings.py``'s table), and the scene options every subcommand reads (mesh, field, transfer
function, camera: :func:`prepare`). The subcommands (:mod:`.cli` and its render, Dask, partitioned and Cycles parts)
import this module and never each other's helpers.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from ..core import camera as cam_mod
from ..core import opacity, settings
from ..core.clipping import parse_cli
from ..core.errors import PBVRError
from ..core.mesh import read_mesh
from ..core.series import series_range
from ..core.transfer_function import TransferFunction, check_range, data_range
from ..core.validation import mesh_report

EXIT_USAGE = 2


class CLIError(PBVRError):
    """A bad command line (a PBVRError, reported like the core's)."""


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the help already says it or there is
    none to say (a flag, a required option, no default)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("default" in text or d is None or d is False or d is argparse.SUPPRESS or d == []
                or action.required or not action.option_strings):
            return text
        shown = " ".join(map(str, d)) if isinstance(d, (list, tuple)) else str(d)
        shown = shown.replace("%", "%%")  # argparse %-formats the help
        return f"{text} (default: {shown})" if text else f"(default: {shown})"


class Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2 (argparse's own prints the whole usage)
        raise CLIError(message)


def version() -> str:
    """The extension's version, from its manifest (the package root holds it, in a checkout and in
    the installed extension alike)."""
    import tomllib

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    with open(os.path.join(root, "blender_manifest.toml"), "rb") as f:
        return str(tomllib.load(f)["version"])


# -- terminal output ----------------------------------------------------------------------------
PROGRESS = None  # the run's core.terminal.Progress (set by main; None: draw nothing)


def note(args, text: str) -> None:
    """A line on stderr with --verbose only."""
    if getattr(args, "verbose", False):
        print(f"pbvr: {text}", file=sys.stderr, flush=True)


def progress(label: str):
    """A progress callback (fraction 0..1) drawing the bar under ``label``, or None."""
    if PROGRESS is None or not PROGRESS.enabled:
        return None
    return lambda f: PROGRESS.update(f, label)


def finish_progress() -> None:
    """End the progress bar's line (before a summary or an error)."""
    if PROGRESS is not None:
        PROGRESS.finish()


# -- shared set-up (no bpy) ---------------------------------------------------------------------
def parse_points(text: str) -> list[tuple[float, float]]:
    try:
        vals = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise CLIError(f"--opacity-points must be numbers s0,a0,s1,a1,...: {text!r}") from None
    if len(vals) < 2 or len(vals) % 2:
        raise CLIError("--opacity-points needs pairs s,a (an even count of numbers)")
    return list(zip(vals[0::2], vals[1::2]))


def tf_of_args(args, lo: float, hi: float, ul: float) -> TransferFunction:
    """The transfer function of a render command line over [lo, hi]: ``--tf`` (a ParaView preset) or
    ``--colormap`` with ``--opacity``/``--opacity-points``, per ``ul`` (its unit length)."""
    if args.tf:
        return TransferFunction.load_paraview(args.tf, unit_length=ul, scalar_range=(lo, hi))
    points = parse_points(args.opacity_points) if args.opacity_points else None
    if args.opacity is not None and not 0.0 <= args.opacity <= 1.0:
        raise CLIError(f"--opacity must be in [0, 1], not {args.opacity}")
    return TransferFunction.from_colormap(args.colormap, (lo, hi), opacity_points=points, opacity=args.opacity,
                                          unit_length=ul)


def prepare(args):
    """Mesh, field, transfer function and camera from the arguments, all validated."""
    w, h = check_image_args(args)
    if args.step is not None and args.time is not None:
        raise CLIError("give --step or --time, not both")
    args.clip = parse_cli(args.clip_plane, args.clip_box)  # validated before anything is read
    t0 = time.perf_counter()
    mesh = read_mesh(args.input, step=args.step, time=args.time, block=args.block)
    note(args, f"read {args.input}: {mesh.n_cells:,} cells, {len(mesh.points):,} points "
               f"({time.perf_counter() - t0:.2f} s)")
    field = mesh.scalar_field(args.field or mesh.default_field(), args.component)
    args.report = mesh_report(mesh, field, args.nan_policy)
    if args.range:
        lo, hi = check_range(args.range)
    elif args.range_mode == "series" and len(mesh.time_values) > 1:
        lo, hi = data_range(*series_range(args.input, field.name, field.component or args.component, args.block))
        note(args, f"range over all {len(mesh.time_values)} steps: {lo:.6g} .. {hi:.6g}")
    else:
        lo, hi = data_range(*field.range)  # a constant field v renders over [v − d, v + d]
    ul = args.unit_length if args.unit_length is not None else mesh.default_unit_length()
    if not ul > 0:
        raise CLIError(f"--unit-length must be positive, not {ul}")
    tf = tf_of_args(args, lo, hi, ul)
    if args.opacity_field or args.opacity_expr or args.opacity_curve:
        tf = opacity.build(tf, mesh, args.opacity_field or "", args.opacity_component or "",
                           args.opacity_expr or "", args.opacity_curve, color_field=field)
    orbit = (args.azimuth, args.elevation, args.zoom)
    if args.camera and orbit != (None, None, None):
        raise CLIError("give --camera or --azimuth/--elevation/--zoom, not both")
    if args.camera:
        cam = cam_mod.Camera.load(args.camera, w, h)
    elif orbit != (None, None, None):
        if args.zoom is not None and not args.zoom > 0:
            raise CLIError(f"--zoom must be positive, not {args.zoom}")
        cam = cam_mod.orbit_camera(mesh.bounds, w, h, args.azimuth, args.elevation, args.zoom or 1.0)
    else:
        cam = cam_mod.frame_bounds(mesh.bounds, w, h)
    return mesh, field, tf, cam


def check_output(path: str) -> None:
    """A path the command can write its output to (its folder exists and is writable)."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise CLIError(f"{path}: the output folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise CLIError(f"{path}: the output folder {folder} is not writable")
    if os.path.isdir(path):
        raise CLIError(f"{path}: is a directory")


def check_image_args(args) -> tuple[int, int]:
    """``--size`` in range and ``--out``/``--png`` writable: the image size (w, h)."""
    w, h = args.size
    if w < 1 or h < 1 or w > 16384 or h > 16384:
        raise CLIError(f"--size must be between 1 and 16384, not {w} {h}")
    check_output(args.out)
    if args.png:
        check_output(args.png)
    return w, h


# -- the render settings' options (core/settings.py) -----------------------------------------------
def add_setting_options(parser, group: str = "render") -> None:
    """The argparse options of the table's settings of ``group`` ("render", "scene", "parts",
    "legend"): flag, type or choices, default and help from core/settings.py."""
    for st in settings.FLAGGED:
        if st.cli_group != group:
            continue
        kw = {"help": st.cli_help}
        if st.kind == "bool":
            kw["action"] = "store_true"
        else:
            kw["default"] = st.cli_default_value
            if st.kind == "enum":
                kw["choices"] = st.choices
            else:
                kw["type"] = int if st.kind == "int" else float
        if st.metavar:
            kw["metavar"] = st.metavar
        parser.add_argument(st.flag, **kw)


def setting_values(args) -> dict:
    """The table's settings the arguments give (name -> value as core/settings.Options holds it);
    a flag absent or at None is left out."""
    return {st.name: st.option(getattr(args, st.dest)) for st in settings.FLAGGED
            if getattr(args, st.dest, None) is not None}


def options_of_args(args) -> settings.Options:
    """The render options the arguments give (the defaults for the rest)."""
    return settings.Options(**setting_values(args))


def check_settings(args) -> None:
    """The table's settings in the arguments: each in its range where it matters (``needs``), and
    none at a value other than its default with ``--path stored`` where the stored path does not
    take it."""
    values = setting_values(args)
    given = argparse.Namespace(**values)
    stored = values.get("render_path") == "stored"
    for st in settings.FLAGGED:
        if st.name not in values or (st.needs and (st.needs[0] not in values or not settings.needs_met(st, given))):
            continue
        v = values[st.name]
        if st.kind in ("int", "float") and not st.in_bounds(v):
            raise CLIError(f"{st.flag} must be {st.bounds_text()}, not {getattr(args, st.dest)}")
        if stored and "stored" not in st.paths and v != st.option(st.default):
            raise CLIError(f"{st.flag} {getattr(args, st.dest)} runs on the streaming path only (not with --path "
                           f"stored)")


def settings_to_scene(args, s, **values) -> None:
    """The arguments' settings into the scene's (``s``: ``Scene.pbvr``), ``values`` (by setting
    name) replacing some; a setting whose ``needs`` is not met keeps the scene's value."""
    vals = {**setting_values(args), **values}
    for name, v in vals.items():
        st = settings.BY_NAME[name]
        if st.needs is None or (st.needs[0] in vals and settings.needs_met(st, argparse.Namespace(**vals))):
            setattr(s, name, st.blender(v))


def check_part_args(args) -> bool:
    """Validate the part options; set ``args.lr`` to the part's repetitions. True for a part."""
    check_settings(args)  # --first-repetition ≥ 0, --lr, --ls, ...
    if args.repetitions is not None:
        if args.repetitions < 1:
            raise CLIError(f"--repetitions must be ≥ 1, not {args.repetitions}")
        args.lr = args.repetitions
    part = args.first_repetition > 0 or args.repetitions is not None
    if part and args.target_error:
        raise CLIError("--target-error cannot be used with a part (--first-repetition/--repetitions): a part "
                       "renders a fixed range of repetitions")
    return part
