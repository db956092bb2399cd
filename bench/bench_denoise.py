"""Denoising PBVR renders (issue 13 §2): the error of the compositor's Denoise node (OpenImageDenoise,
with the engine's Denoising Albedo and Normal passes) against the exact reference, bias included,
next to the raw render's, for M = Lr·Ls² = 4 … 256.

Cases (256², Ls = 2, Lambert shading under the headlight, seed 1, the streaming path):

- ``demo`` and ``bluntfin_tet``: the data sets, cameras and TFs of the speed-against-error report
  (bench/bench_report.py);
- ``demo_thin``: the demo with a narrow opacity spike (2% of the range wide, α up to 0.9): thin
  shells round an isovalue, a thin structure;
- ``demo_step``: the demo with a colour step (blue below 27% of the density range, orange above,
  over 1e-4 of the range) and the demo's opacity: a sharp TF step between a shell and the cores.

The reference is the exact one (``core/reference.py``) at (2·256)² box-filtered 2×2, which is what
PBVR with Ls = 2 converges to. Errors over RGB (premultiplied; alpha is measured in tests/test_denoise.py): all pixels, covered pixels (reference alpha > 1e-3), and feature
pixels (where the reference changes by more than 0.03 to a 4-neighbour: edges, shells, steps).
One render per M gives both images: the raw Combined and the composited Render Result.

Writes bench/results/denoise.md and denoise.json; ``--readme`` also writes the README's raw/denoised
pictures (assets/readme/denoise_*.png). Run: ``.venv/bin/python bench/bench_denoise.py`` (about
15 min on the 2-core llvmpipe machine at load 9, most of it the references; ``--quick`` for 64², M ≤ 16).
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
from bench_report import CASES, case_camera, case_tf  # noqa: E402
from common import RESULTS, ROOT, commit, load, machine, table  # noqa: E402

SEED = 1
LS = 2
LR_LEVELS = [1, 2, 4, 8, 16, 32, 64]  # M = 4 … 256
FEATURE_STEP = 0.03
COVERED = 1e-3


def cases():
    by = {c["name"]: c for c in CASES}
    out = [dict(by["demo"]), dict(by["bluntfin_tet"])]
    out.append(dict(by["demo"], name="demo_thin", variant="thin"))
    out.append(dict(by["demo"], name="demo_step", variant="step"))
    return out


def variant_tf(case, mesh, field):
    """The case's TF: the report's, or the thin-shell / colour-step variants of the demo's."""
    from pbvr.addon.core.transfer_function import TransferFunction

    tf = case_tf(case, mesh, field)
    lo, hi = field.range
    v = case.get("variant")
    if v == "thin":
        c, w = lo + 0.45 * (hi - lo), 0.01 * (hi - lo)
        ox = np.array([lo, c - w, c, c + w, hi])
        oa = np.array([0.0, 0.0, 0.9, 0.0, 0.0])
        return TransferFunction(tf.color_x, tf.color_rgb, ox, oa, unit_length=tf.unit_length, name="thin")
    if v == "step":
        s0, e = lo + 0.27 * (hi - lo), 1e-4 * (hi - lo)  # the demo: a blue shell round orange cores
        cx = np.array([lo, s0 - e, s0 + e, hi])
        rgb = np.array([[0.1, 0.3, 0.9], [0.1, 0.3, 0.9], [0.95, 0.55, 0.1], [0.95, 0.55, 0.1]])
        return TransferFunction(cx, rgb, tf.opacity_x, tf.opacity_a, unit_length=tf.unit_length, name="step")
    return tf


def feature_mask(ref: np.ndarray) -> np.ndarray:
    """Pixels where the reference changes by more than FEATURE_STEP (max over RGB) to a 4-neighbour."""
    rgb = ref[..., :3].astype(np.float64)
    m = np.zeros(rgb.shape[:2], bool)
    dy = np.abs(np.diff(rgb, axis=0)).max(-1) > FEATURE_STEP
    dx = np.abs(np.diff(rgb, axis=1)).max(-1) > FEATURE_STEP
    m[1:] |= dy
    m[:-1] |= dy
    m[:, 1:] |= dx
    m[:, :-1] |= dx
    return m


def rmse(img, ref, sel=None) -> float:
    d = img[..., :3].astype(np.float64) - ref[..., :3]
    d = d[sel] if sel is not None else d
    return float(np.sqrt(np.mean(d ** 2))) if d.size else math.nan


def reference(mesh, field, tf, cam, size):
    from pbvr.addon.core.camera import Camera
    from pbvr.addon.core.reference import render_reference

    big = Camera(cam.type, position=cam.position, target=cam.target, up=cam.up, fov_deg=cam.fov_deg,
                 width=LS * size, height=LS * size)
    t0 = time.perf_counter()
    img = render_reference(mesh, field, tf, big, shading="lambert").rgba
    dt = time.perf_counter() - t0
    return img.reshape(size, LS, size, LS, 4).mean(axis=(1, 3)), dt


def scene_for(case, mesh, tf, cam):
    import bpy

    from pbvr import register
    from pbvr.addon import api

    bpy.ops.wm.read_factory_settings(use_empty=True)
    register()
    scene = bpy.context.scene
    api.import_volume(case["path"], field=case["field"], tf=tf, unit_length=tf.unit_length, recenter=True)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.shading, s.seed, s.subpixel_level, s.target_error = "LAMBERT", SEED, LS, 0.0
    scene.render.engine = "PBVR"
    s.denoise = True
    return scene


def render_pair(scene, lr):
    """(raw RGBA, denoised RGBA, wall seconds, engine render seconds) of one render at Lr."""
    from pbvr.addon import api
    from pbvr.addon.render import denoise

    scene.pbvr.repetition_level = lr
    t0 = time.perf_counter()
    img = api.render(scene)
    den = denoise.denoised_rgba(scene)
    return img, den, time.perf_counter() - t0


def compositor_cost(scene, lr, repeat=3):
    """Median wall time of a render with the Denoise node and without it (same passes written)."""
    from pbvr.addon import api

    scene.pbvr.repetition_level = lr
    out = {}
    for on in (False, True):
        scene.render.use_compositing = on
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            api.render(scene)
            ts.append(time.perf_counter() - t0)
        out["with" if on else "without"] = float(np.median(ts))
    scene.render.use_compositing = True
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--readme", action="store_true", help="also the README pictures (demo, M = 8)")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite denoise.md from denoise.json")
    ap.add_argument("--only", metavar="CASE", help="run this case only, replacing it in denoise.json")
    args = ap.parse_args(argv)
    if args.markdown_only:
        with open(os.path.join(RESULTS, "denoise.json")) as f:
            rep = json.load(f)
        with open(os.path.join(RESULTS, "denoise.md"), "w") as f:
            f.write(markdown(rep))
        return
    size = 64 if args.quick else 256
    lrs = LR_LEVELS[:3] if args.quick else LR_LEVELS
    from pbvr.addon.core.mesh import read_mesh

    rep = {"machine": machine(), "commit": commit(), "load_start": load(), "size": size, "ls": LS, "seed": SEED,
           "cases": {}}
    if args.only:
        with open(os.path.join(RESULTS, "denoise.json")) as f:
            old = json.load(f)
        rep["cases"] = old["cases"]
        rep["reruns"] = old.get("reruns", []) + [{"case": args.only, "commit": rep["commit"], "date": rep["machine"]["date"],
                                                 "load_start": rep["load_start"]}]
        rep.update({k: old[k] for k in ("machine", "commit", "load_start", "load_end") if k in old})
    for case in cases():
        if args.only and case["name"] != args.only:
            continue
        if not os.path.exists(case["path"]):
            print(f"{case['name']}: {case['path']} missing, skipped", file=sys.stderr)
            continue
        mesh = read_mesh(case["path"])
        field = mesh.scalar_field(case["field"])
        tf = variant_tf(case, mesh, field)
        cam = case_camera(case, mesh, size)
        ref, ref_s = reference(mesh, field, tf, cam, size)
        cov = ref[..., 3] > COVERED
        feat = feature_mask(ref)
        scene = scene_for(case, mesh, tf, cam)
        render_pair(scene, 1)  # shaders, GPU context, compositor start-up
        rows = []
        for lr in lrs:
            img, den, wall = render_pair(scene, lr)
            raw = img.rgba
            row = {"M": lr * LS * LS, "Lr": lr, "wall_s": wall, "render_s": img.meta["render_s"],
                   "path": img.meta["path"]}
            for tag, sel in (("all", None), ("cov", cov), ("feat", feat)):
                row[f"raw_{tag}"], row[f"den_{tag}"] = rmse(raw, ref, sel), rmse(den, ref, sel)
                row[f"ratio_{tag}"] = row[f"den_{tag}"] / row[f"raw_{tag}"] if row[f"raw_{tag}"] > 0 else math.nan
            rows.append(row)
            print(f"{case['name']} M={row['M']}: raw {row['raw_all']:.4g} den {row['den_all']:.4g} "
                  f"(features raw {row['raw_feat']:.4g} den {row['den_feat']:.4g}) {wall:.2f} s", file=sys.stderr)
            if args.readme and case["name"] in ("demo", "demo_step") and lr == 2:
                write_readme_pictures(case["name"], raw, den, ref, row)
        cost = compositor_cost(scene, lrs[min(3, len(lrs) - 1)])
        rep["cases"][case["name"]] = {"cells": int(mesh.n_cells), "reference_s": ref_s, "covered": float(cov.mean()),
                                      "feature_pixels": float(feat.mean()), "rows": rows, "compositor": cost,
                                      "tf": tf.name}
    rep["load_end"] = load()
    with open(os.path.join(RESULTS, "denoise.json"), "w") as f:
        json.dump(rep, f, indent=1)
    with open(os.path.join(RESULTS, "denoise.md"), "w") as f:
        f.write(markdown(rep))
    print(markdown(rep))


def write_readme_pictures(name, raw, den, ref, row):
    from pbvr.addon.core import exr

    folder = os.path.join(ROOT, "assets", "readme")
    for tag, img in (("raw", raw), ("denoised", den), ("reference", ref)):
        exr.write_png(os.path.join(folder, f"denoise_{name}_{tag}.png"), np.clip(img, 0, None).astype(np.float32))
    with open(os.path.join(folder, f"denoise_{name}.json"), "w") as f:
        json.dump({k: row[k] for k in ("M", "Lr", "raw_all", "den_all", "raw_feat", "den_feat")}, f, indent=1)


def markdown(rep) -> str:
    m = rep["machine"]
    out = ["# Denoising PBVR renders: error against the exact reference (issue 13 §2)", "",
           f"Machine: {m['cpu']}, {m['cores']} cores, Mesa llvmpipe (no GPU); load {rep['load_start']} at the "
           f"start, {rep.get('load_end')} at the end (other agents share the machine); {m['date']}; commit "
           f"{rep['commit']}. Produced by `bench/bench_denoise.py`.", "",
           f"{rep['size']}², Ls = {rep['ls']}, M = Lr·Ls², Lambert shading, seed {rep['seed']}; one render per M "
           "gives both images (the raw Combined and the compositor's Denoise node on it, with the engine's "
           "Denoising Albedo and Normal). RMSE over premultiplied RGB against the exact reference at "
           f"({rep['ls']}·{rep['size']})² box-filtered (bias included). *all*: every pixel; *cov*: reference "
           f"alpha > {COVERED}; *feat*: pixels where the reference changes by more than {FEATURE_STEP} to a "
           "neighbour (edges, thin shells, colour steps). Alpha is not in these errors: when they were measured the "
           "Denoise node passed it through; the compositor now denoises it with a second node and Set Alpha "
           "(Replace), which leaves RGB bit for bit as it was (checked), so the RGB errors hold.",
           ""]
    for r in rep.get("reruns", []):
        out += [f"Rerun on its own: {r['case']} at commit {r['commit']} on {r['date']} (load {r['load_start']} at "
                f"its start{'; ' + r['note'] if r.get('note') else ''}).", ""]
    cols = ["M", "raw_all", "den_all", "ratio_all", "raw_cov", "den_cov", "raw_feat", "den_feat", "ratio_feat",
            "wall_s"]
    for name, c in rep["cases"].items():
        out += [f"## {name}", "",
                f"{c['cells']:,} cells, TF {c['tf']}; {100 * c['covered']:.1f}% of the pixels covered, "
                f"{100 * c['feature_pixels']:.1f}% feature pixels; reference {c['reference_s']:.1f} s. "
                f"Render wall time (median of 3) at M = {c['rows'][min(3, len(c['rows']) - 1)]['M']}: "
                f"{c['compositor']['without']:.2f} s without the Denoise node, {c['compositor']['with']:.2f} s "
                "with it.", "", table(c["rows"], cols), ""]
    out += ["## Findings", "", findings(rep), ""]
    return "\n".join(out)


def raw_m_for(rows, target) -> float:
    """The M at which the raw RMSE reaches ``target``: log-log interpolation between the measured
    rows, beyond the last one RMSE ∝ M^-1/2 (the bias floor is far lower here)."""
    ms = np.array([r["M"] for r in rows], float)
    e = np.array([r["raw_all"] for r in rows], float)
    if target >= e[0]:
        return float(ms[0])
    for i in range(len(rows) - 1):
        if e[i + 1] <= target <= e[i]:
            t = (math.log(e[i]) - math.log(target)) / (math.log(e[i]) - math.log(e[i + 1]))
            return float(math.exp(math.log(ms[i]) + t * (math.log(ms[i + 1]) - math.log(ms[i]))))
    return float(ms[-1] * (e[-1] / target) ** 2)


def findings(rep) -> str:
    lines = []
    for name, c in rep["cases"].items():
        rows = c["rows"]
        helps = [r["M"] for r in rows if r["ratio_all"] < 1]
        hurts = [r["M"] for r in rows if r["ratio_all"] >= 1]
        best = min(rows, key=lambda r: r["ratio_all"])
        feat_hurts = [r["M"] for r in rows if r["ratio_feat"] >= 1]
        m_eq = raw_m_for(rows, rows[0]["den_all"])
        lines.append(
            f"- **{name}**: the denoised RMSE is below the raw one at M = {helps or 'none'}"
            + (f", above it at M = {hurts}" if hurts else "")
            + f"; best ratio {best['ratio_all']:.2f} at M = {best['M']} (raw {best['raw_all']:.4f} → "
              f"{best['den_all']:.4f}). On the feature pixels the ratio runs "
              f"{rows[0]['ratio_feat']:.2f} (M = {rows[0]['M']}) … {rows[-1]['ratio_feat']:.2f} (M = {rows[-1]['M']})"
            + (f"; worse than raw there at M = {feat_hurts}" if feat_hurts else "")
            + f". The raw render reaches the denoised M = {rows[0]['M']} error ({rows[0]['den_all']:.4f}) at M ≈ "
              f"{m_eq:.0f}" + (" (extrapolated as M^-1/2)" if m_eq > rows[-1]["M"] else "") + ".")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
