"""Import timm beside a CPU torch whose torchvision is a CUDA build: the one place that knows about it.

Why this exists. timm imports torchvision at import time (``timm.layers`` uses ``torchvision.ops.misc``), and
the torchvision matching torch 2.13.0 on PyPI (0.28.0) is a CUDA build. Installed beside torch 2.13.0+cpu
(``scripts/setup.sh`` does so with ``pip install --no-deps``, so that pip cannot swap torch for a CUDA one),
its compiled extension ``torchvision/_C.so`` cannot load: it links against ``libtorch_cuda.so`` and
``libc10_cuda.so``, which the CPU torch does not ship. torchvision tolerates that failure (its ``_has_ops()``
then says False and every compiled op raises a clear "Couldn't load custom C++ ops" error when called), but
``torchvision._meta_registrations`` registers fake kernels for ``torchvision::nms`` and ``torchvision::qnms``
without that check, and registering a kernel for an operator nobody declared raises
``RuntimeError: operator torchvision::nms does not exist`` -- so ``import torchvision``, and with it
``import timm``, fails.

What it does. :func:`import_timm` first checks whether torchvision's extension loads here. Only when it does
not (the specific failure above; a working CPU or CUDA torchvision is left untouched) does it declare the two
operator schemas, exactly as torchvision's C++ sources declare them, with no kernels. torchvision then
imports; its compiled ops stay unavailable (``torchvision.ops.nms`` raises torchvision's own error), which
timm's ViTs never use. Nothing in avln needs timm at run time; this is for the tests that check our ViT and
:func:`avln.models.apply_early_exit` against real timm, and for users with the same install.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import torch

__all__ = ["import_timm", "ensure_torchvision_importable"]

#: The schemas torchvision's extension would define (torchvision/csrc/ops/nms.cpp and
#: csrc/ops/quantized/cpu/qnms_kernel.cpp), and which torchvision/_meta_registrations.py expects.
TORCHVISION_STUB_SCHEMAS = {
    "nms": "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms": "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
}

# Kept alive for the life of the process: a torch.library.Library drops its definitions when collected.
_stub_library: torch.library.Library | None = None


def _op_declared(name: str) -> bool:
    return hasattr(torch.ops.torchvision, name)


def _extension_path(package_dir: Path) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = package_dir / f"_C{suffix}"
        if path.is_file():
            return path
    return None


def _torchvision_extension_loads(package_dir: Path) -> bool:
    """Whether torchvision's ``_C`` extension loads into this torch (loading it is what ``import
    torchvision`` does first anyway; a second load by torchvision is a no-op)."""
    path = _extension_path(package_dir)
    if path is None:
        return False
    try:
        torch.ops.load_library(str(path))
    except (OSError, ImportError):
        return False
    return True


def ensure_torchvision_importable() -> bool:
    """Declare the ``torchvision::nms`` / ``torchvision::qnms`` schemas if, and only if, torchvision is
    installed, not yet imported, and its compiled extension cannot load. Returns whether it declared any."""
    global _stub_library
    if "torchvision" in sys.modules:
        return False  # already imported (so it worked, or it failed for a reason this cannot mend)
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return False
    if _torchvision_extension_loads(Path(next(iter(spec.submodule_search_locations)))):
        return False
    missing = [name for name in TORCHVISION_STUB_SCHEMAS if not _op_declared(name)]
    if not missing:
        return False
    if _stub_library is None:
        _stub_library = torch.library.Library("torchvision", "FRAGMENT")
    for name in missing:
        _stub_library.define(TORCHVISION_STUB_SCHEMAS[name])
    return True


def import_timm() -> ModuleType | None:
    """The ``timm`` module, or None where timm is not installed.

    Where torchvision's compiled extension cannot load (see the module docstring), the two operator schemas
    that ``import torchvision`` needs are declared first. If timm is installed but still cannot be imported,
    raises ImportError saying so (chained to the original error) rather than returning None, so that a broken
    install is not mistaken for an absent one.
    """
    if "timm" in sys.modules:
        return sys.modules["timm"]
    if importlib.util.find_spec("timm") is None:
        return None
    ensure_torchvision_importable()
    try:
        return importlib.import_module("timm")
    except Exception as exc:  # RuntimeError from torchvision's op registration, ImportError, ...
        tv = importlib.util.find_spec("torchvision")
        where = "torchvision is not installed" if tv is None else f"torchvision at {tv.origin}"
        raise ImportError(
            f"timm is installed but cannot be imported with torch {torch.__version__} ({where}): "
            f"{type(exc).__name__}: {exc}. scripts/setup.sh installs a working combination "
            "(torchvision==0.28.0 and timm with --no-deps beside torch==2.13.0)."
        ) from exc
