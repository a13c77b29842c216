"""torch.distributed for avln's processes: one rendezvous for data-parallel training and sharded evaluation.

Two ways in, and no launcher of our own:

* :func:`from_env`: under ``torchrun`` (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` set, one node or many),
  the group torchrun's rendezvous describes (``env://``);
* :func:`spawned_ranks`: ``--procs N`` on one machine: ranks 1..N-1 in spawned processes, rank 0 the
  caller, meeting through a file in a temporary directory (what ``avln train agent --procs N`` has used
  since it existed; now shared with ``avln eval --procs N``).

The backend is gloo on CPU and NCCL where every local rank has a GPU of its own (NCCL cannot put two
ranks on one device); ``AVLN_DIST_BACKEND`` overrides the choice.
"""

from __future__ import annotations

import datetime
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch

#: how long a rank waits for the others at a collective: ranks meet once per method, after their shares
#: of its episodes, and one share of a long online run can finish hours after another. A rank that dies
#: is noticed at once (its connection closes), so the wait only bounds a rank that hangs.
#: ``AVLN_DIST_TIMEOUT_S`` overrides it.
DEFAULT_TIMEOUT_S = float(os.environ.get("AVLN_DIST_TIMEOUT_S", 24 * 3600))


def default_backend(local_world: int = 1) -> str:
    """``AVLN_DIST_BACKEND`` if set, else NCCL when CUDA has a device for each local rank, else gloo."""
    forced = os.environ.get("AVLN_DIST_BACKEND")
    if forced:
        return forced
    if torch.cuda.is_available() and torch.cuda.device_count() >= max(1, local_world):
        return "nccl"
    return "gloo"


@dataclass
class Group:
    """This process's place in a process group: rank, world size, backend; the few collectives avln uses."""

    rank: int
    world: int
    backend: str = "gloo"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def bounds(self, n: int, rank: int | None = None) -> tuple[int, int]:
        """``[lo, hi)``: the contiguous block of ``n`` items rank ``rank`` (default: this one) takes."""
        r = self.rank if rank is None else rank
        return r * n // self.world, (r + 1) * n // self.world

    def shard(self, items: Sequence) -> list:
        """This rank's share of ``items``: a contiguous block, in the items' order (ranks 0, 1, ... take
        consecutive blocks of equal size, +-1). Contiguous rather than every ``world``-th item because
        datasets list a house's episodes together, and every rank keeps its own lazy feature bank: blocks
        give each rank mostly its own houses, so few viewpoints are encoded on two ranks."""
        lo, hi = self.bounds(len(items))
        return list(items[lo:hi])

    def unshard(self, parts: Sequence[Sequence]) -> list:
        """Undo :meth:`shard`: ``parts[r]`` is rank r's share; returns the items in their original order."""
        n = sum(len(p) for p in parts)
        if [len(p) for p in parts] != [hi - lo for lo, hi in (self.bounds(n, r) for r in range(self.world))]:
            raise ValueError(f"shards of sizes {[len(p) for p in parts]} are not the blocks of {n} items")
        return [x for p in parts for x in p]

    def all_gather_object(self, obj: Any) -> list:
        import torch.distributed as dist

        out: list = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        import torch.distributed as dist

        if self.backend == "nccl":
            dist.barrier(device_ids=[torch.cuda.current_device()])
        else:
            dist.barrier()

    def close(self) -> None:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def init_group(rank: int, world: int, init_method: str, backend: str = "gloo",
               timeout_s: float = DEFAULT_TIMEOUT_S) -> Group:
    """Join a process group (blocks until all ``world`` ranks have joined)."""
    import torch.distributed as dist

    dist.init_process_group(backend, init_method=init_method, rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=timeout_s))
    return Group(rank, world, backend)


def env_world() -> int:
    """The world size torchrun (or any ``env://`` launcher) set, 1 when run plainly."""
    return int(os.environ.get("WORLD_SIZE", "1") or 1)


def from_env(timeout_s: float = DEFAULT_TIMEOUT_S) -> Group | None:
    """The group of a ``torchrun`` launch (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` /
    ``MASTER_PORT``), or None when this process runs alone (no ``WORLD_SIZE``, or 1)."""
    world = env_world()
    if world <= 1:
        return None
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    backend = default_backend(int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    return init_group(rank, world, "env://", backend, timeout_s)


@contextmanager
def spawned_ranks(procs: int, target: Callable[..., None], args: tuple = (),
                  what: str = "a spawned rank") -> Iterator[str]:
    """Start ranks 1..procs-1 as ``target(rank, init_method, *args)`` in spawned processes; yields the
    ``init_method`` rank 0 (the caller) joins with. On leaving, waits for the ranks and raises if one
    failed; if the caller's block raised, the ranks still running are stopped."""
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")  # fork is unsafe once torch's thread pools exist
    with tempfile.TemporaryDirectory(prefix="avln-dp-") as rendezvous:
        init_method = f"file://{Path(rendezvous) / 'init'}"
        workers = [ctx.Process(target=target, daemon=True, args=(r, init_method, *args)) for r in range(1, procs)]
        for w in workers:
            w.start()
        try:
            yield init_method
        except BaseException as exc:
            for w in workers:
                w.join(timeout=5)
                if w.is_alive():
                    w.terminate()
            bad = [w.exitcode for w in workers if w.exitcode not in (0, None, -15)]
            if bad and isinstance(exc, RuntimeError):  # a collective broke because a rank died: say so
                raise RuntimeError(f"{what} failed (exit codes {bad}; its traceback is above), and rank 0 "
                                   f"stopped with it: {str(exc)[:200]}") from exc
            raise
        for w in workers:
            w.join(timeout=60)
            if w.is_alive():
                w.terminate()
                w.join(timeout=5)
    bad = [w.exitcode for w in workers if w.exitcode != 0]
    if bad:
        raise RuntimeError(f"{what} failed (exit codes {bad})")


def _local_rank(rank: int, init_method: str, fn: Callable, args: Any, procs: int, threads: int | None) -> None:
    """Rank 1.. of :func:`launch`'s local ranks (a spawned process)."""
    torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // procs))
    group = init_group(rank, procs, init_method)
    try:
        fn(args, group)
    finally:
        group.close()


def launch(fn: Callable[[Any, "Group | None"], int], args: Any, procs: int = 1, threads: int | None = None,
           what: str = "a rank") -> int:
    """Run ``fn(args, group)`` on every rank and return rank 0's result: in this process alone (``procs``
    1, no torchrun: ``group`` None), as one rank of torchrun's group, or on ``procs`` local ranks (this
    process is rank 0; each rank gets ``threads`` torch threads, default an equal share of the cores).
    ``fn`` must be a module-level function and ``args`` picklable (the ranks are spawned)."""
    from .errors import DataError

    if procs < 1:
        raise DataError(f"--procs must be >= 1, got {procs}")
    if procs > 1 and env_world() > 1:
        raise DataError("--procs starts processes and so does torchrun: under torchrun leave --procs at 1")
    if procs > 1:
        torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // procs))
        with spawned_ranks(procs, _local_rank, (fn, args, procs, threads), what=what) as init_method:
            group = init_group(0, procs, init_method)
            try:
                return fn(args, group)
            finally:
                group.close()
    group = from_env()
    try:
        return fn(args, group)
    finally:
        if group is not None:
            group.close()
