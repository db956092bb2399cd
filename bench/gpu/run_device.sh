#!/usr/bin/env bash
# One prepared run of the streaming PBVR kernels on a GPU machine without Blender (issue 9):
#   bash bench/gpu/run_device.sh            (from the repository root or anywhere)
# Needs only what travels in the repository tree: Python 3 (3.12 on the device), and either
# moderngl/glcontext/numpy importable or their wheels in bench/gpu/wheels (bench/gpu/fetch_wheels.sh,
# run where there is internet; the folder is git-ignored, so carry it). No internet used here.
#
# 1. installs the wheels into a temporary folder (pip --no-index, or plain unzip without pip);
# 2. finds an EGL driver (NVIDIA's vendor file as the fallback) and prints the GL renderer;
# 3. runs harness.py --check (the exactness and unbiasedness checks), then the timing cases at
#    1M, 4.4M and 20M tetrahedra, 256² and 512², Ls 1 and 2, within a total budget (420 s less the
#    check's time, so that the whole script stays under 8 minutes;
#    a mesh whose table building would not fit is skipped, each case is capped in time; the table
#    is rewritten after every case, so a run cut short still leaves the rows it finished);
# 4. prints a Markdown table and, only if the renderer is a real GPU (not llvmpipe), writes it to
#    bench/results/gpu_device.md (and .json).
# Environment: PYTHON (interpreter), BUDGET_S (total seconds for the timing cases), CASE_S (timing
# seconds per case), TETS, SIZES, LSS (space-separated lists), REPS.
set -uo pipefail
START=$(date +%s)
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for cand in python3.12 python3 python; do
    if command -v "$cand" >/dev/null 2>&1; then PY="$cand"; break; fi
  done
fi
echo "== python: $(command -v "$PY") ($("$PY" -V 2>&1))"
TMP="$(mktemp -d /tmp/pbvr_gpu.XXXXXX)"
trap 'rm -rf "$TMP"' EXIT

# -- 1. dependencies ------------------------------------------------------------------------------
if "$PY" -c "import moderngl, glcontext, numpy" >/dev/null 2>&1; then
  echo "== moderngl, glcontext and numpy already importable"
else
  SITE="$TMP/site"
  mkdir -p "$SITE"
  if ! ls "$HERE"/wheels/*.whl >/dev/null 2>&1; then
    echo "!! no wheels in $HERE/wheels: run bench/gpu/fetch_wheels.sh where there is internet and carry the folder"
    exit 2
  fi
  if "$PY" -m pip --version >/dev/null 2>&1 && \
     "$PY" -m pip install --quiet --no-index --no-deps --disable-pip-version-check \
        --find-links "$HERE/wheels" --target "$SITE" moderngl glcontext numpy; then
    echo "== installed the wheels with pip into $SITE"
  else
    echo "== pip unavailable or failed: unpacking the wheels (they are zip files) into $SITE"
    for w in "$HERE"/wheels/*.whl; do "$PY" -m zipfile -e "$w" "$SITE" || exit 2; done
  fi
  export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PY" -c "import moderngl, numpy; print('== moderngl', moderngl.__version__, '| numpy', numpy.__version__)" || exit 2

# -- 2. EGL ---------------------------------------------------------------------------------------
probe() {
  timeout 60 "$PY" - <<'PYEOF'
import sys
sys.path.insert(0, "bench/gpu")
import host
ctx = host.create_context()
print(ctx.info["GL_RENDERER"], "|", ctx.info["GL_VENDOR"], "|", ctx.info["GL_VERSION"])
PYEOF
}
NV_JSON=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
RENDERER="$(probe 2>"$TMP/probe.err")"
if { [ -z "$RENDERER" ] || echo "$RENDERER" | grep -qiE "llvmpipe|softpipe|swrast"; } && [ -f "$NV_JSON" ] \
   && [ -z "${__EGL_VENDOR_LIBRARY_FILENAMES:-}" ]; then
  echo "== EGL gave '${RENDERER:-nothing}'; trying NVIDIA's vendor file $NV_JSON"
  export __EGL_VENDOR_LIBRARY_FILENAMES="$NV_JSON"
  RENDERER="$(probe 2>"$TMP/probe.err")"
fi
if [ -z "$RENDERER" ]; then
  echo "!! no EGL context:"; cat "$TMP/probe.err"; exit 3
fi
echo "== GL renderer: $RENDERER"
command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
echo "== host: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores; load: $(cut -d' ' -f1-3 /proc/loadavg)"
GPU=1
echo "$RENDERER" | grep -qiE "llvmpipe|softpipe|swrast|software" && GPU=0

# -- 3. check, then timing --------------------------------------------------------------------------
echo "== harness.py --check"
timeout 120 "$PY" bench/gpu/harness.py --check
CHECK=$?
[ $CHECK -ne 0 ] && echo "!! the check failed (exit $CHECK); timing anyway, but the numbers are suspect"

USED=$(( $(date +%s) - START ))
BUDGET="${BUDGET_S:-$(( 420 - USED ))}"
[ "$BUDGET" -lt 60 ] && BUDGET=60
echo "== timing, budget ${BUDGET} s (${USED} s used so far)"
RES="$TMP/gpu_device"
NOTE="Run by bench/gpu/run_device.sh; harness --check exit status: $CHECK."
timeout $(( BUDGET + 40 )) "$PY" bench/gpu/harness.py --tets ${TETS:-1e6 4.4e6 2e7} --size ${SIZES:-256 512} \
    --ls ${LSS:-1 2} --reps "${REPS:-512}" --case-s "${CASE_S:-8}" --budget-s "$BUDGET" \
    --markdown "$RES.md" --json "$RES.json" --note "$NOTE"
RC=$?

# -- 4. results -----------------------------------------------------------------------------------
if [ -f "$RES.md" ] && [ $GPU -eq 1 ]; then
  mkdir -p bench/results
  cp "$RES.md" bench/results/gpu_device.md
  cp "$RES.json" bench/results/gpu_device.json
  echo "== wrote bench/results/gpu_device.md (commit it with the GPU's name)"
elif [ $GPU -eq 0 ]; then
  echo "== software renderer: bench/results/gpu_device.md left alone"
fi
if [ -n "${OUT:-}" ] && [ -d "${OUT:-}" ] && [ -f "$RES.md" ]; then  # the device tool's folder that comes back
  cp "$RES.md" "$RES.json" "$OUT/" && echo "== copied the results to \$OUT"
fi
echo "== done in $(( $(date +%s) - START )) s (check exit $CHECK, timing exit $RC)"
[ $CHECK -ne 0 ] && exit $CHECK
exit $RC
