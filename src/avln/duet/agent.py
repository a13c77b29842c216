"""The DUET-like agent behind the harness's :class:`avln.interfaces.Agent` protocol, its checkpoint and
``duet_factory`` (``avln eval --agent duet --checkpoint RUN/duet.pt``).

Each episode keeps a :class:`~avln.duet.map.TopoMap`; at every decision the agent adds what it was shown
(the panorama the harness encoded where it stands, and the candidates) and picks STOP or a frontier node.
A frontier node among the current candidates is a :class:`~avln.interfaces.Move` (one edge); any other is a
:class:`~avln.interfaces.Jump` (the environment walks the shortest observed path there, as the map does;
one decision, the whole path in TL). The agent never targets a visited node, so every panorama the harness
encodes is a node's first, unless its config allows revisits (``DuetConfig.revisit``: a task fine-tune that
must walk back, R2R-Back), when a visited node is a Move or a Jump like any other.

A task fine-tune (``avln train duet-finetune``) ships agent-only (:func:`save_duet_agent_only`: the policy
without the ViT, which is the base checkpoint's); :func:`load_duet` reads both kinds, and bare names of
files in ``avln/checkpoints`` (``--checkpoint duet_tasks``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from ..interfaces import Action, AgentBundle, AgentContext, EpisodeStart, Jump, Move, StepObservation, Stop
from ..agent.adapter import batch_language
from ..agent.dialog import start_ids
from ..text import Tokenizer
from .map import TopoMap
from .model import DuetConfig, DuetOutput, DuetPolicy, DuetStep, collate, make_step, upgrade_state

CHECKPOINT_NAME = "duet.pt"
CARD_NAME = "duet.json"
FORMAT = "avln-duet-1"


@dataclass
class DuetState:
    """Per-episode memory: the encoded instruction and the topological map."""

    lang: torch.Tensor  # (1, L, H)
    lang_pad: torch.Tensor  # (1, L)
    map: TopoMap
    stopped: bool = False
    actions: list[Action] = field(default_factory=list)


def node_action(node: str | None, candidates: Sequence) -> Action:
    """STOP (``None``), a Move when the node is one of the current candidates, else a Jump."""
    if node is None:
        return Stop()
    for i, c in enumerate(candidates):
        if c.viewpoint == node:
            return Move(i)
    return Jump(node)


class DuetAgent:
    """:class:`DuetPolicy` (greedy) as an avln ``Agent``; episodes of a batch decide in one forward pass."""

    def __init__(self, model: DuetPolicy):
        self.model = model

    def start(self, episodes: Sequence[EpisodeStart]) -> list[DuetState]:
        m = self.model
        ids = [start_ids(m.tokenizer, e, m.cfg.max_instr_len) for e in episodes]  # dialogs: as training reads them
        dev = m.word_embed.weight.device
        was = m.training
        m.eval()
        try:
            with torch.no_grad():
                out = []
                for e, one in zip(episodes, ids):  # one at a time: an episode's encoding never sees another's padding
                    tok, pad = m.encode_ids([one])
                    out.append(DuetState(m.encode_language(tok.to(dev), pad.to(dev)), pad.to(dev), TopoMap(e.viewpoint)))
        finally:
            m.train(was)
        return out

    def steps(self, states: Sequence[DuetState], observations: Sequence[StepObservation]) -> list[DuetStep]:
        """Add each observation to its episode's map; the decisions' inputs."""
        out = []
        for s, o in zip(states, observations):
            s.map.observe(o.viewpoint, o.features, o.candidates, o.step)
            out.append(make_step(s.map, o.features, o.candidates, o.heading, o.elevation, self.model.cfg.max_steps))
        return out

    @torch.no_grad()
    def scores(self, states: Sequence[DuetState], steps: Sequence[DuetStep]) -> DuetOutput:
        m = self.model
        was = m.training
        m.eval()
        try:
            lang, pad = batch_language(states)
            dev = m.word_embed.weight.device
            return m(lang.to(dev), pad.to(dev), collate(steps).to(dev))
        finally:
            m.train(was)

    def choose(self, states: Sequence[DuetState], steps: Sequence[DuetStep], out: DuetOutput) -> list[str | None]:
        """Greedy: the best finite fused column; ``None`` = STOP."""
        picks = out.fused.argmax(-1).tolist()
        return [None if p == 0 else st.node_ids[p - 1] for st, p in zip(steps, picks)]

    def act(self, states: Sequence[DuetState], observations: Sequence[StepObservation]) -> list[Action]:
        steps = self.steps(states, observations)
        nodes = self.choose(states, steps, self.scores(states, steps))
        actions = []
        for s, o, node in zip(states, observations, nodes):
            if node is not None and s.map.nodes[node].visited and not self.model.cfg.revisit:
                raise RuntimeError(f"episode {o.episode_id}: the policy chose visited node {node!r}")
            if node is not None and o.known_nodes and node not in o.known_nodes:
                raise RuntimeError(f"episode {o.episode_id}: map node {node!r} is not known to the environment")
            a = node_action(node, o.candidates)
            s.stopped = isinstance(a, Stop)
            s.actions.append(a)
            actions.append(a)
        return actions


# ------------------------------------------------------------------ checkpoint


def default_checkpoint_path() -> Path:
    return Path(str(resources.files("avln") / "checkpoints" / CHECKPOINT_NAME))


@dataclass
class DuetModels:
    vit: Any
    agent: DuetPolicy
    meta: dict


def save_duet(path: str | Path, vit, policy: DuetPolicy, meta: Mapping[str, Any] | None = None,
              fp16: bool = True) -> Path:
    """One file: the ViT the features came from, the policy, its config and vocabulary, and ``meta``
    (:func:`avln.agent.checkpoint.write_checkpoint`'s layout, the policy under ``duet``)."""
    from ..agent.checkpoint import write_checkpoint

    return write_checkpoint(path, FORMAT, vit, "duet", policy, meta, fp16)


#: agent-only DUET-like checkpoints (task fine-tunes): the policy, its config and vocabulary; the ViT is the
#: base checkpoint's (``vit_from``), checked by fingerprint
AGENT_ONLY_FORMAT = "avln-duet-agent-only-1"


def save_duet_agent_only(path: str | Path, policy: DuetPolicy, vit, meta: Mapping[str, Any] | None = None,
                         vit_from: str = CHECKPOINT_NAME) -> Path:
    """The policy alone (fp16), as :func:`avln.agent.checkpoint.save_agent_only` ships the reference agent's
    fine-tunes: a few MB instead of repeating the 11 MB ViT of ``vit_from`` (a file in avln/checkpoints or
    a path)."""
    from ..agent.checkpoint import save_agent_only

    return save_agent_only(path, policy, vit, meta, vit_from=vit_from, fmt=AGENT_ONLY_FORMAT, key="duet")


def resolve_duet_checkpoint(path: str | Path | None) -> Path:
    """``path``; the shipped duet.pt when None; ``avln/checkpoints/<name>.pt`` for a bare name that is no file."""
    from ..agent.checkpoint import resolve_checkpoint

    return default_checkpoint_path() if path is None else resolve_checkpoint(path)


def load_duet(path: str | Path | None = None, map_location: str | torch.device = "cpu") -> DuetModels:
    """Load a DUET-like checkpoint (``avln train duet``) or an agent-only fine-tune of one (with the ViT of
    the checkpoint it names, refused if that is not the ViT it was trained on); both models in eval mode,
    fp32."""
    from ..agent.checkpoint import _float_state, _format_of, read_checkpoint

    path = resolve_duet_checkpoint(path)
    if _format_of(path) == AGENT_ONLY_FORMAT:
        return _load_agent_only(path, map_location)
    state, vit = read_checkpoint(path, FORMAT, "DUET-like", "train one with `avln train duet`, then pass it "
                                 "with --checkpoint", "a reference checkpoint goes with --agent reference", map_location)
    policy = DuetPolicy(DuetConfig(**state["duet_config"]), Tokenizer.from_state_dict(state["tokenizer"]))
    policy.load_state_dict(upgrade_state(_float_state(state["duet"])))
    return DuetModels(vit, policy.eval(), dict(state.get("meta", {})))


def _load_agent_only(path: Path, map_location) -> DuetModels:
    from ..agent.checkpoint import _float_state, _format_of
    from ..bank import vit_fingerprint
    from ..errors import DataError

    from ..weights_io import load_torch_file

    state = load_torch_file(path, what="agent-only DUET checkpoint", map_location=map_location)
    source = resolve_duet_checkpoint(state.get("vit_from") or None)
    if _format_of(source) == AGENT_ONLY_FORMAT:
        raise DataError(f"{path}: its ViT checkpoint {source} is agent-only too")
    base = load_duet(source, map_location)
    if vit_fingerprint(base.vit) != state["vit_fingerprint"]:
        raise DataError(f"{path}: trained on features of another ViT than {source}'s")
    policy = DuetPolicy(DuetConfig(**state["duet_config"]), Tokenizer.from_state_dict(state["tokenizer"]))
    policy.load_state_dict(_float_state(state["duet"]))
    return DuetModels(base.vit, policy.eval(), dict(state.get("meta", {})))


def duet_factory(ctx: AgentContext) -> AgentBundle:
    """``--agent duet``: the DUET-like agent of ``ctx.checkpoint`` (default: avln/checkpoints/duet.pt) and
    the ViT saved with it (the one its training features came from)."""
    models = load_duet(ctx.checkpoint)
    device = getattr(ctx, "device", "cpu")
    meta = {"name": "DUET-like (dual-scale graph transformer)", **models.meta}
    return AgentBundle(DuetAgent(models.agent.to(device)), backbone=models.vit.to(device), meta=meta)
