"""Held-out accuracy of a pretrained ViT's room-type head on unseen-house panoramas.

    python benchmarks/vit_heads.py --run runs/ref3 --world worlds/large [--panoramas 40]

Reads RUN/vit.pt (written by `avln train vit`), draws ``--panoramas`` viewpoints of the ``--split`` houses (seeded; default val_unseen) and
prints the per-view accuracy of the class heads and the objects head's mean average precision (``avln.agent.pretrain_vit.evaluate_heads``).
"""

from __future__ import annotations

import argparse
import json
import random

import torch

from avln.agent.data import LabelSpec, load_items, open_store, scan_viewpoints
from avln.agent.pretrain_vit import LabelHeads, evaluate_heads
from avln.models.vit import vit_tiny
from avln.weights_io import load_torch_file


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="run directory holding vit.pt")
    p.add_argument("--world", required=True)
    p.add_argument("--panoramas", type=int, default=40)
    p.add_argument("--split", default="val_unseen", help="whose houses: val_unseen, or train (the agent's houses)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    state = load_torch_file(f"{args.run}/vit.pt", what="ViT run file")
    vit = vit_tiny(img_size=state["summary"]["config"]["img_size"])
    vit.load_state_dict(state["vit"])
    vit.eval()
    heads = LabelHeads(vit.embed_dim, [LabelSpec(**t) for t in state["summary"]["targets"]])
    heads.load_state_dict(state["heads"])
    scans = sorted({it.scan for it in load_items(args.world, args.split)})
    vps = scan_viewpoints(args.world, scans)
    random.Random(args.seed).shuffle(vps)
    print(json.dumps(evaluate_heads(vit, heads, open_store(args.world), vps[: args.panoramas])))


if __name__ == "__main__":
    main()
