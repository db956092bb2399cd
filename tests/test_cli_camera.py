"""The camera from --azimuth/--elevation/--zoom about the data's centre, as well as from JSON: the
direction and distance the options name, and the same image as the equivalent camera file."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import DEMO


@pytest.mark.parametrize("az, el, want", [(0, 0, (1, 0, 0)), (90, 0, (0, 1, 0)), (180, 30, None),
                                          (45, 90, (0, 0, 1)), (0, -90, (0, 0, -1))])
def test_orbit_direction_and_distance(az, el, want):
    from pbvr.addon.core import camera as C

    bounds = np.array([[-1.0, -2.0, 0.0], [3.0, 2.0, 1.0]])
    base = C.frame_bounds(bounds, 64, 48)
    cam = C.orbit_camera(bounds, 64, 48, az, el, zoom=2.0)
    c = bounds.mean(0)
    np.testing.assert_allclose(cam.target, c)
    d = cam.position - c
    if want is None:
        want = (math.cos(math.radians(30)) * -1, 0.0, math.sin(math.radians(30)))
    np.testing.assert_allclose(d / np.linalg.norm(d), want, atol=1e-12)
    assert np.linalg.norm(d) == pytest.approx(np.linalg.norm(base.position - c) / 2.0, rel=1e-12)
    v = cam.view_matrix()  # a valid view from straight above or below too
    assert np.all(np.isfinite(v))
    if abs(el) == 90:  # the image's up is the azimuth's way
        up_world = np.linalg.inv(v)[:3, 1]
        assert abs(float(np.dot(up_world, [math.cos(math.radians(az)), math.sin(math.radians(az)), 0]))) > 0.999


def test_cli_orbit_renders_like_the_equivalent_camera_file(tmp_path):
    from conftest import run_cli
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.exr import read_exr
    from pbvr.addon.core.mesh import read_mesh

    common = ["reference", DEMO, "--field", "density", "--size", 40, 32, "--opacity", 0.3, "--unit-length", 0.1]
    rc, _, err = run_cli(*common, "--azimuth", 30, "--elevation", 20, "--zoom", 1.5, "--out", tmp_path / "a.exr")
    assert rc == 0, err
    cam = C.orbit_camera(read_mesh(DEMO).bounds, 40, 32, 30.0, 20.0, 1.5)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_dict()))
    rc, _, err = run_cli(*common, "--camera", tmp_path / "cam.json", "--out", tmp_path / "b.exr")
    assert rc == 0, err
    a, b = read_exr(str(tmp_path / "a.exr"))[0], read_exr(str(tmp_path / "b.exr"))[0]
    assert a["A"].max() > 0.1 and np.array_equal(a["A"], b["A"]) and np.array_equal(a["R"], b["R"])
    rc, _, err = run_cli(*common, "--azimuth", 30, "--camera", tmp_path / "cam.json", "--out", tmp_path / "c.exr")
    assert rc == 2 and "not both" in err
    rc, _, err = run_cli(*common, "--zoom", 0, "--out", tmp_path / "c.exr")
    assert rc == 2 and "--zoom must be positive" in err
