"""Imitation training of the continuous agent's policy (cheap: oracle rollouts per path).

An oracle walks every training path in the continuous world: at each decision the SGM proposes subgoals,
their views are rendered and encoded by the (frozen) CNN, and the label is the subgoal with the smallest
geodesic distance to the goal -- or STOP when the agent is within ``stop_radius`` of the goal or no
subgoal gets it ``min_progress`` closer. With probability ``explore`` the oracle walks to a random subgoal
instead (the label stays the best one), so the policy also sees off-path states; a second rollout per
path explores more. All instructions of a
path share its rollouts. Then (DAgger) the trained policy itself walks each path once, the teacher labels
the states it reaches, and training continues on all rollouts. The policy is then trained with cross-entropy over the recorded decisions,
carrying its recurrent state along each rollout (teacher forcing).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..cli_common import DEFAULT_WORLD
from ..text import Tokenizer
from ..models.resnet import ResNet
from .cnn_pretrain import CNNPretrainConfig, pretrain_cnn
from .agent import DEFAULT_AGENT_CHECKPOINT, AgentConfig, ContinuousAgent
from .controller import go_to
from .encoding import make_encoder
from .env import Episode, load_episodes, open_env
from .policy import CrossModalPolicy, PolicyConfig
from .sgm import load_sgm
from .train_sgm import DEFAULT_CHECKPOINT as DEFAULT_SGM


@dataclass(frozen=True)
class ImitationConfig:
    stop_radius: float = 1.0
    min_progress: float = 0.5
    explore: float = 0.2
    rollouts_per_path: int = 2  # the first with ``explore``, the others with ``explore_more``
    dagger_rounds: int = 1  # student rollouts + continued training, after the teacher-forced training
    dagger_epochs: int = 10
    explore_more: float = 0.5
    epochs: int = 25
    batch_size: int = 16
    lr: float = 1e-3
    seed: int = 0


@dataclass
class Rollout:
    instructions: list[str]
    feats: list[torch.Tensor]  # per decision (K, D)
    geos: list[torch.Tensor]  # per decision (K, GEO_DIM)
    labels: list[int]  # 0 = STOP, k = subgoal k-1


def oracle_rollouts(agent: ContinuousAgent, world_dir, split: str, cfg: ImitationConfig, limit: int | None = None,
                    progress: bool = True, student: bool = False) -> list[Rollout]:
    """Teacher-labelled rollouts. ``student=False``: the teacher walks (``rollouts_per_path`` per path, all
    instructions share them). ``student=True`` (DAgger): the agent's current policy walks one random
    instruction per path, and stops when it chooses to; every visited state gets the teacher's label."""
    rng = np.random.default_rng(cfg.seed + (7 if student else 0))
    by_path: dict[str, list[Episode]] = defaultdict(list)
    for ep in load_episodes(world_dir, split):
        by_path[ep.episode_id.rsplit("_", 1)[0]].append(ep)
    paths = list(by_path.values())[:limit] if limit else list(by_path.values())
    env = open_env(world_dir, agent.config.view_size)
    encoder = make_encoder("sgm", agent.backbone)
    out = []
    reps = 1 if student else cfg.rollouts_per_path
    jobs = [(eps, cfg.explore if rep == 0 else cfg.explore_more) for rep in range(reps) for eps in paths]
    agent.policy.eval()
    for eps, explore in tqdm(jobs, desc="student rollouts" if student else "oracle rollouts", unit="rollout", disable=not progress):
        ep = eps[int(rng.integers(len(eps)))] if student else eps[0]
        env.reset(ep)
        r = Rollout([ep.instruction] if student else [e.instruction for e in eps], [], [], [])
        text, state = agent.encode_text(ep.instruction), agent.policy.initial_state(1)
        for step in range(agent.config.max_decisions):
            dec = agent.observe(env, encoder, step)
            d0 = env.geodesic_to_goal()
            targets = [s.position(env.position, env.heading) for s in dec.subgoals]
            dists = [env.geodesic_to_goal(t) for t in targets]
            best = int(np.argmin(dists)) if dists else -1
            stop = d0 <= cfg.stop_radius or best < 0 or dists[best] > d0 - cfg.min_progress
            r.feats.append(dec.features)
            r.geos.append(dec.geo)
            r.labels.append(0 if stop else best + 1)
            if student:
                if not targets:
                    break
                with torch.no_grad():
                    logits, state = agent.policy(text, state, dec.features[None], dec.geo[None],
                                                 torch.ones(1, len(targets), dtype=torch.bool), step)
                choice = int(logits[0].argmax())
                if choice == 0:
                    break
                go = choice - 1
            else:
                if stop:
                    break
                go = int(rng.integers(len(targets))) if rng.random() < explore else best
            go_to(env, targets[go], agent.config.max_actions)
        out.append(r)
    env.close()
    return out


def _batch(rollouts: list[Rollout], t: int, dim: int):
    """Decision ``t`` of each rollout that has one: padded (B, K, D), (B, K, G), mask, labels, rows."""
    rows = [i for i, r in enumerate(rollouts) if t < len(r.labels)]
    k = max(1, max(len(rollouts[i].feats[t]) for i in rows))
    vis = torch.zeros(len(rows), k, dim)
    geo = torch.zeros(len(rows), k, 5)
    mask = torch.zeros(len(rows), k, dtype=torch.bool)
    for j, i in enumerate(rows):
        n = len(rollouts[i].feats[t])
        vis[j, :n], geo[j, :n], mask[j, :n] = rollouts[i].feats[t], rollouts[i].geos[t], True
    labels = torch.tensor([rollouts[i].labels[t] for i in rows])
    return vis, geo, mask, labels, rows


def train_policy(rollouts: list[Rollout], tokenizer: Tokenizer, visual_dim: int, cfg: ImitationConfig,
                 max_text: int = 80, progress: bool = True, policy: CrossModalPolicy | None = None,
                 epochs: int | None = None) -> tuple[CrossModalPolicy, list[float]]:
    """Cross-entropy on the recorded decisions; continues training ``policy`` when given."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    policy = policy or CrossModalPolicy(PolicyConfig(len(tokenizer), visual_dim, max_text=max_text))
    epochs = cfg.epochs if epochs is None else epochs
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=1e-2)
    n_batches = math.ceil(len(rollouts) / cfg.batch_size)
    total = epochs * n_batches
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=total, pct_start=0.1) if total >= 20 else None
    losses = []
    bar = tqdm(total=epochs * n_batches, desc="policy", unit="batch", disable=not progress)
    for _ in range(epochs):
        policy.train()
        order = rng.permutation(len(rollouts))
        epoch_loss = []
        for i in range(0, len(order), cfg.batch_size):
            batch = [rollouts[j] for j in order[i : i + cfg.batch_size]]
            texts = [tokenizer.encode(r.instructions[rng.integers(len(r.instructions))], max_text) for r in batch]
            length = max(map(len, texts))
            text = torch.tensor([t + [0] * (length - len(t)) for t in texts])
            state = policy.initial_state(len(batch))
            total, count = 0.0, 0
            for t in range(max(len(r.labels) for r in batch)):
                vis, geo, mask, labels, rows = _batch(batch, t, visual_dim)
                idx = torch.tensor(rows)
                logits, new_state = policy(text[idx], state[idx], vis, geo, mask, t)
                total = total + F.cross_entropy(logits, labels, reduction="sum")
                count += len(rows)
                state = state.clone()
                state[idx] = new_state
            loss = total / count
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            opt.step()
            if sched is not None:
                sched.step()
            epoch_loss.append(loss.item())
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
        losses.append(float(np.mean(epoch_loss)))
    bar.close()
    return policy.eval(), losses


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ImitationConfig()
    parser.add_argument("--world", default=DEFAULT_WORLD)
    parser.add_argument("--sgm", default=str(DEFAULT_SGM), help="trained SGM checkpoint")
    parser.add_argument("--out", default=str(DEFAULT_AGENT_CHECKPOINT))
    parser.add_argument("--paths", type=int, default=None, help="first N training paths only")
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--rollouts-per-path", type=int, default=d.rollouts_per_path)
    parser.add_argument("--dagger-rounds", type=int, default=d.dagger_rounds)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--cnn-epochs", type=int, default=2, help="CNN pretraining on view labels (0: random frozen CNN)")
    parser.add_argument("--threads", type=int, default=1)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    cfg = ImitationConfig(epochs=args.epochs, seed=args.seed, rollouts_per_path=args.rollouts_per_path,
                          dagger_rounds=args.dagger_rounds)
    acfg = AgentConfig()
    cnn = ResNet(acfg.cnn).eval()
    cnn_info = {"pretrained": False}
    if args.cnn_epochs > 0:
        cnn_info = pretrain_cnn(cnn, args.world, acfg.view_size, CNNPretrainConfig(epochs=args.cnn_epochs, seed=args.seed))
        print(json.dumps({"cnn": cnn_info}))
    train_eps = load_episodes(args.world, "train")
    tok = Tokenizer.build([e.instruction for e in train_eps], min_count=2)
    agent = ContinuousAgent(load_sgm(args.sgm), cnn, CrossModalPolicy(PolicyConfig(len(tok), cnn.feature_dim)), tok, acfg)
    rollouts = oracle_rollouts(agent, args.world, "train", cfg, args.paths)
    t_data = time.perf_counter() - t0
    policy, losses = train_policy(rollouts, tok, cnn.feature_dim, cfg, acfg.max_text)
    agent.policy = policy
    for _ in range(cfg.dagger_rounds):
        rollouts += oracle_rollouts(agent, args.world, "train", cfg, args.paths, student=True)
        policy, more = train_policy(rollouts, tok, cnn.feature_dim, cfg, acfg.max_text, policy=policy, epochs=cfg.dagger_epochs)
        losses += more
        agent.policy = policy
    labels = [l for r in rollouts for l in r.labels]
    extra = {"rollouts": len(rollouts), "decisions": len(labels), "stop_fraction": float(np.mean(np.array(labels) == 0)),
             "losses": losses, "data_seconds": round(t_data, 1), "seconds": round(time.perf_counter() - t0, 1),
             "imitation": asdict(cfg), "world": str(args.world), "cnn": cnn_info}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    agent.save(out, extra)
    print(json.dumps({k: v for k, v in extra.items() if k != "losses"} | {"final_loss": losses[-1]}, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":  # python -m avln.continuous.train_agent
    import sys

    _p = argparse.ArgumentParser(prog="python -m avln.continuous.train_agent", description=__doc__.splitlines()[0])
    add_arguments(_p)
    sys.exit(run(_p.parse_args()))
