"""Speed against error (issue 3 §2–§3): PBVR through Blender and VTK's volume mappers, all measured
against the exact reference renderer, with the same camera, transfer function and image size.

For each data set (a fixed oblique perspective camera, a fixed TF whose colour function has a knot
at every opacity knot, 256² unless stated):

1. the exact reference (``addon/core/reference.py``) at the pixel centres, timed; and, for the
   subpixel levels Ls = 2, 3, the reference at (Ls·256)² box-filtered, which is what PBVR with
   subpixels converges to (the mean over each pixel's Ls×Ls subpixel-centre rays);
2. PBVR: Lr ∈ {1, 2, 4, …, 256} × Ls ∈ {1, 2, 3}, shading NONE. Particles are generated once per Ls
   for the largest Lr (Poisson thinning, ``ParticleSampler.generate``, timed per repetition) and
   the first Lr repetitions handed to the renderer (repetition k has its own random stream, so
   they are bit for bit what ``generate(Lr)`` gives), then rendered through ``api.render``
   (Blender's render pipeline, the PBVR engine, the GPU loop on llvmpipe);
3. the VTK peers (``bench/peers_vtk.py``, in a subprocess per data set), after a camera check and a
   slab calibration of each mapper's opacity convention.

Errors are over RGBA (premultiplied, transparent background), over all pixels and over the covered
pixels (reference alpha > 1e-3): mean absolute, RMSE, max, PSNR = 20 log10(1/RMSE). Fits: the
slope of log RMSE on log M (M = Lr·Ls²), the bias floor b of RMSE² = a/M + b², the seed's cost model
T = Lr(a·n_p + b·w·h·Ls²) (+ a fixed cost), the calibration of the per-pixel standard errors, and
the time PBVR needs to reach each peer's RMSE.

Writes bench/results/report.md, report.json and error_vs_time_<data>.png; intermediate images go
to bench/out/ (not committed). Run: ``.venv/bin/python bench/bench_report.py`` (about 25–35 min on
the 2-core llvmpipe machine; ``--quick`` for a smoke run at 64² and Lr ≤ 8, ``--data NAME`` for one
data set, ``--no-peers`` to skip VTK).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import REAL, RESULTS, ROOT, commit, load, load_span, machine, machine_text, save, table  # noqa: E402

OUT = os.path.join(ROOT, "bench", "out")
SEED = 1
LR_LEVELS = [1, 2, 4, 8, 16, 32, 64, 128, 256]
LS_LEVELS = [1, 2, 3]
SIZE = 256
COVERED = 1e-3  # a pixel is covered when the reference alpha exceeds this
# the sweep's caps (so that the whole report stays under ~40 min on the 2-core llvmpipe machine):
PARTICLE_CAP = 24_000_000  # particles generated per (data set, Ls): Lr stops at the last power of 2 below
RENDER_CAP_S = 40.0  # a render predicted (from the ones before) to take longer than this is skipped
REF_SUPER_CAP_S = 200.0  # a supersampled (Ls·w)² reference predicted to take longer is not made
SEED_A_MS, SEED_B_MS = 9.96e-7, 1.47e-5  # the seed's cost model, ms (PBVR.md §3)
SEED_MEM = (22.0, 6.86)  # bytes per particle, per subpixel
GPU_BYTES_PER_PARTICLE = 36  # position, colour, normal: 3 × vec3 float32 in the vertex buffer
CPU_BYTES_PER_PARTICLE = 40  # Particles arrays: positions, values, colours, normals (float32)
GPU_BYTES_PER_SUBPIXEL = 24  # RGBA32F colour + R32F hit depth + DEPTH32F (gpu_renderer.py since 21ff1f7)
GPU_BYTES_PER_PIXEL = 64  # mean, M2, aux, subpixel variance: 4 × RGBA32F

# name, path, field, colour map, opacity knots (s, α) in data units, unit length (None: the mesh's
# default), camera: view direction and distance factor relative to frame_bounds (oblique, PEERS 3)
CASES = [
    dict(name="demo", path=os.path.join(ROOT, "assets", "demo.vtu"), field="density", colormap="plasma",
         opacity=[(0.05, 0.0), (0.4, 0.25), (1.1, 0.45)], unit=0.1, direction=(0.62, -0.74, 0.36), zoom=0.8),
    dict(name="bluntfin_tet", path=os.path.join(REAL, "bluntfin_tet.vtu"), field="Density", colormap="viridis",
         opacity=[(0.19, 0.0), (1.2, 0.03), (2.5, 0.15), (4.98, 0.5)], unit=None,
         direction=(0.55, -0.72, 0.42), zoom=0.72),
    dict(name="post", path=os.path.join(REAL, "post.vtk"), field="Pressure", colormap="viridis",
         opacity=[(0.355, 0.0), (0.9, 0.08), (1.3, 0.25), (1.65, 0.5)], unit=None,
         direction=(0.48, -0.70, 0.53), zoom=0.8),
    dict(name="hexa", path=os.path.join(REAL, "hexa.vtk"), field="scalars", colormap="viridis",
         opacity=None, unit=None, direction=(0.6, -0.7, 0.39), zoom=0.8, needs_cell_type=12),
]


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------
def error_stats(img: np.ndarray, ref: np.ndarray, covered: np.ndarray) -> dict:
    d = img.astype(np.float64) - ref.astype(np.float64)
    out = {}
    for tag, sel in (("all", np.ones(covered.shape, bool)), ("cov", covered)):
        x = d[sel]
        if x.size == 0:
            continue
        rmse = float(np.sqrt(np.mean(x ** 2)))
        out[f"mae_{tag}"] = float(np.mean(np.abs(x)))
        out[f"rmse_{tag}"] = rmse
        out[f"max_{tag}"] = float(np.max(np.abs(x)))
        out[f"psnr_{tag}"] = 20.0 * math.log10(1.0 / rmse) if rmse > 0 else math.inf
    return out


def t_within(dof: int, k: float = 2.0) -> float:
    """P(|T| ≤ k) for Student's t with ``dof`` degrees of freedom (numerical integration)."""
    if dof <= 0:
        return math.nan
    x = np.linspace(0.0, k, 4001)
    c = math.gamma((dof + 1) / 2) / (math.sqrt(dof * math.pi) * math.gamma(dof / 2))
    pdf = c * (1 + x ** 2 / dof) ** (-(dof + 1) / 2)
    return float(2.0 * np.trapz(pdf, x))


def box(img: np.ndarray, ls: int) -> np.ndarray:
    H, W = img.shape[:2]
    return img.reshape(H // ls, ls, W // ls, ls, -1).astype(np.float64).mean(axis=(1, 3)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# fits
# ---------------------------------------------------------------------------------------------
def fit_slope(M, rmse) -> float:
    M, rmse = np.asarray(M, float), np.asarray(rmse, float)
    ok = (M > 0) & (rmse > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(M[ok]), np.log(rmse[ok]), 1)[0])


def fit_floor(M, rmse) -> tuple[float, float, float]:
    """RMSE² = a/M + b², least squares in relative terms; returns (a, b, b95) with b ≥ 0 and b95 the
    upper end of a 2σ interval of b² (from the fit's residual scatter): a floor below b95 is not
    resolved by this sweep."""
    M, y = np.asarray(M, float), np.asarray(rmse, float) ** 2
    if len(M) < 3:
        return math.nan, math.nan, math.nan
    X = np.column_stack([1.0 / M, np.ones_like(M)]) / y[:, None]
    coef, *_ = np.linalg.lstsq(X, np.ones_like(y), rcond=None)
    a, c = coef
    res = X @ coef - 1.0
    s2 = float(res @ res) / max(len(M) - 2, 1)
    cov = s2 * np.linalg.inv(X.T @ X)
    c_hi = c + 2.0 * math.sqrt(max(cov[1, 1], 0.0))
    if c < 0:  # no floor resolvable: refit with b = 0
        a = float(np.sum((1.0 / M) / y) / np.sum((1.0 / M) ** 2 / y ** 2))
        c = 0.0
    return float(a), float(math.sqrt(c)), float(math.sqrt(max(c_hi, 0.0)))


def fit_cost(rows) -> dict:
    """T_render = c0 + Lr·(a·n_p + b·w·h·Ls²) by relative least squares (with and without c0)."""
    lr = np.array([r["Lr"] for r in rows], float)
    npp = np.array([r["particles"] / r["Lr"] for r in rows], float)
    pix = np.array([r["w"] * r["h"] * r["Ls"] ** 2 for r in rows], float)
    T = np.array([r["render_s"] for r in rows], float)
    out = {}
    for tag, cols in (("with_fixed", [lr * npp, lr * pix, np.ones_like(T)]), ("no_fixed", [lr * npp, lr * pix])):
        A = np.column_stack(cols) / T[:, None]
        coef, *_ = np.linalg.lstsq(A, np.ones_like(T), rcond=None)
        pred = np.column_stack(cols) @ coef
        out[tag] = {"a_ms": coef[0] * 1e3, "b_ms": coef[1] * 1e3,
                    "fixed_s": float(coef[2]) if len(coef) > 2 else 0.0,
                    "rel_rms_residual": float(np.sqrt(np.mean((pred / T - 1) ** 2)))}
    return out


# ---------------------------------------------------------------------------------------------
# the data set set-up
# ---------------------------------------------------------------------------------------------
def case_camera(case, mesh, size):
    from pbvr.addon.core import camera as C

    base = C.frame_bounds(mesh.bounds, size, size, fov_deg=30.0, direction=np.array(case["direction"]))
    pos = base.target + case["zoom"] * (base.position - base.target)
    return C.Camera("persp", position=pos, target=base.target, up=[0.0, 0.0, 1.0], fov_deg=30.0,
                    width=size, height=size)


def case_tf(case, mesh, field):
    from pbvr.addon.core.transfer_function import TransferFunction

    lo, hi = field.range
    pts = case["opacity"] or [(lo, 0.0), (lo + 0.5 * (hi - lo), 0.1), (hi, 0.4)]
    ul = case["unit"] or mesh.default_unit_length()
    tf = TransferFunction.from_colormap(case["colormap"], (lo, hi), opacity_points=pts, unit_length=ul)
    # PEERS trap 2: a colour knot at every opacity knot (same colours: the function is unchanged)
    cx = np.unique(np.concatenate([tf.color_x, tf.opacity_x]))
    return TransferFunction(cx, tf.color(cx), tf.opacity_x, tf.opacity_a, unit_length=ul, name=tf.name)


def reference_image(mesh, field, tf, cam):
    """The exact reference (``render_reference``): exact on every cell type, the non-tetrahedral
    ones integrated on the cells themselves (``reference_cells``), with the renderers' default of
    no shading here (the cases compare unshaded renders)."""
    from pbvr.addon.core.reference import render_reference

    img = render_reference(mesh, field, tf, cam, shading="none")
    img.meta["split"] = "none"
    return img


def slice_particles(p, lr: int):
    from pbvr.addon.core.sampling import Particles

    n = int(p.offsets[lr])
    return Particles(p.positions[:n], p.values[:n], p.colors[:n], p.normals[:n], p.offsets[:lr + 1].copy(),
                     p.radius, p.center, p.seed, 0)


# ---------------------------------------------------------------------------------------------
# PBVR
# ---------------------------------------------------------------------------------------------
def pbvr_sweep(case, mesh, field, tf, cam, refs, lr_levels, ls_levels, log) -> tuple[list, dict]:
    import bpy

    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.sampling import ParticleSampler

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    obj = api.import_volume(case["path"], field=case["field"], tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.shading, s.seed, s.target_error, s.max_particles = "NONE", SEED, 0.0, 0
    mesh_e, field_e, tf_e = api.volume_inputs(obj)  # exactly what the engine will use
    step = getattr(mesh_e, "step", 0)
    center = api.volume_center(obj.pbvr_volume, mesh_e) if hasattr(api, "volume_center") else mesh_e.center
    import inspect

    with_step = "step" in inspect.signature(api.particle_key).parameters

    def key(r, lr, seed):
        return api.particle_key(obj, tf_e, r, lr, seed, step) if with_step else api.particle_key(obj, tf_e, r, lr, seed)

    rows, info = [], {"generation": {}}
    ref_c, covered = refs[1], refs[1][..., 3] > COVERED
    warm = False
    for ls in ls_levels:
        s.subpixel_level = ls
        s.particle_radius = C.quantize_radius(C.auto_radius(cam, mesh.bounds, ls))
        r = float(s.particle_radius)  # float32 property: the radius the engine keys its cache on
        t0 = time.perf_counter()
        sampler = ParticleSampler(mesh_e, field_e, tf_e, r, center=center)
        prep = time.perf_counter() - t0
        per_rep = sampler.expected_per_repetition()
        lr_max = max(l for l in lr_levels if l == lr_levels[0] or l * per_rep <= PARTICLE_CAP)
        stamps = []
        t0 = time.perf_counter()
        parts = sampler.generate(lr_max, seed=SEED, progress=lambda f: stamps.append(time.perf_counter() - t0))
        gen_total = time.perf_counter() - t0
        gen_load = load()
        scale = gen_total / stamps[-1] if stamps and stamps[-1] > 0 else 1.0  # + concatenation, colours
        info["generation"][ls] = {"radius": r, "prepare_s": prep, "expected_per_rep": per_rep, "lr_max": lr_max,
                                  "particles": parts.count, "generate_s": gen_total, "load": gen_load,
                                  "particles_per_s": parts.count / gen_total if gen_total > 0 else math.nan}
        log(f"  Ls={ls}: r={r:.4g}, {per_rep:,.0f} particles/rep expected, Lr ≤ {lr_max}: {parts.count:,} "
            f"particles in {gen_total:.1f} s (load {gen_load})")
        if not warm:  # shaders, GPU context, first-render set-up
            api.STATE.particles.put(key(r, 1, SEED), slice_particles(parts, 1))
            s.repetition_level = 1
            api.render(scene)
            warm = True
        ref_m = refs[ls]
        last = None
        for lr in [l for l in lr_levels if l <= lr_max]:
            if last is not None:
                pred = last["render_s"] * (lr / last["Lr"])
                if pred > RENDER_CAP_S:
                    log(f"    Lr={lr}: skipped (predicted {pred:.0f} s > {RENDER_CAP_S:.0f} s)")
                    info.setdefault("skipped", []).append({"Ls": ls, "Lr": lr, "predicted_s": pred})
                    break
            sub = slice_particles(parts, lr)
            api.STATE.particles.put(key(r, lr, SEED), sub)
            s.repetition_level = lr
            times, loads = [], []
            for rep in range(3):
                img = api.render(scene)
                times.append(img.meta["render_s"])
                loads.append(load())
                if img.meta["render_s"] > 1.0 or rep == 2:
                    break
            path = img.meta.get("path", "stored")
            if path == "stored":  # the streaming path makes its own particles on the GPU, per repetition
                assert img.meta["particles"] == sub.count, (img.meta["particles"], sub.count)
                assert img.meta["generate_s"] < 0.5, "particles were regenerated: the cache key did not match"
            M = lr * ls * ls
            err_c = error_stats(img.rgba, ref_c, covered)
            err_m = error_stats(img.rgba, ref_m, covered)
            d = np.abs(img.rgba.astype(np.float64) - ref_m)[covered]
            se = img.error.astype(np.float64)[covered]
            noise2 = float(np.mean(se ** 2))  # the image's own estimate of its variance
            da = (img.rgba[..., 3].astype(np.float64) - ref_m[..., 3])[covered]
            sa = img.error[..., 3].astype(np.float64)[covered]
            row = {"data": case["name"], "path": path, "Ls": ls, "Lr": lr, "M": M, "w": cam.width, "h": cam.height,
                   "radius": r, "particles": sub.count,
                   "generate_s": (stamps[lr - 1] * scale) if stamps else math.nan,
                   "render_s": float(np.median(times)), "render_runs": len(times), "load": float(np.max(loads)),
                   "per_repetition_s": img.meta["per_repetition_s"],
                   "gpu_bytes": GPU_BYTES_PER_PARTICLE * sub.count + GPU_BYTES_PER_SUBPIXEL * cam.width
                   * cam.height * ls * ls + GPU_BYTES_PER_PIXEL * cam.width * cam.height,
                   "cpu_bytes": CPU_BYTES_PER_PARTICLE * sub.count,
                   **{k + "_c": v for k, v in err_c.items()}, **{k + "_m": v for k, v in err_m.items()},
                   "calib_2se": float(np.mean(d <= 2.0 * se)),
                   "calib_2se_nonzero": float(np.mean((d <= 2.0 * se)[se > 0])) if np.any(se > 0) else math.nan,
                   "zero_se_fraction": float(np.mean(se == 0)),
                   "calib_expected": t_within(lr - 1) if lr >= 2 else math.nan,
                   "noise_rms_est": math.sqrt(noise2),
                   "alpha_bias": float(da.mean()),
                   "alpha_bias_z": float(da.mean() / math.sqrt(np.mean(sa ** 2) / da.size)) if lr >= 2 else math.nan,
                   "bias_rms_est": math.sqrt(max(err_m["rmse_cov"] ** 2 - noise2, 0.0)) if lr >= 8 else math.nan}
            rows.append(row)
            last = row
            log(f"    Lr={lr:3d} M={M:4d}: {sub.count:>10,} particles, render {row['render_s']:.3f} s, "
                f"RMSE cov {err_c['rmse_cov']:.5f} (centre) {err_m['rmse_cov']:.5f} (matched), "
                f"2SE {row['calib_2se']:.3f}, load {row['load']}")
        del parts
        api.STATE.particles.clear()
        # cost only: Lr repetitions with no particles at all (clear + accumulate per repetition)
        from pbvr.addon.core.sampling import Particles

        for lr in [l for l in (16, 64) if l <= max(lr_levels)]:
            empty = Particles(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                              np.zeros((0, 3), np.float32), np.zeros(lr + 1, np.int64), r, center, SEED)
            s.seed = SEED + 1000
            api.STATE.particles.put(key(r, lr, SEED + 1000), empty)
            s.repetition_level = lr
            times = [api.render(scene).meta["render_s"] for _ in range(3)]
            s.seed = SEED
            info.setdefault("cost_rows", []).append({"kind": "empty", "Ls": ls, "Lr": lr, "particles": 0,
                                                     "w": cam.width, "h": cam.height, "radius": r,
                                                     "render_s": float(np.median(times)), "load": load()})
            log(f"    empty Lr={lr}: render {np.median(times):.3f} s")
        api.STATE.particles.clear()
    # cost and unbiasedness for any radius: Ls = 1, Lr = 32, radius × √2 and × 2 (fewer, larger sprites)
    ls = ls_levels[0]
    lr = min(32, max(lr_levels))
    s.subpixel_level = ls
    r0 = C.quantize_radius(C.auto_radius(cam, mesh.bounds, ls))
    for factor in (math.sqrt(2.0), 2.0):
        s.particle_radius = r0 * factor
        r = float(s.particle_radius)
        sampler = ParticleSampler(mesh_e, field_e, tf_e, r, center=center)
        t0 = time.perf_counter()
        parts = sampler.generate(lr, seed=SEED)
        gen = time.perf_counter() - t0
        api.STATE.particles.put(key(r, lr, SEED), parts)
        s.repetition_level = lr
        times = []
        for _ in range(3):
            img = api.render(scene)
            times.append(img.meta["render_s"])
        err_m = error_stats(img.rgba, refs[ls], covered)
        row = {"kind": "radius", "Ls": ls, "Lr": lr, "M": lr * ls * ls, "radius": r, "radius_factor": factor,
               "particles": parts.count, "w": cam.width, "h": cam.height, "generate_s": gen,
               "render_s": float(np.median(times)), "load": load(), "rmse_cov_m": err_m["rmse_cov"]}
        info.setdefault("cost_rows", []).append(row)
        log(f"  radius x{factor:.3g}: {parts.count:,} particles, render {row['render_s']:.3f} s, "
            f"RMSE {err_m['rmse_cov']:.5f}")
        api.STATE.particles.clear()
    return rows, info


# ---------------------------------------------------------------------------------------------
# peers
# ---------------------------------------------------------------------------------------------
def run_peer_check(log) -> dict:
    path = os.path.join(OUT, "peers_check.json")
    cmd = [sys.executable, os.path.join(ROOT, "bench", "peers_vtk.py"), "--check", "--check-out", path]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    log(f"peer checks: {time.perf_counter() - t0:.1f} s")
    with open(path) as f:
        return json.load(f)


def run_peers(case, mesh, tf, cam, ref, tau_linear, log) -> list:
    spec = {"path": case["path"], "field": case["field"], "center": mesh.center.tolist(),
            "camera": cam.to_dict(), "width": cam.width, "height": cam.height,
            "tf": tf.to_paraview(), "tau_linear": tau_linear}
    spec_path = os.path.join(OUT, f"peers_{case['name']}_spec.json")
    out_path = os.path.join(OUT, f"peers_{case['name']}.npz")
    with open(spec_path, "w") as f:
        json.dump(spec, f)
    cmd = [sys.executable, os.path.join(ROOT, "bench", "peers_vtk.py"), "--spec", spec_path, "--out", out_path]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        log(line)
    if proc.returncode != 0:
        log(f"  peers failed (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
        return []
    with open(os.path.splitext(out_path)[0] + ".json") as f:
        res = json.load(f)
    imgs = np.load(out_path)
    covered = ref[..., 3] > COVERED
    rows = []
    from peers_vtk import LABELS

    for name, r in res.items():
        row = {"data": case["name"], "peer": name, "label": LABELS.get(name, name), **r}
        if name in imgs.files:
            row.update(error_stats(imgs[name], ref, covered))
            # PBVR.md §1: alpha must stay in [0, 1] and colours premultiplied (≤ alpha for grey ≤ 1)
            row["alpha_max"] = float(imgs[name][..., 3].max())
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# equal error
# ---------------------------------------------------------------------------------------------
def pbvr_time_model(rows, cost, ls):
    """Render seconds for M at subpixel level ls, from the measured renders: log-log interpolation
    within the sweep, and beyond its largest M, proportional to M from the largest render (the time
    of a frame is linear in M there; the fitted cost model is reported, not used, since a noisy
    machine makes its two coefficients uncertain). Also the generation seconds per repetition."""
    sel = sorted((r for r in rows if r["Ls"] == ls), key=lambda r: r["M"])
    Ms = np.array([r["M"] for r in sel], float)
    Ts = np.array([r["render_s"] for r in sel], float)
    top = sel[-1]
    per_M = top["render_s"] / top["M"]

    def T(M):
        if M >= Ms[-1]:
            return float(per_M * M)
        if M <= Ms[0]:
            return float(Ts[0])
        return float(np.exp(np.interp(np.log(M), np.log(Ms), np.log(Ts))))

    gen = [r["generate_s"] / r["Lr"] for r in sel if r["Lr"] >= 8] or [top["generate_s"] / top["Lr"]]
    return T, float(np.median(gen))


def equal_error(rows, peers, cost, fits, generation=None) -> list:
    out = []
    for p in peers:
        if "rmse_cov" not in p:
            continue
        target = p["rmse_cov"]
        best = None
        for ls, f in fits["per_ls_centre"].items():
            a, b = f["a"], f["b"]
            if not (a > 0) or target <= b:
                continue
            M = a / (target ** 2 - b ** 2)
            T, gen_per_rep = pbvr_time_model(rows, cost, int(ls))
            t = T(M)
            measured = [r for r in rows if r["Ls"] == int(ls)]
            g = (generation or {}).get(ls) or (generation or {}).get(str(ls)) or {}
            cand = {"Ls": int(ls), "M": M, "Lr": M / int(ls) ** 2, "render_s": t,
                    "first_s": t + gen_per_rep * M / int(ls) ** 2 + g.get("prepare_s", 0.0),
                    "extrapolated": bool(M > max(r["M"] for r in measured))}
            if best is None or t < best["render_s"]:
                best = cand
        row = {"data": p["data"], "peer": p["peer"], "label": p["label"], "peer_rmse_cov": target,
               "peer_next_s": p.get("next_s"), "peer_first_s": p.get("first_s")}
        if best is None:
            row["pbvr"] = "unreachable (below PBVR's bias floor at every Ls)"
        else:
            row.update({f"pbvr_{k}": v for k, v in best.items()})
            row["speedup_next"] = p["next_s"] / best["render_s"]
            row["speedup_first"] = p["first_s"] / best["first_s"]
        out.append(row)
    return out


# ---------------------------------------------------------------------------------------------
# the plot
# ---------------------------------------------------------------------------------------------
def plot(case_name, rows, peers, fits, cost, path, size_note):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.2), dpi=110)
    colors = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
    for ls in sorted({r["Ls"] for r in rows}):
        sel = [r for r in rows if r["Ls"] == ls]
        t = [r["render_s"] for r in sel]
        tf_ = [r["render_s"] + r["generate_s"] for r in sel]
        e = [r["rmse_cov_c"] for r in sel]
        ax.loglog(t, e, "o-", color=colors.get(ls), label=f"PBVR Ls={ls} (render, particles in memory)")
        ax.loglog(tf_, e, ":", color=colors.get(ls), alpha=0.6, label=f"PBVR Ls={ls} incl. generation")
        for r in sel:
            if r["Lr"] in (1, 16, 256) or r is sel[-1]:
                ax.annotate(f"{r['Lr']}", (r["render_s"], r["rmse_cov_c"]), fontsize=7,
                            textcoords="offset points", xytext=(3, 3), color=colors.get(ls))
    # the fitted model (RMSE² = a/M + b², cost model) beyond the measured M, to the lowest peer RMSE
    targets = [p["rmse_cov"] for p in peers if "rmse_cov" in p]
    for ls, f in fits["per_ls_centre"].items():
        sel = [r for r in rows if r["Ls"] == int(ls)]
        if not sel or not f["a"] > 0:
            continue
        T, _ = pbvr_time_model(rows, cost, int(ls))
        m0 = max(r["M"] for r in sel)
        m1 = m0 * 4
        if targets and min(targets) > f["b"]:
            m1 = max(m1, min(1e6, 1.2 * f["a"] / (min(targets) ** 2 - f["b"] ** 2)))
        Ms = np.geomspace(m0, m1, 50)
        ax.loglog([T(M) for M in Ms], np.sqrt(f["a"] / Ms + f["b"] ** 2), "--", lw=0.8, color=colors.get(int(ls)),
                  alpha=0.7)
    markers = ["s", "D", "^", "v", "P", "X"]
    for i, p in enumerate([p for p in peers if "rmse_cov" in p]):
        m = markers[i % len(markers)]
        ax.loglog([p["next_s"]], [p["rmse_cov"]], m, color="k", ms=8, label=f"{p['label']} (next frame)")
        ax.loglog([p["first_s"]], [p["rmse_cov"]], m, mfc="none", color="k", ms=8, alpha=0.6)
    ax.axhline(1 / 255, color="grey", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0] * 1.05, 1 / 255 * 1.05, "1/255", fontsize=7, color="grey")
    ax.set_xlabel("seconds per frame (llvmpipe, 2 cores); hollow markers: first frame")
    ax.set_ylabel("RMSE over RGBA, covered pixels, vs exact reference")
    ax.set_title(f"{case_name}: error against time ({size_note}); labels = Lr; dashed = fitted model")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=6.5, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description="PBVR speed against error, with VTK peers")
    ap.add_argument("--quick", action="store_true", help="smoke run: 64², Lr ≤ 8, Ls ≤ 2, no files in results/")
    ap.add_argument("--data", nargs="*", help="only these data sets")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--from-json", help="rewrite the Markdown (and the equal-error rows, plots) from a report.json")
    ap.add_argument("--to-results", action="store_true", help="with --from-json: write into bench/results/")
    ap.add_argument("--compare-json", help="with --from-json: an earlier run's report.json, for a timing-repeatability table")
    args = ap.parse_args(argv)
    if args.from_json:
        os.makedirs(OUT, exist_ok=True)
        with open(args.from_json) as f:
            report = json.load(f)
        for name, c in report["cases"].items():
            if "skipped" in c:
                continue
            c["equal_error"] = equal_error(c["pbvr"], c["peers"], c["cost"], c["fits"], c["pbvr_info"]["generation"])
        if args.compare_json:
            with open(args.compare_json) as f:
                other = json.load(f)
            report["repeatability"] = repeatability(report, other)
            dest = RESULTS if args.to_results else OUT
            plot(name, c["pbvr"], c["peers"], c["fits"], c["cost"], os.path.join(dest, f"error_vs_time_{name}.png"),
                 f"{c['size']}²")
        with open(os.path.join(RESULTS, "report.md") if args.to_results else os.path.join(OUT, "report_from_json.md"),
                  "w") as f:
            f.write(markdown(report))
        if args.to_results:
            with open(os.path.join(RESULTS, "report.json"), "w") as f:
                json.dump(report, f, indent=1, default=float)
        os.makedirs(OUT, exist_ok=True)
        with open(os.path.join(OUT, "readme_summary.md"), "w") as f:
            f.write(readme_summary(report))
        return report
    t_start = time.perf_counter()
    os.makedirs(OUT, exist_ok=True)
    size = 64 if args.quick else SIZE
    lr_levels = [1, 2, 4, 8] if args.quick else LR_LEVELS
    ls_levels = [1, 2] if args.quick else LS_LEVELS
    logf = open(os.path.join(OUT, "report_quick.log" if args.quick else "report.log"), "w")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    import bpy  # noqa: F401

    import pbvr
    from pbvr.addon.core import cells
    from pbvr.addon.core.exr import write_png
    from pbvr.addon.core.mesh import read_mesh
    pbvr.register()
    m0 = machine()
    log(f"start {m0['date']}, load {os.getloadavg()}")
    check = None
    if not args.no_peers:
        check = run_peer_check(log)
    tau_linear = (check or {}).get("slab", {}).get("tau_linear", {})
    report = {"machine": m0, "gpu": "llvmpipe (Mesa, OpenGL 4.5 core, through EGL)", "size": size,
              "lr_levels": lr_levels, "ls_levels": ls_levels, "seed": SEED, "covered_alpha": COVERED,
              "particle_cap": PARTICLE_CAP, "render_cap_s": RENDER_CAP_S, "peer_check": check, "cases": {},
              "load_start": os.getloadavg(), "commit": commit()}
    for case in CASES:
        if args.data and case["name"] not in args.data:
            continue
        if not os.path.exists(case["path"]):
            log(f"{case['name']}: skipped, {case['path']} missing")
            report["cases"][case["name"]] = {"skipped": f"{case['path']} missing"}
            continue
        need = case.get("needs_cell_type")
        if need is not None and need not in cells.REGISTRY:
            why = f"{cells.vtk_type_name(need)} cells are not supported yet"
            log(f"{case['name']}: skipped, {why}")
            report["cases"][case["name"]] = {"skipped": why}
            continue
        t_case = time.perf_counter()
        mesh = read_mesh(case["path"])
        field = mesh.scalar_field(case["field"])
        tf = case_tf(case, mesh, field)
        cam = case_camera(case, mesh, size)
        log(f"{case['name']}: {mesh.n_cells:,} cells, unit length {tf.unit_length:.4g}, load {load()}")
        # the engine rebuilds the TF from Blender properties (float32): use that one everywhere
        import bpy as _bpy
        from pbvr.addon import api

        _bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = api.import_volume(case["path"], field=case["field"], tf=tf, unit_length=tf.unit_length, recenter=True)
        tf = api.volume_inputs(obj)[2]
        refs, ref_info = {}, {}
        for ls in ls_levels:
            if ls > 1:
                pred = ref_info[1]["seconds"] * ls * ls * 1.15
                if pred > REF_SUPER_CAP_S:
                    refs[ls] = refs[1]
                    ref_info[ls] = {"size": size * ls, "skipped": f"predicted {pred:.0f} s > {REF_SUPER_CAP_S:.0f} s: "
                                    "the centre reference stands in for the matched one"}
                    log(f"  reference {size * ls}²: skipped (predicted {pred:.0f} s)")
                    continue
            t0 = time.perf_counter()
            img = reference_image(mesh, field, tf, cam.with_size(size * ls, size * ls))
            dt = time.perf_counter() - t0
            refs[ls] = img.rgba if ls == 1 else box(img.rgba, ls)
            ref_info[ls] = {"size": size * ls, "seconds": dt, "load": load(), "segments": img.meta["segments"],
                            "active_cells": img.meta["active_cells"], "split": img.meta.get("split", "none")}
            log(f"  reference {size * ls}²: {dt:.2f} s (load {load()})")
        covered = refs[1][..., 3] > COVERED
        write_png(os.path.join(OUT, f"reference_{case['name']}.png"), refs[1])
        np.savez_compressed(os.path.join(OUT, f"reference_{case['name']}.npz"), **{f"ls{k}": v for k, v in refs.items()})
        filt = {ls: error_stats(refs[ls], refs[1], covered) for ls in ls_levels
                if ls > 1 and "skipped" not in ref_info[ls]}
        peers = []
        if not args.no_peers:
            peers = run_peers(case, mesh, tf, cam, refs[1], tau_linear, log)
        rows, info = pbvr_sweep(case, mesh, field, tf, cam, refs, lr_levels, ls_levels, log)
        # fits
        fits = {"slope_matched": fit_slope([r["M"] for r in rows], [r["rmse_cov_m"] for r in rows]),
                "slope_centre": fit_slope([r["M"] for r in rows], [r["rmse_cov_c"] for r in rows]),
                "per_ls_matched": {}, "per_ls_centre": {}}
        for ls in ls_levels:
            sel = [r for r in rows if r["Ls"] == ls]
            if len(sel) < 2:
                continue
            for tag, key in (("matched", "rmse_cov_m"), ("centre", "rmse_cov_c")):
                a, b, b95 = fit_floor([r["M"] for r in sel], [r[key] for r in sel])
                fits[f"per_ls_{tag}"][ls] = {"b95": b95,
                    "slope": fit_slope([r["M"] for r in sel], [r[key] for r in sel]),
                    "slope_lr_ge_8": fit_slope([r["M"] for r in sel if r["Lr"] >= 8],
                                               [r[key] for r in sel if r["Lr"] >= 8]),
                    "a": a, "b": b}
        a_all, b_all, b95_all = fit_floor([r["M"] for r in rows], [r["rmse_cov_m"] for r in rows])
        fits["floor_matched_all"] = {"a": a_all, "b": b_all, "b95": b95_all}
        cost = fit_cost(rows + info.get("cost_rows", []))
        cost["sweep_only"] = fit_cost(rows)["with_fixed"]
        eq = equal_error(rows, peers, cost, fits, info["generation"])
        note = f"{size}²"
        if not args.quick:
            os.makedirs(RESULTS, exist_ok=True)
            plot(case["name"], rows, peers, fits, cost, os.path.join(RESULTS, f"error_vs_time_{case['name']}.png"), note)
        report["cases"][case["name"]] = {
            "path": os.path.relpath(case["path"], ROOT), "field": case["field"], "cells": mesh.n_cells,
            "cell_types": {cells.vtk_type_name(t): len(cn) for t, cn in mesh.cells.items()},
            "points": len(mesh.points), "camera": cam.to_dict(), "size": size,
            "tf": {"colormap": case["colormap"], "opacity": [list(map(float, p)) for p in zip(tf.opacity_x, tf.opacity_a)],
                   "unit_length": tf.unit_length, "colour_knots": len(tf.color_x)},
            "covered_fraction": float(covered.mean()), "reference": ref_info, "filter_vs_centre": filt,
            "pbvr": rows, "pbvr_info": info, "peers": peers, "fits": fits, "cost": cost, "equal_error": eq,
            "seconds": time.perf_counter() - t_case}
        log(f"  {case['name']} done in {time.perf_counter() - t_case:.0f} s; slope {fits['slope_matched']:.3f}; "
            f"cost a={cost['with_fixed']['a_ms']:.3g} ms b={cost['with_fixed']['b_ms']:.3g} ms")
    report["seconds"] = time.perf_counter() - t_start
    report["load_end"] = os.getloadavg()
    log(f"total {report['seconds']:.0f} s")
    if args.quick:
        save("report_quick", report, markdown(report), OUT)
        return report
    os.makedirs(RESULTS, exist_ok=True)
    if args.data and os.path.exists(os.path.join(RESULTS, "report.json")):
        # a rerun of some data sets: merged into the committed report, each case keeping the
        # commit, date and load of its own run
        with open(os.path.join(RESULTS, "report.json")) as f:
            full = json.load(f)
        for name, c in report["cases"].items():
            c["rerun"] = {"commit": report["commit"], "date": report["machine"].get("date"),
                          "load_start": report["load_start"], "seconds": c.get("seconds")}
            full["cases"][name] = c
        full.setdefault("reruns", []).append({"data": list(args.data), "commit": report["commit"],
                                              "date": report["machine"].get("date")})
        report = full
    with open(os.path.join(RESULTS, "report.json"), "w") as f:
        json.dump(report, f, indent=1, default=float)
    with open(os.path.join(RESULTS, "report.md"), "w") as f:
        f.write(markdown(report))
    with open(os.path.join(OUT, "readme_summary.md"), "w") as f:
        f.write(readme_summary(report))
    return report


# ---------------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------------
def _g(v, fmt="{:.3g}"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v) if isinstance(v, (int, float)) else str(v)


def markdown(rep: dict) -> str:
    m = rep["machine"]
    L = []
    L.append("# Speed against error: PBVR and VTK's unstructured volume mappers vs the exact reference\n")
    L.append(f"Machine: {machine_text(m)}, no GPU: every renderer draws on "
             f"{rep['gpu']} (Blender 5.0.1 as a module for PBVR, VTK 9.7.2 for the peers); Python {m['python']}. "
             f"Run {m['date']}, {rep['seconds'] / 60:.1f} min in all; load average (1/5/15 min) "
             f"{load_span(rep)} (every timing's load is in "
             f"report.json). Code measured: commit {rep.get('commit', 'unknown')}. "
             "Reproduce: `.venv/bin/python bench/bench_report.py`.\n")
    L.append(_method(rep))
    chk = rep.get("peer_check")
    if chk:
        L.append(_checks(chk))
    for name, c in rep["cases"].items():
        L.append(f"\n## {name}\n")
        if "skipped" in c:
            L.append(f"Skipped: {c['skipped']}.\n")
            continue
        L.append(_case(name, c, rep))
    L.append(_summary(rep))
    L.append(_findings(rep))
    L.append(_denoised())
    L.append(_methods_and_sampling())
    L.append(_grid())
    if rep.get("repeatability", {}).get("rows"):
        rp = rep["repeatability"]
        r = [x["ratio"] for x in rp["rows"]]
        L.append("## How repeatable the times are\n")
        L.append(f"The same configurations in an earlier full run ({rp['earlier']}, with a lower particle cap), on "
                 f"the same shared machine: this run / earlier = ×{min(r):.2f} … ×{max(r):.2f}, median "
                 f"×{float(np.median(r)):.2f}. Other people's jobs load the 2 cores (load 2–5 during both runs) and "
                 "llvmpipe renders on all cores, so every time here, PBVR's and the peers', is uncertain by a factor "
                 "of 2 typically and up to ~10 at worst, and the equal-error ratios above inherit that (more so "
                 "when PBVR and a peer ran at different loads). Errors are not affected: they are deterministic "
                 "for a seed.\n")
        L.append(table(rp["rows"], ["data", "what", "this run s", "load", "earlier run s", "earlier load", "ratio"]) + "\n")
    return "\n".join(L) + "\n"


def _results_json(name: str) -> dict | None:
    """A committed results file of another benchmark (bench/results/NAME), or None without it."""
    path = os.path.join(RESULTS, name)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _denoised() -> str:
    """Denoised renders next to the raw ones (issue 13 §2), from ``bench/results/denoise.json``
    (measured by ``bench/bench_denoise.py``, its own run: commit and load are in denoise.md)."""
    d = _results_json("denoise.json")
    if d is None:
        return ""
    L = ["\n## Denoised renders against the exact reference\n",
         f"From `bench/bench_denoise.py` (its own run: commit {d['commit'][:10]}, {d['machine']['date']}; details and "
         f"feature-pixel errors in [denoise.md](denoise.md)): {d['size']}², Ls = {d['ls']}, the engine's Denoising "
         "Albedo/Normal passes through the compositor's Denoise node (OpenImageDenoise). RMSE over premultiplied RGB "
         "against the exact reference, bias included; *feat*: pixels where the reference changes sharply (edges, "
         "thin shells, colour steps). Denoising is biased: its error stops falling as M grows, while the raw "
         "render's falls as M^-1/2.\n"]
    rows = []
    for name, c in d["cases"].items():
        for r in c["rows"]:
            rows.append({"data": name, "M": r["M"], "raw RMSE": f"{r['raw_all']:.4f}", "denoised RMSE": f"{r['den_all']:.4f}",
                         "denoised/raw": f"{r['ratio_all']:.2f}", "denoised/raw, feat": f"{r['ratio_feat']:.2f}"})
    L.append(table(rows, list(rows[0])) + "\n")
    return "\n".join(L)


def _methods_and_sampling() -> str:
    """O-PBR, I-PBR and the hybrid, independent and stratified repetitions (issue 12 §5), from
    ``bench/results/methods.json`` and ``sampling.json`` (their own runs: bench_methods.py and
    bench_sampling.py; commit, load and every row in methods.md and sampling.md)."""
    out = []
    d = _results_json("methods.json")
    if d is not None:
        out += ["\n## Methods: O-PBR, I-PBR and the hybrid\n",
                f"From `bench/bench_methods.py` (its own run: commit {d['commit'][:10]}, {d['machine'].get('date', '')}; "
                f"every row in [methods.md](methods.md)): {d['size']}², Ls = {d['ls']}, the streaming renderer on "
                "llvmpipe. *RMSE·√M* and *bias z* at the largest Lr made; *s at RMSE e*: seconds per frame at the "
                "errors named (e: O-PBR's own RMSE at the largest Lr), from each method's fit RMSE² = a/M + b² (–: below its bias floor b). Equal work gives times up to ±50% apart here (a loaded 2-core machine): only the large ratios mean something.\n"]
        rows = []
        for name, c in d["cases"].items():
            for meth, m in c["methods"].items():
                last = m["rows"][-1]
                row = {"data": name, "method": meth, "Lr": last["lr"], "RMSE·√M": f"{last['rmse_sqrt_m']:.3f}",
                       "slope": f"{m['slope']:.3f}", "bias z": f"{last['bias_z']:.2f}",
                       "bias floor": f"{m.get('bias_floor', 0.0):.4f}", "I-PBR cells": m.get("ipbr_cells", 0)}
                at = list(m.get("at_equal_error_s", {}).items())
                for label, (e, t) in zip(("s at O-PBR's RMSE (e)", "s at RMSE 0.01"), at):
                    row[label] = f"{_g(t)} (e {e})" if label.endswith("(e)") else _g(t)
                rows.append(row)
        out.append(table(rows, list(dict.fromkeys(k for r in rows for k in r))) + "\n")
    d = _results_json("sampling.json")
    if d is not None:
        out += ["\n## Sampling: independent and stratified repetitions\n",
                f"From `bench/bench_sampling.py` (its own run: commit {d['commit'][:10]}, {d.get('started', '')}; every "
                f"row in [sampling.md](sampling.md)): {d['size']}², groups of G = {d['strata']}, the same seed. "
                "Stratified/independent RMSE at equal M over Lr × Ls, and the fitted slopes.\n"]
        rows = []
        for name, c in d["cases"].items():
            r = [x["rmse_ratio"] for x in c["ratios"]]
            row = {"data": name, "RMSE ratio, least": f"{min(r):.3f}", "RMSE ratio, largest": f"{max(r):.3f}"}
            for key, fit in c["fits"].items():
                row[f"slope {key}"] = f"{fit['slope_all']:.3f}"
            rows.append(row)
        out.append(table(rows, list(dict.fromkeys(k for r in rows for k in r))) + "\n")
    return "\n".join(out)


def _grid() -> str:
    """Method × sampling on every data set (issue 12 §5), from ``bench/results/grid.json``
    (bench_grid.py's own run; its summary rows, every render in grid.md)."""
    d = _results_json("grid.json")
    if d is None:
        return ""
    import bench_grid

    sizes = ", ".join(f"{n} {c['size']}²" for n, c in d["cases"].items())
    L = ["\n## Method × sampling on every data set\n",
         f"From `bench/bench_grid.py` (its own run: commit {d['commit'][:10]}, {d.get('started', '')}, "
         f"{d['minutes']:.0f} min; every render, fit and left-out render in [grid.md](grid.md)): {sizes}; M ∈ "
         f"{d['m_levels']}; {len(d['configs'])} configurations ({'; '.join(d['configs'])}). Per data set the best "
         "exact method (I-PBR) by RMSE·√M at M ≥ 256, the goal RMSE·√M ≤ 0.12 with |z| < 3, and seconds per "
         "frame at the Bunyk caster's RMSE (its 256² error, applied to this smaller image) from the fit "
         "RMSE² = a/M + b², against plain O-PBR on the same streaming path (goal ≥ 2× faster).\n"]
    for a in d.get("added_runs", []):
        L.append(f"{', '.join(a['added'])}: added by a later run (commit {a['commit'][:10]}, {a['started']}, "
                 f"{a['minutes']:.0f} min; `bench_grid.py --add`).\n")
    rows = bench_grid.summary_rows(d)
    L.append(table(rows, list(dict.fromkeys(k for r in rows for k in r))) + "\n")
    return "\n".join(L)


def _method(rep):
    return (
        "## Method\n\n"
        f"- Image {rep['size']}², a fixed oblique perspective camera per data set (fov 30° along the width, "
        "looking at the box centre from a direction off every mesh axis), a fixed transfer function whose "
        "colour function has a knot at every opacity knot; α is the opacity of a slab of `unit_length` "
        "(τ = −ln(1 − α)/u), premultiplied RGBA over a transparent background, shading off.\n"
        "- Reference: `render_reference` (exact emission–absorption per pixel-centre ray). PBVR with Ls > 1 "
        "converges to the mean over the Ls×Ls subpixel-centre rays, i.e. to the reference rendered at "
        "(Ls·w)² and box-filtered: errors are given against both, *centre* (the one reference every "
        "renderer is judged by, as a user sees it) and *matched* (isolates PBVR's own noise and bias).\n"
        f"- PBVR: seed {rep['seed']}, Lr ∈ {rep['lr_levels']}, Ls ∈ {rep['ls_levels']}, automatic radius (half a "
        "subpixel at the volume centre, rounded to a power of √2). Particles are generated once per Ls for "
        f"the largest Lr, capped where Lr·n_p would exceed {rep['particle_cap']:,} particles, and a render "
        f"predicted to exceed {rep['render_cap_s']:.0f} s is skipped (both listed per data set). Render "
        "time is `img.meta['render_s']` of `api.render` (particles already in memory: the GPU loop, shader "
        "set-up and read-back), median of up to 3 runs when a run takes < 1 s; generation time is the "
        "cumulative time of the first Lr repetitions of `ParticleSampler.generate`.\n"
        f"- Errors over RGBA, over all pixels and over the covered pixels (reference alpha > {rep['covered_alpha']:g}); "
        "PSNR = 20 log10(1/RMSE). Calibration: the fraction of covered pixel channels with |PBVR − matched "
        "reference| ≤ 2 estimated standard errors, next to P(|t| ≤ 2) for Student's t with Lr − 1 degrees "
        "of freedom (the standard error comes from Lr repetitions; 95.4% only for large Lr).\n"
        "- Memory: GPU bytes = 36 per particle (3 × vec3 float32) + 24 per subpixel (RGBA32F colour, R32F "
        "hit depth, DEPTH32F) + 64 per pixel (4 RGBA32F accumulation images); CPU 40 bytes per particle. The seed's "
        "model: 22.0 n_p + 6.86 w h Ls² bytes.\n")


def _checks(chk):
    L = ["## Checks of the peers\n"]
    cc = chk["camera_check"]
    L.append(f"**Camera.** Four small opaque cubes at off-centre points, a {cc['width']}×{cc['height']} "
             f"(non-square) oblique perspective view, fov {cc['fov_deg']}° along the width: the alpha-weighted "
             "centroid of the covered pixels against the analytic projection of each cube centre (pixels; "
             "rows down, columns right).\n")
    rows = [{"renderer": k, "mean Δrow": v["mean_drow"], "mean Δcol": v["mean_dcol"], "max |Δ| px": v["max_px"]}
            for k, v in cc["offsets"].items()]
    L.append(table(rows, ["renderer", "mean Δrow", "mean Δcol", "max |Δ| px"]) + "\n")
    L.append("The reference and a plain VTK surface render of the cube agree with the analytic projection "
             "(a cube's centroid is not exactly its projected centre: ~0.1 px), so the camera conversion "
             "(position, focal point, view up, vertical view angle 2·atan(tan(fov/2)·h/w)) is exact; "
             "an offset of a mapper beyond that is the mapper's own pixel convention.\n")
    sl = chk["slab"]
    L.append(f"**Opacity convention.** A jittered tetrahedral slab of constant α (u = {sl['unit_length']}), oblique "
             "view; median ratio of each mapper's optical depth −ln(1 − A) to the reference's over the pixels "
             "whose rays cross top and bottom: 1 means τ = −ln(1 − α)/u, "
             + ", ".join(f"{v:.3f} at α = {k}" for k, v in sl["tau_linear_prediction"].items())
             + " means τ = α/u. Mappers found to use τ = α/u get α' = −ln(1 − α) on 16× subdivided knots "
             "(the *corrected* column is the same slab rendered that way).\n")
    rows = []
    for name, p in sl["peers"].items():
        row = {"mapper": name, "τ = α/u?": "yes" if p["tau_linear"] else "no"}
        for a, v in p["raw"].items():
            row[f"raw α={a}"] = v["od_ratio"]
            if "corrected" in p:
                row[f"corrected α={a}"] = p["corrected"][a]["od_ratio"]
            row[f"rgb/A/c α={a}"] = " ".join(f"{x:.3f}" for x in v["rgb_over_a"])
        rows.append(row)
    cols = list(rows[0].keys()) if rows else []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    L.append(table(rows, cols) + "\n")
    return "\n".join(L)


def _cells(c) -> str:
    types = c.get("cell_types") or {"TETRA": c["cells"]}
    names = {"TETRA": "tetrahedra", "HEXAHEDRON": "hexahedra"}
    return ", ".join(f"{n:,} {names.get(t, t + ' cells')}" for t, n in types.items())


def _case(name, c, rep):
    L = []
    cam = c["camera"]
    L.append(f"`{c['path']}`, field {c['field']}, {_cells(c)}, {c['points']:,} points. Camera "
             f"position {np.round(cam['position'], 3).tolist()}, target {np.round(cam['target'], 3).tolist()}, "
             f"up z, fov {cam['fov_deg']}°; {c['size']}², {100 * c['covered_fraction']:.1f}% of the pixels covered. "
             f"TF: {c['tf']['colormap']} ({c['tf']['colour_knots']} colour knots), opacity knots (s, α) "
             + ", ".join(f"({x:.4g}, {a:.3g})" for x, a in c["tf"]["opacity"])
             + f", unit length {c['tf']['unit_length']:.4g}.\n")
    ref = c["reference"]
    if any(v.get("split", "none") != "none" for v in ref.values()):
        L.append("**The reference here is not exact for PBVR's field**: the reference renderer has no split of its "
                 "own for these cells, so they were split into tetrahedra by `cells.tetrahedralize` and the reference "
                 "integrates that piecewise-linear field exactly, while PBVR samples the cells' own (trilinear) "
                 "interpolation. Their difference appears below as a bias floor that is the reference's, not PBVR's.\n")
    L.append("Reference: " + "; ".join(f"{v['size']}² in {v['seconds']:.2f} s (load {v['load']})" if "seconds" in v
                                       else f"{v['size']}² not made ({v['skipped']})" for v in ref.values())
             + ". The box filter's own effect (the matched references against the centre one, covered pixels): "
             + "; ".join(f"Ls = {ls}: RMSE {v['rmse_cov']:.2e}, max {v['max_cov']:.2e}"
                         for ls, v in c["filter_vs_centre"].items()) + ".\n")
    info = c["pbvr_info"]
    L.append("Particle generation (Poisson thinning, one process): " + "; ".join(
        f"Ls = {ls}: r = {g['radius']:.4g}, {g['expected_per_rep']:,.0f} particles/repetition, Lr ≤ {g['lr_max']} "
        f"({g['particles']:,} particles in {g['generate_s']:.1f} s, {g['particles_per_s'] / 1e6:.2f} M/s)"
        for ls, g in info["generation"].items()) + ".")
    if info.get("skipped"):
        L.append(" Skipped as too slow: " + ", ".join(f"Ls = {s['Ls']} Lr = {s['Lr']} (~{s['predicted_s']:.0f} s)"
                                                      for s in info["skipped"]) + ".")
    L.append("\n")
    rows, rows2 = [], []
    for r in c["pbvr"]:
        rows.append({"Ls": r["Ls"], "Lr": r["Lr"], "M": r["M"], "particles": r["particles"],
                     "gen s": r["generate_s"], "render s": r["render_s"], "load": r["load"],
                     "ms/rep": 1e3 * r["render_s"] / r["Lr"],
                     "GPU MB": r["gpu_bytes"] / 1e6, "CPU MB": r["cpu_bytes"] / 1e6,
                     "seed model MB": (SEED_MEM[0] * r["particles"] / r["Lr"]
                                       + SEED_MEM[1] * r["w"] * r["h"] * r["Ls"] ** 2) / 1e6})
        rows2.append({"Ls": r["Ls"], "Lr": r["Lr"], "M": r["M"],
                      "MAE": r["mae_cov_c"], "RMSE": r["rmse_cov_c"], "max": r["max_cov_c"], "PSNR": r["psnr_cov_c"],
                      "RMSE all px": r["rmse_all_c"], "PSNR all px": r["psnr_all_c"],
                      "RMSE matched": r["rmse_cov_m"], "RMSE·√M": r["rmse_cov_m"] * math.sqrt(r["M"]),
                      "bias est.": r["bias_rms_est"], "mean Δα": r["alpha_bias"], "z(Δα)": r["alpha_bias_z"],
                      "≤2SE": r["calib_2se"], "≤2SE (se>0)": r["calib_2se_nonzero"], "se=0": r["zero_se_fraction"],
                      "t-expected": r["calib_expected"]})
    L.append("PBVR, time and memory (*seed model MB* = 22.0 n_p + 6.86 w h Ls², n_p the particles of one "
             "repetition, against this renderer's GPU MB for all Lr repetitions resident):\n")
    L.append(table(rows, list(rows[0].keys())) + "\n")
    L.append("PBVR, error (covered pixels against the centre reference unless marked; *matched* = against the "
             "box-filtered reference; *bias est.* = √(RMSE matched² − mean estimated variance), Lr ≥ 8; *mean Δα* "
             "= mean signed alpha error against the matched reference and *z* its size in standard errors of that "
             "mean (|z| ≫ 3: a bias in alpha); *se=0*: fraction of covered pixel channels whose estimated standard "
             "error is 0 (every repetition gave the same value, typically all missed), which count as outside 2 SE "
             "whenever the reference differs):\n")
    L.append(table(rows2, list(rows2[0].keys())) + "\n")
    f = c["fits"]
    L.append(f"**Convergence.** Slope of log RMSE on log M over all (Lr, Ls): {f['slope_matched']:.3f} against the "
             f"matched references, {f['slope_centre']:.3f} against the centre one. Per Ls, RMSE² = a/M + b² "
             "(b = the bias floor as M → ∞):\n")
    rows = []
    for ls in f["per_ls_matched"]:
        fm, fc = f["per_ls_matched"][ls], f["per_ls_centre"][ls]
        rows.append({"Ls": ls, "slope (matched)": fm["slope"], "slope Lr≥8": fm["slope_lr_ge_8"],
                     "√a (matched)": math.sqrt(fm["a"]) if fm["a"] > 0 else math.nan, "b floor (matched)": fm["b"],
                     "b 2σ upper": fm.get("b95", math.nan),
                     "slope (centre)": fc["slope"], "b floor (centre)": fc["b"]})
    L.append(table(rows, list(rows[0].keys())) + "\n")
    co = c["cost"]
    L.append(f"**Cost model** T_render = c0 + Lr (a·n_p + b·w·h·Ls²), relative least squares over the sweep: "
             f"a = {co['with_fixed']['a_ms']:.3g} ms/particle, b = {co['with_fixed']['b_ms']:.3g} ms/subpixel, "
             f"c0 = {co['with_fixed']['fixed_s']:.3g} s (relative rms residual {co['with_fixed']['rel_rms_residual']:.2f}); "
             f"without c0: a = {co['no_fixed']['a_ms']:.3g}, b = {co['no_fixed']['b_ms']:.3g} ms (residual "
             f"{co['no_fixed']['rel_rms_residual']:.2f}). The seed's: a = {SEED_A_MS} ms, b = {SEED_B_MS} ms "
             "(a real GPU; here llvmpipe on 2 CPU cores). Within the sweep the automatic radius makes n_p ∝ Ls², "
             "so n_p and w·h·Ls² are collinear; the fit also uses renders with no particles (b alone) and "
             f"renders at 1.41× and 2× the radius (n_p alone); the sweep alone gives a = {co['sweep_only']['a_ms']:.3g}, "
             f"b = {co['sweep_only']['b_ms']:.3g} ms. Those extra renders:\n")
    extra = [{"kind": r["kind"], "Ls": r["Ls"], "Lr": r["Lr"], "radius": r["radius"], "particles": r["particles"],
              "render s": r["render_s"], "load": r["load"], "ms/rep": 1e3 * r["render_s"] / r["Lr"],
              "RMSE matched": r.get("rmse_cov_m", math.nan)} for r in c["pbvr_info"].get("cost_rows", [])]
    if extra:
        L.append(table(extra, list(extra[0].keys())) + "\n")
    if c["peers"]:
        rows = []
        for p in c["peers"]:
            if "rmse_cov" not in p:
                rows.append({"peer": p["label"], "first s": p.get("skipped") or p.get("failed", "–")})
                continue
            rows.append({"peer": p["label"], "first s": p["first_s"], "next s": p["next_s"], "load": p["load"],
                         "MAE": p["mae_cov"], "RMSE": p["rmse_cov"], "max": p["max_cov"], "PSNR": p["psnr_cov"],
                         "RMSE all px": p["rmse_all"], "1st-frame Δrms": p["first_frame_rms_change"]})
        L.append("VTK peers (same reference, covered pixels; *next* = a second frame of the same view; the "
                 "error is of the second frame; *1st-frame Δrms* = how much the first frame differed):\n")
        L.append(table(rows, ["peer", "first s", "next s", "load", "MAE", "RMSE", "max", "PSNR", "RMSE all px",
                              "1st-frame Δrms"]) + "\n")
    if c["equal_error"]:
        rows = []
        for e in c["equal_error"]:
            if "pbvr_M" not in e:
                rows.append({"peer": e["label"], "peer RMSE": e["peer_rmse_cov"], "PBVR": e["pbvr"]})
                continue
            rows.append({"peer": e["label"], "peer RMSE": e["peer_rmse_cov"], "peer next s": e["peer_next_s"],
                         "PBVR Ls": e["pbvr_Ls"], "PBVR M": e["pbvr_M"],
                         "PBVR render s": e["pbvr_render_s"], "PBVR first s": e["pbvr_first_s"],
                         "next: peer/PBVR": e["speedup_next"], "first: peer/PBVR": e["speedup_first"],
                         "extrapolated": "yes" if e["pbvr_extrapolated"] else "no"})
        L.append("**At equal error** (PBVR's M for the peer's RMSE from RMSE² = a/M + b² fitted against the centre "
                 "reference; its render time interpolated between the measured renders, or beyond the largest one "
                 "proportional to M from it; *first* adds the sampler's preparation and generation at the measured "
                 "seconds per repetition; the "
                 "cheapest Ls; ratio > 1: PBVR faster):\n")
        L.append(table(rows, list(dict.fromkeys(k for r in rows for k in r))) + "\n")
    L.append(f"![error against time](error_vs_time_{name}.png)\n")
    return "\n".join(L)


def readme_summary(rep) -> str:
    """The short table for README.md's "Speed against error" section (pasted by hand)."""
    rows = []
    for name, c in rep["cases"].items():
        if "skipped" in c:
            rows.append({"data": name, "cells": "–", "reference s": "–", "PBVR slope": "skipped: " + c["skipped"]})
            continue
        f = c["fits"]
        big = [r for r in c["pbvr"] if r["Lr"] >= 32]
        row = {"data": name, "cells": _cells(c), "reference s": next(iter(c["reference"].values()))["seconds"],
               "PBVR slope": f["slope_matched"],
               "RMSE·√M": float(np.median([r["rmse_cov_m"] * math.sqrt(r["M"]) for r in c["pbvr"]])),
               "bias floor": max(v["b"] for v in f["per_ls_matched"].values()),
               "≤2SE, Lr≥32": float(np.mean([r["calib_2se_nonzero"] for r in big])) if big else math.nan}
        eq = [e for e in c["equal_error"] if "pbvr_M" in e]
        if eq:
            best = min(eq, key=lambda e: e["peer_rmse_cov"])
            fastest = min(eq, key=lambda e: e["peer_next_s"])
            row["most accurate peer (RMSE, s)"] = f"{best['label'].replace('VTK ', '')} ({best['peer_rmse_cov']:.4f}, {best['peer_next_s']:.2f})"
            row["PBVR at that RMSE: M, s"] = f"{best['pbvr_M']:.0f}, {best['pbvr_render_s']:.1f}"
            row["fastest peer (RMSE, s)"] = f"{fastest['label'].replace('VTK ', '')} ({fastest['peer_rmse_cov']:.4f}, {fastest['peer_next_s']:.2f})"
            row["PBVR at that RMSE: M, s "] = f"{fastest['pbvr_M']:.0f}, {fastest['pbvr_render_s']:.1f}"
        rows.append(row)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    return table(rows, cols) + "\n"


def _summary(rep):
    L = ["\n## Summary\n"]
    rows = []
    for name, c in rep["cases"].items():
        if "skipped" in c:
            continue
        f = c["fits"]
        for ls, fm in f["per_ls_matched"].items():
            big = [r for r in c["pbvr"] if r["Ls"] == int(ls) and r["Lr"] >= 32]
            rows.append({"data": name, "Ls": ls, "max M": max(r["M"] for r in c["pbvr"] if r["Ls"] == int(ls)),
                         "slope": fm["slope"], "RMSE·√M": float(np.median(
                             [r["rmse_cov_m"] * math.sqrt(r["M"]) for r in c["pbvr"] if r["Ls"] == int(ls)])),
                         "bias floor b": fm["b"], "b 2σ upper": fm.get("b95", math.nan),
                         "max |z(Δα)|": float(np.nanmax([abs(r["alpha_bias_z"]) for r in c["pbvr"]
                                                        if r["Ls"] == int(ls)])),
                         "≤2SE (se>0), Lr≥32": float(np.mean([r["calib_2se_nonzero"] for r in big])) if big else math.nan,
                         "t-expected": float(np.mean([r["calib_expected"] for r in big])) if big else math.nan,
                         "a ms": c["cost"]["with_fixed"]["a_ms"], "b ms": c["cost"]["with_fixed"]["b_ms"]})
    if rows:
        L.append(table(rows, list(rows[0].keys())) + "\n")
    L.append("Where PBVR stands at equal error (render time with the particles in memory against each peer's "
             "next frame; ratio = peer time / PBVR time, > 1 means PBVR is faster):\n")
    for name, c in rep["cases"].items():
        if "skipped" in c:
            L.append(f"- **{name}**: not measured ({c['skipped']}).")
            continue
        parts = []
        for e in c["equal_error"]:
            if "pbvr_M" not in e:
                parts.append(f"{e['label']}: {e['pbvr']}")
                continue
            verdict = "ahead" if e["speedup_next"] > 1 else "behind"
            parts.append(f"{e['label'].replace('VTK ', '')} (RMSE {e['peer_rmse_cov']:.4f} in {e['peer_next_s']:.2f} s): "
                         f"PBVR needs M ≈ {e['pbvr_M']:.0f}, {e['pbvr_render_s']:.1f} s, {verdict} ×"
                         f"{max(e['speedup_next'], 1 / e['speedup_next']):.3g}"
                         + (" (extrapolated)" if e["pbvr_extrapolated"] else ""))
        L.append(f"- **{name}** ({_cells(c)}): " + "; ".join(parts) + ".")
    L.append("")
    return "\n".join(L)


def repeatability(rep, other) -> dict:
    """Render and peer times of the same configurations in two runs (timings on a shared machine)."""
    rows = []
    for name, c in rep["cases"].items():
        o = other.get("cases", {}).get(name)
        if "skipped" in c or not o or "skipped" in o:
            continue
        prev = {(r["Ls"], r["Lr"]): r for r in o["pbvr"]}
        for r in c["pbvr"]:
            q = prev.get((r["Ls"], r["Lr"]))
            if q and r["Lr"] in (32, 128) and r["Ls"] in (1, 2):
                rows.append({"data": name, "what": f"PBVR Ls={r['Ls']} Lr={r['Lr']}", "this run s": r["render_s"],
                             "load": r["load"], "earlier run s": q["render_s"], "earlier load": q["load"],
                             "ratio": r["render_s"] / q["render_s"]})
        prevp = {p["peer"]: p for p in o.get("peers", [])}
        for p in c.get("peers", []):
            q = prevp.get(p["peer"])
            if q and "next_s" in p and "next_s" in q:
                rows.append({"data": name, "what": p["label"] + " (next)", "this run s": p["next_s"], "load": p["load"],
                             "earlier run s": q["next_s"], "earlier load": q["load"], "ratio": p["next_s"] / q["next_s"]})
    return {"earlier": f"{other['machine']['date']}, commit {other.get('commit', '?')}", "rows": rows}


def _findings(rep):
    """Plain statements, with the numbers of this run."""
    cases = {k: c for k, c in rep["cases"].items() if "skipped" not in c}
    if not cases:
        return ""
    L = ["## Findings\n"]
    slopes = [fm["slope"] for c in cases.values() for fm in c["fits"]["per_ls_matched"].values()]
    k = [r["rmse_cov_m"] * math.sqrt(r["M"]) for c in cases.values() for r in c["pbvr"]]
    zs = [abs(r["alpha_bias_z"]) for c in cases.values() for r in c["pbvr"] if math.isfinite(r["alpha_bias_z"])]
    fl = [(fm["b"], fm.get("b95", math.nan)) for c in cases.values() for fm in c["fits"]["per_ls_matched"].values()]
    zero_ok = all(2 * b * b <= b95 * b95 for b, b95 in fl if math.isfinite(b95))
    ks = {f"{n} Ls={ls}": float(np.median([r["rmse_cov_m"] * math.sqrt(r["M"]) for r in c["pbvr"] if r["Ls"] == int(ls)]))
          for n, c in cases.items() for ls in c["fits"]["per_ls_matched"]}
    L.append(f"- **Convergence.** Every data set and subpixel level converges as M^−1/2: slopes "
             f"{min(slopes):.3f} … {max(slopes):.3f}, RMSE·√M = {min(k):.3f} … {max(k):.3f} (covered pixels; the "
             "constant depends a little on the data and on Ls, e.g. " + ", ".join(f"{a} {v:.3f}" for a, v in ks.items()
                                                                              if a.startswith("post")) + "). "
             + ("No bias floor is resolved: every fitted floor b is consistent with 0 within its 2σ interval, "
                if zero_ok else "Fitted floors b beyond their nominal 2σ interval: " + ", ".join(
                    f"{n} Ls={ls} b = {fm['b']:.2g}" for n, c in cases.items()
                    for ls, fm in c["fits"]["per_ls_matched"].items()
                    if math.isfinite(fm.get("b95", math.nan)) and 2 * fm["b"] ** 2 > fm["b95"] ** 2)
                + " (the interval assumes independent points, but the sweep's images are nested subsets of one "
                "particle set, so it is too narrow: these are at the edge of detection, not a resolved bias), ")
             + f"and the upper ends bound any floor to b ≤ {np.nanmax([x for _, x in fl]):.2g} (RMSE units), below "
             "1/255; the mean signed alpha error stays within "
             f"{max(zs):.1f} standard errors of zero (the largest of ~{len(zs)} correlated tests), and RMSE² − "
             "(mean estimated variance) scatters around 0. "
             "The exact coverage test (a subpixel is covered iff its centre ray passes within r) makes the "
             "image unbiased for any r; the 1.41×/2× radius renders give the same error at the same M. Against "
             "the *centre* reference, Ls > 1 carries the box filter's difference (RMSE " + ", ".join(
                 f"{v['rmse_cov']:.1e}" for c in cases.values() for v in c["filter_vs_centre"].values())
             + "): a floor far below any error reached here.")
    cal = [(r["calib_2se_nonzero"], r["calib_expected"]) for c in cases.values() for r in c["pbvr"] if r["Lr"] >= 32]
    if cal:
        L.append(f"- **Error channels.** With Lr ≥ 32, {100 * min(x for x, _ in cal):.1f}–{100 * max(x for x, _ in cal):.1f}% of the "
                 "covered pixel channels (with a non-zero estimate) lie within 2 estimated standard errors of the "
                 f"reference, against {100 * min(e for _, e in cal):.1f}–{100 * max(e for _, e in cal):.1f}% expected from Student's t with "
                 "Lr − 1 degrees of freedom: the per-pixel error estimate is calibrated. At small Lr the fraction "
                 "is lower, for two understood reasons: the t distribution's tails with few repetitions, and "
                 "pixels where every repetition gave the same value (se = 0, typically all missed a faint pixel).")
    a = [c["cost"]["with_fixed"]["a_ms"] for c in cases.values()]
    b = [c["cost"]["with_fixed"]["b_ms"] for c in cases.values()]
    emp = [1e3 * r["render_s"] / r["Lr"] for c in cases.values() for r in c["pbvr_info"].get("cost_rows", [])
           if r["kind"] == "empty" and r["Ls"] == 1 and r["Lr"] == 64]
    L.append(f"- **Cost.** Fitted a = {min(a):.2g} … {max(a):.2g} ms per particle and b = {min(b):.2g} … {max(b):.2g} ms per "
             f"subpixel per repetition on llvmpipe, against the seed's a = {SEED_A_MS} ms and b = {SEED_B_MS} ms on a GPU "
             f"(×{min(a) / SEED_A_MS:.0f}–{max(a) / SEED_A_MS:.0f} and ×{min(b) / SEED_B_MS:.2g}–{max(b) / SEED_B_MS:.2g}). A repetition with no particles at all costs "
             + (f"{min(emp):.0f}–{max(emp):.0f} ms at 256² (clear, draw call, accumulate dispatch)" if emp else "–")
             + ", so at the M ≈ 1000–3000 that the accurate peers' RMSE needs, fixed per-repetition costs alone are "
             "seconds to tens of seconds here. Memory: 36 GPU bytes per particle (three float32 vec3) + 40 CPU bytes, and "
             "24 bytes per subpixel + 64 per pixel of float targets, against the seed's 22.0 and 6.86 (it used "
             "8-bit targets).")
    behind, ahead = [], []
    for name, c in cases.items():
        for e in c["equal_error"]:
            if "speedup_next" in e:
                (ahead if e["speedup_next"] > 1 else behind).append((name, e))
    if behind:
        r = [1 / e["speedup_next"] for _, e in behind]
        L.append(f"- **At equal error PBVR is behind** in {len(behind)} of {len(behind) + len(ahead)} comparisons, by "
                 f"×{min(r):.3g} … ×{max(r):.3g} in time per frame (particles in memory against the peer's next frame). "
                 "The cause is the machine, not the estimator: every renderer runs on a 2-core CPU, and PBVR's "
                 "per-particle point-sprite cost on llvmpipe (a above) is hundreds of times the seed's "
                 "published GPU figure, "
                 "while the peers are CPU ray casters or few-primitive OpenGL paths that llvmpipe serves well. "
                 "PBVR's frame cost does not grow with the cell count (the peers' does), but the largest mesh here "
                 "has 187k tetrahedra, where the peers are still fast.")
    if ahead:
        L.append("- **PBVR is ahead** of " + "; ".join(
            f"{e['label']} on {n} (×{e['speedup_next']:.3g}: the peer takes {e['peer_next_s']:.1f} s for RMSE "
            f"{e['peer_rmse_cov']:.4f})" for n, e in ahead) + ".")
    peers = [p for c in cases.values() for p in c["peers"] if "rmse_cov" in p]
    if peers:
        worst = max(peers, key=lambda p: p["rmse_cov"])
        L.append(f"- **Peers.** Their errors range over RMSE {min(p['rmse_cov'] for p in peers):.4f} … "
                 f"{worst['rmse_cov']:.4f} (worst: {worst['label']} on {worst['data']}); none is exact, and they "
                 "are 8-bit images (quantisation alone ≈ 0.001 RMS). The slab calibration shows that VTK's Bunyk "
                 "caster also integrates τ = α/u (PEERS.md lists it with the −ln(1 − α)/u mappers); corrected, "
                 "its slab optical depth is within 0.6%, ZSweep's 1.7% short. The Bunyk caster's image is shifted "
                 "by about half a pixel (camera check), which adds to its error at sharp features; projected "
                 "tetrahedra's first frame is incomplete on this machine (blank for tiny meshes), so its second "
                 "frame is the one measured.")
    holes = [(n, p) for n, c in cases.items() for p in c["peers"]
             if p["peer"].startswith("raycast") and p.get("rmse_cov", 0) > 0.1]
    if holes:
        L.append("- **Peer failures.** " + "; ".join(f"{p['label']} on {n} (RMSE {p['rmse_cov']:.3f})" for n, p in holes)
                 + ": the Bunyk caster leaves a hole in the image (rays entering through some boundary triangles of "
                 "the tetrahedralised hexahedra return nothing), so this RMSE is that of a failure and PBVR being "
                 "'ahead' of it there is not a speed result.")
    sk = [f"{k}: {c['skipped']}" for k, c in rep["cases"].items() if "skipped" in c]
    if sk:
        L.append("- **Not measured**: " + "; ".join(sk) + ".")
    rr = [(k, c["rerun"]) for k, c in rep["cases"].items() if "rerun" in c]
    if rr:
        L.append("- **Rerun on its own**: " + "; ".join(
            f"{k} at commit {r['commit']} on {r.get('date')} (load at start {r['load_start'][0]:.2f}; its rows compare "
            f"with each other, not with the other cases' times)" for k, r in rr)
                 + ". The hexahedral case is measured against the exact reference on the trilinear cells "
                   "themselves (`reference_cells.py`), not the tetrahedral split used before.")
    L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    main()
