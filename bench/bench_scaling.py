"""Scaling of a Dask-split render with the worker count (issue 14 §2) on this machine's local cluster.

    .venv/bin/python bench/bench_scaling.py [--workers 1 2] [--lr 64] [--size 64] [--chunk 16]

One frame of assets/demo.vtu (streaming path, Ls 2) rendered by one process (``python -m pbvr
render``, wall time of the whole command), then by ``--dask local:N`` clusters after a warm-up part
on every worker (bpy imported, GPU context made: what a long-lived cluster has already paid); wall
time of the split render, the sum of its tasks' times, and the bytes each part sends back
(merge channels). Writes bench/results/scaling.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(ROOT))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--lr", type=int, default=64)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=16)
    a = ap.parse_args()
    from distributed import Client, LocalCluster

    from pbvr.addon.cli import main as cli, distributed

    demo = os.path.join(ROOT, "assets", "demo.vtu")
    out = os.path.join(ROOT, "out")
    os.makedirs(out, exist_ok=True)
    scene = [demo, "--field", "density", "--opacity-points", "0.05,0,0.4,0.35,1.2,0.8", "--unit-length", "0.1",
             "--size", str(a.size), str(a.size), "--ls", "2", "--quiet"]
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "pbvr", "render", *scene, "--lr", str(a.lr),
                        "--out", os.path.join(out, "scaling_single.exr")], capture_output=True, text=True, check=True)
    single = {"wall_s": time.perf_counter() - t0, **{k: json.loads(p.stdout.splitlines()[-1])[k]
                                                      for k in ("render_s", "generate_s", "path", "candidates")}}
    runs = []
    for n in a.workers:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, memory_limit=0,
                               dashboard_address=None, host="127.0.0.1", silence_logs=logging.ERROR)
        client = Client(cluster)
        try:
            warm = cli.build_parser().parse_args(["render", *scene, "--lr", str(n), "--chunk", "1",
                                                  "--out", os.path.join(out, "scaling_warm.exr")])
            t0 = time.perf_counter()
            distributed.render_distributed(warm, client)
            warm_s = time.perf_counter() - t0
            args = cli.build_parser().parse_args(["render", *scene, "--lr", str(a.lr), "--chunk", str(a.chunk),
                                                  "--out", os.path.join(out, f"scaling_{n}.exr")])
            sizes = []
            t0 = time.perf_counter()
            s = distributed.render_distributed(
                args, client, on_part=lambda rec, d, t: sizes.append(sum(v.nbytes for v in rec["chans"].values())))
            wall = time.perf_counter() - t0
            runs.append({"workers": n, "wall_s": wall, "task_s": s["task_s"], "tasks": s["tasks"],
                         "warm_up_s": warm_s, "bytes_per_part": max(sizes),
                         "bytes_per_repetition": max(sizes) / a.chunk, "worker_pids": s["worker_pids"]})
        finally:
            client.close()
            cluster.close()
    base = runs[0]["wall_s"]
    for r in runs:
        r["speedup_vs_1_worker"] = base / r["wall_s"]
        r["speedup_vs_single_process"] = single["wall_s"] / r["wall_s"]
    res = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.processor() or platform.machine()}, "
           f"{os.cpu_count()} cores, Mesa llvmpipe (no GPU)", "load_after": os.getloadavg(),
           "config": {"input": "assets/demo.vtu", "size": a.size, "ls": 2, "lr": a.lr, "chunk": a.chunk},
           "single_process": single, "dask": runs}
    rd = os.path.join(ROOT, "bench", "results")
    with open(os.path.join(rd, "scaling.json"), "w") as f:
        json.dump(res, f, indent=1)
    lines = [f"# Dask scaling ({res['date']}, {res['machine']})", "",
             f"assets/demo.vtu, {a.size}², Ls 2, Lr {a.lr} in parts of {a.chunk} repetitions, streaming path. "
             f"Single process (`python -m pbvr render`, whole command incl. bpy start): {single['wall_s']:.1f} s "
             f"(render {single['render_s']:.2f} s). Dask times after one warm-up part per worker.", "",
             "| workers | tasks | wall s | sum of task s | speed-up vs 1 worker | vs single process | bytes per part | per repetition |",
             "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['workers']} | {r['tasks']} | {r['wall_s']:.2f} | {r['task_s']:.2f} | "
                     f"×{r['speedup_vs_1_worker']:.2f} | ×{r['speedup_vs_single_process']:.2f} | "
                     f"{r['bytes_per_part']:,} | {r['bytes_per_repetition']:,.0f} |")
    lines += ["", f"Load average at the end of the run: {', '.join(f'{x:.1f}' for x in res['load_after'])} (a shared machine). "
              "Each worker's llvmpipe already spreads its rasterisation over both cores, so two workers on two "
              "cores gain only from overlapping each other's serial parts (Python, set-up, read-back); the "
              "part a task sends back is its merge channels (17 float32 channels per pixel), whatever its "
              "repetition count. Beyond this machine: not measured (no second machine or GPU here)."]
    with open(os.path.join(rd, "scaling.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
