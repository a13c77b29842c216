"""Shared set-up for tests that run the evaluation harness: a tiny embedded world and an untrained
reference checkpoint (tiny ViT + small agent). Not a test module; imported by test files."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch


def build_tiny_world(out: Path, seed: int = 5) -> Path:
    from avln.world import WorldConfig, build_world

    build_world(WorldConfig.from_preset("tiny", seed=seed), out, progress=False)
    return out


def untrained_checkpoint(world: Path, path: Path, accept: Callable[[dict], bool] | None = None,
                         limit: int = 2, seeds: range = range(1, 12)) -> Path:
    """Save an untrained agent (seed 0); with ``accept``, the first agent init seed whose clean base run
    on val_seen (first ``limit`` instructions) ``accept``s its summary, else seed 0. Seeds are probed by
    swapping the agent of one Evaluator (the feature bank depends on the ViT only)."""
    from avln.agent.adapter import ReferenceAgent
    from avln.agent.checkpoint import save_reference
    from avln.agent.model import AgentConfig, NavAgent
    from avln.agent.tokenizer import Tokenizer
    from avln.datasets import load_dataset
    from avln.evaluation import EvalConfig, Evaluator, MethodParams
    from avln.models.vit import vit_tiny

    torch.manual_seed(0)
    vit = vit_tiny(img_size=32)
    tok = Tokenizer.build([i.instruction for i in load_dataset("r2r", "train", world)], min_count=1)

    def agent(seed: int) -> NavAgent:
        torch.manual_seed(seed)
        cfg = AgentConfig(vocab_size=len(tok), img_dim=192, hidden=32, heads=2, lang_layers=1, xmodal_layers=1)
        return NavAgent(cfg, tok).eval()

    save_reference(path, vit, agent(0), {"note": "untrained, for tests", "seed": 0}, fp16=False)
    if accept is None:
        return path
    probe = Evaluator(EvalConfig(str(world), split="val_seen", limit=limit, checkpoint=str(path)), progress=False)
    for seed in seeds:
        probe.agent = ReferenceAgent(agent(seed))
        summary, _ = probe.evaluate("base", MethodParams(), online=False)
        if accept(summary):
            save_reference(path, vit, probe.agent.model, {"note": "untrained, for tests", "seed": seed}, fp16=False)
            break
    return path
