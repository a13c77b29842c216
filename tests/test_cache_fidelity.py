"""Fidelity and provenance of LSH cache hits: what a hit serves is measured against the view's own embedding
(free from the bank, an untimed side pass online) and traced to where the served entry was seen. Tiny
hand-made graphs and random panoramas; no world is built."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_harness import Scripted, Wander, branch_graph, item, move_to  # noqa: E402

from avln.bank import FeatureBank, encode_layers
from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, ViewStatus
from avln.episodes import HIT_PROVENANCE, EncoderObserver, EpisodeRecord, GraphEnv, run_episodes
from avln.evaluation import episode_row, hit_fidelity, markdown_table, summarise
from avln.geometry import NUM_VIEWS
from avln.interfaces import Stop
from avln.mechanisms.early_exit import ExitConfig
from avln.mechanisms.kext import KExtConfig
from avln.mechanisms.lsh import LSHCache, LSHConfig
from avln.models.vit import ViTConfig, VisionTransformer
from avln.tasks import task_for


@pytest.fixture(scope="module")
def vit() -> VisionTransformer:
    torch.manual_seed(0)
    return VisionTransformer(ViTConfig(img_size=32, embed_dim=32, depth=3, num_heads=2)).eval()


def random_panos(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {v: rng.integers(0, 256, (NUM_VIEWS, 32, 32, 3), dtype=np.uint8) for v in "abcde"}


def test_cache_hands_out_opaque_entry_ids():
    cache = LSHCache(LSHConfig(threshold=0.5))
    rng = np.random.default_rng(1)
    keys, flat = cache.keys_for(rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8))
    ids = [cache.insert(k, f, torch.full((4,), float(i))) for i, (k, f) in enumerate(zip(keys, flat))]
    assert ids == [0, 1]
    assert torch.equal(cache.lookup(keys[1], flat[1]), torch.full((4,), 1.0)) and cache.last_hit_id == 1
    assert cache.lookup(keys[0] ^ 1, flat[0]) is None and cache.last_hit_id is None  # empty bucket: a miss
    cache.reset()
    k, f = cache.keys_for(rng.integers(0, 256, (1, 8, 8, 3), dtype=np.uint8))
    assert cache.insert(k[0], f[0], torch.zeros(4)) == 2  # never reused, even after a reset
    assert LSHCache(LSHConfig(max_bytes=8)).insert(0, f[0], torch.zeros(4)) is None  # can never fit


def test_exact_copies_have_fidelity_one_and_the_provenance_they_were_made_with(vit):
    """a -> b -> a on a line: one view of b is an exact copy of the same view of a (same direction from an
    adjacent viewpoint), and coming back to a every looked-up view is a revisit. Random views never hit
    (raw-RGB cosine of uniform noise is ~0.75 < 0.85)."""
    g = branch_graph()
    panos = random_panos()
    copied = next(v for v in range(NUM_VIEWS) if v not in g.navigable_views("b"))
    panos["b"][copied] = panos["a"][copied]
    enc = AdaptivePanoramaEncoder(vit, AdaptiveConfig(lsh=LSHConfig()))
    rec, = run_episodes([item("1", "aba")], task_for("r2r"), GraphEnv(graphs={"hand": g}),
                        Scripted([move_to("b"), move_to("a"), Stop()]),
                        EncoderObserver(enc, lambda s, v: panos[v], bank=FeatureBank.lazy(vit, lambda s, v: panos[v])))
    assert rec.trajectory == ["a", "b", "a"]
    revisits = NUM_VIEWS - len(g.navigable_views("a"))
    assert rec.hit_provenance == ["same_direction_adjacent"] + ["same_view_revisit"] * revisits
    assert np.allclose(rec.hit_fidelity, 1.0, atol=1e-5)
    assert len(rec.hit_fidelity) == enc.cache.stats.hits == 1 + revisits
    assert [row.count(ViewStatus.CACHED) for row in rec.view_status] == [0, 1, revisits]
    agg = hit_fidelity([rec])
    assert agg["share_same_view_revisit"] == pytest.approx(revisits / (1 + revisits))
    assert agg["share_same_direction_adjacent"] == pytest.approx(1 / (1 + revisits)) and agg["share_other"] == 0.0


def test_forced_hit_between_different_views_has_the_cosine_of_their_bank_features(vit):
    """Threshold -1 and one hash bit: views of a second panorama are served entries of a first, different
    one; each hit's fidelity is the cosine of the served entry's bank feature and the view's own."""
    panos = random_panos(2)
    bank_a, bank_b = encode_layers(vit, panos["a"]), encode_layers(vit, panos["b"])
    enc = AdaptivePanoramaEncoder(vit, AdaptiveConfig(lsh=LSHConfig(threshold=-1.0, bits=1)))
    nav = [0, 12]
    first = enc.encode(panos["a"], nav, bank=bank_a)
    where = {int(first.entry_ids[v]): v for v in range(NUM_VIEWS)}
    assert sorted(where) == list(range(NUM_VIEWS))  # every view of a was encoded and stored
    second = enc.encode(panos["b"], nav, bank=bank_b)
    hits = np.flatnonzero(second.status == ViewStatus.CACHED)
    assert len(hits) == NUM_VIEWS - len(nav)
    fid = enc.served_fidelity(second, panos["b"], bank_b)
    assert np.isnan(np.delete(fid, hits)).all()
    for v in hits:
        src = where[int(second.hit_ids[v])]
        served, own = bank_a.features[src, -1], bank_b.features[v, -1]
        torch.testing.assert_close(second.features[v], served)
        by_hand = float(served @ own / (served.norm() * own.norm()))
        assert fid[v] == pytest.approx(by_hand, abs=1e-6)
    assert fid[hits].max() < 0.999  # different views: the cache served something else


def exiting_config() -> AdaptiveConfig:
    return AdaptiveConfig(kext=KExtConfig(3), exit=ExitConfig(mode="rank", aggressiveness=0.3),
                          lsh=LSHConfig(threshold=0.7, bits=2))


def test_bank_replay_fidelity_equals_the_online_side_pass(vit):
    """The same episodes, replayed from the bank and run online: the same hits, the same provenance and the
    same fidelity (exits happen, so the own embedding is the exited one, not the full-depth one)."""
    g = branch_graph()
    env = GraphEnv(graphs={"hand": g})
    panos = random_panos(3)
    panos["c"][:18] = panos["b"][:18]  # some true repeats from an adjacent viewpoint
    items = [item("p", "ad"), item("q", "ed"), item("r", "cd")]

    def run(bank):
        enc = AdaptivePanoramaEncoder(vit, exiting_config())
        recs = run_episodes(items, task_for("r2r"), env, Wander(), EncoderObserver(enc, lambda s, v: panos[v], bank))
        return recs, enc

    banked, enc_b = run(FeatureBank.lazy(vit, lambda s, v: panos[v]))
    online, enc_o = run(None)
    assert [r.view_status for r in banked] == [r.view_status for r in online]
    assert [r.hit_provenance for r in banked] == [r.hit_provenance for r in online]
    fb, fo = sum((r.hit_fidelity for r in banked), []), sum((r.hit_fidelity for r in online), [])
    assert len(fb) == enc_b.cache.stats.hits > 0 and sum(r.views["exited"] for r in banked) > 0
    np.testing.assert_allclose(fb, fo, atol=1e-5)
    assert set(sum((r.hit_provenance for r in banked), [])) <= set(HIT_PROVENANCE)
    assert summarise(banked, enc_b, False)["cache"]["fidelity_median"] == pytest.approx(
        summarise(online, enc_o, True)["cache"]["fidelity_median"], abs=1e-5)


def test_online_side_pass_stays_out_of_seconds_and_macs(vit, monkeypatch):
    """Online, the fidelity pass runs the backbone again on the cached views, but a step's seconds are the
    timed encode's and its MACs only count what the encode ran: the same with the measurement off."""
    g = branch_graph()
    env = GraphEnv(graphs={"hand": g})
    panos = random_panos(4)
    items = [item("p", "ad"), item("q", "ed")]

    def run(fidelity: bool):
        enc = AdaptivePanoramaEncoder(vit, exiting_config())
        timed, side = [], []
        encode, own = enc.encode, enc.own_features

        def timed_encode(*a, **k):
            res = encode(*a, **k)
            timed.append(res.seconds)
            return res

        def slow_own(*a, **k):
            side.append(len(a[1]))
            return own(*a, **k)

        monkeypatch.setattr(enc, "encode", timed_encode)
        monkeypatch.setattr(enc, "own_features", slow_own)
        recs = run_episodes(items, task_for("r2r"), env, Wander(),
                            EncoderObserver(enc, lambda s, v: panos[v], fidelity=fidelity))
        return recs, timed, side

    on, timed, side = run(True)
    off, _, no_side = run(False)
    assert sum(side) == sum(len(r.hit_fidelity) for r in on) > 0 and no_side == []
    assert sum(r.encoder_seconds for r in on) == pytest.approx(sum(timed), rel=1e-12)
    for a, b in zip(on, off):
        assert (a.macs_paper, a.macs_full, a.flops, a.vitb16_macs_paper) == (b.macs_paper, b.macs_full, b.flops,
                                                                               b.vitb16_macs_paper)
        assert a.view_status == b.view_status and b.hit_fidelity == [] and b.hit_provenance == []


def _record(fid: list[float], prov: list[str]) -> EpisodeRecord:
    return EpisodeRecord("e", "s", 0, ["a"], ["stop"], None, {"SR": 1.0}, 1, 1, 1, 1, 1,
                         {"full": 36, "exited": 0, "cached": 0, "masked": 0}, [[0] * 36], [], 0.0, 0.0, fid, prov)


def test_report_fields_table_columns_and_episode_rows():
    recs = [_record([1.0, 0.95, 0.5], ["same_view_revisit", "other", "other"]),
            _record([0.2, 0.92], ["same_direction_adjacent", "other"]), _record([], [])]
    agg = hit_fidelity(recs)
    assert agg["fidelity_hits"] == 5 and agg["fidelity_median"] == pytest.approx(0.92)
    assert agg["fidelity_p10"] == pytest.approx(float(np.percentile([1.0, 0.95, 0.5, 0.2, 0.92], 10)))
    assert agg["share_fidelity_ge_0.9"] == pytest.approx(3 / 5)
    assert (agg["share_same_view_revisit"], agg["share_same_direction_adjacent"], agg["share_other"]) == (0.2, 0.2, 0.6)
    empty = hit_fidelity([recs[2]])
    assert empty["fidelity_hits"] == 0 and empty["fidelity_median"] is None and empty["share_other"] is None
    row = json.loads(json.dumps(episode_row(recs[0])))
    assert row["hit_fidelity"] == [1.0, 0.95, 0.5] and row["hit_provenance"][0] == "same_view_revisit"
    vps = {"full": 1.0, "exited": 0.0, "cached": 0.0, "masked": 0.0}
    report = {"results": [{"label": "kext+lsh", "views_per_step": vps, "cache": {"hit_rate": 0.8, **agg}},
                          {"label": "base", "views_per_step": vps, "cache": None}]}
    header, _, lsh, base = markdown_table(report).splitlines()
    cols = [c.strip() for c in header.strip("|").split("|")]
    cells = [c.strip() for c in lsh.strip("|").split("|")]
    assert cells[cols.index("hit fidelity (median)")] == "0.92" and cells[cols.index("hits >= 0.9")] == "0.60"
    assert [c.strip() for c in base.strip("|").split("|")][cols.index("hit fidelity (median)")] == "-"
