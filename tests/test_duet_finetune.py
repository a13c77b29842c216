"""The DUET-like agent's task fine-tune (avln.duet.finetune, issue 21): one teacher goal for both agents'
teachers, revisits behind a flag (R2R-Back's way back; off is the shipped rule, exactly), a task-aware DUET
trainer, growing the policy without changing what it computes, dialogs read at inference as in training,
agent-only checkpoints loadable by bare name, and ``avln train duet-finetune`` end to end on a tiny world."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from avln.duet.agent import DuetAgent, load_duet, node_action, save_duet, save_duet_agent_only
from avln.duet.finetune import allow_revisits, extend_steps
from avln.duet.map import TopoMap, expert_node
from avln.duet.model import DuetConfig, DuetPolicy, collate, make_step
from avln.episodes import GraphEnv
from avln.graph import DataError
from avln.interfaces import Move, Stop
from avln.tasks import STOP_ACTION, task_for
from avln.text import Tokenizer
from test_agent import grid_bank, write_grid_world
from test_duet import random_features, small_cfg, tiny_policy
from test_harness import branch_graph

BACK = task_for("r2r_back")


def back_item(path=("a", "b", "c", "b", "a"), midstop="c", scan="hand"):
    """An R2R-Back item: out to ``midstop`` and back to the start."""
    return SimpleNamespace(instr_id="back_0", scan=scan, path=tuple(path), heading=0.0, instruction="go to the lamp",
                           goal=path[-1], midstop=midstop, obj_id=None, extra={}, dataset="r2r_back")


def region_item(region, start="a", task="cvdn", scan="hand", obj_id=None, dialog=None):
    extra = {"end_panos": list(region)}
    if dialog is not None:
        extra.update(dialog=dialog, target="lamp")
    return SimpleNamespace(instr_id=f"{task}_0", scan=scan, path=(start, region[0]), heading=0.0,
                           instruction="go to the lamp", goal=region[0], midstop=None, obj_id=obj_id, extra=extra,
                           dataset=task)


def walk(task, it, revisit: bool, graph=None):
    """The DUET map expert's walk of ``it`` (what teacher forcing follows): trajectory and actions."""
    env = GraphEnv(graphs={"hand": graph or branch_graph()})
    ep = env.reset(it, task.start(it))
    topo, feats = TopoMap(ep.viewpoint), random_features()
    while not ep.done:
        topo.observe(ep.viewpoint, feats("hand", ep.viewpoint), ep.candidates, ep.decisions)
        goal = task.teacher_goal(ep.graph, ep.viewpoint, it, ep.trajectory)
        env.step(ep, node_action(expert_node(topo, ep.graph, goal, revisit=revisit), ep.candidates))
    return ep


# ------------------------------------------------------------------ the teacher's goal


def test_teacher_goal_is_where_teacher_action_heads():
    g = branch_graph()
    back = back_item()
    assert BACK.teacher_goal(g, "a", back, ["a"]) == "c" and BACK.teacher_goal(g, "b", back, ["a", "b"]) == "c"
    assert BACK.teacher_goal(g, "c", back, ["a", "b", "c"]) == "a"  # the midstop reached: back to the start
    assert BACK.teacher_goal(g, "b", back, ["a", "b", "c", "b"]) == "a"
    assert BACK.teacher_goal(g, "a", back, ["a", "b", "c", "b", "a"]) is None
    cvdn, room = task_for("cvdn"), region_item(("d", "e"))
    assert cvdn.teacher_goal(g, "a", room) == "e" and cvdn.teacher_goal(g, "c", room) == "d"  # the nearest one
    assert cvdn.teacher_goal(g, "e", room) is None
    cases = [(BACK, back, v, t) for v, t in (("a", ["a"]), ("c", ["a", "b", "c"]), ("b", ["a", "b", "c", "b"]),
                                            ("a", ["a", "b", "c", "b", "a"]))]
    cases += [(cvdn, room, v, [v]) for v in "abcde"]
    for task, it, v, traj in cases:
        goal = task.teacher_goal(g, v, it, traj)
        cands = g.candidates(v)
        want = STOP_ACTION if goal is None else [c.viewpoint for c in cands].index(g.shortest_path(v, goal)[1])
        assert task.teacher_action(g, v, cands, it, traj) == want


# ------------------------------------------------------------------ revisits


def _map_after(walk_: str) -> tuple[TopoMap, list]:
    g, feats = branch_graph(), random_features()
    topo, steps = TopoMap(walk_[0]), []
    for i, v in enumerate(walk_):
        topo.observe(v, feats("hand", v), g.candidates(v), i)
        steps.append(make_step(topo, feats("hand", v), g.candidates(v), 0.3))
    return topo, steps


def test_revisit_opens_visited_nodes_with_duets_fusion_and_changes_nothing_else():
    """At b after a -> b -> c -> b: off, only STOP and the frontier (e a candidate, d not) are actions; on,
    the visited candidates a and c get their local scores, the current node b stays masked, and every other
    column, the branches and the gate are bit-identical."""
    topo, steps = _map_after("abcb")
    off = tiny_policy(3)
    on = allow_revisits(off)
    assert not off.cfg.revisit and on.cfg.revisit and DuetConfig().revisit is False
    lang, pad = off.encode_ids([off.tokenizer.encode("go to the lamp")])
    step, row = steps[-1], 0
    with torch.no_grad():
        enc = off.encode_language(lang, pad)
        a, b = off(enc, pad, collate([step])), on(enc, pad, collate([step]))
    assert torch.equal(a.local, b.local) and torch.equal(a.gate, b.gate)
    col = {v: 1 + i for i, v in enumerate(step.node_ids)}
    opened = [col["a"], col["c"]]
    keep = [c for c in range(a.fused.shape[1]) if c not in opened]
    assert torch.equal(a.fused[:, keep], b.fused[:, keep]) and torch.equal(a.global_[:, keep], b.global_[:, keep])
    assert torch.isinf(a.fused[row, opened]).all() and torch.isinf(b.fused[row, col["b"]])
    cands = [c.viewpoint for c in branch_graph().candidates("b")]
    w, G, L = float(b.gate[row]), b.global_[row], b.local[row]
    for v in "ac":
        torch.testing.assert_close(b.fused[row, col[v]], w * G[col[v]] + (1 - w) * L[1 + cands.index(v)])
    back = L[1 + cands.index("a")] + L[1 + cands.index("c")]  # DUET's backtrack score: the visited candidates
    torch.testing.assert_close(b.fused[row, col["d"]], w * G[col["d"]] + (1 - w) * back)


def test_expert_walks_r2r_back_to_the_midstop_and_back_only_with_revisits():
    ep = walk(BACK, back_item(), revisit=True)
    assert ep.trajectory == ["a", "b", "c", "b", "a"] and isinstance(ep.actions[-1], Stop)
    assert all(isinstance(x, Move) for x in ep.actions[:-1])
    assert BACK.metrics(ep.graph, ep.trajectory, back_item())["SR"] == 1.0
    # DUET's rule (frontier nodes only) cannot walk back: it never returns to the start
    stuck = walk(BACK, back_item(), revisit=False)
    assert stuck.trajectory[:3] == ["a", "b", "c"] and stuck.trajectory[-1] != "a"
    assert BACK.metrics(stuck.graph, stuck.trajectory, back_item())["SR"] == 0.0


def test_expert_with_revisits_still_prefers_the_frontier_when_the_goal_is_unvisited():
    """Revisits open visited nodes to the expert only when its goal is visited; a region goal ahead is walked
    exactly as without them."""
    cvdn, room = task_for("cvdn"), region_item(("d",))
    assert walk(cvdn, room, revisit=True).trajectory == walk(cvdn, room, revisit=False).trajectory == list("abcd")


# ------------------------------------------------------------------ the task-aware trainer


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    conn = write_grid_world(tmp_path_factory.mktemp("ft_grid"))
    return conn, grid_bank(conn)


def test_duet_trainer_teaches_each_item_its_own_task(grid):
    """Under a multi-task config each item gets its own task's start, step limit and teacher: the R2R-Back
    item is walked to its midstop and back (revisiting), the REVERIE item into its goal set; both losses run
    with a revisiting policy."""
    from avln.duet.train import DuetTrainer, _Rollout, build_duet

    conn, bank = grid
    items = [back_item(("v00", "v01", "v02", "v01", "v00"), "v02", scan="grid"),
             region_item(("v22", "v21"), start="v00", task="reverie", scan="grid", obj_id=3)]
    cfg = small_cfg(task="r2r_back,reverie")
    agent = allow_revisits(build_duet(items, cfg, int(bank.data.shape[-1])))
    trainer = DuetTrainer(agent, items, conn, bank, cfg)
    assert [trainer.task_of(it).name for it in items] == ["r2r_back", "reverie"] and trainer.max_steps == 30
    walked = []
    for it, limit in zip(items, (30, 15)):
        r = _Rollout(trainer.env, it, trainer.task_of(it))
        assert r.ep.start.max_steps == limit
        while not r.done:
            step = trainer._observe(r, augment=False)
            g_col, l_col, node = trainer._targets(r, step)
            assert (g_col == 0) == (l_col == 0) == (node is None)
            if node is None:
                break
            assert r.ep.candidates[l_col - 1].viewpoint == node == step.node_ids[g_col - 1]  # both branches agree
            trainer.env.step(r.ep, node_action(node, r.ep.candidates))
        assert r.task.metrics(r.ep.graph, r.ep.trajectory, it)["SR"] == 1.0
        walked.append(r.ep.trajectory)
    assert walked[0] == ["v00", "v01", "v02", "v01", "v00"] and walked[1][-1] == "v21"  # v21: the nearer one
    agent.train()
    loss, n = trainer.teacher_terms(items)
    assert torch.isfinite(loss) and n > len(items)
    student, count = trainer.student_terms(items)
    assert torch.isfinite(student) and count >= len(items)


# ------------------------------------------------------------------ growing the policy


def test_extend_steps_leaves_every_output_bit_identical():
    """A policy with a 4-row visit-step table, grown to 10 rows, on a walk whose visit steps pass 4: the
    inputs differ (steps no longer clamp at 3) and every output is the same, bit for bit."""
    torch.manual_seed(0)
    tok = Tokenizer.build(["go to the lamp and stop"], min_count=1)
    small = DuetPolicy(DuetConfig(vocab_size=len(tok), img_dim=8, hidden=16, heads=2, lang_layers=1, local_layers=1,
                                  global_layers=1, max_steps=4), tok).eval()
    grown = extend_steps(small, 10)
    assert grown.cfg.max_steps == 10 and grown.step_embed.weight.shape[0] == 10
    g, feats = branch_graph(), random_features()
    topo, old, new = TopoMap("a"), [], []
    for i, v in enumerate("abcdcbe"):
        topo.observe(v, feats("hand", v), g.candidates(v), i)
        old.append(make_step(topo, feats("hand", v), g.candidates(v), 0.1, max_steps=4))
        new.append(make_step(topo, feats("hand", v), g.candidates(v), 0.1, max_steps=10))
    assert old[-1].node_step.max() == 3 and new[-1].node_step.max() > 3
    lang, pad = small.encode_ids([tok.encode("go to the lamp")] * len(old))
    with torch.no_grad():
        a = small(small.encode_language(lang, pad), pad, collate(old))
        b = grown(grown.encode_language(lang, pad), pad, collate(new))
    for name in ("fused", "global_", "local", "gate"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(ValueError, match="shrinking"):
        extend_steps(grown, 5)


def test_extend_vocabulary_grows_the_duet_policy_with_unk_rows():
    from avln.agent.history import extend_vocabulary
    from avln.text import UNK_ID

    policy = tiny_policy(1)
    grown, added = extend_vocabulary(policy, ["navigator: where is the sofa", "oracle: where is the sofa"])
    assert isinstance(grown, DuetPolicy) and added == 4 and grown.cfg.vocab_size == policy.cfg.vocab_size + 4  # ":" too
    text = "go to the sofa where the lamp is"
    new_ids = grown.tokenizer.encode(text, 20)
    old_ids = policy.tokenizer.encode(text, 20)
    assert new_ids != old_ids and UNK_ID in old_ids
    with torch.no_grad():
        a = policy.encode_language(*policy.encode_ids([old_ids]))
        b = grown.encode_language(*grown.encode_ids([new_ids]))
    assert torch.equal(a, b)  # new words read as the UNK they were


def test_duet_agent_reads_dialogs_as_training_does_and_r2r_as_before():
    from avln.agent.dialog import item_ids

    torch.manual_seed(0)
    words = "go to the lamp navigator oracle where is it turn left and stop".split()
    tok = Tokenizer.build([" ".join(words)], min_count=1)
    policy = DuetPolicy(DuetConfig(vocab_size=len(tok), img_dim=8, hidden=16, heads=2, lang_layers=1, local_layers=1,
                                   global_layers=1, max_instr_len=12), tok).eval()
    dialog = [("navigator", "where is it"), ("oracle", "turn left"), ("navigator", "where"), ("oracle", "go to the lamp")]
    it = region_item(("d",), dialog=dialog)
    it.instruction = "lamp navigator: where is it oracle: turn left navigator: where oracle: go to the lamp"
    r2r = SimpleNamespace(**{**vars(it), "extra": {}, "instruction": "go to the lamp and stop", "instr_id": "r2r_0"})
    starts = [task_for("cvdn").start(it), task_for("r2r").start(r2r)]
    states = DuetAgent(policy).start(starts)
    want = item_ids(tok, it, 12)
    assert want != tok.encode(starts[0].text, 12)  # the newest turns kept, not the text's first words
    for s, ids in zip(states, (want, tok.encode("go to the lamp and stop", 12))):
        with torch.no_grad():
            expect = policy.encode_language(*policy.encode_ids([ids]))
        assert torch.equal(s.lang, expect)


# ------------------------------------------------------------------ agent-only checkpoints


def _tiny_vit(seed: int):
    from avln.agent.checkpoint import round_to_fp16_
    from avln.models.vit import ViTConfig, VisionTransformer

    torch.manual_seed(seed)
    return round_to_fp16_(VisionTransformer(ViTConfig(img_size=32, embed_dim=16, depth=2, num_heads=2))).eval()


def test_agent_only_checkpoint_round_trips_with_the_base_vit_and_by_bare_name(tmp_path, monkeypatch):
    from avln.agent import checkpoint as ref_ckpt
    from avln.agent.checkpoint import round_to_fp16_

    vit, policy = _tiny_vit(0), tiny_policy(2)
    base = save_duet(tmp_path / "base.pt", vit, policy, {"note": "base"})
    tuned = round_to_fp16_(allow_revisits(extend_steps(policy, 31)))
    path = save_duet_agent_only(tmp_path / "tuned.pt", tuned, vit, {"tasks": ["r2r_back"]}, vit_from=str(base))
    assert path.stat().st_size < base.stat().st_size
    models = load_duet(path)
    assert models.meta["tasks"] == ["r2r_back"] and models.agent.cfg.revisit and models.agent.cfg.max_steps == 31
    assert all(torch.equal(a, b) for a, b in zip(models.agent.state_dict().values(), tuned.state_dict().values()))
    x = torch.randn(1, 3, 32, 32)
    assert torch.equal(models.vit.forward_features(x), vit.forward_features(x))
    # a bare name is a file in avln/checkpoints (here: tmp_path), as `avln eval --checkpoint duet_tasks` passes it
    monkeypatch.setattr(ref_ckpt, "default_checkpoint_path", lambda: tmp_path / "reference.pt")
    monkeypatch.chdir(tmp_path.parent)
    assert load_duet("tuned").agent.cfg.revisit
    # trained on another ViT's features: refused
    other = save_duet_agent_only(tmp_path / "other.pt", tuned, _tiny_vit(1), vit_from=str(base))
    with pytest.raises(DataError, match="another ViT"):
        load_duet(other)


# ------------------------------------------------------------------ the command


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    from tiny_setup import build_tiny_world, untrained_checkpoint

    from avln.agent.checkpoint import load_reference
    from avln.cli import main
    from avln.datasets import load_dataset

    root = tmp_path_factory.mktemp("duet_ft_world")
    world = build_tiny_world(root / "w")
    assert main(["world", "tasks", "--world", str(world), "--kind", "cvdn"]) == 0
    ref = load_reference(untrained_checkpoint(world, root / "ref.pt"))
    tok = Tokenizer.build([i.instruction for i in load_dataset("r2r", "train", world)], min_count=1)
    torch.manual_seed(0)
    policy = DuetPolicy(DuetConfig(vocab_size=len(tok), img_dim=192, hidden=32, heads=2, lang_layers=1,
                                   local_layers=1, global_layers=1), tok).eval()
    return world, save_duet(root / "duet.pt", ref.vit, policy, {"note": "untrained, for tests"}, fp16=False)


def test_avln_train_duet_finetune_ships_a_grown_agent_only_checkpoint(tiny_world, tmp_path):
    from avln.cli import main
    from avln.datasets import load_dataset

    world, init = tiny_world
    out = tmp_path / "run"
    assert main(["train", "duet-finetune", "--task", "r2r_back,cvdn", "--world", str(world), "--init", str(init),
                 "--out", str(out), "--name", "duet_tasks", "--teacher-iters", "2", "--mixed-iters", "1",
                 "--aug-paths", "1", "--agent-batch-size", "4", "--eval-every", "100", "--eval-items", "4",
                 "--feature-layers", "6", "--paired-items", "3", "--check-items", "1", "--threads", "1"]) == 0
    tuned, base = load_duet(out / "duet_tasks.pt"), load_duet(init)
    assert tuned.agent.cfg.revisit and tuned.agent.cfg.max_steps == 31 and base.agent.cfg.max_steps == 16
    assert len(tuned.agent.tokenizer) > len(base.agent.tokenizer)  # dialog words
    x = torch.randn(1, 3, 32, 32)
    assert torch.equal(tuned.vit.forward_features(x), base.vit.forward_features(x))  # the base file's ViT
    card = json.loads((out / "duet_tasks.json").read_text())
    assert card["trained_with"] == "avln train duet-finetune" and card["tasks"] == ["r2r_back", "cvdn"]
    assert set(card["paired_vs_base"]) == {f"{t}/{s}" for t in ("r2r_back", "cvdn") for s in ("val_seen", "val_unseen")}
    for key, row in card["paired_vs_base"].items():
        assert row["n"] == min(3, len(load_dataset(key.split("/")[0], key.split("/")[1], world)))
        assert ("GP" in row) == key.startswith("cvdn") and row["SR"]["difference"]["n"] == row["n"]
    assert set(card["check"]) == {"r2r_back", "cvdn"} and all(c["episodes"] == 1 for c in card["check"].values())
    assert "--checkpoint duet_tasks" in card["check"]["cvdn"]["command"]
    assert card["training_items_per_task"]["r2r_back"] > 0 and card["training_items_per_task"]["cvdn"] > 0
    assert (out / "duet_tasks.pt").stat().st_size < init.stat().st_size
    # the recorded check reproduces through avln eval on the saved file
    from avln.evaluation import EvalConfig, Evaluator, MethodParams

    ev = Evaluator(EvalConfig(str(world), dataset="cvdn", split="val_unseen", limit=1, agent="duet",
                              checkpoint=str(out / "duet_tasks.pt")), progress=False)
    assert ev.evaluate("base", MethodParams(), online=False)[0]["SR"] == pytest.approx(card["check"]["cvdn"]["SR"])


def test_paired_metrics_are_percent_except_gp_and_pair_the_episodes():
    from avln.paired import paired_difference, paired_metrics

    base = [{"SR": 1.0, "GP": 2.0}, {"SR": 0.0, "GP": 1.0}, {"SR": 0.0, "GP": 0.5}]
    tuned = [{"SR": 1.0, "GP": 3.0}, {"SR": 1.0, "GP": 1.0}, {"SR": 0.0, "GP": 2.0}]
    out = paired_metrics(base, tuned, ("SR", "GP"))
    assert out["SR"]["base"] == pytest.approx(100 / 3) and out["SR"]["finetuned"] == pytest.approx(200 / 3)
    assert out["GP"]["base"] == pytest.approx(3.5 / 3) and out["GP"]["difference"]["diff"] == pytest.approx(2.5 / 3)
    assert out["SR"]["difference"] == paired_difference([100, 0, 0], [100, 100, 0])
