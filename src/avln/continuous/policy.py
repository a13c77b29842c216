"""A small recurrent cross-modal policy in the VLN-CE-BERT mould: choose a subgoal or STOP.

One transformer encoder reads, jointly, the instruction tokens, a recurrent state token and one token per
candidate (the CNN feature of the view that holds the subgoal plus its relative heading and distance) and
a STOP token. Candidate scores come from their output tokens; the state token's output is the next
decision's state, so history is carried the way Recurrent VLN-BERT carries it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

GEO_DIM = 5  # sin, cos of relative heading, distance / 4.8, decision step / 25, 1


@dataclass(frozen=True)
class PolicyConfig:
    vocab_size: int
    visual_dim: int = 128
    dim: int = 64
    heads: int = 4
    layers: int = 2
    max_text: int = 80
    dropout: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)


def geometry_features(rel_heading: Tensor, distance: Tensor, step: int, max_range: float = 4.8, max_steps: int = 25) -> Tensor:
    """(..., GEO_DIM) geometry of candidates."""
    return torch.stack([torch.sin(rel_heading), torch.cos(rel_heading), distance / max_range,
                        torch.full_like(distance, step / max_steps), torch.ones_like(distance)], -1)


class CrossModalPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.word = nn.Embedding(cfg.vocab_size, d, padding_idx=0)
        self.pos = nn.Embedding(cfg.max_text, d)
        self.kind = nn.Embedding(3, d)  # 0 text, 1 state, 2 candidate / stop
        self.visual = nn.Sequential(nn.LayerNorm(cfg.visual_dim), nn.Linear(cfg.visual_dim, d))
        self.geo = nn.Linear(GEO_DIM, d)
        self.stop = nn.Parameter(torch.zeros(d))
        self.state0 = nn.Parameter(torch.zeros(d))
        self.step_emb = nn.Embedding(32, d)
        layer = nn.TransformerEncoderLayer(d, cfg.heads, 2 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.score = nn.Linear(d, 1)
        self.state_out = nn.Linear(d, d)
        nn.init.normal_(self.stop, std=0.02)
        nn.init.normal_(self.state0, std=0.02)

    def initial_state(self, batch: int) -> Tensor:
        return self.state0.expand(batch, -1)

    def forward(self, text: Tensor, state: Tensor, vis: Tensor, geo: Tensor, cand_mask: Tensor, step: int) -> tuple[Tensor, Tensor]:
        """text (B, L) ids (0 = pad); state (B, D); vis (B, K, V); geo (B, K, GEO_DIM); cand_mask (B, K) True
        for real candidates. Returns logits (B, K + 1) -- index 0 is STOP -- and the next state (B, D)."""
        b, length = text.shape
        t = self.word(text) + self.pos(torch.arange(length, device=text.device))[None] + self.kind.weight[0]
        s = (state + self.step_emb.weight[min(step, 31)] + self.kind.weight[1])[:, None]
        c = self.visual(vis) + self.geo(geo) + self.kind.weight[2]
        stop = (self.stop + self.kind.weight[2]).expand(b, 1, -1)
        x = torch.cat([t, s, stop, c], 1)
        pad = torch.cat([text == 0, torch.zeros(b, 2, dtype=torch.bool, device=text.device), ~cand_mask], 1)
        h = self.norm(self.encoder(x, src_key_padding_mask=pad))
        logits = self.score(h[:, length + 1 :]).squeeze(-1)
        logits = logits.masked_fill(torch.cat([torch.zeros(b, 1, dtype=torch.bool, device=text.device), ~cand_mask], 1), -math.inf)
        return logits, torch.tanh(self.state_out(h[:, length]))
