"""Precomputed panorama features of every viewpoint, cached in the run directory.

Agent training reads features, not pixels (as HAMT trains on pre-extracted ViT features), so the ViT runs
once per view. Besides the full-depth feature, the bank can keep the CLS features of a few intermediate
blocks: mixing them in during agent training imitates early-exit features at test time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..models.vit import VisionTransformer, preprocess
from .data import PanoramaSource


@dataclass
class FeatureBank:
    """``bank(scan, vp) -> (36, D)`` full-depth features; ``bank.layer(scan, vp, l)`` intermediate ones."""

    layers: tuple[int, ...]  # stored blocks (1-based), the last one is full depth
    index: dict[tuple[str, str], int] = field(default_factory=dict)
    data: np.ndarray | None = None  # (N, len(layers), 36, D) float16
    source: str = ""  # fingerprint of the ViT that produced the features (see :func:`vit_fingerprint`)

    def __call__(self, scan: str, vp: str) -> np.ndarray:
        return self.data[self.index[(scan, vp)], -1].astype(np.float32)

    def all_layers(self, scan: str, vp: str) -> np.ndarray:
        """(len(layers), 36, D) float32."""
        return self.data[self.index[(scan, vp)]].astype(np.float32)

    def __contains__(self, key: tuple[str, str]) -> bool:
        return key in self.index

    def __len__(self) -> int:
        return len(self.index)

    def save(self, path: str | Path) -> None:
        with h5py.File(path, "w") as f:
            f.create_dataset("features", data=self.data)
            f.create_dataset("keys", data=np.array([f"{s}/{v}" for s, v in self.index], dtype="S"))
            f.attrs["layers"] = np.array(self.layers, dtype=np.int64)
            f.attrs["source"] = self.source

    @classmethod
    def merged(cls, parts: Sequence[tuple["FeatureBank", Callable[[str], str]]]) -> "FeatureBank":
        """One bank from several (bank, rename scan) pairs: how agent training reads extra worlds."""
        layers = {b.layers for b, _ in parts}
        if len(layers) != 1:
            raise ValueError(f"cannot merge feature banks with different stored layers {sorted(layers)}")
        index: dict[tuple[str, str], int] = {}
        chunks = []
        for bank, rename in parts:
            keys = sorted(bank.index, key=bank.index.__getitem__)
            for s, v in keys:
                if (rename(s), v) in index:
                    raise ValueError(f"two banks hold viewpoint {(rename(s), v)}")
                index[(rename(s), v)] = len(index)
            chunks.append(bank.data[[bank.index[k] for k in keys]])
        sources = {b.source for b, _ in parts}
        return cls(layers.pop(), index, np.concatenate(chunks), sources.pop() if len(sources) == 1 else "")

    @classmethod
    def load(cls, path: str | Path) -> "FeatureBank":
        with h5py.File(path, "r") as f:
            keys = [k.decode().split("/", 1) for k in f["keys"][()]]
            bank = cls(tuple(int(l) for l in f.attrs["layers"]), {(s, v): i for i, (s, v) in enumerate(keys)},
                       f["features"][()], str(f.attrs.get("source", "")))
        return bank


def vit_fingerprint(vit: VisionTransformer) -> str:
    """SHA-256 of the ViT's weights, so a cached bank is never reused with another model."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(vit.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def extract_features(vit: VisionTransformer, store: PanoramaSource, vps: Sequence[tuple[str, str]],
                     layers: Sequence[int] = (), desc: str = "features", panoramas_per_batch: int = 4) -> FeatureBank:
    """Run the ViT over all 36 views of every viewpoint; keeps ``layers`` plus the final block.

    ``panoramas_per_batch`` panoramas go through the ViT together: with 2 threads, 144 views per call run
    1.34x faster than 36 (0.117 vs 0.157 s per panorama, ViT-Tiny at 112 px: benchmarks/feature_batching.py),
    and a view's feature does not depend on its batch (a test checks it to fp16 precision; the shipped
    recipe's banks came out bit-identical to one-panorama extraction)."""
    vit.eval()
    keep = tuple(sorted({int(l) for l in layers if 1 <= l < vit.depth})) + (vit.depth,)
    data = np.zeros((len(vps), len(keep), 36, vit.embed_dim), np.float16)
    step = max(1, int(panoramas_per_batch))
    with tqdm(total=len(vps), desc=desc, unit="pano", dynamic_ncols=True) as bar:
        for start in range(0, len(vps), step):
            chunk = vps[start: start + step]
            x = preprocess(np.concatenate([np.asarray(store.panorama(scan, vp)) for scan, vp in chunk]))
            if len(keep) == 1:
                out = vit.forward_features(x)[:, None]  # (n * 36, 1, D)
            else:
                out = vit.forward_layers(x)[0][:, [l - 1 for l in keep]]  # (n * 36, layers, D)
            data[start: start + len(chunk)] = out.reshape(len(chunk), 36, len(keep), -1).permute(0, 2, 1, 3).numpy()
            bar.update(len(chunk))
    return FeatureBank(keep, {key: i for i, key in enumerate(vps)}, data, vit_fingerprint(vit))
