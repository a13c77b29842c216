"""Discrete R2R navigation, split habitat-lab style into an environment and a task.

:class:`NavEnv` knows the navigation graphs and where observations come from; it moves an agent along
graph edges and hands out observations (position, heading, candidates, panorama features). It knows
nothing of instructions or goals. :class:`R2RTask` wraps one dataset item: the start state, the teacher
action (next hop of the shortest path to the goal, as HAMT's teacher) and the episode metrics. Neither
knows the agent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..geometry import Candidate
from ..graph import NavGraph, load_graph
from ..metrics import SUCCESS_RADIUS, aggregate  # noqa: F401  (SUCCESS_RADIUS: re-exported by avln.agent)
from ..tasks import TASKS, Task

#: HAMT's step limit for R2R.
MAX_STEPS = 15
STOP = -1
#: the R2R task (step limit, success rule, teacher) the training environment shares with the harness
R2R = TASKS["r2r"]

#: ``features(scan, viewpoint) -> (36, D)`` panorama features (zeros for views not computed).
FeatureSource = Callable[[str, str], np.ndarray]


@dataclass
class Observation:
    scan: str
    viewpoint: str
    heading: float
    elevation: float
    candidates: list[Candidate]
    features: np.ndarray | None  # (36, D) or None when the env has no feature source
    step: int  # actions taken so far


@dataclass
class NavEnv:
    """One agent on the navigation graph of a scan; ``reset`` then ``step`` until ``done``."""

    connectivity_dir: str | Path
    features: FeatureSource | None = None
    max_steps: int = MAX_STEPS
    scan: str = field(default="", init=False)
    viewpoint: str = field(default="", init=False)
    heading: float = field(default=0.0, init=False)
    elevation: float = field(default=0.0, init=False)
    steps: int = field(default=0, init=False)
    stopped: bool = field(default=False, init=False)
    trajectory: list[str] = field(default_factory=list, init=False)

    def graph(self, scan: str | None = None) -> NavGraph:
        return load_graph(self.connectivity_dir, scan or self.scan)

    @property
    def done(self) -> bool:
        return self.stopped or self.steps >= self.max_steps

    def reset(self, scan: str, viewpoint: str, heading: float, elevation: float = 0.0) -> Observation:
        self.scan, self.viewpoint, self.heading, self.elevation = scan, viewpoint, float(heading), float(elevation)
        self.graph()._check(viewpoint)
        self.steps, self.stopped, self.trajectory = 0, False, [viewpoint]
        self._candidates = self.graph().candidates(viewpoint)
        return self.observe()

    def observe(self) -> Observation:
        feats = None if self.features is None else self.features(self.scan, self.viewpoint)
        return Observation(self.scan, self.viewpoint, self.heading, self.elevation, list(self._candidates), feats,
                           self.steps)

    def step(self, action: int) -> Observation:
        """``action``: index into the current candidates, or STOP (-1). Moving sets the heading (and the
        elevation, as the simulator does when it turns to a candidate) to the candidate's."""
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        if action == STOP:
            self.stopped = True
            return self.observe()
        if not 0 <= action < len(self._candidates):
            raise IndexError(f"action {action} outside 0..{len(self._candidates) - 1} (or -1 for STOP)")
        cand = self._candidates[action]
        self.viewpoint, self.heading = cand.viewpoint, cand.heading
        self.elevation = 0.0  # the agent levels its camera after moving, as in HAMT's R2R env
        self.steps += 1
        self.trajectory.append(cand.viewpoint)
        self._candidates = self.graph().candidates(self.viewpoint)
        return self.observe()


@dataclass
class R2RTask:
    """One instruction: start state, teacher and metrics. ``item`` is an :class:`avln.datasets.NavItem`
    (or anything with ``scan``, ``path``, ``heading``, ``instruction``)."""

    item: object
    graph: NavGraph
    #: the task family whose teacher and metrics apply (R2R; R2R-Back / CVDN for fine-tunes)
    task: Task = R2R

    @property
    def goal(self) -> str:
        goal = getattr(self.item, "goal", None)
        return goal if goal is not None else self.item.path[-1]

    def reset(self, env: NavEnv) -> Observation:
        return env.reset(self.item.scan, self.item.path[0], self.item.heading)

    def teacher_action(self, obs: Observation, trajectory: Sequence[str] = ()) -> int:
        """Index of the candidate that is the next hop of the shortest path to the goal; STOP at the goal
        (``trajectory``, the viewpoints visited so far, tells an R2R-Back teacher whether the midstop is done)."""
        return self.task.teacher_action(self.graph, obs.viewpoint, obs.candidates, self.item, trajectory)

    def metrics(self, trajectory: Sequence[str]) -> dict[str, float]:
        """The harness's metrics (:func:`avln.metrics.episode_metrics`: TL, NE, OSR, SR, SPL, nDTW, SDTW)."""
        return self.task.metrics(self.graph, trajectory, self.item)


def summarise(metrics: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean of every metric (fractions; non-finite values counted, see :func:`avln.metrics.aggregate`)."""
    return aggregate(metrics) | {"n": len(metrics)}
