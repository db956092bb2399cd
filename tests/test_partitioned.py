"""Partitioned meshes (issue 14 §3): a mesh cut into pieces (.pvtu, .vtm) rendered piece by piece,
each piece's repetitions handed back as per-subpixel depth and colour and composited per
repetition (nearest depth wins) before the accumulation.

What is proven here:
- the partitioner's files are what VTK reads, and the pieces read alone (ghost cells dropped)
  describe the whole mesh (bounds, field range, cell count, unit length);
- a one-piece file renders the plain streaming renderer's image bit for bit (the read-back, the
  composite and the float32 accumulation reproduce the GPU's own);
- four pieces with a ghost layer render the unpartitioned image in distribution: the same expected
  particle count (no cell drawn twice) and per-pixel agreement within the two renders' errors, and
  agreement with the exact reference;
- the image does not depend on how the work is spread: the single-machine streamed mode, a real
  2-worker Dask cluster with one or three pieces per task and any order of arrival give the same
  pixels bit for bit; a .vtm of the same pieces too; the command line's parts merge exactly.
"""
from __future__ import annotations

import logging
import math
import os

import numpy as np
import pytest

from conftest import box_tets, save_tets

LS, SIZE = 2, 20


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A jittered box of 750 tetrahedra, its 1-piece, 4-piece (+1 ghost layer) and 3-piece splits."""
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import partition as P
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.transfer_function import TransferFunction

    os.environ["PBVR_READ_IN_PROCESS"] = "1"  # trusted files written here: no child process per read
    d = tmp_path_factory.mktemp("parts")
    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (5, 5, 5), jitter=0.25, seed=4)
    src = save_tets(d / "box.vtu", pts, tets, point_data={"s": pts[:, 0] + 0.5 * pts[:, 1] + 0.25 * pts[:, 2] ** 2})
    P.split_mesh(src, 1, str(d / "one.pvtu"))
    P.split_mesh(src, 4, str(d / "four.pvtu"), ghost_layers=1)
    P.split_mesh(src, 3, str(d / "three.pvtu"))
    P.split_mesh(src, 3, str(d / "three.vtm"))
    mesh = read_mesh(src)
    f = mesh.scalar_field("s")
    tf = TransferFunction.from_colormap("viridis", f.range, opacity_points=[(0.0, 0.05), (1.7, 0.7)],
                                        unit_length=mesh.default_unit_length())
    cam = C.frame_bounds(mesh.bounds, SIZE, SIZE)
    yield {"dir": d, "src": src, "mesh": mesh, "field": f, "tf": tf, "cam": cam, "n": len(tets)}
    os.environ.pop("PBVR_READ_IN_PROCESS", None)


def _scene(data, name, seed=3):
    from pbvr.addon.cli import partitioned as PP
    from pbvr.addon.core import partition as P

    pieces = P.piece_files(str(data["dir"] / name))
    return PP.make_scene(P.survey(pieces, "s"), pieces, data["tf"], data["cam"], LS, seed)


def _plain(data, lr, seed=3):
    """The unpartitioned mesh on the streaming renderer, as the engine sets it up."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import streaming

    mesh, cam = data["mesh"], data["cam"]

    def fn():
        vols = streaming.StreamVolume.build_all(mesh, data["field"], data["tf"])
        mv = cam.view_matrix(mesh.center)
        draws = [ensemble.StreamDraw(v, mv, -cam.forward) for v in vols]
        near, far = cam.clip_range(mesh.bounds)
        r = ensemble.EnsembleRenderer(draws, cam, near, far, LS, shading="lambert", seed=seed)
        img, _ = r.render(lr)
        return img, sum(d.view.expected_particles for d in draws)

    return gpu_context.run(fn)


def _bit_equal(a, b):
    for k in ("rgba", "error", "depth"):
        x, y = getattr(a, k), getattr(b, k)
        assert np.array_equal(x, y), (k, int(np.sum(x != y)), x.size, float(np.nanmax(np.abs(np.nan_to_num(x - y, posinf=0, neginf=0)))))
    for k in ("n", "mean", "M2", "subvar"):
        assert np.array_equal(a.stats[k], b.stats[k]), k


def test_partitioner_files_and_the_survey_describe_the_whole_mesh(data, tmp_path):
    import pyvista as pv

    from pbvr.addon.core import partition as P

    whole = data["mesh"]
    for name, k, ghosts in (("four.pvtu", 4, True), ("three.vtm", 3, False)):
        pieces = P.piece_files(str(data["dir"] / name))
        assert len(pieces) == k
        read = pv.read(str(data["dir"] / name))  # VTK reads the files as one dataset
        n_vtk = read.n_cells if name.endswith(".pvtu") else sum(b.n_cells for b in read)
        assert (n_vtk > data["n"]) == ghosts and n_vtk >= data["n"]
        sv = P.survey(pieces, "s")
        sv.check_ownership()
        assert sv.n_cells == data["n"]  # every cell once, ghosts dropped
        np.testing.assert_array_equal(sv.bounds, whole.bounds)
        assert sv.field_range == data["field"].range
        assert sv.default_unit_length() == whole.default_unit_length()
        ids = np.concatenate([P.read_piece(p)[1] for p in pieces])
        assert np.array_equal(np.sort(ids), np.arange(data["n"]))  # global ids: owned exactly once
    # ghost cells without their flag are a cell owned twice: refused
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(data["dir"] / "four", bad / "four")
    shutil.copy(data["dir"] / "four.pvtu", bad / "four.pvtu")
    g = pv.read(str(bad / "four" / "four_0.vtu"))
    g.cell_data["vtkGhostType"] = np.zeros(g.n_cells, np.uint8)
    g.save(str(bad / "four" / "four_0.vtu"))
    with pytest.raises(P.PartitionError, match="owned by two pieces"):
        P.survey(P.piece_files(str(bad / "four.pvtu")), "s").check_ownership()
    with pytest.raises(P.PartitionError, match="lists no pieces|no such file"):
        P.piece_files(str(tmp_path / "none.pvtu"))


def test_one_piece_is_the_plain_render_bit_for_bit(blender, data):
    from pbvr.addon.cli import partitioned as PP

    lr = 12
    plain, _ = _plain(data, lr)
    img, info = PP.render_streamed(_scene(data, "one.pvtu"), lr)
    _bit_equal(plain, img)
    assert img.rgba[..., 3].max() > 0.5 and info["bytes"] > 0


def test_four_pieces_render_the_unpartitioned_image_and_the_reference(blender, data):
    """Statistically: the pieces' composite is the whole mesh's Poisson process (the ghosts drawn
    by no piece), so the same expected particles and per-pixel agreement within the errors."""
    from pbvr.addon.cli import partitioned as PP
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.reference import render_reference

    lr = 96
    plain, expected = _plain(data, lr)
    img, info = PP.render_streamed(_scene(data, "four.pvtu"), lr, block=32)
    assert info["blocks"] == 3
    assert math.isclose(info["particles"], expected * lr, rel_tol=1e-9)  # a ghost drawn twice would add
    assert not np.array_equal(img.rgba, plain.rgba)  # other random streams, the same distribution
    covered = plain.rgba[..., 3] > 0.02
    assert covered.mean() > 0.4
    # against the unpartitioned render: z of the difference by the two standard errors
    z = (img.rgba.astype(np.float64) - plain.rgba) / np.sqrt(img.error.astype(np.float64) ** 2 + plain.error ** 2 + 1e-12)
    zc = z[covered]
    assert np.abs(zc).max() < 5.0 and 0.85 < np.sqrt(np.mean(zc ** 2)) < 1.2, (np.abs(zc).max(), np.sqrt(np.mean(zc ** 2)))
    assert abs(np.mean(zc)) < 0.25, np.mean(zc)
    for c in range(4):  # image-wide means within 3 standard errors of their difference
        se = math.sqrt(np.sum(img.error[..., c].astype(np.float64) ** 2 + plain.error[..., c] ** 2)) / z[..., c].size
        assert abs(float(np.mean(img.rgba[..., c] - plain.rgba[..., c]))) < 3 * se + 1e-4
    # against the exact reference: the box filter of the subpixel-centre reference
    cam = data["cam"]
    ref = render_reference(data["mesh"], data["field"], data["tf"], cam.with_size(SIZE * LS, SIZE * LS))
    ref = box_filter(ref.rgba.astype(np.float64), LS)
    zr = ((img.rgba - ref) / np.maximum(img.error.astype(np.float64), 1e-6))[covered]
    # |z| < 3 per pixel and channel, but for the few at silhouettes, where the finite radius blurs
    # the image sideways (README: the finite-radius bias; the plain render shows the same)
    assert np.mean(np.abs(zr) < 3) > 0.98 and np.sqrt(np.mean(zr ** 2)) < 1.2, (np.mean(np.abs(zr) < 3), np.sqrt(np.mean(zr ** 2)))
    for c in range(4):
        se = math.sqrt(np.sum(img.error[..., c].astype(np.float64) ** 2)) / zr[..., c].size
        assert abs(float(np.mean(img.rgba[..., c] - ref[..., c]))) < 3 * se + 1e-4


@pytest.fixture(scope="module")
def client(data):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit=0,
                           dashboard_address=None, host="127.0.0.1", silence_logs=logging.ERROR)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def test_streamed_dask_and_multiblock_give_the_same_pixels(blender, data, client):
    """The same pieces and seed: one machine piece after piece, 2 Dask workers with 1 or 3 pieces per
    task (blocks arrive in any order), and the .vtm of the same split: bit for bit."""
    from pbvr.addon.cli import partitioned as PP

    lr, block = 10, 4  # blocks [0, 4), [4, 8), [8, 10), merged in order
    scene = _scene(data, "three.pvtu")
    streamed, info = PP.render_streamed(scene, lr, block=block)
    assert info["blocks"] == 3 and streamed.meta["merged_ranges"] == "0:4,4:8,8:10"
    for group in (1, 3):
        img, dinfo = PP.render_dask(scene, client, lr, block=block, group=group)
        assert dinfo["tasks"] == 3 * (3 // group)
        _bit_equal(streamed, img)
        assert dinfo["bytes"] == info["bytes"]
    vtm, _ = PP.render_streamed(_scene(data, "three.vtm"), lr, block=block)
    _bit_equal(streamed, vtm)
    other, _ = PP.render_streamed(_scene(data, "three.pvtu", seed=4), lr, block=block)
    assert not np.array_equal(other.rgba, streamed.rgba)


def test_command_line_renders_pvtu_and_its_parts_merge(blender, data, tmp_path, capsys):
    import json

    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import exr

    src = str(data["dir"] / "four.pvtu")
    common = [src, "--field", "s", "--size", str(SIZE), str(SIZE), "--ls", str(LS), "--opacity", "0.4",
              "--seed", "5", "--quiet"]
    assert cli.main(["render", *common, "--lr", "8", "--chunk", "4", "--out", str(tmp_path / "w.exr")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["pieces"] == 4 and summary["cells"] == data["n"] and summary["lr"] == 8
    assert summary["bytes_per_repetition"] > 0 and summary["alpha_mean"] > 0.1
    for a in (0, 4):
        assert cli.main(["render", *common, "--lr", "8", "--first-repetition", str(a), "--repetitions", "4",
                         "--out", str(tmp_path / f"p{a}.exr")]) == 0
    assert cli.main(["merge", str(tmp_path / "p0.exr"), str(tmp_path / "p4.exr"), "--out", str(tmp_path / "m.exr"),
                     "--quiet"]) == 0
    whole, _ = exr.read_exr(str(tmp_path / "w.exr"))
    merged, _ = exr.read_exr(str(tmp_path / "m.exr"))
    for k in ("R", "G", "B", "A", "Z", "error.A"):
        assert np.array_equal(whole[k], merged[k]), (k, int(np.sum(whole[k] != merged[k])), float(np.nanmax(np.abs(np.nan_to_num(whole[k] - merged[k], posinf=0, neginf=0)))))
    capsys.readouterr()
    assert cli.main(["render", *common, "--surface", src, "--out", str(tmp_path / "x.exr")]) == 2
    assert "--surface is not supported with a partitioned input" in capsys.readouterr().err


def test_a_partitioned_file_read_whole_drops_its_ghost_cells(data):
    """Blender's import and the reference read a .pvtu whole (read_mesh): the ghost cells are not
    cells of the mesh, so the exact reference of the 4-piece file is the source mesh's."""
    from pbvr.addon.core.mesh import read_mesh
    from pbvr.addon.core.reference import render_reference

    whole = read_mesh(str(data["dir"] / "four.pvtu"))
    assert whole.n_cells == data["n"] and "vtkGhostType" not in whole.cell_data
    cam = data["cam"].with_size(12, 12)
    a = render_reference(whole, whole.scalar_field("s"), data["tf"], cam)
    b = render_reference(data["mesh"], data["field"], data["tf"], cam)
    np.testing.assert_allclose(a.rgba, b.rgba, atol=2e-6)
    assert b.rgba[..., 3].max() > 0.5


def test_command_line_dask_surveys_on_the_workers_and_equals_one_machine(blender, data, client, tmp_path, capsys):
    """``render FILE.vtm --pieces --dask ADDRESS``: the pieces are summarised by tasks on the workers (none read
    on the client), rendered by tasks per piece and block, and the image is one machine's."""
    import json

    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import exr

    src = str(data["dir"] / "three.vtm")
    common = [src, "--pieces", "--field", "s", "--size", str(SIZE), str(SIZE), "--ls", str(LS), "--lr", "6", "--chunk", "3",
              "--seed", "8", "--quiet"]
    assert cli.main(["render", *common, "--out", str(tmp_path / "one.exr")]) == 0
    assert cli.main(["render", *common, "--dask", client.scheduler.address, "--pieces-per-task", "2",
                     "--out", str(tmp_path / "d.exr")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["dask"] == client.scheduler.address and summary["pieces"] == 3 and summary["blocks"] == 2
    assert summary["mesh"]["cells"] == {"TETRA": data["n"]}
    assert summary["worker_peak_rss"] > 0
    a, _ = exr.read_exr(str(tmp_path / "one.exr"))
    b, _ = exr.read_exr(str(tmp_path / "d.exr"))
    for k in ("R", "G", "B", "A", "Z", "error.A"):
        assert np.array_equal(a[k], b[k]), k
    assert a["A"].max() > 0.3


def test_pieces_with_a_shifted_clipped_camera_match_the_reference(blender, data):
    """Lens shift, non-square pixels and a clipping range that cuts the box: four pieces against
    the exact reference of the same camera."""
    import dataclasses

    from pbvr.addon.cli import partitioned as PP
    from pbvr.addon.core import partition as P
    from pbvr.addon.core.accumulation import box_filter
    from pbvr.addon.core.reference import render_reference

    base = data["cam"]
    depth = float((data["mesh"].center - base.position) @ base.forward)
    cam = dataclasses.replace(base, shift_x=0.08, shift_y=-0.05, pixel_aspect=1.2, clip_start=depth - 0.2,
                              clip_end=depth + 0.35)
    pieces = P.piece_files(str(data["dir"] / "four.pvtu"))
    img, _ = PP.render_streamed(PP.make_scene(P.survey(pieces, "s"), pieces, data["tf"], cam, LS, 3), 96, block=32)
    ref = render_reference(data["mesh"], data["field"], data["tf"], cam.with_size(SIZE * LS, SIZE * LS))
    full = render_reference(data["mesh"], data["field"], data["tf"], dataclasses.replace(cam, clip_start=0.0,
                                                                                        clip_end=math.inf))
    ref = box_filter(ref.rgba.astype(np.float64), LS)
    assert ref[..., 3].mean() < 0.8 * full.rgba[..., 3].mean()  # the clipping takes a real part
    covered = ref[..., 3] > 0.02
    zr = ((img.rgba - ref) / np.maximum(img.error.astype(np.float64), 1e-6))[covered]
    assert np.mean(np.abs(zr) < 3) > 0.97 and np.sqrt(np.mean(zr ** 2)) < 1.25, (np.mean(np.abs(zr) < 3),
                                                                               np.sqrt(np.mean(zr ** 2)))
    for c in range(4):
        se = math.sqrt(np.sum(img.error[..., c].astype(np.float64) ** 2)) / zr[..., c].size
        assert abs(float(np.mean(img.rgba[..., c] - ref[..., c]))) < 3 * se + 1e-4
