"""Continuous-VLN evaluation: TL, NE, OSR, SR, SPL and visual-encoder GMACs per trajectory, per method.

Methods (see ``encoding``): ``base`` (all 36 views), ``sgm`` (SGM views only), ``sgm+lsh`` (SGM views
through the episode's LSH cache at 0.95), and ``random`` (the SGM agent with a uniformly random choice
among its subgoals and STOP: the chance level) and ``oracle`` (the imitation teacher, privileged: the
ceiling the SGM's subgoals allow). GMACs are reported twice: for the agent's own CNN at its
input size (plus cache overheads), and as ResNet-152 at 480x640 per encoded view -- the paper's
continuous backbone (18074 -> 2397 -> 1741 GMACs on R2R-CE). The SGM's own cost is listed separately.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from ..cli_common import DEFAULT_WORLD
from ..graph import DataError
from ..metrics import success_metrics
from .agent import DEFAULT_AGENT_CHECKPOINT, ContinuousAgent, Trajectory, load_agent
from .encoding import CE_LSH_CACHE, CE_LSH_THRESHOLD, METHODS, make_encoder, r152_view_macs
from .env import load_episodes, open_env

SUCCESS_DISTANCE = 3.0
ALL_METHODS = METHODS + ("random", "oracle")


class _RandomPolicy(torch.nn.Module):
    """Uniform over STOP and the real candidates (the chance baseline)."""

    def __init__(self, policy, seed: int):
        super().__init__()
        self.inner = policy
        self.gen = torch.Generator().manual_seed(seed)

    def initial_state(self, b: int):
        return self.inner.initial_state(b)

    def forward(self, text, state, vis, geo, mask, step):
        k = int(mask[0].sum())
        logits = torch.full((1, mask.shape[1] + 1), -math.inf)
        logits[0, int(torch.randint(k + 1, (1,), generator=self.gen))] = 0.0
        return logits, state


class _OraclePolicy(torch.nn.Module):
    """Privileged reference: the subgoal nearest the goal (geodesic), STOP within 1 m or without progress --
    the imitation teacher, i.e. the ceiling the SGM's subgoals allow."""

    def __init__(self, policy, agent: ContinuousAgent, env, stop_radius: float = 1.0, min_progress: float = 0.5):
        super().__init__()
        self.inner, self.agent, self.env = policy, agent, env
        self.stop_radius, self.min_progress = stop_radius, min_progress

    def initial_state(self, b: int):
        return self.inner.initial_state(b)

    def forward(self, text, state, vis, geo, mask, step):
        env, subgoals = self.env, self.agent.last_decision.subgoals
        d0 = env.geodesic_to_goal()
        dists = [env.geodesic_to_goal(s.position(env.position, env.heading)) for s in subgoals]
        logits = torch.full((1, mask.shape[1] + 1), -math.inf)
        best = int(np.argmin(dists)) if dists else -1
        stop = d0 <= self.stop_radius or best < 0 or dists[best] > d0 - self.min_progress
        logits[0, 0 if stop else best + 1] = 0.0
        return logits, state


def episode_metrics(env, traj: Trajectory, shortest: float) -> dict[str, float]:
    pos = np.array(traj.positions)
    tl = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0
    return success_metrics(env.geodesic_to_goal(pos[-1]), min(env.geodesic_to_goal(p) for p in pos), tl, shortest,
                           SUCCESS_DISTANCE)


def evaluate_continuous(world_dir: str | Path, methods: Sequence[str] = METHODS, split: str = "val_unseen",
                        limit: int | None = None, agent: ContinuousAgent | None = None,
                        lsh_threshold: float = CE_LSH_THRESHOLD, seed: int = 0, progress: bool = True,
                        per_path: int | None = None, lsh_cache: str = CE_LSH_CACHE) -> dict:
    """Run every method over the split's episodes; returns {'methods': {name: metrics}, ...}."""
    for m in methods:
        if m not in ALL_METHODS:
            raise DataError(f"unknown continuous method {m!r}; choose from {ALL_METHODS}")
    agent = agent or load_agent()
    episodes = load_episodes(world_dir, split, limit, per_path)
    env = open_env(world_dir, agent.config.view_size)
    r152 = r152_view_macs()
    report: dict = {"world": str(world_dir), "split": split, "episodes": len(episodes), "lsh_threshold": lsh_threshold,
                    "lsh_cache": lsh_cache,
                    "cnn_view_macs": agent.backbone.cost_model().macs_per_view, "r152_view_macs": r152,
                    "sgm_macs_per_decision": agent.sgm_macs(), "methods": {}}
    real_policy = agent.policy
    for method in methods:
        t0 = time.perf_counter()
        encoder = make_encoder(method if method in METHODS else "sgm", agent.backbone, lsh_threshold, lsh_cache)
        agent.policy = {"random": lambda: _RandomPolicy(real_policy, seed),
                        "oracle": lambda: _OraclePolicy(real_policy, agent, env)}.get(method, lambda: real_policy)()
        rows = []
        for ep in tqdm(episodes, desc=method, unit="ep", disable=not progress):
            traj = agent.run_episode(env, ep, encoder)
            env.reset(ep)
            shortest = env.geodesic_to_goal()
            m = episode_metrics(env, traj, shortest)
            m.update(GMACs=traj.macs / 1e9, GMACs_R152=traj.views_encoded * r152 / 1e9, views_encoded=traj.views_encoded,
                     views_cached=traj.views_cached, decisions=traj.decisions, actions=traj.actions,
                     stopped=float(traj.stopped), SGM_GMACs=traj.sgm_macs / 1e9)
            rows.append(m)
        agg = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}
        for k in ("OSR", "SR", "SPL", "stopped"):
            if k in agg:
                agg[k] *= 100.0
        agg["views_per_decision"] = agg.get("views_encoded", 0.0) / max(agg.get("decisions", 1.0), 1e-9)
        agg["cache_hit_rate"] = agg.get("views_cached", 0.0) / max(agg.get("views_cached", 0.0) + agg.get("views_encoded", 0.0), 1e-9)
        agg["seconds"] = time.perf_counter() - t0
        report["methods"][method] = agg
    agent.policy = real_policy
    env.close()
    return report


def markdown(report: dict) -> str:
    cols = ("TL", "NE", "OSR", "SR", "SPL", "GMACs", "GMACs_R152", "views_per_decision", "cache_hit_rate", "decisions")
    lines = ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in report["methods"].items():
        lines.append(f"| {name} | " + " | ".join(f"{m[c]:.2f}" for c in cols) + " |")
    return "\n".join(lines)


def _methods(text) -> list[str]:
    names = [m.strip() for m in str(text).split(",") if m.strip()]
    return names if names and all(m in ALL_METHODS for m in names) else list(METHODS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default=DEFAULT_WORLD)
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {', '.join(ALL_METHODS)}")
    parser.add_argument("--limit", type=int, default=None, help="first N episodes only")
    parser.add_argument("--per-path", type=int, default=None, help="first N instructions of each path only")
    parser.add_argument("--checkpoint", default=None, help="continuous agent checkpoint (default: the shipped one)")
    parser.add_argument("--sgm", default=None, help="SGM checkpoint (default: the shipped one)")
    parser.add_argument("--lsh-threshold", type=float, default=CE_LSH_THRESHOLD)
    parser.add_argument("--lsh-cache", default=CE_LSH_CACHE, help="LSH cache design: honest or paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", dest="out", default=None, help="write the report JSON here (+ .md)")


def run(args: argparse.Namespace) -> int:
    """Entry point for ``avln eval --continuous`` (the lead's parser) and for this module's parser.

    With the discrete parser, a method list that is not continuous (its default) means all three
    continuous methods, and the discrete LSH default (0.85) means the continuous 0.95."""
    torch.set_num_threads(getattr(args, "threads", None) or 1)  # the discrete parser's default is None
    thr = getattr(args, "lsh_threshold", CE_LSH_THRESHOLD)
    if thr is None or isinstance(thr, (tuple, list)):  # the discrete parser: (None,) when not given
        thr = CE_LSH_THRESHOLD if thr is None or tuple(thr) in ((0.85,), (None,)) else float(thr[0])
    cache = getattr(args, "lsh_cache", CE_LSH_CACHE)
    cache = cache[0] if isinstance(cache, (tuple, list)) else cache
    agent = load_agent(getattr(args, "checkpoint", None) or DEFAULT_AGENT_CHECKPOINT, getattr(args, "sgm", None))
    report = evaluate_continuous(args.world, _methods(args.methods), args.split, args.limit, agent, float(thr),
                                 getattr(args, "seed", 0), per_path=getattr(args, "per_path", None), lsh_cache=cache)
    print(markdown(report))
    if getattr(args, "out", None):
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1))
        out.with_suffix(".md").write_text(markdown(report) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":  # python -m avln.continuous.evaluate
    import sys

    _p = argparse.ArgumentParser(prog="python -m avln.continuous.evaluate", description=__doc__.splitlines()[0])
    add_arguments(_p)
    sys.exit(run(_p.parse_args()))
