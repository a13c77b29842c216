"""Temporal locality: reuse embeddings of views already seen in this episode.

Consecutive viewpoints of an episode see much the same scene, and a revisited viewpoint sees exactly the same
views. Each view is hashed with SimHash (the signs of its projections on ``bits`` seeded random hyperplanes);
a lookup compares the view only with the entries of its bucket (and, with ``probe_radius``, of the buckets
whose keys differ in up to that many bits) and returns the most similar one's embedding if the similarity
exceeds the threshold. The cache lives for one episode, holds at most ``max_bytes`` (least recently used
entries are evicted) and counts hits, misses and the multiply-accumulates it spent hashing and comparing.

Two designs (:data:`PRESETS`, :meth:`LSHConfig.preset`):

* ``paper``: SimHash over the raw RGB vector (10 bits), verified by the cosine of raw RGB vectors (0.85 in
  standard VLN, 0.95 in continuous VLN) -- the paper's cache, kept for reproduction. Raw RGB vectors are all
  positive and dominated by brightness: nearly every pair of views of a house has cosine > 0.85 and lands in a
  few buckets, so most of its hits serve *another* view.
* ``honest`` (the harness's default, :data:`DEFAULT_PRESET`): SimHash over a mean-centred, downsampled
  colour thumbnail (``key="thumbnail"``: 16 x 16 cells x RGB; centring removes brightness, the sign of a
  projection ignores contrast), multi-probe radius 2 (a near duplicate whose key differs in one or two of
  the 10 bits is still found; a lookup compares ~8% of the episode's entries), verified by normalised
  cross-correlation (``metric="ncc"``: the cosine of the mean-centred thumbnails) above 0.95: a hit means
  "this view was seen before" (a revisit, or a near-identical view). Colour, thumbnail size, metric and
  threshold were picked from fidelity / hit-rate curves on the train houses (``benchmarks/cache_curves.py``):
  grey thumbnails confuse walls of different colours with the same light/dark layout.

``LSHConfig()`` with no arguments is the paper's mechanism (every field's default is the paper's value);
``LSHConfig.preset("honest")`` is the new design.

A bucket's check is one float64 matrix product per panorama (:meth:`LSHCache.lookup_many`); candidates
that this near-exact check cannot separate from the float32 reference loop (ties, near-ties, a best near
the threshold) are re-decided by the reference's own similarity, so the answers are the loop's exactly.
"""

from __future__ import annotations

import itertools
import math
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import Literal, Sequence, get_args

import numpy as np
import torch
from torch import Tensor

from ..errors import DataError
from ..registry import Registry

Metric = Literal["cosine", "ssim", "vit1", "ncc"]
#: what the cache hashes (and makes its own probes from): the raw RGB vector, or a downsampled thumbnail
Key = Literal["rgb", "thumbnail"]
#: metrics whose probe vectors the encoder computes (the cache cannot make them from pixels)
MODEL_METRICS = ("vit1",)
#: bound on |float32 reference similarity - vectorised similarity| (observed: <= 4e-7 on 112x112 views, the
#: vectorised cosine using the reference's own float32 norms; ~5e-5 if it used exact norms); what it cannot
#: decide with this margin goes to the reference similarity
_SLACK = 1e-4
#: rows of float64 a bucket's check materialises at once (~16 MiB)
_CHUNK_ELEMENTS = 2**21


@dataclass(frozen=True)
class LSHConfig:
    """The cache's knobs; every default is the paper's (``LSHConfig()`` is the paper's cache). Use
    :meth:`preset` for a named design (``honest``, the harness's default, or ``paper``)."""

    bits: int = 10
    threshold: float = 0.85
    seed: int = 0
    max_bytes: int = 64 * 2**20
    #: similarity used for the check: cosine of the key's vectors (raw RGB, or the thumbnail), ``ncc``
    #: (normalised cross-correlation: cosine of the mean-centred vectors), global SSIM of grey images (the
    #: full view, or the grey thumbnail), or cosine of first-layer ViT activations (``vit1``: the encoder
    #: computes those probes and pays their MACs)
    metric: Metric = "cosine"
    #: what is hashed: ``rgb`` (the raw RGB vector, the paper) or ``thumbnail`` (an area-averaged
    #: ``thumbnail`` x ``thumbnail`` image, grey or colour, mean-centred before its projections)
    key: Key = "rgb"
    thumbnail: int = 16
    colour: bool = False
    #: multi-probe: also look in the buckets whose key differs from the view's in up to this many bits
    probe_radius: int = 0

    def __post_init__(self) -> None:
        if self.metric not in get_args(Metric):  # user input (``avln eval --lsh-metric``): refuse it up front
            raise DataError(f"unknown LSH similarity metric {self.metric!r}; choose from {', '.join(get_args(Metric))}")
        if self.key not in get_args(Key):
            raise DataError(f"unknown LSH key {self.key!r}; choose from {', '.join(get_args(Key))}")
        if self.thumbnail < 1:
            raise DataError(f"LSH thumbnail size must be >= 1, got {self.thumbnail}")
        if not 0 <= self.probe_radius <= min(self.bits, 3):
            raise DataError(f"LSH probe radius must be in 0..{min(self.bits, 3)}, got {self.probe_radius}")

    @staticmethod
    def preset(name: str, **overrides) -> "LSHConfig":
        """The named design (:data:`PRESETS`) with ``overrides`` (None values: the design's own)."""
        design = PRESETS.get(name)
        known = {f.name for f in fields(LSHConfig)}
        bad = set(overrides) - known
        if bad:
            raise TypeError(f"unknown LSHConfig fields {sorted(bad)}")
        return LSHConfig(**{**design, **{k: v for k, v in overrides.items() if v is not None}})


#: the named cache designs (see the module docstring); thresholds are for standard VLN (continuous VLN
#: passes its own, :data:`avln.continuous.encoding.CE_LSH_THRESHOLD`)
PRESETS: Registry[dict] = Registry("LSH cache design", {
    "paper": dict(key="rgb", metric="cosine", bits=10, threshold=0.85, probe_radius=0),
    "honest": dict(key="thumbnail", thumbnail=16, colour=True, metric="ncc", bits=10, threshold=0.95,
                   probe_radius=2),
})
#: the design the harness (``avln eval``, continuous VLN) uses unless told otherwise
DEFAULT_PRESET = "honest"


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


@lru_cache(maxsize=None)
def flip_masks(bits: int, radius: int) -> tuple[int, ...]:
    """XOR masks of every key within Hamming distance ``radius`` of a key of ``bits`` bits (0 first)."""
    return tuple(sum(1 << b for b in combo) for r in range(radius + 1) for combo in itertools.combinations(range(bits), r))


def thumbnails(images: np.ndarray, size: int, colour: bool) -> Tensor:
    """Area-averaged ``size`` x ``size`` thumbnails of uint8 images (N, H, W, 3), flat float32 (N, size*size)
    in [0, 255], grey (the mean of R, G, B), or (N, size*size*3) in colour (cells, then channels). When
    ``size`` divides H and W, cells are exact integer sums (fast); otherwise adaptive average pooling."""
    n, h, w, _ = images.shape
    x = torch.from_numpy(np.ascontiguousarray(images))
    if h % size == 0 and w % size == 0:
        # rows of each band of cells first (contiguous rows of pixels), then the columns of each cell: two
        # short reductions in memory order, ~50x faster than one over the strided (2, 4) dimensions
        rows = x.view(n * size, h // size, w * 3).sum(1, dtype=torch.int32)
        cells = rows.view(n, size, size, w // size, 3).sum(3)  # (n, s, s, 3)
        area = (h // size) * (w // size)
        if not colour:
            return cells.sum(-1).reshape(n, -1).float() / float(3 * area)
        return cells.reshape(n, -1).float() / float(area)
    x = x.permute(0, 3, 1, 2).float()
    if not colour:
        x = x.mean(1, keepdim=True)
    return torch.nn.functional.adaptive_avg_pool2d(x, size).permute(0, 2, 3, 1).reshape(n, -1)


def centred(v: Tensor) -> Tensor:
    """Mean-centred copy of flat vector(s) (last dimension)."""
    return v - v.mean(-1, keepdim=True)


@dataclass
class _Entry:
    probe: Tensor  # the vector similarity is computed on (flat; raw RGB is kept as uint8)
    embedding: Tensor
    nbytes: int
    #: (sum of squares, the reference's float32 norm, float64 mean and population variance) of the probe,
    #: for the vectorised check
    moments: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


def _f64(t: Tensor) -> Tensor:
    """float64 of the float32 values the reference compares (exact: no second rounding)."""
    return t.double() if t.dtype in (torch.uint8, torch.float32) else t.float().double()


def _reference_norm(probe: Tensor, dim: int = 0) -> Tensor:
    """The float32 norm ``cosine_similarity`` divides by, computed the same way: its rounding (~1e-5 at
    37632 elements) is most of the reference's error, so the vectorised cosine shares it (``dim=1``: of
    each row of a stack of probes, the same per-row reduction). (Another thread count at lookup than at
    insert may round it differently; that stays well inside ``_SLACK``.)"""
    return torch.linalg.vector_norm(probe.float(), 2, dim=dim, keepdim=dim == 0)


def _moments(probe: Tensor, centred: bool) -> tuple[float, float, float, float]:
    """What the vectorised check needs of an entry, once at insert: for cosine the reference norm (and its
    square for the :func:`_unusual` guard), for SSIM (``centred``) the float64 sum of squares, mean and
    population variance."""
    if not probe.numel() or probe.dim() != 1:
        return 0.0, 0.0, 0.0, 0.0  # the check hands such probes to the reference
    if not centred:
        norm = float(_reference_norm(probe))
        return norm * norm, norm, 0.0, 0.0
    p = _f64(probe)
    mean = p.mean()
    return float(torch.dot(p, p)), 0.0, float(mean), float(((p - mean) ** 2).mean())


def _unusual(sum_sq: Tensor) -> Tensor:
    """Probes whose float32 reference may overflow or clamp norms to eps: the reference decides those."""
    return (sum_sq > 1e30) | ((sum_sq > 0) & (sum_sq < 1e-12))


def _is_uint8_valued(probe: Tensor) -> bool:
    """Every element an integer in 0..255 (what ``insert`` may store as uint8); two passes, not five."""
    if not probe.is_floating_point() or not probe.numel():
        return bool(((probe >= 0) & (probe <= 255) & (probe == probe.round())).all())
    lo, hi = torch.aminmax(probe)
    return bool(lo >= 0) and bool(hi <= 255) and torch.equal(probe.to(torch.uint8).to(probe.dtype), probe)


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
        #: ids :meth:`lookup_many` served, one per lookup (None: a miss)
        self.last_hit_ids: list[int | None] = []
        #: lookups the vectorised check handed to the reference similarity (a measure of its margin only)
        self.rechecks = 0

    def reset(self) -> None:
        """Forget everything (call at the start of each episode); statistics are kept."""
        self.buckets.clear()
        self.entries.clear()
        self.nbytes = 0

    def __len__(self) -> int:
        return len(self.entries)

    # -- keys -------------------------------------------------------------------------------------
    def keys_for(self, images: np.ndarray) -> tuple[list[int], Tensor]:
        """Bucket keys and the flat vectors the keys were made from, of uint8 images (N, H, W, 3): raw RGB
        (``key="rgb"``, kept uint8, as :meth:`insert` stores it) or the thumbnails (``key="thumbnail"``,
        float32, uncentred, in [0, 255]).

        Counted MACs per image: ``rgb``: one per element and bit (the projections); ``thumbnail``: one per
        pixel and channel (grey and area average), one per thumbnail element (centring) and one per
        thumbnail element and bit (the projections)."""
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"LSH cache expects uint8 images (N, H, W, 3), got {images.shape} {images.dtype}")
        bits = self.config.bits
        if self.config.key == "thumbnail":
            thumb = thumbnails(images, self.config.thumbnail, self.config.colour)
            self.stats.hash_macs += images.size + thumb.numel() * (1 + bits)
            return self.hasher.keys(centred(thumb)), thumb
        flat = torch.from_numpy(np.ascontiguousarray(images)).reshape(len(images), -1)  # uint8: exact, 4x smaller
        self.stats.hash_macs += flat.numel() * bits
        return self.hasher.keys(flat), flat

    def probe_for(self, flat: Tensor, image_shape: tuple[int, ...]) -> Tensor:
        """The vector the check compares, from one row of :meth:`keys_for` (``image_shape``: the view's
        (H, W, 3)): the row itself (``cosine``), its mean-centred copy (``ncc``: its cosine is the normalised
        cross-correlation), or its grey image (``ssim``; a grey thumbnail is already grey)."""
        metric = self.config.metric
        if metric in MODEL_METRICS:
            raise ValueError(f"LSH metric {metric!r} needs probe vectors from the model (the encoder makes them)")
        if metric != "cosine":  # raw RGB rows are uint8: these metrics average them
            flat = flat.float()
        if metric == "ssim":
            if self.config.key == "thumbnail":
                return flat if not self.config.colour else flat.reshape(-1, 3).mean(1)
            return flat.reshape(image_shape).mean(-1).reshape(-1)  # grey
        if metric == "ncc":
            return centred(flat)
        if metric != "cosine":
            raise ValueError(f"unknown LSH similarity metric {metric!r}")
        return flat

    def similarity(self, a: Tensor, b: Tensor) -> float:
        self.stats.compare_macs += a.numel() * self._macs_per_element()
        return self._similarity(a, b)

    def _macs_per_element(self) -> int:
        return 5 if self.config.metric == "ssim" else 3

    def candidates(self, key: int) -> list[int]:
        """Entry ids a lookup with ``key`` compares against, in insertion order: its bucket's, and with
        ``probe_radius`` those of every bucket within that Hamming distance."""
        if self.config.probe_radius == 0:
            return self.buckets.get(key, [])
        found = [self.buckets[key ^ m] for m in flip_masks(self.config.bits, self.config.probe_radius)
                 if key ^ m in self.buckets]
        if len(found) <= 1:
            return found[0] if found else []
        return sorted(itertools.chain.from_iterable(found))  # ids grow with insertion: sorted = insertion order

    def _similarity(self, a: Tensor, b: Tensor) -> float:
        """The reference similarity (float32), uncounted: what every decision is defined by (``ncc``: the
        cosine of the probes, which :meth:`probe_for` made mean-centred)."""
        a, b = a.float(), b.float()
        if self.config.metric == "ssim":
            return _ssim_global(a, b)
        return float(torch.nn.functional.cosine_similarity(a, b, dim=0))

    # -- lookup / insert ----------------------------------------------------------------------------
    def lookup(self, key: int, probe: Tensor) -> Tensor | None:
        """Embedding of the most similar entry in ``key``'s bucket if it beats the threshold (the first
        such entry in insertion order on a tie); vectorised, the same answer as :meth:`_lookup_reference`."""
        return self.lookup_many([key], [probe])[0]

    def lookup_many(self, keys: Sequence[int], probes: Sequence[Tensor]) -> list[Tensor | None]:
        """:meth:`lookup` of each (key, probe) in turn, with one matrix product per bucket (multi-probe: one
        for the whole call, over the union of the lookups' candidates, each lookup masked to its own by
        :meth:`candidate_matrix`): lookups do not change any bucket, so answers, statistics,
        ``last_hit_id(s)`` and LRU order are those of the loop."""
        if len(keys) != len(probes):
            raise ValueError(f"{len(keys)} keys but {len(probes)} probes")
        chosen: list[int | None] = [None] * len(keys)
        if self.config.probe_radius > 0:  # candidate sets overlap: one product for all
            ids, allowed = self.candidate_matrix(keys)
            counts = allowed.sum(1).tolist()
            asked = [j for j, c in enumerate(counts) if c]
            if asked:
                mask = None if bool(allowed[asked].all()) else torch.from_numpy(allowed[asked])
                for j, eid in zip(asked, self._choose(ids, [probes[j] for j in asked], mask)):
                    chosen[j] = eid
        else:  # one bucket each: one product per bucket asked for
            groups: dict[int, list[int]] = {}
            for j, key in enumerate(keys):
                groups.setdefault(key, []).append(j)
            counts = [0] * len(keys)
            for key, js in groups.items():
                ids = self.buckets.get(key, [])
                if ids:
                    for j, eid in zip(js, self._choose(ids, [probes[j] for j in js])):
                        chosen[j], counts[j] = eid, len(ids)
        out: list[Tensor | None] = []
        per_element = self._macs_per_element()
        for probe, eid, count in zip(probes, chosen, counts):
            self.stats.lookups += 1
            self.stats.compare_macs += probe.numel() * per_element * count
            self.last_hit_id = eid
            if eid is None:
                out.append(None)
                continue
            self.stats.hits += 1
            self.entries.move_to_end(eid)
            out.append(self.entries[eid][1].embedding)
        self.last_hit_ids = chosen
        return out

    def candidate_matrix(self, keys: Sequence[int]) -> tuple[list[int], np.ndarray]:
        """Every entry id any of ``keys`` compares against, in insertion order, and (len(keys), len(ids)) bool:
        which of them each key's :meth:`candidates` are (entries whose key is within ``probe_radius`` bits
        of it), from one XOR and bit count over the entries' keys instead of a walk over buckets."""
        if not self.entries or not len(keys):
            return [], np.zeros((len(keys), 0), dtype=bool)
        ids = np.fromiter(self.entries.keys(), np.int64, len(self.entries))
        entry_keys = np.fromiter((k for k, _ in self.entries.values()), np.int64, len(self.entries))
        order = np.argsort(ids)  # ids grow with insertion: ascending = insertion order
        ids, entry_keys = ids[order], entry_keys[order]
        diff = np.asarray(keys, dtype=np.int64)[:, None] ^ entry_keys[None, :]
        allowed = diff == 0 if self.config.probe_radius == 0 else np.bitwise_count(diff) <= self.config.probe_radius
        used = allowed.any(0)
        return ids[used].tolist(), allowed[:, used]

    def _choose(self, ids: list[int], queries: list[Tensor], allowed: Tensor | None = None) -> list[int | None]:
        """The entry of ``ids`` (in insertion order) the reference loop serves each query (None: a miss);
        ``allowed`` (queries, ids): which of ``ids`` are each query's candidates (default: all).

        Similarities in float64 are (nearly) exact where the reference rounds in float32; entries within
        ``_SLACK`` of a query's best, or a best within ``_SLACK`` of the threshold, are re-decided with the
        reference similarity, so ties go to the first in bucket order, as in the loop. Anything unusual
        (shapes, non-finite values, tiny or huge norms: NaN rows) goes to the reference as a whole."""
        sim = self._similarities(ids, queries)
        if allowed is None:
            finite = torch.isfinite(sim).all(1).tolist()
        else:  # what is not a query's candidate can neither be its best nor make it unusual
            finite = (torch.isfinite(sim) | ~allowed).all(1).tolist()
            sim = sim.masked_fill(~allowed, -math.inf)
        thr = self.config.threshold
        best, arg = sim.max(1)  # NaN rows: NaN best, so neither sure case below
        near = sim >= best[:, None] - 2 * _SLACK  # the only entries that may be the reference's best
        sure_miss = (best + _SLACK <= thr).tolist()
        sure_hit = ((near.sum(1) == 1) & (best - _SLACK > thr)).tolist()
        out: list[int | None] = []
        for i, (q_probe, j) in enumerate(zip(queries, arg.tolist())):
            if finite[i] and sure_miss[i]:
                out.append(None)
            elif finite[i] and sure_hit[i]:
                out.append(ids[j])
            else:
                self.rechecks += 1
                if finite[i]:
                    cands = [ids[k] for k in torch.nonzero(near[i]).flatten().tolist()]
                elif allowed is None:
                    cands = ids
                else:
                    cands = [ids[k] for k in torch.nonzero(allowed[i]).flatten().tolist()]
                out.append(self._reference_choice(cands, q_probe))
        return out

    def _similarities(self, ids: list[int], queries: list[Tensor]) -> Tensor:
        """(queries, entries) float64 similarities, one matrix product per chunk of the bucket's probes;
        NaN rows/columns where the float64 values may not stand for the reference (see :meth:`_choose`)."""
        entries = [self.entries[e][1] for e in ids]
        d = entries[0].probe.numel()
        if d == 0 or not all(t.dim() == 1 and t.numel() == d for t in [*(e.probe for e in entries), *queries]):
            return torch.full((len(queries), len(ids)), float("nan"), dtype=torch.float64)
        mom = torch.tensor([e.moments for e in entries], dtype=torch.float64)  # (n, 4)
        same = len({t.dtype for t in queries}) == 1
        stacked = torch.stack(list(queries)) if same else None
        q = _f64(stacked) if same else torch.stack([_f64(t) for t in queries])  # (m, d)
        step = max(1, _CHUNK_ELEMENTS // d)
        dots = []
        for i in range(0, len(entries), step):
            rows = [e.probe for e in entries[i : i + step]]
            if len({r.dtype for r in rows}) > 1:
                rows = [r.float() for r in rows]
            dots.append(q @ _f64(torch.stack(rows)).T)
        dot = torch.cat(dots, 1)  # (m, n)
        if self.config.metric == "ssim":
            c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
            mq = q.mean(1, keepdim=True)
            vq = ((q - mq) ** 2).mean(1, keepdim=True)
            me, ve = mom[:, 2], mom[:, 3]
            cov = dot / d - mq * me
            sim = ((2 * mq * me + c1) * (2 * cov + c2)) / ((mq**2 + me**2 + c1) * (vq + ve + c2))
            qsq = (d * (vq + mq**2))[:, 0]
        else:
            eps = 1e-8  # torch's cosine_similarity clamps norms to eps; tiny norms go to the reference anyway
            qn = (_reference_norm(stacked, dim=1) if same else torch.cat([_reference_norm(t) for t in queries])).double()
            sim = dot / (qn.clamp_min(eps)[:, None] * mom[:, 1].clamp_min(eps))
            qsq = qn**2
        sim[_unusual(qsq)] = float("nan")
        sim[:, _unusual(mom[:, 0])] = float("nan")
        return sim

    def _reference_choice(self, ids: list[int], probe: Tensor) -> int | None:
        """The reference loop's decision over ``ids`` (in order), uncounted."""
        best, best_id = -np.inf, None
        for eid in ids:
            s = self._similarity(probe, self.entries[eid][1].probe)
            if s > best:
                best, best_id = s, eid
        return None if best_id is None or best <= self.config.threshold else best_id

    def _lookup_reference(self, key: int, probe: Tensor) -> Tensor | None:
        """The original one-entry-at-a-time loop: the slow reference :meth:`lookup` is tested against."""
        self.stats.lookups += 1
        self.last_hit_id = None
        best, best_id = -np.inf, None
        for eid in self.candidates(key):
            s = self.similarity(probe, self.entries[eid][1].probe)
            if s > best:
                best, best_id = s, eid
        if best_id is None or best <= self.config.threshold:
            return None
        self.stats.hits += 1
        self.last_hit_id = best_id
        self.entries.move_to_end(best_id)
        return self.entries[best_id][1].embedding

    def _lookup_many_reference(self, keys: Sequence[int], probes: Sequence[Tensor]) -> list[Tensor | None]:
        """:meth:`lookup_many` as the reference loop (tests swap it in for :meth:`lookup_many`)."""
        out, ids = [], []
        for key, probe in zip(keys, probes):
            out.append(self._lookup_reference(key, probe))
            ids.append(self.last_hit_id)
        self.last_hit_ids = ids
        return out

    def insert(self, key: int, probe: Tensor, embedding: Tensor) -> int | None:
        """Store an entry; returns its id (None if it can never fit the byte budget)."""
        probe = probe.detach().contiguous()
        if probe.untyped_storage().nbytes() > probe.numel() * probe.element_size():
            probe = probe.clone()  # a row of a panorama's vectors: keep only its own bytes
        if self.config.metric == "cosine" and probe.dtype != torch.uint8 and _is_uint8_valued(probe):
            probe = probe.to(torch.uint8)  # raw RGB: 4x smaller, and exact
        embedding = embedding.detach().clone()
        nbytes = probe.numel() * probe.element_size() + embedding.numel() * embedding.element_size()
        if nbytes > self.config.max_bytes:
            return None  # would never fit
        while self.nbytes + nbytes > self.config.max_bytes:
            self._evict_oldest()
        eid = self._next_id
        self._next_id += 1
        self.entries[eid] = (key, _Entry(probe, embedding, nbytes, _moments(probe, self.config.metric == "ssim")))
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
