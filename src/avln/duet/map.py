"""The DUET-like agent's topological map, built during an episode from what the agent was shown.

Nodes are the viewpoints the agent knows of:

* **visited** nodes (the current one included): the agent stood there and its panorama was encoded; the
  node's feature is the mean of the panorama's *computed* views (an all-zero row is a view the adaptive
  encoder did not compute, k-extension's mask, and is left out, as the reference agent treats it as missing);
* **frontier** nodes: seen as a candidate of a visited node, never stood on; known only through the views
  they were seen in (the mean of those views' features, zero rows again left out) and their direction and
  distance from the node they were seen from.

Edges are the ones the agent observed (a visited node to each of its candidates, weighted by the
candidate's distance), so pairwise distances are shortest paths *within the map*, as DUET's ``GraphMap``
computes them. Positions are dead-reckoned from the candidates' absolute headings, elevations and
distances (the start node is the origin); nothing is read from the navigation graph.

Encoding is counted by the harness, not here: the episode loop encodes the panorama where the agent stands
at every decision (``encoded`` lists them, in order, for tests and accounting). The DUET-like policy
targets frontier nodes only, so every encoded panorama is a node's first, unless ``DuetConfig.revisit``
lets it return to visited nodes (R2R-Back): a revisit's panorama is averaged into the node's feature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..geometry import NUM_VIEWS, Candidate, angle_feature

#: node kinds, as the global branch embeds them
VISITED, CURRENT, FRONTIER = 0, 1, 2


def missing_rows(features: np.ndarray) -> np.ndarray:
    """(36,) True where a view's feature is all zeros: not computed (the reference agent's rule)."""
    return ~np.any(np.asarray(features) != 0, axis=-1)


def offset(heading: float, elevation: float, distance: float) -> np.ndarray:
    """Displacement (x, y, z) of a point ``distance`` away at an absolute heading (clockwise from +y) and
    elevation, the inverse of :func:`avln.geometry.heading_elevation`."""
    ce = math.cos(elevation)
    return np.array([math.sin(heading) * ce, math.cos(heading) * ce, math.sin(elevation)]) * float(distance)


@dataclass
class MapNode:
    viewpoint: str
    position: np.ndarray  # (3,) dead-reckoned, metres, start node at the origin
    first_seen: int  # decision index at which the node became known
    visit_step: int | None = None  # decision index of the first visit (None: frontier)
    feat_sum: np.ndarray | None = None  # (D,) sum of the computed views that describe the node
    feat_count: int = 0

    @property
    def visited(self) -> bool:
        return self.visit_step is not None

    def feature(self, dim: int) -> np.ndarray:
        """The node's feature, or zeros (= missing) when no computed view describes it."""
        if not self.feat_count:
            return np.zeros(dim, np.float32)
        return (self.feat_sum / self.feat_count).astype(np.float32)


@dataclass
class TopoMap:
    """One episode's map. Call :meth:`observe` at every decision with what the agent was shown."""

    start: str
    nodes: dict[str, MapNode] = field(default_factory=dict)  # insertion order = order of discovery
    edges: dict[str, dict[str, float]] = field(default_factory=dict)
    current: str = ""
    #: viewpoints whose panorama the agent was given, one per decision (first visits unless it revisits)
    encoded: list[str] = field(default_factory=list)
    dim: int = 0
    _dist: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not self.nodes:
            self.nodes[self.start] = MapNode(self.start, np.zeros(3), 0)
        self.current = self.current or self.start

    # ------------------------------------------------------------------ updates
    def observe(self, viewpoint: str, features: np.ndarray, candidates: Sequence[Candidate], step: int) -> None:
        """The agent stands at ``viewpoint`` (the start or a node it knew of) and sees ``features`` (36, D),
        zero rows for views not computed, and its ``candidates``."""
        feats = np.asarray(features, np.float32)
        if feats.ndim != 2 or feats.shape[0] != NUM_VIEWS:
            raise ValueError(f"expected ({NUM_VIEWS}, D) panorama features, got {feats.shape}")
        if viewpoint not in self.nodes:
            raise ValueError(f"the agent is at {viewpoint!r}, which its map does not know (it can only arrive at "
                             "the start or a node seen as a candidate)")
        self.dim = feats.shape[1]
        node = self.nodes[viewpoint]
        computed = ~missing_rows(feats)
        if not node.visited:  # a frontier's view features give way to its own panorama
            node.visit_step, node.feat_sum, node.feat_count = int(step), np.zeros(self.dim), 0
        if computed.any():
            node.feat_sum = node.feat_sum + feats[computed].astype(np.float64).mean(0)
            node.feat_count += 1
        for c in candidates:
            nb = self.nodes.get(c.viewpoint)
            if nb is None:
                nb = self.nodes[c.viewpoint] = MapNode(
                    c.viewpoint, node.position + offset(c.heading, c.elevation, c.distance), int(step))
            self.edges.setdefault(viewpoint, {})[c.viewpoint] = float(c.distance)
            self.edges.setdefault(c.viewpoint, {})[viewpoint] = float(c.distance)
            if not nb.visited and computed[c.view_index]:
                nb.feat_sum = (0 if nb.feat_sum is None else nb.feat_sum) + feats[c.view_index].astype(np.float64)
                nb.feat_count += 1
        self.current = viewpoint
        self.encoded.append(viewpoint)
        self._dist = None

    # ------------------------------------------------------------------ queries
    @property
    def ids(self) -> list[str]:
        return list(self.nodes)

    def visited(self) -> list[str]:
        """Visited nodes in the order of their first visit."""
        return sorted((v for v, n in self.nodes.items() if n.visited), key=lambda v: self.nodes[v].visit_step)

    def frontier(self) -> list[str]:
        return [v for v, n in self.nodes.items() if not n.visited]

    def kinds(self) -> np.ndarray:
        return np.array([CURRENT if v == self.current else VISITED if n.visited else FRONTIER
                         for v, n in self.nodes.items()], np.int64)

    def distances(self) -> np.ndarray:
        """(G, G) shortest-path distances over the observed edges, in node order (Floyd-Warshall)."""
        if self._dist is None:
            ids = self.ids
            ix = {v: i for i, v in enumerate(ids)}
            d = np.full((len(ids), len(ids)), np.inf)
            np.fill_diagonal(d, 0.0)
            for u, nbrs in self.edges.items():
                for v, w in nbrs.items():
                    d[ix[u], ix[v]] = min(d[ix[u], ix[v]], w)
            for k in range(len(ids)):
                d = np.minimum(d, d[:, k: k + 1] + d[k: k + 1, :])
            self._dist = d
        return self._dist

    def distance(self, a: str, b: str) -> float:
        ix = {v: i for i, v in enumerate(self.nodes)}
        return float(self.distances()[ix[a], ix[b]])

    def path(self, a: str, b: str) -> list[str]:
        """A shortest path from ``a`` to ``b`` over the observed edges (what DUET's map would walk)."""
        ids, d = self.ids, self.distances()
        ix = {v: i for i, v in enumerate(ids)}
        if not math.isfinite(d[ix[a], ix[b]]):
            raise ValueError(f"{b!r} is not reachable from {a!r} in the map")
        path = [a]
        while path[-1] != b:
            u = path[-1]
            path.append(min(self.edges[u], key=lambda v: (self.edges[u][v] + d[ix[v], ix[b]], ix[v])))
        return path

    def features(self) -> np.ndarray:
        """(G, D) node features (zeros = missing), in node order."""
        return np.stack([n.feature(self.dim) for n in self.nodes.values()]) if self.nodes else np.zeros((0, self.dim))

    def relative(self, heading: float, elevation: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Per node, relative to the current node and the agent's heading: the angle feature (G, 4) and
        (euclidean distance, map distance) / 10 m (G, 2)."""
        here = self.nodes[self.current].position
        ix = self.ids.index(self.current)
        angles, dists = [], []
        d = self.distances()[ix]
        for i, n in enumerate(self.nodes.values()):
            v = n.position - here
            flat = math.hypot(v[0], v[1])
            h = math.atan2(v[0], v[1]) if flat > 1e-9 else heading
            e = math.atan2(v[2], flat) if np.linalg.norm(v) > 1e-9 else elevation
            angles.append(angle_feature(h - heading, e - elevation))
            dists.append((float(np.linalg.norm(v)) / 10.0, min(float(d[i]), 100.0) / 10.0))
        return np.stack(angles).astype(np.float32), np.array(dists, np.float32)


def expert_node(topo: TopoMap, graph, goal: str | None, revisit: bool = False) -> str | None:
    """DUET's shortest-path expert over the map towards ``goal`` (:meth:`avln.tasks.Task.teacher_goal`; None
    = STOP): ``None`` at the goal, else the frontier node that minimises (map distance from here + true
    distance to the goal). When the next hop of the graph's shortest path (the reference agent's teacher,
    ``NavGraph.shortest_path``) is a frontier node it is that minimum, and it wins ties, so the global and the
    local targets agree; other ties go to the nearer node, then the earlier discovered one. With ``revisit``
    and a visited goal (R2R-Back's way back) visited nodes are targets too: the next hop when the map holds
    it, else the same minimum over every node but the current one."""
    if goal is None or topo.current == goal:
        return None
    back = revisit and goal in topo.nodes and topo.nodes[goal].visited
    targets = [v for v, n in topo.nodes.items() if v != topo.current and (back or not n.visited)]
    if not targets:
        return None
    nxt = graph.shortest_path(topo.current, goal)[1]
    if nxt in topo.nodes and (back or not topo.nodes[nxt].visited):
        return nxt
    here = topo.distances()[topo.ids.index(topo.current)]
    ix = {v: i for i, v in enumerate(topo.ids)}
    return min(targets, key=lambda v: (round(float(here[ix[v]]) + graph.distance(v, goal), 6), float(here[ix[v]]),
                                       ix[v]))
