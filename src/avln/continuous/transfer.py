"""A discrete-trained agent transferred to continuous VLN through subgoals (Sim2Sim's setting).

At every decision the agent stands at an off-node pose. The subgoal module predicts where it can go
(distance, relative heading); each subgoal becomes a discrete candidate, built exactly as the discrete
environment builds one (:func:`subgoal_candidates`): it is assigned to the horizon view nearest its
heading (the floors are flat, so the elevation is 0 and the middle row is the view the simulator's
nearest-view rule picks), its feature is that view's feature and its angle is its exact heading relative
to the agent. The 36 views are rendered at the agent's position with the camera and image size of the
discrete panoramas (VFOV 60, 1.5 m, the world's 112 px) and encoded by the agent's own backbone (the
shipped ViT) through the same adaptive encoder as the discrete harness: ``base`` encodes all 36, ``sgm``
only the subgoal views (the rest are zero rows, the agent's "missing view"), ``sgm+lsh`` the same through
the episode's cache. The agent (any :class:`avln.interfaces.Agent`: the reference HAMT-like one, the
DUET-like one) returns Move / Jump / Stop; the low-level controller walks to the chosen subgoal.

Subgoals get ids from a small topological map (:class:`SubgoalMap`): a subgoal within ``merge_radius`` of
a node the episode already knows (a place the agent stood at, or a subgoal seen before) takes that node's
id, else it is a new node. So the reference agent's visited flag means "leads back to where I was", and a
DUET Jump to a known node walks the map's shortest path there, one straight edge at a time.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..episodes import episode_seed
from ..geometry import HORIZON_ROW, Candidate, view_heading, view_index_for_heading, wrap_angle
from ..interfaces import AgentBundle, EpisodeStart, Jump, Move, StepObservation, Stop
from .agent import Trajectory, encode_views, encoder_method, scan_subgoals, unet_macs
from .controller import go_to
from .env import Episode, WorldEnv
from .sgm import SubgoalUNet, load_sgm
from .subgoals import NMSConfig, Subgoal


@dataclass(frozen=True)
class TransferConfig:
    view_size: tuple[int, int] = (112, 112)  # the discrete panoramas' image size (worlds/default)
    max_decisions: int = 25  # Sim2Sim's decision limit
    max_actions: int = 40  # low-level actions per subgoal
    merge_radius: float = 1.0  # metres: a subgoal this close to a known node is that node
    nms: NMSConfig = field(default_factory=NMSConfig)


def subgoal_view(agent_heading: float, rel_heading: float, row: int = HORIZON_ROW) -> int:
    """The view holding a subgoal: nearest 30-degree heading step to its absolute heading, middle row."""
    return view_index_for_heading(agent_heading + rel_heading, row)


def subgoal_candidates(subgoals: Sequence[Subgoal], agent_heading: float, ids: Sequence[str]) -> list[Candidate]:
    """Discrete candidates of the subgoals, in the subgoals' order: view (:func:`subgoal_view`), absolute
    heading, elevation 0 (flat floors), offsets to the view's heading and distance, as
    :func:`avln.geometry.navigable_candidates` makes them for graph neighbours."""
    if len(ids) != len(subgoals):
        raise ValueError(f"{len(subgoals)} subgoals but {len(ids)} ids")
    out = []
    for s, vp in zip(subgoals, ids):
        h = (agent_heading + s.rel_heading) % (2 * math.pi)
        v = subgoal_view(agent_heading, s.rel_heading)
        out.append(Candidate(str(vp), v, h, 0.0, wrap_angle(h - view_heading(v)), 0.0, float(s.distance)))
    return out


def nearest_node_distance(env: WorldEnv) -> float:
    """Metres from the agent to the nearest viewpoint of the house's graph (where the store's panoramas,
    and so the agent's training views, were rendered)."""
    g = env.graph
    pts = np.array([g.position(v)[:2] for v in g.viewpoints], np.float64)
    return float(np.linalg.norm(pts - env.position[None], axis=1).min())


class SubgoalMap:
    """The episode's nodes (places stood at, subgoals seen) with world positions and the straight edges
    observed between them; ids for new subgoals, shortest paths for Jumps."""

    def __init__(self, start_xy: Sequence[float], merge_radius: float = 1.0, start_id: str = "start"):
        self.radius = merge_radius
        self.xy: dict[str, np.ndarray] = {start_id: np.asarray(start_xy, np.float64)}
        self.visited: dict[str, None] = {start_id: None}
        self.edges: dict[str, dict[str, float]] = {start_id: {}}
        self.current = start_id
        self._n = 0

    def name(self, xy: Sequence[float]) -> str:
        """Id of the known node nearest ``xy`` within the merge radius (visited nodes first), else a new one."""
        p = np.asarray(xy, np.float64)
        for pool in (list(self.visited), [k for k in self.xy if k not in self.visited]):
            if pool:
                d = [float(np.linalg.norm(self.xy[k] - p)) for k in pool]
                j = int(np.argmin(d))
                if d[j] <= self.radius:
                    return pool[j]
        self._n += 1
        vp = f"n{self._n}"
        self.xy[vp] = p
        self.edges[vp] = {}
        return vp

    def observe(self, ids: Sequence[str]) -> None:
        """The current node sees ``ids`` (its candidates): straight edges to them."""
        here = self.xy[self.current]
        for vp in ids:
            if vp != self.current:
                d = float(np.linalg.norm(self.xy[vp] - here))
                self.edges[self.current][vp] = self.edges[vp][self.current] = d

    def arrive(self, vp: str, xy: Sequence[float]) -> None:
        """The agent now stands at node ``vp`` (its position becomes where the agent actually is)."""
        self.xy[vp] = np.asarray(xy, np.float64)
        self.visited[vp] = None
        self.current = vp

    def path(self, dst: str) -> list[str]:
        """Shortest path from the current node to ``dst`` over the observed edges (current excluded)."""
        best, heap = {self.current: 0.0}, [(0.0, [self.current])]
        while heap:
            d, p = heapq.heappop(heap)
            if p[-1] == dst:
                return p[1:]
            for v, w in self.edges[p[-1]].items():
                if d + w < best.get(v, math.inf) - 1e-9:
                    best[v] = d + w
                    heapq.heappush(heap, (d + w, p + [v]))
        raise ValueError(f"node {dst!r} is not reachable over the map's edges")


class TransferredAgent:
    """A discrete :class:`avln.interfaces.Agent` and its backbone, acting on predicted subgoals.

    ``image_sgm`` (:class:`avln.continuous.image_sgm.ImageSGM`), when given, predicts the subgoals of the
    ``base`` method from the scan and CNN features of all 36 views (Sim2Sim's base); every other method uses
    the scan-only ``sgm``. ``chooser`` (:mod:`avln.continuous.choosers`) replaces the agent's choice when set."""

    def __init__(self, bundle: AgentBundle, sgm: SubgoalUNet, config: TransferConfig = TransferConfig(),
                 image_sgm=None, name: str = "reference"):
        if bundle.backbone is None:
            raise ValueError("a transferred agent needs a backbone (its views are rendered and encoded online)")
        self.agent, self.backbone, self.preprocess = bundle.agent, bundle.backbone, bundle.preprocess
        self.meta = bundle.meta
        self.sgm, self.image_sgm, self.config, self.name = sgm.eval(), image_sgm, config, name
        self.chooser = None
        self._sgm_macs = unet_macs(self.sgm)

    def sgm_macs(self) -> int:
        """MACs of one scan-only SGM pass (the image SGM's are in its own ``macs_per_decision``)."""
        return self._sgm_macs

    def uses_image_sgm(self, encoder) -> bool:
        return self.image_sgm is not None and encoder_method(encoder) == "base"

    def predict(self, env: WorldEnv, encoder, traj: Trajectory | None, images: dict[int, np.ndarray]) -> list[Subgoal]:
        """The method's subgoals; the image SGM renders (into ``images``) and reads all 36 views first."""
        if self.uses_image_sgm(encoder):
            todo = [v for v in range(36) if v not in images]
            images.update(zip(todo, env.render_views(todo)))
            subgoals = self.image_sgm.predict(env, np.stack([images[v] for v in range(36)]), self.config.nms)
            if traj is not None:
                traj.sgm_macs += self.image_sgm.macs_per_decision()
                traj.sgm_r152_macs += self.image_sgm.r152_macs_per_decision()
            return subgoals
        if traj is not None:
            traj.sgm_macs += self._sgm_macs
        return scan_subgoals(self.sgm, env, self.config.nms)

    @torch.no_grad()
    def run_episode(self, env: WorldEnv, episode: Episode, encoder, seed: int = 0) -> Trajectory:
        """One episode; the agent's own MACs (its policy, not the backbone) go to ``policy_macs``."""
        from ..policy_compute import PolicyCounter, policy_modules

        exclude = [self.backbone] if self.backbone is not None else []
        with PolicyCounter(policy_modules(self.agent, exclude), exclude=exclude) as counter:
            traj = self._episode(env, episode, encoder, seed)
        traj.policy_macs = counter.take().paper
        return traj

    def _episode(self, env: WorldEnv, episode: Episode, encoder, seed: int) -> Trajectory:
        env.reset(episode)
        encoder.reset_episode()
        if self.chooser is not None:
            self.chooser.begin(episode.episode_id)
        start = EpisodeStart(episode.episode_id, episode.scan, "start", float(env.heading),
                             instruction=episode.instruction, max_steps=self.config.max_decisions,
                             seed=episode_seed(seed, episode.episode_id))
        state = self.agent.start([start])
        smap = SubgoalMap(env.position, self.config.merge_radius)
        traj = Trajectory(episode.episode_id, [env.position], 0, 0, False)
        for step in range(self.config.max_decisions):
            images: dict[int, np.ndarray] = {}
            traj.offnode.append(nearest_node_distance(env))
            subgoals = self.predict(env, encoder, traj, images)
            ids = [smap.name(s.position(env.position, env.heading)) for s in subgoals]
            # a subgoal merged into the node the agent stands at is no move at all; one candidate per node
            keep = [i for i, vp in enumerate(ids) if vp != smap.current and vp not in ids[:i]]
            subgoals, ids = [subgoals[i] for i in keep], [ids[i] for i in keep]
            cands = subgoal_candidates(subgoals, env.heading, ids)
            smap.observe(ids)
            res = encode_views(env, encoder, [c.view_index for c in cands], self.config.view_size, traj, images)
            traj.decisions += 1
            if self.chooser is not None:
                pick = self.chooser(env, subgoals)
                action = Stop() if pick < 0 else Move(pick)
            else:
                obs = StepObservation(episode.episode_id, episode.scan, smap.current, float(env.heading), 0.0, step,
                                      cands, res.features.numpy(), res.status, known_nodes=tuple(smap.xy))
                action = self.agent.act(state, [obs])[0]
            if isinstance(action, Stop):
                traj.stopped = True
                break
            if isinstance(action, Move):
                route = [cands[action.candidate].viewpoint]
            elif isinstance(action, Jump):
                route = smap.path(action.viewpoint)
            else:
                raise TypeError(f"agent {self.name!r} returned {action!r}")
            for vp in route:
                app = go_to(env, smap.xy[vp], self.config.max_actions)
                traj.actions += app.actions
                traj.positions += app.positions
                smap.arrive(vp, env.position)
        return traj


def load_transferred(agent: str = "reference", checkpoint: str | Path | None = None, sgm_path: str | Path | None = None,
                     image_sgm_path: str | Path | None = None, world_dir: str = ".",
                     config: TransferConfig = TransferConfig()) -> TransferredAgent:
    """The registry's agent ``agent`` (``reference``, ``duet`` or ``package.module:factory``) with the shipped
    scan-only SGM (or ``sgm_path``) and, if given, an image SGM for ``base``."""
    from ..agents import load_agent
    from ..interfaces import AgentContext
    from .train_sgm import DEFAULT_CHECKPOINT

    bundle = load_agent(agent, AgentContext(str(world_dir), None if checkpoint is None else str(checkpoint),
                                            tuple(config.view_size)))
    image_sgm = None
    if image_sgm_path is not None:
        from .image_sgm import load_image_sgm

        image_sgm = load_image_sgm(image_sgm_path)
    return TransferredAgent(bundle, load_sgm(sgm_path or DEFAULT_CHECKPOINT), config, image_sgm, agent)
