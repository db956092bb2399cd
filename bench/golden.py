"""Golden check: a fixed set of scenes rendered with fixed seeds, compared bit for bit between two
checkouts (a refactoring must not change a single pixel).

    python bench/golden.py render OUTDIR [NAME...]  # with PYTHONPATH selecting the checkout to run
    python bench/golden.py compare DIR_A DIR_B  # every channel of every scene, bit for bit

``render`` runs ``python -m pbvr`` once per scene (the streaming path with O-PBR, I-PBR, hybrid and
stratified sampling, the stored path, surfaces, clipping, the denoiser's passes, an orthographic
camera, the exact reference) and writes
OUTDIR/NAME.exr; ``compare`` prints, per scene, ``same`` or the channels that differ with their
largest difference, and exits 1 if any differ. The scenes are small (64 × 48, a few repetitions):
the check is about identity, not quality. Render both checkouts in the same session, one after the
other, and render a differing scene again: the streaming scene with surfaces (surfaces_clip) came
out as one of two images in runs of one and the same checkout on this machine (the same scene hash
and triangle count; the isosurface's triangles were identical in every run; cause not found, see
bench/results/golden.md).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DEMO = os.path.join(os.path.dirname(HERE), "assets", "demo.vtu")
BASE = [DEMO, "--field", "density", "--size", "64", "48", "--opacity", "0.3", "--unit-length", "0.1",
        "--quiet"]
PBVR = ["--lr", "4", "--ls", "2", "--seed", "7"]
CLIP = ["--clip-plane", "0", "0", "0", "1", "0.2", "0"]
SCENES = {
    "opbr": ["render", *BASE, *PBVR],
    "ipbr": ["render", *BASE, *PBVR, "--method", "ipbr"],
    "hybrid": ["render", *BASE, *PBVR, "--method", "hybrid"],
    "stratified": ["render", *BASE, *PBVR, "--method", "ipbr", "--sampling", "stratified", "--strata", "2"],
    "stored": ["render", *BASE, *PBVR, "--path", "stored"],
    "surfaces_clip": ["render", *BASE, *PBVR, *CLIP, "--boundary", "0.3", "--isosurface", "0.5"],
    "stored_surfaces_clip": ["render", *BASE, *PBVR, "--path", "stored", *CLIP, "--boundary", "0.3"],
    "denoise": ["render", *BASE, *PBVR, "--denoise"],
    "ipbr_denoise_ortho": ["render", *BASE, *PBVR, "--method", "ipbr", "--denoise", "--camera", "@ortho"],
    "reference": ["reference", *BASE, *CLIP],
}
ORTHO = {"type": "ortho", "position": [3.0, -4.0, 2.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0],
         "ortho_scale": 3.0}


def render(out_dir: str, names=()) -> None:
    os.makedirs(out_dir, exist_ok=True)
    cam = os.path.join(out_dir, "ortho_camera.json")
    with open(cam, "w") as f:
        json.dump(ORTHO, f)
    for name, argv in SCENES.items():
        if names and name not in names:
            continue
        argv = [cam if a == "@ortho" else a for a in argv]
        out = os.path.join(out_dir, f"{name}.exr")
        r = subprocess.run([sys.executable, "-m", "pbvr", *argv, "--out", out], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"{name}: exit {r.returncode}\n{r.stderr}")
        print(f"{name}: {out}", flush=True)


def compare(a: str, b: str) -> int:
    sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
    from pbvr.addon.core import exr

    bad = 0
    for name in SCENES:
        ca, _ = exr.read_exr(os.path.join(a, f"{name}.exr"))
        cb, _ = exr.read_exr(os.path.join(b, f"{name}.exr"))
        diff = []
        for k in sorted(set(ca) | set(cb)):
            if k not in ca or k not in cb:
                diff.append(f"{k} only in one")
            elif ca[k].tobytes() != cb[k].tobytes():
                d = np.abs(ca[k].astype(np.float64) - cb[k].astype(np.float64))
                diff.append(f"{k} max |diff| {np.nanmax(d):.3g}")
        bad += bool(diff)
        print(f"{name}: " + ("same, bit for bit" if not diff else "; ".join(diff)))
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "render":
        render(sys.argv[2], sys.argv[3:])
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    else:
        raise SystemExit(__doc__)
