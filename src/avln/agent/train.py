"""Old single-module home of reference-agent training; re-exports its public names so existing imports
(tests, benchmarks, user scripts) keep working. New code imports the module that owns each piece:

* :mod:`.train_config`: ``AgentTrainConfig`` (and the ``Readout`` type);
* :mod:`.perturb`: ``perturb_panorama``, the test-time-like feature augmentation;
* :mod:`.episode`: ``Episode``, one rollout in progress;
* :mod:`.trainer`: ``Trainer`` (teacher / student forcing losses), ``build_agent``, ``lr_at``, ``train_loop``;
* :mod:`.rollouts`: greedy validation, ``evaluate`` and ``rollouts``;
* :mod:`.data_parallel`: ``GradientSum`` and the spawned ranks of ``--procs N``;
* :mod:`.pipeline`: ``train_agent``, feature banks, training items, ``run`` / ``run_all`` (the CLI's work);
* :mod:`.cli_args`: the ``avln train agent`` / ``avln train all`` options and ``agent_config_from_args``.
"""

from __future__ import annotations

from .cli_args import DEFAULT_RUN, add_all_arguments, add_arguments, agent_config_from_args, feature_layers
from .data_parallel import GradientSum, train_data_parallel
from .episode import Episode
from .perturb import perturb_panorama
from .pipeline import (ensure_features, run, run_all, train_agent, training_items, with_agent_worlds,
                       world_viewpoints)
from .rollouts import evaluate, rollouts
from .train_config import AgentTrainConfig, Readout
from .trainer import Trainer, build_agent, lr_at, train_loop

__all__ = [
    "AgentTrainConfig", "DEFAULT_RUN", "Episode", "GradientSum", "Readout", "Trainer", "add_all_arguments",
    "add_arguments", "agent_config_from_args", "build_agent", "ensure_features", "evaluate", "feature_layers",
    "lr_at", "perturb_panorama", "rollouts", "run", "run_all", "train_agent", "train_data_parallel", "train_loop",
    "training_items", "with_agent_worlds", "world_viewpoints",
]
