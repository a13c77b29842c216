"""The adaptive panorama encoder (the paper's Algorithm 1), composing the three mechanisms.

For each of the 36 views of a panorama:

1. k-extension masks views far from every navigable view (their feature is zero, they cost nothing);
2. kept non-navigable views are looked up in the episode's LSH cache (navigable views never are);
3. the remaining views run through the backbone in one budgeted batch with per-view exit thresholds
   (navigable views never exit), and are inserted into the cache.

Every mechanism is off when its config is ``None``; with all three off the output equals the plain
backbone on all 36 views. The encoder knows nothing of agents or worlds: it sees images and view indices.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, Iterable

import numpy as np
import torch
from torch import Tensor

from .compute import Convention, ViTCost, cost_model
from .geometry import NUM_VIEWS, view_mask
from .mechanisms.early_exit import ExitConfig, exit_mask, view_thresholds
from .mechanisms.kext import KExtConfig, view_rank
from .mechanisms.lsh import MODEL_METRICS, LSHCache, LSHConfig
from .mechanisms.tome import ToMeConfig
from .device import module_device, to_cpu
from .interfaces import Backbone, EarlyExitBackbone, ProbingBackbone
from .models.vit import preprocess as default_preprocess


class ViewStatus(IntEnum):
    FULL = 0  # ran every block
    EXITED = 1  # left the backbone early
    CACHED = 2  # embedding reused from the LSH cache
    MASKED = 3  # dropped by k-extension: zero feature


@dataclass(frozen=True)
class AdaptiveConfig:
    kext: KExtConfig | None = None
    exit: ExitConfig | None = None
    lsh: LSHConfig | None = None
    #: token merging inside the backbone (ToMe; :mod:`avln.models.tome_patch`): the encoder runs a merging
    #: view of the backbone that shares its weights. Its features are not the unmerged net's, so a feature
    #: bank (per-layer states of the plain backbone) cannot replay it.
    tome: ToMeConfig | None = None
    #: run encoded views as one budgeted batch (False: one view at a time, the slow reference)
    batched: bool = True
    #: autocast dtype for the backbone, on its device (``torch.bfloat16``), or None for fp32
    autocast: torch.dtype | None = None
    #: let the cache serve navigable views too. Off in discrete VLN (the views the agent chooses between
    #: are always fresh); on in continuous VLN, where the subgoal views are the only views encoded.
    cache_navigable: bool = False

    @property
    def name(self) -> str:
        parts = [n for n, c in (("kext", self.kext), ("exit", self.exit), ("lsh", self.lsh), ("tome", self.tome))
                 if c is not None]
        return "+".join(parts) or "base"


@dataclass
class PanoramaResult:
    """What encoding one panorama produced and cost."""

    features: Tensor  # (36, D); zeros for masked views
    status: np.ndarray  # (36,) ViewStatus
    layers: np.ndarray  # (36,) blocks each view ran (0 if masked or cached)
    thresholds: np.ndarray  # (36,) exit thresholds used (1.0 = never exit)
    overhead_macs: int  # MuE checks + hashing + cache comparisons
    block_rows: list[int] = field(default_factory=list)  # rows per block (budgeted batch sizes)
    seconds: float = 0.0
    probe_views: int = 0  # views that ran patch embedding + block 1 for the ``vit1`` cache metric
    #: (36,) id of the cache entry each cached view was served from, and of the entry each encoded view was
    #: stored as (-1: none): opaque integers the caller maps to where it saw them (provenance of hits)
    hit_ids: np.ndarray = field(default_factory=lambda: np.full(NUM_VIEWS, -1, dtype=np.int64))
    entry_ids: np.ndarray = field(default_factory=lambda: np.full(NUM_VIEWS, -1, dtype=np.int64))
    #: views whose backbone input (after ``preprocess``) held a NaN / Inf, and views whose output feature
    #: did (served cache entries and bank rows included): counted, never silently fed on as if valid
    nonfinite_inputs: int = 0
    nonfinite_outputs: int = 0

    def probe_macs(self, cost: ViTCost) -> int:
        """MACs of the ``vit1`` probes under another cost model (they are in ``overhead_macs`` already)."""
        return self.probe_views * cost.first_layer_macs()

    def equivalent_macs(self, cost: ViTCost) -> int:
        """The same views and blocks priced by another cost model (``paper`` convention; the ViT-B/16 column),
        with the ``vit1`` probes but without the other overheads (they depend on the real backbone)."""
        return int(sum(cost.view_macs(int(layer), "paper") for layer in self.layers)) + self.probe_macs(cost)

    def macs(self, cost: ViTCost, convention: Convention = "paper") -> int:
        """Total MACs of this panorama under a cost model (any model: e.g. ViT-B/16 equivalents)."""
        return int(sum(cost.view_macs(int(layer), convention) for layer in self.layers)) + self.overhead_macs

    def counts(self) -> dict[str, int]:
        return {s.name.lower(): int((self.status == s).sum()) for s in ViewStatus}


def check_panorama(images) -> None:
    """What a panorama source must deliver: uint8 (36, H, W, 3); anything else is the source's error."""
    if not isinstance(images, np.ndarray) or images.dtype != np.uint8 or images.ndim != 4 \
            or images.shape[0] != NUM_VIEWS or images.shape[-1] != 3:
        from .errors import DataError

        got = f"{images.shape} {images.dtype}" if isinstance(images, np.ndarray) else type(images).__name__
        raise DataError(f"expected a panorama of uint8 images (36, H, W, 3), got {got}")


def nonfinite_rows(features) -> int:
    """Rows (views) of a (N, ...) tensor or array that hold a NaN or Inf."""
    t = torch.as_tensor(features)
    return int((~torch.isfinite(t)).reshape(len(t), -1).any(1).sum()) if t.numel() else 0


def exit_checks(layers: np.ndarray, thresholds: np.ndarray, min_layers: int, depth: int) -> int:
    """How many MuE similarity checks the budgeted batch makes: only views that may exit (threshold < 1) are
    checked, after each block from ``min_layers`` until they leave (no check after the last block)."""
    layers = np.asarray(layers, dtype=np.int64)
    may_exit = np.asarray(thresholds) < 1.0
    per_view = np.minimum(layers, depth - 1) - (min_layers - 1)
    return int(np.clip(per_view, 0, None)[may_exit].sum())


class AdaptivePanoramaEncoder:
    """Encode 36-view panoramas with the mechanisms in ``config``; keeps the episode's LSH cache.

    ``preprocess`` turns uint8 (N, H, W, 3) views into the backbone's input (default: ImageNet
    normalisation, :func:`avln.models.vit.preprocess`); a user's backbone may bring its own.

    The encoder runs where the backbone's parameters are (``backbone.to("cuda")`` first for a GPU; see
    :mod:`avln.device`): inputs and thresholds go there, and everything it returns (features, exit
    layers, cache probes) comes back on the CPU, so callers and the cache never see a device.
    """

    def __init__(self, backbone: Backbone, config: AdaptiveConfig = AdaptiveConfig(),
                 preprocess: Callable[[np.ndarray], Tensor] | None = None):
        if not isinstance(backbone, Backbone):
            raise TypeError(f"{type(backbone).__name__} is not a backbone: it needs depth, embed_dim and "
                            "forward_features(x) -> (N, D)")
        if config.tome is not None and config.tome.r > 0:
            from .models.tome_patch import with_tome

            if config.lsh is not None and config.lsh.metric in MODEL_METRICS:
                raise ValueError(f"lsh metric {config.lsh.metric!r} probes the unmerged first block; with token "
                                 "merging use an image metric (ncc, cosine, ssim)")
            backbone = with_tome(backbone, config.tome.r)  # ValueError for a backbone that is not a ViT
        self.backbone = backbone.eval()
        self.device = module_device(backbone)
        self.config = config
        self.preprocess = preprocess or default_preprocess
        self.cost = cost_model(backbone)
        self.cache = LSHCache(config.lsh) if config.lsh is not None else None
        self.can_exit = isinstance(backbone, EarlyExitBackbone)
        #: views of the current :meth:`encode` whose backbone input was not finite (see :meth:`_input`)
        self._nonfinite_inputs = 0
        if config.exit is not None and not self.can_exit:
            raise ValueError(f"{type(backbone).__name__} has no early exit (forward_early_exit); set exit=None")

    def reset_episode(self) -> None:
        """Call at the start of every episode: the LSH cache is scoped to one episode."""
        if self.cache is not None:
            self.cache.reset()

    def new_cache(self) -> LSHCache | None:
        """An empty cache for one episode (sharing this encoder's hyperplanes), for callers that run
        several episodes at once; pass it to :meth:`encode` and hand it back to :meth:`absorb_stats`."""
        if self.cache is None:
            return None
        cache = LSHCache(self.config.lsh)
        cache.hasher = self.cache.hasher
        return cache

    def absorb_stats(self, cache: LSHCache | None) -> None:
        """Add an episode cache's statistics to this encoder's (``self.cache.stats``: the run's totals)."""
        if cache is None or self.cache is None or cache is self.cache:
            return
        total, part = self.cache.stats, cache.stats
        for name in ("lookups", "hits", "inserts", "evictions", "hash_macs", "compare_macs"):
            setattr(total, name, getattr(total, name) + getattr(part, name))
        total.peak_bytes = max(total.peak_bytes, part.peak_bytes)

    def macs(self, result: PanoramaResult, convention: Convention = "paper") -> int:
        return result.macs(self.cost, convention)

    def plan(self, navigable: Iterable[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keep mask, navigable mask, thresholds) for a panorama before any pixel is touched."""
        nav = view_mask(navigable)
        cfg = self.config
        keep = np.ones(NUM_VIEWS, bool) if cfg.kext is None else cfg.kext.keep(np.flatnonzero(nav))
        thresholds = np.ones(NUM_VIEWS, np.float32)
        if cfg.exit is not None:
            ranks = cfg.kext.rank(np.flatnonzero(nav)) if cfg.kext is not None else view_rank(np.flatnonzero(nav))
            thresholds = view_thresholds(ranks, cfg.exit)
            if cfg.exit.mode == "rank":
                thresholds[nav] = 1.0  # navigable views run in full
        return keep, nav, thresholds

    @torch.inference_mode()
    def encode(self, images: np.ndarray, navigable: Iterable[int], bank: "BankEntry | None" = None,
               cache: LSHCache | None = None) -> PanoramaResult:
        """Encode one panorama: ``images`` uint8 (36, H, W, 3), ``navigable`` view indices; ``cache``: the
        episode's LSH cache when the caller keeps one per episode (default: this encoder's own).

        With ``bank`` (this panorama's precomputed per-layer features and exit similarities) the backbone
        is not run: exits are decided from the stored similarities, which gives the same result as online
        encoding (tested) at a fraction of the time. Images are still needed by the LSH cache.
        """
        t0 = time.perf_counter()
        check_panorama(images)
        if bank is not None and self.config.tome is not None and self.config.tome.r > 0:
            raise ValueError("a feature bank holds the unmerged backbone's states: token merging runs online")
        keep, nav, thresholds = self.plan(navigable)
        self._nonfinite_inputs = 0
        cache = cache if cache is not None else self.cache
        dim = self.backbone.embed_dim
        features = torch.zeros(NUM_VIEWS, dim)
        status = np.full(NUM_VIEWS, ViewStatus.MASKED, dtype=np.int64)
        layers = np.zeros(NUM_VIEWS, dtype=np.int64)
        hit_ids = np.full(NUM_VIEWS, -1, dtype=np.int64)
        entry_ids = np.full(NUM_VIEWS, -1, dtype=np.int64)
        overhead = 0
        probe_views = 0
        kept = np.flatnonzero(keep)
        model_metric = cache is not None and self.config.lsh.metric in MODEL_METRICS  # vit1
        probe_states: tuple[Tensor, Tensor] | None = None  # vit1 online: (tokens, block-1 output) of ``kept``

        # 1. cache lookups for kept, non-navigable views
        keys: dict[int, int] = {}
        probes: dict[int, Tensor] = {}
        if cache is not None:
            before = cache.stats.hash_macs + cache.stats.compare_macs
            key_list, flat = cache.keys_for(images[kept])
            model_probes = None
            if model_metric:
                model_probes, probe_states = self._model_probes(images, kept, bank)
            for j, v in enumerate(kept):
                keys[v] = key_list[j]
                probes[v] = model_probes[j] if model_probes is not None else cache.probe_for(flat[j], images.shape[1:])
            # one vectorised check per bucket for the whole panorama (nothing is inserted before step 3)
            asked = [v for v in kept if self.config.cache_navigable or not nav[v]]
            hits = cache.lookup_many([keys[v] for v in asked], [probes[v] for v in asked])
            for v, hit, hit_id in zip(asked, hits, cache.last_hit_ids):
                if hit is not None:
                    features[v] = hit.to(features.dtype)
                    status[v] = ViewStatus.CACHED
                    hit_ids[v] = -1 if hit_id is None else hit_id
            overhead += cache.stats.hash_macs + cache.stats.compare_macs - before

        # 2. one budgeted batch for everything still to encode
        todo = np.flatnonzero(keep & (status != ViewStatus.CACHED))
        block_rows: list[int] = []
        if len(todo):
            if bank is not None:
                feats, exit_layers, block_rows = bank.run(todo, thresholds[todo], self._exit_min_layers())
            else:
                start = None
                if probe_states is not None:  # block 1 already ran for the probe: reuse it
                    row = {v: j for j, v in enumerate(kept)}
                    sel = torch.tensor([row[v] for v in todo], dtype=torch.int64, device=probe_states[0].device)
                    start = (probe_states[0][sel], probe_states[1][sel])
                feats, exit_layers, block_rows = self._run(images[todo], thresholds[todo], start)
            features[todo] = feats.float()
            layers[todo] = exit_layers
            status[todo] = np.where(exit_layers < self.backbone.depth, ViewStatus.EXITED, ViewStatus.FULL)
            if self.config.exit is not None:
                overhead += exit_checks(exit_layers, thresholds[todo], self.config.exit.min_layers,
                                        self.backbone.depth) * self.cost.exit_check_macs()
            if cache is not None:
                for j, v in enumerate(todo):
                    eid = cache.insert(keys[v], probes[v], features[v])
                    entry_ids[v] = -1 if eid is None else eid
        if model_metric:
            # a probed view that was then encoded reused its block 1; the probes of cache hits were extra work
            probe_views = int(len(kept) - len(todo))
            overhead += probe_views * self.cost.first_layer_macs()
        nonfinite_outputs = nonfinite_rows(features)
        return PanoramaResult(features, status, layers, thresholds, int(overhead), block_rows,
                              time.perf_counter() - t0, probe_views, hit_ids, entry_ids,
                              self._nonfinite_inputs, nonfinite_outputs)

    @torch.inference_mode()
    def own_features(self, images: np.ndarray, views: np.ndarray, thresholds: np.ndarray,
                     bank: "BankEntry | None" = None) -> Tensor:
        """What ``views`` of this panorama would have been encoded to with the cache off (same exit
        thresholds, same autocast): free from ``bank``, else one extra backbone pass, which is not part of
        any :class:`PanoramaResult` (callers keep it out of their timing and MACs)."""
        views = np.asarray(views, dtype=np.int64)
        if not len(views):
            return torch.zeros(0, self.backbone.embed_dim)
        thr = np.asarray(thresholds, dtype=np.float32)[views]
        if bank is not None:
            return bank.run(views, thr, self._exit_min_layers())[0].float()
        return self._run(images[views], thr)[0].float()

    def served_fidelity(self, result: PanoramaResult, images: np.ndarray, bank: "BankEntry | None" = None
                        ) -> np.ndarray:
        """(36,) cosine between each cached view's served embedding and its own (:meth:`own_features`);
        NaN for views that were not cached. It says how much of what the cache serves is the view asked for."""
        out = np.full(NUM_VIEWS, np.nan)
        cached = np.flatnonzero(result.status == ViewStatus.CACHED)
        if len(cached):
            own = self.own_features(images, cached, result.thresholds, bank)
            served = result.features[torch.from_numpy(cached)].float()
            out[cached] = torch.nn.functional.cosine_similarity(served, own, dim=1).double().numpy()
        return out

    def _model_probes(self, images: np.ndarray, views: np.ndarray, bank: "BankEntry | None"
                      ) -> tuple[Tensor, tuple[Tensor, Tensor] | None]:
        """First-layer activations of ``views`` for the ``vit1`` cache metric, and (online) the states a
        miss resumes from. Probes cost a patch embedding and one block (counted with attention): views
        that miss reuse that work, so only the probes of cache hits are overhead (see :meth:`encode`)."""
        if bank is not None:
            if bank.probes is None:
                raise ValueError("this feature bank has no first-layer probes; rebuild it for lsh metric 'vit1'")
            return bank.probes[torch.from_numpy(np.asarray(views, dtype=np.int64))], None
        if not isinstance(self.backbone, ProbingBackbone):
            raise ValueError(f"{type(self.backbone).__name__} has no first_layer_states; use lsh metric 'cosine'")
        h0, h1 = self.backbone.first_layer_states(self._input(images[views]))
        return to_cpu(h1.mean(1).float()), (h0, h1)  # probes go to the (CPU) cache; the states stay for the misses

    def _exit_min_layers(self) -> int | None:
        return None if self.config.exit is None else self.config.exit.min_layers

    def _run(self, images: np.ndarray, thresholds: np.ndarray, start: tuple[Tensor, Tensor] | None = None
             ) -> tuple[Tensor, np.ndarray, list[int]]:
        """Backbone over the views to encode; batched, or one by one as the reference. ``start``: their
        (tokens, block-1 output) when a ``vit1`` probe computed them already."""
        x = self._input(images)
        ctx = (torch.autocast(self.device.type, dtype=self.config.autocast) if self.config.autocast is not None
               else nullcontext())
        thr = torch.from_numpy(np.ascontiguousarray(thresholds)).to(self.device)
        with ctx:
            if not self.config.batched:
                outs = [self._run_one(x[i : i + 1], thr[i : i + 1],
                                      None if start is None else (start[0][i : i + 1], start[1][i : i + 1]))
                        for i in range(len(x))]
                rows = [sum(1 for _, l in outs if l >= b) for b in range(1, self.backbone.depth + 1)]
                return to_cpu(torch.cat([f for f, _ in outs])), np.array([l for _, l in outs]), [r for r in rows if r]
            feats, layers, rows = self._run_batch(x, thr, start)
            return to_cpu(feats), layers, rows

    def _input(self, images: np.ndarray) -> Tensor:
        """The backbone's input for uint8 views, on the backbone's device; counts the views whose input is not
        finite (a user's ``preprocess`` dividing by a zero std, say) for :attr:`PanoramaResult.nonfinite_inputs`."""
        x = self.preprocess(images)
        if x.is_floating_point() and len(x):
            self._nonfinite_inputs += int((~torch.isfinite(x.reshape(len(x), -1))).any(1).sum())
        return x if x.device == self.device else x.to(self.device)

    def _run_batch(self, x: Tensor, thr: Tensor, start: tuple[Tensor, Tensor] | None = None
                   ) -> tuple[Tensor, np.ndarray, list[int]]:
        if self.config.exit is None and start is None:
            n = len(x)
            return self.backbone.forward_features(x), np.full(n, self.backbone.depth), [n] * self.backbone.depth
        if self.config.exit is None:  # resume from block 1 without exits
            res = self.backbone.forward_early_exit(x, torch.ones(len(x), device=x.device), 1, start)
        else:
            res = self.backbone.forward_early_exit(x, thr, self.config.exit.min_layers, start)
        return res.features, to_cpu(res.exit_layer).numpy(), res.block_rows

    def _run_one(self, x: Tensor, thr: Tensor, start: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, int]:
        feats, layers, _ = self._run_batch(x, thr, start)
        return feats, int(layers[0])


# the bank's entry type lives with the bank; re-exported for the imports that name it here
from .bank import BankEntry  # noqa: E402,F401
