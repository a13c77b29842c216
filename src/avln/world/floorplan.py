"""2D floor plan of a house rasterised into an occupancy grid: collisions and geodesic distances.

Walls (below door height) and furniture footprints are obstacles; cells closer than the agent radius to an
obstacle are not navigable. Geodesic distance is Dijkstra over the 8-connected navigable cells.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .house import House, wall_boxes


class FloorPlan:
    def __init__(self, house: House, resolution: float = 0.05, agent_radius: float = 0.18):
        from scipy import ndimage

        self.res = resolution
        self.radius = agent_radius
        x0, y0, x1, y1 = house.bounds
        self.origin = np.array([x0 - 0.2, y0 - 0.2])
        self.shape = (int(math.ceil((y1 - y0 + 0.4) / resolution)), int(math.ceil((x1 - x0 + 0.4) / resolution)))
        occ = np.ones(self.shape, bool)  # outside the house is solid
        for r in house.rooms:
            self._fill(occ, r.x0, r.y0, r.x1, r.y1, False)
        for _, _, bx0, by0, bx1, by1, z0, _ in wall_boxes(house):
            if z0 < 0.5:
                self._fill(occ, bx0, by0, bx1, by1, True)
        for o in house.objects:
            if o.category != "painting":
                self._fill(occ, *o.footprint(), True)
        self.occupied = occ
        self.clearance = ndimage.distance_transform_edt(~occ) * resolution
        self.navigable = self.clearance > agent_radius
        self._geo_cache: dict[tuple[int, int], np.ndarray] = {}

    def _fill(self, grid: np.ndarray, x0: float, y0: float, x1: float, y1: float, value: bool) -> None:
        c0, r0 = self.cell(x0, y0)
        c1, r1 = self.cell(x1, y1)
        grid[max(r0, 0): r1 + 1, max(c0, 0): c1 + 1] = value

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """(column, row) of a world point."""
        c = int(math.floor((x - self.origin[0]) / self.res))
        r = int(math.floor((y - self.origin[1]) / self.res))
        return c, r

    def is_navigable(self, x: float, y: float) -> bool:
        c, r = self.cell(x, y)
        return 0 <= r < self.shape[0] and 0 <= c < self.shape[1] and bool(self.navigable[r, c])

    def segment_navigable(self, a, b) -> bool:
        """True if every point of the segment a -> b (x, y) is navigable (sampled at half a cell)."""
        n = max(2, int(math.dist(a[:2], b[:2]) / (self.res * 0.5)) + 1)
        t = np.linspace(0.0, 1.0, n)
        c = np.floor((a[0] + (b[0] - a[0]) * t - self.origin[0]) / self.res).astype(np.int64)
        r = np.floor((a[1] + (b[1] - a[1]) * t - self.origin[1]) / self.res).astype(np.int64)
        if c.min() < 0 or r.min() < 0 or c.max() >= self.shape[1] or r.max() >= self.shape[0]:
            return False
        return bool(self.navigable[r, c].all())

    def nearest_navigable(self, x: float, y: float) -> tuple[int, int]:
        c, r = self.cell(x, y)
        if 0 <= r < self.shape[0] and 0 <= c < self.shape[1] and self.navigable[r, c]:
            return c, r
        rr, cc = np.nonzero(self.navigable)
        k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
        return int(cc[k]), int(rr[k])

    def _graph(self):
        return _grid_graph(self.navigable.tobytes(), self.shape, self.res)

    def distance_field(self, x: float, y: float) -> np.ndarray:
        """Geodesic distance (m) from (x, y) to every cell (inf where unreachable)."""
        from scipy.sparse.csgraph import dijkstra

        key = self.nearest_navigable(x, y)
        if key not in self._geo_cache:
            graph = self._graph()
            src = key[1] * self.shape[1] + key[0]
            self._geo_cache[key] = dijkstra(graph, indices=src).reshape(self.shape)
        return self._geo_cache[key]

    def geodesic(self, a, b) -> float:
        """Geodesic distance between two floor points (m); inf if no navigable path."""
        field = self.distance_field(b[0], b[1])
        c, r = self.nearest_navigable(a[0], a[1])
        extra = math.dist(a[:2], (self.origin[0] + (c + 0.5) * self.res, self.origin[1] + (r + 0.5) * self.res))
        return float(field[r, c]) + (extra if extra > self.res else 0.0)


@lru_cache(maxsize=16)
def _grid_graph(nav_bytes: bytes, shape: tuple[int, int], res: float):
    from scipy.sparse import coo_matrix

    nav = np.frombuffer(nav_bytes, bool).reshape(shape)
    h, w = shape
    idx = np.arange(h * w).reshape(shape)
    rows, cols, vals = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        c0, c1 = (0, w - dc) if dc >= 0 else (-dc, w)
        sa = idx[0: h - dr, c0:c1]
        sb = idx[dr:h, c0 + dc: c1 + dc]
        ok = nav.flat[sa] & nav.flat[sb]
        rows.append(sa[ok])
        cols.append(sb[ok])
        vals.append(np.full(int(ok.sum()), res * math.hypot(dr, dc)))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    return coo_matrix((np.concatenate([v, v]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(h * w, h * w)).tocsr()
