"""Give a stock timm ViT avln's early-exit API in place: ``apply_early_exit(model)``.

Why a patch rather than :func:`avln.models.vit.load_timm_state_dict`: users keep their timm model as it is
(its weights, its blocks, whatever timm version built it); there is no conversion step and no second
copy of the weights. As in ToMe, the instance's class is swapped for a subclass that adds
:class:`avln.models.vit.EarlyExitMixin`, so the patched model runs exactly the exit loop our own ViT runs
(``forward_features``, ``forward_layers``, ``first_layer_probe``, ``first_layer_states``,
``forward_early_exit``, plus ``embed_dim``, ``depth``, ``cfg`` and ``cost_model()``), and
``avln.encoder.AdaptivePanoramaEncoder`` accepts it like our ViT.

One change of meaning: timm's ``forward_features`` returns all tokens (N, T, D); the patched model's
``forward_features`` returns the CLS token after the final norm (N, D), which is what the encoder asks
of every backbone. timm's original stays available as ``forward_tokens``, and ``forward`` still returns
timm's logits (``forward_head(forward_tokens(x))``).

Only the variants whose exit state and features we reproduce exactly are accepted: class-token pooling,
one prefix token (no register tokens), position embedding that covers the class token, a fixed image
size, and no extra norms (``fc_norm``, ``norm_pre``). Anything else is refused with a ValueError that
names the reason, rather than giving silently different features. ``pos_drop`` and ``patch_drop`` are
applied as timm applies them (identity in eval). The model is not picklable as a whole after the patch
(its class is made at run time): save its ``state_dict``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..compute import ViTCost
from .vit import EarlyExitMixin, ViTConfig

_LAYOUT = ("patch_embed", "cls_token", "pos_embed", "blocks", "norm")
#: modules timm runs between the position embedding and block 1, in this order
_EMBED_EXTRAS = ("pos_drop", "patch_drop", "norm_pre")


class TimmEarlyExit(EarlyExitMixin):
    """What :func:`apply_early_exit` adds to a timm ``VisionTransformer`` (it is never built directly)."""

    @property
    def embed_dim(self) -> int:
        return int(self.cls_token.shape[-1])

    @property
    def depth(self) -> int:
        return len(self.blocks)

    @property
    def cfg(self) -> ViTConfig:
        """The model's shape as our :class:`ViTConfig` (``num_classes=0``: features only), so code that
        reads ``backbone.cfg`` (cost models, benchmarks) works unchanged."""
        return _config_of(self)

    def cost_model(self) -> ViTCost:
        """Analytic MACs from the model's actual shape (image size, patch, width, depth, MLP ratio)."""
        return ViTCost.from_config(self.cfg)

    def embed(self, x: Tensor) -> Tensor:
        """Patch tokens + CLS + position embedding, then timm's pos_drop / patch_drop / norm_pre where the
        model has them: the state before block 1, as timm's ``forward_features`` computes it."""
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed
        for name in _EMBED_EXTRAS:
            module = getattr(self, name, None)
            if module is not None:
                x = module(x)
        return x

    def forward_tokens(self, x: Tensor, *args: Any, **kwargs: Any) -> Tensor:
        """timm's own ``forward_features``: every token after the final norm, (N, T, D)."""
        original = getattr(super(EarlyExitMixin, self), "forward_features", None)
        if original is not None:
            return original(x, *args, **kwargs)
        h = self.embed(x)
        for blk in self.blocks:
            h = blk(h)
        return self.norm(h)

    def forward(self, x: Tensor) -> Tensor:
        """timm's logits, unchanged by the patch (its ``forward_head`` pools the tokens itself)."""
        if hasattr(self, "forward_head"):
            return self.forward_head(self.forward_tokens(x))
        head = getattr(self, "head", None)
        feats = self.forward_features(x)
        return head(feats) if head is not None else feats


_PATCHED: dict[type, type] = {}


def _patched_class(cls: type) -> type:
    """One subclass per timm class, so patched models of one class share a type (isinstance works)."""
    if cls not in _PATCHED:
        _PATCHED[cls] = type(f"EarlyExit{cls.__name__}", (TimmEarlyExit, cls), {"__module__": __name__})
    return _PATCHED[cls]


def _pair(v: Any) -> tuple[int, int]:
    return (int(v[0]), int(v[1])) if isinstance(v, (tuple, list)) else (int(v), int(v))


def _config_of(model: nn.Module) -> ViTConfig:
    """Our ViTConfig from the module's tensors and layers; ValueError if a shape has no ViTConfig."""
    proj = getattr(model.patch_embed, "proj", None)
    if not isinstance(proj, nn.Conv2d):
        raise ValueError("patch_embed.proj is not a Conv2d: not a timm ViT patch embedding")
    patch = _pair(proj.kernel_size)
    if patch[0] != patch[1] or _pair(proj.stride) != patch:
        raise ValueError(f"patch embedding with kernel {patch} and stride {_pair(proj.stride)}: only square, "
                         "non-overlapping patches are supported")
    img = _pair(getattr(model.patch_embed, "img_size", None) or 0)
    if img[0] != img[1] or img[0] <= 0:
        raise ValueError(f"image size {img}: only square images of a fixed size are supported")
    dim = int(model.cls_token.shape[-1])
    blk = model.blocks[0]
    fc1, fc2 = getattr(getattr(blk, "mlp", None), "fc1", None), getattr(getattr(blk, "mlp", None), "fc2", None)
    if not (isinstance(fc1, nn.Linear) and isinstance(fc2, nn.Linear)) or fc1.out_features != fc2.in_features:
        raise ValueError("blocks[0].mlp is not a plain fc1 -> fc2 MLP (e.g. a gated MLP): the cost model "
                         "prices a two-layer MLP")
    heads = int(getattr(getattr(blk, "attn", None), "num_heads", 0) or max(1, dim // 64))
    return ViTConfig(img_size=img[0], patch_size=patch[0], in_chans=int(proj.in_channels), embed_dim=dim,
                     depth=len(model.blocks), num_heads=heads, mlp_ratio=fc1.out_features / dim, num_classes=0,
                     eps=float(getattr(model.norm, "eps", 1e-6)))


def _is_identity_in_eval(module: nn.Module | None) -> bool:
    """Modules timm puts between embedding and blocks that change nothing in eval mode."""
    if module is None or isinstance(module, (nn.Identity, nn.Dropout)):
        return True
    return type(module).__name__ == "PatchDropout"  # timm's token dropout: training only


def check_supported(model: nn.Module) -> None:
    """Raise ValueError naming the first reason ``model`` cannot be given an exact early exit."""
    missing = [name for name in _LAYOUT if not hasattr(model, name)]
    if missing:
        raise ValueError(f"not a timm VisionTransformer layout: missing {', '.join(missing)}")
    if model.cls_token is None:
        raise ValueError("the model has no class token (class_token=False): avln's features are the CLS token")
    pool = getattr(model, "global_pool", "token")
    if pool != "token":
        raise ValueError(f"global_pool={pool!r}: only 'token' pooling is supported (avln's features are the "
                         "CLS token after the final norm)")
    if getattr(model, "attn_pool", None) is not None:
        raise ValueError("attention pooling (attn_pool): only 'token' pooling is supported")
    if int(getattr(model, "num_reg_tokens", 0) or 0) > 0 or getattr(model, "reg_token", None) is not None:
        raise ValueError(f"{getattr(model, 'num_reg_tokens', '?')} register tokens (reg_tokens > 0) are not "
                         "supported")
    if getattr(model, "no_embed_class", False):
        raise ValueError("no_embed_class=True (position embedding without the class token) is not supported")
    if int(getattr(model, "num_prefix_tokens", 1)) != 1:
        raise ValueError(f"num_prefix_tokens={model.num_prefix_tokens}: only a single class token is supported")
    if getattr(model, "dynamic_img_size", False) or getattr(model.patch_embed, "dynamic_img_pad", False):
        raise ValueError("dynamic_img_size=True is not supported: the position embedding would be resampled "
                         "per input size and the cost model assumes one fixed token count")
    fc_norm = getattr(model, "fc_norm", None)
    if fc_norm is not None and not isinstance(fc_norm, nn.Identity):
        raise ValueError(f"fc_norm is {type(fc_norm).__name__}, not Identity: features would not be the CLS "
                         "token after the final norm")
    norm_pre = getattr(model, "norm_pre", None)
    if norm_pre is not None and not isinstance(norm_pre, nn.Identity):
        raise ValueError(f"norm_pre is {type(norm_pre).__name__} (pre_norm=True): a norm before block 1 is "
                         "not supported (the cost model has no term for it)")
    for name in ("pos_drop", "patch_drop"):
        module = getattr(model, name, None)
        if not _is_identity_in_eval(module):
            raise ValueError(f"{name} is {type(module).__name__}, which is not identity in eval mode")
    if len(model.blocks) == 0:
        raise ValueError("the model has no blocks")
    cfg = _config_of(model)
    expected = (1, cfg.num_tokens, cfg.embed_dim)
    if tuple(model.pos_embed.shape) != expected:
        raise ValueError(f"pos_embed of shape {tuple(model.pos_embed.shape)}, expected {expected} (class token "
                         f"+ {cfg.num_patches} patches at {cfg.img_size} px)")
    if tuple(model.cls_token.shape) != (1, 1, cfg.embed_dim):
        raise ValueError(f"cls_token of shape {tuple(model.cls_token.shape)}, expected (1, 1, {cfg.embed_dim})")


def apply_early_exit(model: nn.Module) -> nn.Module:
    """Patch a timm ``VisionTransformer`` in place (and return it) with avln's early-exit and probe API.

    Same weights, same parameters, same ``state_dict``; afterwards ``forward_features`` returns the CLS
    feature (N, D) and timm's token output moves to ``forward_tokens``. Patching twice is a no-op.
    Raises ValueError for variants it cannot reproduce exactly (see the module docstring).
    """
    if isinstance(model, TimmEarlyExit):
        return model
    if not isinstance(model, nn.Module):
        raise ValueError(f"expected a torch.nn.Module (a timm VisionTransformer), got {type(model).__name__}")
    check_supported(model)
    model.__class__ = _patched_class(type(model))
    return model
