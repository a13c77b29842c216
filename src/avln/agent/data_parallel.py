"""Data-parallel agent training (``--procs N``) on CPU processes.

N processes (rank 0 is the caller) each take every N-th episode of the same global batch, and their
gradients add up to the one-process gradient of the whole batch (for the same dropout and augmentation
draws; each rank draws its own), so two single-thread processes use 2 cores better than one process with
two threads on this small model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch

from .features import FeatureBank
from .model import NavAgent
from .train_config import AgentTrainConfig, Readout
from .trainer import Policy, train_loop


class GradientSum:
    """A gloo process group of CPU processes that add up their step counts and gradients.

    Gradients travel as one flat buffer per iteration (the agent has ~1M parameters: a few MB), summed in
    a fixed order, so every rank applies the same update and the weights stay identical on all ranks."""

    def __init__(self, rank: int, world: int, init_file: str, timeout_s: float = 1800.0):
        import datetime

        import torch.distributed as dist

        self.dist, self.rank, self.world = dist, rank, world
        dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world,
                                timeout=datetime.timedelta(seconds=timeout_s))

    def sum_counts(self, counts: Sequence[int]) -> list[int]:
        t = torch.tensor(list(counts), dtype=torch.int64)
        self.dist.all_reduce(t)
        return [int(x) for x in t]

    def sum_gradients(self, params: Sequence[torch.Tensor], loss: torch.Tensor) -> float:
        """Replace each gradient by the sum over ranks (a missing gradient counts as zeros); returns the
        summed loss."""
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params] + [loss.reshape(1).to(params[0].grad.dtype)])
        self.dist.all_reduce(flat)
        i = 0
        for p in params:
            p.grad.copy_(flat[i: i + p.numel()].view_as(p.grad))
            i += p.numel()
        return float(flat[-1])

    def check_in_sync(self, params: Sequence[torch.Tensor]) -> None:
        """Fail loudly if the ranks' weights drifted apart (they must be bit-identical)."""
        mine = torch.stack([p.detach().double().sum() for p in params])
        seen = [torch.zeros_like(mine) for _ in range(self.world)]
        self.dist.all_gather(seen, mine)
        if not all(torch.equal(seen[0], s) for s in seen[1:]):
            raise RuntimeError("data-parallel ranks ended with different weights")

    def close(self) -> None:
        self.dist.destroy_process_group()


def _data_parallel_rank(rank: int, init_file: str, items: Sequence, connectivity_dir: str, bank: FeatureBank,
                        cfg: AgentTrainConfig, readout: Readout | None, policy: Policy | None = None) -> None:
    torch.set_num_threads(cfg.threads)
    group = GradientSum(rank, cfg.procs, init_file)
    try:
        train_loop(items, connectivity_dir, bank, cfg, None, None, readout, group, policy)
    finally:
        group.close()


def train_data_parallel(items: Sequence, connectivity_dir: str | Path, bank: FeatureBank, cfg: AgentTrainConfig,
                        val, val_features, readout: Readout | None, policy: Policy | None = None
                        ) -> tuple[NavAgent, dict]:
    """Rank 0 here (it evaluates and returns the agent), ranks 1.. in spawned processes; ``policy``: what
    is trained (see :class:`.trainer.Policy`; default the reference agent)."""
    import tempfile

    import torch.multiprocessing as mp

    if cfg.batch_size // 2 < cfg.procs:
        raise ValueError(f"batch size {cfg.batch_size} is too small for {cfg.procs} processes: every rank needs "
                         "an episode of each half-batch (batch size >= 2 x procs)")
    ctx = mp.get_context("spawn")  # fork is unsafe once torch's thread pools exist
    with tempfile.TemporaryDirectory(prefix="avln-dp-") as rendezvous:
        init_file = str(Path(rendezvous) / "init")
        workers = [ctx.Process(target=_data_parallel_rank, daemon=True,
                               args=(r, init_file, list(items), str(connectivity_dir), bank, cfg, readout, policy))
                   for r in range(1, cfg.procs)]
        for w in workers:
            w.start()
        group = GradientSum(0, cfg.procs, init_file)
        try:
            result = train_loop(items, connectivity_dir, bank, cfg, val, val_features, readout, group, policy)
        finally:
            group.close()
            for w in workers:
                w.join(timeout=60)
    bad = [w.exitcode for w in workers if w.exitcode != 0]
    if bad:
        raise RuntimeError(f"a data-parallel training process failed (exit codes {bad})")
    return result
