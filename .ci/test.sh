#!/usr/bin/env bash
# `make test`: the test matrix over the Blenders of .ci/blenders.txt, each in its own venv
# (.venvs/bpy-<version>, made by `make setup`): the whole suite on the newest, the Blender-facing
# tests (`-m blender`) on the others. Each run's pytest exit status goes to out/pytest-<version>.rc;
# out/pytest.rc is the first non-zero one (0 when all passed). A Blender whose venv is missing (its
# Python is not installed) fails the matrix with the reason, unless PBVR_BLENDERS names the ones to
# run. Extra pytest arguments: PYTEST_ARGS.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"
mkdir -p out
rm -f out/pytest.rc out/pytest-*.rc
# The extension zips: built by the first Blender's run (tests/test_extension_package.py), installed
# by every Blender's run from there.
export PBVR_EXTENSION_DIST="$ROOT/out/extension-dist"
rm -rf "$PBVR_EXTENSION_DIST"
# Two workers on two cores: most of a test's time is Blender's start-up, file I/O and llvmpipe's
# single-threaded stretches, so the second worker fills them (`--durations` lists each test's time).
XDIST=(-n "${PBVR_TEST_WORKERS:-2}" --dist loadgroup)
FLAGS=(-q -rs -p no:cacheprovider --durations=25 "${XDIST[@]}")  # -rs: every skip with its reason
overall=0
summary=()
while read -r bpy_version py_version what; do
  case "$bpy_version" in ""|\#*) continue;; esac
  if [ -n "${PBVR_BLENDERS:-}" ] && [[ " $PBVR_BLENDERS " != *" $bpy_version "* ]]; then continue; fi
  vpy=".venvs/bpy-$bpy_version/bin/python"
  if [ ! -x "$vpy" ]; then
    echo "[test] bpy $bpy_version: no venv (.venvs/bpy-$bpy_version; Python $py_version missing? see make setup): FAILED" >&2
    summary+=("bpy $bpy_version (Python $py_version): not run, no venv")
    overall=1
    continue
  fi
  sel=()
  [ "$what" = all ] || sel=(-m blender)
  echo "[test] bpy $bpy_version (Python $py_version): ${what/blender/the Blender-facing tests}" >&2
  start=$(date +%s)
  rc=0
  "$vpy" -m pytest "${FLAGS[@]}" "${sel[@]}" --junitxml="out/junit-$bpy_version.xml" ${PYTEST_ARGS:-} tests || rc=$?
  echo "$rc" > "out/pytest-$bpy_version.rc"
  [ "$rc" -eq 5 ] && echo "error: pytest collected no tests for bpy $bpy_version (exit code 5)" >&2
  summary+=("bpy $bpy_version (Python $py_version, $what): exit $rc in $(( $(date +%s) - start )) s")
  [ "$overall" -ne 0 ] || overall=$rc
done < .ci/blenders.txt
echo "$overall" > out/pytest.rc
printf '[test] %s\n' "${summary[@]}" >&2
exit "$overall"
