#!/usr/bin/env bash
# One-shot set-up on a fresh Debian/Ubuntu machine: system packages, a virtual
# environment in .venv with limbscan and its dev tools, and the segmentation weights.
# Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null; then SUDO="sudo"; fi
need=()
command -v ffmpeg >/dev/null || need+=(ffmpeg)
# Headless Chromium: the test suite opens the HTML report in a real browser.
command -v chromium >/dev/null || need+=(chromium)
# Headless OpenGL (Mesa llvmpipe through EGL) for the synthetic-scan renderer.
for pkg in libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ "${#need[@]}" -gt 0 ] && command -v apt-get >/dev/null; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[dev,batch]"
if [ -x scripts/fetch_models.sh ]; then scripts/fetch_models.sh; fi
