"""``avln robustness``: the paper's robustness study (see :mod:`avln.robustness_study`).

Writes ``robustness.json``, ``robustness.md`` (tables 1 and 2) and ``corruptions.png`` into ``--out``
(atomically), logging every episode to ``robustness.partial.jsonl`` there as it ends: ``--resume``
continues a killed study from it. ``--procs N`` / torchrun shard every run's episodes (:mod:`avln.distributed`).
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from ..cli_common import DEFAULT_WORLD, add_agent_choice

if TYPE_CHECKING:
    from ..distributed import Group


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help="robustness study: base vs all and each mechanism under image corruptions")
    p.add_argument("--world", default=DEFAULT_WORLD, help="embedded world directory (avln world build)")
    p.add_argument("--out", required=True, help="output directory for robustness.json/.md and corruptions.png")
    p.add_argument("--severity", type=int, default=3, help="corruption severity 1..5 (default 3)")
    p.add_argument("--limit", type=int, default=None,
                   help="first N instructions only (corrupted runs use the real encoder: keep this small)")
    p.add_argument("--denoise", default=None, help="also run every condition denoised: median5")
    p.add_argument("--checkpoint", default=None, help="agent checkpoint (default: the agent's shipped one)")
    add_agent_choice(p)
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--seed", type=int, default=0, help="corruption and evaluation seed")
    p.add_argument("--k", type=int, default=None, help="k-extension k (default: the harness default)")
    p.add_argument("--aggressiveness", type=float, default=None, help="A of the rank thresholds")
    p.add_argument("--lsh-threshold", type=float, default=None, help="LSH cache similarity threshold")
    p.add_argument("--lsh-cache", default=None,
                   help="LSH cache design(s), comma list of honest (the default) and paper; several run every cached "
                        "method once per design")
    p.add_argument("--max-steps", type=int, default=15, help="decision steps per episode (HAMT: 15)")
    p.add_argument("--corruptions", default=None,
                   help="comma list of the corruptions to study (default: all five); table 2 keeps those of "
                        "low_lighting and motion_blur among them")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per process (default: torch's; with --procs, the cores divided by N)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--resume", action="store_true",
                   help="continue the killed study of the same --out and settings from its per-episode log "
                        "(OUT/robustness.partial.jsonl; refused if the settings differ); the report equals an "
                        "uninterrupted study's")
    p.add_argument("--procs", type=int, default=1,
                   help="shard every run's episodes over N processes on this machine (as `avln eval --procs`); "
                        "under torchrun leave it at 1")
    p.set_defaults(func=run)


def study_config(args: argparse.Namespace):
    """StudyConfig from parsed arguments; raises DataError (exit 2) for values out of range."""
    from ..evaluation import MethodParams
    from ..errors import DataError
    from ..robustness_study import StudyConfig

    overrides = {k: v for k, v in (("k", args.k), ("aggressiveness", args.aggressiveness),
                                   ("lsh_threshold", args.lsh_threshold)) if v is not None}
    if overrides.get("k", 0) < 0:
        raise DataError(f"--k must be >= 0 (0: navigable views only), got {args.k}")
    if not 0.0 <= overrides.get("lsh_threshold", 0.5) <= 1.0:
        raise DataError(f"--lsh-threshold must be in [0, 1], got {args.lsh_threshold}")
    if overrides.get("aggressiveness", 0.0) < 0:
        raise DataError(f"--aggressiveness must be >= 0, got {args.aggressiveness}")
    from ..device import canonical
    from ..mechanisms.lsh import DEFAULT_PRESET

    caches = tuple(c.strip() for c in (args.lsh_cache or DEFAULT_PRESET).split(",") if c.strip())
    chosen: dict = {}
    if getattr(args, "corruptions", None):
        from ..robustness_study import TABLE2_CORRUPTIONS

        names = tuple(dict.fromkeys(c.strip() for c in args.corruptions.split(",") if c.strip()))
        if not names:
            raise DataError("--corruptions: give at least one corruption")
        chosen = {"corruptions": names, "table2_corruptions": tuple(c for c in TABLE2_CORRUPTIONS if c in names)}
    return StudyConfig(world_dir=args.world, lsh_caches=caches, severity=args.severity, split=args.split, limit=args.limit,
                       denoise=args.denoise, checkpoint=args.checkpoint, seed=args.seed,
                       agent=args.agent, agent_options=tuple(sorted(dict(args.agent_option).items())),
                       params=MethodParams(**overrides), max_steps=args.max_steps,
                       device=canonical(getattr(args, "device", "cpu")), **chosen)


def run(args: argparse.Namespace) -> int:
    from ..distributed import launch

    study_config(args)  # bad values fail here, once, before any process starts
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    return launch(_study, args, getattr(args, "procs", 1), getattr(args, "threads", None),
                  what="a robustness rank")


def _study(args: argparse.Namespace, group: "Group | None") -> int:
    """One rank's study: every rank runs its share of each run's episodes and gets the whole report; the
    main rank prints and writes it. Every episode is logged to ``OUT/robustness.partial.jsonl`` (rank R of
    several: ``.partial.rank<R>.jsonl``) as it ends, removed once the report is on disk."""
    from pathlib import Path

    from ..resume import EpisodeLog
    from ..robustness_study import markdown, run_study, study_settings, write_study

    cfg = study_config(args)
    main = group is None or group.is_main
    report_json = Path(args.out) / "robustness.json"
    logs: list[EpisodeLog] = []

    def open_log(proto) -> EpisodeLog:
        logs.append(EpisodeLog(report_json, study_settings(cfg, proto), resume=getattr(args, "resume", False),
                               group=group).open())
        return logs[-1]

    try:
        report = run_study(cfg, progress=not args.no_progress and main, group=group, episode_log=open_log,
                           **({} if main else {"log": lambda msg: None}))
    finally:
        for log in logs:
            log.close()
    if main:
        paths = write_study(report, cfg, args.out)
        print(markdown(report))
        print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    for log in logs:
        log.finish()  # the report is on disk: the partial logs go
    return 0
