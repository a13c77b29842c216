"""``avln train agent`` / ``avln train all``: imitation learning of the reference agent.

Phase 1, teacher forcing: the agent walks the shortest path to the goal and every step is supervised
with the next hop (all steps of a batch of episodes run as one batch). Phase 2 adds student forcing
(DAgger-style): the agent follows actions sampled from its own policy and is supervised, at each state
it reaches, with the next hop of the shortest path from there (``NavGraph.shortest_path``) - so it learns
to recover from its own mistakes.

Panorama features are augmented the way avln will perturb them at test time: views outside a random
k-extension window are zeroed, and with some probability views take intermediate-block features (what
early exit produces). Navigable views are never perturbed, as in avln itself.

``--procs N`` trains data-parallel: N processes (rank 0 is the caller) each take every N-th episode of the
same global batch, and their gradients add up to the one-process gradient of the whole batch (for the
same dropout and augmentation draws; each rank draws its own), so two single-thread processes use 2
cores better than one process with two threads on this small model.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..geometry import NUM_VIEWS
from ..graph import NavGraph, load_graph
from ..mechanisms.kext import kext_keep, view_rank
from .env import MAX_STEPS, STOP, NavEnv, Observation, R2RTask, summarise
from .features import FeatureBank
from .model import (ANGLE_DIM, READOUT_MODES, AgentConfig, LabelReadout, NavAgent, StepInput, collate_steps,
                    make_step_input)
from .tokenizer import Tokenizer

#: (groups, weight, bias) of the ViT's label heads, see :meth:`LabelReadout.groups_and_weights`
Readout = tuple[tuple[tuple[str, int], ...], torch.Tensor, torch.Tensor]


@dataclass
class AgentTrainConfig:
    hidden: int = 128
    xmodal_layers: int = 3
    lang_layers: int = 2
    heads: int = 4
    dropout: float = 0.1
    feat_dropout: float = 0.0  # see AgentConfig.feat_dropout
    env_dropout: bool = False
    visited_flag: bool = False  # see AgentConfig.visited_flag
    readout: str = "off"  # see AgentConfig.readout ("off", "concat", "only")
    min_word_count: int = 2
    batch_size: int = 32
    teacher_iters: int = 800
    mixed_iters: int = 700  # teacher + student forcing
    lr: float = 8e-4
    weight_decay: float = 0.01
    warmup: int = 100
    label_smoothing: float = 0.05
    # feature augmentation (test-time robustness)
    p_kext: float = 0.4  # sample zeroes views outside a random k-extension window
    kext_max: int = 8
    p_random_drop: float = 0.15  # sample zeroes a random fraction (<= 60%) of non-navigable views
    p_exit: float = 0.3  # sample replaces non-navigable views by intermediate-block features
    aug_paths: int = 150  # generated paths per train house on top of R2R_train (see augment.py)
    agent_worlds: tuple[str, ...] = ()  # extra embedded worlds whose houses join the training set
    agent_world_aug_paths: int = 30  # generated paths per train house of each extra world
    eval_every: int = 500
    eval_items: int = 400  # per split during training (0 = all)
    seed: int = 0
    threads: int = 1  # torch threads per process
    #: data-parallel processes: each takes 1/procs of every batch and the gradients are summed, so
    #: ``procs`` single-threaded processes use the cores better than one process with ``procs`` threads
    #: on this small model. 1 keeps the single-process code path (and its seeded results) unchanged
    procs: int = 1


# ------------------------------------------------------------------ feature augmentation
def perturb_panorama(layers: np.ndarray, layer_ids: Sequence[int], navigable: Sequence[int], cfg: AgentTrainConfig,
                     rng: np.random.Generator) -> np.ndarray:
    """(L, 36, D) stored features -> one (36, D) panorama as avln might deliver it."""
    pano = layers[-1].copy()
    nav = np.zeros(NUM_VIEWS, bool)
    nav[list(navigable)] = True
    if len(layer_ids) > 1 and rng.random() < cfg.p_exit:
        rank = view_rank(np.flatnonzero(nav)) if nav.any() else np.full(NUM_VIEWS, NUM_VIEWS)
        # far views exit earlier: pick an earlier stored block with probability growing with rank
        for v in np.flatnonzero(~nav):
            if rng.random() < min(0.9, 0.15 * rank[v]):
                pano[v] = layers[rng.integers(0, len(layer_ids) - 1)][v]
    if rng.random() < cfg.p_kext and nav.any():
        mode = "index" if rng.random() < 0.5 else "angular"
        keep = kext_keep(np.flatnonzero(nav), int(rng.integers(0, cfg.kext_max + 1)), mode)
        pano[~keep] = 0.0
    elif rng.random() < cfg.p_random_drop:
        drop = (rng.random(NUM_VIEWS) < rng.random() * 0.6) & ~nav
        pano[drop] = 0.0
    return pano


# ------------------------------------------------------------------ episodes
@dataclass
class Episode:
    """One rollout in progress: env, task, history and the decisions recorded for the loss."""

    task: R2RTask
    env: NavEnv
    obs: Observation
    hist: list[np.ndarray] = field(default_factory=list)
    hist_angle: list[np.ndarray] = field(default_factory=list)

    def step_input(self, pano: np.ndarray) -> StepInput:
        d = pano.shape[1]
        hist = np.stack(self.hist) if self.hist else np.zeros((0, d), np.float32)
        hang = np.stack(self.hist_angle) if self.hist_angle else np.zeros((0, ANGLE_DIM), np.float32)
        return make_step_input(pano, self.obs.candidates, self.obs.heading, self.obs.elevation, hist, hang,
                               self.env.trajectory)

    def move(self, action: int, step: StepInput) -> None:
        if action != STOP:
            self.hist.append(step.cand[action])
            self.hist_angle.append(step.cand_angle[action])
        self.obs = self.env.step(action)


class Trainer:
    """Owns the data (items, graphs, feature bank) and runs teacher / student forcing iterations."""

    def __init__(self, agent: NavAgent, items: Sequence, connectivity_dir: str | Path, bank: FeatureBank,
                 cfg: AgentTrainConfig, rank: int = 0, world: int = 1):
        """``rank`` / ``world``: this process's share of every batch under data-parallel training. All
        ranks draw the same global batches (one shared order generator) and take every ``world``-th
        item; augmentation and student actions use a per-rank generator."""
        self.agent, self.items, self.bank, self.cfg = agent, list(items), bank, cfg
        self.connectivity_dir = Path(connectivity_dir)
        self.rank, self.world = rank, world
        self.rng = np.random.default_rng(cfg.seed if world == 1 else [cfg.seed, rank])
        self.order_rng = self.rng if world == 1 else np.random.default_rng(cfg.seed)
        self.order: list[int] = []

    def graph(self, scan: str) -> NavGraph:
        return load_graph(self.connectivity_dir, scan)

    def sample_items(self, n: int) -> list:
        """The next ``n`` items of the global order; under data-parallel training, this rank's share."""
        if len(self.order) < n:
            self.order += list(self.order_rng.permutation(len(self.items)))
        picked, self.order = self.order[:n], self.order[n:]
        return [self.items[i] for i in picked[self.rank::self.world]]

    def observe(self, ep: Episode, augment: bool) -> StepInput:
        key = (ep.obs.scan, ep.obs.viewpoint)
        if augment:
            nav = [c.view_index for c in ep.obs.candidates]
            pano = perturb_panorama(self.bank.all_layers(*key), self.bank.layers, nav, self.cfg, self.rng)
        else:
            pano = self.bank(*key)
        return ep.step_input(pano)

    def new_episodes(self, items: Sequence) -> list[Episode]:
        eps = []
        for it in items:
            task = R2RTask(it, self.graph(it.scan))
            env = NavEnv(self.connectivity_dir, None, MAX_STEPS)
            eps.append(Episode(task, env, task.reset(env)))
        return eps

    def encode_language(self, items: Sequence) -> tuple[torch.Tensor, torch.Tensor]:
        ids = [self.agent.tokenizer.encode(it.instruction, self.agent.cfg.max_instr_len) for it in items]
        tok, pad = self.agent.encode_ids(ids)
        return self.agent.encode_language(tok, pad), pad

    def teacher_loss(self, items: Sequence) -> torch.Tensor:
        """Teacher forcing: every step of the shortest-path walks, as one batch (mean over steps)."""
        return self._teacher(items, reduce="mean")[0]

    def teacher_terms(self, items: Sequence) -> tuple[torch.Tensor, int]:
        """Teacher forcing's summed loss and its number of steps (data-parallel ranks add both up)."""
        return self._teacher(items, reduce="sum")

    def _teacher(self, items: Sequence, reduce: str) -> tuple[torch.Tensor, int]:
        steps, targets, owner = [], [], []
        for i, ep in enumerate(self.new_episodes(items)):
            while not ep.env.done:
                step = self.observe(ep, augment=True)
                a = ep.task.teacher_action(ep.obs)
                steps.append(step)
                targets.append(len(ep.obs.candidates) if a == STOP else a)
                owner.append(i)
                if a == STOP:
                    break
                ep.move(a, step)
        lang, pad = self.encode_language(items)
        logits = self.agent(lang, pad, collate_steps(steps, owner))
        return self._loss(logits, targets, [len(s.cand) for s in steps], reduce=reduce), len(steps)

    def student_loss(self, items: Sequence) -> torch.Tensor:
        """Student forcing: follow sampled actions, supervise with the shortest-path next hop."""
        total, count = self.student_terms(items)
        return total / max(count, 1)

    def student_terms(self, items: Sequence) -> tuple[torch.Tensor, int]:
        """Student forcing's summed loss over all decisions and their number."""
        eps = self.new_episodes(items)
        lang, pad = self.encode_language(items)
        losses, count = [], 0
        for _ in range(MAX_STEPS + 1):
            active = [i for i, ep in enumerate(eps) if not ep.env.done]
            if not active:
                break
            steps = [self.observe(eps[i], augment=True) for i in active]
            targets = []
            for i in active:
                a = eps[i].task.teacher_action(eps[i].obs)
                targets.append(len(eps[i].obs.candidates) if a == STOP else a)
            logits = self.agent(lang, pad, collate_steps(steps, active))
            losses.append(self._loss(logits, targets, [len(s.cand) for s in steps], reduce="sum"))
            count += len(active)
            with torch.no_grad():
                probs = F.softmax(logits.float(), dim=-1).numpy()
            for row, i in enumerate(active):
                p = np.nan_to_num(probs[row]).astype(np.float64)
                choice = int(self.rng.choice(len(p), p=p / p.sum()))
                n_c = len(eps[i].obs.candidates)
                eps[i].move(STOP if choice >= n_c else choice, steps[row])
        return torch.stack(losses).sum(), count

    def _loss(self, logits: torch.Tensor, targets: Sequence[int], n_cands: Sequence[int],
              reduce: str = "mean") -> torch.Tensor:
        # STOP is the last column; map each target to its column in the padded logits
        c_pad = logits.shape[1] - 1
        cols = torch.tensor([c_pad if t == n else t for t, n in zip(targets, n_cands)])
        loss = F.cross_entropy(logits, cols, reduction=reduce, label_smoothing=0.0)
        if self.cfg.label_smoothing > 0:  # smooth only over valid columns (padded ones are -inf)
            logp = F.log_softmax(logits, -1)
            valid = torch.isfinite(logits)
            smooth = -(logp.masked_fill(~valid, 0).sum(-1) / valid.sum(-1))
            smooth = smooth.sum() if reduce == "sum" else smooth.mean()
            loss = (1 - self.cfg.label_smoothing) * loss + self.cfg.label_smoothing * smooth
        return loss


# ------------------------------------------------------------------ evaluation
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


# ------------------------------------------------------------------ training loop
def build_agent(items: Sequence, cfg: AgentTrainConfig, img_dim: int, readout: Readout | None = None) -> NavAgent:
    """``readout``: the ViT's label heads as ``LabelReadout.groups_and_weights`` returns them (needed
    when ``cfg.readout`` is not "off")."""
    tok = Tokenizer.build((it.instruction for it in items), min_count=cfg.min_word_count)
    if cfg.readout != "off" and readout is None:
        raise ValueError(f"readout={cfg.readout!r} needs the ViT's label heads (vit.pt from `avln train vit`)")
    groups = readout[0] if cfg.readout != "off" else ()
    acfg = AgentConfig(vocab_size=len(tok), img_dim=img_dim, hidden=cfg.hidden, heads=cfg.heads,
                       lang_layers=cfg.lang_layers, xmodal_layers=cfg.xmodal_layers, dropout=cfg.dropout,
                       feat_dropout=cfg.feat_dropout, env_dropout=cfg.env_dropout,
                       visited_flag=cfg.visited_flag, readout=cfg.readout, readout_groups=groups)
    agent = NavAgent(acfg, tok)
    if cfg.readout != "off":
        with torch.no_grad():
            agent.view_embed.readout.weight.copy_(readout[1])
            agent.view_embed.readout.bias.copy_(readout[2])
    return agent


def lr_at(it: int, total: int, cfg: AgentTrainConfig) -> float:
    if it < cfg.warmup:
        return cfg.lr * (it + 1) / cfg.warmup
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (it - cfg.warmup) / max(1, total - cfg.warmup))))


def train_agent(items: Sequence, connectivity_dir: str | Path, bank: FeatureBank, cfg: AgentTrainConfig,
                val: dict[str, Sequence] | None = None, val_features=None,
                readout: Readout | None = None) -> tuple[NavAgent, dict]:
    """Teacher forcing, then teacher + student forcing. ``val``: split -> items, evaluated every
    ``eval_every`` iterations with ``val_features`` (defaults to the bank). With ``cfg.procs > 1`` this
    process is rank 0 of a data-parallel group and spawns the other ranks."""
    if cfg.procs > 1:
        return _train_data_parallel(items, connectivity_dir, bank, cfg, val, val_features, readout)
    return _train(items, connectivity_dir, bank, cfg, val, val_features, readout)


def _train(items: Sequence, connectivity_dir: str | Path, bank: FeatureBank, cfg: AgentTrainConfig,
           val: dict[str, Sequence] | None, val_features, readout: Readout | None,
           group: "GradientSum | None" = None) -> tuple[NavAgent, dict]:
    rank = group.rank if group else 0
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    img_dim = int(bank.data.shape[-1])
    agent = build_agent(items, cfg, img_dim, readout)  # the same initial weights on every rank
    if group:
        torch.manual_seed(cfg.seed + 7919 * (rank + 1))  # ranks drop different units
    trainer = Trainer(agent, items, connectivity_dir, bank, cfg, rank, group.world if group else 1)
    params = [p for p in agent.parameters() if p.requires_grad]
    opt = torch.optim.AdamW([{"params": [p for p in params if p.ndim >= 2], "weight_decay": cfg.weight_decay},
                             {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=cfg.lr)
    total = cfg.teacher_iters + cfg.mixed_iters
    log, smooth, t0 = [], None, time.time()
    eval_rng = random.Random(cfg.seed)
    val_sets = {k: (eval_rng.sample(list(v), cfg.eval_items) if cfg.eval_items and len(v) > cfg.eval_items else list(v))
                for k, v in (val or {}).items()}
    bar = tqdm(range(total), desc="train agent", unit="it", dynamic_ncols=True, disable=rank != 0)
    for it in bar:
        agent.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(it, total, cfg)
        half = cfg.batch_size // 2
        if group is None:
            if it < cfg.teacher_iters:
                loss = trainer.teacher_loss(trainer.sample_items(cfg.batch_size))
            else:
                loss = 0.5 * trainer.teacher_loss(trainer.sample_items(half)) + \
                    0.5 * trainer.student_loss(trainer.sample_items(cfg.batch_size - half))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            lv = float(loss.detach())
        else:  # every rank's summed loss over the global step counts: the summed gradients are the global mean's
            if it < cfg.teacher_iters:
                terms = [trainer.teacher_terms(trainer.sample_items(cfg.batch_size))]
            else:
                terms = [trainer.teacher_terms(trainer.sample_items(half)),
                         trainer.student_terms(trainer.sample_items(cfg.batch_size - half))]
            counts = group.sum_counts([n for _, n in terms])
            loss = sum(s / max(n, 1) for (s, _), n in zip(terms, counts)) / len(terms)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            lv = group.sum_gradients(params, loss.detach())
        torch.nn.utils.clip_grad_norm_(params, 2.0)
        opt.step()
        smooth = lv if smooth is None else 0.98 * smooth + 0.02 * lv
        bar.set_postfix(loss=f"{smooth:.3f}", phase="tf" if it < cfg.teacher_iters else "tf+sf")
        if rank == 0 and val_sets and ((it + 1) % cfg.eval_every == 0 or it + 1 == total):
            res = {k: evaluate(agent, v, connectivity_dir, val_features or bank) for k, v in val_sets.items()}
            log.append({"iter": it + 1, "loss": smooth, "wall_s": time.time() - t0,
                        **{f"{k}_sr": r["success"] for k, r in res.items()}})
            tqdm.write(json.dumps(log[-1]))
    if group:
        group.check_in_sync(params)
    agent.eval()
    return agent, {"config": asdict(cfg), "log": log, "final_loss": smooth, "wall_s": time.time() - t0,
                   "vocab_size": len(agent.tokenizer), "params": sum(p.numel() for p in agent.parameters())}


# ------------------------------------------------------------------ data-parallel training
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
                        cfg: AgentTrainConfig, readout: Readout | None) -> None:
    torch.set_num_threads(cfg.threads)
    group = GradientSum(rank, cfg.procs, init_file)
    try:
        _train(items, connectivity_dir, bank, cfg, None, None, readout, group)
    finally:
        group.close()


def _train_data_parallel(items: Sequence, connectivity_dir: str | Path, bank: FeatureBank, cfg: AgentTrainConfig,
                         val, val_features, readout: Readout | None) -> tuple[NavAgent, dict]:
    """Rank 0 here (it evaluates and returns the agent), ranks 1.. in spawned processes."""
    import tempfile

    import torch.multiprocessing as mp

    if cfg.batch_size // 2 < cfg.procs:
        raise ValueError(f"batch size {cfg.batch_size} is too small for {cfg.procs} processes: every rank needs "
                         "an episode of each half-batch (batch size >= 2 x procs)")
    ctx = mp.get_context("spawn")  # fork is unsafe once torch's thread pools exist
    with tempfile.TemporaryDirectory(prefix="avln-dp-") as rendezvous:
        init_file = str(Path(rendezvous) / "init")
        workers = [ctx.Process(target=_data_parallel_rank, daemon=True,
                               args=(r, init_file, list(items), str(connectivity_dir), bank, cfg, readout))
                   for r in range(1, cfg.procs)]
        for w in workers:
            w.start()
        group = GradientSum(0, cfg.procs, init_file)
        try:
            result = _train(items, connectivity_dir, bank, cfg, val, val_features, readout, group)
        finally:
            group.close()
            for w in workers:
                w.join(timeout=60)
    bad = [w.exitcode for w in workers if w.exitcode != 0]
    if bad:
        raise RuntimeError(f"a data-parallel training process failed (exit codes {bad})")
    return result


# ------------------------------------------------------------------ CLI
DEFAULT_RUN = "runs/reference"


def _add_agent_options(parser: argparse.ArgumentParser) -> None:
    d = AgentTrainConfig()
    parser.add_argument("--teacher-iters", type=int, default=d.teacher_iters)
    parser.add_argument("--mixed-iters", type=int, default=d.mixed_iters)
    parser.add_argument("--agent-batch-size", type=int, default=d.batch_size)
    parser.add_argument("--agent-lr", type=float, default=d.lr)
    parser.add_argument("--hidden", type=int, default=d.hidden)
    parser.add_argument("--xmodal-layers", type=int, default=d.xmodal_layers)
    parser.add_argument("--eval-every", type=int, default=d.eval_every)
    parser.add_argument("--procs", type=int, default=d.procs,
                        help="data-parallel agent training processes, each with --threads torch threads (2 "
                             "single-threaded processes beat 1 process with 2 threads on this small model; "
                             "results are seeded per procs and threads)")
    parser.add_argument("--feat-dropout", type=float, default=d.feat_dropout,
                        help="dropout on view features before the agent projects them")
    parser.add_argument("--env-dropout", action="store_true",
                        help="one feature-dropout mask per sample, shared by all its views (EnvDrop-style)")
    parser.add_argument("--visited-flag", action="store_true",
                        help="mark candidates that lead back to a visited viewpoint (stops oscillation)")
    parser.add_argument("--readout", choices=READOUT_MODES, default=d.readout,
                        help="feed the agent the ViT's frozen label-head predictions per view, next to "
                             "(concat) or instead of (only) the CLS feature")
    parser.add_argument("--aug-paths", type=int, default=d.aug_paths,
                        help="extra generated paths per train house (3 instructions each; 0 = R2R_train only)")
    parser.add_argument("--agent-world", action="append", default=[], metavar="DIR",
                        help="another embedded world whose houses (all splits) also train the agent; refused if "
                             "it holds a val_unseen house of --world (repeatable)")
    parser.add_argument("--agent-world-aug-paths", type=int, default=d.agent_world_aug_paths,
                        help="generated paths per train house of each --agent-world")
    parser.add_argument("--feature-layers", default="4,6,8,10",
                        help="intermediate ViT blocks cached for early-exit augmentation ('' = none)")
    parser.add_argument("--p-kext", type=float, default=d.p_kext,
                        help="probability a training panorama is masked to a random k-extension window")
    parser.add_argument("--p-random-drop", type=float, default=d.p_random_drop,
                        help="probability a training panorama loses a random share of its non-navigable views")
    parser.add_argument("--p-exit", type=float, default=d.p_exit,
                        help="probability a training panorama's far views take intermediate-block features")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="worlds/default", help="embedded world directory")
    parser.add_argument("--out", default=DEFAULT_RUN, help="run directory holding vit.pt; features and the "
                        "checkpoint are written here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (results are seeded per thread count)")
    parser.add_argument("--install", action="store_true",
                        help="also copy the checkpoint + card into avln/checkpoints (the shipped one)")
    _add_agent_options(parser)


def add_all_arguments(parser: argparse.ArgumentParser) -> None:
    from . import pretrain_vit

    pretrain_vit.add_arguments(parser)  # --world --out --steps --batch-size --lr --seed --threads
    parser.add_argument("--vit-threads", type=int, default=None,
                        help="torch threads for the ViT pretraining only (default: --threads); results are "
                             "seeded per thread count, so the shipped recipe names both")
    parser.add_argument("--vit-seed", type=int, default=None,
                        help="seed of the ViT pretraining only (default: --seed); the shipped agent is seed 1 "
                             "on the seed-0 ViT")
    parser.add_argument("--install", action="store_true",
                        help="also copy the checkpoint + card into avln/checkpoints (the shipped one)")
    _add_agent_options(parser)


def agent_config_from_args(args: argparse.Namespace) -> AgentTrainConfig:
    return AgentTrainConfig(teacher_iters=args.teacher_iters, mixed_iters=args.mixed_iters,
                            batch_size=args.agent_batch_size, lr=args.agent_lr, hidden=args.hidden,
                            xmodal_layers=args.xmodal_layers, eval_every=args.eval_every, seed=args.seed,
                            aug_paths=args.aug_paths, feat_dropout=args.feat_dropout,
                            env_dropout=args.env_dropout, visited_flag=args.visited_flag,
                            readout=getattr(args, "readout", "off"),
                            agent_worlds=tuple(str(w) for w in getattr(args, "agent_world", None) or ()),
                            agent_world_aug_paths=getattr(args, "agent_world_aug_paths", 30),
                            p_kext=getattr(args, "p_kext", AgentTrainConfig.p_kext),
                            p_random_drop=getattr(args, "p_random_drop", AgentTrainConfig.p_random_drop),
                            p_exit=getattr(args, "p_exit", AgentTrainConfig.p_exit),
                            threads=args.threads, procs=getattr(args, "procs", 1))


def _feature_layers(args: argparse.Namespace) -> tuple[int, ...]:
    return tuple(int(x) for x in str(args.feature_layers).split(",") if x.strip())


def world_viewpoints(world: str | Path) -> list[tuple[str, str]]:
    """(scan, viewpoint) of every house that a train or validation split uses: what a feature bank covers."""
    from .data import load_items, scan_viewpoints

    scans = sorted({it.scan for split in ("train", "val_seen", "val_unseen") for it in load_items(world, split)})
    return scan_viewpoints(world, scans)


def training_items(world: str | Path, cfg: AgentTrainConfig) -> tuple[list, int]:
    """R2R_train of the world plus ``cfg.aug_paths`` generated paths per train house, and how many of
    them are R2R_train's."""
    from .data import load_items

    items = load_items(world, "train")
    n_r2r = len(items)
    if cfg.aug_paths > 0:
        from .augment import augmented_items

        items = items + augmented_items(world, cfg.aug_paths, cfg.seed)
    print(f"training on {len(items)} instructions ({n_r2r} R2R_train + {len(items) - n_r2r} generated)")
    return items, n_r2r


def ensure_features(vit, world: str | Path, out: Path, layers: Sequence[int],
                    name: str = "features.h5") -> FeatureBank:
    """Feature bank of every train / val house viewpoint, cached as ``out/<name>``."""
    from .data import open_store
    from .features import extract_features, vit_fingerprint

    path = out / name
    vps = world_viewpoints(world)
    if path.is_file():
        bank = FeatureBank.load(path)
        want = tuple(sorted({l for l in layers if 1 <= l < vit.depth})) + (vit.depth,)
        if bank.layers == want and all(k in bank for k in vps) and bank.source in ("", vit_fingerprint(vit)):
            print(f"using cached features {path} ({len(bank)} viewpoints)")
            return bank
    bank = extract_features(vit, open_store(world), vps, layers)
    bank.save(path)
    return bank


def with_agent_worlds(vit, world: str | Path, out: Path, cfg: AgentTrainConfig, bank: FeatureBank,
                      layers: Sequence[int]) -> tuple[FeatureBank, Path, list]:
    """The training set grown by ``cfg.agent_worlds``: (merged feature bank, merged connectivity directory,
    the extra worlds' instructions). Each extra world's features are cached as
    ``out/features-<tag>-<world content hash>.h5`` (scan and viewpoint names repeat across worlds)."""
    from .augment import extra_world_items, merged_connectivity, tagged_scan, world_tag
    from .data import world_sha256

    tags = [world_tag(w) for w in cfg.agent_worlds]
    if len(set(tags)) != len(tags):
        raise ValueError(f"--agent-world directories need distinct names (their scans are renamed <scan>@<name>): {tags}")
    parts, extra = [(bank, str)], []
    for w, tag in zip(cfg.agent_worlds, tags):
        items = extra_world_items(world, w, cfg.agent_world_aug_paths, cfg.seed)  # refuses a leaking world first
        parts.append((ensure_features(vit, w, out, layers, name=f"features-{tag}-{world_sha256(w)[:10]}.h5"),
                      lambda s, tag=tag: tagged_scan(s, tag)))
        print(f"  + {len(items)} instructions of {w} ({len({it.scan for it in items})} houses)")
        extra += items
    conn = merged_connectivity(world, list(cfg.agent_worlds), out / "connectivity")
    return FeatureBank.merged(parts), conn, extra


def _load_run_vit(out: Path):
    """The run's ViT (fp16-rounded, eval) and the rest of ``vit.pt`` (its label heads and summary)."""
    from ..models.vit import vit_tiny
    from .checkpoint import round_to_fp16_

    path = out / "vit.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run `avln train vit --out {out}` first")
    state = torch.load(path, map_location="cpu", weights_only=False)
    vit = vit_tiny(img_size=112)
    vit.load_state_dict(state["vit"])
    return round_to_fp16_(vit).eval(), state


def _readout_of(vit_state: dict, path: Path) -> Readout:
    """The label heads saved with the run's ViT, as the agent's frozen readout."""
    if "heads" not in vit_state or "targets" not in vit_state.get("summary", {}):
        raise ValueError(f"{path} has no label heads: --readout needs a ViT from `avln train vit`")
    return LabelReadout.groups_and_weights(vit_state["heads"], vit_state["summary"]["targets"])


def run(args: argparse.Namespace, trained_with: str = "avln train agent") -> int:
    from .data import load_items, world_sha256

    cfg = agent_config_from_args(args)
    torch.set_num_threads(cfg.threads * cfg.procs)  # feature extraction uses every core the agent stage has
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    vit, vit_state = _load_run_vit(out)
    bank = ensure_features(vit, args.world, out, _feature_layers(args))
    train_items, n_r2r = training_items(args.world, cfg)
    conn = Path(args.world) / "connectivity"
    if cfg.agent_worlds:
        bank, conn, extra = with_agent_worlds(vit, args.world, out, cfg, bank, _feature_layers(args))
        train_items += extra
    t_feat = time.time() - t0
    torch.set_num_threads(cfg.threads)
    val = {s: load_items(args.world, s) for s in ("val_seen", "val_unseen")}
    readout = _readout_of(vit_state, out / "vit.pt") if cfg.readout != "off" else None
    agent, summary = train_agent(train_items, conn, bank, cfg, val, readout=readout)
    final = {s: evaluate(agent, v, conn, bank, desc=f"eval {s}") for s, v in val.items()}
    print(json.dumps({s: {k: round(x, 4) for k, x in r.items()} for s, r in final.items()}, indent=1))
    import sys

    meta = {
        "trained_with": trained_with,
        "command": "avln " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("avln") else None,
        "world": str(args.world),
        "world_sha256": world_sha256(args.world),
        "agent_worlds_sha256": {w: world_sha256(w) for w in cfg.agent_worlds},
        "torch": str(torch.__version__),
        "threads": cfg.threads,
        "procs": cfg.procs,
        "fp16_weights": True,
        "seed": cfg.seed,
        "vit_pretraining": {k: v for k, v in vit_state.get("summary", {}).items() if k != "history"},
        "features": {"layers": list(bank.layers), "viewpoints": len(bank), "wall_s": round(t_feat, 1)},
        "agent_training": {**summary, "instructions": len(train_items), "r2r_train_instructions": n_r2r},
        "eval_full_features": final,
        "sr": {s: r["success"] for s, r in final.items()},
    }
    _save(out, vit, agent, meta, install=args.install)
    return 0


def _save(out: Path, vit, agent, meta: dict, install: bool) -> None:
    import shutil

    from .checkpoint import CARD_NAME, CHECKPOINT_NAME, default_checkpoint_path, save_reference

    ckpt = save_reference(out / CHECKPOINT_NAME, vit, agent, meta)
    (out / CARD_NAME).write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {ckpt} ({ckpt.stat().st_size / 1e6:.1f} MB)")
    if install:
        dst = default_checkpoint_path()
        shutil.copyfile(ckpt, dst)
        shutil.copyfile(out / CARD_NAME, dst.with_name(CARD_NAME))
        print(f"installed as {dst}")


def run_all(args: argparse.Namespace) -> int:
    from . import pretrain_vit

    t0 = time.time()
    vit_threads, vit_seed = getattr(args, "vit_threads", None), getattr(args, "vit_seed", None)
    pretrain_vit.run(argparse.Namespace(**{**vars(args), "threads": vit_threads or args.threads,
                                           "seed": args.seed if vit_seed is None else vit_seed}))
    rc = run(args, trained_with="avln train all")
    print(f"avln train all: {time.time() - t0:.0f} s")
    return rc
