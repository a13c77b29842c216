"""Continuous variant of the embedded world (VLN-CE style) for the continuous-VLN subgoal module.

The agent has a pose (x, y, heading) on the floor; heading is in radians clockwise from +y, like
``avln.geometry``. Low-level actions: FORWARD 0.25 m, TURN_LEFT / TURN_RIGHT 15 degrees, STOP. Collisions use
the house's 2D floor plan (walls + furniture footprints dilated by the agent radius); a blocked forward step
slides along the blocking axis-aligned wall when it can, otherwise the agent stays put.

The 2D laser scan has 1440 beams (0.25 degrees apart) cast with MuJoCo ``mj_multiRay`` at ``laser_height``:
beam 0 points straight ahead and beam ``i`` points at relative heading ``+i * 2*pi/1440`` *clockwise* (to the
right), i.e. absolute heading ``heading + i * 2*pi/1440``. Ranges are metres, clipped to ``max_range``
(4.8 m; a beam with no hit returns exactly ``max_range``).

Ground-truth subgoals of a pose are the graph viewpoints within ``subgoal_range`` that the agent can walk to
in a straight line (navigable floor all the way), as (distance, relative heading clockwise).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from ..geometry import CAMERA_VFOV, heading_elevation, wrap_angle
from ..graph import DataError, load_graph
from .floorplan import FloorPlan
from .house import load_house
from .render import CAMERA_HEIGHT, Scene


class Action(IntEnum):
    STOP = 0
    FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


@dataclass
class ContinuousConfig:
    forward_step: float = 0.25
    turn_angle: float = math.radians(15.0)
    agent_radius: float = 0.18
    sliding: bool = True
    laser_beams: int = 1440
    max_range: float = 4.8
    laser_height: float = 0.4
    subgoal_range: float = 4.8
    min_subgoal_distance: float = 0.4
    image_size: tuple[int, int] = (480, 640)  # (height, width); VFOV 60 deg, so 640x480 has the MP3D HFOV
    camera_height: float = CAMERA_HEIGHT
    success_distance: float = 3.0
    max_steps: int = 500


@dataclass
class Pose:
    x: float
    y: float
    heading: float  # radians, clockwise from +y

    def forward(self) -> np.ndarray:
        return np.array([math.sin(self.heading), math.cos(self.heading)])


@dataclass
class GroundTruthSubgoal:
    viewpoint: str
    distance: float  # metres from the agent
    rel_heading: float  # radians, clockwise from the agent's heading, in [-pi, pi)


@dataclass
class Episode:
    episode_id: str  # "<path_id>_<instruction index>"
    scan: str
    instruction: str
    path: list[str]  # reference viewpoints
    start: Pose
    goal: tuple[float, float]
    reference_path: list[tuple[float, float]] = field(default_factory=list)


class ContinuousEnv:
    """One house of a built world, with continuous poses, low-level actions, laser and ground truth."""

    def __init__(self, world_dir: str | Path, scan: str, config: ContinuousConfig | None = None):
        self.root = Path(world_dir)
        self.cfg = config or ContinuousConfig()
        self.scan = scan
        self.house = load_house(self.root / "houses" / f"{scan}.json")
        self.graph = load_graph(self.root / "connectivity", scan)
        self.scene = Scene(self.house, CAMERA_VFOV)
        self.plan = FloorPlan(self.house, agent_radius=self.cfg.agent_radius)
        self.pose = Pose(0.0, 0.0, 0.0)
        self.episode: Episode | None = None
        self.steps = 0
        self.done = False
        angles = self.laser_angles()
        self._beam_rel = angles
        self.collisions = 0

    # ------------------------------------------------------------------ episodes
    @staticmethod
    def load_episodes(world_dir: str | Path, split: str, scan: str | None = None) -> list[Episode]:
        """Episodes of an R2R split (one per instruction), from the same paths as the discrete tasks."""
        root = Path(world_dir)
        f = root / "r2r" / f"R2R_{split}.json"
        if not f.is_file():
            raise DataError(f"no task file {f}")
        out = []
        graphs = {}
        for item in json.loads(f.read_text()):
            if scan is not None and item["scan"] != scan:
                continue
            g = graphs.setdefault(item["scan"], load_graph(root / "connectivity", item["scan"]))
            ref = [tuple(float(v) for v in g.position(vp)[:2]) for vp in item["path"]]
            for k, text in enumerate(item["instructions"]):
                out.append(Episode(f"{item['path_id']}_{k}", item["scan"], text, list(item["path"]),
                                   Pose(ref[0][0], ref[0][1], float(item["heading"])), ref[-1], ref))
        return out

    def reset(self, episode: Episode | Pose) -> dict:
        """Start an episode (or just place the agent at a pose); returns the observation."""
        if isinstance(episode, Episode):
            if episode.scan != self.scan:
                raise DataError(f"episode {episode.episode_id} is in scan {episode.scan!r}, env holds {self.scan!r}")
            self.episode, pose = episode, episode.start
        else:
            self.episode, pose = None, episode
        if not self.plan.is_navigable(pose.x, pose.y):
            raise DataError(f"pose ({pose.x:.2f}, {pose.y:.2f}) is not on navigable floor of {self.scan!r}")
        self.pose = Pose(pose.x, pose.y, pose.heading % (2 * math.pi))
        self.steps, self.done, self.collisions = 0, False, 0
        return self.observe()

    def step(self, action: Action | int, observe: bool = True) -> tuple[dict | None, bool, dict]:
        """Apply one low-level action; returns (observation, done, info). ``observe=False`` skips the
        observation (laser and ground-truth subgoals: most of a step's cost) and returns None for it, and
        the distance to the goal unless the action is STOP, for callers that only move (a controller walking
        to a subgoal)."""
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        action = Action(int(action))
        collided = False
        if action == Action.FORWARD:
            collided = self._move(self.cfg.forward_step)
        elif action == Action.TURN_LEFT:
            self.pose.heading = (self.pose.heading - self.cfg.turn_angle) % (2 * math.pi)
        elif action == Action.TURN_RIGHT:
            self.pose.heading = (self.pose.heading + self.cfg.turn_angle) % (2 * math.pi)
        self.steps += 1
        self.collisions += int(collided)
        self.done = action == Action.STOP or self.steps >= self.cfg.max_steps
        info = {"collided": collided, "steps": self.steps}
        if self.episode is not None and (observe or action == Action.STOP):  # a geodesic search per call
            d = self.distance_to_goal()
            info["distance_to_goal"] = d
            info["success"] = bool(self.done and action == Action.STOP and d <= self.cfg.success_distance)
        return (self.observe() if observe else None), self.done, info

    def _move(self, dist: float) -> bool:
        """Move forward with collision; returns True if the full step was blocked or shortened."""
        start = np.array([self.pose.x, self.pose.y])
        target = start + self.pose.forward() * dist
        if self.plan.segment_navigable(start, target):
            self.pose.x, self.pose.y = float(target[0]), float(target[1])
            return False
        if self.cfg.sliding:
            delta = target - start
            for axis in np.argsort(-np.abs(delta)):
                slide = start.copy()
                slide[axis] += delta[axis]
                if abs(delta[axis]) > 1e-3 and self.plan.segment_navigable(start, slide):
                    self.pose.x, self.pose.y = float(slide[0]), float(slide[1])
                    break
        return True

    # ------------------------------------------------------------------ sensing
    def laser_angles(self) -> np.ndarray:
        """Relative heading of each beam (radians, clockwise from forward)."""
        return np.arange(self.cfg.laser_beams) * (2 * math.pi / self.cfg.laser_beams)

    def laser_scan(self, pose: Pose | None = None) -> np.ndarray:
        """(laser_beams,) float32 ranges in metres; beam 0 forward, beams go clockwise; no hit -> max_range."""
        p = pose or self.pose
        h = p.heading + self._beam_rel
        dirs = np.stack([np.sin(h), np.cos(h), np.zeros_like(h)], 1)
        d = self.scene.multi_ray([p.x, p.y, self.cfg.laser_height], dirs, self.cfg.max_range)
        return np.minimum(d, self.cfg.max_range).astype(np.float32)

    def render(self, pose: Pose | None = None, size: tuple[int, int] | None = None, depth: bool = True,
               elevation: float = 0.0) -> dict:
        """{'rgb': (H, W, 3) uint8, 'depth': (H, W) float32 metres} at a pose (default: the agent's)."""
        p = pose or self.pose
        hw = size or self.cfg.image_size
        pos = (p.x, p.y, self.cfg.camera_height)
        out = {"rgb": self.scene.render(pos, p.heading, elevation, hw, "rgb")}
        if depth:
            out["depth"] = self.scene.render(pos, p.heading, elevation, hw, "depth")
        return out

    def observe(self, rgb: bool = False) -> dict:
        """Pose, laser scan and ground-truth subgoals (cheap); RGB/depth only when asked (rendering costs)."""
        obs = {"pose": Pose(self.pose.x, self.pose.y, self.pose.heading), "laser": self.laser_scan(),
               "subgoals": self.subgoals()}
        if rgb:
            obs.update(self.render())
        return obs

    def subgoals(self, pose: Pose | None = None) -> list[GroundTruthSubgoal]:
        """Viewpoints within range reachable in a straight line, sorted by distance."""
        p = pose or self.pose
        out = []
        for vp in self.graph.viewpoints:
            pos = self.graph.position(vp)
            dist = math.hypot(pos[0] - p.x, pos[1] - p.y)
            if not (self.cfg.min_subgoal_distance <= dist <= self.cfg.subgoal_range):
                continue
            if not self.plan.segment_navigable((p.x, p.y), (pos[0], pos[1])):
                continue
            h = heading_elevation((p.x, p.y, 0.0), (pos[0], pos[1], 0.0))[0]
            out.append(GroundTruthSubgoal(vp, dist, wrap_angle(h - p.heading)))
        return sorted(out, key=lambda s: (s.distance, s.viewpoint))

    def subgoal_array(self, pose: Pose | None = None) -> np.ndarray:
        """Ground-truth subgoals as a (K, 2) float32 array of (distance m, relative heading rad clockwise)."""
        sg = self.subgoals(pose)
        return np.array([[s.distance, s.rel_heading] for s in sg], np.float32).reshape(-1, 2)

    def distance_to_goal(self, pose: Pose | None = None) -> float:
        """Geodesic distance (m) from the pose to the episode's goal over the floor plan."""
        if self.episode is None:
            raise RuntimeError("no episode: reset() with an Episode first")
        p = pose or self.pose
        return self.plan.geodesic((p.x, p.y), self.episode.goal)

    def close(self) -> None:
        self.scene.close()
