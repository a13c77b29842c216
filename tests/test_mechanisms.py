"""Thresholds, rank and the LSH cache, each against an obvious reference."""

import math

import numpy as np
import pytest
import torch

from avln.mechanisms.early_exit import ExitConfig, rank_threshold, view_thresholds
from avln.mechanisms.kext import kext_keep, view_rank
from avln.mechanisms.lsh import LSHCache, LSHConfig, SimHash


def test_rank_thresholds_follow_the_paper():
    # T = T0 * exp(-A R), rounded to 3 decimals, > 0.998 -> 1.0 (never exit); R = 0 never exits
    assert rank_threshold(0) == 1.0
    assert rank_threshold(1) == 1.0  # 0.9991 rounds to 0.999 > 0.998
    assert rank_threshold(2) == 0.998
    assert rank_threshold(4) == round(math.exp(-9e-4 * 4), 3) == 0.996
    assert rank_threshold(3, aggressiveness=0.022) == round(math.exp(-0.066), 3)
    assert rank_threshold(5, aggressiveness=0.0) == 1.0
    with pytest.raises(ValueError):
        rank_threshold(-1)


def test_view_thresholds_modes():
    rank = np.array([0, 1, 2, 3])
    assert view_thresholds(rank, ExitConfig()).tolist() == pytest.approx([1.0, 1.0, 0.998, 0.997])
    assert view_thresholds(rank, ExitConfig(mode="uniform", threshold=0.9)).tolist() == pytest.approx([0.9] * 4)
    with pytest.raises(ValueError):
        view_thresholds(rank, ExitConfig(mode="bogus"))


@pytest.mark.parametrize("mode,rows", [("index", False), ("angular", False), ("angular", True)])
def test_rank_is_the_smallest_k_that_keeps_a_view(mode, rows):
    rng = np.random.default_rng(0)
    for _ in range(20):
        nav = sorted(set(rng.integers(0, 36, rng.integers(1, 5)).tolist()))
        rank = view_rank(nav, mode, rows)
        assert (rank[nav] == 0).all()
        for k in range(0, 8):
            assert np.array_equal(kext_keep(nav, k, mode, rows), rank <= k)


def test_simhash_is_seeded_and_locality_sensitive():
    x = torch.randn(50, 300)
    a, b = SimHash(10, seed=3), SimHash(10, seed=3)
    assert a.keys(x) == b.keys(x)
    assert SimHash(10, seed=4).keys(x) != a.keys(x)
    assert all(0 <= k < 1024 for k in a.keys(x))
    near = x + 1e-4 * torch.randn_like(x)
    assert sum(k1 == k2 for k1, k2 in zip(a.keys(x), a.keys(near))) >= 45


def _img(seed, size=16):
    return np.random.default_rng(seed).integers(0, 256, (1, size, size, 3), dtype=np.uint8)


def test_cache_serves_identical_views_and_refuses_dissimilar_ones():
    cache = LSHCache(LSHConfig(bits=4, threshold=0.85))
    img = _img(0)
    keys, flat = cache.keys_for(img)
    emb = torch.arange(8.0)
    assert cache.lookup(keys[0], flat[0]) is None  # empty
    cache.insert(keys[0], flat[0], emb)
    assert torch.equal(cache.lookup(keys[0], flat[0]), emb)  # identical view is served
    # a dark, structured image is far from a random one in cosine; force it into the same bucket
    other = np.zeros_like(img)
    other[..., :8, :] = 255
    _, oflat = cache.keys_for(other)
    cos = float(torch.nn.functional.cosine_similarity(flat[0].float(), oflat[0].float(), dim=0))  # raw RGB rows are uint8
    assert cos < 0.85
    assert cache.lookup(keys[0], oflat[0]) is None
    assert cache.stats.lookups == 3 and cache.stats.hits == 1
    cache.reset()
    assert cache.lookup(keys[0], flat[0]) is None and len(cache) == 0


def test_cache_returns_best_match_above_threshold():
    cache = LSHCache(LSHConfig(bits=1, threshold=0.5))
    base = torch.ones(10)
    cache.insert(0, base * torch.linspace(0.5, 1, 10), torch.tensor([1.0]))
    cache.insert(0, base, torch.tensor([2.0]))
    assert cache.lookup(0, base * 1.01).item() == 2.0


def test_cache_stays_within_byte_budget_over_an_episode():
    budget = 5 * (16 * 16 * 3 + 8 * 4)  # room for five entries (RGB probes kept as uint8)
    cache = LSHCache(LSHConfig(bits=10, threshold=0.85, max_bytes=budget))
    for step in range(30):
        imgs = np.concatenate([_img(100 * step + v) for v in range(4)])
        keys, flat = cache.keys_for(imgs)
        for k, f in zip(keys, flat):
            if cache.lookup(k, f) is None:
                cache.insert(k, f, torch.zeros(8))
            assert cache.nbytes <= budget
    assert len(cache) == 5 and cache.stats.evictions == 120 - 5 and cache.stats.peak_bytes == budget
    assert cache.stats.hash_macs == 30 * 4 * 16 * 16 * 3 * 10


def test_cache_rejects_bad_images_and_metrics():
    with pytest.raises(ValueError, match="uint8"):
        LSHCache().keys_for(np.zeros((1, 4, 4, 3), np.float32))
    cache = LSHCache(LSHConfig(metric="ssim"))
    keys, flat = cache.keys_for(_img(1))
    probe = cache.probe_for(flat[0], (16, 16, 3))
    assert probe.numel() == 256
    assert cache.similarity(probe, probe) == pytest.approx(1.0)


def _ssim_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Global SSIM (one window over the whole image) of two RGB uint8 images, slowly, in float64: grey =
    mean of R, G, B; population (co)variances; C1 = (0.01 L)^2, C2 = (0.03 L)^2 with L = 255."""
    ga = [sum(float(c) for c in px) / 3 for row in a for px in row]
    gb = [sum(float(c) for c in px) / 3 for row in b for px in row]
    n = len(ga)
    ma, mb = sum(ga) / n, sum(gb) / n
    va = sum((x - ma) ** 2 for x in ga) / n
    vb = sum((y - mb) ** 2 for y in gb) / n
    cov = sum((x - ma) * (y - mb) for x, y in zip(ga, gb)) / n
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    return (2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2))


def test_ssim_similarity_matches_a_reference_implementation():
    cache = LSHCache(LSHConfig(metric="ssim"))
    rng = np.random.default_rng(7)
    a = _img(1)[0]
    noisy = np.clip(a.astype(int) + rng.integers(-40, 41, a.shape), 0, 255).astype(np.uint8)  # correlated
    channels = a[..., ::-1].copy()  # same pixels, R and B swapped: the grey image is the same
    brighter = np.clip(a.astype(int) + 30, 0, 255).astype(np.uint8)
    other = _img(2)[0]

    def ours(x, y):
        _, flat = cache.keys_for(np.stack([x, y]))
        return cache.similarity(cache.probe_for(flat[0], x.shape), cache.probe_for(flat[1], y.shape))

    for b in (noisy, brighter, other):
        ref = _ssim_reference(a, b)
        assert ours(a, b) == pytest.approx(ref, rel=1e-5, abs=1e-6)
        assert ours(b, a) == pytest.approx(ref, rel=1e-5, abs=1e-6)  # symmetric
    assert 0.3 < ours(a, noisy) < 0.99 and abs(ours(a, other)) < 0.2  # the pairs are really different
    assert ours(a, channels) == pytest.approx(1.0)  # SSIM of grey images
    assert _ssim_reference(a, brighter) < 1.0 and ours(a, brighter) < 0.999  # a brightness shift is not identity
