"""Sinkhorn divergence between the predicted subgoal distribution and the ground-truth subgoal cells.

Both measures live on the metric plane: the prediction puts the softmax mass of every cell at the cell's
centre, the target spreads unit mass uniformly over the cells holding a ground-truth subgoal. The ground
cost is the Euclidean distance between cell centres (``p=1``), and the divergence is the debiased one,
S(a, b) = OT(a, b) - OT(a, a)/2 - OT(b, b)/2, which is 0 exactly when a == b.

The self term OT(a, a) over all 1152 cells dominates the cost on CPU (a 1152x1152 kernel per sample), so
training may evaluate it on the ``self_support`` highest-mass cells of the prediction (renormalised). That
is exact whenever the prediction's mass lies on those cells (in particular at a == b) and only approximates
the entropic bias correction of diffuse early predictions. Validation uses the exact term.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .occupancy import DEFAULT_GRID, RadialGrid


@dataclass(frozen=True)
class SinkhornConfig:
    blur: float = 0.1  # metres: entropic scale (eps = blur for p=1)
    scaling: float = 0.6  # epsilon-scaling ratio
    self_support: int | None = None  # None: exact self term over all cells


def _samples_loss(cfg: SinkhornConfig, diameter: float):
    try:
        from geomloss import SamplesLoss
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the SGM loss needs geomloss: pip install 'avln[sgm]' (or pip install geomloss)") from exc
    return SamplesLoss("sinkhorn", p=1, blur=cfg.blur, scaling=cfg.scaling, debias=False,
                       backend="tensorized", diameter=diameter)


def pad_targets(cells: Sequence[Sequence[int]], grid: RadialGrid = DEFAULT_GRID) -> tuple[Tensor, Tensor]:
    """Target measures as a padded batch: (B, K, 2) points and (B, K) weights, each row summing to 1.

    Rows with fewer than K distinct cells are padded with copies of their first cell, which share that
    cell's mass, so the padded measure is the same measure (no zero weights reach the log-domain solver).
    """
    xy = grid.cell_xy()
    uniq = [np.unique(np.asarray(c, dtype=np.int64)) for c in cells]
    if any(u.size == 0 for u in uniq):
        raise ValueError("every target needs at least one subgoal cell")
    k = max(u.size for u in uniq)
    pts = np.zeros((len(uniq), k, 2), np.float32)
    wts = np.zeros((len(uniq), k), np.float32)
    for i, u in enumerate(uniq):
        n, extra = u.size, k - u.size
        pts[i, :n] = xy[u]
        pts[i, n:] = xy[u[0]]
        wts[i, :n] = 1.0 / n
        wts[i, 0] = wts[i, n:] = 1.0 / (n * (extra + 1))
    return torch.from_numpy(pts), torch.from_numpy(wts)


class SinkhornDivergence(torch.nn.Module):
    """Callable loss: ``(probs (B, cells), target_cells) -> (B,)`` divergences."""

    def __init__(self, cfg: SinkhornConfig = SinkhornConfig(), grid: RadialGrid = DEFAULT_GRID):
        super().__init__()
        self.cfg, self.grid = cfg, grid
        self.register_buffer("xy", torch.from_numpy(grid.cell_xy().astype(np.float32)), persistent=False)
        self._ot = _samples_loss(cfg, diameter=2.0 * grid.max_range)

    def forward(self, probs: Tensor, target_cells: Sequence[Sequence[int]]) -> Tensor:
        b = probs.shape[0]
        if probs.shape[1] != self.grid.num_cells:
            raise ValueError(f"expected {self.grid.num_cells} cells, got {probs.shape[1]}")
        y, bw = pad_targets(target_cells, self.grid)
        x = self.xy.unsqueeze(0).expand(b, -1, -1).contiguous()
        cross = self._ot(probs, x, bw, y)
        target_self = self._ot(bw, y, bw, y)
        m = self.cfg.self_support
        if m is None or m >= probs.shape[1]:
            pred_self = self._ot(probs, x, probs, x)
        else:
            top, idx = probs.topk(m, dim=1)
            top = top / top.sum(1, keepdim=True)
            xs = self.xy[idx]
            pred_self = self._ot(top, xs, top, xs)
        return cross - 0.5 * pred_self - 0.5 * target_self
