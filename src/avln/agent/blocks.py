"""The transformer pieces both policies are built from: attention, feed-forward, one pre-norm block, and the
instruction encoder they share (:class:`InstructionPolicy`).

The reference agent's cross-modal layers and the DUET-like policy's local and global branches are the same
block: self-attention over a few query tokens (masked by key padding, or biased per head by DUET's map
distances), cross-attention to memory tokens (language, and panorama views for the local branches), then a
feed-forward. The block keeps the attribute names both agents' layers had, so every shipped checkpoint's
state dict loads into it as it was saved.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..text import PAD_ID


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))


class Attention(nn.Module):
    """Multi-head attention whose keys/values can be projected separately (and cached / gathered)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, S, C) -> keys and values (N, heads, S, C / heads)."""
        n, s, c = x.shape
        kv = self.kv(x).reshape(n, s, 2, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    def forward(self, x: Tensor, k: Tensor, v: Tensor, key_pad: Tensor | None = None,
                bias: Tensor | None = None) -> Tensor:
        """Queries ``x`` (N, Q, C) over keys/values (N, heads, S, c); ``key_pad`` (N, S) True = ignore, or
        ``bias`` (N, heads, Q, S): an additive float mask (-inf on keys to ignore), e.g. DUET's distances."""
        n, q_len, c = x.shape
        q = self.q(x).reshape(n, q_len, self.heads, c // self.heads).transpose(1, 2)
        if (key_pad is None) == (bias is None):
            raise ValueError("Attention needs exactly one of key_pad and bias")
        mask = bias if bias is not None else ~key_pad[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(n, q_len, c))


class PreNormBlock(nn.Module):
    """Pre-norm block over a few query tokens: self-attention, cross-attention to memory tokens, feed-forward.

    Only the query tokens (the reference agent's history, candidates and STOP; DUET's candidates or map
    nodes and its STOP tokens) are updated; memory tokens are only read, through keys/values that
    :meth:`memory` projects once (language once per episode, the panorama once per step), so a step costs
    a small fraction of a full single-stream transformer over all ~100 tokens (the agents train on 2 CPU
    cores).
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim)
        self.norm_memory = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, heads)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, int(dim * mlp_ratio), dropout)
        self.drop = nn.Dropout(dropout)

    def memory(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-attention keys/values of memory tokens (N, S, C) -> (N, heads, S, C / heads) each."""
        return self.cross_attn.keys_values(self.norm_memory(tokens))

    def forward(self, x: Tensor, mem_k: Tensor, mem_v: Tensor, mem_pad: Tensor, key_pad: Tensor | None = None,
                bias: Tensor | None = None) -> Tensor:
        """Queries ``x`` (N, T, C) over memory keys/values from :meth:`memory` (``mem_pad`` (N, S) True =
        padding). The self-attention takes exactly one of ``key_pad`` (N, T) bool, True = padding, or
        ``bias`` (N, heads, T, T) float, -inf on padded keys."""
        q = self.norm_self(x)
        k, v = self.self_attn.keys_values(q)
        x = x + self.drop(self.self_attn(q, k, v, key_pad, bias))
        x = x + self.drop(self.cross_attn(self.norm_cross(x), mem_k, mem_v, mem_pad))
        return x + self.drop(self.ff(self.norm_ff(x)))


class InstructionPolicy(nn.Module):
    """Base of both policies: the instruction encoder (word + position embeddings, a pre-norm transformer
    encoder; encoded once per episode) and the env-dropout mask. :meth:`_init_language` puts its modules on
    the policy itself (``word_embed``, ``lang_encoder``, ...), so the policies' state-dict keys, and the order
    their weights are drawn in, are the ones they always had. A subclass defines ``cfg`` and ``embed_drop``."""

    def _init_language(self, cfg) -> None:
        h = cfg.hidden
        self.word_embed = nn.Embedding(cfg.vocab_size, h, padding_idx=PAD_ID)
        self.word_pos = nn.Embedding(cfg.max_instr_len, h)
        self.word_norm = nn.LayerNorm(h)
        layer = nn.TransformerEncoderLayer(h, cfg.heads, int(h * cfg.mlp_ratio), cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.lang_encoder = nn.TransformerEncoder(layer, cfg.lang_layers, enable_nested_tensor=False)
        self.lang_norm = nn.LayerNorm(h)

    def encode_ids(self, ids: Sequence[Sequence[int]]) -> tuple[Tensor, Tensor]:
        """Pad token id lists -> (ids (B, L) int64, padding mask (B, L) bool, True = pad)."""
        length = max(len(s) for s in ids)
        out = torch.full((len(ids), length), PAD_ID, dtype=torch.int64)
        for i, s in enumerate(ids):
            out[i, : len(s)] = torch.as_tensor(list(s), dtype=torch.int64)
        return out, out == PAD_ID

    def encode_language(self, ids: Tensor, pad: Tensor) -> Tensor:
        """(B, L) ids -> (B, L, H) contextual word states."""
        pos = torch.arange(ids.shape[1], device=ids.device)
        x = self.word_norm(self.word_embed(ids) + self.word_pos(pos))
        return self.lang_norm(self.lang_encoder(self.embed_drop(x), src_key_padding_mask=pad))

    def _env_mask(self, n: int, dim: int, device: torch.device) -> Tensor | None:
        """One feature-channel dropout mask (N, 1, ``dim``) per sample: training with ``env_dropout`` only."""
        p = self.cfg.feat_dropout
        if not (self.training and self.cfg.env_dropout and p > 0):
            return None
        return torch.bernoulli(torch.full((n, 1, dim), 1 - p, device=device)) / (1 - p)
