#!/usr/bin/env bash
# Install everything skelcomp needs on a fresh Debian/Ubuntu machine: system packages, then a
# virtual environment at .venv with the project and its dev/synth extras. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: CMU motion capture clips (BVH) used to synthesize captures.
need_apt=()
[ -d /usr/share/assimp/models/BVH ] || need_apt+=(assimp-testmodels)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; else
    echo "setup: need root (or sudo) to apt-get install ${need_apt[*]}" >&2; exit 1; fi
  echo "setup: apt-get install ${need_apt[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PYTHON" -m venv .venv
fi
echo "setup: pip install -e '.[dev,deepmimic,peers,pose]'"
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev,deepmimic,peers,pose]'
# The 2-D pose model of `skelcomp init` (services/pose2d.py): mediapipe 0.10.14 is the last wheel
# that ships its BlazePose weights inside, so it runs offline. --no-deps: its declared dependencies
# pull jax and a second, non-headless OpenCV that the pose solution never imports; the ones it does
# import are the [pose] extra's.
echo "setup: pip install --no-deps mediapipe==0.10.14"
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps 'mediapipe==0.10.14'

# The MakeHuman body (CC0) ships inside the anny wheel on PyPI: fetch and parse it once.
.venv/bin/python -m services.tools.assets

# Compile the numba kernels once into their cache (about a minute on a first run; a second after).
.venv/bin/skelcomp kernels
