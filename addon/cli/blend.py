"""``pbvr render scene.blend [--frames A:B]``: a saved scene rendered as it is (its volumes, camera,
surfaces, clip objects and PBVR settings), frame by frame, to EXR (and PNG) files, as ``blender -b
scene.blend -f N`` would, but with the command line's outputs and summary. The scene options of the
command line do not apply to a saved scene: one given is an error that says so (set it in the .blend).
"""
from __future__ import annotations

import os

from . import common
from .common import CLIError
from ..core import exr

# what a .blend render takes from the command line: the rest belongs to the saved scene
BLEND_OPTIONS = {"command", "input", "out", "png", "frames", "quiet", "verbose"}


def is_blend(path: str) -> bool:
    return str(path).lower().endswith(".blend")


def check_blend_args(args, parser) -> None:
    """Refuse the scene options given for a saved scene (they would be silently ignored): any whose
    value differs from what the same command line without them parses to."""
    plain = vars(parser.parse_args(["render", args.input, "--out", args.out]))
    given = sorted("--" + k.replace("_", "-") for k, v in vars(args).items()
                   if k not in BLEND_OPTIONS and k in plain and v != plain[k])
    if given:
        raise CLIError(f"{args.input} renders with its own settings: {', '.join(given)} "
                       f"{'does' if len(given) == 1 else 'do'} not apply to a saved scene (set "
                       f"{'it' if len(given) == 1 else 'them'} in the .blend)")


def render_blend(args, parser) -> dict:
    """Open ``args.input`` and render its scene at the current frame, or at each scene frame of
    ``--frames A:B`` into its numbered output; the summary of the first frame with every output."""
    import bpy

    from .. import registration
    from ..core.terminal import DriverLines
    from ..render import rendering
    from ..scene import volumes
    from .distributed import frame_list, frame_path

    path = os.path.abspath(args.input)
    if not os.path.isfile(path):
        raise CLIError(f"{args.input}: no such file")
    check_blend_args(args, parser)
    common.check_output(args.out)
    if args.png:
        common.check_output(args.png)
    frames = frame_list(args.frames) if args.frames else None
    with DriverLines(keep=args.verbose):
        registration.register()
        try:
            bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
        except RuntimeError as exc:
            raise CLIError(f"{args.input}: cannot open it as a .blend file ({exc})") from None
        scene = bpy.context.scene
        if not volumes.volumes(scene):
            raise CLIError(f"{args.input}: its scene {scene.name!r} has no PBVR volume to render")
        outs, first = [], None
        for f in frames or [scene.frame_current]:
            scene.frame_set(f)
            image = rendering.render(scene)
            out = frame_path(args.out, f) if frames else args.out
            png = frame_path(args.png, f) if frames else args.png
            exr.write_exr(out, image)
            if png:
                exr.write_png(png, image.rgba)
            outs.append(os.path.abspath(out))
            first = first or image
    m = first.meta
    common.note(args, f"rendered {len(outs)} frame(s) of {args.input}")
    return {"command": "render", "input": path, "scene": scene.name, "out": outs[0],
            "frames": frames, "outs": outs if frames else None, "lr": m.get("repetition_level"),
            "ls": m.get("subpixel_level"), "width": first.width, "height": first.height, "path": m.get("path"),
            "rms_error": m.get("rms_error"), "seed": m.get("seed"), "alpha_mean": float(first.rgba[..., 3].mean())}
