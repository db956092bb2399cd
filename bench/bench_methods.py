"""O-PBR against I-PBR against the hybrid (issue 12 §2–§5), on the streaming path, against the exact
reference, in one run.

For each data set (the report's demo and bluntfin_tet cases: camera, TF; and a synthetic strongly
graded mesh, tests/test_ipbr.py's graded_mesh at a finer grid, with a thin TF and with a thick one,
the coarse far field nearly opaque), at w² pixels, Ls = 1:

1. the exact reference at the pixel centres (``render_reference``, shading none);
2. per method, an :class:`ensemble.EnsembleRenderer` (``gpu_context.run``: the GPU loop on this
   machine's llvmpipe, no Blender scene) rendering Lr ∈ LR repetitions from scratch, seed 1: the
   seconds of ``render`` (median of REPEAT runs), the RMSE over RGBA against the reference, RMSE·√M,
   the fitted slope of log RMSE on log M, the bias z of the mean alpha (mean difference over its
   standard error from the per-pixel errors), the candidates and (cell, pixel) pairs per repetition;
3. kappa, the cost of one I-PBR subpixel ray test relative to one O-PBR candidate: the splat
   kernels alone (K repetitions, waited for by a read-back), seconds per pair over seconds per
   candidate; then the hybrid with that kappa and with HYBRID_KAPPAS (the per-repetition cost
   ratio ignores that O-PBR's error per repetition is larger in optically thick cells: its radius
   blurs opaque edges, a bias I-PBR does not have; the default threshold is the one fastest at
   equal error here);
4. seconds per frame at equal error: each method's time per repetition × the M it needs for a
   target RMSE from the fit RMSE² = a/M + b² (b a bias floor: inf where the target is below it),
   for the targets: O-PBR's RMSE at its largest Lr and 0.01.

Writes bench/results/methods.md and methods.json. Run: ``.venv/bin/python bench/bench_methods.py``
(``--quick``: 48², Lr ≤ 16, demo only).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
from common import RESULTS, commit, load, load_span, machine, machine_text, table  # noqa: E402

METHODS = ("opbr", "ipbr", "hybrid")
SEED = 1
HYBRID_KAPPAS = (1.0, 0.5, 0.25)  # the hybrid also with these cost ratios (the rule's threshold)
CAP_S = 60.0  # a render predicted to take longer than this (from the smaller Lr before) is not made


def graded_case():
    from test_ipbr import graded_mesh  # noqa: E402

    return graded_mesh(n=14, power=3.0)


def cases(quick: bool):
    import bench_report as br

    from pbvr.addon.core.mesh import read_mesh

    out = []
    for c in br.CASES:
        if c["name"] not in ("demo", "bluntfin_tet") or (quick and c["name"] != "demo"):
            continue
        if not os.path.exists(c["path"]):
            continue
        mesh = read_mesh(c["path"])
        field = mesh.scalar_field(c["field"])
        out.append(dict(name=c["name"], mesh=mesh, field=field, tf=br.case_tf(c, mesh, field),
                        cam=lambda size, c=c, mesh=mesh: br.case_camera(c, mesh, size)))
    if not quick:
        from pbvr.addon.core import camera as C
        from pbvr.addon.core.transfer_function import TransferFunction

        mesh = graded_case()
        tf = TransferFunction.from_colormap("plasma", (0.0, 1.0), opacity_points=[(0.0, 0.0), (0.15, 0.45),
                                            (0.5, 0.5), (1.0, 0.9)], unit_length=0.3)
        out.append(dict(name="graded", mesh=mesh, field=mesh.scalar_field("s", None), tf=tf,
                        cam=lambda size, mesh=mesh: C.frame_bounds(mesh.bounds, size, size)))
        # the same mesh with an optically thick far field (the coarse cells nearly opaque): where
        # particles cost most and ray events least
        tf = TransferFunction.from_colormap("plasma", (0.0, 1.0), opacity_points=[(0.0, 0.0), (0.15, 0.9),
                                            (0.5, 0.3), (1.0, 0.6)], unit_length=0.05)
        out.append(dict(name="graded_thick", mesh=mesh, field=mesh.scalar_field("s", None), tf=tf,
                        cam=lambda size, mesh=mesh: C.frame_bounds(mesh.bounds, size, size)))
    return out


def splat_time(r, repeat=3, budget_s=20.0):
    """Seconds per repetition of the splat kernels alone (particles and I-PBR events of m ≤ K
    repetitions, waited for by the flags' read-back; median of ``repeat``): the marginal costs.
    m is what one repetition's time allows within ``budget_s`` for all runs."""
    import mathutils

    from pbvr.addon.render import ensemble

    m = 1
    r._init(1, ids_only=False)
    r._flags()
    t0 = time.perf_counter()
    r.particles.splat(0, 0, (r.tiles_x, 1), [ensemble.table_texture(d.view.offsets(r.seed, 0, 1, vi).ravel()
                                                           .astype(np.float64), 1) for vi, d in enumerate(r.draws)],
             [mathutils.Matrix(d.model_view.tolist()) for d in r.draws])
    if r.ipbr is not None:
        r.ipbr.splat(0, 0, (r.tiles_x, 1))
    r._flags()
    one = time.perf_counter() - t0
    m = int(max(1, min(r.K, budget_s / max(one * repeat, 1e-9))))
    tiles = (r.tiles_x, m)
    offsets = [ensemble.table_texture(d.view.offsets(r.seed, 0, m, vi).ravel().astype(np.float64), 1)
               for vi, d in enumerate(r.draws)]
    mvs = [mathutils.Matrix(d.model_view.tolist()) for d in r.draws]
    times = []
    for _ in range(repeat):
        r._init(m, ids_only=False)
        r._flags()
        t0 = time.perf_counter()
        r.particles.splat(0, 0, tiles, offsets, mvs)
        if r.ipbr is not None:
            r.ipbr.splat(0, 0, tiles)
        r._flags()
        times.append((time.perf_counter() - t0) / m)
    return statistics.median(times)


def render_all(case, cam, lrs, repeat, kappa=None, methods=METHODS):
    """{method: {lr: (rgba, error, seconds)}, facts} in one GPU context."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming

    def fn():
        vol = streaming.StreamVolume.build(case["mesh"], case["field"], case["tf"])
        out = {}
        for method in methods:
            d = ensemble.StreamDraw(vol, cam.view_matrix(case["mesh"].center), np.array([0.0, 0.0, 1.0]))
            near, far = cam.clip_range(case["mesh"].bounds)
            r = ensemble.EnsembleRenderer([d], cam, near, far, 1, shading="none", seed=SEED, method=method,
                                          ipbr_kappa=kappa)
            r.render(1)  # warm-up: llvmpipe compiles a kernel at its first dispatch
            res = {}
            for lr in lrs:
                if res and res[max(res)][2] * lr / max(res) > CAP_S:
                    break  # predicted over the cap: the larger Lr of this method is left out
                times = []
                for _ in range(repeat):
                    r.reset()
                    r.candidates = 0
                    if r.ipbr is not None:
                        r.ipbr.pairs = 0
                    t0 = time.perf_counter()
                    img, _ = r.render(lr)
                    times.append(time.perf_counter() - t0)
                res[lr] = (img.rgba.copy(), img.error.copy(), statistics.median(times))
            last = max(res)
            facts = {"candidates_per_rep": r.candidates / last,
                     "pairs_per_rep": (r.ipbr.pairs / last) if r.ipbr is not None else 0.0,
                     "ipbr_cells": int(d.ipbr.n_cells) if d.ipbr is not None else 0,
                     "particle_cells": int(len(d.view.slots)), "exact_id_passes": int(r.exact_id_passes),
                     "K": r.K}
            facts["splat_s_per_rep"] = splat_time(r)
            out[method] = (res, facts)
        return out

    return gpu_context.run(fn)


def stats(rgba, error, ref, lr):
    d = rgba.astype(np.float64) - ref
    rmse = float(np.sqrt(np.mean(d ** 2)))
    se = error[..., 3].astype(np.float64)
    se_mean = math.sqrt(np.mean(se ** 2) / se.size)
    z = float(d[..., 3].mean() / se_mean) if se_mean > 0 else float("nan")
    return {"lr": lr, "rmse": rmse, "rmse_sqrt_m": rmse * math.sqrt(lr), "bias_z": z}


def slope(rows):
    m = np.log([r["lr"] for r in rows])
    e = np.log([r["rmse"] for r in rows])
    return float(np.polyfit(m, e, 1)[0])


def fit_floor(rows):
    """(a, b²) ≥ 0 of RMSE² = a/M + b² by least squares (one point: b = 0)."""
    M = np.array([r["lr"] for r in rows], float)
    e2 = np.array([r["rmse"] for r in rows], float) ** 2
    if len(rows) < 2:
        return float(e2[0] * M[0]), 0.0
    A = np.stack([1.0 / M, np.ones_like(M)], axis=1)
    (a, b2), *_ = np.linalg.lstsq(A, e2, rcond=None)
    if b2 < 0:
        a, b2 = float(np.sum(e2 / M) / np.sum(1.0 / M ** 2)), 0.0
    if a < 0:
        a, b2 = 0.0, float(e2.mean())
    return float(a), float(b2)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--size", type=int, default=0)
    args = ap.parse_args(argv)
    import pbvr

    pbvr.register()
    from pbvr.addon.core.reference import render_reference

    size = args.size or (48 if args.quick else 96)
    lrs = [4, 16] if args.quick else [4, 16, 64]
    repeat = 1
    t_start = time.time()
    load0 = os.getloadavg()
    report = {"machine": machine(), "commit": commit(), "size": size, "lr": lrs, "ls": 1, "seed": SEED,
              "load_start": load0, "cases": {}}
    for case in cases(args.quick):
        cam = case["cam"](size)
        t0 = time.perf_counter()
        ref = render_reference(case["mesh"], case["field"], case["tf"], cam, shading="none").rgba
        ref_s = time.perf_counter() - t0
        out = render_all(case, cam, lrs, repeat, methods=("opbr", "ipbr"))
        cand = out["opbr"][1]["candidates_per_rep"]
        pairs = out["ipbr"][1]["pairs_per_rep"]
        # marginal costs: the splat kernels alone, per candidate and per subpixel ray test
        per_cand = out["opbr"][1]["splat_s_per_rep"] / max(cand, 1.0)
        per_ray = out["ipbr"][1]["splat_s_per_rep"] / max(pairs, 1.0)
        kappa = per_ray / per_cand
        for kv in (kappa,) + HYBRID_KAPPAS:
            hyb = render_all(case, cam, lrs, repeat, kappa=kv, methods=("hybrid",))
            out[f"hybrid κ={kv:.3g}"] = hyb["hybrid"]
        entry = {"cells": int(case["mesh"].n_cells), "reference_s": ref_s, "alpha_mean": float(ref[..., 3].mean()),
                 "per_candidate_s": per_cand, "per_ray_s": per_ray, "kappa": kappa, "methods": {}}
        for method, (res, facts) in out.items():
            rows = [stats(*res[lr][:2], ref, lr) | {"seconds": res[lr][2]} for lr in sorted(res)]
            entry["methods"][method] = {"rows": rows, "slope": slope(rows), **facts,
                                        "per_rep_s": res[max(res)][2] / max(res)}
        target_o = entry["methods"]["opbr"]["rows"][-1]["rmse"]  # O-PBR's RMSE at its largest Lr
        for method, m in entry["methods"].items():
            a, b2 = fit_floor(m["rows"])
            m["fit_a"], m["bias_floor"] = a, math.sqrt(b2)
            # M for RMSE t from RMSE² = a/M + b² (a bias floor b: never below it)
            m["at_equal_error_s"] = {f"{t:.4g}": (m["per_rep_s"] * a / (t * t - b2) if t * t > b2 else float("inf"))
                                     for t in (target_o, 0.01)}
        entry["targets"] = [target_o, 0.01]
        report["cases"][case["name"]] = entry
        print(case["name"], json.dumps({k: v for k, v in entry.items() if k != "methods"}), flush=True)
        for method, m in entry["methods"].items():
            print(" ", method, m["per_rep_s"], m["rows"][-1], m["at_equal_error_s"], flush=True)
    report["load_end"] = os.getloadavg()
    report["minutes"] = (time.time() - t_start) / 60
    if args.quick:
        return report
    with open(os.path.join(RESULTS, "methods.json"), "w") as f:
        json.dump(report, f, indent=1)
    write_md(report)
    return report


def write_md(rep):
    mc = rep["machine"]
    lines = ["# O-PBR, I-PBR and the hybrid against the exact reference (issue 12 §5)", "",
             f"Machine: {machine_text(mc)}, no GPU: llvmpipe (Mesa) through "
             f"Blender 5.0.1's gpu module; Python {mc['python']}. Run {mc['date']}, {rep['minutes']:.1f} min; load "
             f"average (1/5/15 min) {load_span(rep)} (a 2-core machine shared with other "
             f"agents: timings are noisy, ratios within one case are the measurement). Code: {rep['commit']}. "
             f"Reproduce: `.venv/bin/python bench/bench_methods.py`.", "",
             f"Image {rep['size']}², Ls = 1, seed {rep['seed']}, Lr ∈ {rep['lr']}, shading none, the streaming "
             "EnsembleRenderer in a GPU context (no Blender scene); errors over RGBA against the exact "
             "pixel-centre reference. *seconds* = render time of the frame (one run, after a 1-repetition warm-up: "
             "llvmpipe compiles each kernel at its first dispatch); *per rep* = seconds/Lr at the largest Lr made "
             "(a render predicted over 60 s is left out); *kappa* = the cost of one I-PBR ray test over one O-PBR "
             "candidate, from the splat kernels alone (m ≤ K repetitions, waited for); the hybrid runs with it "
             "and with kappa 1, 0.5, 0.25 (from this run KAPPA, the default, is 0.5). *bias z* = mean alpha difference over its standard "
             "error (O-PBR's radius blur shows here at opaque edges). *at equal error* = per rep × the M "
             "that the fit RMSE² = a/M + b² (b: a bias floor, inf where the target is below it) needs for the "
             "target.", ""]
    for name, e in rep["cases"].items():
        lines += [f"## {name}", "",
                  f"{e['cells']:,} cells; reference {e['reference_s']:.2f} s; mean alpha {e['alpha_mean']:.3f}; "
                  f"splat kernels alone: {e['per_candidate_s'] * 1e9:.0f} ns per O-PBR candidate, "
                  f"{e['per_ray_s'] * 1e9:.0f} ns per I-PBR ray test: kappa {e['kappa']:.3g}.", ""]
        rows = []
        for method, m in e["methods"].items():
            for r in m["rows"]:
                rows.append({"method": method, "Lr": r["lr"], "RMSE": r["rmse"], "RMSE·√M": r["rmse_sqrt_m"],
                             "bias z": r["bias_z"], "seconds": r["seconds"]})
        lines += [table(rows, ["method", "Lr", "RMSE", "RMSE·√M", "bias z", "seconds"]), ""]
        rows = []
        for method, m in e["methods"].items():
            eq = list(m["at_equal_error_s"].values())
            rows.append({"method": method, "slope": m["slope"], "bias floor": m["bias_floor"],
                         "per rep s": m["per_rep_s"],
                         "candidates/rep": m["candidates_per_rep"], "pairs/rep": m["pairs_per_rep"],
                         "I-PBR cells": m["ipbr_cells"], "particle cells": m["particle_cells"],
                         f"s at RMSE {e['targets'][0]:.3g}": eq[0], "s at RMSE 0.01": eq[1]})
        lines += [table(rows, list(rows[0].keys())), ""]
    with open(os.path.join(RESULTS, "methods.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
