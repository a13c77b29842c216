"""Algorithm 1: every mechanism off reproduces the plain encoder; each one does what it claims."""

import numpy as np
import pytest
import torch

from avln.compute import ViTCost
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig, kext_keep
from avln.mechanisms.lsh import LSHConfig
from avln.models.vit import preprocess, vit_tiny

NAV = [3, 20, 33]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return vit_tiny(img_size=32).eval()


@pytest.fixture(scope="module")
def pano():
    return np.random.default_rng(0).integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)


def test_all_mechanisms_off_is_the_plain_encoder(model, pano):
    res = AdaptivePanoramaEncoder(model, AdaptiveConfig()).encode(pano, NAV)
    with torch.inference_mode():
        expected = model.forward_features(preprocess(pano))
    torch.testing.assert_close(res.features, expected, atol=1e-6, rtol=0)
    assert (res.status == ViewStatus.FULL).all() and (res.layers == 12).all()
    assert res.macs(ViTCost.from_config(model.cfg)) == 36 * ViTCost.from_config(model.cfg).full_view_macs()


def test_thresholds_of_one_equal_full_compute(model, pano):
    base = AdaptivePanoramaEncoder(model, AdaptiveConfig()).encode(pano, NAV)
    never = AdaptivePanoramaEncoder(model, AdaptiveConfig(exit=ExitConfig(mode="uniform", threshold=1.0))).encode(pano, NAV)
    torch.testing.assert_close(never.features, base.features, atol=1e-6, rtol=0)
    assert (never.layers == 12).all()
    cost = ViTCost.from_config(model.cfg)
    assert never.overhead_macs == 0  # no view may exit, so no exit check is made
    assert never.macs(cost) == base.macs(cost)


def test_masked_views_are_zero_and_free(model, pano):
    enc = AdaptivePanoramaEncoder(model, AdaptiveConfig(kext=KExtConfig(k=2)))
    res = enc.encode(pano, NAV)
    keep = kext_keep(NAV, 2)
    assert (res.status[~keep] == ViewStatus.MASKED).all()
    assert torch.count_nonzero(res.features[torch.from_numpy(~keep)]) == 0
    cost = ViTCost.from_config(model.cfg)
    assert res.macs(cost) == keep.sum() * cost.full_view_macs()
    with torch.inference_mode():
        kept = model.forward_features(preprocess(pano[keep]))
    torch.testing.assert_close(res.features[torch.from_numpy(keep)], kept, atol=1e-6, rtol=0)


def test_budgeted_batch_equals_per_view_loop(model, pano):
    cfg = dict(kext=KExtConfig(k=6), exit=ExitConfig(aggressiveness=0.015))
    fast = AdaptivePanoramaEncoder(model, AdaptiveConfig(**cfg)).encode(pano, NAV)
    slow = AdaptivePanoramaEncoder(model, AdaptiveConfig(batched=False, **cfg)).encode(pano, NAV)
    assert np.array_equal(fast.layers, slow.layers)
    assert np.array_equal(fast.status, slow.status)
    torch.testing.assert_close(fast.features, slow.features, atol=1e-5, rtol=1e-5)
    assert fast.block_rows == slow.block_rows
    assert (fast.status == ViewStatus.EXITED).any()  # the test exercises exits
    assert (fast.layers[NAV] == 12).all()  # navigable views run in full


def test_plain_mue_also_exits_navigable_views(model, pano):
    res = AdaptivePanoramaEncoder(model, AdaptiveConfig(exit=ExitConfig(mode="uniform", threshold=0.9))).encode(pano, NAV)
    assert (res.layers[NAV] < 12).any()


def test_cache_reuses_repeated_views_within_an_episode(model, pano):
    enc = AdaptivePanoramaEncoder(model, AdaptiveConfig(kext=KExtConfig(k=3), lsh=LSHConfig(threshold=0.85)))
    first = enc.encode(pano, NAV)
    assert not (first.status == ViewStatus.CACHED).any()
    second = enc.encode(pano, NAV)
    cached = second.status == ViewStatus.CACHED
    keep = kext_keep(NAV, 3)
    assert np.array_equal(cached, keep & ~np.isin(np.arange(36), NAV))  # all kept, non-navigable views
    hit = torch.from_numpy(cached)
    assert torch.equal(second.features[hit], first.features[hit])  # served verbatim
    torch.testing.assert_close(second.features, first.features, atol=1e-5, rtol=1e-5)  # navigable re-encoded
    assert (second.layers[cached] == 0).all()
    enc.reset_episode()
    assert not (enc.encode(pano, NAV).status == ViewStatus.CACHED).any()


def test_bad_panorama_is_a_clear_error(model, pano):
    enc = AdaptivePanoramaEncoder(model)
    with pytest.raises(ValueError, match=r"\(36, H, W, 3\)"):
        enc.encode(pano[:35], NAV)
    with pytest.raises(ValueError, match="view index"):
        enc.encode(pano, [36])


def test_cache_may_serve_navigable_views_when_asked(model, pano):
    cfg = AdaptiveConfig(kext=KExtConfig(k=0), lsh=LSHConfig(threshold=0.85), cache_navigable=True)
    enc = AdaptivePanoramaEncoder(model, cfg)
    first = enc.encode(pano, NAV)
    second = enc.encode(pano, NAV)
    assert (first.status[NAV] == ViewStatus.FULL).all()
    assert (second.status[NAV] == ViewStatus.CACHED).all() and (second.layers == 0).all()
