"""Navigation graph of a house: viewpoints on free floor ~1.8 m apart, edges checked by MuJoCo ray casts.

Viewpoints sit at every doorway and on a jittered lattice inside each room, kept clear of walls and
furniture, like the roughly 2 m spacing of Matterport3D scans. Two viewpoints are joined when they are close
and a bundle of rays (several heights, both shoulders) between them hits nothing, so an edge never passes
through a wall or a piece of furniture. Output is the Matterport3D ``<scan>_connectivity.json`` format.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .house import House, load_house
from .render import CAMERA_HEIGHT, Scene

RAY_HEIGHTS = (0.15, 0.5, 1.0, CAMERA_HEIGHT)
SHOULDER = 0.18  # half body width checked at knee height


@dataclass
class NavConfig:
    spacing: float = 1.8  # lattice spacing inside rooms (m)
    max_edge: float = 2.7  # longest edge (m)
    wall_clearance: float = 0.4
    object_clearance: float = 0.35
    jitter: float = 0.15
    visible_range: float = 8.0
    min_separation: float = 0.95


@dataclass
class NavViewpoint:
    id: str
    x: float
    y: float
    room: int  # room id, or -1 for a doorway viewpoint
    door: int = -1  # door index for doorway viewpoints

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, CAMERA_HEIGHT])


@dataclass
class NavData:
    scan: str
    viewpoints: list[NavViewpoint]
    edges: set[tuple[int, int]] = field(default_factory=set)  # index pairs i < j
    visible: set[tuple[int, int]] = field(default_factory=set)


def _free_mask(house: House, room, cfg: NavConfig, res: float = 0.1):
    xs = np.arange(room.x0 + cfg.wall_clearance, room.x1 - cfg.wall_clearance + 1e-9, res)
    ys = np.arange(room.y0 + cfg.wall_clearance, room.y1 - cfg.wall_clearance + 1e-9, res)
    if xs.size == 0 or ys.size == 0:
        return xs, ys, np.zeros((ys.size, xs.size), bool)
    gx, gy = np.meshgrid(xs, ys)
    free = np.ones_like(gx, bool)
    c = cfg.object_clearance
    for o in house.objects:
        if o.room != room.id or o.category == "painting":
            continue
        x0, y0, x1, y1 = o.footprint()
        free &= ~((gx > x0 - c) & (gx < x1 + c) & (gy > y0 - c) & (gy < y1 + c))
    return xs, ys, free


def _corridor_targets(house: House, room, cfg: NavConfig, step: float = 1.9) -> list[tuple[float, float]]:
    along_x = (room.x1 - room.x0) >= (room.y1 - room.y0)
    lo, hi = (room.x0, room.x1) if along_x else (room.y0, room.y1)
    mid = (room.y0 + room.y1) / 2 if along_x else (room.x0 + room.x1) / 2
    doors = sorted((d.x if along_x else d.y) for d in house.doors_of(room.id))
    anchors = [lo + cfg.wall_clearance] + doors + [hi - cfg.wall_clearance]
    out = [a for a in (anchors[0], anchors[-1]) if all(abs(a - d) > 0.8 for d in doors)]
    for a, b in zip(anchors, anchors[1:]):
        k = max(0, math.ceil((b - a) / step) - 1)
        out += [a + (b - a) * (i + 1) / (k + 1) for i in range(k)]
    return [(c, mid) if along_x else (mid, c) for c in out]


def _lattice(lo: float, hi: float, cfg: NavConfig) -> np.ndarray:
    """Lattice coordinates along one room side: about ``spacing`` apart, or the middle of a short side."""
    n = max(1, int(round((hi - lo - 2 * cfg.wall_clearance) / cfg.spacing)) + 1)
    if n == 1:
        return np.array([(lo + hi) / 2])
    return np.linspace(lo + cfg.wall_clearance + 0.2, hi - cfg.wall_clearance - 0.2, n)


def place_viewpoints(house: House, rng: np.random.Generator, cfg: NavConfig) -> list[NavViewpoint]:
    """Doorway viewpoints first, then per room a jittered lattice snapped to free floor."""
    pts: list[NavViewpoint] = []
    for k, d in enumerate(house.doors):
        pts.append(NavViewpoint("", d.x, d.y, -1, k))
    for room in house.rooms:
        xs, ys, free = _free_mask(house, room, cfg)
        if not free.any():
            continue
        fy, fx = np.nonzero(free)
        cells = np.stack([xs[fx], ys[fy]], 1)
        w, h = room.x1 - room.x0, room.y1 - room.y0
        targets = [(px, py) for px in _lattice(room.x0, room.x1, cfg) for py in _lattice(room.y0, room.y1, cfg)]
        sep = cfg.min_separation
        if min(w, h) < 2.3:  # corridor: points along the centre line, between the doorways
            targets, sep = _corridor_targets(house, room, cfg), 0.7
        added = 0
        for px, py in targets:
            target = np.array([px, py]) + rng.uniform(-cfg.jitter, cfg.jitter, 2)
            dist = np.linalg.norm(cells - target, axis=1)
            j = int(dist.argmin())
            if dist[j] > 0.8:  # no free floor near this lattice point (furniture)
                continue
            cx, cy = cells[j]
            if any(math.hypot(cx - p.x, cy - p.y) < sep for p in pts):
                continue
            pts.append(NavViewpoint("", round(float(cx), 3), round(float(cy), 3), room.id))
            added += 1
        if added == 0:  # keep at least one viewpoint per room: the free cell farthest from everything
            best = max(map(tuple, cells), key=lambda c: min([math.hypot(c[0] - p.x, c[1] - p.y) for p in pts] + [9.0]))
            if min([math.hypot(best[0] - p.x, best[1] - p.y) for p in pts] + [9.0]) > 0.8:
                pts.append(NavViewpoint("", round(float(best[0]), 3), round(float(best[1]), 3), room.id))
    return pts


def _crosses_box(p: np.ndarray, q: np.ndarray, box) -> bool:
    """Does segment p-q (2D) pass through the rectangle (x0, y0, x1, y1)? Slab test."""
    t0, t1 = 0.0, 1.0
    for k in range(2):
        d = q[k] - p[k]
        if abs(d) < 1e-12:
            if not box[k] < p[k] < box[k + 2]:
                return False
            continue
        ta, tb = sorted(((box[k] - p[k]) / d, (box[k + 2] - p[k]) / d))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 >= t1:
            return False
    return True


def obstacle_boxes(house: House, margin: float = 0.1) -> list[tuple[float, float, float, float]]:
    """Furniture footprints (grown by ``margin``): rays can slip between table legs, walkers cannot."""
    out = []
    for o in house.objects:
        if o.category != "painting":
            x0, y0, x1, y1 = o.footprint()
            out.append((x0 - margin, y0 - margin, x1 + margin, y1 + margin))
    return out


def edge_clear(scene: Scene, a: np.ndarray, b: np.ndarray, obstacles=()) -> bool:
    """True if rays at several heights and at both shoulders from a to b (floor points) hit nothing and the
    segment crosses no furniture footprint in ``obstacles``."""
    if any(_crosses_box(a[:2], b[:2], box) for box in obstacles):
        return False
    d = b[:2] - a[:2]
    n = float(np.linalg.norm(d))
    side = np.array([-d[1], d[0]]) / max(n, 1e-9) * SHOULDER
    for z in RAY_HEIGHTS:
        if not scene.segment_clear([a[0], a[1], z], [b[0], b[1], z]):
            return False
    if n > 0.8:  # shoulders: the middle of the segment (the ends are viewpoints, already clear of obstacles)
        u = d / n * 0.35
        for s in (side, -side):
            p, q = a[:2] + u + s, b[:2] - u + s
            if not scene.segment_clear([p[0], p[1], 0.4], [q[0], q[1], 0.4]):
                return False
    return True


def build_navgraph(house: House, scene: Scene, rng: np.random.Generator, cfg: NavConfig | None = None) -> NavData:
    """Viewpoints and ray-checked edges; only the largest connected component is kept."""
    cfg = cfg or NavConfig()
    pts = place_viewpoints(house, rng, cfg)
    n = len(pts)
    pos = np.array([[p.x, p.y] for p in pts])
    edges, visible = set(), set()
    obstacles = obstacle_boxes(house)
    for i in range(n):
        for j in range(i + 1, n):
            dist = float(np.linalg.norm(pos[i] - pos[j]))
            if dist <= cfg.max_edge and edge_clear(scene, pos[i], pos[j], obstacles):
                edges.add((i, j))
            if dist <= cfg.visible_range and scene.segment_clear([*pos[i], CAMERA_HEIGHT], [*pos[j], CAMERA_HEIGHT]):
                visible.add((i, j))
    # largest connected component
    comp = list(range(n))

    def find(i: int) -> int:
        while comp[i] != i:
            comp[i] = comp[comp[i]]
            i = comp[i]
        return i

    for i, j in edges:
        comp[find(i)] = find(j)
    roots = [find(i) for i in range(n)]
    keep_root = max(set(roots), key=roots.count) if n else None
    keep = [i for i in range(n) if roots[i] == keep_root]
    remap = {old: new for new, old in enumerate(keep)}
    vps = []
    for new, old in enumerate(keep):
        p = pts[old]
        vps.append(NavViewpoint(f"{house.scan}_{new:02d}", p.x, p.y, p.room, p.door))
    return NavData(
        house.scan, vps,
        {(remap[i], remap[j]) for i, j in edges if i in remap and j in remap},
        {(remap[i], remap[j]) for i, j in visible if i in remap and j in remap},
    )


def connectivity_json(nav: NavData) -> list[dict]:
    """The Matterport3D connectivity list: pose is row-major 4x4 with the camera position as translation."""
    n = len(nav.viewpoints)
    items = []
    for i, vp in enumerate(nav.viewpoints):
        unob = [False] * n
        vis = [False] * n
        for a, b in nav.edges:
            if i in (a, b):
                unob[b if a == i else a] = True
        for a, b in nav.visible | nav.edges:
            if i in (a, b):
                vis[b if a == i else a] = True
        pose = [1.0, 0.0, 0.0, vp.x, 0.0, 1.0, 0.0, vp.y, 0.0, 0.0, 1.0, CAMERA_HEIGHT, 0.0, 0.0, 0.0, 1.0]
        items.append({"image_id": vp.id, "pose": pose, "included": True, "visible": vis, "unobstructed": unob,
                      "height": CAMERA_HEIGHT})
    return items


def write_connectivity(nav: NavData, connectivity_dir: Path) -> Path:
    connectivity_dir.mkdir(parents=True, exist_ok=True)
    path = connectivity_dir / f"{nav.scan}_connectivity.json"
    path.write_text(json.dumps(connectivity_json(nav)))
    return path


def load_built_house(root: Path, scan: str) -> tuple[House, NavData]:
    """House ``scan`` of a built world: its layout and its NavData (the layout's viewpoints, with rooms, and
    the connectivity file's edges; visibility is not read back), for the generators that run after the build."""
    path = Path(root) / "houses" / f"{scan}.json"
    vps = [NavViewpoint(**v) for v in json.loads(path.read_text())["viewpoints"]]
    conn = json.loads((Path(root) / "connectivity" / f"{scan}_connectivity.json").read_text())
    edges = {(a, b) for a, item in enumerate(conn) for b, ok in enumerate(item["unobstructed"]) if ok and a < b}
    return load_house(path), NavData(scan, vps, edges)
