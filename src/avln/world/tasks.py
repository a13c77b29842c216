"""R2R-format tasks: shortest paths of 4-7 viewpoints (5-20 m) with three instructions each."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..graph import NavGraph, parse_connectivity
from .house import House
from .instructions import instructions_for
from .navgraph import NavData, connectivity_json

MIN_VPS, MAX_VPS = 4, 7
MIN_DIST, MAX_DIST = 5.0, 20.0


def candidate_pairs(graph: NavGraph, ids: list[str]) -> list[tuple[int, int]]:
    """(start, goal) index pairs whose shortest path has 4-7 viewpoints and is 5-20 m long."""
    out = []
    for a, va in enumerate(ids):
        dist = graph.distances_from(va)
        for b, vb in enumerate(ids):
            if a == b or not (MIN_DIST <= dist.get(vb, math.inf) <= MAX_DIST):
                continue
            if MIN_VPS <= len(graph.shortest_path(va, vb)) <= MAX_VPS:
                out.append((a, b))
    return out


def spread_sample(cands: list, count: int, rng: np.random.Generator, exclude: set | None = None,
                  limits: tuple[int, ...] = (1, 2, 3, 1000)) -> list:
    """Up to ``count`` distinct candidates ``(start, goal, ...)`` in a random order, goals spread: each goal is
    used once before any is used twice (then three times, then up to the last of ``limits``). ``exclude``
    holds (start, goal) pairs already taken (by another split). Shared by the R2R, dialog and object-goal
    generators."""
    pool = [c for c in cands if not exclude or (c[0], c[1]) not in exclude]
    order = rng.permutation(len(pool))
    chosen, uses = [], {}
    for limit in limits:
        for i in order:
            c = pool[int(i)]
            if len(chosen) >= count:
                break
            if c in chosen or uses.get(c[1], 0) >= limit:
                continue
            chosen.append(c)
            uses[c[1]] = uses.get(c[1], 0) + 1
    return chosen


def sample_tasks(house: House, nav: NavData, count: int, rng: np.random.Generator, exclude: set | None = None,
                 ) -> list[dict]:
    """Up to ``count`` tasks with distinct (start, goal) pairs, goals spread over the house."""
    ids = [v.id for v in nav.viewpoints]
    graph = parse_connectivity(nav.scan, connectivity_json(nav))
    pairs = [p for p in candidate_pairs(graph, ids) if nav.viewpoints[p[1]].room >= 0]  # goals in rooms, not doorways
    chosen = spread_sample(pairs, count, rng, exclude, limits=(1, 2, 3, 100))
    tasks = []
    index = {v: i for i, v in enumerate(ids)}
    for a, b in chosen:
        path = graph.shortest_path(ids[a], ids[b])
        heading = float(rng.uniform(0, 2 * math.pi))
        instr = instructions_for(house, nav, [index[v] for v in path], heading, rng)
        tasks.append({"distance": round(graph.path_length(path), 2), "scan": nav.scan, "path": path,
                      "heading": round(heading, 3), "instructions": instr, "_pair": (a, b)})
    return tasks


def write_r2r(tasks_by_split: dict[str, list[dict]], r2r_dir: Path) -> dict[str, int]:
    """Write ``R2R_<split>.json``; path ids are unique across splits. Returns instruction counts."""
    r2r_dir.mkdir(parents=True, exist_ok=True)
    pid = 0
    counts = {}
    for split, tasks in tasks_by_split.items():
        items = []
        for t in tasks:
            items.append({"distance": t["distance"], "scan": t["scan"], "path_id": pid, "path": t["path"],
                          "heading": t["heading"], "instructions": t["instructions"]})
            pid += 1
        (r2r_dir / f"R2R_{split}.json").write_text(json.dumps(items, indent=1))
        counts[split] = sum(len(t["instructions"]) for t in items)
    return counts
