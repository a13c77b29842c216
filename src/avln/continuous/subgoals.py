"""From a predicted subgoal distribution to at most a few subgoals, and from subgoals to panorama views.

Peaks are picked greedily (non-maximum suppression): among cells whose 3x3 neighbourhood (circular in
heading) holds at least ``min_mass``, the most probable wins, every cell within ``radius`` metres of it is
suppressed, and so on until ``max_subgoals`` are chosen or no candidate is left. The neighbourhood mass
is the threshold because a subgoal's predicted mass is spread over a few cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import HORIZON_ROW, view_index_for_heading
from .occupancy import DEFAULT_GRID, RadialGrid


@dataclass(frozen=True)
class NMSConfig:
    max_subgoals: int = 5
    radius: float = 1.0  # metres: suppression radius around a chosen peak
    min_mass: float = 0.05  # neighbourhood mass a peak needs


@dataclass(frozen=True)
class Subgoal:
    distance: float  # metres from the agent
    rel_heading: float  # radians, clockwise from the agent's heading
    score: float  # neighbourhood mass
    cell: int

    def position(self, agent_xy: Sequence[float], agent_heading: float) -> np.ndarray:
        """World (x, y) of the subgoal for an agent at ``agent_xy`` facing ``agent_heading``."""
        h = agent_heading + self.rel_heading
        return np.array([agent_xy[0] + self.distance * math.sin(h), agent_xy[1] + self.distance * math.cos(h)])


def neighbourhood_mass(probs: np.ndarray | torch.Tensor, grid: RadialGrid = DEFAULT_GRID) -> np.ndarray:
    """(cells,) -> (R, H): mass of every 3x3 neighbourhood, wrapping in heading, zero-padded in range."""
    p = torch.as_tensor(np.asarray(probs, dtype=np.float32)).reshape(1, 1, grid.range_bins, grid.heading_bins)
    p = F.pad(p, (1, 1, 0, 0), mode="circular")
    p = F.pad(p, (0, 0, 1, 1))
    return F.avg_pool2d(p, 3, stride=1, divisor_override=1)[0, 0].numpy()


def nms(probs: np.ndarray | torch.Tensor, cfg: NMSConfig = NMSConfig(), grid: RadialGrid = DEFAULT_GRID) -> list[Subgoal]:
    """Greedy peak picking, best first: the most probable remaining cell is a subgoal if its 3x3
    neighbourhood holds at least ``min_mass`` (the score), and then silences every cell within ``radius``."""
    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    score = neighbourhood_mass(p, grid).reshape(-1).astype(np.float64)
    xy = grid.cell_xy()
    alive = score >= cfg.min_mass
    out: list[Subgoal] = []
    while len(out) < cfg.max_subgoals and alive.any():
        c = int(np.argmax(np.where(alive, p, -np.inf)))
        d, h = grid.cell_polar(c)
        out.append(Subgoal(float(d), float(h), float(score[c]), c))
        alive &= np.linalg.norm(xy - xy[c], axis=1) > cfg.radius
    return out


def subgoal_views(subgoals: Iterable[Subgoal], agent_heading: float, row: int = HORIZON_ROW) -> list[int]:
    """Panorama views (horizon row, nearest 30-degree heading) that hold a subgoal: the navigable views
    handed to the adaptive encoder. Sorted, distinct."""
    return sorted({view_index_for_heading(agent_heading + s.rel_heading, row) for s in subgoals})


def match_at(pred_xy: np.ndarray, true_xy: np.ndarray, radius: float = 1.0) -> tuple[int, int]:
    """(predictions within ``radius`` of some true subgoal, true subgoals within ``radius`` of some
    prediction): the numerators of precision and recall."""
    pred_xy, true_xy = np.asarray(pred_xy).reshape(-1, 2), np.asarray(true_xy).reshape(-1, 2)
    if pred_xy.size == 0 or true_xy.size == 0:
        return 0, 0
    d = np.linalg.norm(pred_xy[:, None] - true_xy[None], axis=-1)
    return int((d.min(1) <= radius).sum()), int((d.min(0) <= radius).sum())


def polar_to_xy(distance, rel_heading) -> np.ndarray:
    """Agent-frame (x right, y forward) of polar points."""
    d, h = np.asarray(distance, dtype=np.float64), np.asarray(rel_heading, dtype=np.float64)
    return np.stack([d * np.sin(h), d * np.cos(h)], axis=-1)
