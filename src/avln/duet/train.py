"""Training the DUET-like agent with the reference agent's imitation recipe (``avln train duet``).

The recipe is the reference agent's, through its own pieces: the same training items (R2R_train + generated
paths, plus ``--agent-world`` houses), the same cached feature banks of the same ViT (the shipped one by
default), the same test-time-like feature augmentation (:func:`avln.agent.perturb.perturb_panorama`:
k-extension windows, random drops, early-exit features), the same optimiser, schedule and data-parallel
ranks (:func:`avln.agent.trainer.train_loop` with a :class:`~avln.agent.trainer.Policy`), and teacher
forcing then teacher + student forcing. What differs is the action space: episodes run in the harness's
own :class:`~avln.episodes.GraphEnv`, so a sampled global action is a real Jump (shortest observed path, one
decision), and the teacher is DUET's shortest-path expert over the map
(:func:`avln.duet.map.expert_node`). The loss is DUET's: cross-entropy of the fused scores plus the global
and the local branch's own (the local target is the next hop of the shortest path, STOP at the goal).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..agent.trainer import Policy, Trainer
from ..episodes import FeatureObserver, GraphEnv, mean_metrics, run_episodes
from ..interfaces import Stop
from ..tasks import STOP_ACTION, Task, task_for
from ..text import Tokenizer
from .agent import DuetAgent, node_action
from .config import DuetTrainConfig, config_from_args
from .map import TopoMap, expert_node
from .model import DuetConfig, DuetPolicy, DuetStep, collate, make_step

def build_duet(items: Sequence, cfg: DuetTrainConfig, img_dim: int, readout=None) -> DuetPolicy:
    if getattr(cfg, "readout", "off") != "off" or readout is not None:
        raise ValueError("the DUET-like agent has no label readout (--readout off)")
    tok = Tokenizer.build((it.instruction for it in items), min_count=cfg.min_word_count)
    return DuetPolicy(DuetConfig(vocab_size=len(tok), img_dim=img_dim, hidden=cfg.hidden, heads=cfg.heads,
                                 lang_layers=cfg.lang_layers, local_layers=cfg.xmodal_layers,
                                 global_layers=getattr(cfg, "global_layers", 2), dropout=cfg.dropout,
                                 feat_dropout=cfg.feat_dropout, env_dropout=cfg.env_dropout), tok)


def rollouts(agent: DuetPolicy, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None, task: str | None = "r2r"):
    """Greedy batched episodes of ``task`` (default R2R; None: the items' own ``dataset``, which must be one)
    through the harness's loop with ``features(scan, vp) -> (36, D)``, in the order of ``items``."""
    from ..agent.rollouts import items_task

    items = list(items)
    task = items_task(items) if task is None else task
    return run_episodes(items, task_for(task), GraphEnv(connectivity_dir), DuetAgent(agent), FeatureObserver(features),
                        batch_size=batch_size, progress=desc)


def evaluate(agent: DuetPolicy, items: Sequence, connectivity_dir: str | Path, features, batch_size: int = 64,
             desc: str | None = None, task: str | None = "r2r") -> dict[str, float]:
    records = rollouts(agent, items, connectivity_dir, features, batch_size, desc, task)
    return {**mean_metrics(records), "n": len(records)}


class _Rollout:
    """One training episode of ``task`` (its start and step limit) in the harness's environment, with the
    agent's map."""

    def __init__(self, env: GraphEnv, item, task: Task):
        self.item, self.task = item, task
        self.ep = env.reset(item, task.start(item))
        self.map = TopoMap(self.ep.viewpoint)

    @property
    def done(self) -> bool:
        return self.ep.done


class DuetTrainer(Trainer):
    """Teacher and student forcing of the DUET-like policy; batching, augmentation, item order and each item's
    task (:meth:`~avln.agent.trainer.Trainer.task_of`: start, step limit, teacher's goal) are the reference
    :class:`~avln.agent.trainer.Trainer`'s."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.env = GraphEnv(self.connectivity_dir)

    def _observe(self, r: _Rollout, augment: bool = True) -> DuetStep:
        ep = r.ep
        pano = self.panorama(ep.start.scan, ep.viewpoint, ep.candidates, augment)
        r.map.observe(ep.viewpoint, pano, ep.candidates, ep.decisions)
        return make_step(r.map, pano, ep.candidates, ep.heading, ep.elevation, self.agent.cfg.max_steps)

    def _targets(self, r: _Rollout, step: DuetStep) -> tuple[int, int, str | None]:
        """(fused / global column, local column, expert node): column 0 = STOP. Both targets head for the
        task's teacher goal (:meth:`avln.tasks.Task.teacher_goal`: R2R-Back's midstop first, a region's
        nearest viewpoint)."""
        ep, task = r.ep, r.task
        goal = task.teacher_goal(ep.graph, ep.viewpoint, r.item, ep.trajectory)
        node = expert_node(r.map, ep.graph, goal, revisit=self.agent.cfg.revisit)
        g = 0 if node is None else 1 + step.node_ids.index(node)
        a = (task.teacher_action(ep.graph, ep.viewpoint, ep.candidates, r.item, ep.trajectory) if ep.candidates
             else STOP_ACTION)
        return g, 0 if a == STOP_ACTION else 1 + a, node

    def duet_loss(self, out, g_targets: Sequence[int], l_targets: Sequence[int], reduce: str) -> torch.Tensor:
        g = torch.as_tensor(list(g_targets))
        loss = _ce(out.fused, g, self.cfg.label_smoothing, reduce)
        w = getattr(self.cfg, "branch_loss", 1.0)
        if w:
            loss = loss + w * (_ce(out.global_, g, self.cfg.label_smoothing, reduce)
                               + _ce(out.local, torch.as_tensor(list(l_targets)), self.cfg.label_smoothing, reduce))
        return loss

    def _teacher(self, items: Sequence, reduce: str) -> tuple[torch.Tensor, int]:
        """Walk the expert's choices (the shortest path); every decision in one forward pass."""
        steps, gt, lt, owner = [], [], [], []
        for i, it in enumerate(items):
            r = _Rollout(self.env, it, self.task_of(it))
            while not r.done:
                step = self._observe(r)
                g, l, node = self._targets(r, step)
                steps.append(step)
                gt.append(g)
                lt.append(l)
                owner.append(i)
                if node is None:
                    break
                self.env.step(r.ep, node_action(node, r.ep.candidates))
        lang, pad = self.encode_language(items)
        out = self.agent(lang, pad, collate(steps, owner))
        return self.duet_loss(out, gt, lt, reduce), len(steps)

    def student_terms(self, items: Sequence) -> tuple[torch.Tensor, int]:
        """Follow actions sampled from the fused scores (Moves and Jumps); supervise with the expert."""
        rolls = [_Rollout(self.env, it, self.task_of(it)) for it in items]
        lang, pad = self.encode_language(items)
        losses, count = [], 0
        while True:
            active = [i for i, r in enumerate(rolls) if not r.done]
            if not active:
                break
            steps = [self._observe(rolls[i]) for i in active]
            targets = [self._targets(rolls[i], s) for i, s in zip(active, steps)]
            out = self.agent(lang, pad, collate(steps, active))
            losses.append(self.duet_loss(out, [t[0] for t in targets], [t[1] for t in targets], reduce="sum"))
            count += len(active)
            with torch.no_grad():
                probs = F.softmax(out.fused.float(), dim=-1).numpy()
            for row, i in enumerate(active):
                p = np.nan_to_num(probs[row]).astype(np.float64)
                choice = int(self.rng.choice(len(p), p=p / p.sum()))
                node = None if choice == 0 else steps[row].node_ids[choice - 1]
                r = rolls[i]
                self.env.step(r.ep, Stop() if node is None else node_action(node, r.ep.candidates))
        return torch.stack(losses).sum(), count


def _ce(logits: torch.Tensor, cols: torch.Tensor, smoothing: float, reduce: str) -> torch.Tensor:
    """Cross-entropy, label smoothing over the finite (valid) columns only (as the reference agent's)."""
    loss = F.cross_entropy(logits, cols, reduction=reduce)
    if smoothing > 0:
        logp = F.log_softmax(logits, -1)
        valid = torch.isfinite(logits)
        smooth = -(logp.masked_fill(~valid, 0).sum(-1) / valid.sum(-1))
        smooth = smooth.sum() if reduce == "sum" else smooth.mean()
        loss = (1 - smoothing) * loss + smoothing * smooth
    return loss


#: what ``train_loop`` trains for ``avln train duet``
DUET = Policy(build=build_duet, trainer=DuetTrainer, evaluate=evaluate)


# ------------------------------------------------------------------ the command


def load_vit(path: str | Path | None):
    """(ViT, description): from a reference checkpoint (default: the shipped one) or a run's ``vit.pt``."""
    from ..agent.checkpoint import default_checkpoint_path, load_reference

    path = Path(path) if path else default_checkpoint_path()
    if path.name == "vit.pt":
        from ..agent.pipeline import _load_run_vit

        return _load_run_vit(path.parent)[0], str(path)
    return load_reference(path).vit.eval(), str(path)  # saved as fp16: what the loaded ViT computes


def run(args: argparse.Namespace) -> int:
    from ..agent.data import world_sha256
    from ..agent.pipeline import train_agent, training_data, validation_items
    from .model import param_count

    cfg = config_from_args(args)
    if cfg.readout != "off":
        from ..errors import DataError

        raise DataError("--readout is not supported by the DUET-like agent")
    torch.set_num_threads(cfg.threads * cfg.procs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    vit, vit_from = load_vit(args.vit)
    bank, conn, train_items, n_r2r = training_data(vit, args, cfg, out)
    t_feat = time.time() - t0
    torch.set_num_threads(cfg.threads)
    val = validation_items(args.world)
    agent, summary = train_agent(train_items, conn, bank, cfg, val, policy=DUET)
    final = {s: evaluate(agent, v, conn, bank, desc=f"eval {s}") for s, v in val.items()}
    print(json.dumps({s: {k: round(x, 4) for k, x in r.items()} for s, r in final.items()}, indent=1))
    import sys

    meta = {
        "trained_with": "avln train duet",
        "command": "avln " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("avln") else None,
        "world": str(args.world), "world_sha256": world_sha256(args.world),
        "agent_worlds_sha256": {w: world_sha256(w) for w in cfg.agent_worlds},
        "vit_from": vit_from, "torch": str(torch.__version__), "threads": cfg.threads, "procs": cfg.procs,
        "seed": cfg.seed, "fp16_weights": True, "params": param_count(agent),
        "features": {"layers": list(bank.layers), "viewpoints": len(bank), "wall_s": round(t_feat, 1)},
        "agent_training": {**summary, "instructions": len(train_items), "r2r_train_instructions": n_r2r},
        "eval_full_features": final, "sr": {s: r["SR"] for s, r in final.items()},
        "wall_s": round(time.time() - t0, 1),
    }
    ckpt = save(out, vit, agent, meta)
    meta["check"] = check(args.world, ckpt)
    print(f"check: SR {meta['check']['SR']:.4f} on the first {meta['check']['limit']} val_unseen instructions (avln eval)")
    save(out, vit, agent, meta, install=args.install)
    return 0


def check(world: str | Path, checkpoint: Path, split: str = "val_unseen", limit: int = 20,
          dataset: str = "r2r") -> dict:
    """SR of the first ``limit`` instructions of ``dataset``'s ``split`` through ``avln eval --agent duet
    --methods base`` (the harness, the checkpoint's own ViT): recorded in the card, so a loaded checkpoint
    can be checked."""
    from ..evaluation import EvalConfig, Evaluator, MethodParams

    ev = Evaluator(EvalConfig(str(world), split=split, limit=limit, agent="duet", checkpoint=str(checkpoint),
                              dataset=dataset), progress=False)
    summary, _ = ev.evaluate("base", MethodParams(), online=False)
    task = "" if dataset == "r2r" else f" --dataset {dataset}"
    if Path(checkpoint).name != "duet.pt":
        task += f" --checkpoint {Path(checkpoint).stem}"
    return {"split": split, "limit": limit, "episodes": summary["episodes"], "SR": summary["SR"],
            "command": f"avln eval --world {world}{task} --split {split} --limit {limit} --agent duet --methods base"}


def save(out: Path, vit, agent: DuetPolicy, meta: dict, install: bool = False) -> Path:
    from ..agent.checkpoint import publish
    from .agent import CHECKPOINT_NAME, save_duet

    ckpt = save_duet(out / CHECKPOINT_NAME, vit, agent, meta)
    publish(ckpt, meta, install, stamp=False, usage="avln eval --agent duet")
    return ckpt
