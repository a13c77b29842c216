"""What the continuous agent needs from a continuous world, and how it gets it.

``ContinuousEnv`` is the interface the agent, the SGM data generator and the evaluation use. ``open_env``
returns the embedded world's continuous environment (``avln.world.continuous``) through a thin adapter
when that module exists, and otherwise ``SceneEnv``: a minimal stand-in built from the world's own pieces
(house layout, MuJoCo scene ray casts and renders, connectivity graph) with the same semantics --
FORWARD 0.25 m, TURN 15 degrees, STOP, collisions, a 1440-beam laser with 4.8 m range, ground-truth
subgoals = reachable neighbouring viewpoints in range, geodesic distance to the goal.
"""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from ..graph import DataError, NavGraph, load_graph


class Action(IntEnum):
    STOP = 0
    FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


@dataclass(frozen=True)
class EnvConfig:
    forward_step: float = 0.25  # metres
    turn_angle: float = math.radians(15.0)
    laser_beams: int = 1440
    laser_range: float = 4.8
    laser_height: float = 0.4  # metres above the floor
    camera_height: float = 1.5
    view_size: tuple[int, int] = (64, 64)  # (H, W) of rendered views for the agent's CNN
    agent_radius: float = 0.15
    success_distance: float = 3.0


@dataclass
class Episode:
    """One R2R-format episode (one instruction of one path)."""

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


def load_episodes(world_dir: str | Path, split: str, limit: int | None = None) -> list[Episode]:
    """Every (path, instruction) pair of ``DIR/r2r/R2R_<split>.json``, in file order."""
    path = Path(world_dir) / "r2r" / f"R2R_{split}.json"
    if not path.is_file():
        raise DataError(f"no episodes for split {split!r}: {path} does not exist")
    out = []
    for item in json.loads(path.read_text()):
        for j, instr in enumerate(item["instructions"]):
            out.append(Episode(f"{item['path_id']}_{j}", item["scan"], list(item["path"]), float(item["heading"]), instr))
    return out[:limit] if limit else out


class ContinuousEnv(Protocol):
    config: EnvConfig
    graph: NavGraph

    def reset(self, episode: Episode) -> None: ...
    @property
    def position(self) -> np.ndarray: ...  # (x, y) on the floor
    @property
    def heading(self) -> float: ...  # clockwise from +y, radians
    def step(self, action: Action) -> bool: ...  # True if a FORWARD collided (no motion)
    def scan(self) -> tuple[np.ndarray, np.ndarray]: ...  # ranges, beam headings relative to the agent
    def render_views(self, views: Sequence[int]) -> np.ndarray: ...  # (n, H, W, 3) uint8
    def subgoals(self) -> np.ndarray: ...  # (K, 2) world (x, y) of ground-truth subgoals
    def geodesic_to_goal(self, xy: Sequence[float] | None = None) -> float: ...


@dataclass
class SceneEnv:
    """Stand-in continuous environment over an embedded-world directory (see the module docstring)."""

    world_dir: Path
    config: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self) -> None:
        self.world_dir = Path(self.world_dir)
        self._scenes: dict[str, object] = {}
        self.scan_id: str | None = None
        self._xy = np.zeros(2)
        self._heading = 0.0
        self.goal: str | None = None

    # -- episode ------------------------------------------------------------------------------------
    def _scene(self, scan: str):
        if scan not in self._scenes:
            from ..world.house import load_house
            from ..world.render import Scene

            if len(self._scenes) >= 2:  # keep GL contexts bounded
                for s in self._scenes.values():
                    s.close()  # type: ignore[attr-defined]
                self._scenes.clear()
            self._scenes[scan] = Scene(load_house(self.world_dir / "houses" / f"{scan}.json"))
        return self._scenes[scan]

    def reset(self, episode: Episode) -> None:
        self.scan_id = episode.scan
        self.graph = load_graph(self.world_dir / "connectivity", episode.scan)
        self.scene = self._scene(episode.scan)
        self._xy = self.graph.position(episode.start)[:2].astype(np.float64).copy()
        self._heading = float(episode.heading) % (2 * math.pi)
        self.goal = episode.goal

    @property
    def position(self) -> np.ndarray:
        return self._xy.copy()

    @property
    def heading(self) -> float:
        return self._heading

    def set_pose(self, xy: Sequence[float], heading: float) -> None:
        self._xy = np.asarray(xy, np.float64)[:2].copy()
        self._heading = float(heading) % (2 * math.pi)

    # -- motion -------------------------------------------------------------------------------------
    def step(self, action: Action) -> bool:
        cfg = self.config
        if action == Action.TURN_LEFT:
            self._heading = (self._heading - cfg.turn_angle) % (2 * math.pi)
        elif action == Action.TURN_RIGHT:
            self._heading = (self._heading + cfg.turn_angle) % (2 * math.pi)
        elif action == Action.FORWARD:
            d = np.array([math.sin(self._heading), math.cos(self._heading)])
            if self._blocked(d, cfg.forward_step):
                return True
            self._xy = self._xy + cfg.forward_step * d
        return False

    def _blocked(self, direction: np.ndarray, dist: float) -> bool:
        """Rays at knee/waist/head height from the centre and both sides of the body."""
        cfg = self.config
        side = np.array([direction[1], -direction[0]]) * cfg.agent_radius
        need = dist + cfg.agent_radius
        for z in (0.2, 0.7, 1.4):
            for off in (np.zeros(2), side, -side):
                p = self._xy + off
                d, _ = self.scene.ray([p[0], p[1], z], [direction[0], direction[1], 0.0])
                if d < need:
                    return True
        return False

    # -- sensors ------------------------------------------------------------------------------------
    def scan(self) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        rel = np.arange(cfg.laser_beams) * (2 * math.pi / cfg.laser_beams)
        absolute = self._heading + rel
        dirs = np.stack([np.sin(absolute), np.cos(absolute), np.zeros_like(absolute)], 1)
        ranges = self.scene.multi_ray([self._xy[0], self._xy[1], cfg.laser_height], dirs, cfg.laser_range)
        return ranges, rel

    def render_views(self, views: Sequence[int]) -> np.ndarray:
        from ..geometry import view_elevation, view_heading

        cam = [self._xy[0], self._xy[1], self.config.camera_height]
        h, w = self.config.view_size
        if not len(views):
            return np.zeros((0, h, w, 3), np.uint8)
        return np.stack([self.scene.render(cam, view_heading(v), view_elevation(v), (h, w)) for v in views])

    # -- ground truth -------------------------------------------------------------------------------
    def _visible_viewpoints(self, xy: np.ndarray, max_range: float) -> list[tuple[str, float]]:
        from ..world.navgraph import edge_clear

        out = []
        for vp in self.graph.viewpoints:
            p = self.graph.position(vp)[:2]
            d = float(np.linalg.norm(p - xy))
            if d <= max_range and (d < 0.3 or edge_clear(self.scene, np.asarray(xy, float), np.asarray(p, float))):
                out.append((vp, d))
        return out

    def subgoals(self) -> np.ndarray:
        """Viewpoints within laser range reachable in a straight line, farther than 0.5 m."""
        vis = self._visible_viewpoints(self._xy, self.config.laser_range - 0.05)
        pts = [self.graph.position(vp)[:2] for vp, d in vis if d > 0.5]
        return np.array(pts, np.float64).reshape(-1, 2)

    def geodesic_to_goal(self, xy: Sequence[float] | None = None) -> float:
        """Straight line to a visible viewpoint, then the graph; falls back to the nearest viewpoint."""
        p = self._xy if xy is None else np.asarray(xy, np.float64)[:2]
        dist = self.graph.distances_from(self.goal)
        vis = self._visible_viewpoints(p, 8.0)
        if not vis:
            vp = min(self.graph.viewpoints, key=lambda v: float(np.linalg.norm(self.graph.position(v)[:2] - p)))
            vis = [(vp, float(np.linalg.norm(self.graph.position(vp)[:2] - p)))]
        return float(min(d + dist.get(vp, math.inf) for vp, d in vis))

    def close(self) -> None:
        for s in self._scenes.values():
            s.close()  # type: ignore[attr-defined]
        self._scenes.clear()


def open_env(world_dir: str | Path, config: EnvConfig = EnvConfig()) -> ContinuousEnv:
    """The world's continuous environment if this build has one (adapted), else ``SceneEnv``."""
    try:
        importlib.import_module("avln.world.continuous")
    except ModuleNotFoundError as exc:
        if exc.name not in ("avln.world.continuous", "avln.world"):
            raise
    return SceneEnv(Path(world_dir), config)


