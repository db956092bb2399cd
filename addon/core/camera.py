"""Camera model shared by the GPU renderer, the reference renderer and the command line.

View space is OpenGL's: the camera looks down −Z, +Y is up, +X right. ``fov_deg`` and
``ortho_scale`` are measured along the image width (as Blender does for landscape images).
Pixel (row i, column j), row 0 at the top, has its centre at (j + ½, i + ½); its centre ray is
what both renderers evaluate (PBVR.md §2).

The image plane (at unit depth for perspective, in world units for orthographic) is the window
[cx − hx, cx + hx] × [cy − hy, cy + hy] (:attr:`Camera.window`): hx from the field of view, hy from
the image's aspect and the pixel aspect (a pixel is ``pixel_aspect`` times as tall as it is wide),
(cx, cy) the lens shift (``shift_x``/``shift_y`` in image widths; Blender's shift is in units of the
fitted sensor dimension, converted by the Blender layer). A shifted perspective camera is an
off-axis frustum: its rays all start at the eye, only the window moves. Every path (the exact
reference, the streaming and stored GPU paths, the CPU engine, the culling tables) reads this
window; functions that take a ``half_extent`` accept (hx, hy) or the window (hx, hy, cx, cy).

The clipping range ``clip_start``/``clip_end`` (view depths, as Blender's and Cycles' planes):
the volume is cut to it by two clip half-spaces (:meth:`Camera.depth_clip`, the exact clip rule of
:mod:`.clipping`), surfaces by the raster near and far planes.

A panoramic camera (``type`` "pano", as Blender's and Cycles' *Panoramic* cameras) maps each pixel
to a direction from the eye (:meth:`Camera.pano_directions`): ``panorama`` "equirectangular"
(longitude across the width, latitude up the height, the ranges ``longitude_min/max``,
``latitude_min/max`` in radians, the image centre looking forward), "fisheye_equidistant" (the angle
from the axis grows linearly with the distance from the image centre: ``fisheye_fov`` across the
image width; a circle, pixels outside it see nothing) or "fisheye_equisolid" (a real fisheye lens:
r = 2·lens·sin(θ/2) on a sensor ``sensor_width`` mm wide, ``fisheye_lens`` mm, cut at
``fisheye_fov``). Every ray still starts at the eye, so a particle of radius r at distance d covers
a pixel exactly when the angle between the pixel's ray and the particle's direction is at most
asin(r/d).

All maths is float64. Coordinates are taken relative to a ``center`` (the volume's) before
anything goes to float32 (PBVR.md §7).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import PBVRError


class CameraError(PBVRError):
    pass


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if not n > 0:
        raise CameraError("degenerate camera vector")
    return v / n


@dataclass
class Camera:
    type: str = "persp"  # "persp" | "ortho" | "pano"
    position: np.ndarray = field(default_factory=lambda: np.array([0.0, -5.0, 0.0]))
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    fov_deg: float = 30.0
    ortho_scale: float = 2.0
    width: int = 256
    height: int = 256
    shift_x: float = 0.0  # window centre offset, in image widths
    shift_y: float = 0.0  # in image widths too
    pixel_aspect: float = 1.0  # pixel height / pixel width
    clip_start: float = 0.0  # view depth; 0 = nothing clipped in front
    clip_end: float = math.inf
    panorama: str = "equirectangular"  # "pano": "equirectangular" | "fisheye_equidistant" | "fisheye_equisolid"
    fisheye_fov: float = math.pi  # radians
    fisheye_lens: float = 10.5  # mm (equisolid)
    sensor_width: float = 36.0  # mm (equisolid)
    longitude_min: float = -math.pi
    longitude_max: float = math.pi
    latitude_min: float = -math.pi / 2
    latitude_max: float = math.pi / 2

    def __post_init__(self):
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        self.target = np.asarray(self.target, dtype=np.float64).reshape(3)
        self.up = np.asarray(self.up, dtype=np.float64).reshape(3)
        if self.type not in ("persp", "ortho", "pano"):
            raise CameraError(f"camera type must be 'persp', 'ortho' or 'pano', not {self.type!r}")
        if self.type == "pano" and self.panorama not in PANORAMAS:
            raise CameraError(f"panorama must be one of {', '.join(PANORAMAS)}, not {self.panorama!r}")
        if self.type == "pano" and not (0.0 < self.fisheye_fov <= 2.0 * math.pi and self.fisheye_lens > 0
                                        and self.sensor_width > 0 and self.longitude_max > self.longitude_min
                                        and self.latitude_max > self.latitude_min):
            raise CameraError("panoramic camera: the field of view, lens, sensor and ranges must be positive")
        if not np.all(np.isfinite(np.concatenate([self.position, self.target, self.up]))):
            raise CameraError("camera position, target and up must be finite")
        if self.type == "persp" and not 0.0 < self.fov_deg < 179.0:
            raise CameraError(f"fov_deg must be in (0, 179), not {self.fov_deg}")
        if self.type == "ortho" and not self.ortho_scale > 0:
            raise CameraError(f"ortho_scale must be positive, not {self.ortho_scale}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise CameraError(f"image size must be positive, not {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        self.shift_x, self.shift_y = float(self.shift_x), float(self.shift_y)
        self.pixel_aspect, self.clip_start, self.clip_end = (float(self.pixel_aspect), float(self.clip_start),
                                                             float(self.clip_end))
        if not (math.isfinite(self.shift_x) and math.isfinite(self.shift_y)):
            raise CameraError("lens shift must be finite")
        if not (math.isfinite(self.pixel_aspect) and self.pixel_aspect > 0):
            raise CameraError(f"pixel aspect must be positive, not {self.pixel_aspect}")
        if not (self.clip_start >= 0.0 and self.clip_end > self.clip_start):
            raise CameraError(f"clipping range {self.clip_start} to {self.clip_end} is empty or negative")
        f = _unit(self.target - self.position)
        r = np.cross(f, self.up)
        if np.linalg.norm(r) < 1e-12:
            raise CameraError("camera 'up' is parallel to the viewing direction")
        r = _unit(r)
        self._basis = (r, np.cross(r, f), f)  # right, up, forward

    # -- basis and matrices -------------------------------------------------------------------
    @property
    def right(self) -> np.ndarray:
        return self._basis[0]

    @property
    def true_up(self) -> np.ndarray:
        return self._basis[1]

    @property
    def forward(self) -> np.ndarray:
        return self._basis[2]

    @property
    def aspect(self) -> float:
        """Image height / width on the image plane (the pixel aspect included)."""
        return self.height * self.pixel_aspect / self.width

    @property
    def tan_half_x(self) -> float:
        return math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half width and height of the image plane: at unit distance (persp) or in world units (ortho)."""
        hx = self.tan_half_x if self.type == "persp" else self.ortho_scale / 2.0
        return hx, hx * self.aspect

    @property
    def window(self) -> tuple[float, float, float, float]:
        """(hx, hy, cx, cy): the image plane is [cx − hx, cx + hx] × [cy − hy, cy + hy] (module docstring)."""
        hx, hy = self.half_extent
        return hx, hy, 2.0 * hx * self.shift_x, 2.0 * hx * self.shift_y

    @property
    def clips_depth(self) -> bool:
        return self.clip_start > 0.0 or math.isfinite(self.clip_end)

    def depth_clip(self, center: np.ndarray | None = None, depth_range: tuple[float, float] | None = None):
        """The clipping range as a :class:`.clipping.ClipRegion` (world coordinates minus ``center``):
        view depth ≥ clip_start and ≤ clip_end. Only the planes that cut ``depth_range`` (the view
        depths the scene spans, if given) are returned; an empty region when none does."""
        from .clipping import ClipRegion

        c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
        f, e = self.forward, self.position - c
        lo, hi = depth_range if depth_range is not None else (-math.inf, math.inf)
        rows = []
        if self.clip_start > 0.0 and self.clip_start > lo:
            rows.append(np.concatenate([f, [-(f @ e) - self.clip_start]]))
        if math.isfinite(self.clip_end) and self.clip_end < hi:
            rows.append(np.concatenate([-f, [f @ e + self.clip_end]]))
        return ClipRegion(np.array(rows)) if rows else ClipRegion()

    def view_matrix(self, center: np.ndarray | None = None) -> np.ndarray:
        """World (minus ``center``) to view space, 4×4 float64."""
        c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
        r, u, f = self._basis
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = r, u, -f
        m[:3, 3] = -m[:3, :3] @ (self.position - c)
        return m

    def projection_matrix(self, near: float, far: float) -> np.ndarray:
        """OpenGL clip-space projection for this camera (depth −1..1 between near and far; an
        off-axis frustum with lens shift)."""
        hx, hy, cx, cy = self.window
        p = np.zeros((4, 4))
        if self.type == "persp":
            p[0, 0], p[1, 1] = 1.0 / hx, 1.0 / hy
            p[0, 2], p[1, 2] = cx / hx, cy / hy
            p[2, 2] = -(far + near) / (far - near)
            p[2, 3] = -2.0 * far * near / (far - near)
            p[3, 2] = -1.0
        else:
            p[0, 0], p[1, 1] = 1.0 / hx, 1.0 / hy
            p[0, 3], p[1, 3] = -cx / hx, -cy / hy
            p[2, 2] = -2.0 / (far - near)
            p[2, 3] = -(far + near) / (far - near)
            p[3, 3] = 1.0
        return p

    def clip_range(self, bounds: np.ndarray) -> tuple[float, float]:
        """Near and far planes that enclose ``bounds`` ((2, 3) box), safe when inside the box (the
        clipping range not applied: :meth:`clamp_range`)."""
        corners = np.array([[bounds[i][0], bounds[j][1], bounds[k][2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        if self.type == "pano":  # distances from the eye, every direction seen
            return 0.0, max(float(np.linalg.norm(corners - self.position, axis=1).max()) * 1.01, 1e-300)
        depth = (corners - self.position) @ self.forward
        span = max(float(depth.max() - depth.min()), 1e-300)
        far = float(depth.max()) + 0.01 * span
        if self.type == "persp":
            far = max(far, 1e-300)
            near = max(float(depth.min()) - 0.01 * span, far * 1e-5)
        else:  # nothing behind the camera plane is seen (rays start at t = 0)
            near = max(float(depth.min()) - 0.01 * span, 0.0)
        return near, far

    def clamp_range(self, near: float, far: float) -> tuple[float, float]:
        """(near, far) cut to the clipping range (kept non-empty)."""
        near, far = max(near, self.clip_start), min(far, self.clip_end)
        return near, max(far, near * (1.0 + 1e-6) + 1e-30)

    # -- rays ---------------------------------------------------------------------------------
    def pixel_rays(self, rows: np.ndarray | None = None, cols: np.ndarray | None = None,
                   center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions of pixel-centre rays, (h, w, 3) each, row 0 at the top."""
        if rows is None:
            rows = np.arange(self.height)
        if cols is None:
            cols = np.arange(self.width)
        if self.type == "pano":  # every ray from the eye; a pixel that sees nothing has D = 0
            pos = self.position - (np.zeros(3) if center is None else np.asarray(center, dtype=np.float64))
            d, ok = self.pano_directions(rows, cols)
            world = d[..., 0:1] * self.right + d[..., 1:2] * self.true_up - d[..., 2:3] * self.forward
            return np.broadcast_to(pos, world.shape).copy(), np.where(ok[..., None], world, 0.0)
        hx, hy, cx, cy = self.window
        nx = (np.asarray(cols, dtype=np.float64) + 0.5) / self.width * 2.0 - 1.0
        ny = 1.0 - (np.asarray(rows, dtype=np.float64) + 0.5) / self.height * 2.0
        X, Y = np.meshgrid(nx * hx + cx, ny * hy + cy)
        r, u, f = self._basis
        pos = self.position - (np.zeros(3) if center is None else np.asarray(center, dtype=np.float64))
        if self.type == "persp":
            d = X[..., None] * r + Y[..., None] * u + f
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            o = np.broadcast_to(pos, d.shape).copy()
        else:
            o = pos + X[..., None] * r + Y[..., None] * u
            d = np.broadcast_to(f, o.shape).copy()
        return o, d

    def pano_directions(self, rows=None, cols=None) -> tuple[np.ndarray, np.ndarray]:
        """Unit view-space directions (OpenGL axes: −Z forward) of the pixel centres of a panoramic
        camera, (h, w, 3), and the mask of the pixels that see anything (a fisheye's circle)."""
        rows = np.arange(self.height) if rows is None else np.asarray(rows)
        cols = np.arange(self.width) if cols is None else np.asarray(cols)
        u = (np.asarray(cols, dtype=np.float64) + 0.5) / self.width
        v = (np.asarray(rows, dtype=np.float64) + 0.5) / self.height
        U, V = np.meshgrid(u, v)
        if self.panorama == "equirectangular":
            lon = self.longitude_min + U * (self.longitude_max - self.longitude_min)
            lat = self.latitude_max - V * (self.latitude_max - self.latitude_min)
            d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), -np.cos(lat) * np.cos(lon)], axis=-1)
            return d, np.ones(U.shape, dtype=bool)
        x, y = 2.0 * U - 1.0, (1.0 - 2.0 * V) * self.aspect  # the width spans [-1, 1]
        r = np.hypot(x, y)
        if self.panorama == "fisheye_equidistant":
            theta = r * self.fisheye_fov / 2.0
            ok = r <= 1.0
        else:  # equisolid: r_mm = 2·lens·sin(θ/2), the sensor's width across the image
            q = r * self.sensor_width / (4.0 * self.fisheye_lens)
            theta = 2.0 * np.arcsin(np.minimum(q, 1.0))
            ok = (q <= 1.0) & (theta <= self.fisheye_fov / 2.0)
        ok &= theta <= math.pi
        psi = np.arctan2(y, x)
        st = np.sin(theta)
        d = np.stack([st * np.cos(psi), st * np.sin(psi), -np.cos(theta)], axis=-1)
        return d, ok

    def footprint(self, depth: float, subpixel_level: int = 1) -> float:
        """World size of one (sub)pixel at view depth ``depth`` (along the viewing axis; a panoramic
        camera: at that distance, the pixel's angle at the image centre)."""
        if self.type == "pano":
            span = {"equirectangular": self.longitude_max - self.longitude_min,
                    "fisheye_equidistant": self.fisheye_fov}.get(self.panorama,
                                                                  2.0 * self.sensor_width / (2.0 * self.fisheye_lens))
            return span / (self.width * subpixel_level) * depth
        hx, _ = self.half_extent
        w = 2.0 * hx / (self.width * subpixel_level)
        return w * depth if self.type == "persp" else w

    # -- I/O and helpers ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"type": self.type, "position": self.position.tolist(), "target": self.target.tolist(),
             "up": self.up.tolist(), "fov_deg": self.fov_deg, "ortho_scale": self.ortho_scale}
        if self.type == "pano":
            d["panorama"] = self.panorama
        for key, default in _OPTIONAL.items():  # only what differs: older descriptions stay the same
            if getattr(self, key) != default:
                d[key] = getattr(self, key)
        return d

    @classmethod
    def from_dict(cls, d: dict, width: int = 256, height: int = 256) -> "Camera":
        try:
            return cls(type=str(d.get("type", "persp")), position=d["position"], target=d["target"],
                       up=d.get("up", [0.0, 0.0, 1.0]), fov_deg=float(d.get("fov_deg", 30.0)),
                       ortho_scale=float(d.get("ortho_scale", 2.0)), width=width, height=height,
                       panorama=str(d.get("panorama", "equirectangular")),
                       **{k: float(d.get(k, v)) for k, v in _OPTIONAL.items()})
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CameraError):
                raise
            raise CameraError(f"bad camera description ({type(exc).__name__}: {exc})") from None

    @classmethod
    def load(cls, path: str | os.PathLike, width: int = 256, height: int = 256) -> "Camera":
        try:
            with open(path) as f:
                d = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise CameraError(f"{path}: cannot read camera ({exc})") from None
        return cls.from_dict(d, width, height)

    def with_size(self, width: int, height: int) -> "Camera":
        return replace(self, width=width, height=height)

    def through_lens(self, offset, focus: float) -> "Camera":
        """The exact camera of one lens point: the eye moved by ``offset`` (view-space x, y) in its
        own plane, the window moved by −offset/focus so that the plane at view depth ``focus`` is
        seen through the same window (perspective only: the plane in focus stays sharp)."""
        if self.type != "persp":
            raise CameraError("depth of field needs a perspective camera")
        ox, oy = (float(v) for v in np.asarray(offset, dtype=np.float64).reshape(2))
        move = ox * self.right + oy * self.true_up
        w = 2.0 * self.half_extent[0]
        return replace(self, position=self.position + move, target=self.target + move, up=self.true_up,
                       shift_x=self.shift_x - ox / (focus * w), shift_y=self.shift_y - oy / (focus * w))


@dataclass(frozen=True)
class Lens:
    """A thin lens, as Blender's depth of field and Cycles' camera sample it: the aperture (radius
    in scene units, ``blades`` ≥ 3 a regular polygon with its corners on that radius turned by
    ``rotation`` radians, else a disc; ``ratio`` > 1 narrows it horizontally, the anamorphic bokeh)
    and the view depth ``focus`` of the plane in focus.

    Each repetition draws its own lens point o (view-space x, y: the aperture lies in the eye's
    plane, so every point keeps the view depth of everything); through it the repetition is the
    exact off-axis perspective whose window at the focal plane is the camera's own
    (:meth:`Camera.through_lens`). The ensemble's mean over repetitions is then the mean over the
    aperture of exact images: the depth-of-field image of the emission–absorption integral."""

    radius: float
    focus: float
    blades: int = 0
    rotation: float = 0.0
    ratio: float = 1.0

    def __post_init__(self):
        if not (self.radius >= 0.0 and math.isfinite(self.radius)):
            raise CameraError(f"aperture radius must be finite and not negative, not {self.radius}")
        if not (self.focus > 0.0 and math.isfinite(self.focus)):
            raise CameraError(f"focus distance must be positive, not {self.focus}")
        if not self.ratio > 0.0:
            raise CameraError(f"aperture ratio must be positive, not {self.ratio}")

    @property
    def active(self) -> bool:
        return self.radius > 0.0

    def offsets(self, seed: int, first: int, n: int, strata: int = 0) -> np.ndarray:
        """(n, 2) float64 view-space lens points of repetitions first .. first + n − 1: a counter-based
        stream (Philox keyed by the seed, one counter block per repetition), so a repetition's point
        does not depend on how the repetitions are batched.

        ``strata`` = G > 1 (stratified repetitions, core/streaming.py): the repetitions of each group
        of G (k // G) take a Latin hypercube of the aperture's (u, v) square: u in the stratum that a
        random permutation gives the repetition, jittered inside it, v likewise with its own
        permutation. Each repetition's point is still uniform on the aperture (exact); a group's
        points cover it evenly."""
        first, n = int(first), int(n)
        if strata and int(strata) > 1:
            G = int(strata)
            g0, g1 = first // G, (first + n - 1) // G + 1
            bg = np.random.Philox(key=np.array([int(seed) & 0xFFFFFFFFFFFFFFFF, 0x1E46], dtype=np.uint64))
            bg.advance(g0 * G)  # G Philox blocks (4G doubles) per group
            r = np.random.Generator(bg).random((g1 - g0, 4, G))
            k = np.arange(first, first + n)
            g, i = k // G - g0, k % G
            su, sv = np.argsort(r[:, 0], axis=1), np.argsort(r[:, 1], axis=1)
            u = (su[g, i] + r[g, 2, i]) / G
            v = (sv[g, i] + r[g, 3, i]) / G
            return self.aperture_points(u, v)
        bg = np.random.Philox(key=np.array([int(seed) & 0xFFFFFFFFFFFFFFFF, 0x1E45], dtype=np.uint64))
        bg.advance(first)
        u = np.random.Generator(bg).random((n, 4))  # 4 doubles: one Philox block per repetition
        return self.aperture_points(u[:, 0], u[:, 1])

    def aperture_points(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Uniform points of the aperture from uniforms u, v in [0, 1) (Cycles' sampling: a disc, or
        a triangle of the regular polygon chosen by u)."""
        u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
        if self.blades >= 3:
            n = float(self.blades)
            corner = np.floor(u * n)
            su = np.sqrt(u * n - corner)  # uniform in the triangle (centre, two corners)
            a, b = 1.0 - su, v * su
            half = math.pi / n
            px, py = (a + b) * math.cos(half), (a - b) * math.sin(half)
            ang = corner * 2.0 * half + self.rotation
            x, y = px * np.cos(ang) - py * np.sin(ang), px * np.sin(ang) + py * np.cos(ang)
        else:
            rad, ang = np.sqrt(u), 2.0 * math.pi * v
            x, y = rad * np.cos(ang), rad * np.sin(ang)
        return np.stack([x / self.ratio, y], axis=1) * self.radius

    def window_offsets(self, offsets: np.ndarray) -> np.ndarray:
        """(n, 4) per repetition: the lens point (x, y) and the window's move o/F (what the kernels read)."""
        o = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
        return np.concatenate([o, o / self.focus], axis=1)


def lens_view(offset) -> np.ndarray:
    """The 4×4 view-space move to a lens point (x, y, ...: a row of Lens.window_offsets or a point):
    the eye moves there in its own plane, so view space moves by −o (view depths unchanged)."""
    t = np.eye(4)
    t[0, 3], t[1, 3] = -float(offset[0]), -float(offset[1])
    return t


def view_seed(seed: int, view: int) -> int:
    """The seed of view ``view`` of a multiview (stereo) render: view 0 keeps the render's seed (a
    stereo render's first view is the plain render's image), each other view its own stream."""
    seed, view = int(seed) & 0x7FFFFFFF, int(view)
    if view == 0:
        return seed
    return int((seed * 0x9E3779B1 + view * 0x85EBCA6B + 0x27D4EB2F) % 0x7FFFFFFF)


_OPTIONAL = {"shift_x": 0.0, "shift_y": 0.0, "pixel_aspect": 1.0, "clip_start": 0.0, "clip_end": math.inf,
             "fisheye_fov": math.pi, "fisheye_lens": 10.5, "sensor_width": 36.0, "longitude_min": -math.pi,
             "longitude_max": math.pi, "latitude_min": -math.pi / 2, "latitude_max": math.pi / 2}
PANORAMAS = ("equirectangular", "fisheye_equidistant", "fisheye_equisolid")


def window_of(half_extent) -> tuple[float, float, float, float]:
    """(hx, hy, cx, cy) from a half extent (hx, hy) (no shift) or a window (hx, hy, cx, cy)."""
    w = tuple(float(v) for v in half_extent)
    return w if len(w) == 4 else (w[0], w[1], 0.0, 0.0)


DEFAULT_VIEW_DIRECTION = np.array([0.62, -0.74, 0.36])  # oblique: no ray runs along a mesh axis


def from_view_projection(view: np.ndarray, projection: np.ndarray, width: int, height: int) -> Camera:
    """The camera of a viewport region: its view matrix (world to view, OpenGL axes) and window
    (projection) matrix, as Blender's ``RegionView3D.view_matrix`` and ``window_matrix`` give them,
    and its size in pixels. The whole frustum is read: the field of view (or orthographic scale)
    from the horizontal scale ``projection[0][0]``, the pixel aspect from the vertical one, and an
    off-centre window (a camera view with lens shift) from the off-axis terms, the clipping range
    from the depth terms (what Blender's viewport clips its meshes to)."""
    view = np.asarray(view, dtype=np.float64).reshape(4, 4)
    projection = np.asarray(projection, dtype=np.float64).reshape(4, 4)
    if not (np.all(np.isfinite(view)) and np.all(np.isfinite(projection))):
        raise CameraError("the viewport's matrices are not finite")
    inv = np.linalg.inv(view)
    pos, up, forward = inv[:3, 3], inv[:3, 1], -inv[:3, 2]
    sx, sy = float(projection[0, 0]), float(projection[1, 1])
    if not (sx > 0 and sy > 0):
        raise CameraError(f"the viewport's projection has no horizontal or vertical scale ({sx}, {sy})")
    target = pos + forward / (np.linalg.norm(forward) or 1.0)
    hx, hy = 1.0 / sx, 1.0 / sy
    pixel_aspect = (hy / hx) * width / height
    a, b = float(projection[2, 2]), float(projection[2, 3])
    if abs(projection[3, 3]) > 0.5:  # orthographic: x_ndc = sx · x_view + p03, the width is 2 / sx
        cx, cy = -projection[0, 3] * hx, -projection[1, 3] * hy
        near, far = ((b + 1.0) / a, (b - 1.0) / a) if a else (0.0, math.inf)  # z_ndc = a·z + b
        return Camera("ortho", pos, target, up, ortho_scale=2.0 * hx, width=width, height=height,
                      shift_x=cx / (2.0 * hx), shift_y=cy / (2.0 * hx), pixel_aspect=pixel_aspect,
                      **_clipping(near, far))
    cx, cy = projection[0, 2] * hx, projection[1, 2] * hy  # x_ndc = (sx·x + p02·z) / −z
    near, far = (b / (a - 1.0), b / (a + 1.0)) if a != -1.0 else (0.0, math.inf)  # glFrustum's terms
    return Camera("persp", pos, target, up, fov_deg=math.degrees(2.0 * math.atan(hx)), width=width,
                  height=height, shift_x=cx / (2.0 * hx), shift_y=cy / (2.0 * hx), pixel_aspect=pixel_aspect,
                  **_clipping(near, far))


def _clipping(near: float, far: float) -> dict:
    """A projection's near/far as a clipping range (none where they are not a usable range)."""
    if math.isfinite(near) and math.isfinite(far) and 0.0 <= near < far:
        return {"clip_start": near, "clip_end": far}
    if math.isfinite(near) and near >= 0.0:  # an infinite far plane
        return {"clip_start": near}
    return {}


def frame_bounds(bounds: np.ndarray, width: int = 256, height: int = 256, fov_deg: float = 30.0,
                 direction: np.ndarray = DEFAULT_VIEW_DIRECTION, up=(0.0, 0.0, 1.0)) -> Camera:
    """A perspective camera looking at the box centre that fits its bounding sphere."""
    bounds = np.asarray(bounds, dtype=np.float64)
    c = 0.5 * (bounds[0] + bounds[1])
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    radius = radius if radius > 0 else 1.0
    half = math.radians(fov_deg) / 2.0
    half_min = min(half, math.atan(math.tan(half) * height / width))
    dist = radius / math.sin(half_min) * 1.02
    d = _unit(np.asarray(direction, dtype=np.float64))
    return Camera("persp", position=c + d * dist, target=c, up=up, fov_deg=fov_deg, width=width, height=height)


def orbit_direction(azimuth_deg: float | None = None, elevation_deg: float | None = None) -> np.ndarray:
    """The unit direction from a volume's centre to the eye: ``azimuth`` about the world +Z axis from
    +X (counter-clockwise seen from above), ``elevation`` above the XY plane, in degrees. Either one
    left out is the default view direction's."""
    d = _unit(DEFAULT_VIEW_DIRECTION)
    az = math.radians(azimuth_deg) if azimuth_deg is not None else math.atan2(d[1], d[0])
    el = math.radians(elevation_deg) if elevation_deg is not None else math.asin(d[2])
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def orbit_camera(bounds: np.ndarray, width: int = 256, height: int = 256, azimuth_deg: float | None = None,
                 elevation_deg: float | None = None, zoom: float = 1.0, fov_deg: float = 30.0) -> Camera:
    """:func:`frame_bounds` from the direction of :func:`orbit_direction`, ``zoom`` times closer
    (2: the volume twice as large). Straight above or below, the image's up is the azimuth's way."""
    if not zoom > 0:
        raise ValueError(f"zoom must be positive, not {zoom}")
    d = orbit_direction(azimuth_deg, elevation_deg)
    up = (0.0, 0.0, 1.0)
    if abs(d[2]) > 1.0 - 1e-9:  # looking along Z: +Z cannot be up
        az = math.radians(azimuth_deg or 0.0)
        up = np.array([-math.cos(az), -math.sin(az), 0.0]) * np.sign(d[2])
    cam = frame_bounds(bounds, width, height, fov_deg, d, up)
    cam.position = cam.target + (cam.position - cam.target) / zoom
    return cam


def auto_radius(camera: Camera, bounds: np.ndarray, subpixel_level: int = 1) -> float:
    """Particle radius r: half a subpixel's footprint at the volume (its diameter is one subpixel).

    The coverage test makes the image unbiased for any r; r only sets the particle count
    (∝ 1/r²) and how many subpixels one particle covers. The footprint is taken at the depth of the
    box centre, or at a quarter of the box's radius when the camera is inside or very close.
    """
    bounds = np.asarray(bounds, dtype=np.float64)
    c = 0.5 * (bounds[0] + bounds[1])
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    ahead = (float(np.linalg.norm(c - camera.position)) if camera.type == "pano"
             else float((c - camera.position) @ camera.forward))
    depth = max(ahead, 0.25 * radius, 1e-300)
    return 0.5 * camera.footprint(depth, subpixel_level)


def quantize_radius(radius: float) -> float:
    """Round an automatic radius to a power of √2, so that small camera moves keep the same r
    (and the particles already generated for it)."""
    return float(2.0 ** (round(2.0 * math.log2(radius)) / 2.0))
