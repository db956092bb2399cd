"""The colour legend (issue 11 §4): its pixels are where it says, the bar's colours are the transfer
function's, and the volume's pixels outside it are those of the same render without a legend."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import DEMO


def _tf():
    from pbvr.addon.core.transfer_function import TransferFunction

    return TransferFunction.from_colormap("plasma", (0.0, 2.5), opacity=0.3, unit_length=0.1)


@pytest.mark.parametrize("position", ["top-left", "top-right", "bottom-left", "bottom-right"])
def test_legend_goes_in_its_corner_and_nowhere_else(position):
    from pbvr.addon.core import legend

    W, H = 200, 150
    lg = legend.draw_legend(W, H, _tf(), "density", position=position, size=0.4, time_label="t = 2")
    x0, y0, x1, y1 = lg.box
    margin = max(2, round(0.03 * min(W, H)))
    assert (x0 == margin) if position.endswith("left") else (x1 == W - margin)
    assert (y0 == margin) if position.startswith("top") else (y1 == H - margin)
    bx0, by0, bx1, by1 = lg.bar
    assert x0 <= bx0 < bx1 <= x1 and y0 <= by0 < by1 <= y1
    assert by1 - by0 == round(0.4 * H)  # the size setting: bar height = size × image height
    rng = np.random.default_rng(1)
    img = rng.random((H, W, 4)).astype(np.float32)
    img[..., :3] *= img[..., 3:]
    before = img.copy()
    legend.composite(img, lg)
    outside = np.ones((H, W), bool)
    outside[y0:y1, x0:x1] = False
    assert np.array_equal(img[outside], before[outside])
    assert np.abs(img[~outside] - before[~outside]).max() > 0.1  # and it did draw inside
    # the bar is opaque TF colour, maximum at the top; tick labels sit right of it at their values
    col = img[by0:by1, (bx0 + bx1) // 2]
    assert np.allclose(col[:, 3], 1.0)
    assert np.allclose(col[:, :3], _tf().color(lg.bar_values), atol=1e-6)
    assert lg.bar_values[0] > lg.bar_values[-1] and lg.bar_values[0] == pytest.approx(2.5, rel=0.01)
    assert [t for _, t, _ in lg.ticks] == ["0.0", "0.5", "1.0", "1.5", "2.0", "2.5"]
    for v, _, row in lg.ticks:
        k = int(np.argmin(np.abs(lg.bar_values - v)))
        assert abs((by0 + k) - row) <= 1
        right = img[max(row - 3, 0):row + 4, bx1 + 2:x1, :3]  # white label text beside the tick
        assert right.max() > 0.9


def test_legend_text_is_there():
    from pbvr.addon.core import legend

    lg = legend.draw_legend(300, 200, _tf(), "velocity (magnitude)", size=0.5, time_label="t = 0.25")
    p = lg.rgba
    bright = p[..., :3].min(axis=2) > 0.8  # white text pixels (the panel is dark)
    rows = np.nonzero(bright.any(axis=1))[0]
    bar_top = lg.bar[1] - lg.y0
    bar_bottom = lg.bar[3] - lg.y0
    assert rows.min() < bar_top - 4  # the title above the bar
    assert rows.max() > bar_bottom + 4  # the data time below it
    assert lg.title == "velocity (magnitude)" and lg.time_label == "t = 0.25"


def test_rendered_legend_follows_tf_and_leaves_the_volume_alone(scene, tmp_path):
    from pbvr.addon import api
    from pbvr.addon.core import camera as C
    from pbvr.addon.core.mesh import read_mesh

    mesh = read_mesh(DEMO)
    tf = _tf()
    api.import_volume(DEMO, field="density", tf=tf, unit_length=0.1, recenter=True)
    cam = C.frame_bounds(mesh.bounds, 96, 72)
    api.set_scene_camera(scene, cam, offset=mesh.center)
    s = scene.pbvr
    s.repetition_level, s.subpixel_level, s.seed = 4, 1, 7
    plain = api.render(scene).rgba.copy()
    s.legend, s.legend_position, s.legend_size = True, "BOTTOM_LEFT", 0.5
    img = api.render(scene)
    box = img.meta["legend"]["box"]
    x0, y0, x1, y1 = box
    assert x0 == max(2, round(0.03 * 72)) and y1 == 72 - max(2, round(0.03 * 72))
    outside = np.ones(plain.shape[:2], bool)
    outside[y0:y1, x0:x1] = False
    assert np.array_equal(img.rgba[outside], plain[outside])  # same seed: bit for bit
    assert plain[..., 3].mean() > 0.01
    bx0, by0, bx1, by1 = img.meta["legend"]["bar"]
    lg = api.legend_for(scene, 96, 72)
    col = img.rgba[by0:by1, (bx0 + bx1) // 2]
    assert np.allclose(col[:, :3], tf.color(lg.bar_values), atol=1e-6) and np.allclose(col[:, 3], 1.0)
    assert img.meta["legend"]["title"] == "density"
    assert img.meta["legend"]["ticks"][-1] == [2.5, "2.5"]
    # the error pass is as rendered (the legend has no error)
    from pbvr.addon.core import exr

    api.export_exr(str(tmp_path / "l.exr"), scene)
    chans, _ = exr.read_exr(str(tmp_path / "l.exr"))
    assert np.allclose(chans["A"][by0:by1, (bx0 + bx1) // 2], 1.0)


def test_cli_legend(tmp_path):
    import json

    from conftest import run_cli
    from pbvr.addon.core import exr

    args = ["render", DEMO, "--field", "density", "--size", 80, 60, "--lr", 2, "--ls", 1, "--opacity", 0.3,
            "--unit-length", 0.1, "--seed", 5]
    rc, stdout, stderr = run_cli(*args, "--out", tmp_path / "a.exr")
    assert rc == 0, stderr
    rc, stdout, stderr = run_cli(*args, "--legend", "--legend-position", "top-left", "--out", tmp_path / "b.exr")
    assert rc == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    x0, y0, x1, y1 = summary["legend"]["box"]
    assert x0 == y0 == max(2, round(0.03 * 60))
    a, b = exr.read_exr(str(tmp_path / "a.exr"))[0], exr.read_exr(str(tmp_path / "b.exr"))[0]
    outside = np.ones((60, 80), bool)
    outside[y0:y1, x0:x1] = False
    for c in "RGBA":
        assert np.array_equal(a[c][outside], b[c][outside]), c
    assert not np.array_equal(a["A"][~outside], b["A"][~outside])


@pytest.mark.parametrize("size, title", [((160, 70), "a long field title"), ((90, 240), "density")])
def test_a_legend_too_big_for_its_image_is_scaled_down_to_fit(size, title):
    """Asked for a bar of 0.9 of the image height (short and wide, tall and narrow images), the
    legend shrinks until its panel, with its margin, is inside the image, the text still legible."""
    from pbvr.addon.core import legend

    W, H = size
    lay = legend.legend_layout(W, H, _tf(), title, size=0.9, time_label="t = 12.5")
    x0, y0, x1, y1 = lay.panel
    margin = max(2, round(0.03 * min(W, H)))
    assert x0 >= margin - 1 and y0 >= margin - 1 and x1 <= W and y1 <= H
    assert lay.font_px >= legend.MIN_FONT_PX
    assert lay.bar[3] - lay.bar[1] < round(0.9 * H)  # smaller than asked: it was scaled
    lg = legend.draw_legend(W, H, _tf(), title, size=0.9, time_label="t = 12.5")
    assert lg.box == lay.panel  # drawn whole, not clipped


def test_a_legend_that_cannot_fit_is_an_error_before_the_render(tmp_path):
    from conftest import run_cli
    from pbvr.addon.core import legend

    with pytest.raises(legend.LegendError, match=r"needs at least \d+x\d+ pixels.*the image is 32x32"):
        legend.legend_layout(32, 32, _tf(), "density")
    out = tmp_path / "small.exr"
    rc, stdout, stderr = run_cli("render", DEMO, "--field", "density", "--size", 32, 32, "--lr", 2, "--legend",
                                 "--out", out)
    assert rc == 2 and "legend needs at least" in stderr and not out.exists(), stderr
