"""Partitioned meshes (issue 14 §3): memory, data moved per repetition and Dask scaling.

    .venv/bin/python bench/bench_partitioned.py [--n 50] [--pieces 1 2 4 8] [--workers 1 2 4] [--lr 16]

A jittered box of 6·n³ tetrahedra (n = 50: 750,000) with a smooth field, written as one .vtu and
split by ``core/partition.split_mesh`` into k pieces (.pvtu). Each configuration runs in a fresh
process (``python -m pbvr render`` through :func:`child`), which reports its peak resident set
size (VmHWM) after Blender and a GPU context were started (the baseline) and after the render:
the difference is what the mesh and its rendering cost, the unpartitioned .vtu on the plain
streaming path against the pieces streamed one after another. The data moved per repetition is
what the pieces hand to the compositor (a bit per subpixel and 16 B per covered subpixel of each
piece). Then a local Dask cluster of 1, 2, 4 worker processes renders the 4-piece file (a task per
piece and block of repetitions) after one warm-up task per worker. Writes
bench/results/partitioned.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(ROOT))
sys.path.insert(0, os.path.join(ROOT, "bench"))
sys.path.insert(0, os.path.join(ROOT, "tests"))


def vm(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0


def child(argv: list[str]) -> None:
    """Run one command line in this process after Blender and a GPU context are up; print the
    summary with the peak RSS before (baseline) and after."""
    import io
    from contextlib import redirect_stdout

    import bpy  # noqa: F401

    from pbvr.addon.cli import main as cli
    from pbvr.addon.render import gpu_context

    gpu_context.run(lambda: None)
    base = vm("VmHWM")
    t0 = time.perf_counter()
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = cli.main(argv)
    wall = time.perf_counter() - t0
    summary = json.loads(buf.getvalue().strip().splitlines()[-1]) if rc == 0 else {}
    print(json.dumps({"rc": rc, "baseline_rss": base, "peak_rss": vm("VmHWM"), "wall_s": wall, "summary": summary}))


def run_child(argv: list[str]) -> dict:
    env = dict(os.environ, PBVR_READ_IN_PROCESS="1")  # files written here: read in the process, so counted
    p = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", *argv], capture_output=True, text=True,
                       env=env)
    lines = [l for l in p.stdout.splitlines() if l.startswith("{")]
    if p.returncode or not lines:
        raise RuntimeError(f"child failed ({p.returncode}): {p.stderr[-2000:]}")
    return json.loads(lines[-1])


def report(data: dict) -> str:
    import common

    m, rows, dask_rows = data["machine"], data["memory"], data["dask"]
    sub = data["size"] * data["size"] * data["ls"] ** 2
    md = [f"# Partitioned meshes (issue 14 §3) ({m['date']}, {m['cpu']}, {m['cores']} cores, Mesa llvmpipe, no GPU)", "",
          f"A jittered box of {data['cells']:,} tetrahedra ({data['points']:,} points, field s), {data['size']}², Ls 2 "
          f"({sub:,} subpixels), Lr {data['lr']}, streaming path; split into k pieces along a Morton curve by "
          f"`core/partition.split_mesh` ({data['split_s']:.1f} s for all splits). Load average {data['load_before']} "
          f"before, {data['load_after']} after (a shared 2-core machine: timings are noisy, memory and bytes are "
          "not). Commit " + data["commit"] + ".", "",
          "## Memory and data moved (one process, pieces streamed one after another)", "",
          "Peak RSS (VmHWM) of a fresh process (`python -m pbvr render`), over its baseline after Blender's start and "
          f"a GPU context (the baseline is Blender itself, about {data['baseline_rss'] / 2**20:.0f} MB). Bytes per "
          "repetition: what the pieces hand to the compositor, summed over the pieces (a bit per subpixel and 16 B "
          "per covered subpixel of each piece). Files are read in the process (`PBVR_READ_IN_PROCESS=1`), so that "
          "reading counts in the peak; the default child-process reader adds about a second per piece here. "
          "composite_s: the client's compositing and accumulation (numpy).", "",
          common.table(rows, ["input", "pieces", "peak_over_baseline_mb", "peak_rss_mb", "largest_piece_mb",
                              "largest_piece_gpu_mb", "bytes_per_repetition", "composite_s", "render_s", "wall_s"]), "",
          f"## Scaling on a local Dask cluster ({data['dask_pieces']} pieces, blocks of {data['block']} repetitions)", "",
          f"A task per piece and block, after one warm-up task per worker. This machine has {m['cores']} cores: more "
          "than 2 workers only share them (and each worker's llvmpipe already spreads over both), so the speed-up "
          "here is bounded by 2 and comes mostly from overlapping one worker's serial parts (reading its piece, "
          "building tables, read-back) with another's rasterisation.", "",
          common.table(dask_rows, ["workers", "tasks", "wall_s", "sum_task_s", "speedup_vs_1_worker",
                                   "bytes_per_repetition", "client_composite_s", "worker_peak_rss_mb"]), ""]
    parts = [r for r in rows if r.get("bytes_per_repetition")]
    if parts:
        last = max(parts, key=lambda r: r["pieces"])
        k, b = last["pieces"], last["bytes_per_repetition"]
        mask = k * sub / 8
        covered = (b - mask) / 16  # covered subpixels summed over the pieces
        depth = covered / sub
        comp = last.get("composite_s", 0.0) / max(data["lr"], 1)
        W = 1920 * 1080 * 4
        md += ["## Beyond this machine (projected, not measured)", "",
               f"Measured here: {k} pieces hand over {b:,} B per repetition, {mask:,.0f} B of hit masks and "
               f"{covered:,.0f} covered subpixels summed over the pieces ({depth:.2f} per subpixel of the image); the "
               f"client composites and accumulates them in {comp * 1e3:.1f} ms per repetition ({b / max(comp, 1e-9) / 1e6:.0f} MB/s).", "",
               "Per repetition the client receives P·W·H/8 B of masks and 16 B per covered subpixel of each piece. For "
               "a 1920×1080 image at Ls 2 (8.3 M subpixels), P = 64 pieces and the covered sum growing with the "
               "pieces a ray crosses (c per subpixel): 64·1.04 MB + 16·c·8.3 MB, i.e. 0.2 GB at c = 1 and 0.6 GB at "
               f"c = 4. At the rate measured here that is {(64 * W / 8 + 16 * 4 * W) / max(b / max(comp, 1e-9), 1) :.1f} s of "
               "client work per repetition at c = 4, and 4.8 s on a 1 Gbit/s link (0.5 s at 10 Gbit/s): the client, "
               "not the workers, bounds such a render. The remedies, not built: composite on the workers in a "
               "tree (each level halves the data: pairs of pieces composite exactly as the client does), "
               "send pieces' buffers only for their screen bounding boxes, and accumulate blocks on the workers "
               "(the merge channels, 68 B per pixel per block, as §2's parts). The workers' side scales with the "
               "pieces: each holds its pieces' mesh and tables (the largest piece above) and renders its cells' "
               "candidates only.", ""]
    return "\n".join(md) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--pieces", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--dask-pieces", type=int, default=4)
    ap.add_argument("--lr", type=int, default=16)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--block", type=int, default=4)
    a = ap.parse_args()
    import numpy as np

    import common
    from conftest import box_tets, save_tets
    from pbvr.addon.core import partition

    out = os.path.join(ROOT, "out", "partitioned")
    os.makedirs(out, exist_ok=True)
    src = os.path.join(out, f"box{a.n}.vtu")
    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (a.n, a.n, a.n), jitter=0.25, seed=1)
    r = np.linalg.norm(pts - 0.5, axis=1)
    save_tets(src, pts, tets, point_data={"s": np.exp(-8 * r * r) + 0.3 * pts[:, 2]})
    t0 = time.perf_counter()
    files = {}
    for k in sorted(set(a.pieces + [a.dask_pieces])):
        files[k] = os.path.join(out, f"box{a.n}_{k}.pvtu")
        partition.split_mesh(src, k, files[k])
    split_s = time.perf_counter() - t0
    scene = ["--field", "s", "--size", str(a.size), str(a.size), "--ls", "2", "--lr", str(a.lr),
             "--opacity-points", "0,0,1,0.6", "--quiet"]
    load0 = common.load()
    rows = []
    whole = run_child(["render", src, *scene, "--out", os.path.join(out, "whole.exr")])
    rows.append({"input": f"{len(tets):,} tets, one .vtu (plain streaming path)", "pieces": 1, "wall_s": whole["wall_s"],
                 "render_s": whole["summary"]["render_s"],
                 "peak_over_baseline_mb": (whole["peak_rss"] - whole["baseline_rss"]) / 2**20,
                 "peak_rss_mb": whole["peak_rss"] / 2**20, "bytes_per_repetition": "", "largest_piece_mb": ""})
    parts = {}
    for k in a.pieces:
        res = run_child(["render", files[k], *scene, "--out", os.path.join(out, f"p{k}.exr")])
        s = res["summary"]
        parts[k] = res
        rows.append({"input": f"{k} pieces (.pvtu), streamed", "pieces": k, "wall_s": res["wall_s"], "render_s": s["render_s"],
                     "peak_over_baseline_mb": (res["peak_rss"] - res["baseline_rss"]) / 2**20,
                     "peak_rss_mb": res["peak_rss"] / 2**20, "bytes_per_repetition": s["bytes_per_repetition"],
                     "largest_piece_mb": s["largest_piece_bytes"] / 2**20,
                     "largest_piece_gpu_mb": s["largest_piece_gpu_bytes"] / 2**20, "subpixels": s["subpixels"],
                     "alpha_mean": s["alpha_mean"], "whole_alpha_mean": whole["summary"]["alpha_mean"],
                     "composite_s": s["composite_s"]})
    # Dask: a task per piece and block, after a warm-up task per worker
    from distributed import Client, LocalCluster

    from pbvr.addon.cli import main as cli, partitioned

    os.environ["PBVR_READ_IN_PROCESS"] = "1"  # the workers inherit it
    dask_rows = []
    argv = ["render", files[a.dask_pieces], *scene, "--out", os.path.join(out, "dask.exr")]
    args = cli.build_parser().parse_args(argv)
    args.quiet = True
    sv, pscene = partitioned.prepare(args)
    base_s = None
    for n in a.workers:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, memory_limit=0,
                               dashboard_address=None, host="127.0.0.1", silence_logs=logging.ERROR)
        client = Client(cluster)
        try:
            partitioned.render_dask(pscene, client, n, block=1, group=len(pscene.pieces))  # warm every worker
            t0 = time.perf_counter()
            img, info = partitioned.render_dask(pscene, client, a.lr, block=a.block, group=1)
            wall = time.perf_counter() - t0
        finally:
            client.close()
            cluster.close()
        base_s = base_s or wall
        dask_rows.append({"workers": n, "tasks": info["tasks"], "wall_s": wall, "sum_task_s": info["task_s"],
                          "speedup_vs_1_worker": base_s / wall, "bytes_per_repetition": info["bytes"] // a.lr,
                          "client_composite_s": info["composite_s"],
                          "worker_peak_rss_mb": info["worker_peak_rss"] / 2**20,
                          "alpha_mean": float(img.rgba[..., 3].mean())})
    load1 = common.load()
    m = common.machine()
    data = {"machine": m, "commit": common.commit(), "load_before": load0, "load_after": load1, "cells": len(tets),
            "points": len(pts), "lr": a.lr, "size": a.size, "ls": 2, "block": a.block, "split_s": split_s,
            "baseline_rss": whole["baseline_rss"], "dask_pieces": a.dask_pieces, "memory": rows, "dask": dask_rows}
    md = report(data)
    common.save("partitioned", data, md)
    print(md)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
    elif len(sys.argv) > 1 and sys.argv[1] == "--report":  # the Markdown again from the saved JSON
        import common

        with open(os.path.join(common.RESULTS, "partitioned.json")) as f:
            saved = json.load(f)
        common.save("partitioned", saved, report(saved))
    else:
        main()
