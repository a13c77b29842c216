"""Token merging inside the ViT (ToMe-style bipartite soft matching), written from the description in
Bolya et al., "Token Merging: Your ViT But Faster" (ICLR 2023).

k-extension and the exits save whole views; merging saves inside the views that must be encoded. In every
block, after attention, the ``r`` most redundant patch tokens are folded into others, so later blocks run
on fewer tokens. One step, on the (N, T, C) similarity metric of a block (here the attention keys,
averaged over heads: they already summarise what each token contributes to attention):

1. the patch tokens alternate into two sets: A = positions 1, 3, 5, ..., B = positions 2, 4, 6, ...; the
   CLS token (position 0) is in neither, so it is never merged (avln's feature *is* the CLS token);
2. every A token finds its most similar B token (cosine similarity);
3. the ``r`` A tokens with the most similar best match are merged into it: the B token becomes the
   size-weighted average of itself and the A tokens merged into it, and its size (how many input patches
   it stands for) is the sum of theirs. Other A tokens stay as they are.

Sizes then weight attention (proportional attention): log(size) is added to the attention logits of each
key, so a token that stands for s patches is attended to as s copies would be. Matching within one step
never chains (B tokens do not merge among themselves), so one step is a single matrix product and a
scatter: cheap next to the block it shortens.

This module is tensor-level only (no models): :func:`merges_at`, :func:`token_schedule`,
:func:`bipartite_soft_matching` and :func:`merge_tokens`. The ViT patch is
:mod:`avln.models.tome_patch`; compute with the shrinking token count is :mod:`avln.compute`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import DataError


@dataclass(frozen=True)
class ToMeConfig:
    """``r``: tokens merged per block (0: off). The reference ViT-Tiny/112 has 50 tokens (CLS + 7 x 7
    patches); r = 4 there merges 4/49 of the patches per block, the same fraction as ToMe's usual r = 16
    on ViT-B/16's 196 patches, and leaves 6 tokens entering the last block (:func:`token_schedule`)."""

    r: int = 4

    def __post_init__(self) -> None:
        if int(self.r) != self.r or self.r < 0:
            raise DataError(f"ToMe r must be an integer >= 0, got {self.r!r}")


def set_sizes(tokens: int) -> tuple[int, int]:
    """(|A|, |B|) of a sequence of ``tokens`` tokens (CLS first, in neither set)."""
    patches = max(tokens - 1, 0)
    return (patches + 1) // 2, patches // 2


def merges_at(tokens: int, r: int) -> int:
    """How many tokens one step merges in a sequence of ``tokens`` (at most |A|, none without a B set)."""
    a, b = set_sizes(tokens)
    return 0 if b == 0 else min(int(r), a)


def token_schedule(tokens: int, depth: int, r: int) -> tuple[int, ...]:
    """Tokens entering each of ``depth`` blocks, then the tokens leaving the last one (``depth + 1`` values).
    Every image of a batch has the same schedule: merging depends on the token count only, never on
    content, which keeps budgeted batches rectangular and compute analytic."""
    out = [int(tokens)]
    for _ in range(depth):
        out.append(out[-1] - merges_at(out[-1], r))
    return tuple(out)


@dataclass(frozen=True)
class MergePlan:
    """Which tokens one step merges, per image: indices into A (``merged``, ``kept``: kept ones in their
    original order) and, for each merged A token, the index into B it joins (``dest``). ``scores``: each A
    token's best cosine similarity (N, |A|)."""

    merged: Tensor  # (N, r) int64
    kept: Tensor  # (N, |A| - r) int64
    dest: Tensor  # (N, r) int64
    scores: Tensor  # (N, |A|)

    @property
    def r(self) -> int:
        return int(self.merged.shape[1])


def bipartite_soft_matching(metric: Tensor, r: int) -> MergePlan:
    """The merge plan of one step for ``metric`` (N, T, C): token 0 is CLS, A = tokens 1, 3, ..., B = tokens
    2, 4, .... Ties are broken towards the lower index (first B token among equally similar ones; A tokens
    of equal score keep their order), so the plan is deterministic."""
    if metric.ndim != 3:
        raise ValueError(f"expected a (N, T, C) metric, got shape {tuple(metric.shape)}")
    r = merges_at(metric.shape[1], r)
    m = metric.float()
    m = m / m.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a, b = m[:, 1::2], m[:, 2::2]
    n, na = a.shape[0], a.shape[1]
    if r == 0:
        empty = torch.zeros(n, 0, dtype=torch.int64)
        return MergePlan(empty, torch.arange(na).expand(n, na).clone(), empty, torch.zeros(n, na))
    scores, dest = (a @ b.transpose(1, 2)).max(dim=-1)
    order = torch.argsort(scores, dim=-1, descending=True, stable=True)
    merged = order[:, :r]
    kept = order[:, r:].sort(dim=-1).values
    return MergePlan(merged, kept, dest.gather(1, merged), scores)


def merge_tokens(x: Tensor, size: Tensor, plan: MergePlan) -> tuple[Tensor, Tensor]:
    """Apply a plan to tokens ``x`` (N, T, D) of sizes ``size`` (N, T, 1): returns the merged tokens
    [CLS, kept A tokens, B tokens] and their sizes. Merged B tokens are size-weighted averages, so the
    size-weighted sum of the tokens (their "mass") and the total size are preserved exactly up to rounding."""
    if plan.r == 0:
        return x, size
    d = x.shape[-1]
    s_a, s_b = size[:, 1::2], size[:, 2::2]
    pick, into, keep = plan.merged.unsqueeze(-1), plan.dest.unsqueeze(-1), plan.kept.unsqueeze(-1)
    # only B tokens that received a merge change; CLS and kept A tokens are copied bit for bit. The merged A
    # tokens are picked before they are weighted (r rows, not |A|)
    s_pick = s_a.gather(1, pick)
    mass_a = x[:, 1::2].gather(1, pick.expand(-1, -1, d)).float() * s_pick
    mass_b = (x[:, 2::2].float() * s_b).scatter_add_(1, into.expand(-1, -1, d), mass_a)
    s_b = s_b.scatter_add(1, into, s_pick)
    kept_a = x[:, 1::2].gather(1, keep.expand(-1, -1, d))
    new_x = torch.cat([x[:, :1], kept_a, (mass_b / s_b).to(x.dtype)], dim=1)
    return new_x, torch.cat([size[:, :1], s_a.gather(1, keep), s_b], dim=1)
