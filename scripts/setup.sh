#!/usr/bin/env bash
# One-time set-up on a fresh Debian machine (as root, or with sudo): headless EGL for MuJoCo, the CPU build
# of PyTorch, timm (for the real-timm tests), Chromium (the report's browser test) and avln with its test and
# optional extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null; then SUDO="sudo"; fi
if command -v apt-get >/dev/null; then
  need=""
  # EGL/OSMesa: headless MuJoCo. MagickWand: the ImageMagick reference for motion blur (tests only).
  # chromium + chromium-driver: tests/test_report.py opens the run page in headless Chromium (selenium).
  for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 libmagickwand-dev chromium chromium-driver; do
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
# timm, for the tests that check our ViT and the timm patch against real timm. Never let pip resolve timm's
# or torchvision's own requirements: timm asks for an unpinned torch + torchvision, and the newest
# torchvision pins a newer torch, so a plain `pip install timm` replaces the CPU torch with a multi-GB CUDA
# one. So: torchvision==0.28.0 (the release for torch 2.13.0; its `torch==2.13.0` requirement is already
# met) and a pinned timm with --no-deps, then timm's pure-Python requirements (timm 1.0.29 Requires: torch,
# torchvision, pyyaml, huggingface_hub, safetensors; none of the last three needs torch).
# PyPI's torchvision 0.28.0 is a CUDA build whose compiled ops cannot load beside the CPU torch:
# avln.models.timm_compat.import_timm() makes it importable anyway (see its docstring).
$PY -m pip install -q --no-deps torchvision==0.28.0 timm==1.0.29
$PY -m pip install -q "pillow>=5.3,!=8.3.*" "pyyaml>=5.1" "huggingface_hub>=0.24,<2" "safetensors>=0.4.3"
# backends: onnxruntime + onnx for `avln eval --backend onnxruntime-int8` (pure CPU wheels; no torch requirement)
$PY -m pip install -q -e ".[test,robust,sgm,backends]"
# Nothing above may have swapped the CPU torch for another build.
$PY -c 'import sys, torch; v = torch.__version__; sys.exit(0 if v == "2.13.0+cpu" else f"torch changed to {v}")'
echo "avln set up: $($PY -c 'import avln, torch; print("avln", avln.__version__, "torch", torch.__version__)')"
