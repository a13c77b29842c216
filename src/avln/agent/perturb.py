"""Training-time feature augmentation: panoramas perturbed the way avln perturbs them at test time.

Views outside a random k-extension window are zeroed, and with some probability views take
intermediate-block features (what early exit produces). Navigable views are never perturbed, as in avln
itself, so the agent learns to act on what the adaptive encoder delivers.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..geometry import NUM_VIEWS
from ..mechanisms.kext import kext_keep, view_rank
from .train_config import AgentTrainConfig


def perturb_panorama(layers: np.ndarray, layer_ids: Sequence[int], navigable: Sequence[int], cfg: AgentTrainConfig,
                     rng: np.random.Generator) -> np.ndarray:
    """(L, 36, D) stored features -> one (36, D) panorama as avln might deliver it."""
    pano = layers[-1].copy()
    nav = np.zeros(NUM_VIEWS, bool)
    nav[list(navigable)] = True
    if len(layer_ids) > 1 and rng.random() < cfg.p_exit:
        rank = view_rank(np.flatnonzero(nav)) if nav.any() else np.full(NUM_VIEWS, NUM_VIEWS)
        # far views exit earlier: pick an earlier stored block with probability growing with rank
        for v in np.flatnonzero(~nav):
            if rng.random() < min(0.9, 0.15 * rank[v]):
                pano[v] = layers[rng.integers(0, len(layer_ids) - 1)][v]
    if rng.random() < cfg.p_kext and nav.any():
        mode = "index" if rng.random() < 0.5 else "angular"
        keep = kext_keep(np.flatnonzero(nav), int(rng.integers(0, cfg.kext_max + 1)), mode)
        pano[~keep] = 0.0
    elif rng.random() < cfg.p_random_drop:
        drop = (rng.random(NUM_VIEWS) < rng.random() * 0.6) & ~nav
        pano[drop] = 0.0
    return pano
