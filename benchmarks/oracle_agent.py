"""Upper bound of the reference agent with perfect perception: train it on ground-truth label features.

    python benchmarks/oracle_agent.py --world worlds/large --out runs/oracle_large [--threads 1]

Each view's "feature" is what an ideal visual encoder could know: the fraction of pixels of every
dense class (object category, floor kind, wall kind; needs a format-2 store) and of every object
colour, the room-type one-hot and the view's depth. The agent is trained exactly as ``avln train
agent`` trains it (same config and flags), so the SR gap between this run and a ViT-feature run is
the part of the unseen-house gap that perception explains; what remains is the agent's own.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from avln.agent import train as agent_train
from avln.agent.data import load_items, open_store, write_json
from avln.agent.env import summarise
from avln.agent.features import FeatureBank


def label_features(store, scan: str, vp: str) -> np.ndarray:
    """(36, D) ground-truth semantic features of one panorama."""
    lab = store.labels(scan, vp)
    dense = store.dense_labels(scan, vp)
    if not dense:
        raise SystemExit("this store has no dense label maps (format 1): rebuild the world with this avln")
    parts = []
    for name, size in store.dense_sizes.items():
        maps = dense[name].reshape(36, -1).astype(np.int64)
        hist = np.stack([np.bincount(m, minlength=size)[:size] for m in maps]).astype(np.float32)
        parts.append(hist[:, 1:] / maps.shape[1] * 4.0)  # id 0 = unlabelled; scaled to O(1)
    room = np.zeros((36, len(store.room_types) + 1), np.float32)
    room[np.arange(36), lab["room"]] = 1.0  # -1 (no room) lands in the last column
    depth = np.log1p(np.clip(lab["depth"], 0, 20))[:, None].astype(np.float32)
    return np.concatenate(parts + [room, depth, np.ones((36, 1), np.float32)], axis=1)


def instruction_style(text: str) -> str:
    """Which of the generator's three styles an instruction reads like (a heuristic on its phrasing)."""
    t = text.lower()
    if re.search(r"\b(head|go|make your way) to the\b", t):
        return "goal_first"
    if re.search(r"\bleave the [^.,]* and enter the\b|\bgo from the\b|\bhead into the\b|\bstay in the\b|"
                 r"\bwalk across the\b", t):
        return "room_by_room"
    return "step_by_step"


def oracle_bank(world: str, vps) -> FeatureBank:
    store = open_store(world)
    feats = [label_features(store, s, v) for s, v in tqdm(vps, desc="label features", unit="pano")]
    data = np.stack(feats)[:, None].astype(np.float16)  # (N, 1 layer, 36, D)
    return FeatureBank((12,), {k: i for i, k in enumerate(vps)}, data, "ground-truth labels")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    agent_train.add_arguments(p)
    args = p.parse_args()
    cfg = agent_train.agent_config_from_args(args)
    torch.set_num_threads(cfg.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bank = oracle_bank(args.world, agent_train.world_viewpoints(args.world))
    items, _ = agent_train.training_items(args.world, cfg)
    val = {s: load_items(args.world, s) for s in ("val_seen", "val_unseen")}
    conn = Path(args.world) / "connectivity"
    agent, summary = agent_train.train_agent(items, conn, bank, cfg, val)
    final, by_style = {}, {}
    for s, v in val.items():
        metrics = [r.metrics for r in agent_train.rollouts(agent, v, conn, bank, desc=f"eval {s}")]
        final[s] = summarise(metrics)
        for style in ("step_by_step", "room_by_room", "goal_first"):
            part = [m for it, m in zip(v, metrics) if instruction_style(it.instruction) == style]
            if part:
                r = summarise(part)
                by_style[f"{s}/{style}"] = {"n": len(part), "SR": r["SR"], "OSR": r["OSR"]}
    result = {"features": "ground-truth labels", "feature_dim": int(bank.data.shape[-1]), "world": args.world,
              "instructions": len(items), "training": summary, "eval": final, "by_style": by_style}
    write_json(out / "oracle_agent.json", result)
    print(json.dumps({s: round(r["SR"], 4) for s, r in final.items()}))
    print(json.dumps({k: round(r["SR"], 3) for k, r in by_style.items()}))


if __name__ == "__main__":
    main()
