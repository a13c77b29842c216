"""Temporal locality: reuse embeddings of views already seen in this episode.

Consecutive viewpoints of an episode see much the same scene, so many views repeat. Each view's raw RGB
vector is hashed with SimHash (the signs of its projections on ``bits`` seeded random hyperplanes);
a lookup compares the view only with the entries of its bucket and returns the most similar one's
embedding if the similarity exceeds the threshold (0.85 standard VLN, 0.95 continuous). The cache lives
for one episode, holds at most ``max_bytes`` (least recently used entries are evicted) and counts
hits, misses and the multiply-accumulates it spent hashing and comparing.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
import torch
from torch import Tensor

from ..graph import DataError

Metric = Literal["cosine", "ssim", "vit1"]
#: metrics whose probe vectors the encoder computes (the cache cannot make them from pixels)
MODEL_METRICS = ("vit1",)


@dataclass(frozen=True)
class LSHConfig:
    bits: int = 10
    threshold: float = 0.85
    seed: int = 0
    max_bytes: int = 64 * 2**20
    #: similarity used for the check: cosine of raw RGB vectors, global SSIM of grey images, or cosine of
    #: first-layer ViT activations (``vit1``: the encoder computes those probes and pays their MACs)
    metric: Metric = "cosine"

    def __post_init__(self) -> None:
        if self.metric not in get_args(Metric):  # user input (``avln eval --lsh-metric``): refuse it up front
            raise DataError(f"unknown LSH similarity metric {self.metric!r}; choose from {', '.join(get_args(Metric))}")


@dataclass
class CacheStats:
    lookups: int = 0
    hits: int = 0
    inserts: int = 0
    evictions: int = 0
    hash_macs: int = 0
    compare_macs: int = 0
    peak_bytes: int = 0

    @property
    def misses(self) -> int:
        return self.lookups - self.hits

    @property
    def hit_rate(self) -> float:
        return self.hits / self.lookups if self.lookups else 0.0


class SimHash:
    """Random-hyperplane LSH over flat vectors; hyperplanes are seeded and made once per dimension."""

    def __init__(self, bits: int = 10, seed: int = 0):
        if not 1 <= bits <= 62:
            raise ValueError(f"bits must be in 1..62, got {bits}")
        self.bits, self.seed = bits, seed
        self._planes: dict[int, Tensor] = {}

    def planes(self, dim: int) -> Tensor:
        if dim not in self._planes:
            gen = torch.Generator().manual_seed(self.seed)
            self._planes[dim] = torch.randn(dim, self.bits, generator=gen)
        return self._planes[dim]

    def keys(self, vectors: Tensor) -> list[int]:
        """Integer bucket key of each row of ``vectors`` (N, dim)."""
        proj = vectors.float() @ self.planes(vectors.shape[1])
        weights = 2 ** torch.arange(self.bits, dtype=torch.int64)
        return ((proj > 0).long() * weights).sum(1).tolist()


@dataclass
class _Entry:
    probe: Tensor  # the vector similarity is computed on (flat; raw RGB is kept as uint8)
    embedding: Tensor
    nbytes: int


def _ssim_global(a: Tensor, b: Tensor) -> float:
    """Global (single-window) SSIM of two grey images given as flat vectors in [0, 255]."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    ma, mb = a.mean(), b.mean()
    va, vb = a.var(unbiased=False), b.var(unbiased=False)
    cov = ((a - ma) * (b - mb)).mean()
    return float(((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))


@dataclass
class LSHCache:
    config: LSHConfig = field(default_factory=LSHConfig)

    def __post_init__(self) -> None:
        self.hasher = SimHash(self.config.bits, self.config.seed)
        self.buckets: dict[int, list[int]] = {}
        self.entries: OrderedDict[int, tuple[int, _Entry]] = OrderedDict()
        self.stats = CacheStats()
        self.nbytes = 0
        self._next_id = 0
        #: opaque id of the entry the last :meth:`lookup` served (None: a miss), so a caller can tell which
        #: of its inserts (``insert`` returns the id) a hit came from; ids are never reused within a cache
        self.last_hit_id: int | None = None

    def reset(self) -> None:
        """Forget everything (call at the start of each episode); statistics are kept."""
        self.buckets.clear()
        self.entries.clear()
        self.nbytes = 0

    def __len__(self) -> int:
        return len(self.entries)

    # -- keys -------------------------------------------------------------------------------------
    def keys_for(self, images: np.ndarray) -> tuple[list[int], Tensor]:
        """Bucket keys and flat float RGB vectors of uint8 images (N, H, W, 3)."""
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"LSH cache expects uint8 images (N, H, W, 3), got {images.shape} {images.dtype}")
        flat = torch.from_numpy(np.ascontiguousarray(images)).reshape(len(images), -1).float()
        self.stats.hash_macs += flat.numel() * self.config.bits
        return self.hasher.keys(flat), flat

    def probe_for(self, flat_rgb: Tensor, image_shape: tuple[int, ...]) -> Tensor:
        if self.config.metric == "ssim":
            return flat_rgb.reshape(image_shape).mean(-1).reshape(-1)  # grey
        if self.config.metric in MODEL_METRICS:
            raise ValueError(f"LSH metric {self.config.metric!r} needs probe vectors from the model (the encoder "
                             "makes them)")
        if self.config.metric != "cosine":
            raise ValueError(f"unknown LSH similarity metric {self.config.metric!r}")
        return flat_rgb

    def similarity(self, a: Tensor, b: Tensor) -> float:
        self.stats.compare_macs += a.numel() * (5 if self.config.metric == "ssim" else 3)
        a, b = a.float(), b.float()
        if self.config.metric == "ssim":
            return _ssim_global(a, b)
        return float(torch.nn.functional.cosine_similarity(a, b, dim=0))

    # -- lookup / insert ----------------------------------------------------------------------------
    def lookup(self, key: int, probe: Tensor) -> Tensor | None:
        """Embedding of the most similar entry in ``key``'s bucket if it beats the threshold."""
        self.stats.lookups += 1
        self.last_hit_id = None
        best, best_id = -np.inf, None
        for eid in self.buckets.get(key, []):
            s = self.similarity(probe, self.entries[eid][1].probe)
            if s > best:
                best, best_id = s, eid
        if best_id is None or best <= self.config.threshold:
            return None
        self.stats.hits += 1
        self.last_hit_id = best_id
        self.entries.move_to_end(best_id)
        return self.entries[best_id][1].embedding

    def insert(self, key: int, probe: Tensor, embedding: Tensor) -> int | None:
        """Store an entry; returns its id (None if it can never fit the byte budget)."""
        probe = probe.detach().contiguous()
        if self.config.metric == "cosine" and probe.dtype != torch.uint8 and bool(((probe >= 0) & (probe <= 255) & (probe == probe.round())).all()):
            probe = probe.to(torch.uint8)  # raw RGB: 4x smaller, and exact
        embedding = embedding.detach().clone()
        nbytes = probe.numel() * probe.element_size() + embedding.numel() * embedding.element_size()
        if nbytes > self.config.max_bytes:
            return None  # would never fit
        while self.nbytes + nbytes > self.config.max_bytes:
            self._evict_oldest()
        eid = self._next_id
        self._next_id += 1
        self.entries[eid] = (key, _Entry(probe, embedding, nbytes))
        self.buckets.setdefault(key, []).append(eid)
        self.nbytes += nbytes
        self.stats.inserts += 1
        self.stats.peak_bytes = max(self.stats.peak_bytes, self.nbytes)
        return eid

    def _evict_oldest(self) -> None:
        eid, (key, entry) = self.entries.popitem(last=False)
        self.buckets[key].remove(eid)
        if not self.buckets[key]:
            del self.buckets[key]
        self.nbytes -= entry.nbytes
        self.stats.evictions += 1
