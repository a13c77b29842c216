"""Continuous agent: encoder composition (no world needed) and episodes end to end on a tiny world."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from avln.continuous.encoding import CNNBackbone, encode_panorama, make_encoder, r152_view_macs, views_to_render
from avln.continuous.policy import CrossModalPolicy, PolicyConfig
from avln.continuous.sgm import SGMConfig, SubgoalUNet
from avln.continuous.subgoals import NMSConfig
from avln.models.resnet import ResNet, ResNetConfig

SIZE = (32, 32)


@pytest.fixture(scope="module")
def backbone():
    torch.manual_seed(0)
    return CNNBackbone(ResNet(ResNetConfig("basic", (1, 1, 1, 1), 8)).eval(), SIZE)


def _pano(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (36, *SIZE, 3), dtype=np.uint8)


def test_methods_encode_the_views_they_should(backbone):
    pano, views = _pano(0), [12, 15, 20]
    per_view = backbone.cost_model().macs_per_view
    base = make_encoder("base", backbone)
    r = base.encode(pano, views)
    assert r.counts()["full"] == 36 and base.macs(r) == 36 * per_view
    sgm = make_encoder("sgm", backbone)
    r2 = sgm.encode(pano, views)
    assert r2.counts() == {"full": 3, "exited": 0, "cached": 0, "masked": 33}
    assert sgm.macs(r2) == 3 * per_view
    assert torch.allclose(r2.features[views], r.features[views], atol=1e-5)  # same features, fewer views
    assert not r2.features[[0, 13, 35]].any()  # others zero
    assert views_to_render("base", views) == list(range(36)) and views_to_render("sgm", [15, 12, 15]) == [12, 15]


def test_sgm_lsh_serves_subgoal_views_from_the_episode_cache(backbone):
    enc = make_encoder("sgm+lsh", backbone)
    assert enc.cache.config.threshold == 0.95
    pano = _pano(1)
    first = enc.encode(pano, [12, 13])
    assert first.counts()["full"] == 2
    again = enc.encode(pano, [12, 13])  # the same images: both served by the cache
    assert again.counts()["cached"] == 2 and again.counts()["full"] == 0
    assert torch.equal(again.features[[12, 13]], first.features[[12, 13]])
    other = enc.encode(_pano(2), [12])  # different images: encoded
    assert other.counts()["full"] == 1
    enc.reset_episode()
    assert enc.encode(pano, [12]).counts()["full"] == 1  # cache is per episode


def test_encode_panorama_fills_unrendered_views_with_black(backbone):
    enc = make_encoder("sgm", backbone)
    im = _pano(3)
    res = encode_panorama(enc, {14: im[14]}, [14], SIZE)
    ref = enc.encode(im, [14])
    assert torch.allclose(res.features[14], ref.features[14], atol=1e-6)


def test_r152_equivalent_cost():
    assert r152_view_macs() / 1e9 == pytest.approx(70.479, abs=1e-3)
    # the paper's base: 18074 GMACs = about 7.1 decisions of 36 views at this cost
    assert 18074e9 / (36 * r152_view_macs()) == pytest.approx(7.12, abs=0.01)


def test_policy_masks_missing_candidates_and_carries_state():
    torch.manual_seed(0)
    p = CrossModalPolicy(PolicyConfig(50, visual_dim=8)).eval()
    text = torch.tensor([[2, 7, 9, 3, 0]])
    mask = torch.tensor([[True, True, False]])
    logits, s1 = p(text, p.initial_state(1), torch.randn(1, 3, 8), torch.randn(1, 3, 5), mask, 0)
    assert logits.shape == (1, 4) and torch.isinf(logits[0, 3]) and torch.isfinite(logits[0, :3]).all()
    _, s2 = p(text, s1, torch.randn(1, 3, 8), torch.randn(1, 3, 5), mask, 1)
    assert not torch.allclose(s1, s2)


# ----------------------------------------------------------------------------------------- on a world
continuous = pytest.importorskip("avln.world.continuous", reason="continuous world not in this build")


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from avln.world.build import WorldConfig, build_world

    out = tmp_path_factory.mktemp("ce_world")
    cfg = dataclasses.replace(WorldConfig.from_preset("tiny", workers=1), train_paths=2, val_seen_paths=1, val_unseen_paths=2)
    try:
        build_world(cfg, out, progress=False)
    except Exception as exc:  # no GL on this machine
        pytest.skip(f"cannot build a world here: {exc!r}")
    return out


@pytest.fixture(scope="module")
def tiny_agent():
    from avln.agent.tokenizer import Tokenizer
    from avln.continuous.agent import AgentConfig, ContinuousAgent

    torch.manual_seed(0)
    tok = Tokenizer.build(["walk into the kitchen and stop by the stove"], min_count=1)
    cfg = AgentConfig(cnn=ResNetConfig("basic", (1, 1, 1, 1), 8), view_size=SIZE, max_decisions=4,
                      nms=NMSConfig(min_mass=0.0))  # an untrained SGM is flat: take its peaks anyway
    cnn = ResNet(cfg.cnn).eval()
    return ContinuousAgent(SubgoalUNet(SGMConfig(widths=(4, 4, 4, 4, 4))), cnn,
                           CrossModalPolicy(PolicyConfig(len(tok), cnn.feature_dim)), tok, cfg)


def test_controller_reaches_a_neighbouring_viewpoint(tiny_world):
    from avln.continuous.controller import actions_to, go_to
    from avln.continuous.env import Action, load_episodes, open_env

    assert actions_to(math.radians(-44), 1.0) == [Action.TURN_LEFT] * 3 + [Action.FORWARD] * 4
    env = open_env(tiny_world, SIZE)
    ep = load_episodes(tiny_world, "train")[0]
    env.reset(ep)
    target = env.graph.position(ep.path[1])[:2]
    app = go_to(env, target)
    assert np.linalg.norm(env.position - target) < 0.4 or app.collided
    assert app.distance <= np.linalg.norm(target - env.graph.position(ep.path[0])[:2]) + 0.25
    env.close()


def test_episode_end_to_end_and_compute(tiny_world, tiny_agent):
    from avln.continuous.env import load_episodes, open_env
    from avln.continuous.evaluate import episode_metrics

    env = open_env(tiny_world, SIZE)
    ep = load_episodes(tiny_world, "val_unseen")[0]
    trajs = {}
    for method in ("base", "sgm", "sgm+lsh"):
        enc = make_encoder(method, tiny_agent.backbone)
        trajs[method] = t = tiny_agent.run_episode(env, ep, enc)
        assert 1 <= t.decisions <= 4
        assert all(env.navigable(p) for p in t.positions)
    base, sgm, lsh = trajs["base"], trajs["sgm"], trajs["sgm+lsh"]
    assert base.views_encoded == 36 * base.decisions
    assert sgm.views_encoded <= 5 * sgm.decisions and sgm.views_encoded < base.views_encoded
    # same features for the views the policy reads: base and sgm decide identically
    assert base.decisions == sgm.decisions and np.allclose(base.positions[-1], sgm.positions[-1])
    per_view = tiny_agent.backbone.cost_model().macs_per_view
    assert sgm.macs == sgm.views_encoded * per_view
    assert lsh.views_encoded + lsh.views_cached >= 1
    env.reset(ep)
    m = episode_metrics(env, sgm, env.geodesic_to_goal())
    assert set(m) == {"TL", "NE", "OSR", "SR", "SPL"} and m["NE"] >= 0 and 0 <= m["SPL"] <= 1
    env.close()


def test_evaluate_continuous_report(tiny_world, tiny_agent):
    from avln.continuous.evaluate import evaluate_continuous

    rep = evaluate_continuous(tiny_world, ["sgm", "random"], "val_unseen", limit=1, agent=tiny_agent, progress=False)
    assert rep["episodes"] == 1 and set(rep["methods"]) == {"sgm", "random"}
    m = rep["methods"]["sgm"]
    for k in ("TL", "NE", "OSR", "SR", "SPL", "GMACs", "GMACs_R152", "views_per_decision"):
        assert k in m
    assert m["GMACs_R152"] == pytest.approx(m["views_encoded"] * r152_view_macs() / 1e9)
    with pytest.raises(ValueError):
        evaluate_continuous(tiny_world, ["kext"], agent=tiny_agent)
