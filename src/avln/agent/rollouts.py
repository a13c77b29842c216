"""Greedy validation of the reference agent with full features, through the harness's one episode loop
(:func:`avln.episodes.run_episodes`): 64 episodes per forward pass, metrics from :mod:`avln.metrics`."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ..episodes import EpisodeRecord, FeatureObserver, GraphEnv, mean_metrics, run_episodes
from ..tasks import task_for
from .adapter import ReferenceAgent
from .model import NavAgent


def evaluate(agent: NavAgent, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None, task: str | None = "r2r") -> dict[str, float]:
    """Greedy rollouts with full features (batched); mean TL, NE, OSR, SR, SPL, nDTW, SDTW over ``items``
    (fractions) and their number ``n``."""
    records = rollouts(agent, items, connectivity_dir, features, batch_size, desc, task)
    return {**mean_metrics(records), "n": len(records)}


def rollouts(agent: NavAgent, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None, task: str | None = "r2r") -> list[EpisodeRecord]:
    """Greedy batched episodes of ``task`` (default R2R; None: the items' own ``dataset``, which must be one)
    with ``features(scan, vp) -> (36, D)``, in the order of ``items``."""
    items = list(items)
    task = items_task(items) if task is None else task
    return run_episodes(items, task_for(task), GraphEnv(connectivity_dir), ReferenceAgent(agent),
                        FeatureObserver(features), batch_size=batch_size, progress=desc)


def items_task(items: Sequence) -> str:
    """The one task (``dataset``) of ``items``: a validation set of a multi-task fine-tune is one task's."""
    names = sorted({getattr(it, "dataset", "r2r") for it in items})
    if len(names) != 1:
        raise ValueError(f"items of {len(names)} tasks ({', '.join(names)}): evaluate each task on its own")
    return names[0]
