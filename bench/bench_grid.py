"""Method × sampling on every data set (issue 12 §5): O-PBR, I-PBR and the hybrid, independent and
stratified repetitions, Ls 1 and 2, against the exact reference, in one run.

Data sets: bench_methods' cases (the report's demo and bluntfin_tet with its cameras and TFs; the
graded mesh with a thin and a thick TF) and bench_streaming's jittered boxes box1m (56³ × 6 =
1.05M tets) and box4m (90³ × 6 = 4.37M tets) with that benchmark's scene (viridis, opacity 0 → 0.3,
``frame_bounds``). Image SIZE² for the small meshes, SIZE_BIG² for bluntfin_tet and the boxes.

Per data set: the exact reference (``render_reference``, shading none) at w² and at (2w)²
box-filtered (what Ls = 2 converges to); then in one GPU context (this machine's llvmpipe) the
streaming :class:`ensemble.EnsembleRenderer`, seed 1, automatic radius, for each of CONFIGS at each
M of M_LEVELS (M = Lr·Ls²): a fresh renderer, one warm-up repetition (llvmpipe compiles a kernel
at its first dispatch), a probe of PROBE_LR repetitions, then the renders, each from scratch
(``reset``). A render whose predicted time (seconds per repetition of the last render or the probe
× Lr) exceeds CAP_S is not made: its row says so and what was predicted.

Per render (bench_sampling.measure): RMSE over RGBA, RMSE·√M, the bias z of the mean alpha in its
own standard error, the fraction of covered pixel channels within 2 estimated SE, seconds and
seconds per repetition. Per configuration: the fitted slope of log RMSE on log M, RMSE·√M at its
largest M, and seconds per frame at equal error: the per-repetition time × the Lr that the fit
RMSE² = a/M + b² (bench_methods.fit_floor; b a bias floor, inf below it) needs for the target,
for the Bunyk caster's RMSE (report.json's VTK Bunyk ray cast, linear integrator, on that data
set at 256²; for the boxes PEERS.md's 0.0037 at 256²; the graded meshes have no peer run, the
boxes' 0.0037 stands in) and for RMSE 0.01; and its ratio to configuration 1 (plain O-PBR).

Writes bench/results/grid.md and grid.json. Run (take the bench lock first):
``.venv/bin/python bench/bench_grid.py``; ``--quick``: demo only, 32², M ∈ {64, 128}, not written; ``--m``: other M
(none: set-up and probe only; not written); ``--from-json``: grid.md again from a grid.json;
``--add 9``: run configuration 9 only and add it to the committed grid.json (recorded in its
``added_runs``: commit, machine, load).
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
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))
import bench_methods as bm  # noqa: E402
import bench_streaming as bs  # noqa: E402
from bench_report import _results_json, fit_slope, t_within  # noqa: E402
from bench_sampling import measure  # noqa: E402
from common import RESULTS, commit, gpu_renderer, load, load_span, machine, machine_text, save, table  # noqa: E402

SEED = 1
SIZE, SIZE_BIG = 64, 48
BIG = ("bluntfin_tet", "box1m", "box4m")
M_LEVELS = (64, 256)
PROBE_LR = 2
CAP_S = 150.0  # the brief said ~90 s; 150 s lets box4m's I-PBR at Ls 1, M 256 (~125 s predicted) in, and fits ~30 min
BOX_BUNYK_RMSE = 0.0037  # PEERS.md: VTK's Bunyk caster (linear integrator) on the jittered boxes at 256²
EXACT = ("ipbr",)  # methods without O-PBR's radius blur

# key, method, sampling, G, Ls, I-PBR subpixel strata
CONFIGS = (
    ("1 opbr ind Ls1", "opbr", "independent", 0, 1, True),
    ("2 opbr strat G32 Ls1", "opbr", "stratified", 32, 1, True),
    ("3 ipbr ind Ls1", "ipbr", "independent", 0, 1, True),
    ("4 ipbr strat G32 Ls1", "ipbr", "stratified", 32, 1, True),
    ("5 ipbr ind Ls2 no-sub", "ipbr", "independent", 0, 2, False),
    ("6 ipbr ind Ls2", "ipbr", "independent", 0, 2, True),
    ("7 ipbr strat G8 Ls2", "ipbr", "stratified", 8, 2, True),
    ("8 hybrid strat G32 Ls1", "hybrid", "stratified", 32, 1, True),
    # G = M/2 (two groups whatever M): the strata grow with M, so the slope may be steeper than −0.5
    ("9 ipbr strat G=M/2 Ls1", "ipbr", "stratified", -2, 1, True),
)


def strata_for(G: int, M: int, ls: int) -> int:
    """A configuration's G at M: G itself, or for G = −k the group of Lr/k repetitions (≤ MAX_STRATA)."""
    from pbvr.addon.core import streaming

    if G > 0:
        return G
    if G == 0:
        return streaming.DEFAULT_STRATA
    return max(1, min(M // (ls * ls) // -G, streaming.MAX_STRATA))


def datasets(quick: bool):
    """(name, loader) in the order run; a loader returns (mesh, field, tf, camera(size))."""
    out = [(c["name"], lambda c=c: (c["mesh"], c["field"], c["tf"], c["cam"])) for c in bm.cases(quick)]
    if quick:
        return out

    def box(n):
        from pbvr.addon.core.mesh import read_mesh

        mesh = read_mesh(bs.make_box(n, print))
        return mesh, mesh.scalar_field("density"), bs.scene_tf_camera(mesh, "density", 1)[0], \
            lambda size: bs.scene_tf_camera(mesh, "density", size)[1]

    return out + [(name, lambda n=n: box(n)) for name, n in bs.BOXES.items()]


def bunyk_rmse(name: str):
    """(RMSE, source) of the Bunyk caster on this data set."""
    rep = _results_json("report.json") or {}
    for p in rep.get("cases", {}).get(name, {}).get("peers", []):
        if p["peer"] == "raycast_linear":
            return p["rmse_all"], "report.json, Bunyk linear, 256²"
    if name.startswith("box"):
        return BOX_BUNYK_RMSE, "PEERS.md, Bunyk linear, 256²"
    return BOX_BUNYK_RMSE, "no peer run: the boxes' 0.0037 stands in"


def references(mesh, field, tf, cam, log):
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.reference import render_reference

    refs, secs = {}, {}
    for ls in sorted({c[4] for c in CONFIGS}):
        t0 = time.perf_counter()
        ref = render_reference(mesh, field, tf, cam.with_size(cam.width * ls, cam.height * ls), shading="none").rgba
        refs[ls] = box_filter(ref.astype(np.float64), ls)
        secs[ls] = time.perf_counter() - t0
        log(f"  reference {cam.width * ls}² in {secs[ls]:.1f} s")
    return refs, secs


def run_configs(mesh, field, tf, cam, refs, m_levels, log, configs=CONFIGS):
    """Every configuration's rows, in one GPU context."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming

    def fn():
        t0 = time.perf_counter()
        vol = streaming.StreamVolume.build(mesh, field, tf)
        log(f"  StreamVolume.build {time.perf_counter() - t0:.1f} s")
        near, far = cam.clip_range(mesh.bounds)
        out = {}
        def renderer(method, sampling, G, ls, sub):
            d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]))
            r = ensemble.EnsembleRenderer([d], cam, near, far, ls, shading="none", seed=SEED, method=method,
                                          sampling=sampling, strata=G, ipbr_subpixel_strata=sub)
            r.render(1)  # warm-up: tables and the kernels' first dispatch
            return d, r

        for key, method, sampling, G, ls, sub in configs:
            t0 = time.perf_counter()
            d, r = renderer(method, sampling, strata_for(G, m_levels[0] if m_levels else 64, ls), ls, sub)
            setup_s = time.perf_counter() - t0
            r.reset()
            t0 = time.perf_counter()
            r.render(PROBE_LR)
            per_rep = (time.perf_counter() - t0) / PROBE_LR
            rows = []
            cfg = {"method": method, "sampling": sampling, "G": G, "Ls": ls, "subpixel_strata": sub,
                   "setup_s": setup_s, "probe_s_per_rep": per_rep, "K": r.K, "rows": rows,
                   "ipbr_cells": int(d.ipbr.n_cells) if d.ipbr is not None else 0}
            log(f"  {key}: setup {setup_s:.1f} s, probe {per_rep:.3f} s/rep")
            for M in m_levels:
                lr = M // (ls * ls)
                predicted = per_rep * lr
                if predicted > CAP_S:
                    rows.append({"M": M, "Lr": lr, "left_out": f"predicted {predicted:.0f} s > cap {CAP_S:.0f} s",
                                 "predicted_s": predicted})
                    log(f"    M {M}: left out, predicted {predicted:.0f} s")
                    continue
                if G < 0 and strata_for(G, M, ls) != r.strata:  # G grows with M: a renderer of its own
                    d, r = renderer(method, sampling, strata_for(G, M, ls), ls, sub)
                r.reset()
                r.candidates = 0
                t0 = time.perf_counter()
                img, _ = r.render(lr)
                secs = time.perf_counter() - t0
                per_rep = secs / lr
                # stratified too: each pixel's per-repetition variance (Lr − 1 degrees of freedom) times
                # the stratification's gain pooled over blocks (streaming.grouped_standard_error)
                dof = lr - 1
                row = {"M": M, "Lr": lr, "G": r.strata, "seconds": secs, "s_per_rep": per_rep, "predicted_s": predicted,
                       "candidates_per_rep": r.candidates / lr, "load": load(), "t_2se": t_within(dof),
                       **measure(img, refs[ls], M)}
                rows.append(row)
                log(f"    M {M}: RMSE {row['rmse_all']:.5f} ·√M {row['rmse_sqrtM']:.4f} z {row['bias_z_alpha']:+.2f} "
                    f"2SE {row['within_2se']:.3f} {secs:.2f} s (predicted {predicted:.1f})")
            out[key] = cfg
        return out

    return gpu_context.run(fn)


def summarise(cfgs, targets):
    """Per configuration: slope, RMSE·√M at its largest M, the fit, seconds at the targets."""
    for cfg in cfgs.values():
        made = [r for r in cfg["rows"] if "left_out" not in r]
        cfg["made"] = len(made)
        if not made:
            continue
        last = made[-1]
        cfg["slope"] = fit_slope([r["M"] for r in made], [r["rmse_all"] for r in made])
        cfg["rmse_sqrtM_last"], cfg["bias_z_last"], cfg["M_last"] = last["rmse_sqrtM"], last["bias_z_alpha"], last["M"]
        a, b2 = bm.fit_floor([{"lr": r["M"], "rmse": r["rmse_all"]} for r in made])
        cfg["fit_a"], cfg["bias_floor"] = a, math.sqrt(b2)
        # seconds per frame: per repetition (at the largest M made) × Lr = M(t)/Ls², M(t) = a/(t² − b²)
        cfg["at_error_s"] = {f"{t:.4g}": (last["s_per_rep"] * a / (t * t - b2) / cfg["Ls"] ** 2
                                          if t * t > b2 else math.inf) for t in targets}
        # the same without a floor (RMSE² = a0/M): two points make the floor fit exact, so a floor
        # there may be noise; this column shows what the times are without it
        M = np.array([r["M"] for r in made], float)
        e2 = np.array([r["rmse_all"] for r in made], float) ** 2
        a0 = float(np.sum(e2 / M) / np.sum(1.0 / M ** 2))
        cfg["at_error_s_no_floor"] = {f"{t:.4g}": last["s_per_rep"] * a0 / (t * t) / cfg["Ls"] ** 2 for t in targets}
    base = cfgs[CONFIGS[0][0]].get("at_error_s", {})
    for cfg in cfgs.values():
        cfg["speedup_vs_opbr"] = {k: (base[k] / v if k in base and v > 0 and math.isfinite(v) else math.nan)
                                  for k, v in cfg.get("at_error_s", {}).items()}


def best_exact(entry):
    """The exact configuration with the least RMSE·√M at M ≥ 256 (None if none was made there)."""
    best = None
    for key, cfg in entry["configs"].items():
        if cfg["method"] not in EXACT:
            continue
        for r in cfg["rows"]:
            if "left_out" not in r and r["M"] >= 256 and (best is None or r["rmse_sqrtM"] < best[1]["rmse_sqrtM"]):
                best = (key, r)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--data", nargs="*", help="only these data sets")
    ap.add_argument("--m", type=int, nargs="*", help="these M instead of M_LEVELS (none: probes only; not written)")
    ap.add_argument("--from-json", help="rewrite grid.md from a grid.json")
    ap.add_argument("--add", nargs="+", metavar="N",
                    help="run only the configurations numbered N and add them to the committed grid.json (its "
                         "other configurations, machine and load lines kept; the added ones' run is recorded)")
    args = ap.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            rep = json.load(f)
        for e in rep["cases"].values():
            summarise(e["configs"], e["targets"])
        save("grid", rep, markdown(rep))
        return rep
    import pbvr

    pbvr.register()
    from pbvr.addon.render import gpu_context

    m_levels = (64, 128) if args.quick else M_LEVELS
    if args.m is not None:
        m_levels = tuple(args.m)
    t_start = time.time()
    configs = CONFIGS
    run = {"machine": machine(), "commit": commit(), "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "load_start": os.getloadavg(), "seed": SEED, "m_levels": list(m_levels), "cap_s": CAP_S,
           "probe_lr": PROBE_LR, "configs": [c[0] for c in CONFIGS], "cases": {}}
    run["machine"]["gpu"] = gpu_context.run(gpu_renderer)
    rep = run
    if args.add:  # a later run of some configurations, added to the committed one
        configs = tuple(c for c in CONFIGS if c[0].split()[0] in args.add)
        rep = _results_json("grid.json")
        if rep is None or not configs:
            raise SystemExit("--add needs bench/results/grid.json and configuration numbers of CONFIGS")
        rep["configs"] = list(dict.fromkeys(rep["configs"] + [c[0] for c in configs]))
        rep.setdefault("added_runs", []).append({k: run[k] for k in ("machine", "commit", "started", "load_start")}
                                                | {"added": [c[0] for c in configs]})
    os.makedirs(os.path.join(os.path.dirname(RESULTS), "out"), exist_ok=True)
    logf = open(os.path.join(os.path.dirname(RESULTS), "out", "grid_quick.log" if args.quick else "grid.log"), "w")

    def log(msg):
        msg = f"[{(time.time() - t_start) / 60:5.1f} min, load {load():.2f}] {msg}"
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    for name, loader in datasets(args.quick):
        if args.data and name not in args.data:
            continue
        t0 = time.perf_counter()
        mesh, field, tf, camera = loader()
        size = 32 if args.quick else (SIZE_BIG if name in BIG else SIZE)
        cam = camera(size)
        log(f"{name}: {mesh.n_cells:,} cells, {size}², loaded in {time.perf_counter() - t0:.1f} s")
        refs, ref_s = references(mesh, field, tf, cam, log)
        target, source = bunyk_rmse(name)
        done = run_configs(mesh, field, tf, cam, refs, m_levels, log, configs)
        if args.add:
            entry = rep["cases"][name]
            entry["configs"].update(done)
        else:
            entry = {"cells": int(mesh.n_cells), "size": size, "reference_s": ref_s, "bunyk_rmse": target,
                     "bunyk_source": source, "targets": [target, 0.01], "alpha_mean": float(refs[1][..., 3].mean()),
                     "configs": done}
        summarise(entry["configs"], entry["targets"])
        rep["cases"][name] = entry
        del mesh, field, refs
        with open(os.path.join(os.path.dirname(RESULTS), "out", "grid_partial.json"), "w") as f:
            json.dump(rep, f, indent=1, default=float)
    run_end = {"load_end": os.getloadavg(), "minutes": (time.time() - t_start) / 60.0}
    (rep["added_runs"][-1] if args.add else rep).update(run_end)
    md = markdown(rep)
    print(md)
    if not args.quick and args.m is None:
        save("grid", rep, md)
    return rep


def _s(v, fmt="{:.3g}"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float) and math.isinf(v):
        return "never" if v > 0 else "–"
    return fmt.format(v)


def summary_rows(rep):
    """Per data set: the best exact configuration at M ≥ 256, the goals, seconds at Bunyk's error."""
    rows = []
    for name, e in rep["cases"].items():
        key0 = f"{e['targets'][0]:.4g}"
        best = best_exact(e)
        opbr = e["configs"][CONFIGS[0][0]]
        t_o = opbr.get("at_error_s", {}).get(key0, math.nan)
        row = {"data": name, "cells": e["cells"], "Bunyk RMSE": f"{e['bunyk_rmse']:.4g}",
               "O-PBR s at it": _s(t_o) if math.isfinite(t_o) else f"never (bias floor {opbr['bias_floor']:.3g})"}

        def faster(t):
            if math.isinf(t_o) and math.isfinite(t):
                return "∞"
            return _s(t_o / t if t > 0 else math.nan)

        if best is None:
            row["best exact (M ≥ 256)"] = "none made at M ≥ 256"
        else:
            key, r = best
            cfg = e["configs"][key]
            t = cfg.get("at_error_s", {}).get(key0, math.nan)
            row.update({"best exact (M ≥ 256)": key, "RMSE·√M": f"{r['rmse_sqrtM']:.3f}",
                        "bias z": f"{r['bias_z_alpha']:+.2f}",
                        "≤ 0.12, |z| < 3": "yes" if r["rmse_sqrtM"] <= 0.12 and abs(r["bias_z_alpha"]) < 3 else "no",
                        "its s at Bunyk's RMSE": _s(t), "× faster than O-PBR": faster(t)})
        fastest = min(((k, c["at_error_s"][key0]) for k, c in e["configs"].items()
                       if c.get("at_error_s") and c["method"] in EXACT), key=lambda kv: kv[1], default=None)
        if fastest is not None and math.isfinite(fastest[1]):
            row["fastest exact at Bunyk's RMSE"] = f"{fastest[0]}: {_s(fastest[1])} s (×{faster(fastest[1])})"
        rows.append(row)
    return rows


def markdown(rep):
    mc = rep["machine"]
    L = ["# Method × sampling against the exact reference, every data set (issue 12 §5)", "",
         f"Machine: {machine_text(mc)}, GPU: {mc.get('gpu', 'llvmpipe')}; "
         f"Python {mc['python']}. Commit {rep['commit']}, run {rep['started']}, {rep['minutes']:.1f} min; load "
         f"average (1/5/15 min) {load_span(rep)} (a shared 2-core machine: times are "
         "noisy by up to ±50%, errors are deterministic for the seed). Reproduce: `.venv/bin/python "
         "bench/bench_grid.py` (under the bench lock).", ""]
    for a in rep.get("added_runs", []):
        L += [f"Added later: {', '.join(a['added'])}, by `bench_grid.py --add` (commit {a['commit']}, run {a['started']}, "
              f"{a['minutes']:.1f} min; load {load_span(a)}; its times compare with the rest only as "
              "well as two runs on this shared machine do). *G=M/2*: two groups at every M, G (in the rows) "
              "growing with M.", ""]
    L += [

         f"The streaming EnsembleRenderer (no Blender scene), seed {rep['seed']}, automatic radius, shading none, "
         f"M = Lr·Ls² ∈ {rep['m_levels']}. Configurations: {'; '.join(rep['configs'])} (*ind*: independent "
         "repetitions; *strat G*: stratified in groups of G repetitions, particles and I-PBR events; *Ls2*: the "
         "I-PBR events of a pixel's 4 subpixels stratified, *no-sub*: not). Errors over RGBA against the exact "
         "reference (Ls 2: the (2w)² reference box-filtered). *z*: mean alpha error over its own standard error; "
         "*2SE*: covered pixel channels within 2 estimated SE, *t2SE* what Student's t with Lr − 1 degrees of "
         "freedom gives (stratified: the pixel's per-repetition variance times the group spread's gain pooled "
         "over 8×8-pixel blocks, streaming.grouped_standard_error). *seconds*: the render after a warm-up "
         f"repetition; a render predicted (from a {rep['probe_lr']}-repetition probe or the render before) over "
         f"{rep['cap_s']:.0f} s is left out and listed. *s at RMSE e*: seconds per repetition (at the largest M made) "
         "× the Lr the fit RMSE² = a/M + b² needs (two points: the fit is exact, so a floor b may be the noise of "
         "one render; b > e gives *never*); *b = 0*: the same from RMSE² = a/M; *×*: "
         "configuration 1's seconds over this one's at the same error. Bunyk's RMSE: the VTK Bunyk caster "
         "(linear integrator) measured at 256² (report.json; the boxes: PEERS.md), applied to this smaller "
         "image.", ""]
    L += ["## Summary", "", "Best exact method (I-PBR) by RMSE·√M at M ≥ 256; goal: RMSE·√M ≤ 0.12 with |z| < 3; "
          "seconds per frame at Bunyk's RMSE against plain O-PBR (goal ≥ 2× faster).", ""]
    rows = summary_rows(rep)
    L += [table(rows, list(dict.fromkeys(k for r in rows for k in r))), ""]
    out = [f"{n} {k} M {r['M']} ({r['left_out']})" for n, e in rep["cases"].items()
           for k, c in e["configs"].items() for r in c["rows"] if "left_out" in r]
    made = [r for e in rep["cases"].values() for c in e["configs"].values() for r in c["rows"] if "left_out" not in r]
    longest = max(made, key=lambda r: r["seconds"], default=None)
    L += [f"Left out: {'; '.join(out) if out else 'none'} (cap {rep['cap_s']:.0f} s"
          + (f"; the longest render made took {longest['seconds']:.0f} s, predicted {longest['predicted_s']:.0f} s"
             if longest else "") + "). The hybrid's I-PBR cells (its rule's choice): "
          + ", ".join(f"{n} {e['configs'][CONFIGS[-1][0]]['ipbr_cells']:,}" for n, e in rep["cases"].items()) + ".", ""]
    for name, e in rep["cases"].items():
        L += [f"## {name}", "", f"{e['cells']:,} cells, {e['size']}², mean reference alpha {e['alpha_mean']:.3f}; "
              f"references {', '.join(f'{k}: {v:.1f} s' for k, v in e['reference_s'].items())} (by Ls); Bunyk's RMSE "
              f"{e['bunyk_rmse']:.4g} ({e['bunyk_source']}).", ""]
        rows = []
        for key, c in e["configs"].items():
            for r in c["rows"]:
                if "left_out" in r:
                    rows.append({"config": key, "M": r["M"], "Lr": r["Lr"], "RMSE": f"left out: {r['left_out']}"})
                else:
                    rows.append({"config": key, "M": r["M"], "Lr": r["Lr"], "G": r.get("G", c["G"]) or "–",
                                 "RMSE": r["rmse_all"],
                                 "RMSE·√M": r["rmse_sqrtM"], "z": r["bias_z_alpha"], "2SE": r["within_2se"],
                                 "t2SE": r["t_2se"], "seconds": r["seconds"], "s/rep": r["s_per_rep"], "load": r["load"]})
        L += [table(rows, ["config", "M", "Lr", "G", "RMSE", "RMSE·√M", "z", "2SE", "t2SE", "seconds", "s/rep",
                           "load"]), ""]
        rows = []
        k0, k1 = (f"{t:.4g}" for t in e["targets"])
        for key, c in e["configs"].items():
            at, sp = c.get("at_error_s", {}), c.get("speedup_vs_opbr", {})
            rows.append({"config": key, "setup s": c["setup_s"], "probe s/rep": c["probe_s_per_rep"],
                         "I-PBR cells": c["ipbr_cells"], "slope": _s(c.get("slope", math.nan)),
                         "RMSE·√M last": _s(c.get("rmse_sqrtM_last", math.nan)),
                         "bias floor": _s(c.get("bias_floor", math.nan)),
                         f"s at {k0}": _s(at.get(k0, math.nan)), f"× at {k0}": _s(sp.get(k0, math.nan)),
                         f"s at {k0}, b = 0": _s(c.get("at_error_s_no_floor", {}).get(k0, math.nan)),
                         f"s at {k1}": _s(at.get(k1, math.nan)), f"× at {k1}": _s(sp.get(k1, math.nan))})
        L += [table(rows, list(rows[0])), ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
