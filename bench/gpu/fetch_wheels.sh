#!/usr/bin/env bash
# Download the wheels that bench/gpu/run_device.sh installs offline on a GPU machine
# (Python 3.12, x86_64 Linux, no internet): moderngl, glcontext and numpy, binary only.
# They land in bench/gpu/wheels/ (git-ignored, about 20 MB). Run this where there is internet,
# then carry bench/gpu/wheels with the repository tree to the GPU machine.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
DEST="$HERE/wheels"
PY="${PYTHON:-python3}"
MODERNGL="${MODERNGL_VERSION:-5.13.0}"
GLCONTEXT="${GLCONTEXT_VERSION:-3.1.0}"
NUMPY="${NUMPY_VERSION:-2.2.6}"
mkdir -p "$DEST"
"$PY" -m pip download --only-binary=:all: \
    --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 \
    --platform manylinux_2_17_x86_64 \
    --python-version 3.12 --implementation cp --abi cp312 --no-deps \
    --dest "$DEST" \
    "moderngl==$MODERNGL" "glcontext==$GLCONTEXT" "numpy==$NUMPY"
ls -l "$DEST"
du -sh "$DEST"
