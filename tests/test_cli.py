"""The command line: a real render's summary and files, and one-line errors with exit code 2."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from conftest import DEMO, box_tets, run_cli, save_tets


def test_render_demo_summary_and_files(tmp_path):
    out, png = tmp_path / "d.exr", tmp_path / "d.png"
    rc, stdout, stderr = run_cli("render", DEMO, "--field", "density", "--size", 64, 48, "--lr", 4, "--ls", 2,
                                 "--opacity", 0.3, "--unit-length", 0.1, "--out", out, "--png", png)
    assert rc == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    for key in ("particles", "generate_s", "render_s", "lr", "ls", "radius", "width", "height"):
        assert key in summary
    assert (summary["lr"], summary["ls"], summary["width"], summary["height"]) == (4, 2, 64, 48)
    assert summary["particles"] > 0 and summary["radius"] > 0
    from pbvr.addon.core import exr

    chans, header = exr.read_exr(str(out))
    assert chans["A"].shape == (48, 64) and 0.01 < chans["A"].mean() < 0.99
    assert header["pbvr.particles"] == summary["particles"]
    assert png.stat().st_size > 0


@pytest.fixture(scope="module")
def surface_only(tmp_path_factory):
    import pyvista as pv

    path = tmp_path_factory.mktemp("surf") / "sphere.vtk"
    pv.Sphere().cast_to_unstructured_grid().save(str(path))
    return str(path)


@pytest.fixture(scope="module")
def truncated(tmp_path_factory):
    data = open(DEMO, "rb").read()
    path = tmp_path_factory.mktemp("trunc") / "cut.vtu"
    path.write_bytes(data[: len(data) // 3])
    return str(path)


@pytest.mark.parametrize("case", ["missing", "garbage", "truncated", "unknown_field", "surface_only",
                                  "bad_output_dir", "bad_opacity_points", "bad_camera", "budget"])
def test_bad_input_exits_2_with_one_line(tmp_path, case, surface_only, truncated):
    garbage = tmp_path / "random.vtu"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    cam = tmp_path / "cam.json"
    cam.write_text("{not json")
    out = tmp_path / "o.exr"
    args = {
        "missing": ["render", tmp_path / "nope.vtu", "--out", out],
        "garbage": ["render", garbage, "--out", out],
        "truncated": ["render", truncated, "--out", out],
        "unknown_field": ["render", DEMO, "--field", "pressure", "--out", out],
        "surface_only": ["render", surface_only, "--out", out],
        "bad_output_dir": ["render", DEMO, "--out", tmp_path / "no" / "dir" / "o.exr"],
        "bad_opacity_points": ["render", DEMO, "--opacity-points", "0,0.1,1", "--out", out],
        "bad_camera": ["render", DEMO, "--camera", cam, "--out", out],
        "budget": ["render", DEMO, "--max-particles", 1000, "--out", out],
    }[case]
    rc, stdout, stderr = run_cli(*args)
    assert rc == 2, (stdout, stderr)
    lines = [l for l in stderr.splitlines() if l.strip() and "EGL" not in l]
    assert len(lines) == 1 and lines[0].startswith("pbvr: error: "), stderr
    assert "Traceback" not in stderr
    assert not out.exists()
    if case == "unknown_field":
        assert "density" in lines[0] and "gradient" in lines[0]  # lists the available fields
    if case == "surface_only":
        assert "no supported volume cells" in lines[0] and "TRIANGLE" in lines[0]
    if case == "budget":
        assert "would be drawn" in lines[0] and "budget" in lines[0]  # the streaming candidate budget


def test_reference_command_writes_same_layout(tmp_path):
    pts, tets = box_tets((-0.5, -0.5, 0), (0.5, 0.5, 0.5), n=(2, 2, 1))
    mesh = save_tets(tmp_path / "slab.vtu", pts, tets, point_data={"s": np.ones(len(pts))})
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"type": "ortho", "position": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0],
                               "ortho_scale": 0.8}))
    out = tmp_path / "ref.exr"
    rc, stdout, stderr = run_cli("reference", mesh, "--field", "s", "--range", 0, 2, "--opacity", 0.3,
                                 "--unit-length", 0.25, "--camera", cam, "--size", 16, 16, "--out", out)
    assert rc == 0, stderr
    from pbvr.addon.core import exr

    chans, _ = exr.read_exr(str(out))
    assert set(chans) >= {"R", "G", "B", "A", "Z", "error.A"}
    assert np.allclose(chans["A"], 1 - 0.7 ** 2, atol=1e-4)


def test_render_with_surfaces_and_lines_counts_them(tmp_path):
    import pyvista as pv

    plane = tmp_path / "plane.vtk"
    pv.Plane(center=(0, 0, 0.2), direction=(0, 0, 1), i_size=1.5, j_size=1.5, i_resolution=4,
             j_resolution=4).save(str(plane))
    out = tmp_path / "mix.exr"
    rc, stdout, stderr = run_cli("render", DEMO, "--field", "density", "--size", 48, 48, "--lr", 4,
                                 "--surface", plane, "--surface-opacity", 0.5, "--surface-color", 1, 0, 0,
                                 "--boundary", 0.2, "--isosurface", "0.5", "--streamlines", "--seeds", 12,
                                 "--vector", "gradient", "--line-width", 2, "--out", out)
    assert rc == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["surfaces"] == 3 and summary["triangles"] > 32 + 1000  # plane + boundary + isosurface
    assert summary["lines"] >= 6
    from pbvr.addon.core import exr

    chans, _ = exr.read_exr(str(out))
    plain = tmp_path / "plain.exr"
    rc, _, stderr = run_cli("render", DEMO, "--field", "density", "--size", 48, 48, "--lr", 4, "--out", plain)
    assert rc == 0, stderr
    # the semi-transparent boundary (two faces of 0.2 at least) adds at least 1 − 0.8² over the cube
    assert chans["A"].mean() > exr.read_exr(str(plain))[0]["A"].mean() + 0.1
    rc, _, stderr = run_cli("render", DEMO, "--surface", tmp_path / "missing.vtk", "--out", out)
    assert rc == 2 and "missing.vtk" in stderr


def test_version_and_defaults_in_help():
    """--version prints the manifest's version; every option of render's --help that has a value
    to default to says it, and --size, --out and --seed say what they are."""
    import argparse
    import tomllib

    from pbvr.addon.cli import main as cli

    rc, stdout, stderr = run_cli("--version")
    with open(os.path.join(os.path.dirname(DEMO), "..", "blender_manifest.toml"), "rb") as f:
        assert rc == 0 and stdout.strip() == f"pbvr {tomllib.load(f)['version']}", (stdout, stderr)
    parser = cli.build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    text = commands["render"].format_help()
    assert "--size W H" in text and "(default: 256 256)" in text and "(default: 32)" in text
    for name, sub in commands.items():
        fmt = sub._get_formatter()
        for action in sub._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS:
                continue
            assert action.help, (name, action.option_strings)  # every option has a help line
            has_default = not (action.default in (None, False, argparse.SUPPRESS) or action.default == []
                               or action.required)
            if has_default:
                assert "default" in fmt._get_help_string(action), (name, action.option_strings)
