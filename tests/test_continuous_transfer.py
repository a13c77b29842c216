"""The discrete agent transferred to continuous VLN: subgoal -> view mapping, candidates as the discrete
environment builds them, the episode's subgoal map, and episodes end to end on a tiny world."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from avln.agent.model import make_step_input
from avln.continuous.subgoals import Subgoal
from avln.continuous.transfer import SubgoalMap, subgoal_candidates, subgoal_view
from avln.geometry import navigable_candidates

D = math.radians


def test_subgoal_view_on_hand_made_headings():
    """Middle row (12..23), nearest 30-degree heading step of the subgoal's absolute heading."""
    cases = [  # (agent heading, relative heading) -> view
        ((0, 0), 12), ((0, 14), 12), ((0, 16), 13), ((0, 30), 13), ((0, -30), 23), ((0, 180), 18),
        ((350, 20), 12), ((90, 0), 15), ((90, -100), 12), ((270, 95), 12), ((200, -15), 18), ((0, -16), 23),
    ]
    for (h, r), view in cases:
        assert subgoal_view(D(h), D(r)) == view, (h, r)


def test_candidates_are_the_discrete_candidates_of_the_same_points():
    """Subgoals at the points of hand-made graph neighbours give the candidates the discrete environment
    (``navigable_candidates``) gives those neighbours: same view, heading, offsets, distance, and so the same
    candidate features and angles for the agent."""
    me = np.array([1.0, 2.0, 1.5])
    pts = {"a": (2.0, 0.0), "b": (3.1, D(47)), "c": (1.2, D(-100)), "d": (4.0, D(178))}  # distance, abs heading
    nbrs = [(vp, me + np.array([d * math.sin(h), d * math.cos(h), 0.0])) for vp, (d, h) in pts.items()]
    discrete = {c.viewpoint: c for c in navigable_candidates(me, nbrs)}
    heading = D(33)
    subgoals = [Subgoal(d, h - heading, 1.0, 0) for d, h in pts.values()]
    cands = subgoal_candidates(subgoals, heading, list(pts))
    for c in cands:
        ref = discrete[c.viewpoint]
        assert c.view_index == ref.view_index and c.distance == pytest.approx(ref.distance)
        for a, b in ((c.heading, ref.heading), (c.rel_heading, ref.rel_heading)):
            assert math.cos(a - b) == pytest.approx(1.0)
        assert c.elevation == ref.elevation == 0.0 and c.rel_elevation == ref.rel_elevation == 0.0
    pano = np.random.default_rng(0).normal(size=(36, 8)).astype(np.float32)
    ours = make_step_input(pano, cands, heading, 0.0, np.zeros((0, 8)), np.zeros((0, 4)))
    theirs = make_step_input(pano, [discrete[vp] for vp in pts], heading, 0.0, np.zeros((0, 8)), np.zeros((0, 4)))
    np.testing.assert_allclose(ours.cand, theirs.cand)
    np.testing.assert_allclose(ours.cand_angle, theirs.cand_angle, atol=1e-6)
    np.testing.assert_array_equal(ours.pano_nav, theirs.pano_nav)
    with pytest.raises(ValueError, match="ids"):
        subgoal_candidates(subgoals, heading, ["a"])


class _CorridorEnv:
    """A hand-made laser scan: a corridor 1.2 m wide along the agent's axis (walls 0.6 m to each side),
    open ahead and behind (no hit within the 4.8 m range)."""

    def __init__(self, heading: float):
        self.heading = heading
        self.position = np.array([0.0, 0.0])
        self.config = dataclasses.make_dataclass("C", [("max_range", float, 4.8)])()

    def scan(self):
        ang = np.arange(1440) * (2 * math.pi / 1440)
        side = np.abs(np.sin(ang))
        r = np.where(side > 1e-6, 0.6 / np.maximum(side, 1e-6), np.inf)
        return np.minimum(r, 4.8).astype(np.float32), ang


def test_candidates_from_a_hand_made_scan():
    """The shipped SGM on a corridor scan puts its subgoals along the corridor, so their candidates are the
    views ahead or behind (12 / 18 facing 0 degrees, 15 / 21 facing 90), with the subgoals' headings."""
    from avln.continuous.agent import scan_subgoals
    from avln.continuous.sgm import load_sgm
    from avln.continuous.subgoals import NMSConfig
    from avln.continuous.train_sgm import DEFAULT_CHECKPOINT

    sgm = load_sgm(DEFAULT_CHECKPOINT)
    for heading, views in ((0.0, {12, 18}), (D(90), {15, 21})):
        env = _CorridorEnv(heading)
        subgoals = scan_subgoals(sgm, env, NMSConfig())
        assert subgoals, "no subgoal in an open corridor"
        for s in subgoals:  # along the corridor: within 20 degrees of ahead or behind
            assert min(abs(s.rel_heading), math.pi - abs(s.rel_heading)) < D(20), s
        cands = subgoal_candidates(subgoals, heading, [f"s{i}" for i in range(len(subgoals))])
        assert {c.view_index for c in cands} <= views and len(cands) == len(subgoals)
        for s, c in zip(subgoals, cands):
            assert math.cos(c.heading - heading - s.rel_heading) == pytest.approx(1.0)
            assert c.distance == s.distance


def test_subgoal_map_names_merges_and_paths():
    m = SubgoalMap([0.0, 0.0], merge_radius=1.0)
    a = m.name([2.0, 0.0])
    assert a != "start" and m.name([2.5, 0.3]) == a  # within 1 m of a seen subgoal: the same node
    assert m.name([0.4, 0.4]) == "start"  # near where the agent stood
    m.observe([a])
    m.arrive(a, [2.1, 0.0])
    b = m.name([2.1, 2.0])
    m.observe([b, "start"])
    m.arrive(b, [2.1, 2.0])
    c = m.name([4.0, 2.0])
    m.observe([c])
    assert m.path("start") == [a, "start"] and m.path(c) == [c]
    # a visited node wins over a closer frontier within the radius
    m2 = SubgoalMap([0.0, 0.0], merge_radius=0.5)
    f = m2.name([0.8, 0.0])
    assert f != "start" and m2.name([0.45, 0.0]) == "start" and m2.name([0.7, 0.0]) == f
    with pytest.raises(ValueError, match="not reachable"):
        m2.path(f)


# ------------------------------------------------------------------ episodes on a tiny world

SIZE = (32, 32)


class _Recording:
    """Wraps an agent; keeps every observation it was given."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def start(self, episodes):
        return self.inner.start(episodes)

    def act(self, states, observations):
        self.seen += list(observations)
        return self.inner.act(states, observations)


class _Scripted:
    """Move to the first candidate, Jump back to the start, Stop."""

    def __init__(self):
        self.seen = []

    def start(self, episodes):
        return [None for _ in episodes]

    def act(self, states, observations):
        from avln.interfaces import Jump, Move, Stop

        o = observations[0]
        self.seen.append(o)
        return [Move(0) if o.step == 0 and o.candidates else Jump("start") if o.step == 1 else Stop()]


def _transferred(inner, max_decisions: int = 4):
    from avln.continuous.sgm import load_sgm
    from avln.continuous.train_sgm import DEFAULT_CHECKPOINT
    from avln.continuous.transfer import TransferConfig, TransferredAgent
    from avln.interfaces import AgentBundle
    from avln.models.vit import vit_tiny

    torch.manual_seed(0)
    bundle = AgentBundle(inner, backbone=vit_tiny(img_size=SIZE[0]).eval())
    return TransferredAgent(bundle, load_sgm(DEFAULT_CHECKPOINT), TransferConfig(view_size=SIZE, max_decisions=max_decisions))


def test_transferred_agent_sees_the_views_its_method_encodes(continuous_world):
    """base: all 36 views encoded; sgm / sgm+lsh: exactly the candidates' views, other rows zero (the agent's
    missing view); candidates on the views of their subgoals; compute counted per view."""
    from avln.agent.adapter import ReferenceAgent
    from avln.agent.model import AgentConfig, NavAgent
    from avln.agent.tokenizer import Tokenizer
    from avln.continuous.encoding import make_encoder
    from avln.continuous.env import load_episodes, open_env

    tok = Tokenizer.build(["walk into the kitchen and stop by the stove"], min_count=1)
    torch.manual_seed(1)
    ref = ReferenceAgent(NavAgent(AgentConfig(vocab_size=len(tok), hidden=32, heads=2, lang_layers=1, xmodal_layers=1,
                                              visited_flag=True), tok).eval())
    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "val_unseen")[0]
    for method in ("base", "sgm", "sgm+lsh"):
        rec = _Recording(ref)
        agent = _transferred(rec)
        traj = agent.run_episode(env, ep, make_encoder(method, agent.backbone))
        assert rec.seen and traj.decisions == len(rec.seen) and len(traj.offnode) == traj.decisions
        for o in rec.seen:
            nonzero = set(np.flatnonzero(np.abs(o.features).sum(1) > 0))
            views = {c.view_index for c in o.candidates}
            assert views <= set(range(12, 24))
            assert nonzero == (set(range(36)) if method == "base" else views)
            assert len({c.viewpoint for c in o.candidates}) == len(o.candidates) and o.viewpoint not in {c.viewpoint for c in o.candidates}
        if method == "base":
            assert traj.views_encoded == 36 * traj.decisions
        elif method == "sgm":
            assert traj.views_encoded == sum(len({c.view_index for c in o.candidates}) for o in rec.seen)
        assert traj.macs > 0 and traj.vitb16_macs > traj.macs


def test_a_jump_walks_the_map_back(continuous_world):
    from avln.continuous.encoding import make_encoder
    from avln.continuous.env import load_episodes, open_env

    env = open_env(continuous_world, SIZE)
    ep = load_episodes(continuous_world, "val_unseen")[0]
    script = _Scripted()
    agent = _transferred(script)
    traj = agent.run_episode(env, ep, make_encoder("sgm", agent.backbone))
    assert [o.step for o in script.seen] == [0, 1, 2] and traj.stopped
    start = np.asarray(traj.positions[0])
    assert script.seen[1].viewpoint != "start" and script.seen[2].viewpoint == "start"
    assert np.linalg.norm(np.asarray(traj.positions[-1]) - start) < 0.5 < max(np.linalg.norm(np.asarray(p) - start) for p in traj.positions)


def test_a_step_without_observation_moves_the_same(continuous_world):
    """``step(observe=False)`` (what the controller uses) leaves the agent where ``step()`` does."""
    from avln.continuous.env import load_episodes, open_env
    from avln.world.continuous import Action

    ep = load_episodes(continuous_world, "val_unseen")[0]
    envs = [open_env(continuous_world, SIZE), open_env(continuous_world, SIZE)]
    for e in envs:
        e.reset(ep)
    for act in [Action.FORWARD, Action.TURN_LEFT, Action.FORWARD, Action.FORWARD, Action.TURN_RIGHT, Action.FORWARD] * 3:
        obs, _, info = envs[0].env.step(act)
        none, _, info2 = envs[1].env.step(act, observe=False)
        assert obs is not None and none is None and info["collided"] == info2["collided"]
        assert np.allclose(envs[0].position, envs[1].position) and envs[0].heading == envs[1].heading
        envs[0].env.done = envs[1].env.done = False


def test_a_decision_without_subgoals_encodes_nothing_even_with_a_cache():
    """No subgoal, no view: every method returns zero features without rendering (the cache cannot hash
    zero views; this once crashed a cached run)."""
    from avln.continuous.agent import Trajectory, encode_views
    from avln.continuous.encoding import make_encoder
    from avln.models.vit import vit_tiny

    vit = vit_tiny(img_size=SIZE[0]).eval()
    for method in ("sgm", "sgm+lsh"):
        traj = Trajectory("e", [], 0, 0, False)
        res = encode_views(None, make_encoder(method, vit), [], SIZE, traj)  # env is never asked to render
        assert float(res.features.abs().sum()) == 0.0 and traj.views_encoded == traj.macs == 0


def test_a_resumed_report_keeps_the_runs_it_has(continuous_world, tmp_path, monkeypatch):
    from avln.continuous import evaluate as ce

    agent = _transferred(_Scripted(), max_decisions=3)
    part = tmp_path / "r.partial.json"
    first = ce.evaluate_continuous(continuous_world, ["oracle"], limit=1, agent=agent, progress=False, partial_out=part)
    ran = []
    real = ce._run_method
    monkeypatch.setattr(ce, "_run_method", lambda who, env, eps, label, *a: ran.append(label) or real(who, env, eps, label, *a))
    again = ce.evaluate_continuous(continuous_world, ["oracle", "random"], limit=1, agent=agent, progress=False,
                                   resume=ce.read_report(part))
    assert ran == ["random"] and again["per_episode"]["oracle"] == first["per_episode"]["oracle"]
    ran.clear()
    with pytest.raises(Exception, match="other settings"):  # other episodes or settings: refused
        ce.evaluate_continuous(continuous_world, ["oracle"], limit=2, agent=agent, progress=False,
                               resume=ce.read_report(part))
    with pytest.raises(Exception, match="lsh_threshold"):
        ce.evaluate_continuous(continuous_world, ["oracle"], limit=1, agent=agent, progress=False, lsh_threshold=0.9,
                               resume=ce.read_report(part))
    assert ran == []
