"""Analytic compute of the visual encoder, per view, as a function of how many blocks it ran.

Two conventions, never mixed:

* ``paper``: what thop counts and the paper reports as GMACs: multiply-accumulates of conv and linear layers
  plus 2 per element for affine LayerNorms; attention's two matrix products (q k^T, attn v) are functional
  calls thop does not see. ViT-B/16 at 224 px: 16.86 GMACs.
* ``full``: ``paper`` plus the attention matrix products: 17.57 GMACs for ViT-B/16. (True FLOPs, as
  ``torch.utils.flop_counter`` counts them, are 2 x (full - LayerNorm) MACs: 35.13 GFLOPs.)

Adaptive overheads (the MuE similarity check, SimHash keys, cache comparisons) are added by the encoder
in both conventions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Convention = Literal["paper", "full"]
CONVENTIONS: tuple[Convention, ...] = ("paper", "full")


@dataclass(frozen=True)
class ViTCost:
    """MACs of the pieces of a ViT forward pass (one image)."""

    patch_embed: int
    block_linear: int  # qkv + proj + fc1 + fc2
    block_norm: int  # norm1 + norm2 (thop: 2 per element)
    block_attention: int  # q k^T and attn v
    final_norm: int  # thop counts the final norm over all tokens, as timm applies it
    head: int
    depth: int
    tokens: int
    dim: int

    @classmethod
    def from_config(cls, cfg) -> "ViTCost":
        t, d, hidden = cfg.num_tokens, cfg.embed_dim, int(cfg.embed_dim * cfg.mlp_ratio)
        patch = cfg.num_patches * d * cfg.in_chans * cfg.patch_size**2
        linear = t * d * 3 * d + t * d * d + 2 * t * d * hidden
        return cls(
            patch_embed=patch, block_linear=linear, block_norm=2 * 2 * t * d, block_attention=2 * t * t * d,
            final_norm=2 * t * d, head=d * cfg.num_classes, depth=cfg.depth, tokens=t, dim=d,
        )

    def block(self, convention: Convention) -> int:
        _check(convention)
        return self.block_linear + self.block_norm + (self.block_attention if convention == "full" else 0)

    def view_macs(self, layers: int, convention: Convention = "paper", with_head: bool = False) -> int:
        """MACs of one view that ran ``layers`` blocks (0 = not encoded at all)."""
        if layers <= 0:
            return 0
        if layers > self.depth:
            raise ValueError(f"{layers} layers > depth {self.depth}")
        return self.patch_embed + layers * self.block(convention) + self.final_norm + (self.head if with_head else 0)

    def full_view_macs(self, convention: Convention = "paper", with_head: bool = False) -> int:
        return self.view_macs(self.depth, convention, with_head)

    def first_layer_macs(self) -> int:
        """Patch embedding plus one block with attention: what a ``vit1`` LSH probe costs per view."""
        return self.patch_embed + self.block("full")

    def exit_check_macs(self) -> int:
        """One MuE cosine similarity over the flattened hidden state (dot product and two norms)."""
        return 3 * self.tokens * self.dim

    def flop_counter_flops(self, layers: int) -> int:
        """What ``torch.utils.flop_counter`` reports for ``layers`` blocks (no norms; 2 FLOPs per MAC)."""
        if layers <= 0:
            return 0
        return 2 * (self.patch_embed + layers * (self.block_linear + self.block_attention))


def _check(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown compute convention {convention!r}; use one of {CONVENTIONS}")


def cost_model(backbone) -> ViTCost:
    """Cost model of a backbone: ours for ViTs; other backbones provide ``cost_model()`` themselves."""
    if hasattr(backbone, "cost_model"):
        return backbone.cost_model()
    return ViTCost.from_config(backbone.cfg)


def gmacs(macs: float) -> float:
    return macs / 1e9
