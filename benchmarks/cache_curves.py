"""Fidelity and hit-rate curves of LSH cache designs on the TRAIN houses, to pick their thresholds.

    OMP_NUM_THREADS=1 python benchmarks/cache_curves.py --world worlds/default \
        --trajectories /tmp/base_val_seen.episodes.jsonl --json benchmarks/results/cache_curves.json

Trajectories: the unique ground-truth paths of the ``train`` split (they never revisit a viewpoint) and,
with ``--trajectories``, the base agent's trajectories from an ``avln eval --methods base --split val_seen
--json X`` run (``X.episodes.jsonl``; val_seen is on the train houses, and the agent revisits viewpoints).
Held-out (val_unseen) houses are refused: thresholds are picked here, not on the houses they are judged on.

For every design (``paper``, ``honest``, or a design with overrides such as ``honest:colour=0`` or
``honest:colour=0/metric=ssim``) and threshold, every trajectory is encoded as ``kext+lsh`` does (k-extension k,
the episode's cache, bank replay of the reference agent's ViT) and every hit's fidelity is measured: the
cosine between the served embedding and the view's own (the harness's ``hit_fidelity``). Each design runs
twice: with its hash (the real cache) and with every entry a candidate (``bits=1, probe_radius=1``: the
verification alone, what the hash can at most find). Beside the curves, ``pairs``: for each looked-up view,
the most similar earlier kept view of its episode (what an exhaustive cache would serve), its similarity and
the cosine of the two views' embeddings, binned by similarity.

Writes JSON and a PNG (hit rate, fidelity median and 10th percentile vs threshold; fidelity of the best
match vs its similarity). ``suggested_threshold`` names, per design, the lowest threshold of the grid whose hits
reach fidelity median >= 0.95 and 10th percentile >= 0.9 with the hash; ``suggested_threshold_non_revisit``
the lowest whose non-revisit hits alone reach it (revisits are exact and dominate the hits of agent
trajectories, so the overall figure says little about what the verification lets through).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from avln.cli_common import DEFAULT_WORLD
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.evaluation import EvalConfig, Evaluator
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import LSHCache, LSHConfig

TARGET = {"median": 0.95, "p10": 0.9}


def parse_design(spec: str) -> tuple[str, LSHConfig]:
    """``honest`` or ``honest:colour=0/thumbnail=24``: a preset with field overrides (``/``-separated; the
    ``--designs`` list is comma-separated)."""
    name, _, rest = spec.partition(":")
    over: dict = {}
    for part in filter(None, rest.split("/")):
        k, _, v = part.partition("=")
        field_type = type(getattr(LSHConfig(), k))
        over[k] = (v not in ("0", "false", "False")) if field_type is bool else field_type(v)
    return spec, LSHConfig.preset(name, **over)


def world_splits(world: str) -> dict[str, list[str]]:
    return json.loads((Path(world) / "world.json").read_text())["splits"]


def load_trajectories(ev: Evaluator, world: str, jsonl: list[str], label: str, allow_held_out: bool
                      ) -> list[tuple[str, str, list[str]]]:
    """(source, scan, viewpoints) of every train ground-truth path (unique) and every agent trajectory."""
    from avln.datasets import load_dataset

    train = set(world_splits(world)["train"])
    out, seen = [], set()
    for it in load_dataset("r2r", "train", world):
        if (it.scan, it.path) not in seen:
            seen.add((it.scan, it.path))
            out.append(("gt_train", it.scan, list(it.path)))
    for path in jsonl:
        for line in Path(path).read_text().splitlines():
            row = json.loads(line)
            if row.get("label", "base") != label:
                continue
            if row["scan"] not in train and not allow_held_out:
                raise SystemExit(f"{path}: {row['scan']} is not a train house; thresholds are picked on train houses "
                                 "(--allow-held-out to override)")
            out.append(("agent", row["scan"], list(row["trajectory"])))
    return out


def run_design(ev: Evaluator, cfg: LSHConfig, trajs, k: int) -> dict:
    """Encode every trajectory with kext(k)+lsh(cfg) from the bank; hits' fidelity, provenance, MACs."""
    enc = AdaptivePanoramaEncoder(ev.vit, AdaptiveConfig(kext=KExtConfig(k), lsh=cfg), ev.bundle.preprocess)
    fid: list[float] = []
    fid_new: list[float] = []  # hits that are not revisits: what the verification really decides
    prov = {"same_view_revisit": 0, "same_direction_adjacent": 0, "other": 0}
    by_source: dict[str, list[int]] = {}
    overhead = 0
    for source, scan, vps in trajs:
        graph = ev.graph(scan)
        cache = enc.new_cache()
        seen: dict[int, tuple[str, int]] = {}
        for vp in vps:
            images, entry = ev.panorama(scan, vp), ev.bank.get(scan, vp)
            res = enc.encode(images, graph.navigable_views(vp), bank=entry, cache=cache)
            overhead += res.overhead_macs
            hits = np.flatnonzero(res.status == ViewStatus.CACHED)
            if len(hits):
                step_fid = enc.served_fidelity(res, images, entry)[hits].tolist()
                fid += step_fid
                adjacent = set(graph.neighbours(vp))
                for v, f in zip(hits, step_fid):
                    src_vp, src_view = seen.get(int(res.hit_ids[v]), (None, -1))
                    name = ("same_view_revisit" if src_view == v and src_vp == vp else
                            "same_direction_adjacent" if src_view == v and src_vp in adjacent else "other")
                    prov[name] += 1
                    if name != "same_view_revisit":
                        fid_new.append(f)
            for v in np.flatnonzero(res.entry_ids >= 0):
                seen[int(res.entry_ids[v])] = (vp, int(v))
        s = by_source.setdefault(source, [0, 0])
        s[0] += cache.stats.lookups
        s[1] += cache.stats.hits
        enc.absorb_stats(cache)
    st = enc.cache.stats
    f, g = np.array(fid), np.array(fid_new)
    return {
        "lookups": st.lookups, "hits": st.hits, "hit_rate": st.hit_rate,
        "hit_rate_by_source": {k: h / l if l else None for k, (l, h) in by_source.items()},
        "fidelity_median": float(np.median(f)) if len(f) else None,
        "fidelity_p10": float(np.percentile(f, 10)) if len(f) else None,
        "share_fidelity_ge_0.9": float((f >= 0.9).mean()) if len(f) else None,
        "non_revisit_hits": len(g),
        "non_revisit_fidelity_median": float(np.median(g)) if len(g) else None,
        "non_revisit_fidelity_p10": float(np.percentile(g, 10)) if len(g) else None,
        "provenance": {k: v / max(st.hits, 1) for k, v in prov.items()},
        "overhead_macs_per_lookup": overhead / max(st.lookups, 1),
    }


def best_pairs(ev: Evaluator, cfg: LSHConfig, trajs, k: int) -> dict:
    """Per looked-up view: the most similar earlier kept view of the episode (exhaustively), binned."""
    from avln.mechanisms.kext import kext_keep

    sims, coss = [], []
    probe_cache = LSHCache(replace(cfg, bits=1, probe_radius=1))
    for _, scan, vps in trajs:
        graph = ev.graph(scan)
        probes: list[torch.Tensor] = []
        feats: list[torch.Tensor] = []
        for vp in vps:
            images, entry = ev.panorama(scan, vp), ev.bank.get(scan, vp)
            nav = graph.navigable_views(vp)
            kept = np.flatnonzero(kext_keep(nav, k))
            _, flat = probe_cache.keys_for(images[kept])
            p = [probe_cache.probe_for(flat[j], images.shape[1:]) for j in range(len(kept))]
            f = torch.nn.functional.normalize(entry.features[torch.from_numpy(kept), -1].float(), dim=1)
            asked = [j for j, v in enumerate(kept) if v not in set(nav)]
            if probes and asked:
                cache = LSHCache(replace(cfg, bits=1, probe_radius=1))
                for q in probes:
                    cache.insert(0, q, torch.zeros(1))
                sim = cache._similarities(list(cache.entries), [p[j] for j in asked])  # (asked, earlier)
                best, arg = sim.max(1)
                emb = torch.stack(feats)
                cos = (f[torch.tensor(asked)] * emb[arg]).sum(1)
                sims += best.tolist()
                coss += cos.tolist()
            probes += p
            feats += list(f)
    s, c = np.array(sims), np.array(coss)
    edges = np.round(np.arange(-1.0, 1.0001, 0.05), 2)
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (s > lo) & (s <= hi)
        if sel.sum():
            bins.append({"sim_low": float(lo), "sim_high": float(hi), "n": int(sel.sum()),
                         "cosine_median": float(np.median(c[sel])), "cosine_p10": float(np.percentile(c[sel], 10)),
                         "share_cosine_ge_0.9": float((c[sel] >= 0.9).mean())})
    return {"queries": len(s), "bins": bins}


def suggest(curve: dict, prefix: str = "") -> float | None:
    """Lowest threshold whose hits (``prefix="non_revisit_"``: whose hits that are not revisits) reach the
    target; the honest design's threshold is the lowest that meets both."""
    for t in sorted(curve, key=float):
        r = curve[t]
        med, p10 = r.get(prefix + "fidelity_median"), r.get(prefix + "fidelity_p10")
        if med is not None and med >= TARGET["median"] and p10 >= TARGET["p10"]:
            return float(t)
    return None


def plot(report: dict, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(21, 4.8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, d) in enumerate(report["designs"].items()):
        col = colours[i % len(colours)]
        for kind, style in (("hash", "-"), ("no_hash", ":")):
            curve = d[kind]
            if not curve:
                continue
            ts = sorted(curve, key=float)
            x = [float(t) for t in ts]
            axes[0].plot(x, [curve[t]["hit_rate"] for t in ts], style, color=col, marker="o", ms=3,
                         label=f"{name}" + (" (every entry a candidate)" if kind == "no_hash" else ""))
            if kind == "hash":
                med = [curve[t]["fidelity_median"] for t in ts]
                p10 = [curve[t]["fidelity_p10"] for t in ts]
                axes[1].plot(x, [np.nan if v is None else v for v in med], "-", color=col, marker="o", ms=3,
                             label=f"{name} median")
                axes[1].plot(x, [np.nan if v is None else v for v in p10], "--", color=col, marker="v", ms=3,
                             label=f"{name} p10")
                for key, ls in (("median", "-"), ("p10", "--")):
                    vals = [curve[t].get(f"non_revisit_fidelity_{key}") for t in ts]
                    axes[3].plot(x, [np.nan if v is None else v for v in vals], ls, color=col, marker="o", ms=3,
                                 label=f"{name} {key}")
        bins = [b for b in d["pairs"]["bins"] if b["n"] >= 20]  # enough pairs for a 10th percentile
        mid = [(b["sim_low"] + b["sim_high"]) / 2 for b in bins]
        axes[2].plot(mid, [b["cosine_median"] for b in bins], "-", color=col, label=f"{name} median")
        axes[2].plot(mid, [b["cosine_p10"] for b in bins], "--", color=col, label=f"{name} p10")
    axes[0].set(xlabel="threshold", ylabel="hit rate (hits / lookups)", title="hit rate (train houses)")
    axes[1].axhline(TARGET["median"], color="grey", lw=0.8)
    axes[1].axhline(TARGET["p10"], color="grey", lw=0.8, ls="--")
    axes[1].set(xlabel="threshold", ylabel="hit fidelity (cosine served vs own)", title="fidelity of hits",
                ylim=(0.3, 1.01))
    axes[2].set(xlabel="similarity of the best earlier view", ylabel="embedding cosine",
                title="best match: similarity vs embedding cosine (bins >= 20 pairs)", ylim=(0.0, 1.01))
    axes[3].axhline(TARGET["median"], color="grey", lw=0.8)
    axes[3].axhline(TARGET["p10"], color="grey", lw=0.8, ls="--")
    axes[3].set(xlabel="threshold", ylabel="hit fidelity", title="fidelity of hits that are not revisits",
                ylim=(0.3, 1.01))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def write(report: dict, t0: float, path: str) -> None:
    report["seconds"] = time.time() - t0
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    plot(report, out.with_suffix(".png"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--trajectories", action="append", default=[],
                   help="episodes.jsonl of an `avln eval --methods base` run on train houses (repeatable)")
    p.add_argument("--label", default="base", help="which method's rows of --trajectories")
    p.add_argument("--designs", default="honest,honest:colour=0,honest:colour=0/probe_radius=1,"
                                        "honest:colour=0/thumbnail=24,honest:colour=0/metric=ssim,paper")
    p.add_argument("--thresholds", default="0.5,0.6,0.7,0.8,0.85,0.9,0.93,0.95,0.97,0.98,0.99")
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--limit", type=int, default=None, help="first N trajectories only")
    p.add_argument("--no-gt", action="store_true", help="agent trajectories only")
    p.add_argument("--allow-held-out", action="store_true")
    p.add_argument("--reuse", default=None,
                   help="an earlier report: designs with the same config, k, thresholds and trajectories are copied "
                        "from it (the runs are deterministic) instead of run again")
    p.add_argument("--no-hash", choices=["all", "thumbnail", "none"], default="thumbnail",
                   help="which designs also run with every entry a candidate (raw-RGB ones are slow)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default="benchmarks/results/cache_curves.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    ev = Evaluator(EvalConfig(args.world, split="val_seen", limit=1), progress=False)
    trajs = load_trajectories(ev, args.world, args.trajectories, args.label, args.allow_held_out)
    if args.no_gt:
        trajs = [t for t in trajs if t[0] != "gt_train"]
    trajs = trajs[: args.limit] if args.limit else trajs
    thresholds = [float(t) for t in args.thresholds.split(",")]
    report: dict = {"world": args.world, "k": args.k, "trajectories": {s: sum(t[0] == s for t in trajs)
                                                                       for s in ("gt_train", "agent")},
                    "panoramas": sum(len(t[2]) for t in trajs), "trajectory_files": args.trajectories,
                    "target": TARGET, "designs": {}}
    old = json.loads(Path(args.reuse).read_text()) if args.reuse else None
    same_run = old is not None and (old["k"], old["trajectories"], old["panoramas"]) == (
        args.k, report["trajectories"], report["panoramas"])
    for spec in filter(None, args.designs.split(",")):
        name, cfg = parse_design(spec)
        mine = {k: v for k, v in json.loads(json.dumps(asdict(cfg))).items() if k != "threshold"}  # swept
        prior = next((d for d in old["designs"].values()
                      if {k: v for k, v in d["config"].items() if k != "threshold"} == mine
                      and set(map(float, d["hash"])) == set(thresholds)), None) if same_run else None
        if prior is not None:
            report["designs"][name] = {**prior, "config": asdict(cfg), "reused_from": args.reuse,
                                       "suggested_threshold": suggest(prior["hash"]),
                                       "suggested_threshold_non_revisit": suggest(prior["hash"], "non_revisit_")}
            print(f"{name}: reused from {args.reuse}")
            continue
        d: dict = {"config": asdict(cfg), "hash": {}, "no_hash": {}}
        for t in thresholds:
            d["hash"][str(t)] = run_design(ev, replace(cfg, threshold=t), trajs, args.k)
            if args.no_hash == "all" or (args.no_hash == "thumbnail" and cfg.key == "thumbnail"):
                d["no_hash"][str(t)] = run_design(ev, replace(cfg, threshold=t, bits=1, probe_radius=1), trajs, args.k)
            r = d["hash"][str(t)]
            nh = d["no_hash"].get(str(t), {}).get("hit_rate", float("nan"))
            nan = float("nan")
            print(f"{name:24s} t={t:.2f} hit {r['hit_rate']:.3f} (no hash {nh:.3f}) "
                  f"fid med {r['fidelity_median'] or nan:.3f} p10 {r['fidelity_p10'] or nan:.3f}; "
                  f"{r['non_revisit_hits']} non-revisit hits: med {r['non_revisit_fidelity_median'] or nan:.3f} "
                  f"p10 {r['non_revisit_fidelity_p10'] or nan:.3f}  [{time.time() - t0:.0f}s]", flush=True)
        d["pairs"] = best_pairs(ev, cfg, trajs, args.k)
        d["suggested_threshold"] = suggest(d["hash"])
        d["suggested_threshold_non_revisit"] = suggest(d["hash"], "non_revisit_")
        report["designs"][name] = d
        write(report, t0, args.json)  # after every design: a long run keeps what it has done
    write(report, t0, args.json)
    print(f"wrote {args.json} and {Path(args.json).with_suffix('.png')}")


if __name__ == "__main__":
    main()
