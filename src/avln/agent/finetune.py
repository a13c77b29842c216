"""``avln train finetune``: a short fine-tune of the shipped R2R reference agent for another task.

The paper evaluates an agent trained for each benchmark; ours was trained for R2R only, so on R2R-Back it
walks to the goal and stops there (1.6-2.0 SR). This fine-tunes it with the R2R recipe's own pieces (the
same cached feature banks of the shared ViT, the same test-time-like augmentation, teacher then teacher +
student forcing, :func:`.trainer.train_loop`) on the task's training items, with the task's teacher and
step limit (:mod:`avln.tasks`: R2R-Back walks to the midstop, then back; CVDN walks towards the target
room; REVERIE / SOON walk to the nearest viewpoint that sees the target). ``--task`` may list several
tasks (``reverie,soon``): one multi-task fine-tune, each item taught and cut by its own task. Before training the agent is grown for 30-step episodes and, for dialogs, for new words
(:mod:`.history`; both leave its outputs unchanged). The result ships agent-only
(:func:`.checkpoint.save_agent_only`) with the base agent's and the fine-tune's SR on the same validation
episodes, paired.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial
from pathlib import Path
import torch

from ..errors import DataError
from .checkpoint import install, write_card  # noqa: F401  (where the fine-tunes' card writer was)
from .train_config import AgentTrainConfig

#: tasks a fine-tune can target (each validates on its own dataset)
TASKS = ("r2r_back", "cvdn", "reverie", "soon")
#: tasks whose text holds words R2R has not (dialogs, object descriptions): the vocabulary grows for them
NEW_WORD_TASKS = ("cvdn", "reverie", "soon")


def parse_tasks(value: str) -> tuple[str, ...]:
    """``--task``: one task or a comma list of :data:`TASKS`."""
    from .trainer import task_names

    names = task_names(value)
    bad = [n for n in names if n not in TASKS]
    if bad:
        raise argparse.ArgumentTypeError(f"no fine-tune recipe for {', '.join(bad)}; choose from {', '.join(TASKS)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..cli_common import add_world_argument

    add_world_argument(parser, "embedded world directory")
    d = AgentTrainConfig()
    parser.add_argument("--task", required=True, type=parse_tasks,
                        help=f"task(s) to fine-tune for: one of {', '.join(TASKS)} or a comma list (one multi-task "
                             "checkpoint)")
    parser.add_argument("--name", default=None,
                        help="checkpoint name (default reference_<task>, tasks joined by '_')")
    parser.add_argument("--init", default=None, help="reference checkpoint to start from (default: the shipped one)")
    parser.add_argument("--out", required=True, help="run directory: feature banks (cached) and the checkpoint")
    parser.add_argument("--features-from", default=None,
                        help="a run directory whose cached feature banks of the same ViT to link (e.g. runs/duet)")
    parser.add_argument("--max-history", type=int, default=30, help="history positions after growing (the step limit)")
    parser.add_argument("--teacher-iters", type=int, default=100)
    parser.add_argument("--mixed-iters", type=int, default=500)
    parser.add_argument("--agent-batch-size", type=int, default=d.batch_size)
    parser.add_argument("--agent-lr", type=float, default=3e-4)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--aug-paths", type=int, default=d.aug_paths,
                        help="generated paths (r2r_back), dialog games (cvdn) or object-goal episodes (reverie, soon) "
                             "per train house")
    parser.add_argument("--agent-world", action="append", default=[], metavar="DIR")
    parser.add_argument("--agent-world-aug-paths", type=int, default=d.agent_world_aug_paths)
    parser.add_argument("--feature-layers", default="4,6,8,10")
    parser.add_argument("--eval-every", type=int, default=200)
    parser.add_argument("--eval-items", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--install", action="store_true",
                        help="copy the agent-only checkpoint + card into avln/checkpoints as reference_<task>")


def config_from_args(args: argparse.Namespace) -> AgentTrainConfig:
    tasks = args.task if isinstance(args.task, tuple) else parse_tasks(args.task)
    return AgentTrainConfig(task=",".join(tasks), teacher_iters=args.teacher_iters, mixed_iters=args.mixed_iters,
                            batch_size=args.agent_batch_size, lr=args.agent_lr, warmup=args.warmup,
                            aug_paths=args.aug_paths, agent_worlds=tuple(str(w) for w in args.agent_world),
                            agent_world_aug_paths=args.agent_world_aug_paths, eval_every=args.eval_every,
                            eval_items=args.eval_items, seed=args.seed, threads=args.threads, procs=1)


def task_items(task: str, world: str | Path, split: str) -> list:
    """The task's items of one split of the world (R2R-Back from R2R; CVDN from ``cvdn/NDH_<split>.json``)."""
    from ..datasets import load_dataset

    return load_dataset(task, split, world)


def training_items(task: str, world: str | Path, cfg: AgentTrainConfig) -> list:
    """The task's training items: its train split plus ``cfg.aug_paths`` generated paths / games / episodes
    per train house, and each ``cfg.agent_worlds`` world's houses, scans renamed as the R2R recipe does (the
    object tasks need the world's object sidecars, so extra worlds without them add none). A comma list of
    tasks: every task's items, each keeping its ``dataset``."""
    from ..datasets import to_back
    from .trainer import task_names

    names = task_names(task)
    if len(names) > 1:
        return [it for name in names for it in training_items(name, world, cfg)]

    if task == "r2r_back":
        from .augment import extra_world_items
        from .pipeline import training_items as r2r_items

        items, _ = r2r_items(world, cfg)
        for w in cfg.agent_worlds:
            items += extra_world_items(world, w, cfg.agent_world_aug_paths, cfg.seed)
        return [to_back(it) for it in items]
    if task == "cvdn":
        from ..world.dialog import generated_ndh_items

        items = task_items("cvdn", world, "train")
        items += generated_ndh_items(world, cfg.aug_paths, salt=1 + cfg.seed)
        for w in cfg.agent_worlds:
            items += generated_ndh_items(w, cfg.agent_world_aug_paths, salt=1 + cfg.seed, all_houses=True, tag=True,
                                         held_out_world=world)
        return items
    if task in ("reverie", "soon"):
        items = task_items(task, world, "train")
        items += generated_object_items(world, task, cfg.aug_paths, salt=1 + cfg.seed)
        for w in cfg.agent_worlds:
            if (Path(w) / "objects").is_dir():
                items += generated_object_items(w, task, cfg.agent_world_aug_paths, salt=1 + cfg.seed,
                                                all_houses=True, held_out_world=world)
        return items
    raise DataError(f"no fine-tune recipe for task {task!r}; choose from {TASKS}")


def generated_object_items(world: str | Path, kind: str, per_house: int, salt: int, all_houses: bool = False,
                           held_out_world: str | Path | None = None) -> list:
    """Extra REVERIE- / SOON-style training items: ``per_house`` episodes per train house drawn with another
    seed by the world's own generator and writer (:func:`avln.world.object_tasks.write_tasks`, into a
    scratch folder that links the world's houses, graphs and object sidecars), read back by the dataset
    loader. Episodes whose (house, start, target) is one of the world's own train / val_seen episodes are
    left out, so validation stays unseen. ``all_houses``: an extra world's held-out houses too, scans
    renamed ``<scan>@<tag>`` as the R2R recipe renames an ``--agent-world``'s."""
    import json
    import tempfile

    from ..datasets import load_dataset
    from ..world.object_tasks import ObjectTaskConfig, write_tasks

    if not salt:
        raise ValueError("salt 0 would redraw the world's own episodes")
    root = Path(world)
    meta = json.loads((root / "world.json").read_text())
    train, unseen = list(meta["splits"]["train"]), list(meta["splits"]["val_unseen"])
    houses = (train + unseen, []) if all_houses else (train, [])
    cfg = ObjectTaskConfig(train_per_house=per_house, val_seen_per_house=0, val_unseen_per_house=0)
    with tempfile.TemporaryDirectory(prefix=f"avln_{kind}_aug_") as tmp:
        scratch = Path(tmp)
        for name in ("houses", "connectivity", "objects"):
            os.symlink((root / name).resolve(), scratch / name)
        (scratch / "world.json").write_text(json.dumps(meta))
        write_tasks(scratch, kind, cfg, seed=int(meta["seed"]) * 1009 + 7 * int(salt), houses=houses)
        items = load_dataset(kind, "train", scratch)
    own = set()
    for split in ("train", "val_seen"):
        try:
            own |= {(it.scan, it.path[0], it.obj_id) for it in load_dataset(kind, split, root)}
        except (DataError, FileNotFoundError):
            pass
    from dataclasses import replace

    kept = [it for it in items if (it.scan, it.path[0], it.obj_id) not in own]
    if held_out_world is None:
        return [replace(it, instr_id=f"aug{salt}_{it.instr_id}") for it in kept]
    from .augment import tagged_scan, world_tag
    from .data import check_no_held_out_houses

    check_no_held_out_houses(held_out_world, world, "--agent-world")
    t = world_tag(world)
    return [replace(it, scan=tagged_scan(it.scan, t), instr_id=f"aug{salt}_{tagged_scan(it.scan, t)}_{it.instr_id}")
            for it in kept]


def link_banks(src: str | Path, out: Path) -> list[str]:
    """Symlink ``src``'s cached feature banks (``features*.h5``) into ``out`` where ``out`` has none; the
    pipeline still checks each bank's ViT fingerprint before using it."""
    linked = []
    for f in sorted(Path(src).glob("features*.h5")):
        dst = out / f.name
        if not dst.exists():
            os.symlink(f.resolve(), dst)
            linked.append(f.name)
    return linked


def run_dir(args: argparse.Namespace) -> Path:
    """A fine-tune's ``--out`` directory, with ``--features-from``'s cached banks linked in."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.features_from:
        print(f"linked {link_banks(args.features_from, out)} from {args.features_from}")
    return out


def feature_data(args: argparse.Namespace, cfg: AgentTrainConfig, vit, out: Path):
    """The feature banks of ``vit`` over the world (cached in ``out``) and its connectivity, joined with each
    ``--agent-world``'s: (bank, connectivity directory)."""
    from .cli_args import feature_layers
    from .pipeline import ensure_features, with_agent_worlds

    layers = feature_layers(args)
    bank = ensure_features(vit, args.world, out, layers)
    conn = Path(args.world) / "connectivity"
    if cfg.agent_worlds:
        bank, conn, _ = with_agent_worlds(vit, args.world, out, cfg, bank, layers)
    return bank, conn


def paired_vs_base(base, tuned, sets: dict[str, list], conn, bank, rollouts) -> dict[str, dict]:
    """Per validation set: the base agent and the fine-tune through ``rollouts`` on the same episodes (clean
    features), SR / SPL / OSR (and GP on CVDN) paired, fine-tune minus base."""
    from ..paired import paired_metrics
    from .rollouts import items_task

    final = {}
    for key, its in sets.items():
        task = items_task(its)
        recs = {who: rollouts(a, its, conn, bank, desc=f"{who} {key}", task=task)
                for who, a in (("base", base), ("finetuned", tuned))}
        metrics = ("SR", "SPL", "OSR") + (("GP",) if task == "cvdn" else ())
        final[key] = {"n": len(its), **paired_metrics([r.metrics for r in recs["base"]],
                                                      [r.metrics for r in recs["finetuned"]], metrics)}
    return final


def run(args: argparse.Namespace) -> int:
    from .checkpoint import default_checkpoint_path, file_sha256, load_reference, publish, save_agent_only
    from .history import extend_history, extend_vocabulary
    from .rollouts import evaluate, rollouts
    from .trainer import Policy, Trainer, task_names, train_loop

    cfg = config_from_args(args)
    torch.set_num_threads(cfg.threads)
    out = run_dir(args)
    t0 = time.time()
    base = load_reference(args.init)
    bank, conn = feature_data(args, cfg, base.vit, out)
    tasks = task_names(cfg.task)
    items = training_items(cfg.task, args.world, cfg)
    # validation sets: per split, and per task and split for a multi-task fine-tune ("reverie/val_seen")
    val = {(s if len(tasks) == 1 else f"{t}/{s}"): task_items(t, args.world, s)
           for t in tasks for s in ("val_seen", "val_unseen")}
    agent = extend_history(base.agent, args.max_history)
    added = 0
    if any(t in NEW_WORD_TASKS for t in tasks):
        agent, added = extend_vocabulary(agent, (it.instruction for it in items))
    print(f"fine-tuning for {cfg.task}: {len(items)} training items, history {base.agent.cfg.max_history} -> "
          f"{agent.cfg.max_history}, {added} words added; data ready in {time.time() - t0:.0f} s")
    # a multi-task run's validation sets are one task each: evaluate each as its items' task
    policy = Policy(build=lambda *_: agent, trainer=Trainer,
                    evaluate=partial(evaluate, task=cfg.task if len(tasks) == 1 else None))
    tuned, summary = train_loop(items, conn, bank, cfg, val, None, None, policy=policy)
    final = paired_vs_base(base.agent, tuned, val, conn, bank, rollouts)
    print(json.dumps(final, indent=1, default=float))
    meta = {
        "trained_with": "avln train finetune",
        "command": "avln " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("avln") else None,
        "task": cfg.task, "init": str(args.init or default_checkpoint_path().name),
        "base_agent_sha256": file_sha256(Path(args.init) if args.init else default_checkpoint_path()),
        "history": {"from": base.agent.cfg.max_history, "to": tuned.cfg.max_history,
                    "how": "rows past the old last copy it (avln.agent.history.extend_history)"},
        "words_added": added, "vocab_size": len(tuned.tokenizer),
        "training_items": len(items), "torch": str(torch.__version__), "threads": cfg.threads,
        "agent_training": summary, "wall_s_total": round(time.time() - t0, 1),
        "paired_vs_base": final,
        "sr": {s: final[s]["SR"]["finetuned"] / 100 for s in final},
    }
    vit_from = "reference" if args.init is None else str(Path(args.init).resolve())
    name = args.name or "reference_" + "_".join(tasks)
    ckpt = save_agent_only(out / f"{name}.pt", tuned, base.vit, meta, vit_from=vit_from)
    publish(ckpt, meta, args.install, usage="avln eval --checkpoint {stem}")
    return 0
