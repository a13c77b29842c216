"""Intra-model adaptivity: per-view exit thresholds for the MuE criterion.

A view far from every navigable view matters less to the agent, so it may leave the ViT earlier:
its threshold falls with its rank R (distance to the nearest navigable view) as T = T0 * exp(-A * R).
Thresholds are rounded to 3 decimals and anything above 0.998 becomes 1.0 (never exit), as in the paper's
ablation; navigable views (R = 0) always run in full. Plain MuE uses one threshold for every view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

NEVER_EXIT = 1.0


@dataclass(frozen=True)
class ExitConfig:
    #: ``rank``: T = T0 * exp(-A * R), navigable views never exit. ``uniform``: plain MuE, one threshold.
    mode: Literal["rank", "uniform"] = "rank"
    t0: float = 1.0
    aggressiveness: float = 9e-4  # A
    #: plain MuE threshold (``uniform`` mode only)
    threshold: float = 0.99
    decimals: int = 3
    never_above: float = 0.998
    #: earliest block after which a view may exit
    min_layers: int = 1


def rank_threshold(rank: int, t0: float = 1.0, aggressiveness: float = 9e-4, decimals: int = 3,
                   never_above: float = 0.998) -> float:
    """Threshold of a view of rank ``rank`` (0 = navigable: never exits)."""
    if rank < 0:
        raise ValueError(f"rank must be >= 0, got {rank}")
    if rank == 0:
        return NEVER_EXIT
    t = round(t0 * math.exp(-aggressiveness * rank), decimals)
    return NEVER_EXIT if t > never_above else t


def exit_mask(similarity, threshold, layer, min_layers: int, depth: int):
    """The exit rule, in one place: which views leave after block ``layer`` (1-based).

    A view exits once the cosine similarity of its hidden state after and before a block exceeds its own
    threshold, at a block ``>= min_layers`` and before the last one (the last block's output is the full
    feature anyway); a threshold of 1.0 never exits. Works on torch tensors (the online forward pass,
    one block at a time, ``layer`` an int) and on numpy arrays (the feature-bank replay: ``similarity``
    (N, depth), ``layer`` the (depth,) block numbers) alike, so both paths decide identically.
    """
    return (similarity > threshold) & (threshold < NEVER_EXIT) & exit_allowed(layer, min_layers, depth)


def exit_allowed(layer, min_layers: int, depth: int):
    """May any view leave after block ``layer``? (The online pass skips the similarity where it may not.)"""
    return (layer >= min_layers) & (layer < depth)


def view_thresholds(rank: np.ndarray, config: ExitConfig) -> np.ndarray:
    """(36,) float32 thresholds for views of the given ranks."""
    rank = np.asarray(rank)
    if config.mode == "uniform":
        return np.full(rank.shape, config.threshold, dtype=np.float32)
    if config.mode != "rank":
        raise ValueError(f"unknown exit mode {config.mode!r} (use 'rank' or 'uniform')")
    return np.array(
        [rank_threshold(int(r), config.t0, config.aggressiveness, config.decimals, config.never_above) for r in rank],
        dtype=np.float32,
    )
