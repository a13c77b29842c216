"""Reference choosers that replace a continuous agent's policy: the chance level and the teacher.

Both pick among the subgoals the agent's SGM predicted (or STOP), so they bound what any policy can do with
those subgoals: :class:`RandomChooser` is uniform over STOP and the subgoals, :class:`OracleChooser` is the
imitation teacher (:func:`teacher_choice`, privileged: it reads the geodesic distance to the goal). Either
agent (:class:`avln.continuous.agent.ContinuousAgent`, :class:`avln.continuous.transfer.TransferredAgent`)
calls ``agent.chooser`` when one is set, so the bounds are the same code for both.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..episodes import episode_seed
from ..registry import Registry
from .subgoals import Subgoal

STOP = -1


def teacher_choice(env, subgoals: Sequence[Subgoal], stop_radius: float = 1.0, min_progress: float = 0.5) -> int:
    """Index of the subgoal nearest the goal (geodesic), or STOP (-1) within ``stop_radius`` of the goal or
    when no subgoal gets ``min_progress`` closer."""
    d0 = env.geodesic_to_goal()
    dists = [env.geodesic_to_goal(s.position(env.position, env.heading)) for s in subgoals]
    best = int(np.argmin(dists)) if dists else STOP
    return STOP if d0 <= stop_radius or best < 0 or dists[best] > d0 - min_progress else best


class RandomChooser:
    """Uniform over STOP and the subgoals; one generator per episode, seeded from (run seed, episode id) as
    the discrete harness seeds its episodes, so an episode's draw does not depend on the ones before it."""

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def begin(self, episode_id: str) -> None:
        self.rng = np.random.default_rng(episode_seed(self.seed, episode_id))

    def __call__(self, env, subgoals: Sequence[Subgoal]) -> int:
        return int(self.rng.integers(len(subgoals) + 1)) - 1


class OracleChooser:
    """The imitation teacher over the predicted subgoals: the ceiling the SGM's subgoals allow."""

    name = "oracle"

    def __init__(self, stop_radius: float = 1.0, min_progress: float = 0.5):
        self.stop_radius, self.min_progress = stop_radius, min_progress

    def begin(self, episode_id: str) -> None:
        pass

    def __call__(self, env, subgoals: Sequence[Subgoal]) -> int:
        return teacher_choice(env, subgoals, self.stop_radius, self.min_progress)


#: the reference bounds ``avln continuous eval --methods random,oracle`` runs in place of the policy
CHOOSERS: Registry[type] = Registry("chooser", {"random": RandomChooser, "oracle": OracleChooser})
