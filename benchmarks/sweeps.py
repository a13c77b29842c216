"""Several ``avln eval`` runs in one process, sharing one Evaluator (one agent, one panorama cache, one lazy
feature bank) where they evaluate the same world / split / agent: on the 1092-instruction val_unseen split
the bank's ViT passes are ~5 minutes of every run, paid here once.

Each argument is one ``avln eval`` command line without ``avln eval`` (quoted); every run writes exactly
the report that command writes (bank replay is deterministic: the same setting gives the same episodes in
any order, tested by tests/test_evaluation.py), and its markdown table goes to stdout::

    OMP_NUM_THREADS=1 python benchmarks/sweeps.py --threads 1 \
        "--world worlds/default --methods base,kext --k 1..6 --json benchmarks/results/eval_k_sweep.json" \
        "--world worlds/default --methods base,mue --mue-threshold 0.9,0.99 --json benchmarks/results/eval_mue_sweep.json"
"""

from __future__ import annotations

import argparse
import copy
import shlex
import sys
import time
from dataclasses import asdict, replace

import torch

from avln.commands.eval import add_eval_arguments, build_config, image_transform
from avln.evaluation import Evaluator, markdown_table, write_report

#: EvalConfig fields a shared Evaluator is built from; runs that differ only in the others share one
SHARED = ("world_dir", "split", "dataset", "limit", "checkpoint", "seed", "agent", "source", "agent_options",
          "source_options", "max_steps", "backend", "device")


def _same_features(a, b) -> bool:
    """Two configs whose feature banks are interchangeable (a viewpoint's features depend on these only)."""
    fields = ("world_dir", "checkpoint", "agent", "source", "agent_options", "source_options", "backend", "device")
    return all(getattr(a, f) == getattr(b, f) for f in fields)


def _key(cfg) -> str:
    d = asdict(cfg)
    return repr([d[f] for f in SHARED])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("runs", nargs="+", help="quoted `avln eval` argument strings, each with --json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    parser = argparse.ArgumentParser(prog="avln eval")
    add_eval_arguments(parser)
    parsed = [parser.parse_args(shlex.split(r)) for r in args.runs]
    for r, a in zip(args.runs, parsed):
        if not a.out:
            ap.error(f"run {r!r} has no --json")
        if a.continuous or image_transform(a) is not None:
            ap.error(f"run {r!r}: continuous and corrupted runs are not shared; use avln eval")
        if getattr(a, "procs", 1) != 1 or getattr(a, "resume", False):
            ap.error(f"run {r!r}: --procs / --resume are avln eval's (this script runs one process, no partial log)")
    evaluators: dict[str, Evaluator] = {}
    for text, a in zip(args.runs, parsed):
        cfg = build_config(a)
        key = _key(cfg)
        t0 = time.perf_counter()
        if key not in evaluators:
            ev = Evaluator(replace(cfg, use_bank=True))  # the bank is lazy: free if unused
            donor = next((e for e in evaluators.values() if _same_features(e.cfg, cfg)), None)
            if donor is not None and donor.bank is not None and ev.bank is not None:
                # same world and agent, another split or task: the same viewpoints have the same features
                ev.bank, ev._panos = donor.bank, donor._panos
            evaluators[key] = ev
        ev = copy.copy(evaluators[key])
        ev.cfg = replace(evaluators[key].cfg, methods=cfg.methods, params=cfg.params, sweeps=cfg.sweeps,
                         use_bank=cfg.use_bank, timing=cfg.timing)
        if not cfg.use_bank:
            ev.bank = None
        report = ev.run()
        report["command"] = "avln eval " + text
        print(f"## avln eval {text}  ({time.perf_counter() - t0:.0f} s)\n")
        print(markdown_table(report))
        paths = write_report(report, a.out)
        print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
