"""Continuous agent: encoder composition (no world needed) and episodes end to end on a tiny world."""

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


def _resnet152_macs_by_hand(h: int, w: int) -> int:
    """Conv MACs of torchvision's ResNet-152 (v1.5: stride on the 3x3 conv) without its fc, counted from
    the architecture: 7x7/2 stem, 3x3/2 max-pool, bottleneck stages of 3, 8, 36, 3 blocks, widths 64..512."""
    def out(size, k, s, p):
        return (size + 2 * p - k) // s + 1

    h, w = out(h, 7, 2, 3), out(w, 7, 2, 3)
    macs = 64 * h * w * 3 * 7 * 7
    h, w = out(h, 3, 2, 1), out(w, 3, 2, 1)  # max-pool: no MACs
    cin = 64
    for width, blocks, stride in ((64, 3, 1), (128, 8, 2), (256, 36, 2), (512, 3, 2)):
        for b in range(blocks):
            s = stride if b == 0 else 1
            ho, wo = out(h, 3, s, 1), out(w, 3, s, 1)
            macs += width * h * w * cin  # 1x1 reduce
            macs += width * ho * wo * width * 9  # 3x3
            macs += 4 * width * ho * wo * width  # 1x1 expand
            if b == 0:
                macs += 4 * width * ho * wo * cin  # 1x1 projection shortcut
            cin, h, w = 4 * width, ho, wo
    return macs


def test_r152_equivalent_cost():
    assert r152_view_macs() / 1e9 == pytest.approx(70.479, abs=1e-3)
    assert r152_view_macs() == _resnet152_macs_by_hand(480, 640)  # exactly, one 480x640 view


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


def test_controller_reaches_a_neighbouring_viewpoint(continuous_world):
    from avln.continuous.controller import actions_to, go_to
    from avln.continuous.env import Action, load_episodes, open_env

    assert actions_to(math.radians(-44), 1.0) == [Action.TURN_LEFT] * 3 + [Action.FORWARD] * 4
    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "train")[0]
    env.reset(ep)
    target = env.graph.position(ep.path[1])[:2]
    app = go_to(env, target)
    # a graph edge is an unobstructed straight line: the controller walks it without touching anything and
    # ends within its rounding (15-degree turns, 0.25 m steps) of the viewpoint
    assert not app.collided and np.linalg.norm(env.position - target) < 0.4
    assert app.distance <= np.linalg.norm(target - env.graph.position(ep.path[0])[:2]) + 0.25
    assert app.positions and np.allclose(app.positions[-1], env.position)
    # straight out of the house: the first wall stops the approach early, on navigable floor
    start, away = env.position.copy(), np.array([math.sin(env.heading), math.cos(env.heading)])
    app = go_to(env, start + 40.0 * away)
    assert app.collided and app.actions < 60 and app.distance < 15.0 and env.navigable(env.position)
    # (the blocked step may still slide along the wall, by at most one step)
    assert np.linalg.norm(env.position - start) <= app.distance + env.config.forward_step + 1e-6
    env.close()


def test_episode_end_to_end_and_compute(continuous_world, tiny_agent):
    from avln.continuous.env import load_episodes, open_env
    from avln.continuous.evaluate import episode_metrics

    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "val_unseen")[0]
    trajs, requested, encoders = {}, {}, {}
    for method in ("base", "sgm", "sgm+lsh", "sgm+lsh:paper"):
        name, _, design = method.partition(":")
        enc = make_encoder(name, tiny_agent.backbone, **({"lsh_cache": design} if design else {}))
        asked = requested[method] = []
        real_encode = enc.encode

        def spy(images, navigable, bank=None, real_encode=real_encode, asked=asked):
            asked.append(sorted(set(int(v) for v in navigable)))  # the subgoal views of one decision
            return real_encode(images, navigable, bank)

        enc.encode = spy
        encoders[method] = enc
        trajs[method] = t = tiny_agent.run_episode(env, ep, enc)
        assert 1 <= t.decisions <= 4 and len(asked) == t.decisions
        assert all(env.navigable(p) for p in t.positions)
    base, sgm, lsh = trajs["base"], trajs["sgm"], trajs["sgm+lsh"]
    assert base.views_encoded == 36 * base.decisions
    assert sgm.views_encoded <= 5 * sgm.decisions and sgm.views_encoded < base.views_encoded
    # same features for the views the policy reads: base and sgm decide identically
    assert base.decisions == sgm.decisions and np.allclose(base.positions[-1], sgm.positions[-1])
    per_view = tiny_agent.backbone.cost_model().macs_per_view
    assert sgm.macs == sgm.views_encoded * per_view
    assert sgm.views_encoded == sum(len(v) for v in requested["sgm"]) and sgm.views_cached == 0
    # sgm+lsh: every subgoal view is looked up in the episode's cache; with the paper's raw-RGB cosine the
    # hits really happen on this short episode; the honest default serves true repeats only (none required)
    for method in ("sgm+lsh", "sgm+lsh:paper"):
        t, stats = trajs[method], encoders[method].cache.stats
        assert t.views_encoded + t.views_cached == sum(len(v) for v in requested[method]) == stats.lookups
        assert t.views_cached == stats.hits and t.views_encoded > 0
    assert encoders["sgm+lsh:paper"].cache.stats.hits > 0
    assert encoders["sgm+lsh"].cache.config.metric == "ncc"
    env.reset(ep)
    m = episode_metrics(env, sgm, env.geodesic_to_goal())
    assert set(m) == {"TL", "NE", "OSR", "SR", "SPL"} and m["NE"] >= 0 and 0 <= m["SPL"] <= 1
    env.close()


def test_episode_metrics_on_known_trajectories(continuous_world):
    """Staying at the start and walking the reference path, where NE, SR, OSR, TL and SPL are known."""
    from avln.continuous.agent import Trajectory
    from avln.continuous.env import load_episodes, open_env
    from avln.continuous.evaluate import SUCCESS_DISTANCE, episode_metrics

    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "val_unseen")[0]
    env.reset(ep)
    shortest = env.geodesic_to_goal()
    assert shortest > SUCCESS_DISTANCE  # so staying put fails and the two cases differ
    start = env.position.copy()
    stay = episode_metrics(env, Trajectory(ep.episode_id, [start], 1, 0, True), shortest)
    assert stay == {"TL": 0.0, "NE": pytest.approx(shortest), "OSR": 0.0, "SR": 0.0, "SPL": 0.0}
    route = [np.asarray(env.graph.position(v)[:2], np.float64) for v in ep.path]
    length = sum(math.hypot(*(b - a)) for a, b in zip(route, route[1:]))
    walk = episode_metrics(env, Trajectory(ep.episode_id, route, len(route), 0, True), shortest)
    assert walk["TL"] == pytest.approx(length) and walk["NE"] == pytest.approx(0.0, abs=1e-6)
    assert walk["SR"] == walk["OSR"] == 1.0 and walk["SPL"] == pytest.approx(shortest / max(length, shortest))
    assert 0.5 < walk["SPL"] <= 1.0
    # passing by the goal and walking back out: oracle success only
    back = episode_metrics(env, Trajectory(ep.episode_id, route + route[::-1], 2 * len(route), 0, True), shortest)
    assert back["OSR"] == 1.0 and back["SR"] == 0.0 and back["SPL"] == 0.0
    assert back["NE"] == pytest.approx(shortest) and back["TL"] == pytest.approx(2 * length)
    env.close()


def test_evaluate_continuous_report(continuous_world, tiny_agent):
    from avln.continuous.evaluate import evaluate_continuous

    rep = evaluate_continuous(continuous_world, ["sgm", "random"], "val_unseen", limit=1, agent=tiny_agent,
                              progress=False)
    assert rep["episodes"] == 1 and set(rep["methods"]) == {"sgm", "random"}
    m = rep["methods"]["sgm"]
    for k in ("TL", "NE", "OSR", "SR", "SPL", "GMACs", "GMACs_R152", "views_per_decision"):
        assert k in m
    # against what the episode did, replayed with a fresh encoder: the views it encoded, priced at the
    # ResNet-152 cost counted by hand and at our CNN's cost
    from avln.continuous.env import load_episodes, open_env

    env = open_env(continuous_world, SIZE)
    enc = make_encoder("sgm", tiny_agent.backbone)
    counts = []
    real_encode = enc.encode
    enc.encode = lambda images, navigable, bank=None: counts.append(len(set(navigable))) or real_encode(images, navigable, bank)
    traj = tiny_agent.run_episode(env, load_episodes(continuous_world, "val_unseen", limit=1)[0], enc)
    env.close()
    views = sum(counts)
    assert 0 < views <= 5 * traj.decisions and m["decisions"] == traj.decisions == len(counts)
    assert m["views_encoded"] == views and m["views_per_decision"] == pytest.approx(views / len(counts))
    assert m["GMACs_R152"] == pytest.approx(views * _resnet152_macs_by_hand(480, 640) / 1e9, rel=1e-12)
    # the policy's own MACs: counted on every decision it made (the replay decides the same), none for the
    # random chooser, which runs no policy
    assert m["GMACs_agent"] == pytest.approx(traj.policy_macs / 1e9) and traj.policy_macs > 0
    assert rep["methods"]["random"]["GMACs_agent"] == 0
    assert m["GMACs"] == pytest.approx(views * tiny_agent.backbone.cost_model().macs_per_view / 1e9, rel=1e-12)
    with pytest.raises(ValueError):
        evaluate_continuous(continuous_world, ["kext"], agent=tiny_agent)


# --------------------------------------------- the report: cache designs, hit fidelity, paired vs base
@pytest.fixture(scope="module")
def design_reports(continuous_world, tiny_agent):
    """The same methods and episodes with both cache designs in one call, and with the default design alone."""
    from avln.continuous.evaluate import evaluate_continuous

    # two instructions of each of the two paths, so the oracle's paired differences vary over episodes
    run = lambda cache: evaluate_continuous(continuous_world, ["base", "sgm", "sgm+lsh", "oracle"], "val_unseen",
                                            per_path=2, agent=tiny_agent, progress=False, lsh_cache=cache)
    return run("honest,paper"), run("honest")


def test_each_cache_design_is_a_labelled_run(design_reports, continuous_world, tiny_agent):
    from avln.continuous.evaluate import evaluate_continuous, lsh_designs, markdown
    from avln.graph import DataError

    two, one = design_reports
    assert list(two["methods"]) == ["base", "sgm", "sgm+lsh[honest]", "sgm+lsh[paper]", "oracle"]
    assert list(one["methods"]) == ["base", "sgm", "sgm+lsh", "oracle"]
    assert two["lsh_cache"] == ["honest", "paper"] and one["lsh_cache"] == "honest"
    for label, metric in (("sgm+lsh[honest]", "ncc"), ("sgm+lsh[paper]", "cosine")):
        m = two["methods"][label]
        assert m["method"] == "sgm+lsh" and m["lsh_cache"] == label[8:-1] and m["lsh_config"]["metric"] == metric
        assert m["fidelity_hits"] == sum(r["views_cached"] for r in two["per_episode"][label])
    assert two["methods"]["sgm+lsh[paper]"]["fidelity_hits"] > 0  # the paper's cache hits on these episodes
    for name in ("base", "sgm", "oracle"):  # uncached: no design, no fidelity
        assert "lsh_cache" not in two["methods"][name] and "fidelity_median" not in two["methods"][name]
    assert [r["episode_id"] for r in two["per_episode"]["sgm"]] == [r["episode_id"] for r in two["per_episode"]["base"]]
    table = markdown(two)
    assert "| sgm+lsh[paper] |" in table and "fidelity_median" in table and "SR - base [95% CI]" in table
    assert lsh_designs(("paper", " honest", "paper")) == ["paper", "honest"]
    for bad in ("grey", "honest,grey", "", ","):
        with pytest.raises(DataError, match="LSH cache design"):
            evaluate_continuous(continuous_world, ["sgm"], agent=tiny_agent, lsh_cache=bad)
    from avln.cli import main

    # through the avln command: a one-line error and status 2, before any checkpoint is read
    assert main(["eval", "--continuous", "--world", str(continuous_world), "--lsh-cache", "honest,grey"]) == 2


def test_uncached_runs_do_not_change_with_the_designs(design_reports, continuous_world, tiny_agent):
    """base and sgm are what they were with one design, and what the episode loop alone gives them;
    the honest run of two designs is the one-design run."""
    from avln.continuous.env import load_episodes, open_env
    from avln.continuous.evaluate import episode_metrics

    two, one = design_reports
    drop = lambda m: {k: v for k, v in m.items() if k != "seconds"}
    for a, b in (("base", "base"), ("sgm", "sgm"), ("oracle", "oracle"), ("sgm+lsh[honest]", "sgm+lsh")):
        assert drop(two["methods"][a]) == drop(one["methods"][b]) and two["per_episode"][a] == one["per_episode"][b]
    env = open_env(continuous_world, SIZE)
    for name in ("base", "sgm"):
        enc, sr, gmacs = make_encoder(name, tiny_agent.backbone), [], []
        for ep in load_episodes(continuous_world, "val_unseen", per_path=2):
            t = tiny_agent.run_episode(env, ep, enc)
            env.reset(ep)
            sr.append(episode_metrics(env, t, env.geodesic_to_goal())["SR"])
            gmacs.append(t.macs / 1e9)
            assert t.hit_fidelity == [] and t.fidelity_seconds == 0.0  # no cache: no side pass
        m = two["methods"][name]
        assert m["SR"] == pytest.approx(100 * np.mean(sr), abs=1e-12) and m["GMACs"] == pytest.approx(np.mean(gmacs), rel=1e-12)
    env.close()


def test_hit_fidelity_is_the_served_embedding_against_the_view_encoded_afresh(continuous_world, tiny_agent):
    from avln.continuous.env import load_episodes, open_env
    from avln.continuous.evaluate import evaluate_continuous
    from avln.encoder import ViewStatus

    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "val_unseen", limit=1)[0]
    enc, fresh = make_encoder("sgm+lsh", tiny_agent.backbone, lsh_cache="paper"), make_encoder("sgm", tiny_agent.backbone)
    expected, real_encode = [], enc.encode

    def spy(images, navigable, bank=None):
        res = real_encode(images, navigable, bank)
        hits = np.flatnonzero(res.status == ViewStatus.CACHED)
        if len(hits):  # the hit views encoded by an encoder with no cache at all
            own = fresh.encode(images, [int(v) for v in hits]).features[hits]
            expected.extend(torch.nn.functional.cosine_similarity(res.features[hits], own, dim=1).tolist())
        return res

    enc.encode = spy
    traj = tiny_agent.run_episode(env, ep, enc)
    env.close()
    assert len(traj.hit_fidelity) == traj.views_cached == len(expected) > 0
    np.testing.assert_allclose(traj.hit_fidelity, expected, atol=1e-5)
    rep = evaluate_continuous(continuous_world, ["sgm+lsh"], "val_unseen", limit=1, agent=tiny_agent, progress=False,
                              lsh_cache="paper")
    m = rep["methods"]["sgm+lsh"]
    assert m["fidelity_hits"] == len(expected) and m["views_cached"] == traj.views_cached
    assert m["fidelity_median"] == pytest.approx(np.median(expected), abs=1e-5)
    assert m["fidelity_p10"] == pytest.approx(np.percentile(expected, 10), abs=1e-5)
    assert m["share_fidelity_ge_0.9"] == pytest.approx(np.mean(np.array(expected) >= 0.9))


def test_paired_differences_to_base(design_reports):
    from avln.paired import mcnemar, paired_difference

    two, _ = design_reports
    assert "paired_vs_base" not in two["methods"]["base"]
    rows = {label: {r["episode_id"]: r for r in recs} for label, recs in two["per_episode"].items()}
    ids = sorted(rows["base"])  # pairs by episode id, in id order (avln.paired.compare_methods)
    assert len(ids) == two["episodes"] == 4
    for label in ("sgm", "sgm+lsh[honest]", "sgm+lsh[paper]", "oracle"):
        got = two["methods"][label]["paired_vs_base"]
        for metric in ("SR", "SPL"):
            a, b = ([100 * rows[l][i][metric] for i in ids] for l in ("base", label))
            ref = paired_difference(a, b, seed=0)
            assert {k: got[metric][k] for k in ("diff", "ci_low", "ci_high")} == {k: ref[k] for k in ("diff", "ci_low", "ci_high")}
        sr = [[rows[l][i]["SR"] for i in ids] for l in ("base", label)]
        assert got["SR"]["mcnemar_p"] == mcnemar(*sr)["p_exact"] and got["SR"]["discordant"] == mcnemar(*sr)["discordant"]
    assert two["methods"]["sgm"]["paired_vs_base"]["SR"]["diff"] == 0.0  # same decisions as base
    assert two["methods"]["oracle"]["paired_vs_base"]["SR"]["diff"] > 0  # the privileged ceiling


def test_paired_vs_base_pairs_rows_by_episode_id():
    """Outcomes that vary (the tiny world's do not): rows listed in another order pair by episode id, and
    the intervals are the bootstrap's on the id-ordered differences."""
    from avln.continuous.evaluate import paired_vs_base
    from avln.paired import mcnemar, paired_difference

    rng = np.random.default_rng(3)
    ids = [f"{p}_{i}" for p in (10, 6, 7) for i in range(5)]  # file order is not id order ('10_0' < '6_0')
    base = [{"episode_id": e, "SR": float(rng.random() < 0.4), "SPL": float(rng.random())} for e in ids]
    other = [{"episode_id": e, "SR": float(rng.random() < 0.6), "SPL": float(rng.random())} for e in ids][::-1]
    assert paired_vs_base({"sgm": other}) == {} and paired_vs_base({"base": base}) == {}  # nothing to pair
    got = paired_vs_base({"base": base, "sgm": other}, seed=0)["sgm"]
    by_id = lambda rows, k: [{r["episode_id"]: r for r in rows}[e][k] for e in sorted(ids)]
    for metric in ("SR", "SPL"):
        ref = paired_difference([100 * v for v in by_id(base, metric)], [100 * v for v in by_id(other, metric)], seed=0)
        assert ref["ci_low"] < ref["ci_high"]
        for k in ("diff", "ci_low", "ci_high", "se"):
            assert got[metric][k] == ref[k]
    assert got["SR"]["mcnemar_p"] == mcnemar(by_id(base, "SR"), by_id(other, "SR"))["p_exact"]
    with pytest.raises(ValueError, match="different episodes"):
        paired_vs_base({"base": base, "sgm": other[1:]})


def test_an_explicit_lsh_threshold_reaches_the_cache_unchanged(continuous_world, tiny_agent, tmp_path, monkeypatch):
    """Through both parsers: not given -> the continuous 0.95; given (even the discrete default 0.85) -> as
    given, in the report and in the cache that ran; a sweep or a value outside (0, 1] -> DataError."""
    import argparse
    import json

    from avln.cli import main
    from avln.continuous import evaluate as ce
    from avln.continuous.encoding import CE_LSH_THRESHOLD
    from avln.graph import DataError

    monkeypatch.setattr(ce, "load_agent", lambda *a, **k: tiny_agent)
    for extra, want in (([], CE_LSH_THRESHOLD), (["--lsh-threshold", "0.85"], 0.85), (["--lsh-threshold", "0.9"], 0.9)):
        out = tmp_path / f"r{len(extra)}_{want}.json"
        argv = ["eval", "--continuous", "--world", str(continuous_world), "--methods", "sgm+lsh", "--limit", "1",
                "--threads", "1", "--json", str(out)] + extra
        assert main(argv) == 0
        rep = json.loads(out.read_text())
        assert rep["lsh_threshold"] == want and rep["methods"]["sgm+lsh"]["lsh_config"]["threshold"] == want
    own = argparse.ArgumentParser()
    ce.add_arguments(own)
    assert ce.lsh_threshold_of(own.parse_args([])) == CE_LSH_THRESHOLD
    assert ce.lsh_threshold_of(own.parse_args(["--lsh-threshold", "0.85"])) == 0.85
    assert ce.make_encoder("sgm+lsh", tiny_agent.backbone, 0.85).cache.config.threshold == 0.85
    for bad in ((0.85, 0.9), 1.5, 0.0):
        with pytest.raises(DataError, match="threshold"):
            ce.lsh_threshold_of(argparse.Namespace(lsh_threshold=bad))
