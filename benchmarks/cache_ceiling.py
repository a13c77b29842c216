"""Hit-rate ceiling of an honest LSH cache: how often, along real trajectories, a looked-up view truly repeats.

    OMP_NUM_THREADS=1 avln eval --world worlds/default --threads 1 --methods base --split val_unseen --json X.json
    OMP_NUM_THREADS=1 python benchmarks/cache_ceiling.py --world worlds/default --trajectories X.episodes.jsonl \
        --json benchmarks/results/cache_ceiling_val_unseen.json

Along the base agent's trajectories, every kept non-navigable view (k-extension k, what ``kext+lsh`` looks
up) is checked against the kept views of the episode's earlier steps (what a cache could hold):

* ``revisit``: the same view of the same viewpoint was kept before (the world renders it identically);
* ``same_direction_adjacent_0.95``: the same view index from an adjacent earlier viewpoint has embedding
  cosine >= 0.95 to it;
* ``oracle_0.99`` / ``oracle_0.95`` / ``oracle_0.9``: some earlier kept view (any viewpoint, any direction)
  has embedding cosine >= 0.99 / 0.95 / 0.9 to it -- an oracle cache that knows the embeddings. ``oracle_0.95``
  is the most a cache that must serve fidelity >= 0.95 can save.

Each is reported as a share of lookups and as GMACs saved per trajectory (one full view of the reference ViT
per served lookup), beside the kext-only GMACs, the kext + cache reduction vs base it would give, and the
real caches' measured hit rate and saving on the same trajectories (``--designs``: bank replay, as
``kext+lsh`` runs; savings net of the cache's hashing and comparison MACs).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cache_curves import parse_design, run_design  # benchmarks/ is on sys.path when run as a script

from avln.cli_common import DEFAULT_WORLD
from avln.encoder import AdaptivePanoramaEncoder
from avln.evaluation import EvalConfig, Evaluator
from avln.mechanisms.kext import kext_keep

ORACLE = (0.99, 0.95, 0.9)


def read_trajectories(paths: list[str], label: str) -> list[tuple[str, str, list[str]]]:
    out = []
    for path in paths:
        for line in Path(path).read_text().splitlines():
            row = json.loads(line)
            if row.get("label", "base") == label:
                out.append(("agent", row["scan"], list(row["trajectory"])))
    return out


def ceiling(ev: Evaluator, trajs, k: int) -> dict:
    counts = {"lookups": 0, "revisit": 0, "same_direction_adjacent_0.95": 0,
              **{f"oracle_{t}": 0 for t in ORACLE}, "kept_views": 0, "panoramas": 0}
    for _, scan, vps in trajs:
        graph = ev.graph(scan)
        seen: set[tuple[str, int]] = set()
        feats: list[torch.Tensor] = []  # unit embeddings of every earlier kept view
        where: dict[tuple[str, int], int] = {}
        for step, vp in enumerate(vps):
            nav = graph.navigable_views(vp)
            kept = np.flatnonzero(kext_keep(nav, k))
            f = torch.nn.functional.normalize(ev.bank.get(scan, vp).features[torch.from_numpy(kept), -1].float(), dim=1)
            counts["kept_views"] += len(kept)
            counts["panoramas"] += 1
            asked = [j for j, v in enumerate(kept) if v not in set(nav)]
            counts["lookups"] += len(asked)
            if feats and asked:
                earlier = torch.stack(feats)
                best = (f[asked] @ earlier.T).max(1).values
                adjacent = set(graph.neighbours(vp))
                for i, j in enumerate(asked):
                    v = int(kept[j])
                    counts["revisit"] += (vp, v) in seen
                    same_dir = [where[(a, v)] for a in adjacent if (a, v) in where]
                    if same_dir and float((earlier[same_dir] @ f[j]).max()) >= 0.95:
                        counts["same_direction_adjacent_0.95"] += 1
                    for t in ORACLE:
                        counts[f"oracle_{t}"] += bool(best[i] >= t)
            for j, v in enumerate(kept):
                if (vp, int(v)) not in where:
                    where[(vp, int(v))] = len(feats)
                    feats.append(f[j])
                seen.add((vp, int(v)))
    return counts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--trajectories", action="append", required=True,
                   help="episodes.jsonl of an `avln eval --methods base` run (repeatable)")
    p.add_argument("--label", default="base")
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--designs", default="honest,paper", help="real caches measured on the same trajectories")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    trajs = read_trajectories(args.trajectories, args.label)[: args.limit]
    ev = Evaluator(EvalConfig(args.world, split="val_seen", limit=1), progress=False)
    view_gmacs = AdaptivePanoramaEncoder(ev.vit).cost.full_view_macs("paper") / 1e9
    c = ceiling(ev, trajs, args.k)
    n = len(trajs)
    base = 36 * c["panoramas"] * view_gmacs / n
    kext = c["kept_views"] * view_gmacs / n
    rows = {}
    for name in ("revisit", "same_direction_adjacent_0.95", *(f"oracle_{t}" for t in ORACLE)):
        saved = c[name] * view_gmacs / n
        rows[name] = {"share_of_lookups": c[name] / c["lookups"], "GMACs_saved_per_trajectory": saved,
                      "kext_plus_cache_GMACs": kext - saved, "reduction_vs_base": base / (kext - saved)}
    caches = {}
    for spec in filter(None, args.designs.split(",")):
        name, cfg = parse_design(spec)
        r = run_design(ev, cfg, trajs, args.k)
        saved = (r["hits"] * view_gmacs - r["overhead_macs_per_lookup"] * r["lookups"] / 1e9) / n
        caches[name] = {**{k: r[k] for k in ("hit_rate", "lookups", "hits", "fidelity_median", "fidelity_p10",
                                             "share_fidelity_ge_0.9", "provenance")},
                        "threshold": cfg.threshold, "GMACs_saved_per_trajectory": saved,
                        "kext_plus_cache_GMACs": kext - saved, "reduction_vs_base": base / (kext - saved)}
    report = {"world": args.world, "trajectories": args.trajectories, "episodes": n, "k": args.k,
              "lookups": c["lookups"], "panoramas": c["panoramas"], "view_GMACs": view_gmacs,
              "base_GMACs_per_trajectory": base, "kext_GMACs_per_trajectory": kext,
              "kext_reduction_vs_base": base / kext, "ceiling": rows, "caches": caches, "seconds": time.time() - t0}
    print(f"{n} trajectories, {c['lookups']} lookups; base {base:.1f} GMACs, kext {kext:.1f} ({base / kext:.2f}x)")
    for name, r in rows.items():
        print(f"  {name:30s} {r['share_of_lookups']:.3f} of lookups, saves {r['GMACs_saved_per_trajectory']:.2f} "
              f"GMACs/traj -> {r['reduction_vs_base']:.2f}x")
    for name, r in caches.items():
        print(f"  cache {name:24s} hit {r['hit_rate']:.3f}, fidelity median {r['fidelity_median']}, "
              f"p10 {r['fidelity_p10']}, saves {r['GMACs_saved_per_trajectory']:.2f} GMACs/traj -> "
              f"{r['reduction_vs_base']:.2f}x")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
