"""`make setup` (.ci/setup.sh) on a machine that lacks a Blender's Python: one line saying what to
install, the other Blenders' venvs still made, and an error only when none could be."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _setup(tmp_path, blenders: str, **env):
    root = tmp_path / "repo"
    (root / ".ci").mkdir(parents=True)
    for name in ("setup.sh", "requirements-py311.txt", "requirements-py313.txt"):
        shutil.copy(ROOT / ".ci" / name, root / ".ci" / name)
    (root / ".ci" / "blenders.txt").write_text(blenders)
    # no pyenv, no python3.X on the PATH, an empty home: no interpreter can be found
    bare = tmp_path / "bin"
    bare.mkdir()
    for tool in ("bash", "env", "dirname", "readlink", "rm", "ln", "mkdir", "cat", "printf"):
        if shutil.which(tool):
            (bare / tool).symlink_to(shutil.which(tool))
    full = {"PATH": str(bare), "HOME": str(tmp_path / "home"), "PBVR_SKIP_APT": "1", **env}
    return subprocess.run(["bash", str(root / ".ci" / "setup.sh")], capture_output=True, text=True,
                          env=full, timeout=120, cwd=root)


def test_missing_python_is_one_line_saying_what_to_install(tmp_path):
    p = _setup(tmp_path, "9.9.1  3.99  all\n9.8.1  3.98  blender\n")
    lines = [ln for ln in p.stdout.splitlines() if "not found" in ln]
    assert len(lines) == 2, p.stdout + p.stderr
    assert "Python 3.99 not found (Blender 9.9.1 needs it): install python3.99" in lines[0]
    assert "PYTHON399=" in lines[0]
    assert "left out (no interpreter): bpy 9.9.1 9.8.1" in p.stdout
    assert p.returncode == 1 and "no venv could be made" in p.stdout


def test_a_named_interpreter_is_checked_for_its_version(tmp_path):
    """PYTHON3XX pointing at another version is not taken for it."""
    other = shutil.which("python3") or "/usr/bin/python3"
    p = _setup(tmp_path, "9.9.1  3.99  all\n", PYTHON399=os.path.realpath(other))
    assert "Python 3.99 not found" in p.stdout, p.stdout + p.stderr
    assert not (tmp_path / "repo" / ".venvs").exists()
