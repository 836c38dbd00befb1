#!/usr/bin/env bash
# Install everything on a fresh Debian/Ubuntu machine: Mesa for headless MuJoCo rendering (EGL via
# llvmpipe; OSMesa as the alternative), Chromium for the report's browser test, then the pinned Python
# set in .venv. Idempotent and quick when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3

need_apt=()
for lib in libEGL.so.1 libGL.so.1 libOSMesa.so.8; do
  ldconfig -p | grep -q "$lib" || need_apt+=("$lib")
done
pkgs=()
[ ${#need_apt[@]} -gt 0 ] && pkgs+=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
# the report test opens the report in Debian's headless Chromium (driven by Playwright)
command -v chromium >/dev/null || pkgs+=(chromium)
if [ ${#pkgs[@]} -gt 0 ]; then
  echo "installing Debian packages: ${pkgs[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${pkgs[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.sweet-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # the pinned set is ~11 GB installed (torch's CUDA build and its nvidia libraries); pip unpacks
  # beside it, so say so before it fails half-way with ENOSPC
  need_kb=$((12 * 1024 * 1024))
  free_kb=$(df -Pk . | awk 'NR==2 {print $4}')
  if [ "$free_kb" -lt "$need_kb" ]; then
    echo "setup: $(pwd) has $((free_kb / 1024 / 1024)) GB free; installing the Python set needs about 12 GB" >&2
    exit 1
  fi
  # no wheel cache: it would double the footprint of torch on disk
  .venv/bin/pip install -q --no-cache-dir --upgrade pip
  .venv/bin/pip install -q --no-cache-dir -e '.[dev]'
  touch "$stamp"
fi
mkdir -p .sweet/dagster
