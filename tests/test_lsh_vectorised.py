"""The vectorised LSH lookup (one matrix product per bucket and panorama) answers exactly as the slow
reference loop: same served embeddings, same hit ids, same statistics, same LRU order and evictions; the
encoder's results are identical with either."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import avln.mechanisms.lsh as lsh
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import LSHCache, LSHConfig
from avln.models.vit import vit_tiny


def _state(cache: LSHCache) -> tuple:
    """Everything a lookup or insert may change, for comparing two caches."""
    return (cache.stats, cache.nbytes, list(cache.entries), {k: list(v) for k, v in cache.buckets.items()},
            cache.last_hit_id)


def _probe_pool(rng: np.random.Generator, metric: str, n: int, dim: int) -> list[torch.Tensor]:
    """Distinct probes, duplicates, near-duplicates (a unit of noise, a shift, a brightness change) and
    exact multiples (cosine 1 up to float32 rounding: near-ties in the reference)."""
    if metric == "vit1":  # first-layer activations: signed floats
        base = [torch.from_numpy(rng.normal(0, 1, dim)).float() for _ in range(n)]
        near = [b + 1e-3 * torch.from_numpy(rng.normal(0, 1, dim)).float() for b in base]
        return base + near + [2 * b for b in base] + base[: n // 2]
    imgs = [rng.integers(0, 256, dim) for _ in range(n)]
    near = [np.clip(x + rng.integers(-1, 2, dim), 0, 255) for x in imgs]
    shifted = [np.roll(x, 3) for x in imgs]
    bright = [np.clip(x + 20, 0, 255) for x in imgs]
    flat = [np.full(dim, 128), np.zeros(dim)]  # a grey and a black view (zero norm)
    out = [torch.from_numpy(np.asarray(x, np.float64)).float() for x in imgs + near + shifted + bright + flat]
    if metric == "ssim":  # grey probes: thirds, not integers
        out = [p / 3 for p in out]
    if metric == "ncc":  # mean-centred thumbnails (``probe_for``): signed, non-integer; flat views centre to 0
        out = [lsh.centred(p / 7) for p in out]
    return out + out[: n // 2]


def _run_sequence(metric: str, seed: int, threshold: float, max_bytes: int, steps: int = 30, radius: int = 0,
                  key: str = "rgb") -> tuple[LSHCache, LSHCache]:
    """One episode of panoramas: look every view up (vectorised vs reference), then insert the misses.
    ``radius``: multi-probe, so a lookup's candidates are the union of several buckets."""
    rng = np.random.default_rng(seed)
    dim = 48
    pool = _probe_pool(rng, metric, 6, dim)
    bits = 2 if radius == 0 else 3
    cfg = LSHConfig(bits=bits, threshold=threshold, metric=metric, max_bytes=max_bytes, probe_radius=radius, key=key)
    vec, ref = LSHCache(cfg), LSHCache(cfg)
    for step in range(steps):
        views = rng.integers(0, len(pool), rng.integers(1, 9))
        keys = [int(k) for k in rng.integers(0, 3 if radius == 0 else 8, len(views))]  # few buckets: many candidates
        probes = [pool[v].clone() for v in views]
        got = vec.lookup_many(keys, probes)
        want = ref._lookup_many_reference(keys, probes)
        for g, w in zip(got, want):
            assert (g is None) == (w is None), (metric, seed, step)
            assert g is None or torch.equal(g, w)
        assert vec.last_hit_ids == ref.last_hit_ids
        assert _state(vec) == _state(ref), (metric, seed, step)
        for k, p, g in zip(keys, probes, got):
            if g is None:
                emb = torch.from_numpy(rng.normal(0, 1, 8)).float()
                assert vec.insert(k, p, emb) == ref.insert(k, p, emb)
        assert _state(vec) == _state(ref)
        assert vec.nbytes <= max_bytes
    return vec, ref


@pytest.mark.parametrize("metric", ["cosine", "ssim", "vit1", "ncc"])
@pytest.mark.parametrize("seed", range(6))
def test_vectorised_lookup_equals_the_reference_loop(metric, seed):
    # thresholds: everything hits, the paper's, and one that only (near-)duplicates pass
    threshold = [-1.0, 0.85, 0.999][seed % 3]
    entry = 48 * (1 if metric == "cosine" else 4) + 8 * 4  # uint8 RGB probes, float32 otherwise
    vec, ref = _run_sequence(metric, seed, threshold, max_bytes=(2 if threshold < 0 else 7) * entry)
    assert vec.stats == ref.stats and vec.stats.lookups > 100
    assert vec.stats.evictions > 0  # the byte budget was hit, and evicted the same entries
    assert vec.rechecks < vec.stats.lookups  # not every lookup needed the reference similarity
    if threshold != -1.0:
        assert 0 < vec.stats.hits < vec.stats.lookups


@pytest.mark.parametrize("metric", ["ncc", "cosine", "ssim"])
@pytest.mark.parametrize("radius", [1, 2])
@pytest.mark.parametrize("seed", range(3))
def test_multi_probe_lookup_equals_the_reference_loop(metric, radius, seed):
    """The honest design's multi-probe (candidates from several buckets, in insertion order) and thumbnail
    key: the same answers, ties, statistics, LRU order and evictions as the loop."""
    threshold = [-1.0, 0.9, 0.999][seed]
    entry = 48 * (1 if metric == "cosine" else 4) + 8 * 4
    vec, ref = _run_sequence(metric, seed, threshold, max_bytes=(3 if threshold < 0 else 9) * entry,
                             radius=radius, key="thumbnail")
    assert vec.stats == ref.stats and vec.stats.lookups > 100 and vec.stats.evictions > 0
    assert vec.stats.compare_macs > 0 and vec.rechecks < vec.stats.lookups
    if threshold != -1.0:
        assert 0 < vec.stats.hits < vec.stats.lookups


def test_ties_go_to_the_first_entry_in_bucket_order_and_use_the_reference_check():
    cache = LSHCache(LSHConfig(bits=1, threshold=0.5))
    x = torch.arange(1.0, 11.0)
    for i, p in enumerate([x * 0 + 1, x, x, 2 * x]):  # x twice: an exact tie; 2x: a near-tie in float32
        cache.insert(0, p, torch.tensor([float(i)]))
    ref = LSHCache(cache.config)
    for _, e in cache.entries.values():
        ref.insert(0, e.probe, e.embedding)
    for q in (x, 2 * x, 3 * x):
        got, want = cache.lookup(0, q), ref._lookup_reference(0, q)
        assert torch.equal(got, want) and cache.last_hit_id == ref.last_hit_id
    assert cache.stats == ref.stats and list(cache.entries) == list(ref.entries)
    assert cache.rechecks == 3  # each was a (near-)tie, settled by the reference similarity


def test_a_similarity_equal_to_the_threshold_is_a_miss_as_in_the_loop():
    rng = np.random.default_rng(3)
    a, b = (torch.from_numpy(rng.integers(0, 256, 300).astype(np.float32)) for _ in range(2))
    s = LSHCache()._similarity(a, b)  # the reference's float32 value
    for thr, hit in ((s, False), (float(np.nextafter(s, -1)), True)):
        cache = LSHCache(LSHConfig(threshold=thr))
        cache.insert(0, b, torch.ones(2))
        assert (cache.lookup(0, a) is not None) == hit == (cache._lookup_reference(0, a) is not None)


@pytest.mark.parametrize("radius", [0, 1])
def test_mixed_probe_dtypes_chunks_and_unusual_probes(monkeypatch, radius):
    """Unusual probes in the candidates; with multi-probe (radius 1) one masked product for all lookups,
    where a NaN or zero probe that is not a lookup's candidate must not touch its answer."""
    monkeypatch.setattr(lsh, "_CHUNK_ELEMENTS", 100)  # two rows per chunk at dim 48: several chunks
    rng = np.random.default_rng(5)
    probes = [torch.from_numpy(rng.integers(0, 256, 48).astype(np.float32)) for _ in range(5)]
    probes += [probes[0] + 0.5, (probes[1] + 0.25).double(), torch.zeros(48), torch.full((48,), 1e-8),
               torch.full((48,), float("nan"))]  # float32, float64, zero / tiny norms, NaN
    cfg = LSHConfig(bits=1 if radius == 0 else 2, threshold=0.8, probe_radius=radius)
    key = (lambda i: 0) if radius == 0 else (lambda i: i % 4)  # radius 1 of 2 bits: key k misses k ^ 3
    vec, ref = LSHCache(cfg), LSHCache(cfg)
    for i, p in enumerate(probes):
        vec.insert(key(i), p, torch.tensor([float(i)]))
        ref.insert(key(i), p, torch.tensor([float(i)]))
    assert {e.probe.dtype for _, e in vec.entries.values()} == {torch.uint8, torch.float32, torch.float64}
    queries = [p + d for p in probes for d in (0.0, 1.0)] + [torch.zeros(48), torch.ones(1)]  # (1,) broadcasts
    keys = [key(i) for i in range(len(queries))]
    for q, k in zip(queries, keys):  # one at a time
        got, want = vec.lookup(k, q), ref._lookup_reference(k, q)
        assert (got is None) == (want is None) and (got is None or torch.equal(got, want))
        assert vec.last_hit_id == ref.last_hit_id
    assert vec.stats == ref.stats and vec.stats.hits > 0
    got, want = vec.lookup_many(keys, queries), ref._lookup_many_reference(keys, queries)  # all at once
    assert [g is None for g in got] == [w is None for w in want] and vec.last_hit_ids == ref.last_hit_ids
    assert vec.stats == ref.stats and list(vec.entries) == list(ref.entries)
    with pytest.raises(RuntimeError):  # a shape the loop cannot compare either
        ref._lookup_reference(0, torch.ones(49))
    with pytest.raises(RuntimeError):
        vec.lookup(0, torch.ones(49))


@pytest.mark.parametrize("metric", ["cosine", "ssim", "vit1", "ncc"])
def test_float64_check_is_far_inside_the_slack_of_the_float32_reference(metric):
    """What the exactness argument rests on: |reference - vectorised| << _SLACK, on full-size views (ncc:
    16x16 thumbnails)."""
    rng = np.random.default_rng(11)
    dim = {"cosine": 112 * 112 * 3, "ssim": 112 * 112, "vit1": 384, "ncc": 256}[metric]
    cache = LSHCache(LSHConfig(metric=metric))
    smooth = np.cumsum(rng.normal(0, 2, (12, dim)), 1)
    if metric == "vit1":
        rows = rng.normal(0, 3, (12, dim))
    else:
        rows = np.clip(128 + smooth, 0, 255).round()
        rows[6:] = np.clip(rows[:6] + rng.integers(-3, 4, (6, dim)), 0, 255)  # near-duplicates
        rows = rows / 3 if metric == "ssim" else rows
        rows = rows - rows.mean(1, keepdims=True) if metric == "ncc" else rows
    probes = [torch.from_numpy(r).float() for r in rows]
    for i, p in enumerate(probes):
        cache.insert(0, p, torch.zeros(1))
    sims = cache._similarities(list(cache.buckets[0]), probes)
    ref = torch.tensor([[cache._similarity(q, e.probe) for _, e in cache.entries.values()] for q in probes],
                       dtype=torch.float64)
    assert float((sims - ref).abs().max()) < lsh._SLACK / 20


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return vit_tiny(img_size=32).eval()


@pytest.mark.parametrize("metric,threshold", [("cosine", 0.85), ("cosine", 0.97), ("ssim", 0.6), ("vit1", 0.9),
                                              ("honest", 0.9), ("honest", 0.5)])
def test_encoder_results_are_identical_with_the_reference_loop(model, metric, threshold, monkeypatch):
    rng = np.random.default_rng(1)
    scenes = rng.integers(0, 256, (3, 36, 32, 32, 3), dtype=np.uint8)
    steps = []
    for t, scene in enumerate([0, 0, 1, 0, 1, 2, 2, 0, 1]):  # revisits, re-rendered and brightened views
        pano = scenes[scene].copy()
        if t % 2:
            pano[::3] = np.clip(pano[::3].astype(int) + rng.integers(-2, 3, pano[::3].shape), 0, 255)
            pano[1::3] = np.clip(pano[1::3].astype(int) + 15, 0, 255)
        steps.append((pano, [3 + t, 20, 33 - t]))

    def episode() -> tuple[list, object]:
        probe_bytes = {"cosine": 32 * 32 * 3, "ssim": 32 * 32 * 4, "vit1": model.embed_dim * 4,
                       "honest": 16 * 16 * 4}[metric]
        budget = 40 * (probe_bytes + model.embed_dim * 4)  # 40 entries: evictions within the episode
        if metric == "honest":  # thumbnail key, multi-probe, ncc
            lsh_cfg = LSHConfig.preset("honest", bits=4, threshold=threshold, max_bytes=budget)
        else:
            lsh_cfg = LSHConfig(bits=3, threshold=threshold, metric=metric, max_bytes=budget)
        cfg = AdaptiveConfig(kext=KExtConfig(k=4), lsh=lsh_cfg)
        enc = AdaptivePanoramaEncoder(model, cfg)
        enc.reset_episode()
        return [enc.encode(p, nav) for p, nav in steps], enc.cache.stats

    got, got_stats = episode()
    with monkeypatch.context() as m:
        m.setattr(LSHCache, "lookup_many", LSHCache._lookup_many_reference)
        want, want_stats = episode()
    assert got_stats == want_stats and got_stats.hits > 0 and got_stats.evictions > 0
    for g, w in zip(got, want):
        assert torch.equal(g.features, w.features)
        assert np.array_equal(g.status, w.status) and g.overhead_macs == w.overhead_macs
        for name in ("hit_ids", "entry_ids"):  # provenance, where the encoder reports it
            if hasattr(g, name):
                assert np.array_equal(getattr(g, name), getattr(w, name))


@pytest.mark.parametrize("radius", [0, 1, 2, 3])
def test_candidate_matrix_is_the_candidates_of_each_key(radius):
    """One XOR and bit count over the entries' keys gives each lookup's candidates, in insertion order, also
    after evictions."""
    rng = np.random.default_rng(radius)
    cache = LSHCache(LSHConfig(bits=6, probe_radius=radius, max_bytes=30 * (48 + 16)))
    for i in range(60):  # the budget holds 30 entries: the first half is evicted
        cache.insert(int(rng.integers(0, 64)), torch.from_numpy(rng.integers(0, 256, 48).astype(np.uint8)),
                     torch.zeros(4))
    assert cache.stats.evictions > 0
    keys = [int(k) for k in rng.integers(0, 64, 40)]
    ids, allowed = cache.candidate_matrix(keys)
    assert ids == sorted(ids) and allowed.any(0).all()
    for key, row in zip(keys, allowed):
        assert [e for e, a in zip(ids, row) if a] == list(cache.candidates(key))


@pytest.mark.parametrize("preset", ["paper", "honest"])
def test_keys_and_probes_are_those_of_float_vectors(preset):
    """Raw RGB stays uint8 from the hash to the stored probe; the keys and every probe's values are those the
    float32 vectors gave (the hash converts as before), and a stored raw-RGB probe is uint8 as before."""
    rng = np.random.default_rng(7)
    images = rng.integers(0, 256, (9, 32, 32, 3), dtype=np.uint8)
    for metric in ("cosine", "ncc", "ssim"):
        cache = LSHCache(LSHConfig.preset(preset, metric=metric))
        keys, flat = cache.keys_for(images)
        as_float = (torch.from_numpy(images).reshape(9, -1).float() if preset == "paper"
                    else lsh.thumbnails(images, 16, True))
        want_keys = cache.hasher.keys(as_float if preset == "paper" else lsh.centred(as_float))
        assert keys == want_keys
        for j in range(9):
            probe = cache.probe_for(flat[j], images.shape[1:])
            want = as_float[j]
            want = (lsh.centred(want) if metric == "ncc" else
                    want.reshape(32, 32, 3).mean(-1).reshape(-1) if metric == "ssim" and preset == "paper" else
                    want.reshape(-1, 3).mean(1) if metric == "ssim" else want)
            assert torch.equal(probe.float(), want)
            eid = cache.insert(keys[j], probe, torch.zeros(2))
            assert cache.entries[eid][1].probe.dtype == (torch.uint8 if metric == "cosine" and preset == "paper"
                                                          else torch.float32)


@pytest.mark.parametrize("shape", [(5, 112, 112), (3, 32, 48)])
def test_thumbnails_equal_the_single_reduction_over_cells(shape):
    """Cell sums taken band by band are the same integers as one reduction over the (rows, columns) of
    each cell, so the thumbnails (and the keys and probes made from them) are bit for bit as before."""
    n, h, w = shape
    images = np.random.default_rng(h).integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    cells = torch.from_numpy(images).view(n, 16, h // 16, 16, w // 16, 3).sum((2, 4), dtype=torch.int32)
    area = (h // 16) * (w // 16)
    assert torch.equal(lsh.thumbnails(images, 16, True), cells.reshape(n, -1).float() / float(area))
    assert torch.equal(lsh.thumbnails(images, 16, False), cells.sum(-1).reshape(n, -1).float() / float(3 * area))
