"""Continuous-VLN evaluation: TL, NE, OSR, SR, SPL and visual-encoder GMACs per trajectory, per method.

Methods (see ``encoding``): ``base`` (all 36 views), ``sgm`` (SGM views only), ``sgm+lsh`` (SGM views
through the episode's LSH cache at 0.95), and ``random`` (the SGM agent with a uniformly random choice
among its subgoals and STOP: the chance level) and ``oracle`` (the imitation teacher, privileged: the
ceiling the SGM's subgoals allow). GMACs are reported twice: for the agent's own CNN at its
input size (plus cache overheads), and as ResNet-152 at 480x640 per encoded view -- the paper's
continuous backbone (18074 -> 2397 -> 1741 GMACs on R2R-CE). The SGM's own cost is listed separately.

``lsh_cache`` may name several cache designs (``honest,paper``): each cached method then runs once per
design, labelled ``sgm+lsh[honest]``, ``sgm+lsh[paper]``. A cached run reports what its hits served (the
cosine of each served embedding and the view's own with the cache off, measured in an untimed side pass:
:func:`avln.evaluation.hit_fidelity`); every method but ``base`` its paired SR and SPL difference to
``base`` on the same episodes (bootstrap 95% interval, McNemar's p: :func:`avln.evaluation.paired_vs`).
Per-episode rows are kept (``report["per_episode"]``; written beside the JSON as ``.episodes.jsonl``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from ..cli_common import DEFAULT_WORLD
from ..graph import DataError
from ..mechanisms.lsh import PRESETS
from ..metrics import success_metrics
from .agent import DEFAULT_AGENT_CHECKPOINT, ContinuousAgent, Trajectory, load_agent
from .encoding import CE_LSH_CACHE, CE_LSH_THRESHOLD, METHODS, make_encoder, r152_view_macs
from .env import load_episodes, open_env

SUCCESS_DISTANCE = 3.0
ALL_METHODS = METHODS + ("random", "oracle")
#: methods whose encoder has an LSH cache: one run per requested cache design
CACHED_METHODS = ("sgm+lsh",)
#: what a cached run reports about its hits (the keys of :func:`avln.evaluation.hit_fidelity` kept here:
#: the continuous agent has no viewpoints, so the hits' provenance is not tracked)
FIDELITY_KEYS = ("fidelity_hits", "fidelity_median", "fidelity_p10", "share_fidelity_ge_0.9")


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


def lsh_designs(lsh_cache: str | Sequence[str]) -> list[str]:
    """The cache designs asked for (a comma list or a sequence of :data:`avln.mechanisms.lsh.PRESETS` names),
    in order, without repeats; DataError for an unknown or empty one."""
    names = lsh_cache.split(",") if isinstance(lsh_cache, str) else list(lsh_cache)
    names = list(dict.fromkeys(str(n).strip() for n in names if n is not None and str(n).strip()))
    bad = [n for n in names if n not in PRESETS]
    if bad or not names:
        raise DataError(f"unknown LSH cache design(s) {bad or names}; choose from {', '.join(PRESETS)}")
    return names


def method_runs(methods: Sequence[str], designs: Sequence[str]) -> list[tuple[str, str, str | None]]:
    """(label, method, cache design) of each run: a cached method once per design, labelled
    ``method[design]`` when there are several; other methods once, with no design."""
    out: list[tuple[str, str, str | None]] = []
    for m in dict.fromkeys(methods):
        if m in CACHED_METHODS:
            out += [(m if len(designs) == 1 else f"{m}[{d}]", m, d) for d in designs]
        else:
            out.append((m, m, None))
    return out


def fidelity_summary(trajs: Sequence[Trajectory]) -> dict:
    """:func:`avln.evaluation.hit_fidelity` over the hits of ``trajs`` (the fidelity keys only)."""
    from ..evaluation import hit_fidelity

    logs = [SimpleNamespace(hit_fidelity=t.hit_fidelity, hit_provenance=()) for t in trajs]
    out = hit_fidelity(logs)
    return {k: out[k] for k in FIDELITY_KEYS}


def paired_vs_base(per_episode: dict[str, list[dict]], seed: int = 0) -> dict[str, dict]:
    """Every run against ``base`` on the same episodes (by episode id): :func:`avln.evaluation.paired_vs`
    (SR and SPL differences in points, bootstrap 95% interval, McNemar's p for SR); {} without base."""
    from ..evaluation import paired_vs

    if "base" not in per_episode or len(per_episode) < 2:
        return {}
    records = {label: [{"episode_id": r["episode_id"], "metrics": r} for r in rows] for label, rows in per_episode.items()}
    return paired_vs("base", records, seed=seed)


def evaluate_continuous(world_dir: str | Path, methods: Sequence[str] = METHODS, split: str = "val_unseen",
                        limit: int | None = None, agent: ContinuousAgent | None = None,
                        lsh_threshold: float = CE_LSH_THRESHOLD, seed: int = 0, progress: bool = True,
                        per_path: int | None = None, lsh_cache: str | Sequence[str] = CE_LSH_CACHE) -> dict:
    """Run every method (a cached one once per design of ``lsh_cache``) over the split's episodes; returns
    {'methods': {label: metrics}, 'per_episode': {label: [row, ...]}, ...}."""
    for m in methods:
        if m not in ALL_METHODS:
            raise DataError(f"unknown continuous method {m!r}; choose from {ALL_METHODS}")
    designs = lsh_designs(lsh_cache)
    agent = agent or load_agent()
    episodes = load_episodes(world_dir, split, limit, per_path)
    env = open_env(world_dir, agent.config.view_size)
    r152 = r152_view_macs()
    report: dict = {"world": str(world_dir), "split": split, "episodes": len(episodes), "lsh_threshold": lsh_threshold,
                    "lsh_cache": designs[0] if len(designs) == 1 else designs,
                    "cnn_view_macs": agent.backbone.cost_model().macs_per_view, "r152_view_macs": r152,
                    "sgm_macs_per_decision": agent.sgm_macs(), "methods": {}, "per_episode": {}}
    real_policy = agent.policy
    for label, method, design in method_runs(methods, designs):
        t0 = time.perf_counter()
        encoder = make_encoder(method if method in METHODS else "sgm", agent.backbone, lsh_threshold,
                               design or designs[0])
        agent.policy = {"random": lambda: _RandomPolicy(real_policy, seed),
                        "oracle": lambda: _OraclePolicy(real_policy, agent, env)}.get(method, lambda: real_policy)()
        rows, trajs = [], []
        for ep in tqdm(episodes, desc=label, unit="ep", disable=not progress):
            traj = agent.run_episode(env, ep, encoder)
            env.reset(ep)
            shortest = env.geodesic_to_goal()
            m = episode_metrics(env, traj, shortest)
            m.update(GMACs=traj.macs / 1e9, GMACs_R152=traj.views_encoded * r152 / 1e9, views_encoded=traj.views_encoded,
                     views_cached=traj.views_cached, decisions=traj.decisions, actions=traj.actions,
                     stopped=float(traj.stopped), SGM_GMACs=traj.sgm_macs / 1e9)
            rows.append({"episode_id": ep.episode_id, **m})
            trajs.append(traj)
        keys = [k for k in rows[0] if k != "episode_id"] if rows else []
        agg: dict = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        for k in ("OSR", "SR", "SPL", "stopped"):
            if k in agg:
                agg[k] *= 100.0
        agg["views_per_decision"] = agg.get("views_encoded", 0.0) / max(agg.get("decisions", 1.0), 1e-9)
        agg["cache_hit_rate"] = agg.get("views_cached", 0.0) / max(agg.get("views_cached", 0.0) + agg.get("views_encoded", 0.0), 1e-9)
        if encoder.cache is not None:
            # the resolved design, so a report says what ran even after a preset's defaults change
            agg.update(method=method, lsh_cache=design, lsh_config=asdict(encoder.cache.config),
                       **fidelity_summary(trajs))
        agg["seconds"] = time.perf_counter() - t0 - sum(t.fidelity_seconds for t in trajs)  # without the side pass
        report["methods"][label] = agg
        report["per_episode"][label] = rows
    agent.policy = real_policy
    env.close()
    for label, paired in paired_vs_base(report["per_episode"], seed).items():
        report["methods"][label]["paired_vs_base"] = paired
    return report


def _cell(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown(report: dict) -> str:
    """One row per run; hit fidelity and the paired SR difference to base where the report has them
    (older reports, without them, print '-')."""
    from ..evaluation import paired_cell

    cols = ("TL", "NE", "OSR", "SR", "SPL", "GMACs", "GMACs_R152", "views_per_decision", "cache_hit_rate", "decisions",
            "fidelity_median", "fidelity_p10")
    lines = ["| method | " + " | ".join(cols) + " | SR - base [95% CI] (McNemar p) |", "|---" * (len(cols) + 2) + "|"]
    for name, m in report["methods"].items():
        lines.append(f"| {name} | " + " | ".join(_cell(m.get(c)) for c in cols) + " | "
                     + paired_cell((m.get("paired_vs_base") or {}).get("SR")) + " |")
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
    parser.add_argument("--lsh-threshold", type=float, default=None,
                        help=f"cache similarity threshold (default: the continuous {CE_LSH_THRESHOLD})")
    parser.add_argument("--lsh-cache", default=CE_LSH_CACHE,
                        help=f"LSH cache design(s) of the cached methods: {' or '.join(PRESETS)}; a comma list "
                             "(honest,paper) runs each cached method once per design")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", dest="out", default=None, help="write the report JSON here (+ .md)")


def lsh_threshold_of(args: argparse.Namespace) -> float:
    """The cache threshold a command line asked for: not given (``None``, or the discrete parser's
    ``(None,)``) is the continuous default :data:`CE_LSH_THRESHOLD`; an explicit value, whatever it is,
    reaches the cache unchanged (an explicit 0.85 once became 0.95 here). A sweep is refused: the
    continuous harness runs one threshold."""
    thr = getattr(args, "lsh_threshold", None)
    if isinstance(thr, (tuple, list)):
        values = [t for t in thr if t is not None]
        if len(values) > 1:
            raise DataError(f"--continuous runs one LSH threshold, got {len(values)} ({', '.join(map(str, values))})")
        thr = values[0] if values else None
    if thr is None:
        return CE_LSH_THRESHOLD
    thr = float(thr)
    if not 0.0 < thr <= 1.0:
        raise DataError(f"--lsh-threshold must be in (0, 1], got {thr}")
    return thr


def run(args: argparse.Namespace) -> int:
    """Entry point for ``avln eval --continuous`` (the lead's parser) and for this module's parser.

    With the discrete parser, a method list that is not continuous (its default) means all three
    continuous methods; an ``--lsh-threshold`` not given means the continuous default (0.95), and one given
    is used as given (:func:`lsh_threshold_of`)."""
    torch.set_num_threads(getattr(args, "threads", None) or 1)  # the discrete parser's default is None
    thr = lsh_threshold_of(args)
    cache = lsh_designs(getattr(args, "lsh_cache", None) or CE_LSH_CACHE)  # the discrete parser: a tuple
    agent = load_agent(getattr(args, "checkpoint", None) or DEFAULT_AGENT_CHECKPOINT, getattr(args, "sgm", None))
    report = evaluate_continuous(args.world, _methods(args.methods), args.split, args.limit, agent, float(thr),
                                 getattr(args, "seed", 0), per_path=getattr(args, "per_path", None), lsh_cache=cache)
    print(markdown(report))
    if getattr(args, "out", None):
        write_report(report, args.out)
        print(f"wrote {args.out}")
    return 0


def write_report(report: dict, out_json: str | Path) -> dict[str, Path]:
    """The report's JSON (without its per-episode rows), its markdown table, and the rows as
    ``.episodes.jsonl`` beside it (one ``{"label", "episode_id", metrics...}`` line per run and episode)."""
    out = Path(out_json)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = report.get("per_episode") or {}
    out.write_text(json.dumps({k: v for k, v in report.items() if k != "per_episode"}, indent=1))
    paths = {"json": out, "markdown": out.with_suffix(".md")}
    paths["markdown"].write_text(markdown(report) + "\n")
    if rows:
        paths["episodes"] = out.with_suffix(".episodes.jsonl")
        with paths["episodes"].open("w") as f:
            for label, recs in rows.items():
                for r in recs:
                    f.write(json.dumps({"label": label, **r}) + "\n")
    return paths


if __name__ == "__main__":  # python -m avln.continuous.evaluate
    import sys

    _p = argparse.ArgumentParser(prog="python -m avln.continuous.evaluate", description=__doc__.splitlines()[0])
    add_arguments(_p)
    _args = _p.parse_args()
    try:
        _rc = run(_args)
    except DataError as _exc:  # bad input: one line and status 2, as the avln command reports it
        print(f"{_p.prog}: error: {_exc}", file=sys.stderr)
        _rc = 2
    sys.exit(_rc)
