"""Encoder wall time per panorama, methods interleaved panorama by panorama, along ground-truth paths.

    python benchmarks/encoder_timing_paths.py --world worlds/default --limit 40 --repeats 2 [--lsh-cache honest,paper]

`avln eval --online` runs one method after another, so its per-method wall times carry the machine's
drift; here every panorama of every path is encoded by each method in turn (order alternating), with the
LSH caches reset per episode, so the ratios are side by side. Agent time is not included. Each method's
ms/panorama and wall speedup are given as the mean over repeats with [min, max] of the per-repeat values,
beside its MACs reduction (the same every repeat) and the wall speedup as a share of it.

Beside each method's total, the time of each overhead the MACs barely show (ms/panorama): the cache's
hashing (``keys_for``), lookups and inserts, the exit checks after each block, and token merging (matching
and merging). They are timed by thin wrappers around those calls in the very passes that are timed
(about a microsecond per call, the same for every method).

``--previous COMMIT`` runs the methods also with another version of the package, as ``NAME[prev]``, in
the same process and interleaved with the others: a copy of this package whose ``--previous-files``
(paths under ``src/avln``; default: every file that differs) are taken from ``COMMIT``. A before/after
comparison of a change is then side by side, with the same machine state, base and panoramas.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

import avln
from avln.agent import load_reference
from avln.agent.data import load_items, open_store
from avln.cli_common import DEFAULT_WORLD
from avln.encoder import AdaptivePanoramaEncoder
from avln.evaluation import MethodParams, method_config, method_mechanisms
from avln.graph import load_graph
from avln.models.vit import create_model

OVERHEADS = ("hash", "lookup", "insert", "exit check", "merge")
PREVIOUS_PACKAGE = "avln_prev"


class Overheads:
    """Seconds spent in each overhead, per method: wrappers add to the method whose panorama is encoding."""

    def __init__(self) -> None:
        self.current = ""
        self.seconds: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))

    def wrap(self, owner: object, name: str, label: str) -> None:
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[self.current][label] += time.perf_counter() - t0

        setattr(owner, name, timed)

    def instrument(self, pkg: str) -> None:
        """Wrap the overheads' calls of package ``pkg`` (this one, or the previous version's copy)."""
        lsh = importlib.import_module(f"{pkg}.mechanisms.lsh")
        vit = importlib.import_module(f"{pkg}.models.vit")
        tome = importlib.import_module(f"{pkg}.models.tome_patch")
        for name, label in (("keys_for", "hash"), ("lookup_many", "lookup"), ("insert", "insert")):
            self.wrap(lsh.LSHCache, name, label)
        if hasattr(vit.EarlyExitMixin, "_exit_check"):
            self.wrap(vit.EarlyExitMixin, "_exit_check", "exit check")
        else:  # a version whose loop computes the similarity, then the mask, inline
            for cls in (vit.EarlyExitMixin, tome.ToMeMixin):
                if "_exit_similarity" in cls.__dict__:
                    self.wrap(cls, "_exit_similarity", "exit check")
            self.wrap(vit, "exit_mask", "exit check")
        for name in ("bipartite_soft_matching", "merge_tokens"):
            self.wrap(tome, name, "merge")


def previous_package(commit: str, files: list[str] | None, into: Path) -> ModuleType:
    """This package copied to ``into``/avln_prev with ``files`` (under src/avln; None: all that differ) as
    they are at ``commit``, imported under that name (its imports are relative, so it is self-contained)."""
    here = Path(avln.__file__).resolve().parent
    repo = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=here, capture_output=True, text=True,
                          check=True).stdout.strip()
    rel = here.relative_to(repo).as_posix()
    if files is None:
        out = subprocess.run(["git", "diff", "--name-only", commit, "--", rel], cwd=repo, capture_output=True,
                             text=True, check=True).stdout.split()
        files = [f[len(rel) + 1:] for f in out]
    root = into / PREVIOUS_PACKAGE
    shutil.copytree(here, root, ignore=shutil.ignore_patterns("__pycache__"))
    for f in files:
        shown = subprocess.run(["git", "show", f"{commit}:{rel}/{f}"], cwd=repo, capture_output=True)
        if shown.returncode:  # a file the commit did not have
            (root / f).unlink(missing_ok=True)
        else:
            (root / f).write_bytes(shown.stdout)
    sys.path.insert(0, str(into))
    return importlib.import_module(PREVIOUS_PACKAGE)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default=DEFAULT_WORLD)
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--methods", default="base,kext,kext+thresholds,kext+lsh,all")
    p.add_argument("--limit", type=int, default=40, help="first N instructions")
    p.add_argument("--max-panoramas", type=int, default=None, help="stop each repeat after this many panoramas")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--model", default="reference",
                   help="reference (the shipped agent's ViT) or a model name of avln bench encoder (vit-b16, ...): "
                        "seeded random weights, the world's views scaled up to its input size by pixel repetition")
    p.add_argument("--json", default=None)
    p.add_argument("--lsh-cache", default="honest",
                   help="comma list of cache designs (honest, paper) for the cached methods; several give NAME[design] rows")
    p.add_argument("--reference-lsh", action="store_true",
                   help="also run each cached method with the slow reference lookup loop, as NAME[ref]")
    p.add_argument("--previous", default=None, metavar="COMMIT",
                   help="also run the methods with the package as it was at COMMIT (see --previous-files), as NAME[prev]")
    p.add_argument("--previous-files", default=None,
                   help="comma list of files under src/avln taken from COMMIT (default: every file that differs)")
    p.add_argument("--previous-methods", default=None,
                   help="comma list of the rows (as named in the table) that also run as NAME[prev] (default: all but the first)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    if args.model == "reference":
        vit = load_reference().vit
    else:
        torch.manual_seed(0)
        vit = create_model(args.model).eval()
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
    overheads = Overheads()
    overheads.instrument("avln")
    encoders = {n: AdaptivePanoramaEncoder(vit, method_config(*params[n])) for n in names}
    if args.reference_lsh:  # the same decisions, one entry at a time: the cost of the loop, side by side
        for n in [n for n in names if encoders[n].cache is not None]:
            enc = AdaptivePanoramaEncoder(vit, method_config(*params[n]))
            enc.cache.lookup_many = enc.cache._lookup_many_reference
            overheads.wrap(enc.cache, "lookup_many", "lookup")
            encoders[f"{n}[ref]"] = enc
            names.append(f"{n}[ref]")
    if args.previous:
        files = None if args.previous_files is None else [f.strip() for f in args.previous_files.split(",") if f.strip()]
        prev = previous_package(args.previous, files, Path(tempfile.mkdtemp(prefix="avln_prev_")))
        overheads.instrument(PREVIOUS_PACKAGE)
        pvit_mod = importlib.import_module(f"{PREVIOUS_PACKAGE}.models.vit")
        pev = importlib.import_module(f"{PREVIOUS_PACKAGE}.evaluation")
        pvit = pvit_mod.VisionTransformer(pvit_mod.ViTConfig(**asdict(vit.cfg))).eval()
        pvit.load_state_dict(vit.state_dict())
        penc = importlib.import_module(f"{PREVIOUS_PACKAGE}.encoder")
        chosen = (names[1:] if args.previous_methods is None
                  else [m.strip() for m in args.previous_methods.split(",") if m.strip()])
        for n in chosen:
            m, mp = params[n]
            encoders[f"{n}[prev]"] = penc.AdaptivePanoramaEncoder(pvit, pev.method_config(m, pev.MethodParams(**asdict(mp))))
            names.append(f"{n}[prev]")
        print(f"previous: {prev.__file__} ({args.previous}; files: {files or 'all that differ'})")
    seconds = {n: [0.0] * args.repeats for n in names}  # per repeat
    over = {n: [dict.fromkeys(OVERHEADS, 0.0) for _ in range(args.repeats)] for n in names}
    macs = {n: 0 for n in names}  # first repeat (every repeat makes the same decisions)
    load_per_repeat = []
    panoramas = 0
    with torch.no_grad():
        for rep in range(args.repeats):
            panoramas_in_repeat = 0
            for it in items:
                graph = load_graph(f"{args.world}/connectivity", it.scan)
                for enc in encoders.values():
                    enc.reset_episode()
                for vp in it.path[: None if args.max_panoramas is None else args.max_panoramas - panoramas_in_repeat]:
                    images = store.panorama(it.scan, vp)
                    scale = vit.cfg.img_size // images.shape[1]
                    if scale > 1:
                        images = np.repeat(np.repeat(images, scale, 1), scale, 2)
                    nav = graph.navigable_views(vp)
                    for n in names if panoramas % 2 == 0 else names[::-1]:
                        overheads.current = n
                        t0 = time.perf_counter()
                        result = encoders[n].encode(images, nav)
                        seconds[n][rep] += time.perf_counter() - t0
                        if rep == 0:
                            macs[n] += encoders[n].macs(result)
                    panoramas += 1
                    panoramas_in_repeat += 1
            for n in names:
                over[n][rep] = {k: overheads.seconds[n][k] - sum(o[k] for o in over[n][:rep]) for k in OVERHEADS}
            load_per_repeat.append(os.getloadavg())
    per_repeat = panoramas // args.repeats
    ms = {n: [1000 * s / per_repeat for s in seconds[n]] for n in names}
    over_ms = {n: {k: float(np.mean([1000 * o[k] / per_repeat for o in over[n]])) for k in OVERHEADS} for n in names}
    speedups = {n: [r / m for r, m in zip(ms[names[0]], ms[n])] for n in names}  # paired within a repeat
    reduction = {n: macs[names[0]] / macs[n] for n in names}

    def interval(xs: list[float], fmt: str) -> str:
        return f"{np.mean(xs):{fmt}} [{min(xs):{fmt}}, {max(xs):{fmt}}]"

    loads = [load_start, *load_per_repeat]
    print(f"{per_repeat} panoramas x {args.repeats} repeats; mean [min, max] over repeats; load average "
          f"(1, 5, 15 min) at the start and after each repeat: {'; '.join(', '.join(f'{x:.2f}' for x in l) for l in loads)}\n")
    print(f"| method | encoder ms/panorama | wall speedup vs {names[0]} | MACs reduction | wall / MACs | "
          + " | ".join(f"{k} ms" for k in OVERHEADS) + " |\n|" + "---|" * (5 + len(OVERHEADS)))
    for n in names:
        share = [s / reduction[n] for s in speedups[n]]
        print(f"| {n} | {interval(ms[n], '.1f')} | {interval(speedups[n], '.2f')}x | {reduction[n]:.2f}x | "
              f"{interval(share, '.2f')} | " + " | ".join(f"{over_ms[n][k]:.2f}" for k in OVERHEADS) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": vars(args), "panoramas": panoramas, "load_average": loads,
                       "ms_per_panorama": {n: float(np.mean(v)) for n, v in ms.items()},
                       "ms_per_panorama_per_repeat": ms, "wall_speedup_per_repeat": speedups,
                       "overhead_ms_per_panorama": over_ms,
                       "wall_over_macs": {n: float(np.mean(speedups[n])) / reduction[n] for n in names},
                       "macs_per_panorama": {n: m / per_repeat for n, m in macs.items()}, "macs_reduction": reduction},
                      f, indent=1)


if __name__ == "__main__":
    main()
