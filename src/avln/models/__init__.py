"""Visual backbones with the parameter names of timm / torchvision, so their checkpoints load as is.

``apply_early_exit(timm_model)`` gives a stock timm ViT the same early-exit API in place instead (no weight
conversion): see :mod:`avln.models.timm_patch`.
"""

from .timm_patch import apply_early_exit

__all__ = ["apply_early_exit"]
