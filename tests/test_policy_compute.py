"""The agents' own MACs (avln.policy_compute) against torch.utils.flop_counter on the real policies: the
shipped reference and DUET-like agents driven through their harness adapters for a few decisions, and the
continuous agent's policy. FlopCounterMode counts matrix products, not norms, so its FLOPs equal
2 x (linear + attention) exactly; the reported count (thop's, ``paper``) is linear + norm."""

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from avln.geometry import Candidate
from avln.interfaces import EpisodeStart, Jump, Move, StepObservation
from avln.policy_compute import MACs, PolicyCounter, module_macs, policy_modules
from tiny_setup import one_torch_thread


def _drive(agent, img_dim: int, decisions: int = 3) -> None:
    """A few decisions of ``agent`` (an avln Agent) on random features: 4 new candidates at every node."""
    rng = np.random.default_rng(0)
    (state,) = agent.start([EpisodeStart("e0", "s", "v0", 0.0, instruction="walk past the sofa and stop at the "
                                                                             "door of the kitchen")])
    vp, known = "v0", ["v0"]
    for step in range(decisions):
        cands = [Candidate(f"{vp}.{i}", 2 + 9 * i, 0.5 * i, 0.0, 0.5 * i, 0.0, 2.0) for i in range(4)]
        known += [c.viewpoint for c in cands]
        obs = StepObservation("e0", "s", vp, 0.0, 0.0, step, cands, rng.normal(size=(36, img_dim)).astype(np.float32),
                              known_nodes=tuple(known))
        (action,) = agent.act([state], [obs])
        if isinstance(action, Move):
            vp = cands[action.candidate].viewpoint
        elif isinstance(action, Jump):
            vp = action.viewpoint
        else:
            return


def _check_against_flop_counter(roots, run) -> MACs:
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as fc, \
            PolicyCounter(roots, attention=True) as counter:
        run()
    got = counter.take()
    assert got.linear > 0 and got.norm > 0 and got.attention > 0
    assert fc.get_total_flops() == 2 * (got.linear + got.attention)
    return got


def test_reference_agent_macs_match_the_flop_counter():
    from avln.agent.adapter import ReferenceAgent
    from avln.agent.checkpoint import load_reference

    models = load_reference()
    agent = ReferenceAgent(models.agent)
    assert policy_modules(agent) == [models.agent]
    got = _check_against_flop_counter([models.agent], lambda: _drive(agent, models.agent.cfg.img_dim))
    # without the attention products: the count a run reports, a few MFLOP-scale MACs per decision
    with PolicyCounter([models.agent]) as counter:
        _drive(agent, models.agent.cfg.img_dim)
    plain = counter.take()
    assert plain.attention == 0 and (plain.linear, plain.norm) == (got.linear, got.norm)


def test_duet_agent_macs_match_the_flop_counter():
    from avln.duet.agent import DuetAgent, load_duet

    models = load_duet()
    agent = DuetAgent(models.agent)
    _check_against_flop_counter(policy_modules(agent), lambda: _drive(agent, models.agent.cfg.img_dim))


def test_continuous_policy_macs_match_the_flop_counter():
    from avln.continuous.agent import load_agent

    ce = load_agent()
    policy = ce.policy.requires_grad_(False)  # FlopCounterMode's module tracker wants no leaf inputs needing grad
    k, text = 3, torch.randint(1, 50, (1, 12))
    vis, geo = torch.randn(1, k, policy.cfg.visual_dim), torch.randn(1, k, 5)
    mask = torch.ones(1, k, dtype=torch.bool)

    def run() -> None:
        with torch.no_grad():
            state = policy.initial_state(1)
            for step in range(2):
                _, state = policy(text, state, vis, geo, mask, step)

    _check_against_flop_counter([policy], run)


def test_rules_of_the_count():
    lin, norm = nn.Linear(8, 5), nn.LayerNorm(5)
    x = torch.randn(3, 7, 8)
    assert module_macs(lin, (x,), lin(x)) == MACs(linear=3 * 7 * 8 * 5)
    y = torch.randn(3, 7, 5)
    assert module_macs(norm, (y,), norm(y)) == MACs(norm=2 * y.numel())
    conv = nn.Conv2d(4, 6, 3, groups=2)
    z = torch.randn(1, 4, 9, 9)
    out = conv(z)
    assert module_macs(conv, (z,), out) == MACs(linear=out.numel() * 2 * 9)
    assert module_macs(nn.GELU(), (y,), y) is None  # activations and embeddings cost nothing


def test_every_eval_row_reports_the_agents_macs(tiny_world, tiny_checkpoint):
    from avln.evaluation import EvalConfig, Evaluator, markdown_table

    with one_torch_thread():
        ev = Evaluator(EvalConfig(str(tiny_world), split="val_unseen", methods=("base", "kext"), limit=3,
                                  checkpoint=str(tiny_checkpoint)), progress=False)
        report = ev.run()
    for r in report["results"]:
        assert r["GMACs_agent"] > 0 and r["GMACs_total"] == pytest.approx(r["GMACs"] + r["GMACs_agent"])
        eps = report["episodes"][r["label"]]
        assert r["GMACs_agent"] == pytest.approx(np.mean([e["macs_agent"] for e in eps]) / 1e9)
    header = markdown_table(report).splitlines()[0]
    assert "| encoder GMACs | agent GMACs | total GMACs |" in header
