"""The exact emission–absorption reference renderer (PBVR.md §1).

For the centre ray of every pixel it evaluates, with a transparent background,

    RGB = ∫₀ᴰ c(s(t)) τ(s(t)) T(t) dt,    A = 1 − T(D),    T(t) = exp(−∫₀ᵗ τ),

exactly for a piecewise-linear field on linear tetrahedra (the premultiplied RGBA every PBVR image is
measured against). Nothing here imports ``bpy``; everything is float64 numpy, vectorised over
candidate (tetrahedron, pixel) pairs and ray segments, with loops only over chunks, image bands, the
4 faces of a tetrahedron and Gauss–Legendre nodes.

Algorithm
---------
1. Coordinates are taken relative to ``center`` (default ``mesh.center``) in float64. Every pixel ray
   is written x(t) = O + t·D with D = X·right + Y·up + forward (perspective, O = camera) or
   O = camera + X·right + Y·up, D = forward (orthographic), (X, Y) the pixel centre on the image
   plane exactly as :meth:`Camera.pixel_rays`. Then t *is* the view depth and |D| dt the length.
2. Each tetrahedron is projected to the screen (perspective: its part in front of a near plane at a
   tiny depth), giving a pixel bounding box. Cells whose TF opacity is 0 over their scalar range,
   degenerate (zero-volume) cells and cells with non-finite data are dropped first: they add no
   colour, no opacity and no depth.
3. Rows are grouped into bands whose candidate count (Σ bounding-box areas) is bounded; the cells of
   a band are processed in chunks of bounded candidate count, so memory stays bounded.
4. Per candidate pair the ray is clipped exactly against the 4 face planes (t ≥ 0 as well: a camera
   inside the mesh sees only what lies in front). Face planes are *canonical*: the cell's vertices
   are sorted lexicographically by coordinates, a face's normal is computed from its vertices in
   that order, and only its sign is flipped to point outward. Two cells sharing a face therefore
   compute bit-identical plane values of opposite sign: their segments meet at exactly the same t.
   A ray lying exactly in a face plane is decided as if displaced by a fixed infinitesimal vector,
   so it is given to exactly one of the two cells, and a ray along an edge to exactly one cell of
   the ring around it (no double counting or gaps on axis-aligned meshes and views).
5. Along a segment s is linear in t (for cell data, constant). The segment is split at the TF
   breakpoints (colour and opacity knots, and where α crosses the cap 1 − ε), so c and α are linear
   in t on each piece. On a piece:

   * the optical depth is analytic: with β = 1 − α linear, ∫τ = ℓ/u · mean(−ln β), evaluated
     without cancellation (``_od_mean``);
   * integration by parts gives ∫ c τ T = c_a (1 − T̄) + c_b (T̄ − T_ℓ) exactly, T̄ the mean of T
     over the piece, so A and the end colours are exact and only T̄ needs quadrature;
   * T̄ is analytic for constant α; otherwise composite Gauss–Legendre (``GL_ORDER`` nodes) on
     sub-pieces of optical depth ≤ ``OD_PER_SUBPIECE``, the piece being truncated where its optical
     depth passes ``OD_TRUNCATE`` (beyond, T < e⁻⁴⁰ and nothing is visible).

   The test suite proves the result against independent fine quadrature to better than 1e-4.
6. Pieces are composited into segments and segments, sorted by (pixel, t_in), into pixels front to
   back with segmented cumulative sums of optical depth: I = Σ T_before·I_seg, A = 1 − exp(−Σ OD).
   The depth channel is the view depth of the first point with non-zero extinction (+inf if none).

7. Triangle surfaces (``surfaces=``, PBVR.md §6) are composited with the volume exactly and in
   depth order. Triangles are projected to pixel bounding boxes like the cells (their own pass 1,
   sharing the bands); per candidate (triangle, pixel) pair the hit is found in float64 with edge
   functions linear in the pixel position (two-sided; computed on canonically ordered edge
   endpoints, so triangles sharing an edge get exactly opposite values, and zeros are decided by
   the same fixed infinitesimal ray displacement as for faces: a ray along a shared edge or through
   a shared vertex hits exactly one triangle) and the plane equation (t ≥ 0). The per-vertex RGBA
   is interpolated barycentrically at the hit (the edge functions are proportional to the
   barycentric coordinates, in perspective too). Volume segments are split at every hit strictly
   inside them (s is linear in t, so it is interpolated there exactly). A hit of opacity a is an
   event of colour a·c and optical depth −ln(1 − a) (``OD_CAP`` for a = 1), sorted with the pieces
   by (pixel, t), a hit before a segment starting at the same t; then step 6 composites them:
   I = Σ T_before · (contribution), A = 1 − Π(1 − a)·exp(−Σ OD). The depth is the nearest of the
   first non-zero extinction and the first hit (hits of opacity 0 are dropped). With no surfaces
   nothing of this runs and the volume path is unchanged.

8. Clipping (``clip=``, a :class:`.clipping.ClipRegion`: planes and boxes). The
   region is convex, so each pixel ray meets it in one interval [t_lo, t_hi] (``reference_kernels.View.set_clip``);
   every segment is cut to it before anything else (:func:`clip_segments`: s is linear in t, so it
   is interpolated at the cut exactly), the curved cells' pieces likewise, and cells with every
   node beyond one plane are dropped in pass 1. Surfaces are not clipped.

Other cell types enter the same path through the cell registry (``cells.REGISTRY``, a split of
each cell into tetrahedra on the same points; polyhedra and prisms arrive as tetrahedra) or :func:`render_tetrahedra` ((n, 4, 3) coordinates and (n, 4) nodal
or (n,) cell values).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from . import cells as cellmod
from . import reference_cells
from .accumulation import EnsembleImage
from .camera import Camera
from .clipping import ClipRegion
from .mesh import ScalarField, VolumeMesh
from .reference_kernels import (  # noqa: F401  (ReferenceRenderError, TETRAHEDRALIZE: imported from here)
    CANDIDATES_PER_BAND, CELLS_PER_PREP_CHUNK, GL_ORDER, OD_PER_SUBPIECE, PiecewiseTF, ReferenceRenderError,
    TETRAHEDRALIZE, TetSource, TriSource, View, band_chunks, band_hits, bbox, clip_candidates, clip_segments,
    expand, integrate_segments, light_of, mesh_tetrahedra, prepare_tets, segmented_composite, split_at_hits,
    surface_boxes, surface_od, surface_source)
from .reference_fields import render_reference_fields
from .shading import lambert
from .transfer_function import TransferFunction

# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def render_reference(mesh: VolumeMesh | None, field: ScalarField | None, tf: TransferFunction | None,
                     camera: Camera, center=None, progress=None, surfaces=None, shading: str = "lambert",
                     light=None, clip=None, _view=None) -> EnsembleImage:
    """Exact emission–absorption image of ``field`` on ``mesh`` (premultiplied RGBA, transparent
    background), the depth of the first non-zero extinction, zero error channels.

    ``surfaces``, if given, is a list of triangle surfaces composited with the volume, exactly and
    in depth order (see :func:`surface_source`): objects or dicts with ``vertices`` (n, 3) world
    coordinates (the mesh's frame), ``triangles`` (m, 3) and ``colors`` (n, 4) linear RGB and
    opacity per vertex. ``mesh``/``field`` may be None for surfaces only (then ``tf`` may be None
    too and ``center`` defaults to the centre of the surfaces' bounding box).

    ``shading`` is ``"lambert"`` (the renderer's default) or ``"none"``: with Lambert the emission
    is c(s)·(AMBIENT + (1 − AMBIENT)·|n·l|) (:mod:`.shading`), n the field's gradient direction
    (constant per linear tetrahedron; zero, so unshaded, for cell data and constant fields) and
    ``light`` the unit vector towards the light in the mesh's frame, by default the renderer's
    headlight ``-camera.forward``. Surfaces carry their own (already shaded) colours.

    ``clip``, if given, is a :class:`.clipping.ClipRegion` in the mesh's frame: the volume is kept
    only inside it (each ray segment clipped to the ray's interval in the region; surfaces are not
    clipped). The camera's clipping range (``clip_start``/``clip_end``, view depths) cuts both.

    ``progress``, if given, is called with the fraction done (0..1) after each chunk.

    A panoramic camera (``camera.type == "pano"``) casts its own pixel rays from the eye
    (:meth:`Camera.pano_directions`): :func:`render_panorama`.
    """
    if camera.type == "pano":
        return render_panorama(mesh, field, tf, camera, center=center, progress=progress, surfaces=surfaces,
                               shading=shading, light=light, clip=clip)
    if getattr(tf, "opacity", None) is not None:  # opacity from other fields (core/opacity.py)
        if surfaces:
            raise ReferenceRenderError("the reference of a combined opacity takes no surfaces yet")
        return render_reference_fields(mesh, field, tf, camera, center=center, progress=progress,
                                       shading=shading, light=light, clip=clip)
    light = light_of(shading, light, camera)
    if mesh is None:
        if field is not None:
            raise ReferenceRenderError("a field was given without a mesh")
        surf_src = surface_source(surfaces, None)
        if center is None:
            center = surf_src.bbox_center() if surf_src is not None else np.zeros(3)
        center = np.asarray(center, dtype=np.float64).reshape(3)
        if surf_src is not None:
            surf_src = surf_src.recentred(center)
        src = TetSource(np.zeros((0, 3)), np.zeros((0, 4), np.int64), np.zeros(0), None)
        return _render(src, tf, camera, center, progress, surf_src, light, clip=clip, view_of=_view)
    center = mesh.center if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    surf_src = surface_source(surfaces, center)
    if field is None:  # the mesh only sets the centre: surfaces only
        src = TetSource(np.zeros((0, 3)), np.zeros((0, 4), np.int64), np.zeros(0), None)
        return _render(src, tf, camera, center, progress, surf_src, light, clip=clip, view_of=_view)
    n_expected = mesh.n_source_cells if field.association == "cell" else len(mesh.points)
    if len(field.values) < n_expected:
        raise ReferenceRenderError(f"field {field.name!r} has {len(field.values)} values; the mesh needs "
                             f"{n_expected} ({field.association} data)")
    supported = ", ".join(cellmod.vtk_type_name(t) for t in TETRAHEDRALIZE)
    conn, cid, kept = mesh_tetrahedra(mesh, "the reference renderer has no tetrahedral split for {name} cells yet "
                                      f"(supported: {supported})", curved=True)
    curved = [_cells_of(ctype, mesh, field, vtk_type, c, center) for ctype, vtk_type, c in kept]
    values = np.asarray(field.values, dtype=np.float64)
    src = TetSource(points=np.asarray(mesh.points, dtype=np.float64) - center, conn=conn,
                    point_values=values if field.association == "point" else None,
                    cell_values=values[cid] if field.association == "cell" else None)
    image = _render(src, tf, camera, center, progress, surf_src, light, curved, clip=clip, view_of=_view)
    image.meta["field"] = field.name + (f"[{field.component}]" if field.component else "")
    image.meta["association"] = field.association
    return image


def render_panorama(mesh, field, tf, camera: Camera, center=None, progress=None, surfaces=None,
                    shading: str = "lambert", light=None, clip=None) -> EnsembleImage:
    """The exact reference through a panoramic camera: its pixel rays, all from the eye, are split
    among the six faces of a cube about the eye (each ray to the face its direction points
    through); a face's rays are written as the perspective rays O + t·(X·r + Y·u + f) of that
    face's 90° camera, a list of rays (:class:`View` with ``ycol``) in place of a pixel grid, and
    rendered by the same exact integration. Depth is the distance from the eye along the ray
    (where the ray first meets extinction). The camera's clipping range is not applied."""
    if getattr(tf, "opacity", None) is not None:
        raise ReferenceRenderError("the reference of a combined opacity takes no panoramic camera yet")
    H, W = camera.height, camera.width
    c = mesh.center if center is None and mesh is not None else np.asarray(
        center if center is not None else np.zeros(3), dtype=np.float64).reshape(3)
    _, d = camera.pixel_rays()
    d = d.reshape(-1, 3)
    ok = np.any(d != 0.0, axis=1)
    basis = np.array([camera.right, camera.true_up, camera.forward])
    local = d @ basis.T  # (right, up, forward) components
    axis = np.argmax(np.abs(local), axis=1)
    sign = np.sign(local[np.arange(len(local)), axis])
    light = light_of(shading, light, camera)  # the headlight of the panoramic camera itself
    rgba = np.zeros((H * W, 4), np.float32)
    depth = np.full(H * W, np.inf, np.float32)
    metas = []
    faces = [(a, sgn) for a in range(3) for sgn in (1.0, -1.0)]
    for n, (a, sgn) in enumerate(faces):
        pix = np.nonzero(ok & (axis == a) & (sign == sgn))[0]
        if pix.size == 0:
            continue
        fw = sgn * basis[a]
        up = basis[2] if a == 1 else basis[1]
        face = Camera("persp", camera.position, camera.position + fw, up, fov_deg=90.0, width=2, height=2)
        dd = d[pix]
        den = dd @ face.forward
        X, Y = (dd @ face.right) / den, (dd @ face.true_up) / den
        order = np.argsort(X, kind="stable")
        pix, X, Y = pix[order], X[order], Y[order]
        sub = (lambda f, n=n: progress((n + f) / 6.0)) if progress is not None else None
        img = _reference_of_rays(mesh, field, tf, face, c, sub, surfaces, light, clip, X, Y)
        rgba[pix] = img.rgba.reshape(-1, 4)
        depth[pix] = img.depth.reshape(-1) * np.sqrt(1.0 + X ** 2 + Y ** 2)
        metas.append(img.meta)
    meta = dict(metas[0]) if metas else {"renderer": "reference"}
    for key in ("candidates", "segments", "active_cells"):
        if metas and key in meta:
            meta[key] = int(sum(m.get(key, 0) for m in metas))
    meta.update({"camera_type": "pano", "panorama": camera.panorama, "width": W, "height": H,
                 "depth": "distance from the eye along the ray"})
    if progress is not None:
        progress(1.0)
    return EnsembleImage(rgba=rgba.reshape(H, W, 4), error=np.zeros((H, W, 4), np.float32),
                         depth=depth.reshape(H, W), meta=meta)


def _reference_of_rays(mesh, field, tf, face: Camera, center, progress, surfaces, light, clip, X, Y):
    """The reference of the rays (X, Y) (sorted by X) of the perspective camera ``face``: a one-row
    image, one column per ray."""
    def view_of(cam, c, scale):
        v = View.build(cam, c, scale)
        v.width, v.height, v.xs, v.ys, v.ycol = len(X), 1, X, np.zeros(1), Y
        return v

    face = replace(face, width=len(X), height=1)
    return render_reference(mesh, field, tf, face, center=center, progress=progress, surfaces=surfaces,
                            shading="lambert" if light is not None else "none",
                            light=light if light is not None else None, clip=clip, _view=view_of)


def _cells_of(ctype, mesh: VolumeMesh, field: ScalarField, vtk_type, conn, center):
    """(cell class, node coordinates relative to the centre (n, k, 3), nodal values (n, k)) of the
    cells of one non-tetrahedral type, rendered exactly on the cell (:mod:`.reference_cells`);
    cell data is constant on the cell."""
    conn = np.asarray(conn, dtype=np.int64)
    xyz = np.asarray(mesh.points, dtype=np.float64)[conn] - center
    v = np.asarray(field.values, dtype=np.float64)
    if field.association == "cell":
        vals = np.repeat(v[mesh.cell_ids[vtk_type]][:, None], conn.shape[1], axis=1)
    else:
        vals = v[conn]
    return ctype, xyz, vals


def render_tetrahedra(xyz: np.ndarray, values: np.ndarray, tf: TransferFunction | None, camera: Camera,
                      center=None, progress=None, surfaces=None, shading: str = "lambert",
                      light=None, clip=None) -> EnsembleImage:
    """The reference for explicit tetrahedra: ``xyz`` (n, 4, 3) world coordinates, ``values`` (n, 4)
    nodal scalars (linear in each tetrahedron) or (n,) per-cell scalars. ``center`` defaults to the
    centre of the coordinates' bounding box (of the surfaces' when there are no tetrahedra). Shared
    faces must have bit-identical vertex coordinates for exact watertightness (as they do when split
    from a common point array). ``surfaces``, ``shading``, ``light``, ``clip``: as for
    :func:`render_reference`."""
    light = light_of(shading, light, camera)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 4, 3)
    values = np.asarray(values, dtype=np.float64)
    n = len(xyz)
    surf_src = surface_source(surfaces, None)
    if center is None:
        flat = xyz.reshape(-1, 3)
        if n:
            center = 0.5 * (flat.min(axis=0) + flat.max(axis=0))
        else:
            center = surf_src.bbox_center() if surf_src is not None else np.zeros(3)
    center = np.asarray(center, dtype=np.float64).reshape(3)
    if surf_src is not None:
        surf_src = surf_src.recentred(center)
    if values.shape == (n, 4):
        pv, cv = values.reshape(-1), None
    elif values.shape in ((n,), (n, 1)):
        pv, cv = None, values.reshape(-1)
    else:
        raise ReferenceRenderError(f"values must be (n, 4) or (n,) for n = {n} tetrahedra, not {values.shape}")
    src = TetSource(xyz.reshape(-1, 3) - center, np.arange(4 * n, dtype=np.int64).reshape(n, 4), pv, cv)
    return _render(src, tf, camera, center, progress, surf_src, light, clip=clip)


def _render(src: TetSource, tf: TransferFunction | None, camera: Camera, center: np.ndarray, progress,
            surf: TriSource | None = None, light: np.ndarray | None = None, curved=None,
            clip=None, view_of=None) -> EnsembleImage:
    """``view_of(camera, center, scale)``: the rays in place of the camera's pixel grid (a
    panorama's face: :func:`render_panorama`)."""
    t_start = time.perf_counter()
    H, W = camera.height, camera.width
    pts = src.points
    if curved:  # other cell types, rendered on the cells themselves (reference_cells)
        pts = np.concatenate([pts] + [c[1].reshape(-1, 3) for c in curved])
        pts = pts[np.all(np.isfinite(pts), axis=1)]
    scale = float(np.abs(pts).max()) if len(pts) else 1.0
    if surf is not None and len(surf):
        sp = surf.points[np.all(np.isfinite(surf.points), axis=1)]
        if len(sp):
            scale = max(scale if len(pts) else 0.0, float(np.abs(sp).max()))
    view = View.build(camera, center, scale) if view_of is None else view_of(camera, center, scale)
    # the camera's clipping range: two more half-spaces for the volume; the surfaces' hits are cut
    # to it below
    clip = ClipRegion.combine([clip, camera.depth_clip()])
    clip_given = clip if clip is not None and len(clip) else None
    clip = clip_given.translated(center) if clip_given is not None else None  # relative to the centre
    view.set_clip(clip)
    n = len(src)
    if (n or curved) and tf is None:
        raise ReferenceRenderError("a transfer function is needed to render a volume")
    ptf = PiecewiseTF.build(tf) if tf is not None else None

    # pass 1: active cells and their pixel bounding boxes
    keep_idx, boxes = [], []
    n_degenerate = n_nonfinite = n_transparent = n_clipped = 0
    for c0 in range(0, n, CELLS_PER_PREP_CHUNK):
        idx = np.arange(c0, min(n, c0 + CELLS_PER_PREP_CHUNK))
        xyz, vals = src.gather(idx)
        finite = np.all(np.isfinite(vals), axis=1) & np.all(np.isfinite(xyz), axis=(1, 2))
        # the registry's one rule (cells.classify_volumes), as the sampler and the streaming tables
        degenerate = finite & cellmod.Tetra.classify(np.where(finite[:, None, None], xyz, 0.0)).degenerate
        vmin = np.where(finite, vals.min(axis=1), 0.0)
        vmax = np.where(finite, vals.max(axis=1), 0.0)
        opaque = tf.max_alpha(vmin, vmax) > 0
        act = finite & ~degenerate & opaque
        if clip is not None:  # every node beyond one clip plane: nothing of the cell is kept
            cut = act & clip.cells_outside(np.where(finite[:, None, None], xyz, 0.0))
            n_clipped += int(cut.sum())
            act &= ~cut
        n_nonfinite += int((~finite).sum())
        n_degenerate += int(degenerate.sum())
        n_transparent += int((finite & ~degenerate & ~opaque).sum())
        if not act.any():
            continue
        idx, xyz = idx[act], xyz[act]
        i0, i1, j0, j1, on = bbox(view, xyz)
        keep_idx.append(idx[on])
        boxes.append(np.stack([i0[on], i1[on], j0[on], j1[on]], axis=1).astype(np.int32))
    if keep_idx:
        cells = np.concatenate(keep_idx)
        box = np.concatenate(boxes)
    else:
        cells, box = np.zeros(0, np.int64), np.zeros((0, 4), np.int32)
    curved_sets, c_counts = [], {"nonfinite": 0, "degenerate": 0, "transparent": 0}
    c_stats = {"roots": 0, "inverse_failures": 0, "extrema": 0, "knot_crossings": 0, "split_pieces": 0}
    if curved:
        curved_sets = [reference_cells.prepare(view, tf, *c, c_counts) for c in curved]
        box = np.concatenate([box] + [cs.box for cs in curved_sets])  # (the tetrahedra's rows first)
    with_surfaces = surf is not None
    if with_surfaces:
        tris, tbox, tri_counts = surface_boxes(view, surf)
        all_box = np.concatenate([box, tbox]) if len(tbox) else box
    else:
        all_box = box

    # bands of rows with a bounded number of candidates (volume and surface candidates together)
    wid = all_box[:, 3] - all_box[:, 2] + 1
    diff = (np.bincount(all_box[:, 0], weights=wid, minlength=H + 1)
            - np.bincount(all_box[:, 1] + 1, weights=wid, minlength=H + 1))
    per_row = np.cumsum(diff)[:H]
    cum = np.cumsum(per_row)
    total = float(cum[-1]) if H else 0.0
    bands = []
    start = 0
    while start < H:
        base = cum[start - 1] if start else 0.0
        end = int(np.searchsorted(cum, base + CANDIDATES_PER_BAND, side="right"))
        end = min(max(end, start + 1), H)
        bands.append((start, end - 1))
        start = end

    rgba = np.zeros((H * W, 4))
    depth = np.full(H * W, np.inf)
    n_segments = n_hits = 0
    done = 0.0

    def advance(amount: float) -> None:
        nonlocal done
        done += amount
        if progress is not None:
            progress(min(done / total, 1.0) if total else 1.0)

    n_tet_box = len(cells)
    for b0, b1 in bands:
        sel = np.nonzero((box[:n_tet_box, 0] <= b1) & (box[:n_tet_box, 1] >= b0))[0]
        hp = np.zeros(0, np.int64)
        if with_surfaces:
            hp, ht, ha, hrgb = band_hits(view, surf, tris, tbox, b0, b1, advance)
            if camera.clips_depth:  # t is the view depth
                kh = (ht >= camera.clip_start) & (ht <= camera.clip_end)
                hp, ht, ha, hrgb = hp[kh], ht[kh], ha[kh], hrgb[kh]
            n_hits += hp.size
        if sel.size == 0 and hp.size == 0 and not curved_sets:
            continue
        if hp.size:  # the hits of each pixel of the band: ht[hfirst[p]:hfirst[p] + hcount[p]]
            hcount = np.bincount(hp - b0 * W, minlength=(b1 - b0 + 1) * W)
            hfirst = np.concatenate([[0], np.cumsum(hcount)[:-1]])
        parts = {"pix": [], "t": [], "od": [], "rgb": [], "z": []}
        for chunk, i0, i1, j0, j1, n_cand in band_chunks(box, sel, b0, b1):
            xyz, vals = src.gather(cells[sel[chunk]])
            coef = prepare_tets(view, xyz, vals, light)
            cell, row, col = expand(i0, i1, j0, j1)
            valid, t_in, t_out, s_in, s_out = clip_candidates(view, coef, cell, row, col)
            v = np.nonzero(valid)[0]
            cell, row, col = cell[v], row[v], col[v]
            t_in, t_out, s_in, s_out = t_in[v], t_out[v], s_in[v], s_out[v]
            if view.clip_lo is not None:  # the part of each segment inside the clip region
                kc, t_in, t_out, s_in, s_out = clip_segments(view, row * W + col, t_in, t_out, s_in, s_out)
                cell, row, col = cell[kc], row[kc], col[kc]
            if hp.size:  # split the segments at the surface hits inside them
                loc = (row - b0) * W + col
                parent, t_in, t_out, s_in, s_out = split_at_hits(t_in, t_out, s_in, s_out, hfirst[loc],
                                                                  hcount[loc], ht)
                cell, row, col = cell[parent], row[parent], col[parent]
            dlen = view.dlen(row, col) if view.persp else np.ones(row.size)
            keep, od, rgb, z = integrate_segments(ptf, t_in, t_out, s_in, s_out, dlen)
            if light is not None:  # the shade is constant on a tetrahedron: it scales ∫ c τ T
                rgb = rgb * coef["shade"][cell][:, None]
            parts["pix"].append((row * W + col)[keep])
            parts["t"].append(t_in[keep])
            parts["od"].append(od[keep])
            parts["rgb"].append(rgb[keep])
            parts["z"].append(z[keep])
            advance(n_cand)
        for cs in curved_sets:  # other cell types: the same records, exact on the curved cells
            hits = (hfirst, hcount, ht) if hp.size else None
            for rec in reference_cells.band_records(view, ptf, light, cs, b0, b1, hits, advance, c_stats):
                for key in parts:
                    parts[key].append(rec[key])
        n_vol = int(sum(x.size for x in parts["pix"]))
        if hp.size:  # surface events: colour a·c, transmittance × (1 − a), at depth t
            parts["pix"].append(hp)
            parts["t"].append(ht)
            parts["od"].append(surface_od(ha))
            parts["rgb"].append(ha[:, None] * hrgb)
            parts["z"].append(ht)
        pix = np.concatenate(parts["pix"]) if parts["pix"] else np.zeros(0, np.int64)
        if pix.size == 0:
            continue
        t_in = np.concatenate(parts["t"])
        if hp.size:  # a hit sorts before a segment starting at the same t (it ends the one before)
            kind = np.concatenate([np.ones(n_vol, np.int8), np.zeros(hp.size, np.int8)])
            order = np.lexsort((kind, t_in, pix))
        else:
            order = np.lexsort((t_in, pix))
        pix = pix[order]
        od = np.concatenate(parts["od"])[order]
        rgb = np.concatenate(parts["rgb"])[order]
        z = np.concatenate(parts["z"])[order]
        n_segments += n_vol
        starts = np.concatenate([[0], np.nonzero(np.diff(pix))[0] + 1])
        group = np.repeat(np.arange(starts.size), np.diff(np.concatenate([starts, [pix.size]])))
        tot, col_sum = segmented_composite(group, starts, od, rgb, starts.size)
        up = pix[starts]
        rgba[up, :3] = col_sum
        rgba[up, 3] = -np.expm1(-tot)
        depth[up] = np.minimum.reduceat(z, starts)
    if progress is not None:
        progress(1.0)

    rgba = rgba.reshape(H, W, 4).astype(np.float32)
    meta = {
        "renderer": "reference",
        "integration": (f"exact pieces between TF knots: analytic optical depth, Gauss-Legendre "
                        f"{GL_ORDER} on mean transmittance, sub-piece optical depth <= {OD_PER_SUBPIECE}"),
        "camera_type": camera.type,
        "shading": "none" if light is None else "lambert",
        "light": None if light is None else " ".join(f"{v:.17g}" for v in light),
        "width": W,
        "height": H,
        "cells": n,
        "active_cells": int(cells.size),
        "degenerate_cells": n_degenerate,
        "nonfinite_cells": n_nonfinite,
        "transparent_cells": n_transparent,
        "segments": int(n_segments),
        **({"clip_planes": clip_given.to_list(), "clipped_cells": n_clipped} if clip is not None else {}),
        "candidates": int(total),
        "bands": len(bands),
        "center": " ".join(f"{v:.17g}" for v in center),
        "unit_length": float(tf.unit_length) if tf is not None else None,
        "render_s": time.perf_counter() - t_start,
    }
    if curved:
        meta.update({"curved_cells": int(sum(len(c[1]) for c in curved)),
                     "active_curved_cells": int(sum(len(cs.box) for cs in curved_sets)),
                     "degenerate_curved_cells": c_counts["degenerate"],
                     "nonfinite_curved_cells": c_counts["nonfinite"],
                     "transparent_curved_cells": c_counts["transparent"], **c_stats})
    if with_surfaces:
        meta.update({"surface_triangles": len(surf), "active_triangles": int(tris.size),
                     "degenerate_triangles": tri_counts["degenerate"],
                     "nonfinite_triangles": tri_counts["nonfinite"],
                     "transparent_triangles": tri_counts["transparent"], "surface_hits": int(n_hits)})
    return EnsembleImage(rgba=rgba, error=np.zeros((H, W, 4), np.float32),
                         depth=depth.reshape(H, W).astype(np.float32), meta=meta)
