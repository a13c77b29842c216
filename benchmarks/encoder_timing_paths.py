"""Encoder wall time per panorama, methods interleaved panorama by panorama, along ground-truth paths.

    python benchmarks/encoder_timing_paths.py --world worlds/default --limit 40 --repeats 2

`avln eval --online` runs one method after another, so its per-method wall times carry the machine's
drift; here every panorama of every path is encoded by each method in turn (order alternating), with the
LSH caches reset per episode, so the ratios are side by side. Agent time is not included.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from avln.cli_common import DEFAULT_WORLD
from avln.agent import load_reference
from avln.agent.data import load_items, open_store
from avln.encoder import AdaptivePanoramaEncoder
from avln.evaluation import MethodParams, method_config
from avln.graph import load_graph


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--methods", default="base,kext,kext+thresholds,kext+lsh,all")
    p.add_argument("--limit", type=int, default=40, help="first N instructions")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    vit = load_reference().vit
    store = open_store(args.world)
    items = load_items(args.world, args.split)[: args.limit]
    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    encoders = {n: AdaptivePanoramaEncoder(vit, method_config(n, MethodParams())) for n in names}
    seconds = {n: 0.0 for n in names}
    panoramas = 0
    with torch.no_grad():
        for _ in range(args.repeats):
            for it in items:
                graph = load_graph(f"{args.world}/connectivity", it.scan)
                for enc in encoders.values():
                    enc.reset_episode()
                for vp in it.path:
                    images = store.panorama(it.scan, vp)
                    nav = graph.navigable_views(vp)
                    for n in names if panoramas % 2 == 0 else names[::-1]:
                        t0 = time.perf_counter()
                        encoders[n].encode(images, nav)
                        seconds[n] += time.perf_counter() - t0
                    panoramas += 1
    ms = {n: 1000 * s / panoramas for n, s in seconds.items()}
    ref = ms[names[0]]
    print(f"| method | encoder ms/panorama | wall speedup vs {names[0]} |\n|---|---|---|")
    for n in names:
        print(f"| {n} | {ms[n]:.1f} | {ref / ms[n]:.2f}x |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": vars(args), "panoramas": panoramas, "ms_per_panorama": ms}, f, indent=1)


if __name__ == "__main__":
    main()
