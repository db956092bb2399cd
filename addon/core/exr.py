"""OpenEXR output of an :class:`EnsembleImage` (scene-linear), and an 8-bit PNG preview (sRGB, as
Blender's *Standard* view transform shows the render).

Channels, all float32: ``R G B A`` (linear, premultiplied), ``Z`` (view depth of the nearest hit
along the camera axis, as Blender's Z pass; +inf where no particle was hit), and
``error.R error.G error.B error.A`` (standard error of the mean). Row 0 is the top of the image.
Header attributes carry the PBVR settings (``pbvr.repetition_level``, ``pbvr.subpixel_level``,
``pbvr.particle_radius``, ``pbvr.particles``, ``pbvr.seed``, ...).

Files are written to a temporary name beside the target and renamed, so a failed write never
leaves a partial file in place of an existing one.
"""
from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np

from .accumulation import EnsembleImage, stat_channels
from .errors import PBVRError

CHANNELS = ("R", "G", "B", "A", "Z", "error.R", "error.G", "error.B", "error.A")


class OutputError(PBVRError, OSError):
    pass


def _atomic_target(path: str, suffix: str) -> tuple[str, str]:
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise OutputError(f"{path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise OutputError(f"{path}: the folder {folder} is not writable")
    fd, tmp = tempfile.mkstemp(prefix=".pbvr-", suffix=suffix, dir=folder)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a finished image gets the usual mode
    return path, tmp


@contextlib.contextmanager
def _atomic_write(path: str, suffix: str):
    """A temporary file beside ``path`` for the block to write (yielded), which then replaces
    ``path``; on an error it is removed, and the error is an OSError or an :class:`OutputError`
    (a writer's RuntimeError: OpenEXR reports a full disk or a file size limit so)."""
    path, tmp = _atomic_target(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except Exception as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise
        raise OutputError(f"{path}: cannot write the file ({exc})") from None


def _header_value(v):
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return str(v)


def write_exr(path: str, image: EnsembleImage, stats: bool = False, extra: dict | None = None) -> None:
    """``stats``: also the merge channels ``stat.*`` of :mod:`.merge` (the image must carry them);
    ``extra``: more channels, name -> (h, w) array (a --denoise render's raw.*, albedo.*, normal.*)."""
    import OpenEXR

    chans = {
        "R": image.rgba[..., 0], "G": image.rgba[..., 1], "B": image.rgba[..., 2], "A": image.rgba[..., 3],
        "Z": image.depth,
        "error.R": image.error[..., 0], "error.G": image.error[..., 1],
        "error.B": image.error[..., 2], "error.A": image.error[..., 3],
    }
    if stats:
        chans.update(stat_channels(image))
    if extra:
        chans.update(extra)
    chans = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in chans.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for k, v in image.meta.items():
        header[f"pbvr.{k}"] = _header_value(v)
    with _atomic_write(path, ".exr") as tmp, OpenEXR.File(header, chans) as f:
        f.write(tmp)


def read_exr(path: str) -> tuple[dict[str, np.ndarray], dict]:
    """Channels (row 0 at the top) and header of an EXR file."""
    import OpenEXR

    with OpenEXR.File(path, separate_channels=True) as f:
        chans = {k: np.array(v.pixels) for k, v in f.channels().items()}
        header = dict(f.header())
    return chans, header


def to_srgb8(rgba: np.ndarray, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Premultiplied scene-linear RGBA over a (linear) background, sRGB-encoded to 8 bits, rounded:
    what Blender's *Standard* view transform shows and saves (tested byte for byte), so a colour
    map's colour comes out as matplotlib's bytes."""
    a = np.clip(rgba[..., 3:4], 0.0, 1.0)
    rgb = np.clip(rgba[..., :3] + (1.0 - a) * np.asarray(background, dtype=np.float32), 0.0, 1.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path: str, rgba: np.ndarray, background=(0.0, 0.0, 0.0)) -> None:
    from PIL import Image

    with _atomic_write(path, ".png") as tmp:
        Image.fromarray(to_srgb8(rgba, background), "RGB").save(tmp, format="PNG")
