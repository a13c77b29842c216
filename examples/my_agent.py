"""A user-defined agent with its own backbone, run by avln's harness with every method:

    PYTHONPATH=examples avln eval --agent my_agent:make_agent --methods base,mue,kext,kext+lsh,all
"""

import numpy as np
import torch

from avln.interfaces import AgentBundle, AgentContext, Move, Stop
from avln.models.vit import ViTConfig, VisionTransformer


class HeadingAgent:
    """Rule-based: step to the unvisited candidate closest to the current heading (ties: the one whose
    view feature has the largest norm); stop when none is left or after ``max_moves`` moves."""

    def __init__(self, max_moves: int = 5):
        self.max_moves = max_moves

    def start(self, episodes):
        return [{"visited": {e.viewpoint}, "moves": 0} for e in episodes]

    def act(self, states, observations):
        actions = []
        for state, obs in zip(states, observations):
            fresh = [i for i, c in enumerate(obs.candidates) if c.viewpoint not in state["visited"]]
            if not fresh or state["moves"] >= self.max_moves:
                actions.append(Stop())
                continue
            turn = [abs(np.angle(np.exp(1j * (obs.candidates[i].heading - obs.heading)))) for i in fresh]
            norm = [float(np.linalg.norm(obs.features[obs.candidates[i].view_index])) for i in fresh]
            best = min(range(len(fresh)), key=lambda j: (round(turn[j], 6), -norm[j]))
            choice = fresh[best]
            state["visited"].add(obs.candidates[choice].viewpoint)
            state["moves"] += 1
            actions.append(Move(choice))
        return actions


def make_agent(ctx: AgentContext) -> AgentBundle:
    """avln calls this with the data location, --checkpoint, the views' (H, W) and --agent-option pairs."""
    torch.manual_seed(int(ctx.options.get("seed", 0)))
    side = ctx.image_size[0] if ctx.image_size else 224
    backbone = VisionTransformer(ViTConfig(img_size=side, patch_size=16, embed_dim=96, depth=6, num_heads=3))
    agent = HeadingAgent(max_moves=int(ctx.options.get("max_moves", 5)))
    return AgentBundle(agent, backbone=backbone, meta={"name": "heading rule", "backbone": "ViT 96x6, random"})
