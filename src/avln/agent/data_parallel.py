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

    def __init__(self, rank: int, world: int, init_method: str, timeout_s: float = 1800.0):
        import torch.distributed as dist

        from ..distributed import init_group

        if "://" not in init_method:  # a bare rendezvous file path (the form this class took before)
            init_method = f"file://{init_method}"
        self.dist, self.rank, self.world = dist, rank, world
        self.group = init_group(rank, world, init_method, "gloo", timeout_s)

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
        self.group.close()


def _data_parallel_rank(rank: int, init_method: str, items: Sequence, connectivity_dir: str, bank: FeatureBank,
                        cfg: AgentTrainConfig, readout: Readout | None, policy: Policy | None = None) -> None:
    torch.set_num_threads(cfg.threads)
    group = GradientSum(rank, cfg.procs, init_method)
    try:
        train_loop(items, connectivity_dir, bank, cfg, None, None, readout, group, policy)
    finally:
        group.close()


def train_data_parallel(items: Sequence, connectivity_dir: str | Path, bank: FeatureBank, cfg: AgentTrainConfig,
                        val, val_features, readout: Readout | None, policy: Policy | None = None
                        ) -> tuple[NavAgent, dict]:
    """Rank 0 here (it evaluates and returns the agent), ranks 1.. in spawned processes
    (:func:`avln.distributed.spawned_ranks`, the rendezvous ``avln eval --procs N`` shares); ``policy``: what
    is trained (see :class:`.trainer.Policy`; default the reference agent)."""
    from ..distributed import spawned_ranks

    if cfg.batch_size // 2 < cfg.procs:
        raise ValueError(f"batch size {cfg.batch_size} is too small for {cfg.procs} processes: every rank needs "
                         "an episode of each half-batch (batch size >= 2 x procs)")
    with spawned_ranks(cfg.procs, _data_parallel_rank, (list(items), str(connectivity_dir), bank, cfg, readout, policy),
                       what="a data-parallel training process") as init_method:
        group = GradientSum(0, cfg.procs, init_method)
        try:
            result = train_loop(items, connectivity_dir, bank, cfg, val, val_features, readout, group, policy)
        finally:
            group.close()
    return result
