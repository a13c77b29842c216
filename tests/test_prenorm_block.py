"""Both policies' layers are one pre-norm block (avln.agent.blocks.PreNormBlock). The layer classes it replaced
(the reference agent's CrossModalLayer, the DUET-like policy's GraphLayer) are kept here verbatim as the
reference: the shipped reference.pt and duet.pt load into the block's state dict as saved and give bit-equal
logits on a fixed decision, and a fresh policy draws the same initial weights (so a training run from a seed
is unchanged)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from avln.agent import model as agent_model
from avln.agent.blocks import Attention, FeedForward, PreNormBlock
from avln.agent.model import AgentConfig, NavAgent, collate_steps, make_step_input
from avln.duet import model as duet_model
from avln.duet.map import CURRENT, FRONTIER, VISITED
from avln.duet.model import DuetConfig, DuetPolicy, DuetStep, collate
from avln.geometry import Candidate


# ------------------------------------------------------------------ the layers as they were (reference copies)
class OldCrossModalLayer(nn.Module):
    def __init__(self, cfg: AgentConfig):
        super().__init__()
        h = cfg.hidden
        self.norm_self = nn.LayerNorm(h)
        self.self_attn = Attention(h, cfg.heads)
        self.norm_cross = nn.LayerNorm(h)
        self.norm_memory = nn.LayerNorm(h)
        self.cross_attn = Attention(h, cfg.heads)
        self.norm_ff = nn.LayerNorm(h)
        self.ff = FeedForward(h, int(h * cfg.mlp_ratio), cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def memory(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        return self.cross_attn.keys_values(self.norm_memory(tokens))

    def forward(self, x: Tensor, pad: Tensor, mem_k: Tensor, mem_v: Tensor, mem_pad: Tensor) -> Tensor:
        q = self.norm_self(x)
        k, v = self.self_attn.keys_values(q)
        x = x + self.drop(self.self_attn(q, k, v, pad))
        x = x + self.drop(self.cross_attn(self.norm_cross(x), mem_k, mem_v, mem_pad))
        return x + self.drop(self.ff(self.norm_ff(x)))


class OldGraphLayer(OldCrossModalLayer):
    def forward(self, x: Tensor, bias: Tensor, lang_k: Tensor, lang_v: Tensor, lang_pad: Tensor) -> Tensor:
        q = self.norm_self(x)
        k, v = self.self_attn.keys_values(q)
        x = x + self.drop(self.self_attn(q, k, v, bias=bias))
        x = x + self.drop(self.cross_attn(self.norm_cross(x), lang_k, lang_v, lang_pad))
        return x + self.drop(self.ff(self.norm_ff(x)))


class _OldCall(nn.Module):
    """An old layer behind the block's call signature (so the policies' forward can run it)."""

    def __init__(self, old: OldCrossModalLayer):
        super().__init__()
        self.old = old

    def memory(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        return self.old.memory(tokens)

    def forward(self, x, mem_k, mem_v, mem_pad, key_pad=None, bias=None):
        return self.old(x, key_pad if bias is None else bias, mem_k, mem_v, mem_pad)


def _swap_in_old(layers: nn.ModuleList, old_cls, cfg) -> None:
    for i, block in enumerate(layers):
        old = old_cls(cfg)
        old.load_state_dict(block.state_dict())  # strict: the block's keys are the old layer's
        layers[i] = _OldCall(old.eval())


# ------------------------------------------------------------------ fixed decisions
def _reference_logits(agent: NavAgent) -> Tensor:
    rng = np.random.default_rng(0)
    d = agent.cfg.img_dim
    pano = rng.standard_normal((36, d)).astype(np.float32)
    pano[[3, 17]] = 0.0  # missing views
    cands = [Candidate(f"v{i}", vi, 0.4 * i, 0.0, 0.1, 0.0, 2.0) for i, vi in enumerate((2, 14, 20))]
    step = make_step_input(pano, cands, 0.3, 0.0, rng.standard_normal((2, d)), rng.standard_normal((2, 4)),
                           visited={"v1"})
    ids, pad = agent.encode_ids([agent.tokenizer.encode("walk past the table and wait by the door", 80)])
    with torch.no_grad():
        return agent(agent.encode_language(ids, pad), pad, collate_steps([step], [0]))


def _duet_logits(policy: DuetPolicy) -> Tensor:
    rng = np.random.default_rng(1)
    d, g = policy.cfg.img_dim, 5
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    pano = f(36, d)
    pano[5] = 0.0
    nav = np.zeros(36, bool)
    nav[[1, 9, 30]] = True
    dist = np.abs(f(g, g))
    dist = dist + dist.T
    np.fill_diagonal(dist, 0.0)
    step = DuetStep(pano, f(36, 4), nav, pano[[1, 9, 30]], f(3, 4), np.array([False, False, True]),
                    np.array([2, 3, 0]), f(g, d), f(g, 4), np.abs(f(g, 2)),
                    np.array([VISITED, CURRENT, FRONTIER, FRONTIER, FRONTIER]), np.array([1, 2, 0, 0, 0]), dist)
    ids, pad = policy.encode_ids([policy.tokenizer.encode("go up the stairs and stop at the plant", 80)])
    with torch.no_grad():
        out = policy(policy.encode_language(ids, pad), pad, collate([step], [0]))
    return torch.cat([out.fused.flatten(), out.global_.flatten(), out.local.flatten(), out.gate.flatten()])


# ------------------------------------------------------------------ the shipped checkpoints
@pytest.mark.parametrize("which", ["reference", "duet"])
def test_shipped_checkpoints_give_the_old_layers_logits_bit_for_bit(which):
    if which == "reference":
        from avln.agent.checkpoint import load_reference

        policy, logits = load_reference().agent, _reference_logits
        stacks = [(policy.layers, OldCrossModalLayer, policy.cfg)]
    else:
        from avln.duet.agent import load_duet

        policy, logits = load_duet().agent, _duet_logits
        stacks = [(policy.local_layers, OldCrossModalLayer, policy.cfg.layer_config()),
                  (policy.global_layers, OldGraphLayer, policy.cfg.layer_config())]
    keys = list(policy.state_dict())
    new = logits(policy)
    for layers, old_cls, cfg in stacks:
        _swap_in_old(layers, old_cls, cfg)
    old = logits(policy)
    assert [k.replace(".old.", ".") for k in policy.state_dict()] == keys  # the same names, in order
    assert torch.isfinite(new).any() and torch.equal(new, old)


# ------------------------------------------------------------------ fresh policies draw the same weights
def _old_agent(cfg: AgentConfig, monkeypatch) -> NavAgent:
    monkeypatch.setattr(agent_model, "PreNormBlock", lambda *_: OldCrossModalLayer(cfg))
    try:
        return NavAgent(cfg)
    finally:
        monkeypatch.undo()


def _old_duet(cfg: DuetConfig, monkeypatch) -> DuetPolicy:
    made = []

    def old_layer(*_):  # the local layers come first, then the global ones
        made.append(None)
        return (OldCrossModalLayer if len(made) <= cfg.local_layers else OldGraphLayer)(cfg.layer_config())

    monkeypatch.setattr(duet_model, "PreNormBlock", old_layer)
    try:
        return DuetPolicy(cfg)
    finally:
        monkeypatch.undo()


def test_fresh_policies_initialise_as_with_the_old_layers(monkeypatch):
    for build_old, build_new, cfg in (
            (_old_agent, NavAgent, AgentConfig(vocab_size=20, img_dim=12, hidden=16, heads=2, lang_layers=1,
                                               xmodal_layers=2)),
            (_old_duet, DuetPolicy, DuetConfig(vocab_size=20, img_dim=12, hidden=16, heads=2, lang_layers=1,
                                               local_layers=2, global_layers=1))):
        torch.manual_seed(3)
        old = build_old(cfg, monkeypatch).state_dict()
        torch.manual_seed(3)
        new = build_new(cfg).state_dict()
        assert list(old) == list(new) and all(torch.equal(old[k], new[k]) for k in new)
