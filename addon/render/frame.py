"""One frame of a PBVR render, from the Blender scene to the EnsembleImage: what it needs before its
first repetition (:class:`Frame`: the volumes and their placement, surfaces and lines, clip range,
light, clip objects, and the path, streaming or stored particles), the streaming path's
:class:`~.ensemble.EnsembleRenderer` and the stored path's repetition loop. F12 and the command line
(:mod:`.engine`'s ``render``) and the viewport (:mod:`.viewport`) call it.
"""
from __future__ import annotations

import math
import time

import bpy
import numpy as np

from ..scene import clip_objects, particle_store, camera as scene_camera, volumes
from . import cpu_device, ensemble, gpu_renderer, parts, scene_geometry
from ..core import errors, settings as settings_table, streaming
from ..core.camera import view_seed
from ..core.clipping import filter_particles


def wants_features(scene) -> bool:
    """Whether renders of this scene write the denoiser's passes (the PBVR Denoise setting)."""
    s = getattr(scene, "pbvr", None)
    return bool(getattr(s, "denoise", False))


def render_scene(scene, depsgraph=None, progress=None, cancelled=None, status=None, eye=None, view_index: int = 0):
    """Everything one render does, in a GPU context: the path (streaming or stored particles), the
    GPU loop, the EnsembleImage (its meta says which path was taken and why). ``eye`` and
    ``view_index``: one view of a stereo render (:func:`prepare_frame`)."""
    frame = prepare_frame(scene, depsgraph, eye=eye, view_index=view_index)
    common = dict(progress=progress, cancelled=cancelled, status=status)
    render = _render_streaming if frame.path == "streaming" else _render_stored
    image = render(scene, frame, **common)
    image.meta.update({"path": frame.path, "path_reason": frame.reason, **frame.counts})
    # what of the camera and the render settings the image does not show (reported by the engine)
    image.meta["warnings"] = scene_camera.camera_warnings(scene, depsgraph, image.meta.get("method", "opbr"))
    if frame.lens is not None:
        image.meta["depth_of_field"] = {"aperture_radius": frame.lens.radius, "focus": frame.lens.focus,
                                        "blades": frame.lens.blades}
    if frame.clip:  # world-space half-spaces (n, d): n·x + d ≥ 0 is kept
        image.meta.update({"clip_planes": len(frame.clip), "clip": frame.clip.to_list()})
    image.meta.update(parts.identity(scene, frame))  # first repetition, scene hash: core/merge.py
    if progress:
        progress(1.0)
    return image


class Frame:
    """What a render of one scene through one camera needs before its first repetition: the
    volumes and their placement, the surfaces and lines in view space, the clip range, the light,
    the clip planes and boxes (``clip``: a core.clipping.ClipRegion in world space, empty without
    clip objects), the path (streaming or stored particles) and the render settings (``options``:
    core.settings.Options, read once from the scene). Built by :func:`prepare_frame`."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def prepare_frame(scene, depsgraph=None, cam=None, eye=None, view_index: int = 0) -> Frame:
    """The scene through ``cam`` (default: the scene camera at the render size). ``eye``: the
    (model matrix, shift_x) of the scene camera's view number ``view_index`` in a stereo render (the
    render engine's, scene/camera.camera_from_blender); that view draws its own seed stream
    (core/camera.view_seed: the options' seed)."""
    options = settings_table.options_of(scene.pbvr)
    if view_index:
        options = settings_table.options_of(scene.pbvr, seed=view_seed(options.seed, view_index))
    vols = volumes.volumes(scene)
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    # world space, as this depsgraph evaluates the clip objects; each volume takes it into its own frame
    clip = clip_objects.scene_region(scene, depsgraph)
    # the camera, the sun and the volumes' placement as this depsgraph evaluates them (an animation
    # render moves only the evaluated objects)
    # depth of field (each repetition through its own lens point): renders through the scene camera,
    # with the particle method; not in the viewport's own views
    lens = (scene_camera.lens_from_blender(scene, depsgraph)
            if cam is None and options.method == "opbr" else None)
    cam = cam if cam is not None else scene_camera.camera_from_blender(scene, depsgraph=depsgraph, eye=eye,
                                                                       panorama=True)
    view = cam.view_matrix()
    surfaces, counts = scene_geometry.collect(depsgraph, scene, cam, view, options.subpixel_level)
    if not vols and not surfaces:
        raise errors.PBVRError("nothing to render: import a volume first (PBVR > Import Volume)")
    light_world = scene_camera.light_direction(scene, cam, depsgraph)
    placed = [_placement(obj, scene, cam, light_world, depsgraph) for obj in vols]
    near_far = [nf for _, _, nf in placed]
    for sf in surfaces:
        p = sf.positions @ sf.model_view[:3, :3].T + sf.model_view[:3, 3]  # view space
        depth = -p[:, 2]
        near_far.append((float(depth.min()), float(depth.max())))
    near = min(n for n, _ in near_far)
    far = max(f for _, f in near_far)
    # the camera's clipping range cuts the volumes exactly (two clip half-spaces, only where they
    # cut the scene) and the surfaces by the raster planes
    clip = type(clip).combine([clip, cam.depth_clip(depth_range=(near, far))])
    far = far + 0.01 * abs(far) + 1e-9
    if cam.type == "persp":
        near = max(near - 0.01 * abs(near), far * 1e-5)
    else:  # nothing behind the camera plane is seen, as for the reference's rays (t ≥ 0); a
        # panorama's are distances from the eye
        near = max(near - 0.01 * (far - near), 0.0)
    near, far = cam.clamp_range(near, far)
    path, reason, stream_vols = choose_path(scene, vols, cam)
    return Frame(cam=cam, view=view, near=near, far=far, surfaces=surfaces, light_world=light_world, vols=vols,
                 placed=placed, path=path, reason=reason, stream_vols=stream_vols, counts=counts, clip=clip, lens=lens,
                 options=options, view_index=int(view_index))


def _placement(obj, scene, cam, light_world, depsgraph=None):
    """A volume's object matrix (as ``depsgraph`` evaluates it), the light in its local space, and
    its near/far view depths."""
    m = np.array(scene_camera.evaluated(obj, depsgraph).matrix_world, dtype=np.float64)
    rot = m[:3, :3]
    light_obj = np.linalg.solve(rot, light_world) if abs(np.linalg.det(rot)) > 0 else light_world
    light_obj = light_obj / (np.linalg.norm(light_obj) or 1.0)
    mesh = volumes.volume_mesh(obj.pbvr_volume, scene.frame_current)
    local = mesh.bounds - volumes.volume_center(obj.pbvr_volume, mesh)
    corners = np.array([[local[a][0], local[b][1], local[c][2]] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    world = corners @ m[:3, :3].T + m[:3, 3]
    return m, light_obj, cam.clip_range(np.array([world.min(0), world.max(0)]))


def choose_path(scene, vols, cam=None):
    """("streaming" | "stored", why, streaming tables or None) for the scene's Path setting (and
    the camera: a panoramic one renders on the stored-particle path)."""
    want = scene.pbvr.render_path
    if want == "STORED":
        return "stored", "the Path setting asks for stored particles", None
    if cam is not None and cam.type == "pano":
        if want == "STREAMING":
            raise errors.PBVRError("the streaming path cannot render a panoramic camera: set Path to Stored "
                                   "(or Automatic)")
        return "stored", "a panoramic camera renders on the stored-particle path", None
    tables, why = [], None
    try:
        if len(vols) > streaming.MAX_VOLUMES:
            raise streaming.StreamingUnsupported(f"{len(vols)} volumes (at most {streaming.MAX_VOLUMES} stream together)")
        for obj in vols:
            try:
                tables.append(particle_store.stream_volume_for(obj, scene))
            except streaming.StreamingUnsupported as exc:
                raise streaming.StreamingUnsupported(f"{obj.name}: {exc}") from None
    except streaming.StreamingUnsupported as exc:
        why = str(exc)
    if why is None:
        return "streaming", "every volume has a GPU sampler", tables
    if want == "STREAMING":
        raise errors.PBVRError(f"the streaming path cannot render this scene: {why}")
    return "stored", f"fell back to stored particles: {why}", None


def streaming_renderer(scene, frame: Frame, status=None, features: bool = False):
    """The :class:`ensemble.EnsembleRenderer` of a streaming frame (view tables built, tables
    uploaded), after the candidate budget check; and the seconds that took. ``features``: it also
    averages the denoiser's albedo and normal."""
    o = frame.options
    vols, placed, tables, cam, view = frame.vols, frame.placed, frame.stream_vols, frame.cam, frame.view
    draws = []
    t0 = time.perf_counter()
    if sum(len(t) for t in tables) > streaming.MAX_VOLUMES:
        raise errors.PBVRError(f"{sum(len(t) for t in tables)} volume tables (volumes × kinds of cell) stream at "
                            f"most {streaming.MAX_VOLUMES} at once")
    clip = getattr(frame, "clip", None)
    for obj, (m, light_obj, _), kinds in zip(vols, placed, tables):
        local_clip = clip.transformed(m) if clip else None  # the volume's local frame
        for vol in kinds:  # tetrahedra and trilinear cells of one volume are drawn as two tables
            r = particle_store.radius_setting(obj, scene)
            d = ensemble.StreamDraw(vol, view @ m, light_obj, radius=r, optical_depth_cut=o.optical_depth_cut,
                                    clip=local_clip)
            d.view = cpu_device.view_tables(vol, d.model_view, cam.window, cam.type == "ortho",
                                            cam.width * o.subpixel_level, d.radius,
                                            optical_depth_cut=o.optical_depth_cut, clip=local_clip,
                                            lens=frame.lens)
            draws.append(d)
    expected = sum(d.view.expected_candidates for d in draws)
    budget = o.max_particles or streaming.DEFAULT_CANDIDATE_BUDGET
    lr = o.repetition_level
    if expected * lr > budget:
        raise errors.PBVRError(
            f"about {int(math.ceil(expected * lr)):,} candidates would be drawn ({lr} repetitions), over the "
            f"budget of {budget:,} (Max Particles; the default is a time bound: "
            f"{streaming.DEFAULT_CANDIDATE_BUDGET:,} candidates); raise the particle radius, lower the "
            f"repetition level or the opacity, or raise Max Particles")
    if status:
        status(f"streaming {expected:,.0f} candidates per repetition")
    # the GPU's kernels or the CPU engine (the Device setting or PBVR_DEVICE, cpu_device.py)
    renderer = cpu_device.streaming_renderer(draws, cam, o, frame.surfaces, features, lambda: ensemble.EnsembleRenderer.of(
        draws, cam, frame.near, frame.far, o, surfaces=frame.surfaces, light_view=view[:3, :3] @ frame.light_world,
        features=features, lens=frame.lens), lens=frame.lens)
    return renderer, time.perf_counter() - t0


def _render_streaming(scene, frame: Frame, progress, cancelled, status):
    o = frame.options
    renderer, setup_s = streaming_renderer(scene, frame, status, features=wants_features(scene))
    renderer.first_repetition = o.first_repetition
    draws = renderer.draws
    image, stats = renderer.render(o.repetition_level, o.target_error, o.max_repetitions,
                                   progress=progress, cancelled=cancelled)
    d0 = draws[0] if draws else None
    radius = o.particle_radius if o.particle_radius > 0 else (
        streaming.nominal_radius(d0.view, d0.model_view) if d0 else 0.0)
    image.meta.update(settings_table.meta_of(o, "streaming"))  # the settings as set; what the render did:
    image.meta.update({
        "renderer": "pbvr", "repetition_level": stats.repetitions, "particle_radius": radius,
        "radius_mode": "constant" if o.particle_radius > 0 else "per cell: half a subpixel at its far side",
        "particles": int(round(sum(d.view.expected_particles for d in draws) * stats.repetitions)),
        "particles_counted": "expected (streaming particles are not stored or counted)",
        "candidates": int(stats.particles_drawn), "sampling": renderer.sampling,
        **({"strata": renderer.strata} if renderer.strata else {}),
        "generate_s": setup_s, "render_s": stats.render_s, "per_repetition_s": stats.per_repetition_s,
        "rms_error": stats.rms_error, "reached_target": bool(stats.reached_target),
        "repetitions_per_dispatch": renderer.K, "resident_bytes": renderer.resident_bytes(),
        "culled_cells": int(sum(d.view.n_culled for d in draws)),
        "truncated_cells": int(sum(d.view.n_truncated for d in draws)),
        "clipped_cells": int(sum(d.view.n_clipped for d in draws)),
        "depth": "view z (distance along the camera axis)",
        "method": renderer.method,  # opbr, ipbr or hybrid (I-PBR cells and pairs below)
        "device": renderer.device, "device_reason": renderer.device_reason,
        "ipbr_cells": int(sum(d.ipbr.n_cells for d in draws if d.ipbr is not None)),
        "ipbr_pairs": int(renderer.ipbr.pairs) if renderer.ipbr is not None else 0,
    })
    return image


def _render_stored(scene, frame: Frame, progress, cancelled, status):
    o, vols, placed, clip, cam, view = frame.options, frame.vols, frame.placed, frame.clip, frame.cam, frame.view
    draws, gen_s, n_particles, radii = [], 0.0, 0, []
    lr = o.repetition_level
    for i, (obj, (m, light_obj, _)) in enumerate(zip(vols, placed)):
        if status:
            status(f"particles for {obj.name}")
        p, sampler, dt = particle_store.particles_for(
            obj, scene, cam, first=o.first_repetition, seed=o.seed,
            progress=(lambda f, i=i: progress(0.5 * (i + f) / len(vols))) if progress else None)
        gen_s += dt
        radii.append(p.radius)
        # clipping: the particles outside the region are rejected by position at draw time (the
        # cache and the point cloud keep them all, so a moved clip object costs no generation)
        local_clip = clip.transformed(m) if clip else None
        p = filter_particles(p, local_clip)
        n_particles += p.count

        def more(k, sampler=sampler, seed=o.seed, block=max(8, lr // 2), local_clip=local_clip):
            return filter_particles(sampler.generate(range(k, k + block), seed=seed), local_clip)

        draws.append(gpu_renderer.VolumeDraw(p, view @ m, light_obj, more=more))
        draws[-1].upload(p)
    if not radii:
        radii = [1.0]
    if status:
        status(f"{n_particles:,} particles, rendering")
    t0 = time.perf_counter()
    image, stats = gpu_renderer.render_ensemble(
        draws, cam, frame.near, frame.far, lr, o.subpixel_level, radii[:len(draws)] or radii[0],
        shading=o.shading, target_error=o.target_error, max_repetitions=o.max_repetitions,
        progress=(lambda f: progress(0.5 + 0.5 * f)) if progress else None, cancelled=cancelled,
        surfaces=frame.surfaces, light_view=view[:3, :3] @ frame.light_world, seed=o.seed,
        first_repetition=o.first_repetition, features=wants_features(scene), lens=frame.lens)
    render_s = time.perf_counter() - t0
    image.meta.update(settings_table.meta_of(o, "stored"))  # the settings as set; what the render did:
    image.meta.update({
        "renderer": "pbvr", "repetition_level": stats.repetitions,
        "particle_radius": float(radii[0]), "particle_radii": [float(r) for r in radii],
        "radius_mode": "constant", "particles": int(stats.particles_drawn),
        "sampling": "independent",  # stratified: the streaming path only
        "generate_s": gen_s, "render_s": render_s, "per_repetition_s": stats.per_repetition_s,
        "rms_error": stats.rms_error, "reached_target": bool(stats.reached_target),
        "depth": "view z (distance along the camera axis)",
        "method": "opbr",  # stored particles only (I-PBR runs on the streaming path)
    })
    return image
