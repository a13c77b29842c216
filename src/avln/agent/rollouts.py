"""Greedy validation of the reference agent with full features: batched rollouts and their metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tqdm import tqdm

from ..graph import load_graph
from .env import MAX_STEPS, STOP, NavEnv, R2RTask, summarise
from .episode import Episode
from .model import NavAgent, collate_steps


def evaluate(agent: NavAgent, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None) -> dict[str, float]:
    """Greedy rollouts with full features (batched); mean SR, SPL, NE, ... over ``items``."""
    eps = rollouts(agent, items, connectivity_dir, features, batch_size, desc)
    return summarise([ep.task.metrics(ep.env.trajectory) for ep in eps])


@torch.no_grad()
def rollouts(agent: NavAgent, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None) -> list[Episode]:
    """Greedy batched episodes with full features, finished, in the order of ``items`` (each episode's
    ``env`` holds its trajectory and whether it stopped or ran out of steps)."""
    agent.eval()
    done: list[Episode] = []
    chunks = range(0, len(items), batch_size)
    for start in tqdm(chunks, desc=desc, disable=desc is None, unit="batch", dynamic_ncols=True):
        chunk = items[start: start + batch_size]
        eps = []
        for it in chunk:
            task = R2RTask(it, load_graph(connectivity_dir, it.scan))
            env = NavEnv(connectivity_dir, None, MAX_STEPS)
            eps.append(Episode(task, env, task.reset(env)))
        ids = [agent.tokenizer.encode(it.instruction, agent.cfg.max_instr_len) for it in chunk]
        tok, pad = agent.encode_ids(ids)
        lang = agent.encode_language(tok, pad)
        for _ in range(MAX_STEPS + 1):
            active = [i for i, ep in enumerate(eps) if not ep.env.done]
            if not active:
                break
            steps = [eps[i].step_input(features(eps[i].obs.scan, eps[i].obs.viewpoint)) for i in active]
            choice = agent(lang, pad, collate_steps(steps, active)).argmax(-1).tolist()
            for row, i in enumerate(active):
                n_c = len(eps[i].obs.candidates)
                eps[i].move(STOP if choice[row] >= n_c else choice[row], steps[row])
        done += eps
    return done
