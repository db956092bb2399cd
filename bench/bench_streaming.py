"""Streaming PBVR against stored particles (issue 9 §6), in one run, through Blender's api.render.

Data: the demo (assets/demo.vtu, density), bluntfin_tet.vtu (Density) and two jittered
tetrahedral boxes with a smooth field of two Gaussian blobs, ~1.05M (56³ hexahedra × 6) and ~4.4M
(90³ × 6) tetrahedra, generated with numpy and saved as .vtu under /tmp (not in the repository).
TF: viridis, opacity ramp 0 → 0.3 over the field range, unit_length = mesh.default_unit_length().
Camera: ``camera.frame_bounds`` (oblique perspective); the "next frame" camera is the same one
turned by 20° about the vertical axis through the target (same distance: the stored path's
automatic radius, hence its particle cache, stays the same). Shading Lambert, seed 1, automatic
radius on both paths (streaming: half a subpixel at each cell's far side; stored: half a subpixel
at the volume centre, rounded to a power of √2).

Every (data, size, Ls, path) runs in its own child process (a fresh Blender scene; peak memory is
the child's VmHWM, the file reader's own subprocess reported beside it):

- warm-up: a 48-tet box rendered at the same size, Ls and path (GPU context, shader compile);
- first frame: ``api.render`` at Lr = 32 from a fresh scene (streaming: static tables, view tables,
  kernels, 32 repetitions; stored: particle generation, upload, 32 repetitions), wall clock;
- next frame: the turned camera, same data and TF, ``api.render`` again (streaming: new view
  tables; stored: the cached particles, re-uploaded);
- per repetition: the slope of ``meta['render_s']`` between Lr = 8 and Lr = 32 (median of the
  repeats), so fixed costs drop out. Streaming makes its particles per repetition, so its slope is
  everything. For stored particles, "draw only" is that slope with the particles already in memory
  (bench_report's peer-comparison convention) and "with generation" adds the generation time of
  the first frame / 32 (what a repetition costs when particles are not reused).

Then VTK's Bunyk caster (``raycast_linear``, bench/peers_vtk.py, one subprocess per mesh and size)
on the two boxes, for the equal-error estimate: PBVR needs M ≈ 1500 samples per pixel for
Bunyk's RMSE ≈ 0.0037 on such a box (shared/PEERS.md), so a frame at equal error costs about
setup + 1500/Ls² repetitions × the per-repetition time.

Writes bench/results/streaming.{md,json}. Run: ``.venv/bin/python bench/bench_streaming.py``
(about 20–25 min on the 2-core llvmpipe machine; ``--quick`` for a smoke run at 64²/128² on the
small data sets).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import REAL, ROOT, commit, load, machine, machine_text, save, table  # noqa: E402

sys.path.append(os.path.join(os.path.dirname(os.path.abspath(__file__)), "gpu"))  # blob_field only
from blob_field import blobs  # noqa: E402

TMP = "/tmp/pbvr_bench_streaming"
LR_LO, LR_HI = 8, 32
SEED = 1
TURN_DEG = 20.0
EQUAL_ERROR_M = 1500  # samples per pixel for RMSE ≈ 0.0037 on the blob box (PEERS.md)
BUNYK_PEERS_MD = {"box1m": 1.75, "box4m": 3.0}  # s per frame at 256², PEERS.md (RMSE 0.0037)
GPU_BYTES_PER_PARTICLE = 36  # stored path: position, colour, normal (3 × vec3 float32) per vertex
BOXES = {"box1m": 56, "box4m": 90}
# K, the repetitions per streaming dispatch, is min(64, TILE_BUDGET_BYTES / (24 B × subpixels)) in
# addon/render/ensemble.py (256 MiB: tiled images of up to ~11 M subpixels). On llvmpipe the per-repetition
# cost grows steeply with the tiled image (cache misses in the full-image init/colour/accumulate
# passes), and step() keeps one repetition per dispatch once a dispatch takes > 0.125 s while the
# init and colour passes still cover all K tiles: 10–40× slower per repetition at 256²–512² than
# with a small K. The bench caps the tiled image at ~0.5 M subpixels (K = 8 at 256², 2 at 512² or
# 256² Ls 2, 1 at 512² Ls 2: the best of K ∈ {1, 2, 4, 8, 16} measured on the 1M box) by setting
# ensemble.TILE_BUDGET_BYTES in the child, and measures the shipped K beside it.
TILE_BUDGET = 12 << 20


# ---------------------------------------------------------------------------------------------
# meshes
# ---------------------------------------------------------------------------------------------
def box_tets(n: int, jitter: float = 0.15, seed: int = 0):
    """The box [−½, ½]³ cut into n³ hexahedra, 6 tetrahedra each (the conforming split of
    tests/conftest.py's box_tets), interior nodes jittered by ±jitter·h."""
    ax = np.linspace(-0.5, 0.5, n + 1)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    del X, Y, Z
    h = 1.0 / n
    inner = np.all((pts > -0.5 + 1e-9) & (pts < 0.5 - 1e-9), axis=1)
    pts[inner] += np.random.default_rng(seed).uniform(-jitter, jitter, (int(inner.sum()), 3)) * h
    i, j, k = np.meshgrid(*[np.arange(n, dtype=np.int64)] * 3, indexing="ij")
    base = ((i * (n + 1) + j) * (n + 1) + k).ravel()
    del i, j, k
    stride = np.array([(n + 1) ** 2, n + 1, 1], dtype=np.int64)
    offs = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        corner, ids, pos = np.zeros(3, np.int64), [0], [np.zeros(3)]
        for a in perm:
            corner[a] += 1
            ids.append(int(corner @ stride))
            pos.append(corner.astype(float))
        if np.linalg.det(np.array(pos[1:]) - pos[0]) < 0:
            ids[2], ids[3] = ids[3], ids[2]
        offs.append(ids)
    tets = (base[:, None, None] + np.array(offs, np.int64)[None]).reshape(-1, 4)
    e = pts[tets[:, 1:]] - pts[tets[:, :1]]
    neg = np.linalg.det(e) < 0  # jitter ±0.15 h never inverts one; kept as a guard
    tets[neg, 2], tets[neg, 3] = tets[neg, 3], tets[neg, 2].copy()
    return pts, tets


def scene_tf_camera(mesh, field: str, size: int):
    """This benchmark's scene for every data set: TF viridis, opacity 0 → 0.3 over the field's range,
    unit length the mesh's default; camera ``frame_bounds`` at size² (also bench_grid.py's boxes)."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.transfer_function import TransferFunction

    lo, hi = mesh.scalar_field(field).range
    tf = TransferFunction.from_colormap("viridis", (lo, hi), opacity_points=[(lo, 0.0), (hi, 0.3)],
                                        unit_length=mesh.default_unit_length())
    return tf, C.frame_bounds(mesh.bounds, size, size)


def make_box(n: int, log) -> str:
    path = os.path.join(TMP, f"box{n}.vtu")
    if os.path.exists(path):
        return path
    import pyvista as pv

    t0 = time.perf_counter()
    pts, tets = box_tets(n)
    cells = np.column_stack([np.full(len(tets), 4, np.int64), tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(tets), 10, np.uint8), pts)
    grid.point_data["density"] = blobs(pts)
    os.makedirs(TMP, exist_ok=True)
    grid.save(path + ".part.vtu", binary=True)
    os.replace(path + ".part.vtu", path)
    log(f"  made {path}: {len(tets):,} tets, {len(pts):,} points in {time.perf_counter() - t0:.1f} s")
    return path


def datasets(quick: bool, log) -> list[dict]:
    out = [dict(name="demo", path=os.path.join(ROOT, "assets", "demo.vtu"), field="density"),
           dict(name="bluntfin_tet", path=os.path.join(REAL, "bluntfin_tet.vtu"), field="Density")]
    if not quick:
        for name, n in BOXES.items():
            out.append(dict(name=name, path=make_box(n, log), field="density", hexes=n))
    return [d for d in out if os.path.exists(d["path"])]


# ---------------------------------------------------------------------------------------------
# the child: one (data, size, Ls, path)
# ---------------------------------------------------------------------------------------------
def vm_hwm_mib() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def turned(cam, deg: float):
    from pbvr.addon.core import camera as C

    a = math.radians(deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    pos = cam.target + rot @ (cam.position - cam.target)
    return C.Camera("persp", position=pos, target=cam.target, up=[0.0, 0.0, 1.0], fov_deg=cam.fov_deg,
                    width=cam.width, height=cam.height)


def child(spec: dict) -> dict:
    import bpy

    import pbvr
    from pbvr.addon import api
    from pbvr.addon.core.mesh import read_mesh

    pbvr.register()
    from pbvr.addon.render import ensemble

    shipped_budget = ensemble.TILE_BUDGET_BYTES
    if spec.get("tile_budget"):
        ensemble.TILE_BUDGET_BYTES = int(spec["tile_budget"])  # the bench's K cap (see TILE_BUDGET)
    size, ls, want = spec["size"], spec["ls"], spec["path"]
    out = {"data": spec["name"], "size": size, "Ls": ls, "path_asked": want.lower()}

    def scene_for(path, field, cam, center, tf):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        t0 = time.perf_counter()
        api.import_volume(path, field=field, tf=tf, unit_length=tf.unit_length, recenter=True)
        dt = time.perf_counter() - t0
        api.set_scene_camera(scene, cam, offset=center)
        s = scene.pbvr
        s.repetition_level, s.subpixel_level, s.particle_radius, s.seed = LR_HI, ls, 0.0, SEED
        s.shading, s.render_path, s.target_error, s.max_particles = "LAMBERT", want, 0.0, 2_000_000_000
        return scene, dt

    def setup(path, field):
        t0 = time.perf_counter()
        mesh = read_mesh(path)
        read_s = time.perf_counter() - t0
        tf, cam = scene_tf_camera(mesh, field, size)
        return mesh, tf, cam, read_s

    # warm-up: GPU context and kernels, on a tiny box
    wmesh, wtf, wcam, _ = setup(spec["warm_path"], "density")
    scene, _ = scene_for(spec["warm_path"], "density", wcam, wmesh.center, wtf)
    scene.pbvr.repetition_level = 2
    t0 = time.perf_counter()
    api.render(scene)
    out["warmup_s"] = time.perf_counter() - t0
    del wmesh

    mesh, tf, cam, read_s = setup(spec["path_file"], spec["field"])
    out.update({"cells": mesh.n_cells, "points": len(mesh.points), "unit_length": tf.unit_length, "read_s": read_s})
    scene, import_s = scene_for(spec["path_file"], spec["field"], cam, mesh.center, tf)
    out["import_s"] = import_s
    # first frame: everything from the fresh scene
    t0 = time.perf_counter()
    img = api.render(scene)
    first_s = time.perf_counter() - t0
    m = img.meta
    if m["path"] != want.lower():
        raise RuntimeError(f"asked for {want}, got {m['path']}: {m.get('path_reason')}")
    out.update({"path": m["path"], "path_reason": m.get("path_reason"), "first_s": first_s,
                "first_generate_s": m["generate_s"], "first_render_s": m["render_s"], "load_first": load(),
                "radius": m["particle_radius"], "radius_mode": m.get("radius_mode"),
                "particles_lr32": m["particles"], "candidates_lr32": m.get("candidates"),
                "resident_bytes": m.get("resident_bytes"), "repetitions_per_dispatch": m.get("repetitions_per_dispatch"),
                "culled_cells": m.get("culled_cells"), "rgba_mean": float(np.mean(img.rgba[..., 3]))})
    # next frame: the camera turned, same data and TF
    api.set_scene_camera(scene, turned(cam, TURN_DEG), offset=mesh.center)
    t0 = time.perf_counter()
    img = api.render(scene)
    out.update({"next_s": time.perf_counter() - t0, "next_generate_s": img.meta["generate_s"],
                "next_render_s": img.meta["render_s"], "next_radius": img.meta["particle_radius"],
                "load_next": load()})
    out["peak_mib_frames"] = vm_hwm_mib()  # first and next frame (before the Lr = 8 particle set)
    # per repetition: slope between Lr = 8 and 32 (the turned camera)
    runs = {}
    for lr in (LR_LO, LR_HI):
        scene.pbvr.repetition_level = lr
        if want == "STORED" and lr == LR_LO:
            out["generate_s_lr8"] = api.render(scene).meta["generate_s"]  # its own particle set
        rs, walls, loads, cands = [], [], [], []
        for i in range(spec["repeats"]):
            if i >= 2 and sum(walls) > 30.0:
                break  # long renders: the median of two
            t0 = time.perf_counter()
            im = api.render(scene)
            walls.append(time.perf_counter() - t0)
            rs.append(im.meta["render_s"])
            loads.append(load())
            cands.append(im.meta.get("candidates") or im.meta["particles"])
            if want == "STORED":
                assert im.meta["generate_s"] < 0.5 * max(out["first_generate_s"], 0.2), "particles regenerated"
        runs[lr] = {"render_s": rs, "wall_s": walls, "load": loads, "count": cands}
    out["runs"] = runs
    med = {lr: statistics.median(r["render_s"]) for lr, r in runs.items()}
    medw = {lr: statistics.median(r["wall_s"]) for lr, r in runs.items()}
    per_rep = (med[LR_HI] - med[LR_LO]) / (LR_HI - LR_LO)
    out["per_rep_s"] = per_rep
    out["per_rep_wall_s"] = (medw[LR_HI] - medw[LR_LO]) / (LR_HI - LR_LO)
    out["fixed_s"] = med[LR_LO] - LR_LO * per_rep
    out["count_per_rep"] = statistics.median(runs[LR_HI]["count"]) / LR_HI
    if want == "STORED":
        out["gen_per_rep_s"] = out["first_generate_s"] / LR_HI
        out["gen_slope_s"] = (out["first_generate_s"] - out["generate_s_lr8"]) / (LR_HI - LR_LO)
        out["per_rep_with_gen_s"] = out["gen_per_rep_s"] + per_rep
        out["gpu_bytes_per_particle"] = GPU_BYTES_PER_PARTICLE
        out["cpu_bytes_per_particle"] = 40
    else:
        out["bytes_per_cell"] = out["resident_bytes"] / max(out["cells"], 1)
    out["setup_first_s"] = out["first_s"] - out["first_render_s"]  # everything but the repetitions
    out["setup_next_s"] = out["next_s"] - out["next_render_s"]
    if want == "STREAMING" and spec.get("tile_budget"):
        # the shipped K (TILE_BUDGET_BYTES, MAX_TILES), for comparison: slope between Lr = 1 and 3
        ensemble.TILE_BUDGET_BYTES = shipped_budget
        sh = {}
        for lr in (1, 3):
            scene.pbvr.repetition_level = lr
            t0 = time.perf_counter()
            im = api.render(scene)
            sh[lr] = {"render_s": im.meta["render_s"], "wall_s": time.perf_counter() - t0,
                      "K": im.meta.get("repetitions_per_dispatch")}
        out["shipped_K"] = sh[3]["K"]
        out["shipped_per_rep_s"] = (sh[3]["render_s"] - sh[1]["render_s"]) / 2
        out["shipped_runs"] = sh
        ensemble.TILE_BUDGET_BYTES = int(spec["tile_budget"])
    out["peak_mib"] = vm_hwm_mib()
    out["reader_peak_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    out["load"] = max(max(r["load"]) for r in runs.values())
    return out


def run_child(spec: dict, log, timeout: float = 900.0) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"data": spec["name"], "size": spec["size"], "Ls": spec["ls"], "path": spec["path"].lower(),
                "failed": f"timed out after {timeout:.0f} s"}
    res = None
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            res = json.loads(line[7:])
    if proc.returncode != 0 or res is None:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-3:]
        return {"data": spec["name"], "size": spec["size"], "Ls": spec["ls"], "path": spec["path"].lower(),
                "failed": f"exit {proc.returncode}: {' | '.join(tail)}"}
    res["child_s"] = time.perf_counter() - t0
    res["child_maxrss_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0  # running max
    return res


# ---------------------------------------------------------------------------------------------
# Bunyk
# ---------------------------------------------------------------------------------------------
def bunyk(ds: dict, size: int, log) -> dict:
    from pbvr.addon.core.mesh import read_mesh

    mesh = read_mesh(ds["path"])
    tf, cam = scene_tf_camera(mesh, ds["field"], size)
    spec = {"path": ds["path"], "field": ds["field"], "center": mesh.center.tolist(), "camera": cam.to_dict(),
            "width": size, "height": size, "tf": tf.to_paraview(), "tau_linear": {"raycast_linear": True}}
    spec_path = os.path.join(TMP, f"bunyk_{ds['name']}_{size}.json")
    out_path = os.path.join(TMP, f"bunyk_{ds['name']}_{size}.npz")
    with open(spec_path, "w") as f:
        json.dump(spec, f)
    cmd = [sys.executable, os.path.join(ROOT, "bench", "peers_vtk.py"), "--spec", spec_path, "--out", out_path,
           "--peers", "raycast_linear"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"data": ds["name"], "size": size, "failed": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    with open(os.path.splitext(out_path)[0] + ".json") as f:
        r = json.load(f)["raycast_linear"]
    return {"data": ds["name"], "size": size, "cells": mesh.n_cells, "first_s": r.get("first_s"),
            "next_s": r.get("next_s"), "load": r.get("load"), "wall_s": time.perf_counter() - t0,
            **({"failed": r["failed"]} if "failed" in r else {})}


# ---------------------------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------------------------
def pair_rows(rows: list[dict]) -> list[dict]:
    """One row per (data, size, Ls): streaming beside stored."""
    out = []
    keys = []
    for r in rows:
        k = (r["data"], r["size"], r["Ls"])
        if k not in keys:
            keys.append(k)
    for k in keys:
        st = next((r for r in rows if (r["data"], r["size"], r["Ls"]) == k and r.get("path") == "streaming"), None)
        so = next((r for r in rows if (r["data"], r["size"], r["Ls"]) == k and r.get("path") == "stored"), None)
        p = {"data": k[0], "size": f"{k[1]}²", "Ls": k[2]}
        if st and "failed" not in st:
            p.update({"cells": st["cells"], "stream ms/rep": 1e3 * st["per_rep_s"], "K": st.get("repetitions_per_dispatch"),
                      "stream ms/rep (shipped K)": 1e3 * st["shipped_per_rep_s"] if "shipped_per_rep_s" in st else "",
                      "shipped K": st.get("shipped_K", ""),
                      "stream Mcand/rep": st["count_per_rep"] / 1e6,
                      "stream Mcand/s": st["count_per_rep"] / st["per_rep_s"] / 1e6 if st["per_rep_s"] > 0 else math.nan,
                      "stream first s": st["first_s"], "stream next s": st["next_s"],
                      "stream B/cell": st["bytes_per_cell"], "stream peak MiB": st["peak_mib_frames"]})
        elif st:
            p["stream ms/rep"] = "failed"
        if so and "failed" not in so:
            p.update({"cells": so["cells"], "stored ms/rep (with gen)": 1e3 * so["per_rep_with_gen_s"],
                      "stored ms/rep (draw)": 1e3 * so["per_rep_s"], "stored Mpart/rep": so["count_per_rep"] / 1e6,
                      "stored Mpart/s (with gen)": so["count_per_rep"] / so["per_rep_with_gen_s"] / 1e6,
                      "stored first s": so["first_s"], "stored next s": so["next_s"],
                      "stored peak MiB": so["peak_mib_frames"]})
        elif so:
            p["stored ms/rep (with gen)"] = "failed"
        if st and so and "failed" not in st and "failed" not in so and st["per_rep_s"] > 0:
            p["ratio with gen"] = so["per_rep_with_gen_s"] / st["per_rep_s"]
            p["ratio draw"] = so["per_rep_s"] / st["per_rep_s"]
        p["load"] = max([r["load"] for r in (st, so) if r and "load" in r] or [math.nan])
        out.append(p)
    return out


def equal_error_rows(rows: list[dict], bunyks: list[dict]) -> list[dict]:
    out = []
    for r in rows:
        if r.get("path") != "streaming" or "failed" in r or r["data"] not in BOXES:
            continue
        reps = EQUAL_ERROR_M / r["Ls"] ** 2
        setup_first = r["setup_first_s"]  # the frame's wall time less its repetition loop (measured)
        setup_next = r["setup_next_s"]
        t_first = setup_first + reps * r["per_rep_s"]
        t_next = setup_next + reps * r["per_rep_s"]
        b = next((x for x in bunyks if x["data"] == r["data"] and x["size"] == r["size"] and "failed" not in x), None)
        row = {"data": r["data"], "cells": r["cells"], "size": f"{r['size']}²", "Ls": r["Ls"], "Lr": reps,
               "ms/rep": 1e3 * r["per_rep_s"], "setup first s": setup_first, "setup next s": setup_next,
               "PBVR first s": t_first, "PBVR next s": t_next}
        if "shipped_per_rep_s" in r:
            row["PBVR next s (shipped K)"] = setup_next + reps * r["shipped_per_rep_s"]
        if b:
            row.update({"Bunyk first s": b["first_s"], "Bunyk next s": b["next_s"],
                        "speed-up next (Bunyk/PBVR)": b["next_s"] / t_next,
                        "speed-up first": b["first_s"] / t_first})
        if r["size"] == 256 and r["data"] in BUNYK_PEERS_MD:
            row["Bunyk PEERS.md s"] = BUNYK_PEERS_MD[r["data"]]
        out.append(row)
    return out


def markdown(rep: dict) -> str:
    m = rep["machine"]
    pairs = pair_rows(rep["rows"])
    L = [f"# Streaming against stored particles (issue 9 §6)\n",
         f"Machine: {machine_text(m)}; GPU: {rep['gpu']}; Python {m['python']}; "
         f"{m['date']}; commit {rep['commit']}. Load (1-min average) {rep['load_start'][0]:.2f} at the start, "
         f"{rep['load_end'][0]:.2f} at the end, {rep['load_min']:.2f}–{rep['load_max']:.2f} over the rows "
         f"(the machine is shared; per-row loads in the tables); {rep['seconds'] / 60:.1f} min in all.\n",
         "Scene: viridis, opacity ramp 0 → 0.3 over the field range, unit_length = mesh.default_unit_length(), "
         "camera.frame_bounds (oblique perspective, 30°), Lambert shading, seed 1, automatic radius on both paths. "
         f"ms/rep is the slope of `meta['render_s']` between Lr = {LR_LO} and {LR_HI} (median of "
         f"{rep['repeats']} renders each). Stored \"with gen\" = first-frame generation time / {LR_HI} + draw slope "
         "(particles not reused); \"draw\" = particles already in memory. First frame = a fresh scene at Lr = 32 "
         "(warm GPU context: a tiny box was rendered first; the mesh file already read); next frame = the camera "
         f"turned {TURN_DEG:.0f}° (same radius: stored particles reused). Peak MiB = the child process's VmHWM after "
         "both frames (llvmpipe's textures and buffers are host memory, so this holds the GPU side too).\n",
         "## Per repetition, first and next frame\n",
         table(pairs, ["data", "cells", "size", "Ls", "stream ms/rep", "K", "stream ms/rep (shipped K)", "shipped K",
                       "stored ms/rep (with gen)", "stored ms/rep (draw)",
                       "ratio with gen", "ratio draw", "stream Mcand/rep", "stored Mpart/rep", "stream Mcand/s",
                       "stored Mpart/s (with gen)", "load"]), "",
         table(pairs, ["data", "size", "Ls", "stream first s", "stored first s", "stream next s", "stored next s",
                       "stream B/cell", "stream peak MiB", "stored peak MiB"]), ""]
    L.append("Streaming B/cell = `resident_bytes` (static tables: nodes 16 B, cells 16 B, TF; view tables: slots "
             "16 B, guide 4 B per visible cell, blocks) / cells. Stored particles hold 36 B/particle on the GPU "
             "(position, colour, normal) and 40 B/particle on the CPU, for all Lr repetitions: "
             "(36 + 40) × Mpart/rep × Lr.\n")
    L.append("## Detail per run\n")
    det = []
    for r in rep["rows"]:
        if "failed" in r:
            det.append({"data": r["data"], "size": r["size"], "Ls": r["Ls"], "path": r["path"], "note": r["failed"]})
            continue
        det.append({"data": r["data"], "size": r["size"], "Ls": r["Ls"], "path": r["path"], "radius": r["radius"],
                    "ms/rep": 1e3 * r["per_rep_s"], "wall ms/rep": 1e3 * r["per_rep_wall_s"],
                    "fixed s": r["fixed_s"], "gen ms/rep": 1e3 * r["gen_per_rep_s"] if "gen_per_rep_s" in r else "",
                    "gen slope ms/rep": 1e3 * r["gen_slope_s"] if "gen_slope_s" in r else "",
                    "first s": r["first_s"], "first setup s": r["setup_first_s"], "next s": r["next_s"],
                    "next setup s": r["setup_next_s"], "K": r.get("repetitions_per_dispatch") or "",
                    "gen/tables s": r["first_generate_s"],
                    "peak MiB": r["peak_mib"], "reader MiB": r["reader_peak_mib"], "load": r["load"]})
    L.append(table(det, ["data", "size", "Ls", "path", "radius", "ms/rep", "wall ms/rep", "fixed s", "gen ms/rep",
                         "gen slope ms/rep", "first s", "first setup s", "gen/tables s", "next s", "next setup s", "K",
                         "peak MiB",
                         "reader MiB", "load", "note"]))
    L.append("\n\"setup\" = the frame's wall time less `meta['render_s']` (the repetition loop): streaming's static "
             "tables (first frame), view tables, kernel compile and uploads; stored particles' generation (first "
             "frame) and upload. \"gen/tables s\" = `meta['generate_s']` of the first frame (streaming: view tables, "
             "kernels, uploads; stored: particle generation). \"fixed s\" = the "
             "Lr = 8 render less 8 × the slope. \"wall ms/rep\" = the same slope over the whole api.render call. "
             "\"peak MiB\" = VmHWM at the end of the child (stored: the Lr = 8 particle set is cached beside the "
             "Lr = 32 one); \"reader MiB\" = the file reader's subprocess.\n")
    if rep.get("bunyk") or rep.get("equal_error"):
        L.append("## Equal error against VTK's Bunyk caster (the blob boxes)\n")
        L.append(f"PBVR frame at Bunyk's error: M = {EQUAL_ERROR_M} samples per pixel (PEERS.md: RMSE ≈ 0.0037, the "
                 "linear-integrator Bunyk caster's, at 256² on this kind of box), Lr = M/Ls², time = setup + Lr × ms/rep "
                 "(setup = the measured frame's wall time less its repetition loop, `meta['render_s']`; first: static + view "
                 "tables, kernels; next: view tables, kernels). The M = 1500 of PEERS.md was found at 256²; the 512² "
                 "rows assume the same M. "
                 "Bunyk re-measured in this run (`raycast_linear`, bench/peers_vtk.py, same camera and TF; times "
                 "only, the images are not compared here).\n")
        L.append(table(rep["equal_error"], ["data", "cells", "size", "Ls", "Lr", "ms/rep", "setup first s",
                                            "setup next s", "PBVR first s", "PBVR next s", "PBVR next s (shipped K)", "Bunyk first s",
                                            "Bunyk next s", "Bunyk PEERS.md s", "speed-up next (Bunyk/PBVR)",
                                            "speed-up first"]))
        L.append("")
    if rep.get("earlier"):
        e = rep["earlier"]
        L.append(f"## Against an earlier run ({e['commit']}, {e['date']})\n")
        L.append(e.get("what", ""))
        L.append("")
        old = {(r["data"], r["size"], r["Ls"], r["path"]): r for r in e["rows"] if "failed" not in r}
        cmp_rows = []
        for r in rep["rows"]:
            o = old.get((r["data"], r["size"], r["Ls"], r.get("path")))
            if "failed" in r or o is None or r.get("path") != "streaming":
                continue
            cmp_rows.append({"data": r["data"], "size": f"{r['size']}²", "Ls": r["Ls"], "ms/rep now": 1e3 * r["per_rep_s"],
                             "K now": r.get("repetitions_per_dispatch"),
                             "earlier ms/rep (shipped K)": 1e3 * o["shipped_per_rep_s"] if "shipped_per_rep_s" in o else "",
                             "earlier ms/rep (K capped)": 1e3 * o["per_rep_s"], "earlier K capped": o.get("repetitions_per_dispatch"),
                             "first s now": r["first_s"], "earlier first s": o["first_s"], "next s now": r["next_s"],
                             "earlier next s": o["next_s"], "load now": r["load"], "earlier load": o["load"]})
        L.append(table(cmp_rows, ["data", "size", "Ls", "ms/rep now", "K now", "earlier ms/rep (shipped K)",
                                  "earlier ms/rep (K capped)", "earlier K capped", "first s now", "earlier first s",
                                  "next s now", "earlier next s", "load now", "earlier load"]))
        L.append("")
    if rep.get("notes"):
        L.append("## Notes\n")
        L += [f"- {n}" for n in rep["notes"]]
        L.append("")
    if rep.get("findings"):
        L.append("## Findings\n")
        L += [f"- {n}" for n in rep["findings"]]
        L.append("")
    return "\n".join(L)


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description="streaming against stored particles")
    ap.add_argument("--quick", action="store_true", help="smoke run: 64² and 128², demo and bluntfin, 1 repeat")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--data", nargs="*")
    ap.add_argument("--no-bunyk", action="store_true")
    ap.add_argument("--shipped-k", action="store_true", help="streaming with the shipped K only (no cap)")
    ap.add_argument("--skip", nargs="*", default=[], help="data:size:ls cases to leave out (e.g. box4m:512:2)")
    ap.add_argument("--from-json", help="rewrite the Markdown from a streaming.json")
    args = ap.parse_args(argv)
    if args.child:
        res = child(json.loads(args.child))
        print("RESULT " + json.dumps(res, default=float), flush=True)
        return
    if args.from_json:
        with open(args.from_json) as f:
            rep = json.load(f)
        rep["equal_error"] = equal_error_rows(rep["rows"], rep.get("bunyk", []))
        save("streaming", rep, markdown(rep))
        return
    os.makedirs(TMP, exist_ok=True)
    logf = open(os.path.join(TMP, "quick.log" if args.quick else "run.log"), "w")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    t_start = time.perf_counter()
    m0 = machine()
    load_start = list(os.getloadavg())
    log(f"start {m0['date']}, load {os.getloadavg()}, commit {commit()}")
    warm = make_box(2, log)
    data = datasets(args.quick, log)
    if args.data:
        data = [d for d in data if d["name"] in args.data]
    sizes = [64, 128] if args.quick else [256, 512]
    repeats = 1 if args.quick else args.repeats
    rows, notes = [], []
    for ds in data:
        for size in sizes:
            for ls in (1, 2):
                if f"{ds['name']}:{size}:{ls}" in args.skip:
                    notes.append(f"{ds['name']} at {size}², Ls = {ls}: left out (time)")
                    continue
                for path in ("STREAMING", "STORED"):
                    spec = {"name": ds["name"], "path_file": ds["path"], "field": ds["field"], "size": size, "ls": ls,
                            "path": path, "repeats": repeats, "warm_path": warm,
                            "tile_budget": 0 if args.shipped_k else TILE_BUDGET}
                    r = run_child(spec, log)
                    rows.append(r)
                    if "failed" in r:
                        log(f"{ds['name']} {size}² Ls={ls} {path}: FAILED {r['failed']}")
                        continue
                    extra = (f", with gen {1e3 * r['per_rep_with_gen_s']:.1f} ms/rep" if path == "STORED" else
                             f", {r['count_per_rep'] / 1e6:.3f} Mcand/rep, {r['bytes_per_cell']:.1f} B/cell")
                    log(f"{ds['name']} {size}² Ls={ls} {path.lower():9s}: {1e3 * r['per_rep_s']:.1f} ms/rep{extra}; "
                        f"first {r['first_s']:.2f} s, next {r['next_s']:.2f} s, peak {r['peak_mib_frames']:.0f} MiB, "
                        f"load {r['load']} ({r['child_s']:.0f} s)")
    bunyks = []
    if not args.no_bunyk and not args.quick:
        for ds in data:
            if ds["name"] not in BOXES:
                continue
            for size in sizes:
                b = bunyk(ds, size, log)
                bunyks.append(b)
                log(f"Bunyk {ds['name']} {size}²: {b}")
    loads = [r["load"] for r in rows if "load" in r]
    rep = {"machine": m0, "gpu": "llvmpipe (Mesa, OpenGL 4.5 core, through EGL)", "commit": commit(),
           "repeats": repeats, "lr": [LR_LO, LR_HI], "turn_deg": TURN_DEG, "equal_error_M": EQUAL_ERROR_M,
           "rows": rows, "bunyk": bunyks, "notes": notes, "load_start": load_start,
           "load_min": min(loads) if loads else math.nan, "load_max": max(loads) if loads else math.nan}
    rep["equal_error"] = equal_error_rows(rows, bunyks)
    rep["seconds"] = time.perf_counter() - t_start
    rep["load_end"] = list(os.getloadavg())
    log(f"total {rep['seconds']:.0f} s")
    if args.quick:
        save("streaming_quick", rep, markdown(rep), TMP)
        print(markdown(rep))
        return
    save("streaming", rep, markdown(rep))
    print(markdown(rep))


if __name__ == "__main__":
    main()
