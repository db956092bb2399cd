"""A render split across a real Dask cluster (issue 14 §2): a LocalCluster of 2 worker processes
(scheduler and workers over loopback), each rendering its parts with the project's own renderer
(bpy, Blender's GPU module on llvmpipe) in its own process; the client's merge equals the single
process render, frames of a time series included, and a worker killed mid-render costs nothing but
a retry: its part comes from another worker, and every part is merged exactly once."""
from __future__ import annotations

import logging
import os
import signal
import time

import numpy as np
import pytest

from conftest import DEMO, box_tets, save_tets

from pbvr.addon.cli import main as cli, distributed
from pbvr.addon.core import exr

COMMON = ["--size", "16", "16", "--ls", "2", "--quiet"]


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, memory_limit=0,
                           dashboard_address=None, host="127.0.0.1", silence_logs=logging.ERROR)
    c = Client(cluster)
    assert all(a.startswith("tcp://127.0.0.1:") for a in c.scheduler_info()["workers"])  # over loopback
    yield c
    c.close()
    cluster.close()


def _args(*argv):
    return cli.build_parser().parse_args(["render", *map(str, argv)])


def _single(tmp_path, name, *argv):
    """The same command line rendered in this process, without Dask."""
    out = tmp_path / name
    cli.cmd_render(_args(*argv, "--out", out))
    return exr.read_exr(str(out))[0]


def _same(a, b):
    for k in ("R", "G", "B", "A"):
        np.testing.assert_allclose(b[k], a[k], rtol=0, atol=2e-7)
        np.testing.assert_allclose(b[f"error.{k}"], a[f"error.{k}"], rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(b["Z"], a["Z"])
    assert a["A"].max() > 0.3 and a["error.A"].max() > 0.01


def test_frames_and_repetitions_on_a_local_cluster_equal_one_process(client, tmp_path):
    pts, tets = box_tets((0, 0, 0), (1, 1, 1), (3, 3, 3))
    for step in (0, 1):
        save_tets(tmp_path / f"series_{step}.vtu", pts, tets, point_data={"f": pts[:, 0] * (1 + step) + pts[:, 2]})
    series = str(tmp_path / "series_#.vtu")
    scene = [series, "--field", "f", "--range", "0", "3", "--opacity", "0.6", *COMMON, "--lr", "3"]
    parts = []
    summary = distributed.render_distributed(
        _args(*scene, "--frames", "0:1", "--chunk", "2", "--out", tmp_path / "d_##.exr"), client,
        on_part=lambda rec, done, total: parts.append((rec["header"]["pbvr.first_repetition"], rec["pid"])))
    assert summary["tasks"] == 4 and summary["frames"] == [0, 1] and summary["lr"] == 3
    assert summary["outs"] == [str(tmp_path / "d_00.exr"), str(tmp_path / "d_01.exr")]
    assert sorted(k for k, _ in parts) == [0, 0, 2, 2]
    assert len({pid for _, pid in parts}) == 2 and os.getpid() not in {pid for _, pid in parts}
    frames = []
    for step in (0, 1):
        single = _single(tmp_path, f"s{step}.exr", *scene, "--step", step)
        got, header = exr.read_exr(str(tmp_path / f"d_0{step}.exr"))
        _same(single, got)
        assert header["pbvr.merged_ranges"] == "0:2,2:3"
        frames.append(got)
    assert np.abs(frames[0]["R"] - frames[1]["R"]).max() > 0.05  # two different steps


def test_killed_worker_is_retried_and_no_part_is_lost_or_doubled(client, tmp_path):
    scene = [DEMO, "--field", "density", *COMMON, "--lr", "6", "--chunk", "1"]
    killed = {}

    def kill_a_busy_worker(rec, done, total):
        if killed:
            return
        for _ in range(200):  # a worker with a part in progress
            busy = {w: ks for w, ks in client.processing().items() if ks}
            if busy:
                break
            time.sleep(0.05)
        worker, keys = next(iter(busy.items()))
        pid = client.run(os.getpid, workers=[worker])[worker]
        killed.update(worker=worker, keys=set(keys), pid=pid)
        os.kill(pid, signal.SIGKILL)

    records = []
    summary = distributed.render_distributed(
        _args(*scene, "--out", tmp_path / "d.exr"), client,
        on_part=lambda rec, done, total: (records.append(rec), kill_a_busy_worker(rec, done, total)))
    assert killed, "no worker was busy"
    firsts = sorted(r["header"]["pbvr.first_repetition"] for r in records)
    assert firsts == [0, 1, 2, 3, 4, 5]  # each part once
    lost = [r for r in records if any(f"-{r['header']['pbvr.first_repetition']}-1-" in k for k in killed["keys"])]
    assert lost and all(r["pid"] != killed["pid"] for r in lost)  # redone by a live worker
    with pytest.raises(ProcessLookupError):
        os.kill(killed["pid"], 0)
    got, header = exr.read_exr(str(tmp_path / "d.exr"))
    assert header["pbvr.merged_parts"] == 6
    _same(_single(tmp_path, "s.exr", *scene), got)
    assert summary["tasks"] == 6


def test_a_failing_part_stops_the_render_with_its_error(client, tmp_path):
    args = _args(str(tmp_path / "missing.vtu"), *COMMON, "--lr", "2", "--out", tmp_path / "d.exr")
    with pytest.raises(cli.PBVRError, match=r"repetitions \[[01], [12]\) failed on the cluster: .*missing.vtu"):
        distributed.render_distributed(args, client)
    assert not (tmp_path / "d.exr").exists()
