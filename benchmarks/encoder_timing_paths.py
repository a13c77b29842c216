"""Encoder wall time per panorama, methods interleaved panorama by panorama, along ground-truth paths.

    python benchmarks/encoder_timing_paths.py --world worlds/default --limit 40 --repeats 2 [--lsh-cache honest,paper]

`avln eval --online` runs one method after another, so its per-method wall times carry the machine's
drift; here every panorama of every path is encoded by each method in turn (order alternating), with the
LSH caches reset per episode, so the ratios are side by side. Agent time is not included. Each method's
ms/panorama and wall speedup are given as the mean over repeats with [min, max] of the per-repeat values,
beside its MACs reduction (the same every repeat) and the wall speedup as a share of it.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from avln.cli_common import DEFAULT_WORLD
from avln.agent import load_reference
from avln.agent.data import load_items, open_store
from avln.encoder import AdaptivePanoramaEncoder
from avln.evaluation import MethodParams, method_config, method_mechanisms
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
    p.add_argument("--lsh-cache", default="honest",
                   help="comma list of cache designs (honest, paper) for the cached methods; several give NAME[design] rows")
    p.add_argument("--reference-lsh", action="store_true",
                   help="also run each cached method with the slow reference lookup loop, as NAME[ref]")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    vit = load_reference().vit
    store = open_store(args.world)
    items = load_items(args.world, args.split)[: args.limit]
    designs = [d.strip() for d in args.lsh_cache.split(",") if d.strip()]
    params: dict[str, tuple[str, MethodParams]] = {}
    for m in (m.strip() for m in args.methods.split(",") if m.strip()):
        if "lsh" in method_mechanisms(m):
            for d in designs:
                params[m if len(designs) == 1 else f"{m}[{d}]"] = (m, MethodParams(lsh_cache=d))
        else:
            params[m] = (m, MethodParams())
    names = list(params)
    encoders = {n: AdaptivePanoramaEncoder(vit, method_config(*params[n])) for n in names}
    if args.reference_lsh:  # the same decisions, one entry at a time: the cost of the loop, side by side
        for n in [n for n in names if encoders[n].cache is not None]:
            enc = AdaptivePanoramaEncoder(vit, method_config(*params[n]))
            enc.cache.lookup_many = enc.cache._lookup_many_reference
            encoders[f"{n}[ref]"] = enc
            names.append(f"{n}[ref]")
    seconds = {n: [0.0] * args.repeats for n in names}  # per repeat
    macs = {n: 0 for n in names}  # first repeat (every repeat makes the same decisions)
    panoramas = 0
    with torch.no_grad():
        for rep in range(args.repeats):
            for it in items:
                graph = load_graph(f"{args.world}/connectivity", it.scan)
                for enc in encoders.values():
                    enc.reset_episode()
                for vp in it.path:
                    images = store.panorama(it.scan, vp)
                    nav = graph.navigable_views(vp)
                    for n in names if panoramas % 2 == 0 else names[::-1]:
                        t0 = time.perf_counter()
                        result = encoders[n].encode(images, nav)
                        seconds[n][rep] += time.perf_counter() - t0
                        if rep == 0:
                            macs[n] += encoders[n].macs(result)
                    panoramas += 1
    per_repeat = panoramas // args.repeats
    ms = {n: [1000 * s / per_repeat for s in seconds[n]] for n in names}
    speedups = {n: [r / m for r, m in zip(ms[names[0]], ms[n])] for n in names}  # paired within a repeat
    reduction = {n: macs[names[0]] / macs[n] for n in names}

    def interval(xs: list[float], fmt: str) -> str:
        return f"{np.mean(xs):{fmt}} [{min(xs):{fmt}}, {max(xs):{fmt}}]"

    print(f"{per_repeat} panoramas x {args.repeats} repeats; mean [min, max] over repeats\n")
    print(f"| method | encoder ms/panorama | wall speedup vs {names[0]} | MACs reduction | wall / MACs |\n"
          "|---|---|---|---|---|")
    for n in names:
        share = [s / reduction[n] for s in speedups[n]]
        print(f"| {n} | {interval(ms[n], '.1f')} | {interval(speedups[n], '.2f')}x | {reduction[n]:.2f}x | "
              f"{interval(share, '.2f')} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": vars(args), "panoramas": panoramas,
                       "ms_per_panorama": {n: float(np.mean(v)) for n, v in ms.items()},
                       "ms_per_panorama_per_repeat": ms, "wall_speedup_per_repeat": speedups,
                       "macs_per_panorama": {n: m / per_repeat for n, m in macs.items()}, "macs_reduction": reduction},
                      f, indent=1)


if __name__ == "__main__":
    main()
