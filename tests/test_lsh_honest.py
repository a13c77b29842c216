"""The honest LSH cache (``LSHConfig.preset("honest")``): a hit is a view seen before.

On real renders of two small houses (skipped where this machine cannot render): the same view re-rendered
after a revisit, shifted by a pixel or two, or made a little brighter is served; other views of the same
room and views of another house are refused (the paper's raw-RGB cosine serves most of them). Also: the
fidelity the encoder reports for a hand-made cache whose served embedding is known, the designs' config
surface and MAC accounting, and the byte budget and eviction over a 30-step episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.evaluation import MethodParams, method_config
from avln.graph import DataError
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import DEFAULT_PRESET, PRESETS, LSHCache, LSHConfig, flip_masks, thumbnails
from avln.models.vit import vit_tiny
from tiny_setup import need_rendering

SIZE = 112  # the embedded world's views


@pytest.fixture(scope="module")
def houses() -> dict:
    """Two small generated houses (the tiny world's size): per house the scene and two adjacent viewpoints'
    panoramas (36, 112, 112, 3), rendered once."""
    need_rendering()
    from avln.world.house import generate_house
    from avln.world.navgraph import build_navgraph
    from avln.world.render import Scene

    out = {}
    for name, seed in (("a", 11), ("b", 12)):
        house = generate_house(f"house_{name}", seed, (7.0, 6.0), (3, 4))
        scene = Scene(house)
        nav = build_navgraph(house, scene, np.random.default_rng(seed + 1))
        i, j = sorted(nav.edges)[0]  # two adjacent viewpoints
        positions = [nav.viewpoints[i].position, nav.viewpoints[j].position]
        out[name] = {"scene": scene, "positions": positions,
                     "panos": [scene.panorama(p, (SIZE, SIZE)) for p in positions]}
    yield out
    for h in out.values():
        h["scene"].close()


def honest() -> LSHCache:
    return LSHCache(LSHConfig.preset("honest"))


def fill(cache: LSHCache, images: np.ndarray) -> list[int]:
    """Insert every image with embedding = its index (one-hot), as the encoder would after encoding."""
    keys, flat = cache.keys_for(images)
    ids = []
    for i, (k, f) in enumerate(zip(keys, flat)):
        ids.append(cache.insert(k, cache.probe_for(f, images.shape[1:]), torch.eye(len(images))[i]))
    return ids


def look(cache: LSHCache, images: np.ndarray) -> list[torch.Tensor | None]:
    keys, flat = cache.keys_for(images)
    return cache.lookup_many(keys, [cache.probe_for(f, images.shape[1:]) for f in flat])


def served_index(hit: torch.Tensor | None) -> int | None:
    return None if hit is None else int(hit.argmax())


# ---------------------------------------------------------------------------------------- near duplicates
def test_a_revisited_view_rerendered_is_served_as_itself(houses):
    h = houses["a"]
    again = h["scene"].panorama(h["positions"][0], (SIZE, SIZE))  # the agent is back: rendered anew
    assert np.array_equal(again, h["panos"][0])  # rendering is deterministic
    cache = honest()
    fill(cache, h["panos"][0])
    got = [served_index(x) for x in look(cache, again)]
    assert got == list(range(36))  # every view served, each from its own entry


@pytest.mark.parametrize("shift", [1, 2])
def test_a_view_shifted_by_a_pixel_or_two_is_served_as_itself(houses, shift):
    pano = houses["a"]["panos"][0]
    shifted = np.concatenate([pano[:, :, shift:], np.repeat(pano[:, :, -1:], shift, 2)], 2)  # edge replicated
    cache = honest()
    fill(cache, pano)
    got = [served_index(x) for x in look(cache, shifted)]
    assert all(g in (None, v) for v, g in enumerate(got))  # never another view
    assert sum(g == v for v, g in enumerate(got)) >= (35 if shift == 1 else 32)


@pytest.mark.parametrize("change", ["plus 20", "times 1.15"])
def test_a_mildly_brighter_view_is_served_as_itself(houses, change):
    pano = houses["a"]["panos"][0].astype(np.float64)
    brighter = pano + 20 if change == "plus 20" else pano * 1.15
    brighter = np.clip(brighter, 0, 255).round().astype(np.uint8)
    cache = honest()
    fill(cache, houses["a"]["panos"][0])
    assert [served_index(x) for x in look(cache, brighter)] == list(range(36))


# ---------------------------------------------------------------------------------------- other views
def test_other_views_of_the_same_room_are_refused(houses):
    """Each view is looked up in a cache holding the other half of its panorama's views (alternate views:
    every neighbour of it) and every view of the adjacent viewpoint (the same room seen from 1-2 m away):
    all are refused by the honest cache, while the paper's raw-RGB cosine serves most of them (what the
    issue measured on the embedded world)."""
    here, there = houses["a"]["panos"]
    served = {}
    for name in ("honest", "paper"):
        served[name] = 0
        for parity in (0, 1):
            cache = LSHCache(LSHConfig.preset(name))
            fill(cache, np.concatenate([here[1 - parity :: 2], there]))
            served[name] += sum(x is not None for x in look(cache, here[parity::2]))
    assert served["honest"] == 0
    assert served["paper"] >= 18  # the paper's cache serves another view for at least half of them


def test_views_of_another_house_are_refused(houses):
    cache = honest()
    fill(cache, np.concatenate(houses["a"]["panos"]))
    assert all(x is None for x in look(cache, np.concatenate(houses["b"]["panos"])))
    paper = LSHCache(LSHConfig.preset("paper"))
    fill(paper, np.concatenate(houses["a"]["panos"]))
    assert sum(x is not None for x in look(paper, np.concatenate(houses["b"]["panos"]))) >= 36


# ---------------------------------------------------------------------------------------- fidelity
@pytest.fixture(scope="module")
def vit():
    torch.manual_seed(0)
    return vit_tiny(img_size=32).eval()


def test_fidelity_of_a_hand_made_cache_is_the_cosine_to_the_view_s_own_embedding(vit):
    """A cache holding, for view 5 of a panorama, a hand-made embedding ``e``: encoding the panorama serves
    ``e`` for view 5 and the reported fidelity is cos(e, the view's own embedding), computed by hand."""
    rng = np.random.default_rng(0)
    pano = rng.integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)
    enc = AdaptivePanoramaEncoder(vit, AdaptiveConfig(lsh=LSHConfig.preset("honest")))
    cache = enc.new_cache()
    e = torch.linspace(-1, 1, vit.embed_dim)
    keys, flat = cache.keys_for(pano[5:6])
    eid = cache.insert(keys[0], cache.probe_for(flat[0], pano.shape[1:]), e)
    res = enc.encode(pano, [0, 12, 24], cache=cache)
    assert np.flatnonzero(res.status == ViewStatus.CACHED).tolist() == [5] and res.hit_ids[5] == eid
    assert torch.equal(res.features[5], e)
    fid = enc.served_fidelity(res, pano)
    with torch.inference_mode():
        own = vit.forward_features(enc.preprocess(pano[5:6]))[0]
    by_hand = float(e @ own / (e.norm() * own.norm()))
    assert fid[5] == pytest.approx(by_hand, abs=1e-5) and np.isnan(np.delete(fid, 5)).all()
    assert abs(by_hand) < 0.9  # a wrong embedding shows as low fidelity


# ---------------------------------------------------------------------------------------- config surface
def test_presets_and_the_harness_default():
    assert LSHConfig() == LSHConfig.preset("paper")  # the plain config is the paper's cache, unchanged
    paper, hon = LSHConfig.preset("paper"), LSHConfig.preset("honest")
    assert (paper.key, paper.metric, paper.bits, paper.threshold, paper.probe_radius) == ("rgb", "cosine", 10, 0.85, 0)
    assert (hon.key, hon.thumbnail, hon.colour, hon.metric, hon.probe_radius, hon.threshold) == (
        "thumbnail", 16, True, "ncc", 2, 0.95) and DEFAULT_PRESET == "honest"
    assert LSHConfig.preset("honest", threshold=0.5, metric=None).threshold == 0.5  # None: the design's own
    assert method_config("kext+lsh", MethodParams()).lsh == hon
    assert method_config("kext+lsh", MethodParams(lsh_cache="paper")).lsh == paper
    assert method_config("kext+lsh", MethodParams(lsh_cache="paper", lsh_threshold=0.9)).lsh.threshold == 0.9
    assert set(PRESETS) == {"paper", "honest"}
    with pytest.raises(DataError, match="design"):
        LSHConfig.preset("fast")
    with pytest.raises(DataError, match="key"):
        LSHConfig(key="hog")
    with pytest.raises(DataError, match="radius"):
        LSHConfig(bits=2, probe_radius=3)


def test_continuous_encoder_uses_the_honest_design_at_0_95():
    from avln.continuous.encoding import CE_LSH_THRESHOLD, make_encoder

    torch.manual_seed(0)
    backbone = vit_tiny(img_size=32).eval()
    enc = make_encoder("sgm+lsh", backbone)
    assert enc.config.lsh == LSHConfig.preset("honest", threshold=CE_LSH_THRESHOLD) and enc.config.cache_navigable
    assert make_encoder("sgm+lsh", backbone, lsh_cache="paper").config.lsh == LSHConfig(threshold=0.95)


def test_thumbnails_are_area_averages_and_multi_probe_finds_one_flipped_bit():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (2, 32, 48, 3), dtype=np.uint8)
    grey = img.astype(np.float64).mean(-1).reshape(2, 16, 2, 16, 3).mean((2, 4)).reshape(2, -1)
    np.testing.assert_allclose(thumbnails(img, 16, False).numpy(), grey, rtol=1e-6)
    colour = img.astype(np.float64).reshape(2, 16, 2, 16, 3, 3).mean((2, 4)).reshape(2, -1)
    np.testing.assert_allclose(thumbnails(img, 16, True).numpy(), colour, rtol=1e-6)
    odd = thumbnails(img, 7, False)  # 7 divides neither side: adaptive pooling, same layout
    assert odd.shape == (2, 49) and abs(float(odd.mean()) - float(img.mean())) < 3
    assert flip_masks(3, 1) == (0, 1, 2, 4) and len(flip_masks(10, 2)) == 1 + 10 + 45
    p = torch.arange(10.0) - 4.5
    for radius in (1, 2):
        cache = LSHCache(LSHConfig.preset("honest", bits=4, probe_radius=radius))
        cache.insert(0b0101, p, torch.ones(1))
        assert cache.lookup(0b0100, p) is not None  # one bit away
        assert (cache.lookup(0b0110, p) is not None) == (radius == 2)  # two bits away
        assert cache.lookup(0b1010, p) is None and cache.candidates(0b1010) == []  # four bits away
        assert cache.candidates(0b0111) == [0]
        cache.insert(0b0100, p, torch.ones(1))
        cache.insert(0b0101, p, torch.ones(1))
        assert cache.candidates(0b0101) == [0, 1, 2]  # several buckets, merged in insertion order


def test_hashing_and_verification_macs_are_counted():
    rng = np.random.default_rng(2)
    imgs = rng.integers(0, 256, (4, 112, 112, 3), dtype=np.uint8)
    cache = honest()
    keys, flat = cache.keys_for(imgs)
    s = 16 * 16 * 3  # colour thumbnail
    assert cache.stats.hash_macs == 4 * (112 * 112 * 3 + s * (1 + 10))  # pooling, centring, projections
    probes = [cache.probe_for(f, imgs.shape[1:]) for f in flat]
    assert all(p.numel() == s and abs(float(p.mean())) < 1e-3 for p in probes)  # centred
    for k, p in zip(keys, probes):
        cache.insert(k, p, torch.zeros(3))
    cache.lookup_many(keys, probes)
    compared = sum(len(cache.candidates(k)) for k in keys)
    assert compared >= 4 and cache.stats.compare_macs == compared * s * 3


# ---------------------------------------------------------------------------------------- budget
def test_byte_budget_and_eviction_over_a_30_step_episode(vit):
    """30 panoramas (a few revisited) through the encoder with a budget of 40 entries: the cache never
    exceeds it, evicts least recently used entries, and still serves revisits of recent viewpoints."""
    rng = np.random.default_rng(3)
    places = rng.integers(0, 256, (8, 36, 32, 32, 3), dtype=np.uint8)
    route = [0, 1, 2, 1, 3, 4, 5, 4, 6, 7] * 3
    entry = 16 * 16 * 3 * 4 + vit.embed_dim * 4  # float32 colour thumbnail probe + float32 embedding
    cfg = AdaptiveConfig(kext=KExtConfig(k=2), lsh=LSHConfig.preset("honest", max_bytes=40 * entry))
    enc = AdaptivePanoramaEncoder(vit, cfg)
    cache = enc.new_cache()
    hits, asked = [], sum(cfg.kext.keep([0, 18])) - 2  # kept non-navigable views: the lookups of a step
    for place in route:
        res = enc.encode(places[place], [0, 18], cache=cache)
        assert cache.nbytes <= 40 * entry and len(cache) <= 40
        hits.append(int((res.status == ViewStatus.CACHED).sum()))
    st = cache.stats
    assert st.lookups == 30 * asked and st.hits == sum(hits)
    assert st.peak_bytes == 40 * entry and st.evictions == st.inserts - len(cache) > 100
    assert hits[3] == asked  # place 1 again two steps later: still cached, every view served
    assert hits[10] == 0  # place 0 after seven new places (70 entries): evicted
    assert hits[:3] == [0, 0, 0]  # random views of other places are never served
