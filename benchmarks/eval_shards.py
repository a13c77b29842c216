"""CPU seconds of each rank's share of ``avln eval --procs N``, every share run alone in this process.

On a machine whose cores other jobs keep busy, the wall time of ``--procs N`` says little about what N
ranks would take with a core each; the CPU time of the busiest rank (its start plus its share of the
episodes, with its own lazy feature bank) does, and is what this prints, beside one process's::

    OMP_NUM_THREADS=1 python benchmarks/eval_shards.py --procs 2 -- --world worlds/default --methods base,kext --limit 100

Each share runs in a fresh process (``subprocess``), as a rank would, so banks and caches start empty.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def one_share(rank: int, world: int, eval_args: list[str]) -> dict:
    """Start (process CPU seconds to a loaded Evaluator) and work (its share of every method)."""
    t0 = time.process_time()
    import torch

    torch.set_num_threads(1)
    from avln.commands.eval import add_eval_arguments, build_config
    from avln.distributed import Group
    from avln.evaluation import Evaluator, expand_runs

    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    cfg = build_config(parser.parse_args(eval_args))
    ev = Evaluator(cfg, progress=False)
    start = time.process_time() - t0
    ev.items = Group(rank, world).shard(ev.items)
    t1 = time.process_time()
    for name, params in expand_runs(cfg.methods, cfg.params, cfg.sweeps):
        ev.evaluate(name, params, online=ev.bank is None)
    return {"rank": rank, "world": world, "episodes": len(ev.items), "start_cpu_s": round(start, 2),
            "work_cpu_s": round(time.process_time() - t1, 2),
            "bank_viewpoints": None if ev.bank is None else len(ev.bank)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--share", type=int, nargs=2, default=None, help=argparse.SUPPRESS)  # rank world (child)
    ap.add_argument("eval_args", nargs=argparse.REMAINDER, help="avln eval arguments after --")
    args = ap.parse_args(argv)
    eval_args = [a for a in args.eval_args if a != "--"]
    if args.share is not None:
        print(json.dumps(one_share(*args.share, eval_args)))
        return 0
    rows = []
    for rank, world in [(0, 1)] + [(r, args.procs) for r in range(args.procs)]:
        out = subprocess.run([sys.executable, __file__, "--share", str(rank), str(world), "--", *eval_args],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    one = rows[0]["start_cpu_s"] + rows[0]["work_cpu_s"]
    busiest = max(r["start_cpu_s"] + r["work_cpu_s"] for r in rows[1:])
    print(json.dumps({"shares": rows, "one_process_cpu_s": round(one, 2), "busiest_rank_cpu_s": round(busiest, 2),
                      "speedup_bound": round(one / busiest, 2)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
