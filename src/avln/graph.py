"""Navigation graphs in the Matterport3D ``<scan>_connectivity.json`` format.

The same code reads the real graphs in ``shared/data/connectivity`` and the embedded world's graphs, so
every metric is computed identically on both.
"""

from __future__ import annotations

import heapq
import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterable

import numpy as np

from .errors import DataError, MissingDataError  # noqa: F401  (re-exported: callers import them from here)
from .geometry import Candidate, navigable_candidates, navigable_views


@dataclass
class Viewpoint:
    id: str
    position: np.ndarray  # camera position (x, y, z), metres
    height: float  # camera height above the floor
    included: bool


@dataclass
class NavGraph:
    """Viewpoints and unobstructed edges of one scan, weighted by 3D camera distance."""

    scan: str
    viewpoints: dict[str, Viewpoint]
    edges: dict[str, dict[str, float]] = field(default_factory=dict)
    _dist_cache: dict[str, dict[str, float]] = field(default_factory=dict, repr=False)
    _pred_cache: dict[str, dict[str, str]] = field(default_factory=dict, repr=False)
    _cand_cache: dict[str, tuple[Candidate, ...]] = field(default_factory=dict, repr=False)

    def __contains__(self, vp: str) -> bool:
        return vp in self.viewpoints

    def position(self, vp: str) -> np.ndarray:
        return self.viewpoints[self._check(vp)].position

    def neighbours(self, vp: str) -> list[str]:
        return sorted(self.edges.get(self._check(vp), {}))

    def _check(self, vp: str) -> str:
        if vp not in self.viewpoints:
            raise DataError(f"viewpoint {vp!r} not in scan {self.scan!r}")
        return vp

    def _dijkstra(self, src: str) -> None:
        dist = {src: 0.0}
        pred: dict[str, str] = {}
        heap = [(0.0, src)]
        done: set[str] = set()
        while heap:
            d, u = heapq.heappop(heap)
            if u in done:
                continue
            done.add(u)
            for v, w in self.edges.get(u, {}).items():
                nd = d + w
                if nd < dist.get(v, math.inf) - 1e-12:
                    dist[v] = nd
                    pred[v] = u
                    heapq.heappush(heap, (nd, v))
        self._dist_cache[src] = dist
        self._pred_cache[src] = pred

    def distances_from(self, src: str) -> dict[str, float]:
        self._check(src)
        if src not in self._dist_cache:
            self._dijkstra(src)
        return self._dist_cache[src]

    def distance(self, a: str, b: str) -> float:
        """Shortest-path (geodesic) distance over unobstructed edges; inf if unreachable."""
        self._check(b)
        return self.distances_from(a).get(b, math.inf)

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoints from ``a`` to ``b`` inclusive along a shortest path."""
        if math.isinf(self.distance(a, b)):
            raise DataError(f"{b!r} unreachable from {a!r} in scan {self.scan!r}")
        pred = self._pred_cache[a]
        path = [b]
        while path[-1] != a:
            path.append(pred[path[-1]])
        return path[::-1]

    def path_length(self, path: Iterable[str]) -> float:
        path = list(path)
        return float(sum(np.linalg.norm(self.position(u) - self.position(v)) for u, v in zip(path, path[1:])))

    def candidates(self, vp: str) -> list[Candidate]:
        """Navigable neighbours of ``vp`` assigned to panorama views (see geometry.navigable_candidates).
        Cached per viewpoint, like the shortest paths: the graph does not change once parsed, and training
        asks for the same viewpoints' candidates at every step."""
        if vp not in self._cand_cache:
            neighbours = [(n, self.position(n)) for n in self.neighbours(vp)]
            self._cand_cache[vp] = tuple(navigable_candidates(self.position(vp), neighbours))
        return list(self._cand_cache[vp])

    def navigable_views(self, vp: str) -> list[int]:
        return navigable_views(self.candidates(vp))


def parse_connectivity(scan: str, items: list, source: str = "<memory>") -> NavGraph:
    """Build a NavGraph from the parsed JSON list of a connectivity file. Every viewpoint must be an object with
    a unique string ``image_id``, a ``pose`` of 16 finite numbers (a row-major 4x4 camera-to-world matrix),
    a boolean ``included``, an optional finite ``height`` and an ``unobstructed`` list of one boolean per
    viewpoint of the file (a square matrix); anything else is refused, never read as a default."""
    if not isinstance(items, list):
        raise DataError(f"{source}: expected a JSON list of viewpoints, got {type(items).__name__}")
    if not items:
        raise DataError(f"{source}: holds no viewpoints")
    vps: dict[str, Viewpoint] = {}
    ids: list[str] = []
    for i, item in enumerate(items):
        try:
            vid, viewpoint = _parse_viewpoint(item, len(items))
            if vid in vps:
                raise ValueError(f"image_id {vid!r} names viewpoint #{ids.index(vid)} too")
            vps[vid] = viewpoint
            ids.append(vid)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{source}: malformed viewpoint #{i}: {exc!r}") from exc
    graph = NavGraph(scan, {v: vps[v] for v in ids if vps[v].included})
    for i, item in enumerate(items):
        u = ids[i]
        if u not in graph.viewpoints:
            continue
        for j, ok in enumerate(item["unobstructed"]):
            v = ids[j]
            if ok and v in graph.viewpoints and v != u:
                w = float(np.linalg.norm(vps[u].position - vps[v].position))
                graph.edges.setdefault(u, {})[v] = w
                graph.edges.setdefault(v, {})[u] = w
    return graph


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _parse_viewpoint(item, count: int) -> tuple[str, Viewpoint]:
    """One entry of a connectivity file (ValueError / TypeError / KeyError saying what is wrong)."""
    if not isinstance(item, dict):
        raise TypeError(f"expected an object, got {type(item).__name__}")
    vid = item["image_id"]
    if not isinstance(vid, str) or not vid:
        raise TypeError(f"image_id must be a non-empty string, got {type(vid).__name__}")
    pose = item["pose"]
    if not isinstance(pose, list) or len(pose) != 16 or not all(_is_number(v) for v in pose):
        shown = f"{len(pose)} values" if isinstance(pose, list) else type(pose).__name__
        raise ValueError(f"pose must be 16 finite numbers (a 4x4 matrix), got {shown}")
    included = item["included"]
    if not isinstance(included, bool):
        raise TypeError(f"included must be true or false, got {type(included).__name__}")
    height = item.get("height", 1.5)
    if not _is_number(height):
        raise ValueError(f"height must be a finite number, got {height!r}"[:120])
    row = item["unobstructed"]
    if not isinstance(row, list) or not all(isinstance(v, bool) for v in row):
        raise TypeError("'unobstructed' must be a list of true/false, one per viewpoint")
    if len(row) != count:
        raise ValueError(f"'unobstructed' has {len(row)} entries, expected {count}")
    position = np.asarray(pose, dtype=np.float64).reshape(4, 4)[:3, 3].copy()
    return vid, Viewpoint(vid, position, float(height), included)


def connectivity_path(connectivity_dir: str | Path, scan: str) -> Path:
    return Path(connectivity_dir) / f"{scan}_connectivity.json"


def load_graph(connectivity_dir: str | Path, scan: str) -> NavGraph:
    """Load ``<connectivity_dir>/<scan>_connectivity.json``; errors name the file."""
    return _load_graph_cached(str(Path(connectivity_dir).resolve()), scan)


@lru_cache(maxsize=256)
def _load_graph_cached(connectivity_dir: str, scan: str) -> NavGraph:
    path = connectivity_path(connectivity_dir, scan)
    if not path.is_file():
        raise DataError(f"unknown scan {scan!r}: no file {path}")
    try:
        items = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise DataError(f"{path}: not valid JSON (nested too deeply)") from None
    return parse_connectivity(scan, items, str(path))


def list_scans(connectivity_dir: str | Path) -> list[str]:
    return sorted(p.name[: -len("_connectivity.json")] for p in Path(connectivity_dir).glob("*_connectivity.json"))
