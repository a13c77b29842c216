"""``avln report RUN.json``: the run's static page (table, plot, paired differences, episode browser); see
:mod:`avln.report`."""

from __future__ import annotations

import argparse
import sys


def add_page_arguments(p: argparse.ArgumentParser) -> None:
    """The page options ``avln report`` and ``avln eval --report`` share."""
    p.add_argument("--no-thumbnails", action="store_true",
                   help="leave the view grids as coloured cells (panoramas whose licence forbids redistributing them)")


def run(args: argparse.Namespace) -> int:
    from ..report import write_page

    info = write_page(args.run, args.out, episodes=args.episodes, thumbnails=not args.no_thumbnails, world=args.world,
                      analysis=args.analysis)
    for note in info.notes:
        print(f"report: {note}", file=sys.stderr)
    print(f"wrote {info.index} ({info.episodes} episodes in {info.chunks} chunks, {info.sprites} thumbnail sprites, "
          f"{info.plans} house plans)", file=sys.stderr)
    print(info.index)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="a static HTML page of a finished run: table, plot, episode browser")
    p.add_argument("run", help="the run's report JSON (avln eval --json OUT), with OUT.episodes.jsonl beside it")
    p.add_argument("--out", default=None, help="folder of the page (default: <RUN folder>/<RUN stem>_report)")
    p.add_argument("--episodes", default=None,
                   help="episodes the browser holds: a number N (the first N) or comma-separated ids (default: all)")
    p.add_argument("--world", default=None,
                   help="the run's world or data folder, where its config's world_dir is not found from here")
    p.add_argument("--analysis", nargs="?", const="", default=None, metavar="N|IDS",
                   help="the information-loss analysis at the first step of these episodes (default: the first 3): "
                        "the agent's visual / language / history embeddings against base's, and attention maps of "
                        "exited views at their exit layer beside full depth (re-encodes those panoramas online)")
    add_page_arguments(p)
    p.set_defaults(func=run)
