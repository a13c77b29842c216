#!/usr/bin/env bash
# One-time set-up on a fresh Debian machine (as root, or with sudo): headless EGL for MuJoCo, the CPU build
# of PyTorch, and avln with its test and optional extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null; then SUDO="sudo"; fi
if command -v apt-get >/dev/null; then
  need=""
  # EGL/OSMesa: headless MuJoCo. MagickWand: the ImageMagick reference for motion blur (tests only).
  for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 libmagickwand-dev; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need="$need $pkg"
  done
  if [ -n "$need" ]; then
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $need >/dev/null
  fi
fi
PY=${PYTHON:-python3}
# torch first and pinned: a plain `torch` requirement would pull a multi-GB CUDA build.
$PY -m pip install -q torch==2.13.0
# No timm here (tests that need real timm skip without it): timm needs torchvision, and PyPI's
# torchvision==0.28.0 (the one matching torch 2.13.0) is a CUDA build that installs beside the CPU torch but
# cannot be imported (its _C.so needs libtorch_cuda.so); an unpinned `pip install timm` would even replace
# torch with a CUDA build.
$PY -m pip install -q -e ".[test,robust,sgm]"
echo "avln set up: $($PY -c 'import avln, torch; print("avln", avln.__version__, "torch", torch.__version__)')"
