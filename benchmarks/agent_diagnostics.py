"""Why does an agent fail? Loops, and how much it reads the instruction.

    python benchmarks/agent_diagnostics.py --world worlds/default --features runs/ref1b/features.h5 \
        [--checkpoint RUN/reference.pt]

For each validation split, with the full-depth features of a feature bank (``avln train agent`` writes
one per run), prints the SR with the real instructions, with instructions shuffled among the split's
episodes, and with a one-word instruction: the drop from real to shuffled is what the agent gets from
language at all. It also counts episodes that revisit a viewpoint and episodes that run into the
15-step limit (oscillation between two viewpoints is the usual way to get there), and the SR of those.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random

import torch

from avln.cli_common import DEFAULT_WORLD
from avln.agent import train as agent_train
from avln.agent.checkpoint import load_reference
from avln.agent.data import load_items
from avln.agent.features import FeatureBank


def episode_outcomes(agent, items, conn: str, bank: FeatureBank) -> list[dict]:
    """Greedy episodes (``avln.agent.train.rollouts``); per episode: success, whether it revisited a
    viewpoint, whether it ran out of steps instead of stopping."""
    return [{"success": r.metrics["SR"], "revisit": len(set(r.trajectory)) < len(r.trajectory),
             "step_limit": not r.actions or r.actions[-1] != "stop"}
            for r in agent_train.rollouts(agent, items, conn, bank)]


def summary(runs: list[dict]) -> dict:
    n = len(runs)
    rev = [r for r in runs if r["revisit"]]
    lim = [r for r in runs if r["step_limit"]]
    return {"n": n, "sr": sum(r["success"] for r in runs) / n,
            "revisit_rate": len(rev) / n, "sr_when_revisiting": sum(r["success"] for r in rev) / max(1, len(rev)),
            "step_limit_rate": len(lim) / n}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--features", required=True, help="feature bank (features.h5 of the agent's run)")
    p.add_argument("--checkpoint", default=None, help="reference.pt (default: the shipped one)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    agent = load_reference(args.checkpoint).agent
    bank = FeatureBank.load(args.features)
    conn = f"{args.world}/connectivity"
    report = {}
    for split in ("val_seen", "val_unseen"):
        items = load_items(args.world, split)
        texts = [it.instruction for it in items]
        random.Random(args.seed).shuffle(texts)
        variants = {"real": items,
                    "shuffled": [dataclasses.replace(it, instruction=t) for it, t in zip(items, texts)],
                    "one_word": [dataclasses.replace(it, instruction="go") for it in items]}
        report[split] = {name: summary(episode_outcomes(agent, its, conn, bank)) for name, its in variants.items()}
        print(split, json.dumps({k: {m: round(x, 3) for m, x in v.items()} for k, v in report[split].items()}))


if __name__ == "__main__":
    main()
