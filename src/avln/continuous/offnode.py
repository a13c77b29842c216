"""What off-node poses cost the ViT: features of re-rendered views against the discrete store's.

The transferred agent reads ViT features of views rendered at wherever it stands; the ViT and the agent
were trained on the store's panoramas, rendered at graph nodes. For sampled val_unseen nodes this
measures, per view, the cosine between the store panorama's feature at the node and the feature of the
same view re-rendered (same camera, same 112 px) at the node itself (is the renderer the store's?) and at
navigable offsets of ``offsets`` metres in a random direction. For scale it also gives the cosine to the
same view at a graph neighbour (what a discrete step changes) and to a random view of another panorama
(chance level).

``python -m avln.continuous.offnode --world worlds/default --nodes 60 --json OUT.json``
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..cli_common import DEFAULT_WORLD
from .env import open_env
from .sgm_data import split_scans


@dataclass(frozen=True)
class OffNodeConfig:
    nodes: int = 60
    offsets: tuple[float, ...] = (0.25, 0.5, 1.0, 1.5)
    split: str = "val_unseen"
    seed: int = 0


def _summary(values: list[float]) -> dict:
    v = np.asarray(values, np.float64)
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)), "p10": float(np.percentile(v, 10))}


@torch.no_grad()
def offnode_fidelity(world_dir: str | Path, cfg: OffNodeConfig = OffNodeConfig(), backbone=None, preprocess=None) -> dict:
    """{'same_pose', 'offset_<m>', 'neighbour', 'other_panorama'}: cosine summaries over views of sampled
    nodes (the ViT's: the shipped reference one unless ``backbone`` is given)."""
    from ..models.vit import preprocess as vit_preprocess
    from ..world.store import PanoramaStore

    if backbone is None:  # the reference agent's ViT, through the agent registry (no import of avln.agent)
        from ..agents import load_agent
        from ..interfaces import AgentContext

        bundle = load_agent("reference", AgentContext(str(world_dir)))
        backbone, preprocess = bundle.backbone.eval(), preprocess or bundle.preprocess
    prep = preprocess or vit_preprocess
    feats = lambda imgs: torch.nn.functional.normalize(backbone.forward_features(prep(imgs)).float(), dim=1)
    store = PanoramaStore(Path(world_dir))
    rng = np.random.default_rng(cfg.seed)
    scans = split_scans(world_dir, cfg.split)
    size = store.image_size(scans[0])
    env = open_env(world_dir, (size, size))
    out: dict[str, list[float]] = {"same_pose": [], "neighbour": [], "other_panorama": [],
                                   **{f"offset_{o:g}m": [] for o in cfg.offsets}}
    prev = None
    try:
        for i in range(cfg.nodes):
            scan = scans[i % len(scans)]
            env.open_scan(scan)
            g = env.graph
            vps = list(g.viewpoints)
            vp = vps[int(rng.integers(len(vps)))]
            ref = feats(store.panorama(scan, vp))
            xy = g.position(vp)[:2]
            env.set_pose(xy, 0.0)
            out["same_pose"] += (ref * feats(env.render_views(range(36)))).sum(1).tolist()
            for o in cfg.offsets:
                for _ in range(20):  # a navigable point at that distance, in a random direction
                    a = rng.uniform(0, 2 * math.pi)
                    p = xy + o * np.array([math.sin(a), math.cos(a)])
                    if env.set_pose(p, 0.0):
                        out[f"offset_{o:g}m"] += (ref * feats(env.render_views(range(36)))).sum(1).tolist()
                        break
            nbrs = g.neighbours(vp)
            if nbrs:
                nb = feats(store.panorama(scan, nbrs[int(rng.integers(len(nbrs)))]))
                out["neighbour"] += (ref * nb).sum(1).tolist()
            if prev is not None:
                out["other_panorama"] += (ref * prev[torch.from_numpy(rng.permutation(36))]).sum(1).tolist()
            prev = ref
    finally:
        env.close()
    return {"world": str(world_dir), "config": asdict(cfg), "image_size": size,
            "cosine": {k: _summary(v) for k, v in out.items() if v}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m avln.continuous.offnode", description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--nodes", type=int, default=OffNodeConfig.nodes)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rep = offnode_fidelity(args.world, OffNodeConfig(nodes=args.nodes, seed=args.seed))
    rep["command"] = "python -m avln.continuous.offnode " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    print(json.dumps(rep["cosine"], indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
