"""Training samples for the subgoal module: (occupancy grid, ground-truth subgoal cells) at sampled poses.

Poses are viewpoints and points along graph edges of a split's houses, each with a random heading, so the
grids cover both the discrete positions and the in-between positions a continuous agent passes through.
Subgoals beyond the grid (laser range) are dropped; a pose with none is skipped.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from ..geometry import wrap_angle
from .env import WorldEnv, open_env, world_json
from .occupancy import DEFAULT_GRID, RadialGrid, occupancy_grid


@dataclass
class SGMSamples:
    grids: np.ndarray  # (N, 4, R, H) float32
    cells: list[np.ndarray]  # ground-truth subgoal cells per sample
    polar: list[np.ndarray]  # (K, 2) (distance, relative heading) per sample
    #: with ``view_features``: (N, 36, D) features of each pose's 36 views and (N,) the agent's headings
    views: np.ndarray | None = None
    headings: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.grids)

    def image_input(self, idx, rows: tuple[int, ...], grid: RadialGrid = DEFAULT_GRID):
        """(B, len(rows) * D, heading_bins) image-branch inputs of samples ``idx`` (:func:`sector_features`),
        or None for samples without views."""
        if self.views is None:
            return None
        import torch

        from .sgm import sector_features

        return torch.stack([sector_features(self.views[i], float(self.headings[i]), grid, rows) for i in idx])


def split_scans(world_dir: str | Path, split: str) -> list[str]:
    meta = json.loads(world_json(world_dir).read_text())
    return list(meta["splits"][split])


def relative_polar(agent_xy: np.ndarray, agent_heading: float, pts: np.ndarray) -> np.ndarray:
    """(K, 2) world points -> (K, 2) (distance, clockwise heading relative to the agent)."""
    d = np.asarray(pts, np.float64).reshape(-1, 2) - np.asarray(agent_xy)[None]
    dist = np.linalg.norm(d, axis=1)
    rel = np.array([wrap_angle(math.atan2(x, y) - agent_heading) for x, y in d])
    return np.stack([dist, rel], 1).reshape(-1, 2)


def sample_grids(env: WorldEnv, n: int, scans: list[str], rng: np.random.Generator, grid: RadialGrid = DEFAULT_GRID,
                 desc: str = "poses", view_features: Callable[[np.ndarray], np.ndarray] | None = None) -> SGMSamples:
    """``n`` samples spread evenly over ``scans``; with ``view_features`` (uint8 (36, H, W, 3) -> (36, D)),
    the 36 views of every pose are rendered at the env's view size and their features kept."""
    grids, cells, polar, views, agent_headings = [], [], [], [], []
    per = int(math.ceil(n / len(scans)))
    bar = tqdm(total=per * len(scans), desc=desc, unit="pose", leave=False)
    for scan in scans:
        env.open_scan(scan)
        g = env.graph
        vps = list(g.viewpoints)
        got = tries = 0
        while got < per and tries < 4 * per:
            tries += 1
            a = vps[rng.integers(len(vps))]
            nbrs = g.neighbours(a)
            p = g.position(a)[:2]
            if nbrs and rng.random() < 0.6:  # a point along an edge
                b = g.position(nbrs[rng.integers(len(nbrs))])[:2]
                p = p + rng.uniform(0.0, 1.0) * (b - p)
            p = p + rng.normal(0.0, 0.1, 2)
            if not env.set_pose(p, rng.uniform(0.0, 2 * math.pi)):
                continue
            sg = env.subgoals()
            if len(sg) == 0:
                continue
            pol = relative_polar(env.position, env.heading, sg)
            pol = pol[pol[:, 0] < grid.max_range]
            if len(pol) == 0:
                continue
            ranges, headings = env.scan()
            grids.append(occupancy_grid(ranges, headings, grid, env.config.max_range))
            cells.append(np.unique(grid.cell_of(pol[:, 0], pol[:, 1])))
            polar.append(pol)
            if view_features is not None:
                views.append(np.asarray(view_features(env.render_views(range(36))), np.float32))
                agent_headings.append(env.heading)
            got += 1
            bar.update(1)
    bar.close()
    if view_features is None:
        return SGMSamples(np.stack(grids), cells, polar)
    return SGMSamples(np.stack(grids), cells, polar, np.stack(views), np.array(agent_headings, np.float64))


def make_samples(world_dir: str | Path, split: str, n: int, seed: int,
                 view_features: Callable[[np.ndarray], np.ndarray] | None = None,
                 view_size: tuple[int, int] = (64, 64)) -> SGMSamples:
    """The poses of ``seed`` (the same poses with and without ``view_features``: images are rendered after
    the pose is drawn and never consume the generator)."""
    env = open_env(world_dir, view_size)
    try:
        return sample_grids(env, n, split_scans(world_dir, split), np.random.default_rng(seed), desc=f"{split} poses",
                            view_features=view_features)
    finally:
        env.close()
