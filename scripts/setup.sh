#!/usr/bin/env bash
# Set up partpose on a fresh Debian/Ubuntu machine: system libraries (apt), a venv at .venv, the package.
# Idempotent: rerunning only installs what is missing. Usage: scripts/setup.sh [--dev | --ros]
# (--ros: the ROS 2 wheels of `partpose ros2` / `predict --bag`; --dev installs them too, for their tests)
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PKGS="libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgles2 libgomp1"
# --dev: headless Chromium + driver for the digital-twin browser test
[ "${1:-}" = "--dev" ] && APT_PKGS="$APT_PKGS chromium chromium-driver"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  echo "[setup] apt-get install$missing"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
extra=""; [ "${1:-}" = "--dev" ] && extra="[dev,ros]"; [ "${1:-}" = "--ros" ] && extra="[ros]"
stamp=".venv/.partpose-installed$extra"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[setup] pip install -e .$extra"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first: the CPU wheel of this exact version (a range would pull a multi-GB CUDA build)
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".$extra"
  touch "$stamp"
fi
if [ "${1:-}" != "--dev" ]; then
  # the refiner's and verifier's viewpoint models of the bundled example parts: built once (~1.5 min on 2 cores),
  # cached in examples/lmo_mini/models/.partpose/ (with the parsed meshes); then the compiled (numba) loops of the
  # depth registration, cached beside their source, so that the README's main job does not compile them (~10-30 s)
  .venv/bin/partpose info examples/lmo_mini/models --views | grep -v "^[│┃┏┡└━─ ]" || true
  .venv/bin/python -c "from partpose.estimators.coarse.registration.projective import compile_kernels; compile_kernels()"
fi
echo "[setup] ready: .venv/bin/partpose"
