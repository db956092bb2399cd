"""VTK's unstructured-grid volume mappers as peers of PBVR (issue 3 §2), measured fairly.

Renders a mesh with the same camera, transfer function (TF) and image size as the PBVR report,
through VTK offscreen (EGL on Mesa llvmpipe here), and reads back premultiplied RGBA over a
transparent black background, rows top-down, as float arrays:

- ``projected_tetrahedra``: vtkProjectedTetrahedraMapper (ParaView's default for unstructured grids)
- ``raycast_preintegration``: vtkUnstructuredGridVolumeRayCastMapper (Bunyk), PreIntegration
- ``raycast_linear``: the same caster with vtkUnstructuredGridLinearRayIntegrator
- ``zsweep``: vtkUnstructuredGridVolumeZSweepMapper (software, one thread)
- ``resample128_smart``: vtkResampleToImage (128³) + vtkSmartVolumeMapper (GPU ray cast)

Fairness (shared/PEERS.md, "Traps when comparing"):

1. Opacity convention. The TF's α is the opacity of a slab of thickness ``unit_length`` u, so the
   extinction is τ = −ln(1 − α)/u, and every volume property gets ScalarOpacityUnitDistance = u.
   PEERS.md says projected tetrahedra and ZSweep attenuate with τ = α/u instead. Rather than trust
   that, :func:`calibrate_slab` measures each mapper's τ on a constant-opacity slab against the
   exact reference (on this machine, VTK 9.7.2, the Bunyk caster turns out to use τ = α/u with both
   integrators too); for every mapper that the slab shows to use τ = α/u, the opacity curve handed
   to VTK is α' = −ln(1 − α) (so that α'/u is the τ we mean), on knots subdivided 16 times per TF
   interval (−ln(1 − α) is not linear in α), and the slab is rendered again to check the fix.
2. VTK's integrators read opacity only at colour knots: the colour function gets a knot at every
   opacity knot (same colours, evaluated from our TF), so all mappers see the same TF.
3. Oblique cameras only (the report's cameras are oblique).
4. The exact reference renderer (addon/core/reference.py) is the ground truth; errors are computed
   by bench/bench_report.py against it, in the same run, at the same size.

The mesh handed to VTK is the project's own VolumeMesh (same points, same tetrahedra, same nodal
scalar), recentred on the same float64 centre as PBVR and the reference (PBVR.md §7). The camera is
converted exactly: position, focal point, view up, and VTK's *vertical* view angle from our
horizontal one, 2·atan(tan(fov/2)·h/w). :func:`camera_check` verifies it: small opaque cubes at
off-centre points must land on the same pixels in VTK as in the reference and in the analytic
projection.

VTK's volume mappers deliver 8-bit images (the ray casters composite into unsigned-char images,
the others blend into the window's 8-bit framebuffer), so their float read-back is quantised to
1/255; that is part of what a user of these mappers gets.

Run alone: ``.venv/bin/python bench/peers_vtk.py --check`` (camera check and slab calibration), or
``--spec spec.json --out peers.npz`` (what bench_report.py does, in a subprocess, one per data set).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import ROOT  # noqa: E402

if os.path.dirname(ROOT) not in sys.path:
    sys.path.insert(0, os.path.dirname(ROOT))

PEERS = ["projected_tetrahedra", "raycast_preintegration", "raycast_linear", "zsweep", "resample128_smart"]
LABELS = {
    "projected_tetrahedra": "VTK projected tetrahedra",
    "raycast_preintegration": "VTK Bunyk ray cast (PreIntegration)",
    "raycast_linear": "VTK Bunyk ray cast (Linear)",
    "zsweep": "VTK ZSweep",
    "resample128_smart": "VTK resample 128³ + smart mapper",
}
SUBDIVIDE = 16  # opacity sub-knots per TF interval for the τ = α/u mappers
RESAMPLE_DIMS = 128


# ---------------------------------------------------------------------------------------------
# VTK set-up
# ---------------------------------------------------------------------------------------------
def _quiet_vtk():
    from vtkmodules.vtkCommonCore import vtkLogger, vtkObject

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    vtkObject.GlobalWarningDisplayOff()


def vtk_grid(points: np.ndarray, tets, values: np.ndarray):
    """A vtkUnstructuredGrid with the active point scalar ``s`` (float64 points); ``tets`` is an
    (n, 4) tetrahedron connectivity or a {VTK cell type: connectivity} dict."""
    import pyvista as pv

    cells = tets if isinstance(tets, dict) else {pv.CellType.TETRA: tets}
    grid = pv.UnstructuredGrid({int(k): np.asarray(v, dtype=np.int64) for k, v in cells.items()},
                               np.asarray(points, dtype=np.float64))
    grid.point_data["s"] = np.asarray(values, dtype=np.float64)
    grid.set_active_scalars("s")
    return grid


def set_camera(renderer, cam, center=None, bounds=None) -> None:
    """Our Camera (fov along the width) on a VTK renderer (view angle along the height)."""
    c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
    vc = renderer.GetActiveCamera()
    vc.SetPosition(*(cam.position - c))
    vc.SetFocalPoint(*(cam.target - c))
    vc.SetViewUp(*cam.true_up)
    if cam.type == "persp":
        vc.ParallelProjectionOff()
        vc.SetViewAngle(math.degrees(2.0 * math.atan(cam.tan_half_x * cam.height / cam.width)))
    else:
        vc.ParallelProjectionOn()
        vc.SetParallelScale(0.5 * cam.ortho_scale * cam.height / cam.width)
    if bounds is not None:
        near, far = cam.clip_range(np.asarray(bounds) - c)
        vc.SetClippingRange(near, far)
    else:
        renderer.ResetCameraClippingRange()


def make_window(width: int, height: int):
    from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow

    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL backends)
    import vtkmodules.vtkRenderingVolumeOpenGL2  # noqa: F401

    rw = vtkRenderWindow()
    rw.SetOffScreenRendering(1)
    rw.SetSize(int(width), int(height))
    rw.SetAlphaBitPlanes(1)
    rw.SetMultiSamples(0)
    ren = vtkRenderer()
    ren.SetBackground(0.0, 0.0, 0.0)
    ren.SetBackgroundAlpha(0.0)
    rw.AddRenderer(ren)
    return rw, ren


def read_rgba(rw, width: int, height: int) -> np.ndarray:
    """The window's RGBA as float32 (h, w, 4), rows top-down."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkFloatArray

    arr = vtkFloatArray()
    rw.GetRGBAPixelData(0, 0, width - 1, height - 1, 0, arr, 0)
    img = vtk_to_numpy(arr).reshape(height, width, 4)[::-1].astype(np.float32)
    return np.ascontiguousarray(img)


def tf_knots(tf, tau_linear: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The knots handed to VTK: (opacity x, opacity value, colour x, colour rgb).

    Colour knots = ours ∪ the opacity knots (trap 2); ``tau_linear``: α' = −ln(1 − α) on
    subdivided knots, for mappers whose extinction is α/u (trap 1).
    """
    from pbvr.addon.core.transfer_function import MAX_OPACITY

    ox = np.asarray(tf.opacity_x, dtype=np.float64)
    if tau_linear and len(ox) > 1:
        parts = [ox[:1]]
        for a, b in zip(ox[:-1], ox[1:]):
            parts.append(np.linspace(a, b, SUBDIVIDE + 1)[1:] if b > a else np.array([b]))
        ox = np.concatenate(parts)
    oa = tf.alpha(ox)
    if tau_linear:
        oa = -np.log1p(-np.minimum(oa, MAX_OPACITY))
        if np.any(oa > 1.0):
            print(f"peers_vtk: warning: α' = −ln(1−α) up to {oa.max():.3f} > 1 is clamped to 1 by VTK",
                  file=sys.stderr)
    cx = np.unique(np.concatenate([tf.color_x, ox]))
    return ox, oa, cx, tf.color(cx)


def volume_property(tf, tau_linear: bool):
    from vtkmodules.vtkCommonDataModel import vtkPiecewiseFunction
    from vtkmodules.vtkRenderingCore import vtkColorTransferFunction, vtkVolumeProperty

    ox, oa, cx, crgb = tf_knots(tf, tau_linear)
    otf = vtkPiecewiseFunction()
    for x, a in zip(ox, oa):
        otf.AddPoint(float(x), float(a))
    ctf = vtkColorTransferFunction()
    ctf.SetColorSpaceToRGB()
    for x, c in zip(cx, crgb):
        ctf.AddRGBPoint(float(x), float(c[0]), float(c[1]), float(c[2]))
    prop = vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(float(tf.unit_length))
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()
    return prop


# peer -> its extinction is α/u (True) or −ln(1 − α)/u (False); set by calibrate_slab (PEERS.md
# expects True for projected tetrahedra and ZSweep), or from the report's check file
TAU_LINEAR: dict[str, bool] = {}


def make_mapper(name: str, grid):
    """(mapper, input-preparation seconds) for a peer; the resample is part of preparation."""
    from vtkmodules import vtkRenderingVolume as V
    from vtkmodules.vtkRenderingVolumeOpenGL2 import vtkOpenGLProjectedTetrahedraMapper, vtkSmartVolumeMapper

    t0 = time.perf_counter()
    if name == "projected_tetrahedra":
        m = vtkOpenGLProjectedTetrahedraMapper()
        m.SetInputData(grid)
    elif name.startswith("raycast_"):
        m = V.vtkUnstructuredGridVolumeRayCastMapper()
        m.SetInputData(grid)
        if name == "raycast_linear":
            m.SetRayIntegrator(V.vtkUnstructuredGridLinearRayIntegrator())
        else:
            m.SetRayIntegrator(V.vtkUnstructuredGridPreIntegration())
        m.SetImageSampleDistance(1.0)  # one ray per pixel (the default; stated, not assumed)
        m.SetAutoAdjustSampleDistances(0)
    elif name == "zsweep":
        m = V.vtkUnstructuredGridVolumeZSweepMapper()
        m.SetInputData(grid)
        m.SetImageSampleDistance(1.0)
        m.SetAutoAdjustSampleDistances(0)
    elif name == "resample128_smart":
        from vtkmodules.vtkFiltersCore import vtkResampleToImage

        rs = vtkResampleToImage()
        rs.SetInputDataObject(grid)
        rs.SetSamplingDimensions(RESAMPLE_DIMS, RESAMPLE_DIMS, RESAMPLE_DIMS)
        rs.UseInputBoundsOn()
        rs.Update()
        img = rs.GetOutput()
        img.GetPointData().SetActiveScalars("s")
        m = vtkSmartVolumeMapper()
        m.SetInputData(img)
        m.SetRequestedRenderModeToGPU()
        sp = min(img.GetSpacing())
        m.SetAutoAdjustSampleDistances(0)
        m.SetSampleDistance(0.5 * sp)
        m._pbvr_keep = rs  # keep the filter alive
    else:
        raise ValueError(f"unknown peer {name!r}")
    return m, time.perf_counter() - t0


def render_peer(name: str, grid, tf, cam, center, bounds, tau_linear: bool | None = None) -> dict:
    """First and next frame of one peer: {'rgba', 'first_s', 'next_s', 'prepare_s', ...}.

    The image is the *second* frame's: on this machine projected tetrahedra's first frame is
    incomplete (blank for small meshes, a few % short of the steady image for large ones); from the
    second frame on the image is stable. ``first_frame_rms_change`` records the difference.
    """
    from vtkmodules.vtkRenderingCore import vtkVolume

    if tau_linear is None:
        tau_linear = TAU_LINEAR.get(name, False)
    rw, ren = make_window(cam.width, cam.height)
    t0 = time.perf_counter()
    mapper, prep = make_mapper(name, grid)
    vol = vtkVolume()
    vol.SetMapper(mapper)
    vol.SetProperty(volume_property(tf, tau_linear))
    ren.AddVolume(vol)
    set_camera(ren, cam, center, bounds)
    rw.Render()
    rgba1 = read_rgba(rw, cam.width, cam.height)
    first = time.perf_counter() - t0
    t1 = time.perf_counter()
    rw.Render()
    rgba = read_rgba(rw, cam.width, cam.height)
    nxt = time.perf_counter() - t1
    out = {"rgba": rgba, "first_s": first, "next_s": nxt, "prepare_s": prep, "tau_linear": bool(tau_linear),
           "first_frame_rms_change": float(np.sqrt(np.mean((rgba1.astype(np.float64) - rgba) ** 2)))}
    rw.Finalize()
    return out


# ---------------------------------------------------------------------------------------------
# checks: camera and opacity convention
# ---------------------------------------------------------------------------------------------
def _cube_tets(c: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A cube of half size h at c as 6 Kuhn tetrahedra: points (8, 3), tets (6, 4)."""
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
    pts = c + (2.0 * corners - 1.0) * h
    node = lambda v: int(v[0] * 4 + v[1] * 2 + v[2])
    tets = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        cur = np.zeros(3, int)
        ids = [node(cur)]
        for ax in perm:
            cur = cur.copy()
            cur[ax] += 1
            ids.append(node(cur))
        tets.append(ids)
    return pts, np.array(tets)


def _projected_pixel(cam, p: np.ndarray) -> tuple[float, float]:
    """(row, column) of a world point in our camera, pixel centres at half-integers - 0.5."""
    rel = p - cam.position
    z = rel @ cam.forward
    hx, hy = cam.half_extent
    X, Y = (rel @ cam.right) / z, (rel @ cam.true_up) / z
    col = (X / hx + 1.0) * cam.width / 2.0 - 0.5
    row = (1.0 - Y / hy) * cam.height / 2.0 - 0.5
    return row, col


def _centroid(alpha: np.ndarray) -> tuple[float, float]:
    w = np.where(alpha > 0.05, alpha, 0.0).astype(np.float64)
    rows, cols = np.indices(w.shape)
    s = w.sum()
    return (float((rows * w).sum() / s), float((cols * w).sum() / s)) if s > 0 else (math.nan, math.nan)


def _polydata_cube_alpha(cam, c: np.ndarray, h: float) -> np.ndarray:
    """Alpha of an opaque, unlit VTK cube surface (plain rasterisation: checks the camera alone)."""
    from vtkmodules.vtkFiltersSources import vtkCubeSource
    from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

    rw, ren = make_window(cam.width, cam.height)
    src = vtkCubeSource()
    src.SetCenter(*c)
    src.SetXLength(2 * h), src.SetYLength(2 * h), src.SetZLength(2 * h)
    m = vtkPolyDataMapper()
    m.SetInputConnection(src.GetOutputPort())
    act = vtkActor()
    act.SetMapper(m)
    act.GetProperty().LightingOff()
    ren.AddActor(act)
    set_camera(ren, cam, None, np.array([c - h, c + h]))
    rw.Render()
    a = read_rgba(rw, cam.width, cam.height)[..., 3]
    rw.Finalize()
    return a


def camera_check(width: int = 256, height: int = 192) -> dict:
    """Small opaque cubes at off-centre points, seen by a non-square oblique perspective camera:
    the centroid of the covered pixels (alpha > 0.05, alpha-weighted) in a plain VTK surface
    render and in each VTK volume mapper against the exact reference and against the analytic
    projection of the cube centre, in pixels. A small cube projects to a near-symmetric blob, so
    its centroid is within ~0.1 px of the projected centre; the surface render checks the camera
    conversion, the mappers add their own pixel conventions."""
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.reference import render_tetrahedra
    from pbvr.addon.core.transfer_function import TransferFunction

    cam = Camera("persp", position=[3.1, -3.7, 1.9], target=[0.05, 0.02, -0.03], up=[0, 0, 1],
                 fov_deg=34.0, width=width, height=height)
    tf = TransferFunction.from_colormap("grayscale", (0.0, 1.0), opacity=0.999, unit_length=0.002)
    rows = []
    for c in ([0.6, 0.5, 0.35], [-0.7, -0.4, -0.3], [0.0, 0.0, 0.0], [-0.5, 0.6, 0.45]):
        c = np.array(c)
        pts, tets = _cube_tets(c, 0.05)
        ref = render_tetrahedra(pts[tets], np.ones((len(tets), 4)), tf, cam, center=np.zeros(3))
        row = {"cube": c.tolist(), "analytic": _projected_pixel(cam, c), "reference": _centroid(ref.rgba[..., 3]),
               "vtk_surface": _centroid(_polydata_cube_alpha(cam, c, 0.05))}
        grid = vtk_grid(pts, tets, np.ones(len(pts)))
        for name in PEERS:
            try:
                img = render_peer(name, grid, tf, cam, None, np.array([pts.min(0), pts.max(0)]), False)["rgba"]
                row[name] = _centroid(img[..., 3])
            except Exception as exc:
                row[name] = (math.nan, math.nan)
                row[name + "_error"] = str(exc)
        rows.append(row)
    offsets = {}
    for k in ["reference", "vtk_surface"] + PEERS:
        d = [(r[k][0] - r["analytic"][0], r[k][1] - r["analytic"][1]) for r in rows]
        d = np.array(d)
        offsets[k] = {"mean_drow": float(np.mean(d[:, 0])), "mean_dcol": float(np.mean(d[:, 1])),
                      "max_px": float(np.max(np.hypot(d[:, 0], d[:, 1])))}
    return {"width": width, "height": height, "fov_deg": cam.fov_deg, "cubes": rows, "offsets": offsets}


def _slab(n=(6, 6, 3), size=(2.0, 2.0, 0.6), jitter=0.25, seed=3):
    """A jittered box of Kuhn tetrahedra [−sx/2, sx/2]×[−sy/2, sy/2]×[0, sz]: points, tets."""
    nx, ny, nz = n
    g = [np.linspace(-size[0] / 2, size[0] / 2, nx + 1), np.linspace(-size[1] / 2, size[1] / 2, ny + 1),
         np.linspace(0.0, size[2], nz + 1)]
    X, Y, Z = np.meshgrid(*g, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    rng = np.random.default_rng(seed)
    step = np.array([size[0] / nx, size[1] / ny, size[2] / nz])
    interior = np.ones(len(pts), bool)
    for ax in range(3):
        interior &= (pts[:, ax] > g[ax][0] + 1e-9) & (pts[:, ax] < g[ax][-1] - 1e-9)
    pts[interior] += rng.uniform(-jitter, jitter, (interior.sum(), 3)) * step
    node = lambda i, j, k: (i * (ny + 1) + j) * (nz + 1) + k
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
                    cur = [i, j, k]
                    ids = [node(*cur)]
                    for ax in perm:
                        cur = list(cur)
                        cur[ax] += 1
                        ids.append(node(*cur))
                    tets.append(ids)
    return pts, np.array(tets)


def calibrate_slab(alphas=(0.2, 0.5), unit=0.25, size=128) -> dict:
    """Each mapper's effective extinction on a constant-opacity slab, against the exact reference.

    Over the pixels whose centre rays cross the slab through its top and bottom (not its sides),
    the median ratio of the mapper's optical depth −ln(1 − A) to the reference's: 1 for τ =
    −ln(1−α)/u, α/(−ln(1−α)) (0.896 at α = 0.2, 0.721 at 0.5) for τ = α/u. A mapper whose raw
    ratios are nearer the second is marked ``tau_linear`` (sets :data:`TAU_LINEAR`) and rendered
    again with the corrected opacity curve, which must bring its ratio to ≈ 1. ``rgb_over_a``
    (colour / alpha / TF colour ≈ 1) checks that the read-back colour is premultiplied."""
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.reference import render_tetrahedra
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = _slab()
    cam = Camera("persp", position=[0.45, -0.6, 2.6], target=[0.0, 0.0, 0.3], up=[0, 1, 0], fov_deg=28.0,
                 width=size, height=size)
    grid = vtk_grid(pts, tets, np.ones(len(pts)))
    bounds = np.array([pts.min(0), pts.max(0)])
    color = np.array([0.9, 0.5, 0.2])
    out = {"unit_length": unit, "camera": cam.to_dict(), "size": size, "alphas": list(alphas),
           "tau_linear_prediction": {f"{a:g}": a / -math.log1p(-a) for a in alphas}, "peers": {}}
    cases = []
    for a in alphas:
        tf = TransferFunction([0.0, 2.0], [color, color], [0.0, 2.0], [a, a], unit_length=unit)
        ref = render_tetrahedra(pts[tets], np.ones((len(tets), 4)), tf, cam, center=np.zeros(3)).rgba
        o, d = cam.pixel_rays()
        inside = np.ones(d.shape[:2], bool)
        for z in (pts[:, 2].max(), 0.0):
            p = o + ((z - o[..., 2]) / d[..., 2])[..., None] * d
            inside &= (np.abs(p[..., 0]) < 0.8) & (np.abs(p[..., 1]) < 0.8)
        sel = inside & (ref[..., 3] > 0.02)
        cases.append((a, tf, sel, -np.log1p(-ref[..., 3][sel].astype(np.float64))))

    def measure(name, tau_linear):
        res = {}
        for a, tf, sel, od_ref in cases:
            r = render_peer(name, grid, tf, cam, None, bounds, tau_linear)["rgba"].astype(np.float64)
            A = np.clip(r[..., 3][sel], 0.0, 1.0 - 1e-6)
            rgb_a = (r[..., :3][sel] / np.maximum(A[:, None], 1e-6)).mean(axis=0) / color
            res[f"{a:g}"] = {"od_ratio": float(np.median(-np.log1p(-A) / od_ref)),
                             "rgb_over_a": [round(float(x), 4) for x in rgb_a]}
        return res

    for name in PEERS:
        raw = measure(name, False)
        pred = out["tau_linear_prediction"]
        linear = all(abs(v["od_ratio"] - pred[k]) < abs(v["od_ratio"] - 1.0) for k, v in raw.items())
        entry = {"raw": raw, "tau_linear": linear}
        if linear:
            entry["corrected"] = measure(name, True)
        out["peers"][name] = entry
        TAU_LINEAR[name] = linear
    out["tau_linear"] = dict(TAU_LINEAR)
    return out


# ---------------------------------------------------------------------------------------------
# the report's entry point
# ---------------------------------------------------------------------------------------------
def run_spec(spec: dict, out_path: str, peers=None) -> dict:
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    mesh = read_mesh(spec["path"])
    f = mesh.scalar_field(spec["field"], spec.get("component") or None)
    center = np.asarray(spec["center"], dtype=np.float64)
    cam = Camera.from_dict(spec["camera"], spec["width"], spec["height"])
    tf = TransferFunction.from_paraview(spec["tf"], unit_length=spec["tf"]["pbvr_unit_length"])
    TAU_LINEAR.update(spec.get("tau_linear", {}))
    grid = vtk_grid(mesh.points - center, mesh.cells, f.values)
    tet_grid = grid
    if set(mesh.cells) != {10}:
        # projected tetrahedra and the Bunyk caster take tetrahedra only. They get the project's own
        # conforming split (cells.tetrahedralize, the one the reference integrates), with coincident
        # points merged so that neighbouring tetrahedra share faces (the Bunyk caster walks them);
        # vtkDataSetTriangleFilter's split is not conforming across hexahedra and breaks the caster.
        import pyvista as pv

        from pbvr.addon.core import cells as cellmod

        xyz, vals = [], []
        for t, conn in mesh.cells.items():
            x, w = cellmod.tetrahedralize(int(t), mesh.points[conn] - center, f.values[conn])
            xyz.append(np.asarray(x).reshape(-1, 4, 3))
            vals.append(np.asarray(w).reshape(-1, 4))
        xyz, vals = np.concatenate(xyz), np.concatenate(vals)
        g = vtk_grid(xyz.reshape(-1, 3), np.arange(4 * len(xyz)).reshape(-1, 4), vals.reshape(-1))
        tet_grid = g.clean(tolerance=0.0)
        tet_grid.set_active_scalars("s")
    results, arrays = {}, {}
    for name in peers or PEERS:
        limit = spec.get("skip", {}).get(name)
        if limit:
            results[name] = {"skipped": limit}
            continue
        t0 = time.perf_counter()
        try:
            g = tet_grid if name in ("projected_tetrahedra", "raycast_preintegration", "raycast_linear") else grid
            r = render_peer(name, g, tf, cam, center, mesh.bounds)
        except Exception as exc:  # a peer that fails is reported, not fatal
            results[name] = {"failed": f"{type(exc).__name__}: {exc}"}
            continue
        arrays[name] = r.pop("rgba")
        r["load"] = os.getloadavg()[0]
        results[name] = r
        print(f"  {name}: first {r['first_s']:.2f} s, next {r['next_s']:.2f} s "
              f"({time.perf_counter() - t0:.1f} s, load {r['load']:.2f})", flush=True)
    np.savez_compressed(out_path, **arrays)
    with open(os.path.splitext(out_path)[0] + ".json", "w") as fh:
        json.dump(results, fh, indent=1)
    return results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", help="JSON: path, field, center, camera, width, height, tf")
    ap.add_argument("--out", help="output .npz (images) and .json (times) beside it")
    ap.add_argument("--peers", nargs="*", help=f"subset of {PEERS}")
    ap.add_argument("--check", action="store_true", help="camera check and slab calibration")
    ap.add_argument("--check-out", help="write the check results to this JSON file")
    args = ap.parse_args(argv)
    _quiet_vtk()
    if args.check:
        res = {"camera_check": camera_check(), "slab": calibrate_slab()}
        text = json.dumps(res, indent=1)
        if args.check_out:
            with open(args.check_out, "w") as fh:
                fh.write(text)
        print(text)
    if args.spec:
        with open(args.spec) as fh:
            spec = json.load(fh)
        run_spec(spec, args.out, args.peers)


if __name__ == "__main__":
    main()
