"""``avln train duet-finetune``: one short multi-task fine-tune of the shipped (R2R) DUET-like agent.

The paper evaluates an agent trained for each benchmark; the DUET-like agent was trained for R2R only. This
is the reference agent's fine-tune (:mod:`avln.agent.finetune`: its options, training items, validation
sets and cached feature banks of the shared ViT) with the DUET-like policy and its trainer
(:class:`avln.duet.train.DuetTrainer`: each item taught, started and cut by its own task, so one run covers
R2R-Back, CVDN, REVERIE and SOON). Before training the policy is grown without changing what it computes:
visit-step rows for 30-step tasks (:func:`extend_steps`, rows past the old last copy it) and, for dialogs
and object descriptions, new words (:func:`avln.agent.history.extend_vocabulary`, UNK rows). It is also
allowed to revisit nodes (``DuetConfig.revisit``), which R2R-Back's way back needs; the base agent is
evaluated as shipped. The result ships agent-only (:func:`avln.duet.agent.save_duet_agent_only`) with the
base agent's and the fine-tune's SR / SPL / OSR (and GP on CVDN) on the same validation episodes, paired.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import asdict, replace
from functools import partial

import torch

from .model import DuetPolicy


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The reference fine-tune's options, with the DUET-like agent's checkpoint and step table."""
    from ..agent.finetune import add_arguments as reference_arguments

    reference_arguments(parser)
    helps = {
        "--init": "DUET-like checkpoint to start from (default: the shipped avln/checkpoints/duet.pt)",
        "--max-history": "decisions the visit-step table covers after growing (the longest step limit)",
        "--name": "checkpoint name (default duet_<task>, tasks joined by '_')",
        "--install": "copy the agent-only checkpoint + card into avln/checkpoints (avln eval --agent duet "
                     "--checkpoint NAME)",
    }
    for action in parser._actions:
        for flag in action.option_strings:
            action.help = helps.get(flag, action.help)
    parser.add_argument("--paired-items", type=int, default=0,
                        help="base vs fine-tune on this many episodes of each task's split, drawn with --seed "
                             "(0: every episode)")
    parser.add_argument("--check-items", type=int, default=10,
                        help="episodes of each R2R-Back / CVDN val_unseen the saved file is checked on through "
                             "avln eval (recorded in the card; 0: no check)")
    parser.add_argument("--no-revisit", dest="revisit", action="store_false",
                        help="keep DUET's rule that visited nodes are no actions (R2R-Back cannot walk back)")


def extend_steps(policy: DuetPolicy, max_steps: int) -> DuetPolicy:
    """A copy of ``policy`` with ``max_steps`` visit-step rows; rows past the old last copy it (the row the
    clamp in :func:`avln.duet.model.make_step` used), so the grown policy computes exactly what it did."""
    from ..agent.history import extend_position_rows

    if max_steps < policy.cfg.max_steps:
        raise ValueError(f"max_steps {max_steps} < the policy's {policy.cfg.max_steps}: shrinking would change it")
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    state["step_embed.weight"] = extend_position_rows(state["step_embed.weight"], max_steps)
    grown = DuetPolicy(replace(policy.cfg, max_steps=max_steps), policy.tokenizer)
    grown.load_state_dict(state)
    return grown.train(policy.training)


def allow_revisits(policy: DuetPolicy, revisit: bool = True) -> DuetPolicy:
    """A copy of ``policy`` (same weights) whose visited nodes are actions (``DuetConfig.revisit``)."""
    out = copy.deepcopy(policy)
    out.cfg = replace(policy.cfg, revisit=revisit)
    return out


def paired_sets(val: dict[str, list], limit: int, seed: int) -> dict[str, list]:
    """Each validation set, or ``limit`` of its episodes drawn with ``seed`` (in the file's order)."""
    import random

    rng = random.Random(seed)
    return {k: v if not limit or len(v) <= limit else [v[i] for i in sorted(rng.sample(range(len(v)), limit))]
            for k, v in val.items()}


def config_from_args(args: argparse.Namespace):
    """The reference fine-tune's config as the DUET-like trainer's (its branch-loss weight at DUET's 1)."""
    from ..agent.finetune import config_from_args as reference_config
    from .config import DuetTrainConfig

    return DuetTrainConfig(**asdict(reference_config(args)))


def run(args: argparse.Namespace) -> int:
    from ..agent.checkpoint import file_sha256, publish, write_card
    from ..agent.finetune import (NEW_WORD_TASKS, feature_data, paired_vs_base, run_dir, task_items,
                                  training_items)
    from ..agent.history import extend_vocabulary
    from ..agent.trainer import Policy, task_names, train_loop
    from .agent import default_checkpoint_path, load_duet, resolve_duet_checkpoint, save_duet_agent_only
    from .train import DuetTrainer, check, evaluate, rollouts

    cfg = config_from_args(args)
    torch.set_num_threads(cfg.threads)
    tasks = task_names(cfg.task)
    name = args.name or "duet_" + "_".join(tasks)
    out = run_dir(args)
    t0 = time.time()
    init = resolve_duet_checkpoint(args.init)
    base = load_duet(init)
    bank, conn = feature_data(args, cfg, base.vit, out)
    items = training_items(cfg.task, args.world, cfg)
    val = {f"{t}/{s}": task_items(t, args.world, s) for t in tasks for s in ("val_seen", "val_unseen")}
    agent = extend_steps(base.agent, args.max_history + 1)  # visit step t + 1 <= the step limit
    added = 0
    if any(t in NEW_WORD_TASKS for t in tasks):
        agent, added = extend_vocabulary(agent, (it.instruction for it in items))
    agent = allow_revisits(agent, args.revisit)
    print(f"fine-tuning the DUET-like agent for {cfg.task}: {len(items)} training items, visit steps "
          f"{base.agent.cfg.max_steps} -> {agent.cfg.max_steps}, {added} words added, revisits "
          f"{'on' if args.revisit else 'off'}; data ready in {time.time() - t0:.0f} s")
    policy = Policy(build=lambda *_: agent, trainer=DuetTrainer, evaluate=partial(evaluate, task=None))
    tuned, summary = train_loop(items, conn, bank, cfg, val, None, None, policy=policy)
    # the base agent as shipped (no revisits)
    final = paired_vs_base(base.agent, tuned, paired_sets(val, args.paired_items, cfg.seed), conn, bank, rollouts)
    print(json.dumps({k: {m: (v if m == "n" else {x: round(v[x], 2) for x in ("base", "finetuned")})
                          for m, v in row.items()} for k, row in final.items()}, indent=1))
    meta = {
        "trained_with": "avln train duet-finetune",
        "command": "avln " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("avln") else None,
        "tasks": list(tasks), "init": init.name, "base_agent_sha256": file_sha256(init),
        "visit_steps": {"from": base.agent.cfg.max_steps, "to": tuned.cfg.max_steps,
                        "how": "rows past the old last copy it (avln.duet.finetune.extend_steps)"},
        "revisit": tuned.cfg.revisit, "words_added": added, "vocab_size": len(tuned.tokenizer),
        "training_items": len(items), "training_items_per_task": {t: sum(getattr(it, "dataset", None) == t
                                                                         for it in items) for t in tasks},
        "torch": str(torch.__version__), "threads": cfg.threads, "agent_training": summary,
        "paired_vs_base": final, "sr": {k: final[k]["SR"]["finetuned"] / 100 for k in final},
    }
    vit_from = init.name if init.parent == default_checkpoint_path().parent else str(init.resolve())
    ckpt = out / f"{name}.pt"

    save_duet_agent_only(ckpt, tuned, base.vit, meta, vit_from=vit_from)
    write_card(ckpt, meta)
    # through the harness as `avln eval --agent duet --checkpoint` loads it: recorded, so the file can be checked
    if args.check_items:
        meta["check"] = {t: check(args.world, ckpt, limit=args.check_items, dataset=t) for t in tasks
                         if t in ("r2r_back", "cvdn")}
    meta["wall_s_total"] = round(time.time() - t0, 1)
    save_duet_agent_only(ckpt, tuned, base.vit, meta, vit_from=vit_from)
    publish(ckpt, meta, args.install, usage="avln eval --agent duet --checkpoint {stem}")
    return 0
