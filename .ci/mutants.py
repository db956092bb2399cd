#!/usr/bin/env python3
"""Mutation check (issue 15 §8): small plausible bugs that the test suite must catch.

    .venv/bin/python .ci/mutants.py [--list] [--only NAME ...] [--no-baseline] [--keep]
    make mutants

The project's files (tracked and untracked-but-not-ignored, as they are in the working tree) are
copied to a temporary folder; ``.venv`` is symlinked, and a ``pbvr`` link to the copy is put first
on PYTHONPATH (the venv's own ``pbvr`` link points at this checkout), so the tests, Blender and the
``python -m pbvr`` children all run the copy. ``PBVR_REAL_DATA`` points at ../shared/data/real.

Each mutant is a list of (file, old text, new text) patches on the code that actually renders:
the streaming kernels (gpu_shaders/stream_*.glsl, addon/render/ensemble.py, addon/core/streaming.py) or
the stored-particle path (gpu_shaders/particle_*.glsl, addon/render/gpu_renderer.py,
addon/core/sampling.py). Every old text must occur exactly once, or the script stops with an
error: a mutant cannot go stale silently. The baseline (no mutant) runs the union of the tests
first and must pass; then each mutant runs its tests (``-x``) and is *caught* when a test fails.
The exit status is 1 if any mutant survives (or the baseline fails), 2 on a stale patch.

Not part of CI's time: 23 mutants and the baseline in a few minutes on the 2-core llvmpipe machine.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REAL = os.environ.get("PBVR_REAL_DATA") or os.path.join(os.path.dirname(ROOT), "shared", "data", "real")

INV = "tests/test_invariants.py"
STREAM = "tests/test_streaming.py"


@dataclass
class Mutant:
    name: str
    what: str
    patches: list  # (file, old, new)
    tests: list  # pytest node ids (or files)
    result: dict = field(default_factory=dict)


MUTANTS = [
    # -- density off by 2% --------------------------------------------------------------------
    Mutant("density_2pct_streaming", "2% more candidates per cell (λ_c × 1.02) on the streaming path",
           [("addon/core/streaming.py",
             "    lam = thin * (per_od if vol.kind == \"tet\" else",
             "    lam = 1.02 * thin * (per_od if vol.kind == \"tet\" else")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[AUTO]"]),
    Mutant("density_2pct_stored", "density scale × 0.98 for stored particles (2% fewer)",
           [("addon/core/sampling.py",
             "        self.scale = density_scale(self.radius)",
             "        self.scale = 0.98 * density_scale(self.radius)")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[STORED]"]),
    # -- Lambert ambient term 0.25 -> 0.40 (in the renderers only, not in the reference) ------------
    Mutant("ambient_streaming", "ambient term 0.40 instead of 0.25 in the streaming kernels' shade",
           [("gpu_shaders/tile_lib.glsl",
             "return dot(n, n) > 0.0 ? AMBIENT + (1.0 - AMBIENT) * abs(dot(n, LightParams.xyz)) : 1.0;",
             "return dot(n, n) > 0.0 ? 0.40 + (1.0 - 0.40) * abs(dot(n, LightParams.xyz)) : 1.0;")],
           [f"{INV}::test_lambert_shade_of_a_constant_gradient[AUTO]",
            "tests/test_pbvr_vs_reference.py"]),
    Mutant("ambient_stored", "ambient term 0.40 instead of 0.25 in the point-sprite vertex shader",
           [("gpu_shaders/particle_vert.glsl",
             "shade = AMBIENT + (1.0 - AMBIENT) * abs(dot(normalize(normal), LightParams.xyz));",
             "shade = 0.40 + (1.0 - 0.40) * abs(dot(normalize(normal), LightParams.xyz));")],
           [f"{INV}::test_lambert_shade_of_a_constant_gradient[STORED]"]),
    # -- near-plane loss: particles within 0.1 of the eye dropped -----------------------------------
    Mutant("near_plane_streaming", "the streaming splat drops centres nearer than 0.1 to the eye plane",
           [("gpu_shaders/stream_lib.glsl",
             "    if (!(depth > -r)) {\n      return;\n    }",
             "    if (!(depth > 0.1)) {\n      return;\n    }")],
           [f"{STREAM}::test_perspective_slab_from_the_eye_to_far_behind",
            f"{STREAM}::test_streaming_matches_reference"]),
    Mutant("near_plane_stored", "the point sprites drop centres nearer than 0.1 to the eye plane",
           [("gpu_shaders/particle_vert.glsl",
             "  bool visible = depth > 0.0;",
             "  bool visible = depth > 0.1;")],
           ["tests/test_hard_cases.py::test_stored_particles_near_the_eye_cover_exactly"]),
    Mutant("near_plane_3pct", "the near plane at 3% of the far distance (frame and camera clip range)",
           [("addon/render/frame.py",
             "        near = max(near - 0.01 * abs(near), far * 1e-5)",
             "        near = max(near - 0.01 * abs(near), far * 0.03)"),
            ("addon/core/camera.py",
             "            near = max(float(depth.min()) - 0.01 * span, far * 1e-5)",
             "            near = max(float(depth.min()) - 0.01 * span, far * 0.03)")],
           ["tests/test_camera_window.py::test_eye_close_to_an_opaque_volume_and_a_surface_sees_the_nearest_colour_and_depth"]),
    # -- radial instead of planar depth ----------------------------------------------------------
    Mutant("radial_depth_streaming", "Z is the distance along the pixel ray, not the planar view depth",
           [("addon/render/ensemble.py",
             "        depth = aux[..., 0].copy()",
             "        depth = aux[..., 0] / np.abs(self.camera.pixel_rays()[1] @ self.camera.forward).astype(np.float32)")],
           [f"{INV}::test_perspective_depth_is_planar_at_the_corners[AUTO]"]),
    Mutant("radial_depth_stored", "the point sprites write the distance to the centre as depth",
           [("gpu_shaders/particle_frag.glsl",
             "  out_depth = vec4(max(-c.z, 1e-30), 0.0, 0.0, 0.0);",
             "  out_depth = vec4(max(length(c), 1e-30), 0.0, 0.0, 0.0);")],
           [f"{INV}::test_perspective_depth_is_planar_at_the_corners[STORED]"]),
    # -- a reversed colour map -----------------------------------------------------------------------
    Mutant("reversed_colormap_streaming", "the colour kernel looks the colour up at 1 − s'",
           [("gpu_shaders/stream_color_comp.glsl",
             "  vec3 rgb = tf_lookup(1, cd.s).yzw;",
             "  vec3 rgb = tf_lookup(1, 1.0 - cd.s).yzw;")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[AUTO]"]),
    Mutant("reversed_colormap_stored", "stored particles take the colour at lo + hi − s",
           [("addon/core/sampling.py",
             "            colors=self.tf.color(values64).astype(np.float32).reshape(-1, 3),",
             "            colors=self.tf.color(sum(self.tf.scalar_range) - values64).astype(np.float32).reshape(-1, 3),")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[STORED]"]),
    # -- the Jacobian dropped for curved (non-affine) cells -----------------------------------------
    Mutant("jacobian_streaming", "trilinear cells thinned by |det J| at the cell centre, not at the point",
           [("gpu_shaders/stream_lib.glsl",
             "  float h = abs(dot(dr.xyz, cross(ds.xyz, dt.xyz)));\n  c.xi = xi;",
             "  vec4 q0, dr0, ds0, dt0;\n  hex_eval(c.cell, vec3(0.5), q0, dr0, ds0, dt0);\n"
             "  float h = abs(dot(dr0.xyz, cross(ds0.xyz, dt0.xyz)));\n  c.xi = xi;")],
           [f"{STREAM}::test_trilinear_cells_stream_exactly"]),
    Mutant("jacobian_stored", "non-affine cells (quadratic, stored path) thinned by the mean |det J| of a piece",
           [("addon/core/sampling.py",
             "        h = np.abs(det)\n",
             "        h = np.full_like(det, np.abs(det).mean())\n")],
           ["tests/test_cells.py::test_sampled_points_are_uniform_in_a_distorted_curved_cell"]),
    # -- a depth test that keeps the farthest particle ------------------------------------------------
    Mutant("farthest_streaming", "the atomic minimum runs on 1/depth: the farthest candidate wins",
           [("gpu_shaders/stream_lib.glsl",
             "  uint bits = floatBitsToUint(max(depth, 1e-30));",
             "  uint bits = floatBitsToUint(1.0 / max(depth, 1e-30));"),
            ("gpu_shaders/stream_color_comp.glsl",
             "  if (floatBitsToUint(max(-to_view(cd.p).z, 1e-30)) != texelFetch(t_depth, q, 0).r) {",
             "  if (floatBitsToUint(1.0 / max(-to_view(cd.p).z, 1e-30)) != texelFetch(t_depth, q, 0).r) {")],
           [f"{STREAM}::test_streaming_matches_reference"]),
    Mutant("farthest_stored", "the point sprites' depth test is GREATER against a buffer cleared to 0",
           [("addon/render/gpu_renderer.py",
             "            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)\n            gpu.state.depth_test_set(\"LESS\")",
             "            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=0.0)\n            gpu.state.depth_test_set(\"GREATER\")")],
           [f"{INV}::test_perspective_depth_is_planar_at_the_corners[STORED]",
            "tests/test_hard_cases.py::test_stored_particles_near_the_eye_cover_exactly"]),
    # -- repetitions sharing one random stream -------------------------------------------------------
    Mutant("shared_stream_streaming", "every repetition's candidates and counts from repetition 0's stream",
           [("gpu_shaders/stream_lib.glsl",
             "  uvec3 h0 = pcg3d(uvec3(id, rep, seed2));\n  uvec3 h1 = pcg3d(uvec3(id, rep, seed2 + 1u));",
             "  uvec3 h0 = pcg3d(uvec3(id, 0u, seed2));\n  uvec3 h1 = pcg3d(uvec3(id, 0u, seed2 + 1u));"),
            ("addon/core/streaming.py",
             "spawn_key=(int(first + i), int(volume_index), 0x5E7)",
             "spawn_key=(0, int(volume_index), 0x5E7)")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[AUTO]"]),
    Mutant("shared_stream_stored", "every stored repetition drawn from repetition 0's stream",
           [("addon/core/sampling.py",
             "spawn_key=(int(k),)",
             "spawn_key=(0,)")],
           [f"{INV}::test_slab_alpha_and_colour_to_a_fraction_of_a_percent[STORED]"]),
    # -- the methods of issues 12 and 16 ------------------------------------------------------
    Mutant("ipbr_optical_depth", "I-PBR's exponential threshold E 3% too large (fewer ray events)",
           [("gpu_shaders/ipbr_lib.glsl",
             "  PRECISE float E = -log(1.0 - float(ipbr_uniform24(cell, sub, rep, hsh.x >> 8u)) * (1.0 / 16777216.0));",
             "  PRECISE float E = -1.03 * log(1.0 - float(ipbr_uniform24(cell, sub, rep, hsh.x >> 8u)) * (1.0 / 16777216.0));")],
           ["tests/test_ipbr.py::test_slab_alpha_matches_the_analytic_chord"]),
    Mutant("ipbr_strata_shared_key", "stratified I-PBR events keyed without their cell (the cells of a ray share strata)",
           [("gpu_shaders/ipbr_lib.glsl",
             "  uvec3 k = pcg3d(uvec3(uint(cell), where, grp));",
             "  uvec3 k = pcg3d(uvec3(0u, where, grp));")],
           ["tests/test_ipbr.py::test_stratified_events_match_the_exact_reference"]),
    Mutant("ipbr_strata_in_order", "stratified I-PBR events in slot order (no permutation, no rotation): repetition k of a group always in its k-th strata",
           [("gpu_shaders/stream_lib.glsl",
             "  uint v = (permute(i, n, key) + uniform_below(n, rot)) % n;",
             "  uint v = i % n + 0u * (permute(i, n, key) + uniform_below(n, rot));")],
           ["tests/test_ipbr.py::test_each_stratified_repetition_is_marginally_exact"]),
    Mutant("ipbr_strata_no_jitter", "stratified I-PBR events at their strata's midpoints (no jitter inside a stratum)",
           [("gpu_shaders/stream_lib.glsl",
             "  uint a = (v << 12u) + (j >> 12u); /* < n·2¹² */",
             "  uint a = (v << 12u) + 2048u + 0u * (j >> 12u);")],
           ["tests/test_ipbr.py::test_stratified_events_match_the_exact_reference"]),
    Mutant("stratified_no_jitter", "stratified block counts at the strata's midpoints (no jitter inside a stratum)",
           [("addon/core/streaming.py",
             "            out[k - first] = (perm[:, int(k - g * G)] + rk.random(n)) / G",
             "            out[k - first] = (perm[:, int(k - g * G)] + 0.5 + 0.0 * rk.random(n)) / G")],
           ["tests/test_stratified.py::test_each_repetition_block_counts_are_poisson_and_groups_are_stratified"]),
    Mutant("combined_bound_low", "a combined opacity bounded by its curves' least α over the cell, not their largest",
           [("addon/core/opacity.py",
             "        return self._combine([c.max_alpha(_col(lo, i), _col(hi, i)) for c, i in zip(self.curves, self.field_of)])",
             "        return self._combine([c.min_alpha(_col(lo, i), _col(hi, i)) for c, i in zip(self.curves, self.field_of)])")],
           ["tests/test_multifield.py::test_sampler_candidates_never_exceed_their_bound_and_count_matches"]),
    Mutant("colour_no_conversion", "colour maps and presets taken as linear (the display-to-linear conversion skipped)",
           [("addon/core/colormaps.py",
             "    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)\n    return np.where(c <= 0.04045,",
             "    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)\n    return c + 0.0 * np.where(c <= 0.04045,")],
           ["tests/test_colour.py::test_opaque_plasma_regions_are_matplotlibs_bytes",
            "tests/test_colour.py::test_cli_png_of_opaque_plasma_regions_is_matplotlibs_bytes",
            "tests/test_colour.py::test_preset_with_three_knots_round_trips_through_the_ramp_and_renders_its_bytes"]),
]


def project_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                         capture_output=True, check=True).stdout.decode()
    return [p for p in out.split("\0") if p and os.path.isfile(os.path.join(ROOT, p))]


def make_copy(dest: str) -> str:
    proj = os.path.join(dest, "proj")
    for rel in project_files():
        target = os.path.join(proj, rel)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        shutil.copy2(os.path.join(ROOT, rel), target)
    os.symlink(os.path.join(ROOT, ".venv"), os.path.join(proj, ".venv"))
    pkgs = os.path.join(dest, "pkgs")
    os.makedirs(pkgs)
    os.symlink(proj, os.path.join(pkgs, "pbvr"))  # `import pbvr` -> the copy, before site-packages
    return proj


def check_patches(proj: str, mutant: Mutant) -> None:
    for rel, old, _ in mutant.patches:
        text = open(os.path.join(proj, rel)).read()
        n = text.count(old)
        if n != 1:
            raise SystemExit(f"mutants: {mutant.name}: the text to replace occurs {n} times in {rel} "
                             f"(the mutant is stale; update .ci/mutants.py):\n{old}")


def run_tests(proj: str, env: dict, tests: list[str], stop_first: bool) -> tuple[int, str, float]:
    cmd = [os.path.join(proj, ".venv", "bin", "python"), "-m", "pytest", "-q", "-p", "no:cacheprovider",
           "-o", "addopts=", "--tb=line", "-rf"] + (["-x"] if stop_first else []) + tests
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=proj, env=env, capture_output=True, text=True)
    return p.returncode, p.stdout + p.stderr, time.perf_counter() - t0


def first_failure(output: str) -> str:
    for line in output.splitlines():
        if line.startswith(("FAILED", "ERROR")):
            return line.split(" - ")[0].replace("FAILED ", "").replace("ERROR ", "")
    return "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", action="store_true", help="list the mutants and their tests")
    ap.add_argument("--only", nargs="*", help="run only these mutants")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    args = ap.parse_args()
    mutants = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.name:30s} {m.what}\n{'':30s} {' '.join(m.tests)}")
        return 0
    tmp = tempfile.mkdtemp(prefix="pbvr-mutants-")
    t_all = time.perf_counter()
    try:
        proj = make_copy(tmp)
        for m in mutants:  # every patch applies, before anything runs
            check_patches(proj, m)
        env = dict(os.environ, PYTHONPATH=os.path.join(tmp, "pkgs") + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PBVR_REAL_DATA=REAL, PYTHONDONTWRITEBYTECODE="1")
        env.pop("PYTEST_ADDOPTS", None)
        probe = subprocess.run([os.path.join(proj, ".venv", "bin", "python"), "-c",
                                "import pbvr, os; print(os.path.realpath(pbvr.__file__))"],
                               cwd=proj, env=env, capture_output=True, text=True)
        if not probe.stdout.strip().startswith(os.path.realpath(proj)):
            raise SystemExit(f"mutants: `import pbvr` does not resolve to the copy: {probe.stdout}{probe.stderr}")
        if not args.no_baseline:
            tests = sorted({t for m in mutants for t in m.tests})
            rc, out, dt = run_tests(proj, env, tests, stop_first=False)
            print(f"baseline: {'pass' if rc == 0 else 'FAIL'} ({len(tests)} test targets, {dt:.0f} s)", flush=True)
            if rc != 0:
                print(out[-4000:])
                return 1
        survived = 0
        for m in mutants:
            originals = {}
            for rel, old, new in m.patches:
                path = os.path.join(proj, rel)
                text = open(path).read()
                originals.setdefault(rel, text)
                with open(path, "w") as f:
                    f.write(text.replace(old, new, 1))
            try:
                rc, out, dt = run_tests(proj, env, m.tests, stop_first=True)
            finally:
                for rel, text in originals.items():
                    with open(os.path.join(proj, rel), "w") as f:
                        f.write(text)
            caught = rc == 1  # tests failed (rc 2-5: interrupted, internal or usage errors, no tests)
            if not caught:
                survived += 1
            m.result = {"caught": caught, "rc": rc, "by": first_failure(out) if caught else "", "s": dt}
            print(f"{m.name:30s} {'caught' if caught else 'SURVIVED':8s} {dt:6.0f} s  "
                  f"{m.result['by'] if caught else f'(pytest exit code {rc})'}", flush=True)
            if rc not in (0, 1):
                print(out[-3000:])
        total = time.perf_counter() - t_all
        print(f"{len(mutants) - survived} of {len(mutants)} mutants caught in {total:.0f} s")
        return 1 if survived else 0
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
