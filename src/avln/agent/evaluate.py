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

from ..cli_common import DEFAULT_WORLD
from ..episodes import FeatureObserver, GraphEnv, mean_metrics, run_episodes
from ..models.vit import preprocess
from ..tasks import task_for
from .checkpoint import load_reference
from .adapter import ReferenceAgent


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
    """Greedy episodes one at a time (the published tables' batch size) through the harness's loop."""
    records = run_episodes(list(items), task_for("r2r"), GraphEnv(connectivity_dir), ReferenceAgent(agent),
                           FeatureObserver(features), batch_size=1, progress=desc)
    return {**mean_metrics(records), "n": len(records)}


def main(argv: list[str] | None = None) -> int:
    from .data import load_items, open_store

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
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
