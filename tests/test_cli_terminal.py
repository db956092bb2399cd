"""The command line on a terminal and off it (issue 11 §7): a progress bar on stderr only when it is
a terminal (a pty here), none with --quiet or into a pipe; the summary JSON is the last line of
stdout; no `EGL Error` driver lines on a clean run (--verbose keeps them)."""
from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time

import pytest

from conftest import DEMO, run_cli

RENDER = ["render", DEMO, "--field", "density", "--size", 32, 32, "--lr", 4, "--ls", 1, "--opacity", 0.3,
          "--unit-length", 0.1]


def _last_json(stdout: str) -> dict:
    lines = [l for l in stdout.splitlines() if l.strip()]
    assert lines, stdout
    return json.loads(lines[-1])


def run_on_pty(*args, timeout=600):
    """``python -m pbvr ARGS`` with stderr on a pseudo-terminal and stdout on a pipe:
    (returncode, stdout, what the terminal got)."""
    import pty

    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "pbvr", *map(str, args)], stdout=subprocess.PIPE,
                         stderr=slave, stdin=subprocess.DEVNULL, env=dict(os.environ))
    os.close(slave)
    got = bytearray()
    t0 = time.time()
    while True:
        r, _, _ = select.select([master], [], [], 0.2)
        if r:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the child closed its end
                break
            if not chunk:
                break
            got += chunk
        elif p.poll() is not None:
            break
        assert time.time() - t0 < timeout, "timed out"
    stdout = p.stdout.read().decode()
    p.wait()
    os.close(master)
    return p.returncode, stdout, got.decode("utf-8", "replace")


def test_clean_run_into_pipes_has_no_progress_no_driver_lines_and_json_last(tmp_path):
    rc, stdout, stderr = run_cli(*RENDER, "--out", tmp_path / "a.exr")
    assert rc == 0, stderr
    assert "EGL Error" not in stderr
    assert "\r" not in stderr and "%" not in stderr  # no bar into a pipe
    assert stderr.strip() == "", stderr
    assert len(stdout.strip().splitlines()) == 1, stdout  # stdout holds only the summary
    s = _last_json(stdout)
    assert s["command"] == "render" and s["lr"] == 4


def test_progress_bar_on_a_terminal(tmp_path):
    rc, stdout, term = run_on_pty(*RENDER, "--out", tmp_path / "b.exr")
    assert rc == 0, term
    assert "EGL Error" not in term
    assert "\r" in term and "render [" in term and "100.0%" in term, term
    frames = [f for f in term.split("\r") if "render [" in f]
    assert frames and "#" * 30 in frames[-1]  # the last frame is a full bar
    assert term.endswith("\n") or term.endswith("\r\n")  # and the bar's line is closed
    assert _last_json(stdout)["command"] == "render"  # stdout untouched by the bar


def test_quiet_on_a_terminal_prints_nothing_but_json(tmp_path):
    rc, stdout, term = run_on_pty(*RENDER, "--out", tmp_path / "c.exr", "--quiet")
    assert rc == 0, term
    assert term.strip() == "", term
    assert _last_json(stdout)["command"] == "render"


def test_reference_progress_on_a_terminal_and_not_into_a_pipe(tmp_path):
    args = ["reference", DEMO, "--field", "density", "--size", 24, 24, "--opacity", 0.3, "--unit-length", 0.1]
    rc, stdout, term = run_on_pty(*args, "--out", tmp_path / "r.exr")
    assert rc == 0, term
    assert "reference [" in term and "100.0%" in term, term
    assert _last_json(stdout)["command"] == "reference"
    rc, stdout, stderr = run_cli(*args, "--out", tmp_path / "r2.exr")
    assert rc == 0 and stderr.strip() == "", stderr
    assert _last_json(stdout)["command"] == "reference"


def test_verbose_lists_stages_and_keeps_driver_lines(tmp_path):
    rc, stdout, stderr = run_cli(*RENDER, "--out", tmp_path / "d.exr", "--verbose")
    assert rc == 0, stderr
    assert "pbvr: read " in stderr and "pbvr: rendered in Blender" in stderr and "RMS error" in stderr
    assert "0 EGL driver lines left out" in stderr  # --verbose filters nothing
    assert _last_json(stdout)["command"] == "render"


def test_error_after_a_bar_is_on_its_own_line(tmp_path):
    rc, stdout, term = run_on_pty("render", DEMO, "--max-particles", 1000, "--out", tmp_path / "e.exr")
    assert rc == 2
    lines = [l for l in term.replace("\r\n", "\n").split("\n") if l.strip()]
    assert lines[-1].startswith("pbvr: error: ") and "budget" in lines[-1], term
    assert "EGL Error" not in term


def test_quiet_and_verbose_exclude_each_other(tmp_path):
    rc, _, stderr = run_cli(*RENDER, "--out", tmp_path / "f.exr", "--quiet", "--verbose")
    assert rc == 2 and stderr.startswith("pbvr: error: ") and "not allowed with" in stderr


def test_driver_lines_filter_keeps_other_output_in_order():
    """core.terminal.DriverLines on fds 2 and 1 themselves (what a C library writes), in a child process."""
    code = r"""
import os, sys
from pbvr.addon.core.terminal import DriverLines
with DriverLines() as d:
    os.write(2, b"first\n")
    os.write(2, b"EGL Error (0x3009): EGL_BAD_MATCH: Arguments are inconsistent\n")
    print("second", file=sys.stderr)
    os.write(2, b"EGL Error (0x300c): EGL_BAD_PARAMETER\nthird\n")
    os.write(1, b"00:00.438  gpu.vulkan       | WARNING Unable to initialize a Vulkan 1.1 instance.\nout\n")
    os.write(1, b"Fra:1 Mem:10.93M (Peak 10.93M) | Time:00:00.35 | streaming 2,788 candidates per repetition\n")
print("dropped", d.dropped, file=sys.stderr)
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == ["first", "second", "third", "dropped 4"]
    assert p.stdout.splitlines() == ["out"]  # Blender 5.3's Vulkan note goes to stdout
