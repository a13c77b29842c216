"""Visual backbones with the parameter names of timm / torchvision, so their checkpoints load as is.

``apply_early_exit(timm_model)`` gives a stock timm ViT the same early-exit API in place instead (no weight
conversion): see :mod:`avln.models.timm_patch`. ``apply_tome(model, r)`` adds token merging (ToMe-style) to
our ViT or a timm ViT in place, ``with_tome(model, r)`` gives a merging view sharing the weights: see
:mod:`avln.models.tome_patch`.
"""

from .timm_patch import apply_early_exit
from .tome_patch import apply_tome, with_tome

__all__ = ["apply_early_exit", "apply_tome", "with_tome"]
