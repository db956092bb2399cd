"""The Blender extension package: manifest, build, validation, install into a scratch Blender
user folder, and a render of the demo through the *installed* add-on.

The zip is built once per test session (``.ci/extension.py build``, the same code as
``make extension``: the pinned wheels are downloaded into ./wheels/ on first use). Blender
runs in fresh subprocesses of the venv's Python, with ``BLENDER_USER_RESOURCES`` pointing to a
temporary folder, so the developer's own Blender settings are never touched and the installed
package (``bl_ext.user_default.pbvr``) is a different module from the venv's ``pbvr`` link.
"""
from __future__ import annotations

import fcntl
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

# one xdist worker runs this module (`--dist loadgroup`): the zips are built once per run
pytestmark = pytest.mark.xdist_group("extension")

ROOT = Path(__file__).resolve().parent.parent
MANIFEST_PATH = ROOT / "blender_manifest.toml"
DEMO = ROOT / "assets" / "demo.vtu"
EXR_CHANNELS = {"R", "G", "B", "A", "Z", "error.R", "error.G", "error.B", "error.A"}
BLENDER_BUNDLED = {"numpy", "requests", "certifi", "urllib3", "idna", "charset-normalizer", "charset_normalizer",
                   "zstandard", "cython"}


def _load_extension_tools():
    spec = importlib.util.spec_from_file_location("pbvr_ci_extension", ROOT / ".ci" / "extension.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ext = _load_extension_tools()


@pytest.fixture(scope="session")
def manifest() -> dict:
    with open(MANIFEST_PATH, "rb") as fh:
        return tomllib.load(fh)


PLATFORMS = ["linux-x64", "windows-x64", "macos-arm64", "macos-x64"]


@pytest.fixture(scope="session")
def extension_zips(tmp_path_factory) -> dict[str, Path]:
    """Build (and validate) the extension once per session into a temporary folder: one zip per
    platform (Blender's split-platforms build). With PBVR_EXTENSION_DIST set (the test matrix
    does), the zips are built there by the first Blender's run and the other Blenders install
    those same files."""
    shared = os.environ.get("PBVR_EXTENSION_DIST")
    out = Path(shared) if shared else tmp_path_factory.mktemp("extension-dist")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "w") as lock:  # one build at a time into a shared folder
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (shared and all((out / ext.zip_name(p)).is_file() for p in PLATFORMS)):
            proc = subprocess.run(
                [sys.executable, str(ROOT / ".ci" / "extension.py"), "build", "--output-dir", str(out)],
                cwd=ROOT, capture_output=True, text=True, timeout=1200,
            )
            assert proc.returncode == 0, f"extension build failed:\n{proc.stdout}\n{proc.stderr}"
    zips = {p: out / ext.zip_name(p) for p in PLATFORMS}
    for p, z in zips.items():
        assert z.is_file(), (p, proc.stdout)
    assert sorted(x.name for x in out.glob("*.zip")) == sorted(z.name for z in zips.values())
    return zips


@pytest.fixture(scope="session")
def extension_zip(extension_zips) -> Path:
    """The zip of the platform this runs on (the only one that can be installed here)."""
    return extension_zips["linux-x64"]


def _run_blender_script(script: str, *args: str, cwd: Path, timeout: int = 900,
                        isolated: bool = False) -> tuple[dict, str]:
    """Run ``script`` in a fresh Python of the venv; it prints one JSON line prefixed RESULT:.

    ``cwd`` is a scratch folder, so that nothing is imported from the repository by accident;
    ``isolated``: without the venv's site-packages and PYTHON* variables (-S -I)."""
    env = dict(os.environ)
    env.pop("BLENDER_USER_RESOURCES", None)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    proc = subprocess.run(
        [sys.executable, *(["-S", "-I"] if isolated else []), "-c", script, *args], cwd=cwd,
        capture_output=True, text=True, timeout=timeout, env=env,
    )
    log = f"--- stdout\n{proc.stdout[-20000:]}\n--- stderr\n{proc.stderr[-20000:]}"
    results = [line[len("RESULT:"):] for line in proc.stdout.splitlines() if line.startswith("RESULT:")]
    assert proc.returncode == 0 and results, f"Blender subprocess failed (exit {proc.returncode})\n{log}"
    return json.loads(results[-1]), log


# -- manifest (no build needed) -----------------------------------------------------------------
def test_manifest_fields(manifest):
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "pbvr"
    assert manifest["name"] == "PBVR"
    assert manifest["type"] == "add-on"
    assert manifest["version"] == "0.1.0"
    # 4.2 LTS up to and including 5.3 (blender_version_max is the first version not supported)
    assert manifest["blender_version_min"] == "4.2.0"
    assert manifest["blender_version_max"] == "5.4.0"
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert manifest["platforms"] == PLATFORMS
    assert manifest["permissions"]["files"]
    assert manifest["tagline"] and len(manifest["tagline"]) <= 64
    assert manifest["website"].startswith("https://")
    assert manifest["copyright"] and all(c.split(" ", 1)[0].replace("-", "").isdigit() for c in manifest["copyright"])
    assert "GNU GENERAL PUBLIC LICENSE" in (ROOT / "LICENSE").read_text()[:200]


def _expected_platforms(plat: str) -> set[str]:
    """Which zips a wheel's platform tag belongs in (written out here, not taken from Blender)."""
    if plat == "any":
        return set(PLATFORMS)
    out = set()
    for tag in plat.split("."):
        if "linux" in tag and tag.endswith("x86_64"):
            out.add("linux-x64")
        elif tag == "win_amd64":
            out.add("windows-x64")
        elif tag.startswith("macosx_11_0_arm64") or (tag.startswith("macosx_") and tag.endswith("_arm64")):
            out.add("macos-arm64")
        elif tag.startswith("macosx_") and tag.endswith("_x86_64"):
            out.add("macos-x64")
        elif tag.startswith("macosx_") and tag.endswith("_universal2"):
            out |= {"macos-arm64", "macos-x64"}
    assert out, plat
    return out


PYTHON_TAGS = ("cp311", "cp313")  # Blender 4.2-5.0, Blender 5.1-5.3
# llvmlite's arm64 wheels (and so numba's) need macOS 12; every other wheel runs on Blender's
# oldest macOS, 11.2. numba and llvmlite have no macOS x86_64 wheels (that zip goes without).
MACOS_12 = {"llvmlite", "numba"}


def _python_of(m) -> str | None:
    """The Python tag a wheel is for, None for one that serves every Python (pure or abi3)."""
    return None if m["abi"] in {"none", "abi3"} else m["py"]


def test_manifest_wheels_are_cp311_and_cp313_for_the_listed_platforms_and_not_blender_bundled(manifest):
    wheels = ext.manifest_wheels(manifest)
    assert wheels, "no wheels listed"
    assert len(set(wheels)) == len(wheels)
    names = set()
    for w in wheels:
        m = ext.WHEEL_RE.match(w)
        assert m, w
        names.add(ext.norm_name(m["name"]))
        assert m["py"] in {"py3", "py2.py3", "cp310", *PYTHON_TAGS}, w
        assert m["abi"] in {"none", "abi3", *PYTHON_TAGS}, w
        assert _expected_platforms(m["plat"]) <= set(PLATFORMS), w
        if "macosx" in m["plat"]:  # Blender for macOS needs macOS 11.2: no wheel for a newer one
            bound = (12, 0) if ext.norm_name(m["name"]) in MACOS_12 else (11, 2)
            for tag in m["plat"].split("."):
                assert tuple(map(int, tag.split("_")[1:3])) <= bound, w
    assert not names & {ext.norm_name(n) for n in BLENDER_BUNDLED}, "Blender ships these already"
    assert {"pyvista", "vtk", "openexr", "numba"} <= names
    # every platform gets exactly one wheel of each distribution for each Python, and a binary
    # distribution has a wheel for both Pythons
    for plat in PLATFORMS:
        for py in PYTHON_TAGS:
            mine = [ext.norm_name(m["name"]) for m in map(ext.WHEEL_RE.match, wheels)
                    if plat in _expected_platforms(m["plat"]) and _python_of(m) in (None, py)]
            assert len(mine) == len(set(mine)), (plat, py, sorted(mine))
            want = {"pyvista", "vtk", "openexr", "matplotlib", "pillow"}
            if plat != "macos-x64":
                want |= MACOS_12
            assert want <= set(mine), (plat, py)
        binary = {(ext.norm_name(m["name"]), _python_of(m)) for m in map(ext.WHEEL_RE.match, wheels)
                  if plat in _expected_platforms(m["plat"]) and _python_of(m)}
        assert {n for n, py in binary if py == "cp311"} == {n for n, py in binary if py == "cp313"}, plat


def test_manifest_wheels_match_the_runtime_closure_of_the_venv(manifest):
    """The bundled wheels are exactly pyvista's and OpenEXR's installed dependency closure (less
    Blender's own modules), at the installed versions; a dependency bump must update both."""
    listed = {ext.norm_name(r.split("==")[0]): r.split("==")[1]  # one version for both Pythons
              for r in map(ext.requirement_of, ext.manifest_wheels(manifest))}
    assert len(listed) == len({ext.requirement_of(w) for w in ext.manifest_wheels(manifest)})
    installed = {ext.norm_name(r.split("==")[0]): r.split("==")[1] for r in ext.closure()}
    macos_only = {ext.norm_name(r.split("==")[0]): r.split("==")[1] for r in ext.MACOS_EXTRA}
    assert listed == {**installed, **macos_only}
    for w in ext.manifest_wheels(manifest):  # the macOS-only requirements are in the macOS zips only
        m = ext.WHEEL_RE.match(w)
        if ext.norm_name(m["name"]) in macos_only:
            assert _expected_platforms(m["plat"]) == {"macos-arm64", "macos-x64"}, w


def test_build_excludes_development_folders(manifest):
    patterns = manifest["build"]["paths_exclude_pattern"]
    for p in ("/tests/", "/bench/", "/.ci/", "/.venv/", "/.venvs/", "/out/", "/dist/", "__pycache__/", "/.git/", "/.github/",
              "/wheels/"):
        assert p in patterns, p


# -- the built zip ------------------------------------------------------------------------------
def test_zip_validates_with_blender_cli(extension_zip):
    proc = subprocess.run(
        [sys.executable, str(ext.blender_ext_cli()), "validate", "--valid-tags", str(ext.blender_valid_tags()),
         str(extension_zip)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_zip_contents(extension_zip, manifest):
    with zipfile.ZipFile(extension_zip) as zf:
        names = set(zf.namelist())
        packed_manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert "blender_manifest.toml" in names, "the manifest must be at the top of the zip"
    assert "__init__.py" in names
    assert "LICENSE" in names
    assert packed_manifest["id"] == manifest["id"] and packed_manifest["version"] == manifest["version"]
    packed_wheels = {n for n in names if n.endswith(".whl")}
    assert packed_wheels == {w.removeprefix("./") for w in manifest["wheels"]
                             if "linux-x64" in _expected_platforms(ext.WHEEL_RE.match(w.split("/")[-1])["plat"])}
    shaders = sorted(p.name for p in (ROOT / "gpu_shaders").glob("*.glsl"))
    assert shaders, "no gpu_shaders/*.glsl in the repository"
    for s in shaders:
        assert f"gpu_shaders/{s}" in names, s
    for n in names:
        top = n.split("/", 1)[0]
        assert top not in {"tests", "bench", ".ci", ".venv", ".git", ".github", "out", "dist", "build"}, n
        assert "__pycache__" not in n and not n.endswith(".pyc"), n
        assert not n.endswith(".zip"), n
    assert any(n.startswith("addon/") for n in names)
    assert any(n.startswith("operators/") for n in names)


@pytest.mark.parametrize("platform", PLATFORMS)
def test_each_platform_zip_holds_exactly_its_wheels(extension_zips, manifest, platform):
    """One zip per platform: that platform's wheels and the pure ones, each distribution once,
    the same distributions in every zip; its manifest says so ([build.generated]); the package
    files are the same in every zip. Blender's validate accepts it. (Only the Linux zip can be
    installed and run here.)"""
    z = extension_zips[platform]
    with zipfile.ZipFile(z) as zf:
        names = set(zf.namelist())
        packed = tomllib.loads(zf.read("blender_manifest.toml").decode())
    wheels = {n for n in names if n.endswith(".whl")}
    expected = {w.removeprefix("./") for w in manifest["wheels"]
                if platform in _expected_platforms(ext.WHEEL_RE.match(w.split("/")[-1])["plat"])}
    assert wheels == expected, (sorted(wheels ^ expected))
    for py in PYTHON_TAGS:  # each distribution once for each Python
        dists_py = [ext.norm_name(m["name"]) for m in (ext.WHEEL_RE.match(w.split("/")[-1]) for w in wheels)
                    if _python_of(m) in (None, py)]
        assert len(dists_py) == len(set(dists_py)), (py, sorted(dists_py))
    dists = [ext.norm_name(ext.WHEEL_RE.match(w.split("/")[-1])["name"]) for w in wheels]
    listed = {ext.norm_name(ext.WHEEL_RE.match(w.split("/")[-1])["name"]) for w in manifest["wheels"]}
    macos_only = {ext.norm_name(r.split("==")[0]) for r in ext.MACOS_EXTRA}
    absent = {ext.norm_name(n) for n in ext.NOT_ON.get(platform, ())}
    assert set(dists) == (listed if platform.startswith("macos") else listed - macos_only) - absent
    # Blender reads the Pythons a zip serves from its wheels: both, so 4.2-5.0 and 5.1-5.3 install it
    assert {_python_of(ext.WHEEL_RE.match(w.split("/")[-1])) for w in wheels} >= set(PYTHON_TAGS)
    for w in wheels:
        plat = ext.WHEEL_RE.match(w.split("/")[-1])["plat"]
        if plat != "any":
            tag = {"linux-x64": "linux", "windows-x64": "win_amd64", "macos-arm64": "macosx",
                   "macos-x64": "macosx"}[platform]
            assert tag in plat, w
            assert not (platform == "macos-x64" and plat.endswith("arm64")), w
            assert not (platform == "macos-arm64" and plat.endswith("x86_64")), w
    assert packed["build"]["generated"]["platforms"] == [platform]
    assert sorted(packed["build"]["generated"]["wheels"]) == sorted(f"./{w}" for w in wheels)
    assert packed["platforms"] == PLATFORMS  # the source list; Blender reads [build.generated]
    with zipfile.ZipFile(extension_zips["linux-x64"]) as zl:
        linux_files = {n for n in zl.namelist() if not n.endswith(".whl")}
    assert {n for n in names if not n.endswith(".whl")} == linux_files
    proc = subprocess.run(
        [sys.executable, str(ext.blender_ext_cli()), "validate", "--valid-tags", str(ext.blender_valid_tags()), str(z)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


# -- install into a scratch Blender user folder and render through it ---------------------------
INSTALL_AND_RENDER = textwrap.dedent(r'''
    import json, math, os, sys, tempfile, time
    repo, zip_path, demo, work, blender_python = sys.argv[1:6]
    sys.path.insert(0, blender_python)  # bpy and what Blender ships, nothing else of the venv
    user = os.path.join(work, "blender-user")
    os.makedirs(user, exist_ok=True)
    os.environ["BLENDER_USER_RESOURCES"] = user     # before bpy is imported
    result = {}
    t0 = time.perf_counter()
    import bpy
    result["bpy_import_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ret = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True)
    result["install_s"] = time.perf_counter() - t0
    result["install_ret"] = sorted(ret)

    import importlib
    mod = importlib.import_module("bl_ext.user_default.pbvr")
    result["module_file"] = os.path.realpath(mod.__file__)
    result["user_dir"] = os.path.realpath(user)
    result["enabled"] = "bl_ext.user_default.pbvr" in bpy.context.preferences.addons.keys()
    result["has_import_volume"] = hasattr(bpy.ops.pbvr, "import_volume")
    result["has_export_exr"] = hasattr(bpy.ops.pbvr, "export_exr")
    # Which module the registered operators come from (the installed copy, not the venv's link).
    ops = {c.bl_idname: c.__module__ for c in bpy.types.Operator.__subclasses__()
           if getattr(c, "bl_idname", "").startswith("pbvr.")}
    result["operator_modules"] = ops
    site = os.path.join(user, "extensions", ".local", "lib",
                        "python%d.%d" % sys.version_info[:2], "site-packages")
    result["wheel_site"] = sorted(os.listdir(site)) if os.path.isdir(site) else None

    # Render the demo through the installed add-on.
    scene = bpy.context.scene
    for name in ("Cube",):
        if name in bpy.data.objects:
            bpy.data.objects.remove(bpy.data.objects[name])
    bpy.ops.pbvr.import_volume(filepath=demo)
    vol = bpy.context.view_layer.objects.active
    # Frame the volume with the scene camera (plain Blender API: works whatever the add-on does).
    from mathutils import Vector
    corners = [vol.matrix_world @ Vector(c) for c in vol.bound_box]
    center = sum(corners, Vector()) / 8
    radius = max((c - center).length for c in corners)
    cam = scene.camera
    if cam is None:
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
    cam.data.type = "PERSP"
    fov = cam.data.angle
    direction = Vector((1.0, -1.0, 0.7)).normalized()
    cam.location = center + direction * (radius / math.sin(fov / 2) * 1.05)
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = (center - cam.location).to_track_quat("-Z", "Y")
    cam.data.clip_start = radius * 0.01
    cam.data.clip_end = radius * 100
    scene.render.engine = "PBVR"
    scene.render.resolution_x = 64
    scene.render.resolution_y = 64
    scene.render.resolution_percentage = 100
    t0 = time.perf_counter()
    bpy.ops.render.render()
    result["render_s"] = time.perf_counter() - t0
    exr_path = os.path.join(work, "x.exr")
    bpy.ops.pbvr.export_exr(filepath=exr_path)
    result["exr"] = exr_path
    # `blender -c pbvr render ...`: the command the extension registers, run as Blender runs it
    from bl_ext.user_default.pbvr.addon.cli import blender_command
    result["cli_registered"] = blender_command.handle is not None
    cli_exr = os.path.join(work, "cli.exr")
    result["cli_rc"] = blender_command.cli_command(["render", demo, "--field", "density", "--size", "32", "24",
                                                    "--lr", "2", "--quiet", "--out", cli_exr])
    result["cli_exr"] = cli_exr
    # the command keeps the extension's wheels installed (a reset of the preferences would disable
    # the extension, and Blender then deletes them)
    result["wheel_site_after_cli"] = sorted(os.listdir(site))
    result["pbvr_in_sys_modules"] = "pbvr" in sys.modules
    mods = {"pyvista": "pyvista", "vtk": "vtkmodules", "OpenEXR": "OpenEXR", "numba": "numba",
            "matplotlib": "matplotlib"}
    for m in mods.values():
        __import__(m)
    result["module_files"] = {k: os.path.realpath(sys.modules[m].__file__) for k, m in mods.items()}
    result["wheel_site_path"] = site
    result["pyvista_file"] = getattr(sys.modules.get("pyvista"), "__file__", None)
    print("RESULT:" + json.dumps(result), flush=True)
''')


# What Blender itself ships in its Python (the bpy wheel gets them from pip instead).
BLENDER_SHIPPED_MODULES = ("numpy", "numpy.libs", "requests", "certifi", "urllib3", "idna", "charset_normalizer",
                           "zstandard", "Cython", "cython.py", "cattrs", "attrs", "attr", "typing_extensions.py")


def blender_python(folder: Path) -> Path:
    """A folder that holds only what a Blender's own Python has: the bpy module and the modules
    Blender ships (links into the venv), none of the venv's pyvista, vtk, OpenEXR or numba."""
    import numpy

    venv_site = Path(numpy.__file__).resolve().parent.parent
    folder.mkdir(exist_ok=True)
    for name in ("bpy", *BLENDER_SHIPPED_MODULES):
        if (venv_site / name).exists():
            (folder / name).symlink_to(venv_site / name)
    return folder


@pytest.fixture(scope="session")
def installed_render(extension_zip, tmp_path_factory):
    """Install the zip with Blender's own operator into a scratch user folder, enable it, render
    the demo (F12 and the `pbvr` command line), all in a Python that has only bpy and Blender's
    own modules (-S -I: no site-packages, no PYTHONPATH): the bundled wheels are all it uses."""
    assert DEMO.is_file(), f"{DEMO} is missing"
    work = tmp_path_factory.mktemp("blender-install")
    shim = blender_python(work / "blender-python")
    result, log = _run_blender_script(INSTALL_AND_RENDER, str(ROOT), str(extension_zip), str(DEMO), str(work),
                                      str(shim), cwd=work, isolated=True)
    return result, log


def test_zip_installs_into_scratch_user_folder(installed_render):
    result, log = installed_render
    assert result["install_ret"] == ["FINISHED"], log
    assert result["module_file"].startswith(result["user_dir"] + os.sep), result
    assert result["enabled"], log
    assert result["has_import_volume"] and result["has_export_exr"], log
    assert result["operator_modules"], log
    for idname, module in result["operator_modules"].items():
        assert module.startswith("bl_ext.user_default.pbvr."), (idname, module)
    site = result["wheel_site"]
    assert site is not None, "the extension's wheels were not installed"
    for top in ("pyvista", "vtkmodules", "matplotlib"):
        assert top in site, (top, site)
    assert any(n.startswith("OpenEXR") for n in site), site
    assert not result["pbvr_in_sys_modules"], "the venv's pbvr link was imported next to the installed add-on"
    for name, path in result["module_files"].items():  # the bundled wheels, not the venv's packages
        assert path.startswith(os.path.realpath(result["wheel_site_path"]) + os.sep), (name, path)


def test_bundled_wheels_work_with_only_what_blender_ships(installed_render, tmp_path):
    """The wheels unpacked by the install, plus only Blender's own bundled modules (none of the
    venv's pyvista/vtk/OpenEXR), import and read the demo mesh: the wheel list is complete."""
    result, log = installed_render
    site = result["wheel_site_path"]
    shim = blender_python(tmp_path / "blender-python")
    code = textwrap.dedent("""
        import sys
        sys.path[:0] = [sys.argv[1], sys.argv[2]]
        import OpenEXR, pyvista, vtkmodules
        for m in (OpenEXR, pyvista, vtkmodules):
            assert m.__file__.startswith(sys.argv[1]), m.__file__
        grid = pyvista.read(sys.argv[3])
        print("cells", grid.n_cells, "arrays", list(grid.point_data.keys()))
    """)
    # -S: no site-packages of the venv; -I: isolated from PYTHON* variables and the cwd.
    proc = subprocess.run([sys.executable, "-S", "-I", "-c", code, site, str(shim), str(DEMO)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "cells" in proc.stdout


def test_installed_cli_command_renders(installed_render):
    """`blender -c pbvr render ...`: the command the installed extension registers writes the EXR."""
    from pbvr.addon.core.exr import read_exr

    result, log = installed_render
    assert result["cli_registered"], log
    assert result["cli_rc"] == 0, log
    kept = set(result["wheel_site_after_cli"]) - {"__pycache__"}
    assert kept == set(result["wheel_site"]) - {"__pycache__"}, log
    chans, _ = read_exr(result["cli_exr"])
    assert chans["A"].shape == (24, 32)
    assert 0.01 < float(chans["A"].mean()) < 1.0


def test_installed_addon_renders_demo_to_exr(installed_render):
    import numpy as np
    import OpenEXR

    result, log = installed_render
    exr_path = result["exr"]
    assert os.path.isfile(exr_path), log
    with OpenEXR.File(exr_path, separate_channels=True) as f:
        channels = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    assert EXR_CHANNELS <= set(channels), sorted(channels)
    alpha = channels["A"]
    assert alpha.shape == (64, 64)
    assert np.isfinite(alpha).all()
    assert float(alpha.mean()) > 0.01, f"alpha mean {alpha.mean()}"
    assert 0.0 <= float(alpha.min()) and float(alpha.max()) <= 1.0 + 1e-4
