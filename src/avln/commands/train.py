"""``avln train {vit,agent,all,sgm,ce}``: reproduce the shipped checkpoints."""

from __future__ import annotations

import argparse
import importlib


def _delegate(module: str, adder: str, runner: str):
    """Sub-command whose arguments and work live in ``module`` (imported only when needed)."""

    def add(parser: argparse.ArgumentParser) -> None:
        try:
            getattr(importlib.import_module(module), adder)(parser)
        except ModuleNotFoundError as exc:  # part not built yet
            if exc.name is None or not (module == exc.name or module.startswith(exc.name + ".")):
                raise
            parser.set_defaults(func=lambda a: print(f"{module} is not available in this build") or 2)
            return
        parser.set_defaults(func=lambda a: getattr(importlib.import_module(module), runner)(a))

    return add


SUBCOMMANDS = {
    "vit": ("pretrain the reference ViT on rendered views", "avln.agent.pretrain_vit", "add_arguments", "run"),
    "agent": ("train the reference agent by imitation", "avln.agent.train", "add_arguments", "run"),
    "all": ("vit, then features, then agent: the shipped checkpoint", "avln.agent.train", "add_all_arguments", "run_all"),
    "sgm": ("train the scan-only subgoal module", "avln.continuous.train_sgm", "add_arguments", "run"),
    "ce": ("train the continuous (VLN-CE-style) agent", "avln.continuous.train_agent", "add_arguments", "run"),
}


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("train", help="train the reference models")
    train_sub = parser.add_subparsers(dest="train_command", required=True)
    for name, (helptext, module, adder, runner) in SUBCOMMANDS.items():
        _delegate(module, adder, runner)(train_sub.add_parser(name, help=helptext))
