"""Independent against stratified repetitions (issue 12 §1, §5), on the streaming path.

For each data set of the speed-against-error report (demo, bluntfin_tet: the same camera and TF as
``bench_report.py``) at ``--size``² and Ls ∈ {1, 2}: the exact reference (pixel centres, or the
(Ls·w)² reference box-filtered for Ls = 2: what PBVR with subpixels converges to), then the
streaming ``EnsembleRenderer`` with ``sampling`` = independent and stratified (G = ``--strata``),
seed 1, Lr ∈ {4, 16, 64, 256}, automatic radius (half a subpixel at each cell's far side), shading
none. Per render: RMSE over RGBA (all pixels and covered ones, reference alpha > 1e-3), RMSE·√M,
the bias z of the mean alpha error (in the render's own estimated standard error of that mean),
the fraction of covered pixel channels within 2 estimated SE, seconds per repetition. Fits: the
slope of log RMSE on log M, per sampling and Ls.

Writes bench/results/sampling.{md,json}. Run: ``.venv/bin/python bench/bench_sampling.py``
(about 10 min on the 2-core llvmpipe machine); ``--quick`` for a smoke run (64², Lr ≤ 16, not
written to results/).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_report import CASES, box, case_camera, case_tf, fit_slope, t_within  # noqa: E402
from common import commit, gpu_renderer, load, machine, save, table  # noqa: E402

SEED = 1
LR_LEVELS = [4, 16, 64, 256]
LS_LEVELS = [1, 2]
COVERED = 1e-3


def render(mesh, field, tf, cam, ls, lr, sampling, strata):
    from pbvr.addon.render import ensemble
    from pbvr.addon.core import streaming

    vol = streaming.StreamVolume.build(mesh, field, tf)
    d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]))
    near, far = cam.clip_range(mesh.bounds)
    r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=SEED, sampling=sampling,
                                  strata=strata)
    r.step(1)  # warm-up: the driver compiles the kernels at their first dispatch
    r.reset()
    t0 = time.perf_counter()
    image, stats = r.render(lr)
    return image, time.perf_counter() - t0, r.candidates


def measure(image, ref, M):
    d = image.rgba.astype(np.float64) - ref
    se = image.error.astype(np.float64)
    cov = ref[..., 3] > COVERED
    out = {"rmse_all": float(np.sqrt(np.mean(d ** 2))), "rmse_cov": float(np.sqrt(np.mean(d[cov] ** 2)))}
    out["rmse_sqrtM"] = out["rmse_all"] * math.sqrt(M)
    out["rmse_cov_sqrtM"] = out["rmse_cov"] * math.sqrt(M)
    da = d[..., 3]
    out["bias_z_alpha"] = float(da.mean() / math.sqrt(np.mean(se[..., 3] ** 2) / da.size))
    out["within_2se"] = float(np.mean(np.abs(d[cov]) <= 2.0 * np.maximum(se[cov], 1.0 / M)))
    out["est_rmse"] = float(np.sqrt(np.mean(se ** 2)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--strata", type=int, default=16)
    ap.add_argument("--data", nargs="*", default=["demo", "bluntfin_tet"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--from-json", help="rewrite sampling.md from a sampling.json")
    args = ap.parse_args(argv)
    if args.from_json:
        import json

        with open(args.from_json) as f:
            rep = json.load(f)
        save("sampling", rep, markdown(rep))
        return
    from pbvr.addon.render import gpu_context
    from pbvr.addon.core import streaming
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference

    size = 64 if args.quick else args.size
    lr_levels = [4, 16] if args.quick else LR_LEVELS
    t_start = time.time()
    load0 = load()
    rep = {"machine": machine(), "commit": commit(), "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "load_start": load0, "size": size, "strata": args.strata, "min_groups": streaming.MIN_GROUPS, "seed": SEED,
           "lr_levels": lr_levels,
           "ls_levels": LS_LEVELS, "cases": {}}
    rep["machine"]["gpu"] = gpu_context.run(gpu_renderer)
    for case in [c for c in CASES if c["name"] in args.data]:
        mesh = read_mesh(case["path"])
        field = mesh.scalar_field(case["field"], None)
        tf = case_tf(case, mesh, field)
        cam = case_camera(case, mesh, size)
        c = {"cells": int(mesh.n_cells), "rows": [], "references": {}}
        refs = {}
        for ls in LS_LEVELS:
            t0 = time.perf_counter()
            big = case_camera(case, mesh, size * ls)
            ref = render_reference(mesh, field, tf, big, shading="none").rgba
            refs[ls] = box(ref, ls).astype(np.float64) if ls > 1 else ref.astype(np.float64)
            c["references"][ls] = {"size": size * ls, "seconds": time.perf_counter() - t0}
            print(f"{case['name']}: reference {size * ls}² in {time.perf_counter() - t0:.1f} s", flush=True)
        for ls in LS_LEVELS:
            for lr in lr_levels:
                for sampling in ("independent", "stratified"):
                    image, secs, cand = gpu_context.run(
                        lambda: render(mesh, field, tf, cam, ls, lr, sampling, args.strata))
                    M = lr * ls * ls
                    row = {"sampling": sampling, "Ls": ls, "Lr": lr, "M": M, "render_s": secs,
                           "s_per_rep": secs / lr, "candidates": int(cand), "load": load(),
                           **measure(image, refs[ls], M)}
                    c["rows"].append(row)
                    print(case["name"], {k: (round(v, 5) if isinstance(v, float) else v) for k, v in row.items()},
                          flush=True)
        fits = {}
        for ls in LS_LEVELS:
            for sampling in ("independent", "stratified"):
                rows = [r for r in c["rows"] if r["Ls"] == ls and r["sampling"] == sampling]
                fits[f"{sampling}/Ls{ls}"] = {
                    "slope_all": fit_slope([r["M"] for r in rows], [r["rmse_all"] for r in rows]),
                    "slope_cov": fit_slope([r["M"] for r in rows], [r["rmse_cov"] for r in rows])}
        # per (Ls, Lr): stratified against independent, same seed and M
        ratios = []
        for ls in LS_LEVELS:
            for lr in lr_levels:
                a = next(r for r in c["rows"] if r["Ls"] == ls and r["Lr"] == lr and r["sampling"] == "independent")
                b = next(r for r in c["rows"] if r["Ls"] == ls and r["Lr"] == lr and r["sampling"] == "stratified")
                ratios.append({"Ls": ls, "Lr": lr, "M": a["M"], "rmse_ratio": b["rmse_all"] / a["rmse_all"],
                               "rmse_cov_ratio": b["rmse_cov"] / a["rmse_cov"],
                               "time_ratio": b["render_s"] / a["render_s"]})
        c["fits"], c["ratios"] = fits, ratios
        rep["cases"][case["name"]] = c
    rep["minutes"] = (time.time() - t_start) / 60.0
    rep["load_end"] = load()
    md = markdown(rep)
    print(md)
    if not args.quick:
        save("sampling", rep, md)


def markdown(rep):
    m = rep["machine"]
    lines = [
        "# Independent against stratified repetitions (streaming path)",
        "",
        f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores, GPU: {m.get('gpu', 'llvmpipe')}. Commit "
        f"{rep['commit']}, run {rep['started']}, {rep['minutes']:.1f} min; load average at start "
        f"{rep['load_start']}, at the end {rep['load_end']} (a 2-core machine shared with other agents: "
        f"the times are rough, the errors are not).",
        "",
        f"`bench/bench_sampling.py`: the report's demo and bluntfin_tet cameras and TFs at {rep['size']}², "
        f"seed {rep['seed']}, Lr ∈ {rep['lr_levels']}, Ls ∈ {rep['ls_levels']}, automatic radius (half a "
        f"subpixel at each cell's far side), stratified groups of G = {rep['strata']}; errors over RGBA "
        "against the exact reference (Ls = 2: the (2w)² reference box-filtered). *bias z*: the mean alpha "
        "error over the image in the render's own standard error of that mean; *within 2 SE*: covered "
        "pixel channels with |PBVR − reference| ≤ 2 estimated SE (stratified: the group-based SE).",
        "",
    ]
    G = rep["strata"]
    lines += [f"*t 2SE*: P(|t| ≤ 2) for Student's t with the error estimate's degrees of freedom, what "
              f"*within 2 SE* should be: Lr − 1 for independent repetitions; for stratified ones the number "
              f"of complete groups less one (Lr/G − 1), or Lr − 1 with fewer than {rep.get('min_groups', 2)} groups (the "
              f"independent formula). Fewer degrees of freedom make the per-pixel error noisier, not "
              f"biased: with G = {G} the stratified error needs Lr ≫ {G} to be as steady.", ""]
    for name, c in rep["cases"].items():
        lines += [f"## {name} ({c['cells']:,} cells)", ""]
        rows = []
        for r in c["rows"]:
            groups = r["Lr"] // G
            dof = groups - 1 if r["sampling"] == "stratified" and groups >= 2 else r["Lr"] - 1
            rows.append({**r, "t_2se": t_within(dof)})
        lines.append(table(rows, ["sampling", "Ls", "Lr", "M", "rmse_all", "rmse_sqrtM", "rmse_cov_sqrtM",
                                  "bias_z_alpha", "within_2se", "t_2se", "s_per_rep", "load"]))
        lines += ["", "Stratified / independent at equal M (same seed):", ""]
        lines.append(table(c["ratios"], ["Ls", "Lr", "M", "rmse_ratio", "rmse_cov_ratio", "time_ratio"]))
        lines += ["", "Fitted slope of log RMSE on log M:", ""]
        lines.append(table([{"sampling / Ls": k, **v} for k, v in c["fits"].items()],
                           ["sampling / Ls", "slope_all", "slope_cov"]))
        lines.append("")
    allr = [r["rmse_ratio"] for c in rep["cases"].values() for r in c["ratios"]]
    big = [r["rmse_ratio"] for c in rep["cases"].values() for r in c["ratios"] if r["M"] >= 64]
    zs = [abs(r["bias_z_alpha"]) for c in rep["cases"].values() for r in c["rows"]]
    lines += ["## Finding", "",
              f"RMSE stratified/independent over all rows: {min(allr):.3f}–{max(allr):.3f} (M ≥ 64: "
              f"{min(big):.3f}–{max(big):.3f}); the slopes stay −0.5; |bias z| ≤ {max(zs):.2f} in every row. "
              "With the default radius a block's candidates (≈ 256 per repetition, up to 256 cells) spread "
              "over many subpixels, and a pixel's hits depend on candidates a stratified count or cell choice "
              "does not control, so stratification leaves the error where independent repetitions put it; "
              "it stays off by default (and its per-pixel error estimate has fewer degrees of freedom). It lowers "
              "the variance where particles are large against their "
              "blocks: tests/test_stratified.py measures a variance ratio of 0.71/0.88/0.75/0.71 (R, G, B, A) "
              "at radius 0.4 on a 2-unit blob (16 seeds, M = 64).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
