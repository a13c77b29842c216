"""Token merging on a ViT in place: ``apply_tome(model, r)``, for our :class:`avln.models.vit.VisionTransformer`
and for a stock timm ``VisionTransformer`` (patched for early exit first, as :func:`apply_early_exit` does).

As :mod:`avln.models.timm_patch`, the instance's class is swapped for a subclass that adds
:class:`ToMeMixin`, which overrides the state hooks of :class:`avln.models.vit.EarlyExitMixin`: the state
between blocks becomes (tokens, sizes), each block runs attention with proportional attention (log size
added to the logits), merges ``r`` tokens by bipartite soft matching on the attention keys
(:mod:`avln.mechanisms.tome`) and runs its MLP on the merged tokens. The weights are untouched; the same
block function runs our blocks and timm's (it reads ``norm1``, ``attn.qkv``, ``attn.q_norm/k_norm``,
``attn.norm``, ``attn.proj``, ``ls1/ls2``, ``norm2``, ``mlp``), so both give the same features on the same
weights (tested).

**Exit check.** MuE compares a view's whole hidden state before and after a block; with merging the two
states have different token counts and the tokens no longer correspond. The CLS token is never merged,
so it is the one token that is well defined in every layer; it is also the feature the agent reads. So a
merging model's exit similarity is the cosine of the CLS token after and before the block (and its check
costs 3 D MACs, not 3 T D). Its distribution is not the flattened state's: the rank thresholds were
calibrated on the latter, so ``thresholds+tome`` exits differently from ``thresholds`` at the same A.

``r = 0`` is an exact no-op: every hook falls through to the plain ViT's, bit for bit (tested).
:func:`with_tome` gives a merging *view* of a model that shares its weights and leaves the model itself
alone (the harness runs base and tome methods on one model). The ``vit1`` cache probe (first-layer
states handed back to the exit loop) is not supported with merging.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..compute import ViTCost
from ..mechanisms.tome import ToMeConfig, bipartite_soft_matching, merge_tokens
from .vit import EarlyExitMixin


class TokenState(NamedTuple):
    """What flows between merging blocks: tokens (N, T, D) and how many input patches each stands for
    (N, T, 1; float, so that log(size) and weighted averages need no casts)."""

    x: Tensor
    size: Tensor


def _identity(module: nn.Module | None) -> nn.Module:
    return nn.Identity() if module is None else module


def check_block(blk: nn.Module) -> None:
    """ValueError unless ``blk`` is a pre-norm ViT block this module can run with merging."""
    for name in ("norm1", "attn", "norm2", "mlp"):
        if not hasattr(blk, name):
            raise ValueError(f"{type(blk).__name__} has no {name}: not a pre-norm ViT block (norm1/attn/norm2/mlp)")
    attn = blk.attn
    if not isinstance(getattr(attn, "qkv", None), nn.Linear) or not hasattr(attn, "proj"):
        raise ValueError(f"{type(attn).__name__} has no fused qkv Linear and proj: token merging reads the keys "
                         "from a fused qkv projection")
    if getattr(attn, "gate", None) is not None:
        raise ValueError("gated attention (attn.gate) is not supported by token merging")


def merging_block(blk: nn.Module, state: TokenState, r: int) -> TokenState:
    """One block with proportional attention and a merge between attention and MLP (ToMe's placement: the
    attention's keys are the similarity metric, and the MLP, two thirds of a block's MACs, runs on the
    merged tokens)."""
    x, size = state
    attn = blk.attn
    y = blk.norm1(x)
    b, n, c = y.shape
    heads = int(attn.num_heads)
    head_dim = int(getattr(attn, "head_dim", attn.qkv.out_features // (3 * heads)))
    q, k, v = attn.qkv(y).reshape(b, n, 3, heads, head_dim).permute(2, 0, 3, 1, 4).unbind(0)
    q, k = _identity(getattr(attn, "q_norm", None))(q), _identity(getattr(attn, "k_norm", None))(k)
    bias = size.log().to(q.dtype).transpose(1, 2).unsqueeze(1)  # (N, 1, 1, T): log size of each key
    if getattr(attn, "fused_attn", True):
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    else:  # explicit matmuls (what flop counters and hooks can see)
        o = ((q * (head_dim ** -0.5)) @ k.transpose(-2, -1) + bias).softmax(dim=-1) @ v
    o = o.transpose(1, 2).reshape(b, n, heads * head_dim)
    o = _identity(getattr(attn, "proj_drop", None))(attn.proj(_identity(getattr(attn, "norm", None))(o)))
    x = x + _identity(getattr(blk, "drop_path1", None))(_identity(getattr(blk, "ls1", None))(o))
    if r > 0:
        x, size = merge_tokens(x, size, bipartite_soft_matching(k.mean(dim=1), r))
    m = blk.mlp(blk.norm2(x))
    x = x + _identity(getattr(blk, "drop_path2", None))(_identity(getattr(blk, "ls2", None))(m))
    return TokenState(x, size)


class ToMeMixin:
    """The state hooks of :class:`EarlyExitMixin` with token merging (``tome_r`` tokens per block)."""

    tome_r: int = 0

    def _begin(self, h: Tensor):
        if self.tome_r <= 0:
            return super()._begin(h)
        return TokenState(h, h.new_ones(h.shape[0], h.shape[1], 1, dtype=torch.float32))

    def _step(self, blk: nn.Module, state):
        if self.tome_r <= 0:
            return super()._step(blk, state)
        return merging_block(blk, state, self.tome_r)

    def _tokens(self, state) -> Tensor:
        return state.x if isinstance(state, TokenState) else super()._tokens(state)

    def _rows(self, state, index: Tensor):
        if isinstance(state, TokenState):
            return TokenState(state.x[index], state.size[index])
        return super()._rows(state, index)

    def _exit_vectors(self, state) -> Tensor:
        if not isinstance(state, TokenState):
            return super()._exit_vectors(state)
        # the CLS token: the one token present, unmerged, in consecutive layers (module docstring)
        return state.x[:, 0]

    def _pooled(self, state) -> Tensor:
        if not isinstance(state, TokenState):
            return super()._pooled(state)
        return (state.x.float() * state.size).sum(1) / state.size.sum(1)

    def first_layer_states(self, x: Tensor):
        if self.tome_r > 0:
            raise ValueError("the vit1 cache probe is not supported with token merging (block 1 already merges "
                             "tokens); use the cache's own image metric")
        return super().first_layer_states(x)

    def forward_tokens(self, x: Tensor, *args: Any, **kwargs: Any) -> Tensor:
        """Every token left after the last block, after the final norm (N, T', D); what a timm model's
        ``forward_head`` pools (its logits then come from the merged net too)."""
        if self.tome_r <= 0 and hasattr(super(), "forward_tokens"):
            return super().forward_tokens(x, *args, **kwargs)
        h = self._begin(self.embed(x))
        for blk in self.blocks:
            h = self._step(blk, h)
        return self.norm(self._tokens(h))

    def cost_model(self) -> ViTCost:
        """MACs with the shrinking token count of ``tome_r`` (:func:`avln.mechanisms.tome.token_schedule`)."""
        return ViTCost.from_config(self.cfg, tome_r=self.tome_r)


_PATCHED: dict[type, type] = {}


def _tome_class(cls: type) -> type:
    if cls not in _PATCHED:
        _PATCHED[cls] = type(f"ToMe{cls.__name__}", (ToMeMixin, cls), {"__module__": __name__})
    return _PATCHED[cls]


def apply_tome(model: nn.Module, r: int = ToMeConfig().r) -> nn.Module:
    """Give ``model`` (our ViT, or a timm ViT: then patched for early exit first) token merging with ``r``
    tokens per block, in place, and return it. Patching again only changes r; r = 0 leaves it the plain ViT.
    ValueError for models it cannot run (blocks that are not pre-norm norm1/attn(qkv)/norm2/mlp)."""
    r = ToMeConfig(r).r
    if not isinstance(model, ToMeMixin):
        if not isinstance(model, EarlyExitMixin):
            from .timm_patch import apply_early_exit

            apply_early_exit(model)
        for blk in model.blocks:
            check_block(blk)
        model.__class__ = _tome_class(type(model))
    model.tome_r = int(r)
    return model


def with_tome(model: nn.Module, r: int) -> nn.Module:
    """A merging view of ``model``: a shallow copy sharing its modules and parameters (no weight copy), patched
    with :func:`apply_tome`; ``model`` itself is unchanged. ``r = 0``: ``model`` itself."""
    if ToMeConfig(r).r == 0 and not isinstance(model, ToMeMixin):
        return model
    return apply_tome(copy.copy(model), r)  # the copy's class is swapped, never the model's


def is_merging(model: Any) -> bool:
    return isinstance(model, ToMeMixin) and model.tome_r > 0


__all__ = ["ToMeMixin", "TokenState", "apply_tome", "with_tome", "is_merging", "merging_block", "check_block"]
