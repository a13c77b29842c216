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
from pathlib import Path

import torch

from avln.commands.eval import add_eval_arguments, build_config, image_transform
from avln.bank import FeatureBank, vit_fingerprint
from avln.evaluation import Evaluator, markdown_table, write_report

#: EvalConfig fields a shared Evaluator is built from; runs that differ only in the others share one
SHARED = ("world_dir", "split", "dataset", "limit", "checkpoint", "seed", "agent", "source", "agent_options",
          "source_options", "max_steps", "backend", "device")


def _same_features(a: Evaluator, b: Evaluator) -> bool:
    """Two evaluators whose feature banks are interchangeable: the same panoramas (world, source, backend,
    device) through the same backbone weights (by fingerprint) and preprocessing, whichever agent or
    checkpoint holds them (the task fine-tunes and the DUET-like agent carry the reference ViT)."""
    fields = ("world_dir", "source", "source_options", "backend", "device")
    if not all(getattr(a.cfg, f) == getattr(b.cfg, f) for f in fields):
        return False
    if a.vit is None or b.vit is None or a.bundle.preprocess is not b.bundle.preprocess:
        return False
    return _fingerprint(a) == _fingerprint(b)


def _fingerprint(ev: Evaluator) -> str:
    if not hasattr(ev, "_vit_fingerprint"):
        ev._vit_fingerprint = vit_fingerprint(ev.vit)
    return ev._vit_fingerprint


def _load_bank(path: Path, ev: Evaluator) -> bool:
    """Give ``ev`` the saved bank at ``path`` (still lazy for viewpoints it lacks) if ``path`` holds one made
    by the same backbone; a bank of another model is refused, never reused."""
    if not path.is_file() or ev.bank is None:
        return False
    saved = FeatureBank.load(path)
    if saved.source != _fingerprint(ev):
        raise SystemExit(f"--bank {path}: made by another backbone (fingerprint {saved.source[:12] or 'none'}, "
                         f"this run's {_fingerprint(ev)[:12]}); remove it or pass another file")
    saved.encode = ev.bank.encode
    ev.bank = saved
    return True


def _key(cfg) -> str:
    d = asdict(cfg)
    return repr([d[f] for f in SHARED])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bank", type=Path, default=None,
                    help="HDF5 replay bank kept across processes: loaded first where its backbone fingerprint matches "
                         "the runs', saved (with the viewpoints encoded here) after every run")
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
            donor = next((e for e in evaluators.values() if _same_features(e, ev)), None)
            if donor is not None and donor.bank is not None and ev.bank is not None:
                # same panoramas and backbone, another split, task or agent: the same features
                ev.bank, ev._panos = donor.bank, donor._panos
            elif args.bank is not None and _load_bank(args.bank, ev):
                print(f"loaded {len(ev.bank)} viewpoints from {args.bank}", file=sys.stderr, flush=True)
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
        if args.bank is not None and ev.bank is not None and (not args.bank.is_file() or _load_ok(args.bank, ev)):
            ev.bank.source = _fingerprint(ev)
            ev.bank.save(args.bank)
    return 0


def _load_ok(path: Path, ev: Evaluator) -> bool:
    """Whether the bank file at ``path`` may be overwritten by ``ev``'s (it was made by the same backbone)."""
    import h5py

    with h5py.File(path, "r") as f:
        return str(f.attrs.get("source", "")) == _fingerprint(ev)


if __name__ == "__main__":
    raise SystemExit(main())
