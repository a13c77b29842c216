"""Radial occupancy grids from a 2D laser scan (the Sim2Sim subgoal-module input).

The grid is polar, centred on the agent: ``range_bins`` rings of ``range_res`` metres by ``heading_bins``
sectors covering a full turn. Headings are relative to the agent's heading and clockwise (the
``avln.geometry`` convention: positive = to the right). Heading bin ``j`` covers
``[-pi + j*w, -pi + (j+1)*w)`` for sector width ``w``, so straight ahead sits at the centre of the heading
axis (between bins ``heading_bins/2 - 1`` and ``heading_bins/2``) and straight behind at both edges.

A cell is *occupied* when a beam of its sector ends in it, *free* when a beam of its sector passes through
it (and none ends there), *unknown* otherwise (behind every hit). A beam that returns no hit (range at or
beyond the maximum, inf or nan) sees its whole sector as free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Input channels of the grid, in order.
CHANNELS = ("occupied", "free", "unknown", "range")


@dataclass(frozen=True)
class RadialGrid:
    range_bins: int = 24
    range_res: float = 0.2  # metres per ring
    heading_bins: int = 48  # 7.5 degree sectors

    @property
    def max_range(self) -> float:
        return self.range_bins * self.range_res

    @property
    def heading_res(self) -> float:
        return 2.0 * math.pi / self.heading_bins

    @property
    def num_cells(self) -> int:
        return self.range_bins * self.heading_bins

    def range_centres(self) -> np.ndarray:
        return (np.arange(self.range_bins) + 0.5) * self.range_res

    def heading_centres(self) -> np.ndarray:
        """Relative heading (radians, clockwise) of each sector's centre."""
        return -math.pi + (np.arange(self.heading_bins) + 0.5) * self.heading_res

    def heading_bin(self, rel_heading: np.ndarray | float) -> np.ndarray:
        """Sector of a relative heading (any value; wrapped)."""
        wrapped = (np.asarray(rel_heading, dtype=np.float64) + math.pi) % (2.0 * math.pi)
        return np.minimum((wrapped / self.heading_res).astype(np.int64), self.heading_bins - 1)

    def range_bin(self, distance: np.ndarray | float) -> np.ndarray:
        """Ring of a distance, clipped to the grid (targets beyond the last ring land in it)."""
        d = np.asarray(distance, dtype=np.float64)
        return np.clip((d / self.range_res).astype(np.int64), 0, self.range_bins - 1)

    def cell_of(self, distance, rel_heading) -> np.ndarray:
        """Flat cell index ``ring * heading_bins + sector``."""
        return self.range_bin(distance) * self.heading_bins + self.heading_bin(rel_heading)

    def cell_polar(self, cell: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """(distance, relative heading) of cell centres."""
        c = np.asarray(cell, dtype=np.int64)
        ring, sector = np.divmod(c, self.heading_bins)
        return self.range_centres()[ring], self.heading_centres()[sector]

    def cell_xy(self) -> np.ndarray:
        """(num_cells, 2) metric positions of all cell centres in the agent frame (x right, y forward)."""
        r, h = np.meshgrid(self.range_centres(), self.heading_centres(), indexing="ij")
        return np.stack([r * np.sin(h), r * np.cos(h)], axis=-1).reshape(-1, 2)


DEFAULT_GRID = RadialGrid()


def beam_headings(num_beams: int, start: float = 0.0) -> np.ndarray:
    """Relative headings of ``num_beams`` evenly spaced beams, beam 0 at ``start``, clockwise."""
    return start + np.arange(num_beams) * (2.0 * math.pi / num_beams)


def occupancy_grid(
    ranges: np.ndarray,
    headings: np.ndarray | None = None,
    grid: RadialGrid = DEFAULT_GRID,
    max_range: float | None = None,
) -> np.ndarray:
    """(4, range_bins, heading_bins) float32 grid: one-hot occupied / free / unknown + normalised range.

    ``ranges``: metres per beam; ``headings``: relative clockwise heading of each beam (default: evenly
    spaced from straight ahead). Returns with ``max_range`` (default the grid's) count as no hit.
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    h = beam_headings(r.size) if headings is None else np.asarray(headings, dtype=np.float64).reshape(-1)
    if h.shape != r.shape:
        raise ValueError(f"{r.size} ranges but {h.size} beam headings")
    limit = grid.max_range if max_range is None else float(max_range)
    hit = np.isfinite(r) & (r < min(limit, grid.max_range) - 1e-6)  # a return at the limit is a miss
    ring = np.where(hit, np.clip((np.where(hit, r, 0.0) / grid.range_res).astype(np.int64), 0, grid.range_bins - 1), grid.range_bins)
    sector = grid.heading_bin(h)
    occupied = np.zeros((grid.range_bins, grid.heading_bins), dtype=bool)
    occupied[ring[hit], sector[hit]] = True
    # rings strictly before the farthest hit (or all rings for a miss) of any beam in the sector are seen
    reach = np.zeros(grid.heading_bins, dtype=np.int64)
    np.maximum.at(reach, sector, ring)
    seen = np.arange(grid.range_bins)[:, None] < reach[None, :]
    free = seen & ~occupied
    unknown = ~(free | occupied)
    rng = np.broadcast_to((grid.range_centres() / grid.max_range)[:, None], occupied.shape)
    return np.stack([occupied, free, unknown, rng]).astype(np.float32)
