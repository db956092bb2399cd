#!/usr/bin/env python3
"""Build helpers for the PBVR Blender extension (used by the Makefile and the tests).

Subcommands (run with the venv's Python, which has the ``bpy`` wheel and so Blender's
extension CLI):

  wheels    download the wheels that blender_manifest.toml lists into ./wheels/ (only the
            missing ones) with ``pip download``, and check that the files agree with the list
  build     ``wheels``, then Blender's ``blender_ext.py build`` and ``validate``; prints the zip
  validate  ``blender_ext.py validate ZIP`` (default: dist/<id>-<version>.zip)
  closure   print the wheel list for the manifest, computed from the packages installed in the
            running Python (runtime dependencies of pyvista and OpenEXR, less what Blender ships)

The wheel pins live in the manifest only: ``name==version`` is read back from each filename.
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

# The Python and platform of the wheels we bundle (Blender 4.2 to 5.0 ship CPython 3.11; Blender
# for Linux needs glibc 2.28, so manylinux_2_28 wheels and older are fine).
PYTHON_VERSION = "3.11"
ABI = "cp311"
PIP_PLATFORMS = ("manylinux_2_28_x86_64", "manylinux2014_x86_64")

# Top-level runtime requirements of the add-on that Blender does not provide.
RUNTIME_ROOTS = ("pyvista", "OpenEXR", "meshio")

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


def zip_name(manifest: dict | None = None) -> str:
    manifest = read_manifest() if manifest is None else manifest
    return f"{manifest['id']}-{manifest['version']}.zip"


def pip_download(requirements: list[str], dest: Path) -> None:
    cmd = [
        sys.executable, "-m", "pip", "download", "--quiet",
        "--only-binary=:all:", "--no-deps",
        *[arg for plat in PIP_PLATFORMS for arg in ("--platform", plat)],
        "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", ABI,
        "-d", str(dest), *requirements,
    ]
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


def fetch_wheels(wheel_dir: Path = WHEEL_DIR) -> list[Path]:
    """Make ./wheels/ hold every wheel the manifest lists, downloading only the missing ones.

    The files pip picks for the pinned versions must be exactly the listed filenames: a mismatch
    (say a new build or platform tag) stops the build with what to change in the manifest.
    """
    wanted = manifest_wheels()
    if len(set(wanted)) != len(wanted):
        raise SystemExit("error: blender_manifest.toml lists a wheel twice")
    wheel_dir.mkdir(exist_ok=True)
    missing = [w for w in wanted if not (wheel_dir / w).is_file()]
    if missing:
        with tempfile.TemporaryDirectory(prefix="pbvr-wheels-", dir=wheel_dir) as tmp:
            pip_download([requirement_of(w) for w in missing], Path(tmp))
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
    stale = sorted(p.name for p in wheel_dir.glob("*.whl") if p.name not in set(wanted))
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


def build(output_dir: Path) -> Path:
    fetch_wheels()
    output_dir.mkdir(parents=True, exist_ok=True)
    proc = run_cli(
        "build", "--source-dir", str(ROOT), "--output-dir", str(output_dir),
        "--valid-tags", str(blender_valid_tags()),
    )
    sys.stdout.write(proc.stdout)
    sys.stderr.write(proc.stderr)
    zip_path = output_dir / zip_name()
    if proc.returncode != 0 or not zip_path.is_file():
        raise SystemExit(f"error: build failed with exit code {proc.returncode}")
    validate(zip_path)
    print(f"built {zip_path} ({zip_path.stat().st_size / 2**20:.1f} MiB)")
    return zip_path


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
    sub.add_parser("wheels")
    b = sub.add_parser("build")
    b.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    v = sub.add_parser("validate")
    v.add_argument("zip", type=Path, nargs="?", help="default: OUTPUT_DIR/<id>-<version>.zip")
    v.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    sub.add_parser("closure")
    args = ap.parse_args(argv)

    if args.cmd == "wheels":
        for path in fetch_wheels():
            print(path.relative_to(ROOT))
    elif args.cmd == "build":
        build(args.output_dir.resolve())
    elif args.cmd == "validate":
        validate(args.zip if args.zip is not None else args.output_dir / zip_name())
    elif args.cmd == "closure":
        reqs = closure()
        with tempfile.TemporaryDirectory() as tmp:
            pip_download(reqs, Path(tmp))
            print("wheels = [")
            for name in sorted(p.name for p in Path(tmp).glob("*.whl")):
                print(f'  "./wheels/{name}",')
            print("]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
