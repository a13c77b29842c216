"""Quick full-feature evaluation of a reference checkpoint through the public inference API.

``python -m avln.agent.evaluate --world worlds/default [--checkpoint PATH] [--splits val_seen val_unseen]``

Runs the checkpoint's ViT on every panorama it visits (full depth, all 36 views) and the agent with
``start``/``act`` exactly as an evaluation harness would; prints SR / SPL / NE per split. (The official
harness with compute accounting and the adaptive mechanisms is ``avln eval``.)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..graph import load_graph
from ..models.vit import preprocess
from .checkpoint import load_reference
from .env import STOP, NavEnv, R2RTask, summarise


class ViTFeatures:
    """``(scan, vp) -> (36, D)`` full-depth features of the world's panoramas, memoised."""

    def __init__(self, vit, store):
        self.vit, self.store, self.cache = vit.eval(), store, {}

    @torch.no_grad()
    def __call__(self, scan: str, vp: str) -> np.ndarray:
        key = (scan, vp)
        if key not in self.cache:
            self.cache[key] = self.vit.forward_features(preprocess(np.asarray(self.store.panorama(scan, vp)))).numpy()
        return self.cache[key]


def evaluate_api(agent, items, connectivity_dir: str | Path, features, desc: str = "eval") -> dict[str, float]:
    """Greedy episodes through ``agent.start`` / ``agent.act`` (one episode at a time)."""
    metrics = []
    for it in tqdm(items, desc=desc, unit="ep", dynamic_ncols=True):
        task = R2RTask(it, load_graph(connectivity_dir, it.scan))
        env = NavEnv(connectivity_dir, features)
        obs = task.reset(env)
        state = agent.start(it.instruction, it.path[0])
        while not env.done:
            a = agent.act(state, obs.features, obs.candidates, obs.heading, obs.elevation)
            obs = env.step(STOP if a == -1 else a)
        metrics.append(task.metrics(env.trajectory))
    return summarise(metrics)


def main(argv: list[str] | None = None) -> int:
    from .data import load_items, open_store

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default="worlds/default")
    p.add_argument("--checkpoint", default=None, help="default: the shipped avln/checkpoints/reference.pt")
    p.add_argument("--splits", nargs="+", default=["val_seen", "val_unseen"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--limit", type=int, default=0, help="first N items per split (0 = all)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    ref = load_reference(args.checkpoint)
    feats = ViTFeatures(ref.vit, open_store(args.world))
    conn = Path(args.world) / "connectivity"
    out = {}
    for split in args.splits:
        items = load_items(args.world, split)
        items = items[: args.limit] if args.limit else items
        t0 = time.time()
        out[split] = {**evaluate_api(ref.agent, items, conn, feats, desc=split), "wall_s": round(time.time() - t0, 1)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
