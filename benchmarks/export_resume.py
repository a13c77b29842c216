"""What ``avln features export --resume`` costs and keeps, on a real world: an export SIGKILLed half-way
and resumed writes the uninterrupted file, and the progress log it keeps costs little time.

Every export runs ``python -m avln features export`` in a fresh process with the same arguments; per
round, interleaved: an uninterrupted export, then (``--old-src``: an avln checkout from before the log
existed, run through ``PYTHONPATH``) the old code's export, so machine load hits both alike. Then one
export is SIGKILLed once its log holds half the viewpoints and resumed. Wall and CPU seconds of every
process are recorded; the files are compared dataset by dataset (arrays, dataset attributes, file
attributes but ``created_utc``) and the sidecars entry by entry::

    git worktree add --detach /tmp/avln_old e5377c6   # the commit before the log
    OMP_NUM_THREADS=1 python benchmarks/export_resume.py --world worlds/default --limit 120 --rounds 2 \\
        --old-src /tmp/avln_old/src --json benchmarks/results/export_resume/export_resume.json

``--log-cost-only`` times the log alone (append and read back per viewpoint, no encoder)::

    OMP_NUM_THREADS=1 python benchmarks/export_resume.py --log-cost-only --json benchmarks/results/export_resume/log_cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np


def export_argv(args: argparse.Namespace, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "avln", "features", "export", "--world", args.world, "--method", args.method,
            "--limit", str(args.limit), "--threads", "1", "--no-progress", "--out", str(out), *extra]


def run(argv: list[str], pythonpath: str | None = None, kill_at: tuple[Path, int] | None = None) -> dict:
    """One process: wall seconds, its CPU seconds (user + system), exit status; ``kill_at`` (log, lines):
    SIGKILL it once the log has that many lines."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = False
    if kill_at is not None:
        log, lines = kill_at
        while proc.poll() is None:
            if log.exists() and log.read_bytes().count(b"\n") >= lines:
                os.kill(proc.pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.05)
    _, err = proc.communicate()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0 and not killed:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {err.decode()[-2000:]}")
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "returncode": proc.returncode, "killed": killed,
            "stderr_tail": err.decode().strip().splitlines()[-1:] if err else []}


def same_file(a: Path, b: Path) -> dict:
    """Dataset-by-dataset comparison of two exports and their sidecars (creation time left out)."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        keys_equal = list(fa) == list(fb)
        arrays = sum(np.array_equal(fa[k][...], fb[k][...]) and fa[k].dtype == fb[k].dtype for k in fa if k in fb)
        ds_attrs = sum(dict(fa[k].attrs) == dict(fb[k].attrs) for k in fa if k in fb)
        differ = sorted(k for k in set(fa.attrs) | set(fb.attrs)
                        if not np.array_equal(fa.attrs.get(k), fb.attrs.get(k)))
        n = len(fa)
    sa, sb = (json.loads(Path(str(p) + ".json").read_text()) for p in (a, b))
    for doc in (sa, sb):
        doc["attrs"].pop("created_utc", None)
    return {"viewpoints": n, "keys_equal": keys_equal, "arrays_equal": arrays, "dataset_attrs_equal": ds_attrs,
            "file_attrs_differing": differ, "sidecar_equal": sa == sb}


def log_cost(dims: tuple[int, ...] = (192, 768), n: int = 500) -> dict:
    """Milliseconds per viewpoint to append a (36, D) row to the progress log and to read it back (as the
    file is written), and its size on disk, with no encoder: what the log adds to an export."""
    from avln.export_log import FeatureLog

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for dim in dims:
            log = FeatureLog(Path(d) / f"f{dim}.hdf5", {"dim": dim})
            log.open()
            feats = np.random.default_rng(0).normal(size=(36, dim)).astype(np.float32)
            t0 = time.perf_counter()
            for i in range(n):
                log.append(f"scan_{i}", feats, {"GMACs": 1.0})
            t1 = time.perf_counter()
            assert sum(1 for _ in log.rows([f"scan_{i}" for i in range(n)])) == n
            t2 = time.perf_counter()
            out[str(dim)] = {"append_ms": round(1000 * (t1 - t0) / n, 3), "read_back_ms": round(1000 * (t2 - t1) / n, 3),
                             "log_kib_per_viewpoint": round(log.path.stat().st_size / n / 1024, 1),
                             "raw_kib_per_viewpoint": round(36 * dim * 4 / 1024, 1)}
            log.finish()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", default="worlds/default")
    p.add_argument("--method", default="base")
    p.add_argument("--limit", type=int, default=120, help="viewpoints per export")
    p.add_argument("--rounds", type=int, default=2, help="interleaved (new, old) rounds of uninterrupted exports")
    p.add_argument("--old-src", default=None, help="src/ of an avln checkout without the progress log")
    p.add_argument("--json", required=True)
    p.add_argument("--log-cost-only", action="store_true", help="only time the progress log itself (log_cost)")
    args = p.parse_args(argv)
    if args.log_cost_only:
        doc = {"command": " ".join(["python", "benchmarks/export_resume.py", *(argv or sys.argv[1:])]),
               "log_cost": log_cost()}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2))
        print(json.dumps(doc), file=sys.stderr)
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="avln-export-resume-"))
    out: dict = {"command": " ".join(["python", "benchmarks/export_resume.py", *(argv or sys.argv[1:])]),
                 "world": args.world, "method": args.method, "limit": args.limit, "rounds": []}
    # one directory per export, the same file name in each: the file records its sidecar's name
    path = lambda run_name: tmp / run_name / "f.hdf5"
    for r in range(args.rounds):
        row = {"new": run(export_argv(args, path(f"new{r}")))}
        if args.old_src:
            row["old"] = run(export_argv(args, path(f"old{r}")), pythonpath=args.old_src)
        out["rounds"].append(row)
        print(json.dumps(row), file=sys.stderr)
    ref = path("new0")
    if args.old_src:
        out["old_vs_new_file"] = same_file(ref, path("old0"))
    resumed = path("resumed")
    log = Path(str(resumed) + ".partial.jsonl")
    killed = run(export_argv(args, resumed), kill_at=(log, 1 + args.limit // 2))
    logged = log.read_bytes().count(b"\n") - 1 if log.exists() else 0
    file_after_kill = resumed.exists()
    again = run(export_argv(args, resumed, "--resume"))
    out["kill_and_resume"] = {"killed_run": killed, "viewpoints_logged_when_killed": logged, "resumed_run": again,
                              "file_existed_after_kill": file_after_kill, "log_left_after_resume": log.exists(),
                              "vs_uninterrupted": same_file(ref, resumed)}
    new = [r["new"]["wall_s"] for r in out["rounds"]]
    out["summary"] = {"new_wall_s": new, "new_cpu_s": [r["new"]["cpu_s"] for r in out["rounds"]]}
    if args.old_src:
        out["summary"].update(old_wall_s=[r["old"]["wall_s"] for r in out["rounds"]],
                              old_cpu_s=[r["old"]["cpu_s"] for r in out["rounds"]])
    out["summary"]["killed_plus_resumed_wall_s"] = round(killed["wall_s"] + again["wall_s"], 2)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2))
    print(json.dumps(out["summary"]), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
