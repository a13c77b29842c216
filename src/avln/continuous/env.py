"""The continuous world as the continuous agent sees it: an adapter over ``avln.world.continuous``.

The world's ``ContinuousEnv`` holds one house; ``WorldEnv`` switches houses per episode, exposes the pose,
low-level actions, the laser (beam 0 straight ahead, clockwise, no hit = max range), renders of panorama
views at the agent's position, ground-truth subgoals as world points and the geodesic distance to the goal
from any point, which is what the agent, the SGM data and the evaluation need.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import view_elevation, view_heading
from ..errors import DataError, MissingDataError

try:
    from ..world.continuous import Action, ContinuousConfig, ContinuousEnv, Pose
    from ..world.continuous import Episode as WorldEpisode
except ModuleNotFoundError as exc:  # pragma: no cover - world not in this build
    if not (exc.name or "").startswith("avln.world"):
        raise
    ContinuousEnv = None  # type: ignore[assignment,misc]

__all__ = ["Action", "Episode", "WorldEnv", "load_episodes", "open_env", "world_available"]


def world_available() -> bool:
    return ContinuousEnv is not None


@dataclass
class Episode:
    """One (path, instruction) pair of an R2R-format split."""

    episode_id: str
    scan: str
    path: list[str]
    heading: float
    instruction: str

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str:
        return self.path[-1]


def world_json(world_dir: str | Path) -> Path:
    """``DIR/world.json``, the built world's metadata; a missing one is the user's error (wrong ``--world``)."""
    path = Path(world_dir) / "world.json"
    if not path.is_file():
        raise MissingDataError(f"{path} not found: {world_dir} is not an embedded world (`avln world build`)")
    return path


def load_episodes(world_dir: str | Path, split: str, limit: int | None = None, per_path: int | None = None,
                  stride: int | None = None) -> list[Episode]:
    """(path, instruction) pairs of ``DIR/r2r/R2R_<split>.json`` in file order: the first ``per_path``
    instructions of every path (all by default), every ``stride``-th of those (a subset spread over all
    houses, which a ``limit`` in file order is not), then the first ``limit``."""
    path = Path(world_dir) / "r2r" / f"R2R_{split}.json"
    if not path.is_file():
        raise DataError(f"no episodes for split {split!r}: {path} does not exist")
    out = []
    for item in json.loads(path.read_text()):
        for j, instr in enumerate(item["instructions"][:per_path]):
            out.append(Episode(f"{item['path_id']}_{j}", item["scan"], list(item["path"]), float(item["heading"]), instr))
    if stride is not None and stride < 1:
        raise DataError(f"stride must be at least 1, got {stride}")
    out = out[:: stride or 1]
    return out[:limit] if limit else out


class WorldEnv:
    """Continuous environment over all houses of a world directory (one house open at a time)."""

    def __init__(self, world_dir: str | Path, view_size: tuple[int, int] = (64, 64), config: "ContinuousConfig | None" = None):
        if ContinuousEnv is None:
            raise DataError("this build has no avln.world.continuous (the continuous embedded world)")
        self.world_dir = Path(world_dir)
        if not (self.world_dir / "houses").is_dir():
            raise DataError(f"{self.world_dir} is not an embedded world directory (no houses/)")
        self.view_size = tuple(view_size)
        self._config = config or ContinuousConfig()
        self.env: ContinuousEnv | None = None
        self.goal_xy: np.ndarray | None = None

    @property
    def config(self) -> "ContinuousConfig":
        return self._config

    @property
    def graph(self):
        return self.env.graph

    def open_scan(self, scan: str) -> None:
        if self.env is None or self.env.scan != scan:
            if self.env is not None:
                self.env.close()
            self.env = ContinuousEnv(self.world_dir, scan, self._config)

    def reset(self, episode: Episode) -> None:
        self.open_scan(episode.scan)
        g = self.env.graph
        ref = [tuple(float(v) for v in g.position(vp)[:2]) for vp in episode.path]
        start = Pose(ref[0][0], ref[0][1], episode.heading)
        self.env.reset(WorldEpisode(episode.episode_id, episode.scan, episode.instruction, list(episode.path), start, ref[-1], ref))
        self.goal_xy = np.array(ref[-1])

    def set_pose(self, xy: Sequence[float], heading: float) -> bool:
        """Place the agent (no episode change); False if the point is not navigable floor."""
        if not self.env.plan.is_navigable(float(xy[0]), float(xy[1])):
            return False
        self.env.pose = Pose(float(xy[0]), float(xy[1]), float(heading) % (2 * math.pi))
        return True

    @property
    def position(self) -> np.ndarray:
        return np.array([self.env.pose.x, self.env.pose.y])

    @property
    def heading(self) -> float:
        return self.env.pose.heading

    def step(self, action: Action) -> bool:
        """One low-level action (the episode is ours to end: STOP is never sent); True on collision."""
        self.env.done = False
        _, _, info = self.env.step(action, observe=False)  # the agent senses once per decision, not per action
        return bool(info["collided"])

    def scan(self) -> tuple[np.ndarray, np.ndarray]:
        return self.env.laser_scan(), self.env.laser_angles()

    def render_views(self, views: Sequence[int]) -> np.ndarray:
        h, w = self.view_size
        if not len(views):
            return np.zeros((0, h, w, 3), np.uint8)
        p = self.env.pose
        return np.stack([self.env.render(Pose(p.x, p.y, view_heading(v)), (h, w), depth=False, elevation=view_elevation(v))["rgb"]
                         for v in views])

    def subgoals(self) -> np.ndarray:
        """(K, 2) world (x, y) of the ground-truth subgoals at the current pose."""
        pts = [self.env.graph.position(s.viewpoint)[:2] for s in self.env.subgoals()]
        return np.array(pts, np.float64).reshape(-1, 2)

    def geodesic_to_goal(self, xy: Sequence[float] | None = None) -> float:
        p = self.position if xy is None else np.asarray(xy, np.float64)
        return float(self.env.plan.geodesic((float(p[0]), float(p[1])), tuple(self.goal_xy)))

    def navigable(self, xy: Sequence[float]) -> bool:
        return bool(self.env.plan.is_navigable(float(xy[0]), float(xy[1])))

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def open_env(world_dir: str | Path, view_size: tuple[int, int] = (64, 64)) -> WorldEnv:
    return WorldEnv(world_dir, view_size)
