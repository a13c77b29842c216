"""Growing the reference agent for 30-step tasks and dialog words leaves its decisions unchanged, the
R2R-Back teacher walks to the midstop before turning back, and agent-only checkpoints round-trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from avln.agent.checkpoint import load_reference
from avln.agent.history import extend_history, extend_position_rows, extend_vocabulary
from avln.agent.model import collate_steps, make_step_input
from avln.geometry import Candidate


def _episode(steps: int, dim: int, seed: int = 0):
    """A synthetic episode: ``steps`` history entries and the current panorama with 3 candidates."""
    rng = np.random.default_rng(seed)
    pano = rng.standard_normal((36, dim)).astype(np.float32)
    pano[20:30] = 0.0  # some views masked, as k-extension delivers them
    cands = [Candidate(f"v{i}", 12 + 4 * i, 0.5 * i, 0.0, 0.01, 0.0, 2.0) for i in range(3)]
    hist = rng.standard_normal((steps, dim)).astype(np.float32)
    angle = rng.standard_normal((steps, 4)).astype(np.float32)
    return make_step_input(pano, cands, 0.3, 0.0, hist, angle, {"v1"})


def _logits(agent, step, text="walk past the sofa and stop in the kitchen"):
    ids = agent.tokenizer.encode(text, agent.cfg.max_instr_len)
    tok, pad = agent.encode_ids([ids])
    with torch.no_grad():
        return agent(agent.encode_language(tok, pad), pad, collate_steps([step], [0]))


@pytest.fixture(scope="module")
def shipped():
    return load_reference().agent.eval()


def test_extended_history_gives_bit_identical_logits_on_r2r_and_beyond(shipped):
    grown = extend_history(shipped, 30).eval()
    assert grown.cfg.max_history == 30 and grown.hist_pos.weight.shape[0] == 31
    for steps in (0, 1, 15):  # an R2R episode's whole range
        step = _episode(steps, shipped.cfg.img_dim, seed=steps)
        assert torch.equal(_logits(shipped, step), _logits(grown, step))
    # past 16 the new rows are copies of row 16, which is what the clamp used: still identical
    step = _episode(25, shipped.cfg.img_dim, seed=25)
    assert torch.equal(_logits(shipped, step), _logits(grown, step))
    # and the rows are separate parameters a fine-tune can move apart
    with torch.no_grad():
        grown.hist_pos.weight[20] += 1.0
    assert not torch.equal(_logits(shipped, step), _logits(grown, step))
    assert torch.equal(_logits(shipped, _episode(15, shipped.cfg.img_dim, 15)),
                       _logits(grown, _episode(15, shipped.cfg.img_dim, 15)))


def test_position_rows_only_grow():
    w = torch.arange(6.0).reshape(3, 2)
    assert torch.equal(extend_position_rows(w, 5)[3:], w[-1:].expand(2, -1))
    with pytest.raises(ValueError):
        extend_position_rows(w, 2)


def test_extended_vocabulary_keeps_old_words_and_reads_new_ones_as_unk_did(shipped):
    texts = ["navigator: which way now? oracle: walk into the kitchen"] * 2
    grown, added = extend_vocabulary(shipped, texts)
    assert added >= 3 and len(grown.tokenizer) == len(shipped.tokenizer) + added
    assert grown.tokenizer.words[: len(shipped.tokenizer)] == shipped.tokenizer.words
    step = _episode(4, shipped.cfg.img_dim)
    # a new word encodes to its own id, but its embedding is UNK's, so the agent decides as before
    assert torch.equal(_logits(shipped, step, texts[0]), _logits(grown.eval(), step, texts[0]))
    assert extend_vocabulary(grown, texts)[1] == 0


def test_r2r_back_teacher_walks_to_the_midstop_then_back():
    from avln.datasets import NavItem, to_back
    from avln.graph import parse_connectivity
    from avln.tasks import STOP_ACTION, task_for

    # a line a - b - c, 2 m apart
    ids = ["a", "b", "c"]
    conn = [{"image_id": v, "pose": [1, 0, 0, 2.0 * i, 0, 1, 0, 0, 0, 0, 1, 1.5, 0, 0, 0, 1], "included": True,
             "unobstructed": [abs(i - j) == 1 for j in range(3)], "height": 1.5} for i, v in enumerate(ids)]
    g = parse_connectivity("s", conn)
    item = to_back(NavItem("0_0", "s", 0, ("a", "b", "c"), 0.0, "go", 4.0, goal="c"))
    task = task_for("r2r_back")
    nxt = lambda vp, traj: task.teacher_action(g, vp, g.candidates(vp), item, traj)  # noqa: E731
    at = lambda vp, i: g.candidates(vp)[i].viewpoint if i != STOP_ACTION else "STOP"  # noqa: E731
    assert at("a", nxt("a", ["a"])) == "b"
    assert at("b", nxt("b", ["a", "b"])) == "c"  # the start is the goal, but the midstop comes first
    assert at("c", nxt("c", ["a", "b", "c"])) == "b"
    assert at("b", nxt("b", ["a", "b", "c", "b"])) == "a"
    assert nxt("a", ["a", "b", "c", "b", "a"]) == STOP_ACTION
    assert task.max_steps == 30 and math.isclose(task.metrics(g, ["a", "b", "c", "b", "a"], item)["SR"], 1.0)


def test_agent_only_checkpoint_round_trips_with_the_shipped_vit(shipped, tmp_path):
    from avln.agent.checkpoint import save_agent_only

    base = load_reference()
    grown = extend_history(base.agent, 30)
    path = save_agent_only(tmp_path / "ft.pt", grown, base.vit, {"task": "r2r_back"})
    back = load_reference(path)
    assert back.agent.cfg.max_history == 30 and back.meta["task"] == "r2r_back"
    step = _episode(20, shipped.cfg.img_dim)
    assert torch.equal(_logits(back.agent, step), _logits(shipped, step))  # fp16 rows of an fp16 agent
    from avln.agent.checkpoint import default_checkpoint_path

    assert path.stat().st_size < 0.3 * default_checkpoint_path().stat().st_size  # the ViT is not repeated
