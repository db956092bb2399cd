"""Rendering on many machines: partial renders on the command line, their merge,
and a render split across a Dask cluster.

- ``python -m pbvr render ... --first-repetition K --repetitions N`` renders repetitions
  [K, K + N) of the seed's streams and writes them with the merge channels (``core/merge.py``).
- ``python -m pbvr merge A.exr B.exr ... --out C.exr`` merges parts into the image and error
  channels of one run, or refuses, one line per problem.
- ``python -m pbvr render ... --dask ADDRESS`` (a running ``dask scheduler``) or ``--dask local:N``
  (a ``LocalCluster`` of N worker processes over loopback) splits the repetitions of a frame into
  tasks of ``--chunk`` repetitions, and the time steps of ``--frames A:B`` into frames; each task
  runs this command line's own render (bpy, Blender's GPU module: a GPU or llvmpipe) inside the
  worker process and returns its part; the client merges the parts of each frame exactly once.

Dask reschedules the tasks of a worker that dies (up to ``distributed.scheduler.allowed-failures``
times, 3 by default); a task that still fails stops the render with its error. Every frame's
parts are checked to cover its repetitions exactly (``merge.check``): none is merged twice and
none goes missing silently.

Blender's ``bpy`` module segfaults when a second thread touches it, so a worker runs every render
on one thread of its own (:func:`on_bpy_thread`), whichever executor thread the task came on.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import copy
import os
import queue
import re
import sys
import tempfile
import threading
import time

from .common import CLIError, add_setting_options, check_output, check_part_args, prepare, progress
from ..core import exr, merge
from ..core.errors import PBVRError


# -- command line -----------------------------------------------------------------------------------
def add_render_options(r: argparse.ArgumentParser) -> None:
    g = r.add_argument_group("parts and many machines (docs/farms.md)")
    add_setting_options(g, "parts")  # --first-repetition
    g.add_argument("--repetitions", type=int, metavar="N", help="the part's repetition count N (default: --lr)")
    g.add_argument("--stats", action="store_true",
                   help="also write the merge channels stat.n/mean/M2/subvar (implied by a part)")
    g.add_argument("--dask", metavar="ADDRESS|local:N",
                   help="split the repetitions (and --frames) across a Dask cluster: a scheduler address "
                        "(tcp://host:8786) or local:N for a local cluster of N worker processes")
    g.add_argument("--frames", metavar="A:B",
                   help="time steps A to B, both included, one image each (in this process, or spread over the "
                        "cluster with --dask); --out/--png name each frame with its number in place of '#'s "
                        "(out_####.exr), or with _NNNN before the extension")
    g.add_argument("--chunk", type=int, default=0, metavar="N",
                   help="with --dask: repetitions per task (default: a frame's repetitions over twice the workers)")


def add_merge_parser(sub, add_output_options) -> None:
    m = sub.add_parser("merge", help="merge partial renders (EXR files with merge channels) into one run's image")
    add_output_options(m)
    m.add_argument("parts", nargs="+", metavar="PART.exr")
    m.add_argument("--out", required=True, metavar="OUT.exr", help="the merged image (float32 EXR)")
    m.add_argument("--png", metavar="OUT.png", help="also write an 8-bit preview")
    m.add_argument("--expect", metavar="K:L", help="refuse unless the parts hold exactly repetitions [K, L)")
    m.add_argument("--stats", action="store_true", help="keep the merge channels in OUT (to merge it again)")


def _range(text: str, what: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(-?\d+)\s*:\s*(-?\d+)\s*", text or "")
    if not m:
        raise CLIError(f"{what} must be A:B (integers), not {text!r}")
    return int(m.group(1)), int(m.group(2))


def frame_list(text: str) -> list[int]:
    """The time steps of ``--frames A:B``, both included."""
    a, b = _range(text, "--frames")
    if b < a or a < 0:
        raise CLIError(f"--frames {text}: needs 0 ≤ A ≤ B")
    return list(range(a, b + 1))


def frame_path(pattern: str | None, frame: int | None) -> str | None:
    """``out_####.exr`` -> ``out_0007.exr``; without '#', ``out.exr`` -> ``out_0007.exr``."""
    if pattern is None or frame is None:
        return pattern
    if "#" in pattern:
        return re.sub(r"#+", lambda m: f"{frame:0{len(m.group(0))}d}", pattern)
    stem, ext = os.path.splitext(pattern)
    return f"{stem}_{frame:04d}{ext}"


def cmd_merge(args) -> dict:

    check_output(args.out)
    if args.png:
        check_output(args.png)
    expect = _range(args.expect, "--expect") if args.expect else None
    try:
        image = merge.merge_files(args.parts, expect)
    except merge.MergeError as exc:
        for line in exc.problems[:-1]:
            print(f"pbvr: error: {line}", file=sys.stderr)
        raise CLIError(exc.problems[-1]) from None
    exr.write_exr(args.out, image, stats=args.stats)
    if args.png:
        exr.write_png(args.png, image.rgba)
    m = image.meta
    return {"command": "merge", "out": os.path.abspath(args.out), "parts": len(args.parts),
            "first_repetition": m["first_repetition"], "lr": m["repetition_level"],
            "ranges": m["merged_ranges"], "width": image.width, "height": image.height,
            "rms_error": m["rms_error"], "scene_hash": m.get("scene_hash")}


# -- the worker side --------------------------------------------------------------------------------
_BPY_QUEUE: queue.Queue | None = None
_BPY_LOCK = threading.Lock()


def _bpy_loop(q: queue.Queue) -> None:
    while True:
        fn, a, fut = q.get()
        if fut.set_running_or_notify_cancel():
            try:
                fut.set_result(fn(*a))
            except BaseException as exc:  # handed to the task's thread
                fut.set_exception(exc)


def on_bpy_thread(fn, *a):
    """Run ``fn(*a)`` on this process's one bpy thread and wait for it."""
    global _BPY_QUEUE
    with _BPY_LOCK:
        if _BPY_QUEUE is None:
            _BPY_QUEUE = queue.Queue()
            threading.Thread(target=_bpy_loop, args=(_BPY_QUEUE,), name="pbvr-bpy", daemon=True).start()
    fut = concurrent.futures.Future()
    _BPY_QUEUE.put((fn, a, fut))
    return fut.result()


def _render_part_here(args) -> dict:
    from . import render as cli_render  # bpy: the client side and the merge run without Blender

    folder = tempfile.mkdtemp(prefix="pbvr-part-")
    args.out = os.path.join(folder, "part.exr")
    try:
        summary = cli_render.render_here(args, check_part_args(args))
        chans, header = exr.read_exr(args.out)
    finally:
        if os.path.exists(args.out):
            os.unlink(args.out)
        os.rmdir(folder)
    keep = {k: v for k, v in chans.items() if k in ("R", "Z") or k.startswith("stat.")}
    plain = (int, float, str, bool)
    header = {k: v for k, v in header.items() if k.startswith("pbvr.") and isinstance(v, plain)}
    return {"chans": keep, "header": header, "summary": summary}


def unshadow_bpy() -> None:
    """A worker spawned by a process that already runs Blender (a test session, a script inside
    Blender) inherits its ``sys.path``, Blender's script folders included; their
    ``scripts/modules/bpy`` (the Python half of Blender's own bpy, which needs the ``_bpy`` built
    into Blender) would shadow the bpy module. Drop such folders before the first import of bpy."""
    if "bpy" in sys.modules:
        return
    sys.path[:] = [p for p in sys.path if not os.path.isfile(os.path.join(p or ".", "bpy", "__init__.py"))]


def render_task(args, frame, first: int, count: int) -> dict:
    """A Dask task: repetitions [first, first + count) of ``frame`` (a time step, or None) of the
    command line ``args``, rendered in this worker process; its part (merge channels, header)."""
    import socket

    unshadow_bpy()

    a = copy.copy(args)
    a.first_repetition, a.repetitions, a.lr = int(first), int(count), int(count)
    a.step = frame if frame is not None else args.step
    a.time = None if frame is not None else args.time
    a.dask, a.frames, a.png, a.stats, a.quiet, a.verbose = None, None, None, True, True, False
    t0 = time.perf_counter()
    out = on_bpy_thread(_render_part_here, a)
    out.update({"pid": os.getpid(), "host": socket.gethostname(), "seconds": time.perf_counter() - t0})
    try:
        from distributed import get_worker

        out["worker"] = get_worker().address
    except (ImportError, ValueError):
        out["worker"] = None
    return out


# -- the client side --------------------------------------------------------------------------------
def connect(spec: str):
    """(dask Client, LocalCluster or None) for ``--dask``."""
    try:
        import logging

        from distributed import Client, LocalCluster
    except ImportError:
        raise CLIError("--dask needs dask.distributed: pip install 'dask[distributed]'") from None
    if spec.startswith("local:"):
        try:
            n = int(spec[len("local:"):])
        except ValueError:
            n = 0
        if n < 1:
            raise CLIError(f"--dask local:N needs a worker count N ≥ 1, not {spec!r}")
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, memory_limit=0,
                               dashboard_address=None, silence_logs=logging.ERROR, host="127.0.0.1")
        return Client(cluster), cluster
    try:
        return Client(spec, timeout=30), None
    except (OSError, TimeoutError) as exc:
        raise CLIError(f"--dask {spec}: cannot reach the scheduler ({exc})") from None


def chunks(first: int, total: int, chunk: int) -> list[tuple[int, int]]:
    return [(a, min(chunk, first + total - a)) for a in range(first, first + total, chunk)]


def task_result(fut, client, submitted, what: str):
    """The result of the completed Dask task ``fut``; if it failed, or its result cannot be read,
    every task of ``submitted`` is cancelled and a PBVRError says which (``what``) and why."""
    if fut.status != "finished":
        exc = fut.exception()
        client.cancel(submitted)
        raise PBVRError(f"{what} failed on the cluster: {type(exc).__name__}: {exc}")
    try:
        return fut.result()
    except Exception as exc:
        client.cancel(submitted)
        raise PBVRError(f"{what}: its result did not arrive: {type(exc).__name__}: {exc}") from None


def render_distributed(args, client, progress=None, on_part=None) -> dict:
    """Render ``args`` (a parsed ``render`` command line) on ``client``'s cluster and write the
    merged frames; ``on_part(record, done, total)`` is called as each part arrives (tests)."""
    from distributed import as_completed


    frames = frame_list(args.frames) if args.frames else [args.step]
    first = args.first_repetition
    total = args.repetitions if args.repetitions is not None else args.lr
    n_workers = max(1, len(client.scheduler_info(n_workers=-1).get("workers", {})))
    chunk = args.chunk or max(1, -(-total // (2 * n_workers)))
    if chunk < 1:
        raise CLIError(f"--chunk must be ≥ 1, not {chunk}")
    pieces = chunks(first, total, chunk)
    token = f"{os.getpid()}-{time.time_ns()}"
    futures, submitted = {}, []
    for f in frames:
        for a, n in pieces:
            fut = client.submit(render_task, args, f, a, n, key=f"pbvr-part-{f}-{a}-{n}-{token}", pure=False)
            futures[fut.key] = (f, a, n)
            submitted.append(fut)
    t0 = time.perf_counter()
    parts: dict = {}
    done = 0
    for fut in as_completed(submitted):
        f, a, n = futures[fut.key]
        rec = task_result(fut, client, submitted, f"frame {f} repetitions [{a}, {a + n})")
        if (f, a) in parts:  # a future yields once; a part is never merged twice
            raise PBVRError(f"internal error: frame {f} repetitions [{a}, {a + n}) arrived twice")
        parts[(f, a)] = rec
        done += 1
        if not args.quiet:
            print(f"pbvr: part {done}/{len(futures)}: frame {f if f is not None else 0} repetitions "
                  f"[{a}, {a + n}) from {rec.get('worker') or rec['host']} (pid {rec['pid']}, "
                  f"{rec['seconds']:.2f} s)", file=sys.stderr, flush=True)
        if progress is not None:
            progress(done / len(futures))
        if on_part is not None:
            on_part(rec, done, len(futures))
        fut.release()
    wall = time.perf_counter() - t0
    outs, first_image = [], None
    for f in frames:
        recs = [parts[(f, a)] for a, _ in pieces]
        image = merge.merge([merge.Part(f"frame {f} part [{r['header']['pbvr.first_repetition']}, ...)",
                                        r["chans"], r["header"]) for r in recs], expect=(first, first + total))
        out = frame_path(args.out, f) if args.frames else args.out
        png = frame_path(args.png, f) if args.frames else args.png
        exr.write_exr(out, image, stats=args.stats or first > 0 or args.repetitions is not None)
        if png:
            exr.write_png(png, image.rgba)
        outs.append(os.path.abspath(out))
        first_image = first_image or (image, recs[0]["summary"])
    image, s0 = first_image
    m = image.meta
    return {"command": "render", "dask": args.dask, "workers": n_workers, "tasks": len(futures),
            "chunk": chunk, "frames": [f for f in frames] if args.frames else None, "out": outs[0],
            "outs": outs if args.frames else None, "wall_s": round(wall, 4),
            "task_s": round(sum(r["seconds"] for r in parts.values()), 4),
            "worker_pids": sorted({r["pid"] for r in parts.values()}),
            "lr": m["repetition_level"], "first_repetition": m["first_repetition"], "ls": m.get("subpixel_level"),
            "width": image.width, "height": image.height, "path": m.get("path"), "rms_error": m["rms_error"],
            "particles": m.get("particles"), "candidates": m.get("candidates"), "seed": args.seed,
            "field": s0.get("field"), "alpha_mean": float(image.rgba[..., 3].mean()), "scene_hash": m.get("scene_hash")}


def cmd_render_dask(args) -> dict:
    if args.target_error:
        raise CLIError("--target-error cannot be split across a cluster: give --lr")
    check_part_args(args)
    if args.frames:
        a, _ = _range(args.frames, "--frames")
        probe = copy.copy(args)
        probe.step, probe.time = a, None
        probe.out, probe.png = frame_path(args.out, a), frame_path(args.png, a)
        prepare(probe)  # the inputs' one-line errors before any cluster starts
    else:
        prepare(args)
    check_output(args.out)
    client, cluster = connect(args.dask)
    try:
        return render_distributed(args, client, progress=progress("cluster"))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
