"""Spatial locality: keep only navigable views and their k neighbours (k-extension).

Besides the paper's form (``index``) and its wrap-around variant (``angular``) there is an ablation,
``random``: the navigable views plus a random set of other views of the same size as ``index`` would add,
so it costs the same views as ``index`` at the same k but ignores where they are.

A mechanism knows nothing about episodes, steps or viewpoints: its decision depends only on the navigable
views it is given (and its config). So the same navigable set always keeps the same views, whichever episode,
step or run asks, and bank replay and online encoding agree; the ``random`` draw is seeded from the config
seed and the navigable set through a stable hash (SHA-256), never Python's per-process ``hash``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable, Literal

import numpy as np

from ..geometry import NUM_ELEVATIONS, NUM_HEADINGS, NUM_VIEWS, view_mask
from ..errors import DataError
from ..registry import Registry

KextMode = Literal["index", "angular", "random"]
KEXT_MODES = Registry.of_names("k-extension mode", ("index", "angular", "random"))


@dataclass(frozen=True)
class KExtConfig:
    k: int = 4
    mode: KextMode = "index"
    #: angular form only: also keep the views directly above/below each kept column.
    neighbour_rows: bool = False
    #: random form only: seed of the extra views (with the navigable set; see :func:`kext_keep`). Read by
    #: :meth:`keep` and :meth:`rank`; a caller passing ``k, mode, neighbour_rows`` alone gets seed 0.
    seed: int = 0

    def keep(self, navigable: Iterable[int]) -> np.ndarray:
        """:func:`kext_keep` with every field of this config."""
        return kext_keep(navigable, self.k, self.mode, self.neighbour_rows, self.seed)

    def rank(self, navigable: Iterable[int]) -> np.ndarray:
        """:func:`view_rank` with every field of this config (k is not used)."""
        return view_rank(navigable, self.mode, self.neighbour_rows, self.seed)


def kext_keep(navigable: Iterable[int], k: int, mode: KextMode = "index", neighbour_rows: bool = False,
              seed: int = 0) -> np.ndarray:
    """Boolean (36,) mask of the views k-extension keeps.

    ``index``: the paper's form; for navigable view i (1-based) keep views max(1, i-k) .. min(i+k, 36),
    i.e. a window over the flat index, which crosses row boundaries and does not wrap.
    ``angular``: keep views in the same elevation row within k heading steps, wrapping around 360 degrees;
    with ``neighbour_rows`` the rows above and below of every kept column as well.
    ``random`` (ablation): the navigable views plus as many other views as ``index`` adds at this k, drawn
    as the first ones of a random order of the non-navigable views. The order is seeded by ``seed`` and
    the navigable set only (SHA-256, see :func:`random_order`), so it is deterministic, the same for every
    episode that meets this navigable set, and nested in k (the views kept at k are kept at every larger k).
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
    elif mode == "random":
        extra = int(kext_keep(idx, k, "index").sum()) - len(idx)
        keep[random_order(idx, seed)[:extra]] = True
    else:
        raise KEXT_MODES.unknown(mode)
    return keep


def random_order(navigable: Iterable[int], seed: int = 0) -> np.ndarray:
    """The ``random`` mode's order of the non-navigable views (a read-only int array): a permutation drawn by
    ``np.random.default_rng`` from the first 8 bytes of SHA-256 of ``"kext-random:<seed>:<sorted views>"``."""
    nav = tuple(int(v) for v in np.flatnonzero(view_mask(navigable)))
    return _random_order(nav, int(seed))


@lru_cache(maxsize=4096)
def _random_order(navigable: tuple[int, ...], seed: int) -> np.ndarray:
    key = f"kext-random:{seed}:{','.join(map(str, navigable))}".encode()
    state = int.from_bytes(hashlib.sha256(key).digest()[:8], "little")
    others = np.setdiff1d(np.arange(NUM_VIEWS), np.asarray(navigable, dtype=np.int64))
    order = np.random.default_rng(state).permutation(others)
    order.flags.writeable = False
    return order


def view_rank(navigable: Iterable[int], mode: KextMode = "index", neighbour_rows: bool = False,
              seed: int = 0) -> np.ndarray:
    """(36,) int array: each view's rank R, its distance to the nearest navigable view, in the same metric
    k-extension uses (so a view is kept at k iff R <= k). Navigable views have R = 0; with no navigable
    view every rank is NUM_VIEWS (nothing is near).

    In ``random`` mode the rank is the same contract with no distance behind it: the smallest k at which
    the view is among the random extra views (well defined because those sets are nested in k). Rank-
    dependent exit thresholds then exit random views by random ranks, with the rank counts of ``index``."""
    nav = tuple(int(v) for v in np.flatnonzero(view_mask(navigable)))
    return _view_rank(nav, mode, neighbour_rows, int(seed)).copy()


@lru_cache(maxsize=4096)
def _view_rank(navigable: tuple[int, ...], mode: KextMode, neighbour_rows: bool, seed: int = 0) -> np.ndarray:
    """view_rank for a sorted tuple of navigable views, computed once per set: the agent asks at every
    step, and the same few hundred sets recur."""
    rank = np.full(NUM_VIEWS, NUM_VIEWS, dtype=np.int64)
    for k in range(NUM_VIEWS, -1, -1):
        rank[kext_keep(navigable, k, mode, neighbour_rows, seed)] = k
    rank.flags.writeable = False
    return rank
