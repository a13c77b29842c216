"""Feature banks: every exit candidate of every view, precomputed once per viewpoint.

A sweep over k, A or cache thresholds re-encodes the same panoramas many times. The bank stores, per
viewpoint, the CLS feature after each block and each block's MuE similarity, so any exit decision can be
replayed without running the ViT (``encoder.BankEntry``). A bank is built lazily for one model and can be
saved to and loaded from disk.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from tqdm import tqdm

from .encoder import BankEntry
from .interfaces import EarlyExitBackbone, ProbingBackbone
from .models.vit import preprocess as default_preprocess


@torch.inference_mode()
def encode_layers(model: EarlyExitBackbone, images: np.ndarray, preprocess: Callable | None = None) -> BankEntry:
    """Bank entry of one panorama (36, H, W, 3) uint8."""
    x = (preprocess or default_preprocess)(images)
    if isinstance(model, ProbingBackbone):
        feats, sims, probes = model.forward_layers(x, with_probe=True)
        return BankEntry(feats.float().clone(), sims.float().clone(), probes.float().clone())
    feats, sims = model.forward_layers(x)
    return BankEntry(feats.float().clone(), sims.float().clone())


class FeatureBank:
    """``(scan, viewpoint) -> BankEntry``, built lazily or in bulk, saved as one torch file."""

    def __init__(self, model: EarlyExitBackbone, panorama: Callable[[str, str], np.ndarray],
                 preprocess: Callable | None = None):
        self.model = model.eval()
        self.panorama = panorama
        self.preprocess = preprocess
        self.entries: dict[tuple[str, str], BankEntry] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, scan: str, viewpoint: str) -> BankEntry:
        key = (scan, viewpoint)
        if key not in self.entries:
            self.entries[key] = encode_layers(self.model, self.panorama(scan, viewpoint), self.preprocess)
        return self.entries[key]

    def build(self, keys: Iterable[tuple[str, str]], progress: bool = True) -> "FeatureBank":
        todo = [k for k in dict.fromkeys(keys) if k not in self.entries]
        for scan, vp in tqdm(todo, desc="feature bank", disable=not progress or not todo):
            self.get(scan, vp)
        return self

    def save(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        keys = list(self.entries)
        torch.save({"keys": keys,
                    "features": torch.stack([self.entries[k].features for k in keys]) if keys else None,
                    "similarities": torch.stack([self.entries[k].similarities for k in keys]) if keys else None,
                    "probes": torch.stack([self.entries[k].probes for k in keys])
                    if keys and all(self.entries[k].probes is not None for k in keys) else None},
                   path)

    def load(self, path: str | Path) -> "FeatureBank":
        data = torch.load(path, weights_only=False)
        probes = data.get("probes")
        for i, key in enumerate(data["keys"]):
            self.entries[tuple(key)] = BankEntry(data["features"][i], data["similarities"][i],
                                                 None if probes is None else probes[i])
        return self
