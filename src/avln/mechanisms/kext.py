"""Spatial locality: keep only navigable views and their k neighbours (k-extension)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable, Literal

import numpy as np

from ..geometry import NUM_ELEVATIONS, NUM_HEADINGS, NUM_VIEWS, view_mask
from ..graph import DataError

KextMode = Literal["index", "angular"]


@dataclass(frozen=True)
class KExtConfig:
    k: int = 4
    mode: KextMode = "index"
    #: angular form only: also keep the views directly above/below each kept column.
    neighbour_rows: bool = False


def kext_keep(navigable: Iterable[int], k: int, mode: KextMode = "index", neighbour_rows: bool = False) -> np.ndarray:
    """Boolean (36,) mask of the views k-extension keeps.

    ``index``: the paper's form; for navigable view i (1-based) keep views max(1, i-k) .. min(i+k, 36),
    i.e. a window over the flat index, which crosses row boundaries and does not wrap.
    ``angular``: keep views in the same elevation row within k heading steps, wrapping around 360 degrees;
    with ``neighbour_rows`` the rows above and below of every kept column as well.
    Navigable views are always kept; k = 0 keeps exactly the navigable views.
    """
    if k < 0:
        raise DataError(f"k must be >= 0, got {k}")
    nav = view_mask(navigable)
    keep = nav.copy()
    idx = np.flatnonzero(nav)
    if mode == "index":
        for i in idx:
            keep[max(0, i - k) : min(i + k, NUM_VIEWS - 1) + 1] = True
    elif mode == "angular":
        for i in idx:
            row, step = divmod(int(i), NUM_HEADINGS)
            rows = range(max(0, row - 1), min(NUM_ELEVATIONS, row + 2)) if neighbour_rows else (row,)
            for r in rows:
                for d in range(-min(k, NUM_HEADINGS // 2), min(k, NUM_HEADINGS // 2) + 1):
                    keep[r * NUM_HEADINGS + (step + d) % NUM_HEADINGS] = True
    else:
        raise DataError(f"unknown k-extension mode {mode!r} (use 'index' or 'angular')")
    return keep


def view_rank(navigable: Iterable[int], mode: KextMode = "index", neighbour_rows: bool = False) -> np.ndarray:
    """(36,) int array: each view's rank R, its distance to the nearest navigable view, in the same metric
    k-extension uses (so a view is kept at k iff R <= k). Navigable views have R = 0; with no navigable
    view every rank is NUM_VIEWS (nothing is near)."""
    nav = tuple(int(v) for v in np.flatnonzero(view_mask(navigable)))
    return _view_rank(nav, mode, neighbour_rows).copy()


@lru_cache(maxsize=4096)
def _view_rank(navigable: tuple[int, ...], mode: KextMode, neighbour_rows: bool) -> np.ndarray:
    """view_rank for a sorted tuple of navigable views, computed once per set: the agent asks at every
    step, and the same few hundred sets recur."""
    rank = np.full(NUM_VIEWS, NUM_VIEWS, dtype=np.int64)
    for k in range(NUM_VIEWS, -1, -1):
        rank[kext_keep(navigable, k, mode, neighbour_rows)] = k
    rank.flags.writeable = False
    return rank
