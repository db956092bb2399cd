"""Partial renders and their exact merge (issue 14 §1): repetitions [K, K + N) draw the streams of a
whole render, and the parallel Welford merge of the parts gives the whole render's image and
error channels to float rounding, on both paths; parts that do not fit are refused line by line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import DEMO, run_cli

from pbvr.addon.core import exr, merge

SIZE = 24


def _scene_render(scene, path, first, count, ls=2, seed=0):
    from pbvr.addon import api

    s = scene.pbvr
    s.render_path, s.first_repetition, s.repetition_level = path, first, count
    s.subpixel_level, s.seed = ls, seed
    api.STATE.results.clear()
    return api.render(scene)


@pytest.fixture
def demo_scene(scene):
    from pbvr.addon import api
    from pbvr.addon.core.camera import frame_bounds
    from pbvr.addon.core.mesh import read_mesh

    api.import_volume(DEMO, field="density", opacity_points=[(0.05, 0.0), (0.4, 0.35), (1.2, 0.8)], unit_length=0.1)
    api.set_scene_camera(scene, frame_bounds(read_mesh(DEMO).bounds, SIZE, SIZE), offset=read_mesh(DEMO).center)
    return scene


def _close(whole, merged):
    """The merged image against the single run: float32 rounding of the mean, M2 and error."""
    np.testing.assert_allclose(merged.rgba, whole.rgba, rtol=0, atol=2e-7)
    np.testing.assert_allclose(merged.error, whole.error, rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(merged.depth, whole.depth)
    np.testing.assert_array_equal(merged.stats["n"], whole.stats["n"])
    np.testing.assert_allclose(merged.stats["M2"], whole.stats["M2"], rtol=1e-5, atol=4e-7)
    np.testing.assert_array_equal(merged.stats["subvar"], whole.stats["subvar"])


@pytest.mark.parametrize("path", ["STREAMING", "STORED"])
def test_three_parts_merge_to_the_single_render(demo_scene, path):
    whole = _scene_render(demo_scene, path, 0, 7)
    assert whole.meta["path"] == path.lower()
    parts = [merge.Part.from_image(f"part{k}", _scene_render(demo_scene, path, k, n)) for k, n in ((0, 2), (2, 3), (5, 2))]
    assert len({p.header["pbvr.scene_hash"] for p in parts}) == 1
    assert parts[1].header["pbvr.first_repetition"] == 2 and parts[1].count == 3
    # a part is not the start of the whole render: its repetitions are the whole render's [K, K + N)
    assert not np.allclose(parts[1].mean, parts[0].mean)
    merged = merge.merge([parts[2], parts[0], parts[1]])  # any order
    assert merged.meta["repetition_level"] == 7 and merged.meta["merged_ranges"] == "0:2,2:5,5:7"
    assert whole.error.max() > 0.01 and whole.rgba[..., 3].max() > 0.5  # a real image, real errors
    _close(whole, merged)
    if path == "STORED":  # the same particles: the counts add up exactly
        assert merged.meta["particles"] == whole.meta["particles"]


def test_one_repetition_part_keeps_the_subpixel_error(demo_scene):
    """Lr = 1: the error is the subpixel variance / Ls² (accumulation.standard_error); a merge of the
    one part keeps it, and a part [K, K+1) has repetition K's subpixel variance."""
    whole = _scene_render(demo_scene, "STREAMING", 0, 1, ls=3)
    merged = merge.merge([merge.Part.from_image("p", whole)])
    np.testing.assert_allclose(merged.error, whole.error, rtol=1e-6, atol=1e-9)
    assert whole.error.max() > 0.05
    later = _scene_render(demo_scene, "STREAMING", 4, 1, ls=3)
    two = _scene_render(demo_scene, "STREAMING", 3, 2, ls=3)
    assert not np.array_equal(later.stats["subvar"], two.stats["subvar"])  # repetition 4's, not 3's
    m = merge.merge([merge.Part.from_image("a", _scene_render(demo_scene, "STREAMING", 3, 1, ls=3)),
                     merge.Part.from_image("b", later)])
    _close(two, m)


def test_refusals_one_line_each(demo_scene):
    a = merge.Part.from_image("a.exr", _scene_render(demo_scene, "STREAMING", 0, 2))
    b = merge.Part.from_image("b.exr", _scene_render(demo_scene, "STREAMING", 2, 2))
    c = merge.Part.from_image("c.exr", _scene_render(demo_scene, "STREAMING", 5, 1))
    other_seed = merge.Part.from_image("s.exr", _scene_render(demo_scene, "STREAMING", 4, 1, seed=3))
    over = merge.Part.from_image("o.exr", _scene_render(demo_scene, "STREAMING", 1, 2))

    def problems(parts, expect=None):
        with pytest.raises(merge.MergeError) as e:
            merge.merge(parts, expect)
        return e.value.problems

    assert problems([a, b, c]) == ["repetitions [4, 5) are missing between b.exr and c.exr"]
    assert problems([a, over, b]) == ["o.exr: repetitions [1, 3) overlap a.exr's [0, 2)",
                                      "b.exr: repetitions [2, 4) overlap o.exr's [1, 3)"]
    assert problems([a, b, other_seed]) == ["s.exr: a different scene than a.exr (differs in: seed)"]
    assert problems([a, b], expect=(0, 5)) == ["the parts hold repetitions [0, 4), not [0, 5)"]
    demo_scene.render.resolution_x = SIZE // 2
    small = merge.Part.from_image("small.exr", _scene_render(demo_scene, "STREAMING", 2, 2))
    assert problems([a, small]) == [f"small.exr: {SIZE // 2}x{SIZE} pixels, but a.exr has {SIZE}x{SIZE}"]
    assert merge.merge([a, b], expect=(0, 4)).meta["repetition_level"] == 4


def test_cli_parts_and_merge(tmp_path):
    """The command line: parts with --first-repetition/--repetitions, a merge equal to one run, and
    the merge's refusals as 'pbvr: error:' lines with exit code 2."""
    common = [DEMO, "--field", "density", "--size", "16", "16", "--ls", "2", "--quiet"]
    whole = tmp_path / "whole.exr"
    rc, out, err = run_cli("render", *common, "--lr", "5", "--stats", "--out", whole)
    assert rc == 0, err
    for k, n in ((0, 3), (3, 2)):
        rc, out, err = run_cli("render", *common, "--first-repetition", k, "--repetitions", n, "--out", tmp_path / f"p{k}.exr")
        assert rc == 0, err
        assert json.loads(out.splitlines()[-1])["first_repetition"] == k
    rc, out, err = run_cli("merge", tmp_path / "p3.exr", tmp_path / "p0.exr", "--out", tmp_path / "m.exr", "--expect", "0:5")
    assert rc == 0, err
    assert json.loads(out.splitlines()[-1])["ranges"] == "0:3,3:5"
    a, ha = exr.read_exr(str(whole))
    b, hb = exr.read_exr(str(tmp_path / "m.exr"))
    assert not any(k.startswith("stat.") for k in b)  # the image and error channels of one run
    for k in ("R", "G", "B", "A"):
        np.testing.assert_allclose(b[k], a[k], atol=2e-7, rtol=0)
        np.testing.assert_allclose(b[f"error.{k}"], a[f"error.{k}"], rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(b["Z"], a["Z"])
    assert hb["pbvr.repetition_level"] == 5 and hb["pbvr.scene_hash"] == ha["pbvr.scene_hash"]
    # refusals: overlap with the whole run, a plain render without merge channels, a missing file
    rc, out, err = run_cli("render", *common, "--lr", "2", "--out", tmp_path / "plain.exr")
    assert rc == 0, err
    rc, out, err = run_cli("merge", whole, tmp_path / "p3.exr", "--out", tmp_path / "x.exr")
    assert rc == 2 and err.strip().splitlines() == [f"pbvr: error: {tmp_path / 'p3.exr'}: repetitions [3, 5) overlap "
                                                    f"{whole}'s [0, 5)"]
    rc, out, err = run_cli("merge", tmp_path / "plain.exr", tmp_path / "nope.exr", "--out", tmp_path / "x.exr")
    assert rc == 2 and err.strip().splitlines() == [f"pbvr: error: {tmp_path / 'nope.exr'}: no such file"]
    rc, out, err = run_cli("merge", tmp_path / "plain.exr", tmp_path / "p0.exr", "--out", tmp_path / "x.exr")
    assert rc == 2 and err.strip().splitlines() == [
        f"pbvr: error: {tmp_path / 'plain.exr'}: no merge channels (stat.n/mean/M2/subvar): render it with --stats "
        f"or --first-repetition/--repetitions"]
    assert not (tmp_path / "x.exr").exists()
