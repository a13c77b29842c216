"""A small DUET-like policy: dual-scale (global map + local panorama) cross-modal transformer with a
learned fusion gate (Chen et al., "Think Global, Act Local", CVPR 2022), at the reference agent's scale.

Per decision:

* **language**: the instruction, encoded once per episode (as the reference agent);
* **local (fine) branch**: one token per navigable candidate and a local STOP token self-attend and
  cross-attend to the language and the current panorama's 36 view tokens (the reference agent's
  cross-modal layers, :class:`avln.agent.blocks.PreNormBlock`, without its history); it scores STOP and
  each candidate;
* **global (coarse) branch**: one token per map node (visited, current, frontier: see
  :mod:`avln.duet.map`) and a global STOP token; node tokens carry the node's feature, its direction and
  distances from the agent, its kind and visit step. Self-attention is biased per head by a learned
  function of the pairwise shortest-path distance in the map (DUET's graph-aware attention); tokens
  cross-attend to the language (the same block). It scores STOP and every node; only frontier nodes are
  actions (visited ones too under ``DuetConfig.revisit``);
* **dynamic fusion**: a gate ``g = sigmoid(W [global STOP; local STOP])`` mixes the two: STOP gets
  ``g * global + (1 - g) * local``, a frontier node that is a candidate gets its local score, any other
  frontier gets the local scores of the candidates that lead back to visited nodes, summed (DUET's
  "backtrack" score), exactly as DUET fuses its branches. Visited nodes are masked, unless
  ``DuetConfig.revisit``: then a visited candidate gets its own local score and any other visited node the
  backtrack score, as a frontier that is no candidate does (the current node stays masked).

View features that are all zeros are *missing* (views the adaptive encoder did not compute): they get the
reference agent's learned "missing" embedding, through the very :class:`avln.agent.model.ViewEmbedding`
the reference agent uses, and the map leaves them out of node features.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import partial
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..agent.blocks import InstructionPolicy, PreNormBlock
from ..agent.model import ANGLE_DIM, AgentConfig, ViewEmbedding, candidate_angle, relative_angles
from ..geometry import NUM_VIEWS, Candidate
from ..text import Tokenizer
from .map import FRONTIER, VISITED, TopoMap

TYPE_VIEW, TYPE_CAND, TYPE_LOCAL_STOP, TYPE_GLOBAL_STOP = range(4)
NODE_TYPE_OFFSET = 4  # node kinds VISITED / CURRENT / FRONTIER follow the token types above
POS_DIM = 2  # (euclidean distance, map distance) / 10 m


@dataclass
class DuetConfig:
    vocab_size: int = 1000
    img_dim: int = 192
    hidden: int = 128
    heads: int = 4
    lang_layers: int = 2
    local_layers: int = 2
    global_layers: int = 2
    mlp_ratio: float = 2.0
    dropout: float = 0.1
    feat_dropout: float = 0.0  # see AgentConfig.feat_dropout
    env_dropout: bool = False
    max_instr_len: int = 80
    max_steps: int = 16  # visit-step embeddings (R2R's limit is 15)
    dist_scale: float = 5.0  # map distances enter the attention bias in units of this many metres
    #: visited nodes (not the current one) are actions too: a task that returns (R2R-Back) must walk back;
    #: off (DUET's rule, the shipped R2R policy) only frontier nodes are
    revisit: bool = False

    def to_dict(self) -> dict:
        return asdict(self)

    def layer_config(self) -> AgentConfig:
        """The reference agent's config for the module reused from it (the view embedding)."""
        return AgentConfig(vocab_size=self.vocab_size, img_dim=self.img_dim, hidden=self.hidden, heads=self.heads,
                           mlp_ratio=self.mlp_ratio, dropout=self.dropout, feat_dropout=self.feat_dropout,
                           env_dropout=self.env_dropout, max_instr_len=self.max_instr_len)


# ------------------------------------------------------------------ inputs


@dataclass
class DuetStep:
    """Unbatched numpy inputs of one decision: the current panorama and the map (see :func:`make_step`)."""

    pano: np.ndarray  # (36, D)
    pano_angle: np.ndarray  # (36, 4)
    pano_nav: np.ndarray  # (36,) bool
    cand: np.ndarray  # (C, D)
    cand_angle: np.ndarray  # (C, 4)
    cand_visited: np.ndarray  # (C,) bool: leads to a visited node
    cand_node: np.ndarray  # (C,) int: the candidate's node index in the map
    node_feat: np.ndarray  # (G, D)
    node_angle: np.ndarray  # (G, 4)
    node_pos: np.ndarray  # (G, 2)
    node_kind: np.ndarray  # (G,) VISITED / CURRENT / FRONTIER
    node_step: np.ndarray  # (G,) visit step + 1, 0 for frontier nodes
    node_dist: np.ndarray  # (G, G) map shortest-path distances (metres)
    node_ids: tuple[str, ...] = ()


def make_step(topo: TopoMap, pano: np.ndarray, candidates: Sequence[Candidate], heading: float,
              elevation: float = 0.0, max_steps: int = 16) -> DuetStep:
    """A decision's inputs after ``topo.observe`` was called with this panorama and these candidates."""
    pano = np.asarray(pano, np.float32)
    if pano.ndim != 2 or pano.shape[0] != NUM_VIEWS:
        raise ValueError(f"expected ({NUM_VIEWS}, D) panorama features, got {pano.shape}")
    d = pano.shape[1]
    nav = np.zeros(NUM_VIEWS, bool)
    for c in candidates:
        nav[c.view_index] = True
    ids = topo.ids
    ix = {v: i for i, v in enumerate(ids)}
    cand = pano[[c.view_index for c in candidates]] if candidates else np.zeros((0, d), np.float32)
    cang = (np.stack([candidate_angle(c, heading, elevation) for c in candidates]) if candidates
            else np.zeros((0, ANGLE_DIM), np.float32))
    nodes = topo.nodes
    angle, pos = topo.relative(heading, elevation)
    steps = np.array([0 if n.visit_step is None else min(n.visit_step + 1, max_steps - 1) for n in nodes.values()],
                     np.int64)
    dist = topo.distances()
    return DuetStep(pano, relative_angles(heading, elevation), nav, cand, cang,
                    np.array([nodes[c.viewpoint].visited for c in candidates], bool),
                    np.array([ix[c.viewpoint] for c in candidates], np.int64),
                    topo.features().astype(np.float32), angle, pos, topo.kinds(), steps,
                    np.where(np.isfinite(dist), dist, 1e3).astype(np.float32), tuple(ids))


@dataclass
class DuetBatch:
    """N decisions, padded: candidates to C, nodes to G. ``episode`` maps each to its language row."""

    episode: Tensor  # (N,)
    pano: Tensor  # (N, 36, D)
    pano_angle: Tensor  # (N, 36, 4)
    pano_nav: Tensor  # (N, 36)
    cand: Tensor  # (N, C, D)
    cand_angle: Tensor  # (N, C, 4)
    cand_mask: Tensor  # (N, C) real candidate
    cand_visited: Tensor  # (N, C)
    cand_node: Tensor  # (N, C) node index (0 for padding)
    node_feat: Tensor  # (N, G, D)
    node_angle: Tensor  # (N, G, 4)
    node_pos: Tensor  # (N, G, 2)
    node_kind: Tensor  # (N, G)
    node_step: Tensor  # (N, G)
    node_mask: Tensor  # (N, G) real node
    node_dist: Tensor  # (N, G, G)

    def to(self, device) -> "DuetBatch":
        return DuetBatch(*(getattr(self, f).to(device) for f in self.__dataclass_fields__))


def collate(steps: Sequence[DuetStep], episode: Sequence[int] | None = None) -> DuetBatch:
    n, d = len(steps), steps[0].pano.shape[1]
    c_max = max(1, max(len(s.cand) for s in steps))
    g_max = max(1, max(len(s.node_kind) for s in steps))
    cand = np.zeros((n, c_max, d), np.float32)
    cang = np.zeros((n, c_max, ANGLE_DIM), np.float32)
    cmask = np.zeros((n, c_max), bool)
    cvis = np.zeros((n, c_max), bool)
    cnode = np.zeros((n, c_max), np.int64)
    nfeat = np.zeros((n, g_max, d), np.float32)
    nang = np.zeros((n, g_max, ANGLE_DIM), np.float32)
    npos = np.zeros((n, g_max, POS_DIM), np.float32)
    nkind = np.full((n, g_max), VISITED, np.int64)
    nstep = np.zeros((n, g_max), np.int64)
    nmask = np.zeros((n, g_max), bool)
    ndist = np.zeros((n, g_max, g_max), np.float32)
    for i, s in enumerate(steps):
        k, g = len(s.cand), len(s.node_kind)
        cand[i, :k], cang[i, :k], cmask[i, :k], cvis[i, :k], cnode[i, :k] = (s.cand, s.cand_angle, True,
                                                                            s.cand_visited, s.cand_node)
        nfeat[i, :g], nang[i, :g], npos[i, :g], nkind[i, :g], nstep[i, :g], nmask[i, :g] = (
            s.node_feat, s.node_angle, s.node_pos, s.node_kind, s.node_step, True)
        ndist[i, :g, :g] = s.node_dist
    ep = torch.arange(n) if episode is None else torch.as_tensor(list(episode), dtype=torch.int64)
    t = torch.from_numpy
    return DuetBatch(ep, t(np.stack([s.pano for s in steps])), t(np.stack([s.pano_angle for s in steps])),
                     t(np.stack([s.pano_nav for s in steps])), t(cand), t(cang), t(cmask), t(cvis), t(cnode),
                     t(nfeat), t(nang), t(npos), t(nkind), t(nstep), t(nmask), t(ndist))


@dataclass
class DuetOutput:
    """Logits of one batch. ``fused`` / ``global_``: (N, 1 + G), column 0 = STOP, column 1 + j = node j
    (only the nodes that are actions finite: frontier nodes, and visited ones under ``revisit``); ``local``:
    (N, 1 + C), column 0 = STOP; ``gate``: (N,)."""

    fused: Tensor
    global_: Tensor
    local: Tensor
    gate: Tensor


# ------------------------------------------------------------------ checkpoint filter


def upgrade_state(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """Checkpoint filter: policies saved before the graph layers used the shared Attention kept a fused
    ``global_layers.<i>.qkv`` projection (rows: queries, keys, values) and ``global_layers.<i>.proj``; split it
    into ``self_attn.q`` (queries) and ``self_attn.kv`` (keys then values, the same row order) and move
    ``proj`` under ``self_attn``. Exact: the same weights. Newer state dicts pass through unchanged."""
    out: dict[str, Tensor] = {}
    for name, value in state.items():
        parts = name.split(".")
        if len(parts) == 4 and parts[0] == "global_layers" and parts[2] in ("qkv", "proj"):
            layer, kind, leaf = f"global_layers.{parts[1]}", parts[2], parts[3]
            if kind == "qkv":
                h = value.shape[0] // 3
                out[f"{layer}.self_attn.q.{leaf}"] = value[:h]
                out[f"{layer}.self_attn.kv.{leaf}"] = value[h:]
            else:
                out[f"{layer}.self_attn.proj.{leaf}"] = value
            continue
        out[name] = value
    return out


class DuetPolicy(InstructionPolicy):
    """The DUET-like policy; :class:`avln.duet.agent.DuetAgent` runs it through the harness."""

    def __init__(self, cfg: DuetConfig, tokenizer: Tokenizer | None = None):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer or Tokenizer()
        h = cfg.hidden
        lcfg = cfg.layer_config()
        self._init_language(cfg)  # as the reference agent's
        # the reference agent's view embedding: all-zero features -> its learned "missing" vector
        self.view_embed = ViewEmbedding(lcfg)
        self.type_embed = nn.Embedding(NODE_TYPE_OFFSET + 3, h)
        self.nav_embed = nn.Embedding(2, h)
        self.visited_embed = nn.Embedding(2, h)
        self.node_pos = nn.Sequential(nn.Linear(POS_DIM, h), nn.LayerNorm(h))
        self.step_embed = nn.Embedding(cfg.max_steps, h)
        self.local_stop = nn.Parameter(torch.zeros(h))
        self.global_stop = nn.Parameter(torch.zeros(h))
        self.embed_drop = nn.Dropout(cfg.dropout)
        # both branches: the reference agent's block; the global one's self-attention biased by map distances
        block = partial(PreNormBlock, h, cfg.heads, cfg.mlp_ratio, cfg.dropout)
        self.local_layers = nn.ModuleList([block() for _ in range(cfg.local_layers)])
        self.global_layers = nn.ModuleList([block() for _ in range(cfg.global_layers)])
        self.dist_bias = nn.Linear(1, cfg.heads)  # per head: w * d + b (DUET: one linear of the distance)
        self.local_norm = nn.LayerNorm(h)
        self.global_norm = nn.LayerNorm(h)
        self.local_score = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, 1))
        self.global_score = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, 1))
        self.gate = nn.Linear(2 * h, 1)
        nn.init.normal_(self.local_stop, std=0.02)
        nn.init.normal_(self.global_stop, std=0.02)
        with torch.no_grad():
            self.dist_bias.weight.fill_(-1.0)  # start by favouring nearby nodes, as a locality prior
            self.dist_bias.bias.zero_()

    # ---------------------------------------------------------------- decision
    def forward(self, lang: Tensor, lang_pad: Tensor, b: DuetBatch) -> DuetOutput:
        n, g_len = b.pano.shape[0], b.node_kind.shape[1]
        h, te, dev = self.cfg.hidden, self.type_embed.weight, b.pano.device
        mask = self._env_mask(n, self.cfg.img_dim, dev)
        false = torch.zeros(n, 1, dtype=torch.bool, device=dev)
        pad_rows = lang_pad[b.episode]

        # local branch: candidates + STOP over language + the 36 views
        pano = self.embed_drop(self.view_embed(b.pano, b.pano_angle, mask) + self.nav_embed(b.pano_nav.long())
                               + te[TYPE_VIEW])
        cand = self.view_embed(b.cand, b.cand_angle, mask) + self.visited_embed(b.cand_visited.long()) + te[TYPE_CAND]
        x = self.embed_drop(torch.cat([(self.local_stop + te[TYPE_LOCAL_STOP]).expand(n, 1, h), cand], dim=1))
        pad = torch.cat([false, ~b.cand_mask], dim=1)
        mem_pad = torch.cat([pad_rows, torch.zeros(n, NUM_VIEWS, dtype=torch.bool, device=dev)], dim=1)
        for layer in self.local_layers:
            lk, lv = layer.memory(lang)
            pk, pv = layer.memory(pano)
            x = layer(x, torch.cat([lk[b.episode], pk], 2), torch.cat([lv[b.episode], pv], 2), mem_pad, key_pad=pad)
        x = self.local_norm(x)
        local = self.local_score(x).squeeze(-1).masked_fill(pad, -math.inf)  # (N, 1 + C)

        # global branch: STOP + map nodes, distance-biased self-attention, over language
        nodes = (self.view_embed(b.node_feat, b.node_angle, mask) + self.node_pos(b.node_pos)
                 + self.type_embed(b.node_kind + NODE_TYPE_OFFSET) + self.step_embed(b.node_step))
        y = self.embed_drop(torch.cat([(self.global_stop + te[TYPE_GLOBAL_STOP]).expand(n, 1, h), nodes], dim=1))
        gpad = torch.cat([false, ~b.node_mask], dim=1)
        dist = F.pad(b.node_dist, (1, 0, 1, 0)) / self.cfg.dist_scale  # STOP row / column: 0
        bias = self.dist_bias(dist.unsqueeze(-1)).permute(0, 3, 1, 2)  # (N, heads, 1 + G, 1 + G)
        bias = bias.masked_fill(gpad[:, None, None, :], -math.inf)
        for layer in self.global_layers:
            lk, lv = layer.memory(lang)
            y = layer(y, lk[b.episode], lv[b.episode], pad_rows, bias=bias)
        y = self.global_norm(y)
        global_ = self.global_score(y).squeeze(-1).masked_fill(gpad, -math.inf)  # (N, 1 + G)

        # dynamic fusion (DUET): gate from both STOP tokens; local scores mapped onto the map's nodes
        gate = torch.sigmoid(self.gate(torch.cat([y[:, 0], x[:, 0]], dim=-1))).squeeze(-1)  # (N,)
        targets = b.node_kind == FRONTIER
        if self.cfg.revisit:  # visited nodes too (VISITED excludes the current node, CURRENT)
            targets = targets | (b.node_kind == VISITED)
        actions = torch.cat([false, targets & b.node_mask], dim=1)  # the node columns that are actions
        loc = local[:, 1:]
        back = torch.where(b.cand_mask & b.cand_visited, loc, torch.zeros_like(loc)).sum(1)  # (N,)
        mapped = back[:, None].expand(n, 1 + g_len).clone()
        mapped[:, 0] = local[:, 0]
        forward_cands = b.cand_mask if self.cfg.revisit else b.cand_mask & ~b.cand_visited
        cols = torch.where(forward_cands, b.cand_node + 1, torch.full_like(b.cand_node, 1 + g_len))
        mapped = torch.cat([mapped, torch.zeros(n, 1, device=dev)], dim=1)
        mapped = mapped.scatter(1, cols, torch.where(forward_cands, loc, torch.zeros_like(loc)))[:, :-1]
        g = gate[:, None]
        fused = (g * global_.masked_fill(~actions & ~_stop_col(n, g_len, dev), 0.0)
                 + (1 - g) * mapped).masked_fill(~(actions | _stop_col(n, g_len, dev)), -math.inf)
        return DuetOutput(fused, global_.masked_fill(~(actions | _stop_col(n, g_len, dev)), -math.inf), local, gate)


def _stop_col(n: int, g_len: int, device) -> Tensor:
    out = torch.zeros(n, 1 + g_len, dtype=torch.bool, device=device)
    out[:, 0] = True
    return out


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
