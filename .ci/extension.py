#!/usr/bin/env python3
"""Build helpers for the PBVR Blender extension (used by the Makefile and the tests).

Subcommands (run with the venv's Python, which has the ``bpy`` wheel and so Blender's
extension CLI):

  wheels    download the wheels that blender_manifest.toml lists into ./wheels/ (only the
            missing ones) with ``pip download``, and check that the files agree with the list
  build     ``wheels``, then Blender's ``blender_ext.py build --split-platforms`` and
            ``validate``: one zip per platform, <id>-<version>-<platform>.zip, each with that
            platform's wheels only (``--platform P`` builds only P; repeatable)
  validate  ``blender_ext.py validate ZIP`` (default: every platform's zip in dist/)
  closure   print the wheel list for the manifest, computed from the packages installed in the
            running Python (runtime dependencies of pyvista, OpenEXR, meshio, matplotlib and numba,
            less what Blender ships), for every platform and both Pythons (3.11 and 3.13)

The wheel pins live in the manifest only: ``name==version`` and the platform are read back from
each filename, so ``wheels`` downloads exactly the listed files, whatever the platform. The
manifest lists the wheels of every platform in ``platforms``; a build stages the source with a
manifest reduced to the platforms asked for (Blender's split build packs every listed platform).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "blender_manifest.toml"
WHEEL_DIR = ROOT / "wheels"

# The Pythons and platforms of the wheels we bundle. Blender 4.2 to 5.0 run CPython 3.11, Blender
# 5.1 to 5.3 CPython 3.13: every zip carries the wheels of both, and Blender installs those of its
# own Python (it reads the Python versions a zip serves from its wheels' tags). Blender for Linux
# needs glibc 2.28, so manylinux_2_28 wheels and older are fine; Blender for macOS needs macOS 11.2,
# so macosx_11_0 wheels and older.
PYTHONS = ("3.11", "3.13")
PIP_PLATFORMS = ("manylinux_2_28_x86_64", "manylinux2014_x86_64")
# Blender platform -> the pip platform tags `closure` resolves it with (universal2 wheels serve both
# macOS platforms: Blender's split build packs one into each).
PLATFORM_TAGS = {
    "linux-x64": PIP_PLATFORMS,
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_12_0_arm64", "macosx_11_0_arm64", "macosx_10_9_universal2"),
    "macos-x64": ("macosx_10_9_universal2", "macosx_11_0_x86_64"),
}

# Top-level runtime requirements of the add-on that Blender does not provide.
RUNTIME_ROOTS = ("pyvista", "OpenEXR", "meshio", "matplotlib", "numba")

# Requirements of the closure on macOS only (pyvista: `pyobjc-framework-Cocoa; sys_platform ==
# "darwin"`, for its plotting windows), pinned here because the venv (Linux) cannot resolve them.
MACOS_EXTRA = ["pyobjc-core==13.1", "pyobjc-framework-cocoa==13.1"]

# Runtime packages a platform goes without: llvmlite (and so numba, the CPU engine's compiler) has
# no macOS x86_64 wheels of this version; there the engine reports that it is missing and renders
# on the GPU, which an Intel Mac has. (Its arm64 wheels need macOS 12.)
NOT_ON = {"macos-x64": {"numba", "llvmlite"}}

# Modules that Blender bundles in its own Python (so never as wheels of an extension).
BLENDER_BUNDLED = {
    "numpy", "requests", "certifi", "urllib3", "idna", "charset-normalizer", "zstandard",
    "cython", "autopep8", "pycodestyle",
}

WHEEL_RE = re.compile(
    r"^(?P<name>[^-]+)-(?P<version>[^-]+)(-(?P<build>\d[^-]*))?-(?P<py>[^-]+)-(?P<abi>[^-]+)-(?P<plat>[^-]+)\.whl$"
)


def norm_name(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def bpy_scripts_dir() -> Path:
    """Blender's ``scripts`` folder inside the installed ``bpy`` wheel (not imported: fast)."""
    purelib = Path(sysconfig.get_paths()["purelib"])
    candidates = sorted((purelib / "bpy").glob("[0-9]*.[0-9]*/scripts"))
    if not candidates:
        raise SystemExit(f"error: no bpy wheel found under {purelib} (run `make setup`)")
    return candidates[-1]


def blender_ext_cli() -> Path:
    return bpy_scripts_dir() / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def blender_valid_tags() -> Path:
    return bpy_scripts_dir() / "modules" / "_bpy_internal" / "extensions" / "tags.py"


def read_manifest(path: Path = MANIFEST) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def manifest_wheels(manifest: dict | None = None) -> list[str]:
    """Wheel filenames (basenames) listed in the manifest; they must live in ./wheels/."""
    manifest = read_manifest() if manifest is None else manifest
    names = []
    for entry in manifest.get("wheels", []):
        if not entry.startswith("./wheels/") or "/" in entry[len("./wheels/"):]:
            raise SystemExit(f"error: manifest wheel {entry!r} is not directly under ./wheels/")
        names.append(entry[len("./wheels/"):])
    return names


def requirement_of(wheel: str) -> str:
    m = WHEEL_RE.match(wheel)
    if not m:
        raise SystemExit(f"error: {wheel!r} is not a wheel filename")
    return f"{m['name']}=={m['version']}"


def zip_name(platform: str, manifest: dict | None = None) -> str:
    """The split build's name for one platform's zip: ``pbvr-0.1.0-linux_x64.zip``."""
    manifest = read_manifest() if manifest is None else manifest
    return f"{manifest['id']}-{manifest['version']}-{platform.replace('-', '_')}.zip"


def manifest_platforms(manifest: dict | None = None) -> list[str]:
    manifest = read_manifest() if manifest is None else manifest
    return list(manifest.get("platforms", []))


def wheel_platforms(wheel: str) -> set[str] | None:
    """The Blender platforms a wheel filename serves: None for a pure wheel (``any``: all of them).

    ``manylinux*_x86_64`` -> linux-x64, ``win_amd64`` -> windows-x64, ``macosx_*_arm64`` ->
    macos-arm64, ``macosx_*_x86_64`` -> macos-x64, ``macosx_*_universal2`` -> both macOS ones (the
    rule of Blender's ``blender_platforms_from_wheel_platform``)."""
    m = WHEEL_RE.match(wheel)
    if not m:
        raise SystemExit(f"error: {wheel!r} is not a wheel filename")
    if m["plat"] == "any":
        return None
    out = set()
    for tag in m["plat"].split("."):
        if tag.startswith(("manylinux", "musllinux", "linux")) and tag.endswith("x86_64"):
            out.add("linux-x64")
        elif tag.startswith(("manylinux", "linux")) and tag.endswith("aarch64"):
            out.add("linux-arm64")
        elif tag == "win_amd64":
            out.add("windows-x64")
        elif tag == "win_arm64":
            out.add("windows-arm64")
        elif tag.startswith("macosx_") and tag.endswith("_arm64"):
            out.add("macos-arm64")
        elif tag.startswith("macosx_") and tag.endswith("_x86_64"):
            out.add("macos-x64")
        elif tag.startswith("macosx_") and tag.endswith("_universal2"):
            out |= {"macos-arm64", "macos-x64"}
        else:
            raise SystemExit(f"error: {wheel!r}: unknown platform tag {tag!r}")
    return out


def platform_wheels(platform: str, manifest: dict | None = None) -> list[str]:
    """The manifest's wheels that one platform's zip holds: pure wheels and that platform's."""
    return [w for w in manifest_wheels(manifest) if (p := wheel_platforms(w)) is None or platform in p]


def wheel_python(wheel: str) -> str:
    """The Python a wheel filename is for: ``3.11`` for ``cp311``; the first of PYTHONS for a wheel
    that serves any (``py3-none``, ``cp310-abi3``)."""
    m = WHEEL_RE.match(wheel)
    if not m:
        raise SystemExit(f"error: {wheel!r} is not a wheel filename")
    py = m["py"]
    if m["abi"] in ("none", "abi3") or not py.startswith("cp"):
        return PYTHONS[0]
    return f"{py[2]}.{py[3:]}"


def pip_download(requirements: list[str], dest: Path, platforms=PIP_PLATFORMS, python: str = PYTHONS[0]) -> None:
    cmd = [
        sys.executable, "-m", "pip", "download", "--quiet",
        "--only-binary=:all:", "--no-deps",
        *[arg for plat in platforms for arg in ("--platform", plat)],
        "--python-version", python, "--implementation", "cp",
        "-d", str(dest), *requirements,
    ]
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


def fetch_wheels(wheel_dir: Path = WHEEL_DIR, platforms: list[str] | None = None) -> list[Path]:
    """Make ./wheels/ hold every wheel the manifest lists (of ``platforms``, default all),
    downloading only the missing ones: each with its own platform tags, so pip fetches exactly
    that file whatever the platform.

    The files pip picks for the pinned versions must be exactly the listed filenames: a mismatch
    (say a new build or platform tag) stops the build with what to change in the manifest.
    """
    all_wheels = manifest_wheels()
    if len(set(all_wheels)) != len(all_wheels):
        raise SystemExit("error: blender_manifest.toml lists a wheel twice")
    wanted = sorted({w for p in (platforms or manifest_platforms()) for w in platform_wheels(p)})
    wheel_dir.mkdir(exist_ok=True)
    missing = [w for w in wanted if not (wheel_dir / w).is_file()]
    if missing:
        with tempfile.TemporaryDirectory(prefix="pbvr-wheels-", dir=wheel_dir) as tmp:
            groups: dict[tuple, list[str]] = {}
            for w in missing:
                plat = WHEEL_RE.match(w)["plat"]
                plats = PIP_PLATFORMS if plat == "any" else tuple(plat.split("."))
                groups.setdefault((plats, wheel_python(w)), []).append(w)
            for (plats, python), group in sorted(groups.items()):
                with tempfile.TemporaryDirectory(dir=tmp) as one:  # one Python's pick at a time
                    pip_download([requirement_of(w) for w in group], Path(one), plats, python)
                    for f in Path(one).glob("*.whl"):
                        os.replace(f, Path(tmp) / f.name)
            got = sorted(p.name for p in Path(tmp).glob("*.whl"))
            if sorted(missing) != got:
                raise SystemExit(
                    "error: the wheels pip downloaded do not match blender_manifest.toml:\n"
                    f"  listed, not downloaded: {sorted(set(missing) - set(got))}\n"
                    f"  downloaded, not listed: {sorted(set(got) - set(missing))}\n"
                    "Update the `wheels` list (see `.ci/extension.py closure`)."
                )
            for name in got:
                os.replace(Path(tmp) / name, wheel_dir / name)
    stale = sorted(p.name for p in wheel_dir.glob("*.whl") if p.name not in set(all_wheels))
    if stale:
        print(f"note: wheels/ holds wheels the manifest does not list (not packaged): {stale}")
    return [wheel_dir / w for w in wanted]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(blender_ext_cli()), *args]
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    return subprocess.run(cmd, text=True, capture_output=True)


def validate(zip_path: Path) -> None:
    proc = run_cli("validate", "--valid-tags", str(blender_valid_tags()), str(zip_path))
    sys.stdout.write(proc.stdout)
    sys.stderr.write(proc.stderr)
    if proc.returncode != 0:
        raise SystemExit(f"error: validate failed with exit code {proc.returncode}")


# Top-level paths never copied into the staging folder (the manifest's excludes drop the rest).
STAGE_SKIP = {".git", ".venv", ".venvs", "wheels", "dist", "out", "build", "bench", "tests", ".ci", ".hypothesis",
              ".pytest_cache", "__pycache__"}


def staged_manifest(text: str, platforms: list[str], wheels: list[str]) -> str:
    """The manifest's text with ``platforms`` and ``wheels`` replaced (everything else as it is)."""
    plat = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]"
    whl = "wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]"
    text, n1 = re.subn(r"^platforms\s*=\s*\[[^\]]*\]", plat, text, count=1, flags=re.M)
    text, n2 = re.subn(r"^wheels\s*=\s*\[[^\]]*\]", whl, text, count=1, flags=re.M)
    if (n1, n2) != (1, 1):
        raise SystemExit("error: blender_manifest.toml has no top-level `platforms = [...]` / `wheels = [...]`")
    return text


def stage(folder: Path, platforms: list[str]) -> Path:
    """Copy the package into ``folder`` with a manifest reduced to ``platforms`` and their wheels
    (hard links where the file system allows)."""
    def ignore(dirpath, names):
        top = Path(dirpath).resolve() == ROOT
        return {n for n in names if n == "__pycache__" or n.endswith(".pyc") or (top and n in STAGE_SKIP)}

    src = folder / "src"
    shutil.copytree(ROOT, src, ignore=ignore, symlinks=True)
    wheels = sorted({w for p in platforms for w in platform_wheels(p)})
    (src / "wheels").mkdir()
    for w in wheels:
        try:
            os.link(WHEEL_DIR / w, src / "wheels" / w)
        except OSError:
            shutil.copy2(WHEEL_DIR / w, src / "wheels" / w)
    (src / MANIFEST.name).write_text(staged_manifest(MANIFEST.read_text(), platforms, wheels))
    return src


def build(output_dir: Path, platforms: list[str] | None = None) -> list[Path]:
    """One validated zip per platform (Blender's ``--split-platforms`` build of a staged copy)."""
    platforms = platforms or manifest_platforms()
    unknown = sorted(set(platforms) - set(manifest_platforms()))
    if unknown:
        raise SystemExit(f"error: platforms not in blender_manifest.toml: {unknown}")
    fetch_wheels(platforms=platforms)
    output_dir.mkdir(parents=True, exist_ok=True)
    WHEEL_DIR.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="pbvr-stage-", dir=WHEEL_DIR) as tmp:
        src = stage(Path(tmp), platforms)
        proc = run_cli(
            "build", "--source-dir", str(src), "--output-dir", str(output_dir), "--split-platforms",
            "--valid-tags", str(blender_valid_tags()),
        )
    sys.stdout.write(proc.stdout)
    sys.stderr.write(proc.stderr)
    zips = [output_dir / zip_name(p) for p in platforms]
    if proc.returncode != 0 or not all(z.is_file() for z in zips):
        raise SystemExit(f"error: build failed with exit code {proc.returncode}")
    for z in zips:
        validate(z)
        print(f"built {z} ({z.stat().st_size / 2**20:.1f} MiB)")
    return zips


def closure() -> list[str]:
    """Requirements (name==version) of the installed runtime closure, less Blender's own."""
    import importlib.metadata as md

    from packaging.requirements import Requirement

    seen: dict[str, str] = {}
    stack = list(RUNTIME_ROOTS)
    while stack:
        name = stack.pop()
        key = norm_name(name)
        if key in seen:
            continue
        dist = md.distribution(name)
        seen[key] = dist.version
        for req in dist.requires or []:
            r = Requirement(req)
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                stack.append(r.name)
    return [f"{k}=={v}" for k, v in sorted(seen.items()) if k not in BLENDER_BUNDLED]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("wheels")
    b = sub.add_parser("build")
    b.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    for p in (w, b):
        p.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS),
                       help="only this platform (repeatable; default: every platform of the manifest)")
    v = sub.add_parser("validate")
    v.add_argument("zip", type=Path, nargs="*", help="default: OUTPUT_DIR/<id>-<version>-<platform>.zip, each")
    v.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    sub.add_parser("closure")
    args = ap.parse_args(argv)

    if args.cmd == "wheels":
        for path in fetch_wheels(platforms=args.platform):
            print(path.relative_to(ROOT))
    elif args.cmd == "build":
        build(args.output_dir.resolve(), args.platform)
    elif args.cmd == "validate":
        for z in args.zip or [args.output_dir / zip_name(p) for p in manifest_platforms()]:
            validate(z)
    elif args.cmd == "closure":
        reqs = closure()
        seen: dict[str, str] = {}
        for plat, tags in PLATFORM_TAGS.items():
            for python in PYTHONS:
                with tempfile.TemporaryDirectory() as tmp:
                    plat_reqs = [r for r in reqs if norm_name(r.partition("==")[0]) not in NOT_ON.get(plat, ())]
                    pip_download(plat_reqs + (MACOS_EXTRA if plat.startswith("macos") else []), Path(tmp), tags, python)
                    for name in sorted(p.name for p in Path(tmp).glob("*.whl")):
                        seen.setdefault(name, plat)
        def key(name):  # one distribution for one Python
            return requirement_of(name), WHEEL_RE.match(name)["py"]

        mac_universal = {key(n) for n in seen if n.endswith("universal2.whl")}
        print("wheels = [")
        for name in sorted(seen):
            if name.endswith(("x86_64.whl", "arm64.whl")) and "macosx" in name and key(name) in mac_universal:
                continue  # the universal2 wheel serves both macOS zips: one per zip and Python
            print(f'  "./wheels/{name}",')
        print("]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
