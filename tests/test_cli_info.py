"""``pbvr info``: a readable table of cells, bounds, time steps, blocks and every field's scalars
with their ranges; ``--json`` prints the same as one JSON object."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from conftest import box_tets, save_tets


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory):
    pts, tets = box_tets((0.0, -1.0, 0.0), (2.0, 1.0, 0.5), n=(4, 3, 2), jitter=0.15)
    v = np.stack([pts[:, 0], 2.0 * pts[:, 1], np.zeros(len(pts))], axis=1)
    s = pts[:, 0] ** 2
    s[0] = np.nan  # non-finite values are left out of the ranges
    path = tmp_path_factory.mktemp("info") / "box.vtu"
    save_tets(path, pts, tets, point_data={"s": s, "v": v})
    return str(path), pts, tets, s, v


def _run(capsys, *args):
    from pbvr.addon.cli.main import main

    assert main(["info", *args]) == 0
    return capsys.readouterr().out


def _row(text, field, scalar):
    """The range of a field's scalar in the table (a field's later rows leave its name blank)."""
    current = None
    for line in text.splitlines():
        if not line.startswith("  ") or " .. " not in line or line.startswith(("  bounds", "  time")):
            continue
        cols = re.split(r"\s{2,}", line.strip())
        if len(cols) == 4:
            current = cols[0]
        if current == field and cols[-2] == scalar:
            lo, hi = cols[-1].split(" .. ")
            return float(lo), float(hi)
    raise AssertionError(f"no row {field!r} {scalar!r} in\n{text}")


def test_the_table_lists_cells_bounds_and_every_scalar_with_its_range(capsys, mesh_file):
    path, pts, tets, s, v = mesh_file
    out = _run(capsys, path)
    assert f"{len(tets):,} (" in out and "TETRA" in out and f"{len(pts):,} points" in out
    assert "time steps 1" in out
    finite = s[np.isfinite(s)]
    assert _row(out, "s", "value") == pytest.approx((finite.min(), finite.max()), rel=1e-5)
    mag = np.linalg.norm(v, axis=1)
    assert _row(out, "v", "magnitude") == pytest.approx((mag.min(), mag.max()), rel=1e-5)
    assert _row(out, "v", "1") == pytest.approx((v[:, 1].min(), v[:, 1].max()), rel=1e-5)
    x = re.search(r"x (\S+) \.\. (\S+)", out)
    assert (float(x.group(1)), float(x.group(2))) == pytest.approx((pts[:, 0].min(), pts[:, 0].max()), rel=1e-5)


def test_json_keeps_the_dictionary_with_the_same_ranges(capsys, mesh_file):
    path, pts, tets, s, v = mesh_file
    info = json.loads(_run(capsys, path, "--json"))
    assert info["command"] == "info" and info["points"] == len(pts) and info["cells"] == {"TETRA": len(tets)}
    assert info["point_fields"]["v"] == [3] and info["time_steps"] == 1 and info["blocks"] == []
    fields = {f["name"]: f for f in info["fields"]}
    assert fields["v"]["components"] == 3 and set(fields["v"]["ranges"]) == {"magnitude", "0", "1", "2"}
    assert fields["v"]["ranges"]["0"] == pytest.approx([v[:, 0].min(), v[:, 0].max()], rel=1e-6)


def test_a_series_shows_its_steps_and_an_exodus_file_its_blocks(capsys, real):
    out = _run(capsys, real("can.pvd"))
    assert re.search(r"time steps 3 \(t = 0 \.\. 0\.00419997\)", out), out
    info = json.loads(_run(capsys, real("mesh_fs8.exo"), "--json"))
    assert sum("Element Blocks/" in b for b in info["blocks"]) == 3
    assert any(b.startswith("Side Sets/") for b in info["blocks"])
