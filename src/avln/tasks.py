"""Navigation tasks: what an episode asks for, when it ends and how it is scored.

A task knows the dataset item (instruction, goal, mid-stop, target object), the step limit and the
success rule; it knows neither the agent nor where panoramas come from (habitat-lab's task / environment
split). Metrics are computed once, by :func:`avln.metrics.episode_metrics`, with one set of key names.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

from .graph import DataError, NavGraph
from .interfaces import EpisodeStart, Stop
from .metrics import SUCCESS_RADIUS, episode_metrics, grounding_metrics, region_distance, region_metrics
from .registry import Registry

STOP_ACTION = -1


@dataclass(frozen=True)
class Task:
    """One task family. ``max_steps``: decisions before the episode is cut (a Jump is one decision)."""

    name: str
    max_steps: int = 15
    success_radius: float = SUCCESS_RADIUS
    #: the agent must name the target object when it stops (REVERIE / SOON remote grounding)
    grounding: bool = False
    #: the goal is a region, the item's ``extra["end_panos"]`` (CVDN's NDH: the target room); metrics add GP
    goal_region: bool = False
    #: a grounding item that lists the viewpoints seeing its target within 3 m (``extra["end_panos"]``, the
    #: embedded world's REVERIE / SOON) succeeds within this distance of one of them: 0 for REVERIE (stop
    #: where the target is visible), ``success_radius`` when None (SOON: within 3 m); items without the list
    #: (the public REVERIE files) keep the goal viewpoint and ``success_radius``
    goal_set_radius: float | None = None

    def start(self, item, seed: int = 0) -> EpisodeStart:
        """What the agent is told: the instruction, dialog or target description of ``item``."""
        extra = getattr(item, "extra", None) or {}
        dialog = extra.get("dialog")
        return EpisodeStart(
            episode_id=str(item.instr_id), scan=item.scan, viewpoint=item.path[0], heading=float(item.heading),
            instruction=None if dialog is not None and not item.instruction else item.instruction,
            dialog=None if dialog is None else tuple((str(s), str(u)) for s, u in dialog),
            target=extra.get("target"), max_steps=self.max_steps, seed=seed)

    def goal(self, item) -> str:
        """The goal viewpoint: the item's goal, or for a goal region one of its viewpoints (the item's goal if
        it lies in the region, else the first listed; the teacher walks to the region's nearest viewpoint
        from wherever it is, see :meth:`teacher_action`)."""
        if self.uses_region(item):
            region = self.region(item)
            goal = getattr(item, "goal", None)
            return goal if goal in region else region[0]
        goal = getattr(item, "goal", None)
        return goal if goal is not None else item.path[-1]

    def uses_region(self, item) -> bool:
        """Whether ``item``'s goal is a set of viewpoints: always for goal-region tasks, and for grounding
        items that list the viewpoints seeing their target."""
        return self.goal_region or (self.grounding and bool((getattr(item, "extra", None) or {}).get("end_panos")))

    def region(self, item) -> tuple[str, ...]:
        region = tuple((getattr(item, "extra", None) or {}).get("end_panos") or ())
        if not region:
            raise DataError(f"task {self.name}: item {item.instr_id} has no goal region (extra['end_panos'])")
        return region

    def metrics(self, graph: NavGraph, trajectory: Sequence[str], item, stop: Stop | None = None) -> dict[str, float]:
        """The episode's metrics. Grounding tasks add RGS and RGSPL (navigation success and the target object
        named, :func:`avln.metrics.grounding_metrics`); goal-region tasks measure distances to the region and
        add GP; grounding items with a goal set measure against it (see :attr:`goal_set_radius`)."""
        if self.goal_region:
            return region_metrics(graph, trajectory, list(item.path), self.region(item), self.success_radius)
        if self.uses_region(item):
            radius = self.success_radius if self.goal_set_radius is None else self.goal_set_radius
            out = region_metrics(graph, trajectory, list(item.path), self.region(item), radius,
                                 ndtw_radius=self.success_radius)
        else:
            out = episode_metrics(graph, trajectory, list(item.path), self.goal(item), self.success_radius,
                                  midstop=getattr(item, "midstop", None))
        if self.grounding:
            out.update(grounding_metrics(out, getattr(item, "obj_id", None), None if stop is None else stop.object_id))
        return out

    def teacher_goal(self, graph: NavGraph, viewpoint: str, item, trajectory: Sequence[str] = ()) -> str | None:
        """The viewpoint the teacher heads for from ``viewpoint`` now, or None (STOP) at the goal: the one place
        both agents' teachers (:meth:`teacher_action`, the DUET-like map expert) take it from. An item with a
        ``midstop`` (R2R-Back) heads for the midstop until ``trajectory`` (the viewpoints visited so far) holds
        it, then for the goal; a goal region (CVDN, object goals with a goal set) for its nearest viewpoint."""
        midstop = getattr(item, "midstop", None)
        if midstop is not None and midstop != viewpoint and midstop not in trajectory:
            return midstop
        if self.uses_region(item):
            region = self.region(item)
            if viewpoint in region:
                return None
            return min(region, key=lambda g: graph.distance(viewpoint, g))
        goal = self.goal(item)
        return None if viewpoint == goal else goal

    def teacher_action(self, graph: NavGraph, viewpoint: str, candidates, item, trajectory: Sequence[str] = ()) -> int:
        """Candidate index of the next hop of the shortest path to :meth:`teacher_goal`, or STOP_ACTION at the
        goal."""
        goal = self.teacher_goal(graph, viewpoint, item, trajectory)
        if goal is None:
            return STOP_ACTION
        nxt = graph.shortest_path(viewpoint, goal)[1]
        for i, c in enumerate(candidates):
            if c.viewpoint == nxt:
                return i
        # the next hop is a neighbour no view covers (cannot happen with full-circle views): go closest
        return min(range(len(candidates)), key=lambda i: graph.distance(candidates[i].viewpoint, goal))


#: the task families avln evaluates; step limits as HAMT / the R2R-Back and CVDN set-ups use them
TASKS: Registry[Task] = Registry("task", {
    "r2r": Task("r2r", 15),
    "r2r_last": Task("r2r_last", 15),
    "r2r_back": Task("r2r_back", 30),
    # REVERIE: stop where the target is visible within 3 m, then name it; SOON: within 3 m of such a
    # viewpoint, 20 actions as DUET's SOON set-up
    "reverie": Task("reverie", 15, grounding=True, goal_set_radius=0.0),
    "soon": Task("soon", 20, grounding=True),
    # CVDN's NDH: navigate towards the target room from the dialog so far; 30 actions, as the paper's HAMT
    "cvdn": Task("cvdn", 30, goal_region=True),
})


def task_for(dataset: str, max_steps: int | None = None) -> Task:
    """The task of a dataset name; ``max_steps`` overrides its step limit."""
    task = TASKS.get(dataset)
    return task if max_steps is None else replace(task, max_steps=int(max_steps))
