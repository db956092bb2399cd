#!/usr/bin/env bash
# `make setup`: prepare a Debian/Ubuntu machine for PBVR development, one venv per tested Blender.
#
#  1. system libraries that the bpy wheel, vtk and headless Mesa EGL (llvmpipe) rendering need,
#     installed with apt only when `dpkg -s` says they are missing;
#  2. for each Blender of .ci/blenders.txt (a `bpy` version and its Python): the interpreter (found
#     as python3.X on PATH or under pyenv's versions), and .venvs/bpy-<version> with it (created
#     only when missing or unusable). A missing interpreter is one line saying what to install;
#     that Blender's venv is then left out and the others are made;
#  3. the pinned packages of .ci/requirements-py3XX.txt and that `bpy` (pip runs only when a pin is
#     not satisfied);
#  4. the repository importable as `pbvr` in each venv: site-packages/pbvr -> repository root;
#     .venv -> the first (newest) Blender's venv, the one `make demo` and the README's commands use.
#
# Idempotent; a second run takes about a second. Environment: PBVR_BLENDERS="5.3.1 4.2.23" to set
# up only some, PYTHON311/PYTHON313 to name an interpreter, PBVR_SKIP_APT=1 to skip step 1.
# Prints, last, one line `[setup] venvs: <version> ...` of the venvs that are ready.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"

log() { printf '[setup] %s\n' "$*"; }

# Runtime libraries, from `ldd` / `dlopen` names of bpy/__init__.so, bpy/lib/*.so and vtkmodules:
#   libX11 libXext libXrender libXfixes libXi libxkbcommon libSM libICE (bpy), libXt (vtk),
#   libGL/libGLX/libOpenGL (glvnd), libEGL + the Mesa EGL vendor + DRI (llvmpipe) drivers for
#   Blender's headless GPU context, zlib (vtk). Mesa's own dependencies come with apt.
APT_PACKAGES=(
  libx11-6 libxext6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6 libice6 libxt6
  libgl1 libglx0 libopengl0 libegl1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 libgbm1
  zlib1g
)

SUDO=()
if [ "$(id -u)" != 0 ]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then SUDO=(sudo -n); fi
fi

apt_install() {
  # apt_install PKG...: install the given packages (apt-get update first).
  if ! command -v apt-get >/dev/null 2>&1; then
    log "apt-get not found: install these packages by hand: $*"; return 1
  fi
  if [ "$(id -u)" != 0 ] && [ ${#SUDO[@]} -eq 0 ]; then
    log "not root and no password-less sudo: install these packages by hand: $*"; return 1
  fi
  log "apt-get install $*"
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"
}

have_pkg() {
  # Also accept the 64-bit time_t rename of Debian 13 / Ubuntu 24.04 (libxt6 -> libxt6t64).
  local p
  for p in "$1" "${1}t64"; do
    dpkg -s "$p" 2>/dev/null | grep -q '^Status: install ok installed' && return 0
  done
  return 1
}

# 1. System libraries (and make, which the Makefile needs).
if [ "${PBVR_SKIP_APT:-0}" != 1 ] && command -v dpkg >/dev/null 2>&1; then
  missing=()
  for p in "${APT_PACKAGES[@]}"; do have_pkg "$p" || missing+=("$p"); done
  command -v make >/dev/null 2>&1 || missing+=(make)
  if [ ${#missing[@]} -gt 0 ]; then
    apt_install "${missing[@]}" || log "warning: continuing without: ${missing[*]}"
  fi
elif [ "${PBVR_SKIP_APT:-0}" != 1 ]; then
  log "no dpkg: not a Debian/Ubuntu system, skipping system libraries (${APT_PACKAGES[*]})"
fi

# 2.-4. One venv per Blender.
find_python() {
  # find_python 3.13: an interpreter of that version (env PYTHON313, python3.13, pyenv, /usr/bin).
  local want="$1" var="PYTHON${1/./}" cand
  local cands=("${!var:-}" "python$want")
  if command -v pyenv >/dev/null 2>&1; then
    cands+=("$(pyenv root)"/versions/"$want"*/bin/python"$want")
  fi
  cands+=("$HOME"/.pyenv/versions/"$want"*/bin/python"$want" /usr/bin/python"$want" /usr/local/bin/python"$want")
  for cand in "${cands[@]}"; do
    [ -n "$cand" ] || continue
    # a pyenv shim exists but refuses a version that is not selected: running it is the check
    if "$cand" -c "import sys; sys.exit(sys.version_info[:2] != tuple(map(int, '$want'.split('.'))))" >/dev/null 2>&1 \
       && "$cand" -c 'import ensurepip, venv' >/dev/null 2>&1; then
      "$cand" -c 'import sys; print(sys.executable)'; return 0
    fi
  done
  return 1
}

pins_ok() {
  # pins_ok PYTHON REQS BPY: every pin of REQS and bpy==BPY satisfied (read from the metadata, fast).
  "$1" - "$2" "$3" <<'EOF'
import importlib.metadata as md, re, sys
bad = []
lines = open(sys.argv[1]).read().splitlines() + [f"bpy=={sys.argv[2]}"]
for line in lines:
    line = line.split("#", 1)[0].strip()
    if not line:
        continue
    name, _, want = line.partition("==")
    name = re.sub(r"\[.*\]", "", name).strip()  # extras: dask[distributed] is the package dask
    try:
        have = md.version(name)
    except md.PackageNotFoundError:
        have = None
    if have != want:
        bad.append(f"{name} {have or 'missing'} (want {want})")
if bad:
    print("[setup] to install: " + ", ".join(bad[:6]) + (f" and {len(bad) - 6} more" if len(bad) > 6 else ""))
    sys.exit(1)
EOF
}

ready=()
missing_py=()
first=""
while read -r bpy_version py_version _what; do
  case "$bpy_version" in ""|\#*) continue;; esac
  [ -n "$first" ] || first="$bpy_version"
  if [ -n "${PBVR_BLENDERS:-}" ] && [[ " $PBVR_BLENDERS " != *" $bpy_version "* ]]; then continue; fi
  venv="$ROOT/.venvs/bpy-$bpy_version"
  reqs="$ROOT/.ci/requirements-py${py_version/./}.txt"
  vpy="$venv/bin/python"
  if ! { [ -x "$vpy" ] && "$vpy" -c "import sys; sys.exit(sys.version_info[:2] != tuple(map(int, '$py_version'.split('.'))))" \
         && "$vpy" -m pip --version >/dev/null 2>&1; }; then
    if ! py=$(find_python "$py_version"); then
      log "Python $py_version not found (Blender $bpy_version needs it): install python$py_version and python$py_version-venv (apt, or \`pyenv install $py_version\`), or set PYTHON${py_version/./}=/path/to/python$py_version"
      missing_py+=("$bpy_version")
      continue
    fi
    rm -rf "$venv"
    log "creating ${venv#$ROOT/} with $py"
    "$py" -m venv "$venv"
  fi
  if ! pins_ok "$vpy" "$reqs" "$bpy_version"; then
    log "pip install bpy==$bpy_version -r ${reqs#$ROOT/} into ${venv#$ROOT/} (the bpy wheel is ~370 MB: the first time takes a while)"
    "$vpy" -m pip install --disable-pip-version-check --no-input -q -r "$reqs" "bpy==$bpy_version"
    pins_ok "$vpy" "$reqs" "$bpy_version"
  fi
  site="$("$vpy" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  link="$site/pbvr"
  if ! { [ -L "$link" ] && [ "$(readlink "$link")" = "$ROOT" ]; }; then
    if [ -L "$link" ] || [ ! -e "$link" ]; then
      ln -sfn "$ROOT" "$link"
    else
      log "error: $link exists and is not a symlink; remove it and rerun"; exit 1
    fi
  fi
  "$vpy" -c 'import pbvr, os, sys; sys.exit(os.path.realpath(os.path.dirname(pbvr.__file__)) != sys.argv[1])' "$ROOT" \
    || { log "error: 'import pbvr' in $vpy does not resolve to $ROOT"; exit 1; }
  ready+=("$bpy_version")
done < "$ROOT/.ci/blenders.txt"

# .venv: the newest Blender's venv, for the README's `.venv/bin/python -m pbvr ...` (a real folder
# that a developer made by hand is left alone).
if [ ${#ready[@]} -gt 0 ] && [ "${ready[0]}" = "$first" ]; then  # (the newest is among those set up)
  if [ -L "$ROOT/.venv" ] || [ ! -e "$ROOT/.venv" ]; then
    ln -sfn ".venvs/bpy-$first" "$ROOT/.venv"
  elif [ "$(readlink -f "$ROOT/.venv")" != "$ROOT/.venvs/bpy-$first" ]; then
    log "note: .venv is a folder of its own, not the link to .venvs/bpy-$first; the Makefile uses .venvs/bpy-$first"
  fi
fi
[ ${#missing_py[@]} -eq 0 ] || log "left out (no interpreter): bpy ${missing_py[*]}"
[ ${#ready[@]} -gt 0 ] || { log "error: no venv could be made"; exit 1; }
log "venvs: ${ready[*]}"
