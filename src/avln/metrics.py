"""Navigation metrics as HAMT / the R2R evaluation define them, on graph (geodesic) distances.

TL trajectory length; NE navigation error (distance from the final viewpoint to the goal); SR success
(NE <= 3 m); OSR oracle success (some visited viewpoint within 3 m); SPL success weighted by
shortest / max(TL, shortest); nDTW normalised dynamic time warping against the reference path,
exp(-DTW / (|reference| * 3 m)); SDTW = SR * nDTW.

Goal-region tasks (CVDN's NDH: the goal is a room, a set of viewpoints) measure every distance to the
nearest viewpoint of the region, and add GP, goal progress: the geodesic distance to the region at the start
minus at the end, in metres (negative when the agent moved away), as the NDH evaluation defines it.

Object-goal tasks (REVERIE, SOON) measure navigation against the set of viewpoints that see the target
within 3 m (REVERIE: stop at one of them; SOON: within 3 m of one) and add RGS and RGSPL
(:func:`grounding_metrics`): the stop must also name the target object.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .graph import NavGraph

SUCCESS_RADIUS = 3.0


def dtw(graph: NavGraph, query: Sequence[str], reference: Sequence[str]) -> float:
    """Dynamic time warping cost between two viewpoint sequences, geodesic distance as the local cost."""
    n, m = len(query), len(reference)
    cost = np.full((n + 1, m + 1), np.inf)
    cost[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d = graph.distance(query[i - 1], reference[j - 1])
            cost[i, j] = d + min(cost[i - 1, j], cost[i, j - 1], cost[i - 1, j - 1])
    return float(cost[n, m])


def ndtw(graph: NavGraph, query: Sequence[str], reference: Sequence[str], radius: float = SUCCESS_RADIUS) -> float:
    return math.exp(-dtw(graph, query, reference) / (len(reference) * radius))


def episode_metrics(graph: NavGraph, trajectory: Sequence[str], reference: Sequence[str],
                    goal: str | None = None, radius: float = SUCCESS_RADIUS,
                    midstop: str | None = None) -> dict[str, float]:
    """All per-episode metrics; ``goal`` defaults to the reference's last viewpoint.

    ``midstop`` (R2R-Back): a viewpoint the agent must pass within ``radius`` of before it ends near
    ``goal``, and the shortest route runs through it; without this, stopping at the start would succeed.
    Oracle success then counts only the part of the trajectory after the midstop was first reached
    (otherwise every R2R-Back trajectory, which begins at its goal, would be an oracle success).
    """
    if not trajectory:
        raise ValueError("empty trajectory")
    goal = goal or reference[-1]
    ne = graph.distance(trajectory[-1], goal)
    success = float(ne <= radius)
    oracle_part = list(trajectory)
    if midstop is None:
        shortest = graph.distance(reference[0], goal)
    else:
        reached = [i for i, v in enumerate(trajectory) if graph.distance(v, midstop) <= radius]
        success *= float(bool(reached))
        oracle_part = oracle_part[reached[0]:] if reached else []
        shortest = graph.distance(reference[0], midstop) + graph.distance(midstop, goal)
    tl = graph.path_length(trajectory)
    n = ndtw(graph, trajectory, reference, radius)
    out = success_metrics(ne, min((graph.distance(v, goal) for v in oracle_part), default=math.inf), tl, shortest,
                          radius)
    out["SR"] = success
    out["SPL"] = success * shortest / max(tl, shortest, 1e-9)
    out.update(nDTW=n, SDTW=success * n)
    return out


def region_distance(graph: NavGraph, viewpoint: str, region: Sequence[str]) -> float:
    """Geodesic distance from ``viewpoint`` to the nearest viewpoint of ``region`` (inf if none is reachable)."""
    if not region:
        raise ValueError("empty goal region")
    return min(graph.distance(viewpoint, g) for g in region)


def region_metrics(graph: NavGraph, trajectory: Sequence[str], reference: Sequence[str], region: Sequence[str],
                   radius: float = SUCCESS_RADIUS, ndtw_radius: float | None = None) -> dict[str, float]:
    """The metrics of :func:`episode_metrics` with the goal a region (distances to its nearest viewpoint),
    plus ``GP``; nDTW is against ``reference`` (CVDN: the planner path) at ``ndtw_radius`` (default
    ``radius``; REVERIE's success radius is 0, stop in the set, while its nDTW keeps 3 m)."""
    if not trajectory:
        raise ValueError("empty trajectory")
    to_goal = [region_distance(graph, v, region) for v in trajectory]
    shortest = to_goal[0]
    out = success_metrics(to_goal[-1], min(to_goal), graph.path_length(trajectory), shortest, radius)
    n = ndtw(graph, trajectory, reference, radius if ndtw_radius is None else ndtw_radius)
    out.update(nDTW=n, SDTW=out["SR"] * n, GP=float(shortest - to_goal[-1]))
    return out


def grounding_metrics(navigation: dict[str, float], target, chosen) -> dict[str, float]:
    """REVERIE's remote grounding: RGS, navigation success with the target object named at the stop (ids
    compared as strings), and RGSPL, RGS weighted by path efficiency as SPL is (SOON reports it too)."""
    rgs = float(navigation["SR"] > 0 and target is not None and chosen is not None and str(chosen) == str(target))
    efficiency = navigation["SPL"] / navigation["SR"] if navigation["SR"] > 0 else 0.0
    return {"RGS": rgs, "RGSPL": rgs * efficiency}


def success_metrics(final_distance: float, closest_distance: float, path_length: float, shortest: float,
                    radius: float = SUCCESS_RADIUS) -> dict[str, float]:
    """TL, NE, OSR, SR, SPL from distances to the goal: the definitions every harness shares (discrete
    graphs here, continuous navigation in ``avln.continuous.evaluate``), with one set of key names."""
    success = float(final_distance <= radius)
    return {
        "TL": float(path_length),
        "NE": float(final_distance),
        "OSR": float(closest_distance <= radius),
        "SR": success,
        "SPL": success * shortest / max(path_length, shortest, 1e-9),
    }


#: metrics reported as percentages in tables (as papers do)
PERCENT_METRICS = ("OSR", "SR", "SPL", "nDTW", "SDTW", "RGS", "RGSPL")


def aggregate(per_episode: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over episodes. A non-finite value (an unreachable goal: infinite NE) is left out
    of its mean and counted under ``<metric>_nonfinite``, so it is never dropped silently."""
    if not per_episode:
        return {}
    out: dict[str, float] = {}
    for k in per_episode[0]:
        values = [float(e[k]) for e in per_episode]
        finite = [v for v in values if math.isfinite(v)]
        out[k] = float(np.mean(finite)) if finite else math.nan
        if len(finite) < len(values):
            out[f"{k}_nonfinite"] = len(values) - len(finite)
    return out
