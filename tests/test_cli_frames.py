"""``pbvr render --frames A:B`` in one process (no cluster): one image per time step, each the
same image as that step rendered alone with ``--step``, named with the frame's number."""
from __future__ import annotations

import json

import numpy as np

from conftest import box_tets, run_cli, save_tets


def test_local_frames_render_each_step_like_a_single_step_render(tmp_path):
    from pbvr.addon.core.exr import read_exr

    pts, tets = box_tets((0.0, 0.0, 0.0), (1.0, 1.0, 0.4), n=(4, 4, 2), jitter=0.1)
    for k, c in enumerate((0.2, 1.0)):  # step 1 is far denser: the images differ
        save_tets(tmp_path / f"ser_{k}.vtu", pts, tets, point_data={"s": c * pts[:, 0]})
    series = str(tmp_path / "ser_#.vtu")
    common = ["render", series, "--field", "s", "--range", 0, 1, "--opacity-points", "0,0,1,0.9", "--unit-length", 0.1,
              "--size", 24, 20, "--lr", 3, "--ls", 1, "--seed", 4, "--quiet"]
    rc, out, err = run_cli(*common, "--frames", "0:1", "--out", tmp_path / "f_##.exr")
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] == [0, 1] and [p.rsplit("/", 1)[1] for p in summary["outs"]] == ["f_00.exr", "f_01.exr"]
    rc, out, err = run_cli(*common, "--step", 1, "--out", tmp_path / "one.exr")
    assert rc == 0, err
    f0, f1, one = (read_exr(str(tmp_path / n))[0] for n in ("f_00.exr", "f_01.exr", "one.exr"))
    for c in "RGBA":
        assert np.array_equal(f1[c], one[c]), c
    assert f1["A"].mean() > f0["A"].mean() + 0.05
    rc, _, err = run_cli(*common, "--frames", "0:2", "--out", tmp_path / "g_#.exr")
    assert rc == 2 and "has 2 time steps (0..1)" in err and not (tmp_path / "g_0.exr").exists()
