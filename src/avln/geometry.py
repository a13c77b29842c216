"""Panorama geometry in the Matterport3D simulator's convention.

A panorama is 36 views: 3 elevation rows (-30, 0, +30 degrees) x 12 heading steps of 30 degrees.
View index = row * 12 + heading_step, so index 0 looks 30 degrees down at heading 0 and index 12..23 is
the horizon row. Heading is measured clockwise from +y (looking down on the z-up world: +y is heading 0,
+x is heading 90 degrees). This is the convention HAMT/DUET use when they pre-extract view features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

NUM_HEADINGS = 12
NUM_ELEVATIONS = 3
NUM_VIEWS = NUM_HEADINGS * NUM_ELEVATIONS
HEADING_STEP = math.radians(30.0)
ELEVATIONS = (math.radians(-30.0), 0.0, math.radians(30.0))
HORIZON_ROW = 1

#: Camera set-up of HAMT/DUET feature extraction.
CAMERA_WIDTH = 640
CAMERA_HEIGHT = 480
CAMERA_VFOV = math.radians(60.0)


def hfov_from_vfov(vfov: float = CAMERA_VFOV, width: int = CAMERA_WIDTH, height: int = CAMERA_HEIGHT) -> float:
    """Horizontal field of view of a pinhole camera (radians): 75.2 degrees for 640x480 at VFOV 60."""
    return 2.0 * math.atan(math.tan(vfov / 2.0) * width / height)


#: The horizontal field of view MatterSim uses for its visibility test: VFOV scaled by the aspect ratio
#: (80 degrees for 640x480 at VFOV 60; a linear approximation of the pinhole value above).
CAMERA_HFOV = CAMERA_VFOV * CAMERA_WIDTH / CAMERA_HEIGHT


def view_index(row: int, heading_step: int) -> int:
    """Index of the view at elevation ``row`` (0..2) and heading step (0..11)."""
    if not (0 <= row < NUM_ELEVATIONS and 0 <= heading_step < NUM_HEADINGS):
        raise ValueError(f"row {row} / heading step {heading_step} out of range")
    return row * NUM_HEADINGS + heading_step


def view_row(ix: int) -> int:
    return ix // NUM_HEADINGS


def view_heading_step(ix: int) -> int:
    return ix % NUM_HEADINGS


def view_heading(ix: int) -> float:
    """Absolute heading of view ``ix`` in radians, in [0, 2pi)."""
    return view_heading_step(ix) * HEADING_STEP


def view_elevation(ix: int) -> float:
    return ELEVATIONS[view_row(ix)]


def view_angles() -> np.ndarray:
    """(36, 2) array of (heading, elevation) of every view."""
    return np.array([[view_heading(i), view_elevation(i)] for i in range(NUM_VIEWS)], dtype=np.float64)


def wrap_angle(angle: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def heading_elevation(src: Sequence[float], dst: Sequence[float]) -> tuple[float, float]:
    """Heading (clockwise from +y) and elevation of the vector from ``src`` to ``dst`` (x, y, z)."""
    dx, dy, dz = (float(dst[0]) - float(src[0]), float(dst[1]) - float(src[1]), float(dst[2]) - float(src[2]))
    heading = math.atan2(dx, dy) % (2.0 * math.pi)
    elevation = math.atan2(dz, math.hypot(dx, dy))
    return heading, elevation


def angle_feature(heading: float, elevation: float, repeat: int = 1) -> np.ndarray:
    """HAMT's angle feature: (sin h, cos h, sin e, cos e) repeated ``repeat`` times."""
    base = np.array([math.sin(heading), math.cos(heading), math.sin(elevation), math.cos(elevation)], np.float32)
    return np.tile(base, repeat)


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour as HAMT's candidate code sees it from one panorama."""

    viewpoint: str
    view_index: int  # the view (0..35) the neighbour is assigned to
    heading: float  # absolute heading of the neighbour from the current viewpoint
    elevation: float  # absolute elevation of the neighbour
    rel_heading: float  # relative to the assigned view's heading, in [-pi, pi)
    rel_elevation: float
    distance: float  # 3D distance between camera positions (metres)


def navigable_candidates(
    position: Sequence[float],
    neighbours: Iterable[tuple[str, Sequence[float]]],
    hfov: float = CAMERA_HFOV,
) -> list[Candidate]:
    """Assign each navigable neighbour to one of the 36 views, as the simulator and HAMT do.

    For every view (in index order) the simulator lists the neighbours whose heading lies within half the
    horizontal field of view of the view's heading (elevation is not checked). HAMT then keeps, per
    neighbour, the view minimising sqrt(rel_heading^2 + rel_elevation^2); a strict comparison means ties go
    to the lower view index. Candidates are returned sorted by view index, then viewpoint id.
    """
    half = hfov / 2.0
    best: dict[str, Candidate] = {}
    targets = []
    for vp, pos in neighbours:
        h, e = heading_elevation(position, pos)
        dist = math.dist([float(v) for v in position[:3]], [float(v) for v in pos[:3]])
        targets.append((vp, h, e, dist))
    for ix in range(NUM_VIEWS):
        vh, ve = view_heading(ix), view_elevation(ix)
        for vp, h, e, dist in targets:
            rel_h = wrap_angle(h - vh)
            if abs(rel_h) > half:
                continue
            rel_e = e - ve
            score = math.hypot(rel_h, rel_e)
            prev = best.get(vp)
            if prev is None or score < math.hypot(prev.rel_heading, prev.rel_elevation):
                best[vp] = Candidate(vp, ix, h, e, rel_h, rel_e, dist)
    return sorted(best.values(), key=lambda c: (c.view_index, c.viewpoint))


def navigable_views(candidates: Iterable[Candidate]) -> list[int]:
    """Distinct view indices that hold at least one candidate, sorted."""
    return sorted({c.view_index for c in candidates})


def view_index_for_heading(heading: float, row: int = HORIZON_ROW) -> int:
    """View whose heading is nearest to ``heading`` (radians) in the given row."""
    step = int(round((heading % (2.0 * math.pi)) / HEADING_STEP)) % NUM_HEADINGS
    return view_index(row, step)


def view_mask(views: Iterable[int]) -> np.ndarray:
    """Boolean (36,) mask with the given views set."""
    mask = np.zeros(NUM_VIEWS, dtype=bool)
    for v in views:
        if not 0 <= int(v) < NUM_VIEWS:
            raise ValueError(f"view index {v} outside 0..{NUM_VIEWS - 1}")
        mask[int(v)] = True
    return mask
