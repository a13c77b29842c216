"""``avln train duet`` options and the config they map onto (light: the parser imports only this)."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, fields

from ..agent.train_config import AgentTrainConfig

DEFAULT_RUN = "runs/duet"


@dataclass
class DuetTrainConfig(AgentTrainConfig):
    """The reference agent's training config (``xmodal_layers`` = the local branch's layers) plus the
    global branch's depth and the weight of the two branch losses beside the fused one."""

    xmodal_layers: int = 2
    global_layers: int = 2
    branch_loss: float = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..agent.cli_args import add_arguments as reference_arguments

    reference_arguments(parser)
    parser.set_defaults(out=DEFAULT_RUN, xmodal_layers=DuetTrainConfig.xmodal_layers)
    parser.add_argument("--vit", default=None,
                        help="the ViT whose features the agent trains on: a reference checkpoint (default: the shipped "
                             "avln/checkpoints/reference.pt, whose ViT the reference agent uses) or a run's vit.pt")
    parser.add_argument("--global-layers", type=int, default=DuetTrainConfig.global_layers,
                        help="layers of the global (map) branch; --xmodal-layers sets the local branch's")
    parser.add_argument("--branch-loss", type=float, default=DuetTrainConfig.branch_loss,
                        help="weight of the global and local branch losses beside the fused one (DUET: 1)")


def config_from_args(args: argparse.Namespace) -> DuetTrainConfig:
    from ..agent.cli_args import agent_config_from_args

    base = asdict(agent_config_from_args(args))
    names = {f.name for f in fields(DuetTrainConfig)}
    return DuetTrainConfig(**{k: v for k, v in base.items() if k in names}, global_layers=args.global_layers,
                           branch_loss=args.branch_loss)
