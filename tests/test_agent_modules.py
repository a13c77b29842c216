"""Module layout of agent training, the tokenizer's home and ``python -m avln``: the split modules' entry
points work, the old import paths (``avln.agent.train``, ``avln.agent.tokenizer``) still resolve to the same
objects, and ``avln.continuous`` stands without ``avln.agent``."""

from __future__ import annotations

import importlib
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from avln.agent import cli_args, data_parallel, episode, perturb, pipeline, rollouts, train, train_config, trainer
from test_agent import grid_bank, grid_items, write_grid_world

SPLIT = {
    train_config: ["AgentTrainConfig", "Readout"],
    perturb: ["perturb_panorama"],
    episode: ["Episode"],
    trainer: ["Trainer", "build_agent", "lr_at", "train_loop"],
    rollouts: ["evaluate", "rollouts"],
    data_parallel: ["GradientSum", "train_data_parallel"],
    pipeline: ["train_agent", "ensure_features", "with_agent_worlds", "training_items", "world_viewpoints",
               "run", "run_all"],
    cli_args: ["DEFAULT_RUN", "add_arguments", "add_all_arguments", "agent_config_from_args", "feature_layers"],
}


def test_old_train_module_re_exports_the_split_modules_objects():
    for module, names in SPLIT.items():
        for name in names:
            assert getattr(train, name) is getattr(module, name), f"avln.agent.train.{name}"
    assert sorted(train.__all__) == sorted(n for names in SPLIT.values() for n in names)


def test_train_subcommands_resolve_to_the_split_modules():
    from avln.cli import build_parser
    from avln.commands.train import SUBCOMMANDS

    for _, adder, runner in SUBCOMMANDS.values():
        for spec in (adder, runner):
            module, name = spec.split(":")
            assert callable(getattr(importlib.import_module(module), name)), spec
    args = build_parser().parse_args(["train", "agent", "--procs", "2", "--feature-layers", "4,6"])
    cfg = cli_args.agent_config_from_args(args)
    assert cfg.procs == 2 and cli_args.feature_layers(args) == (4, 6) and args.out == cli_args.DEFAULT_RUN


def test_split_entry_points_train_and_validate_a_tiny_agent(tmp_path: Path):
    """pipeline.train_agent (teacher + mixed forcing, in-loop validation) and rollouts.evaluate on a grid
    world; the same seed gives bit-identical weights twice."""
    conn = write_grid_world(tmp_path)
    bank, items = grid_bank(conn), grid_items(24)
    val = {"val_seen": grid_items(6, seed=1)}
    cfg = train_config.AgentTrainConfig(hidden=32, heads=2, xmodal_layers=1, lang_layers=1, min_word_count=1,
                                        batch_size=4, teacher_iters=2, mixed_iters=2, warmup=1, eval_every=2,
                                        eval_items=4, seed=1)
    runs = [pipeline.train_agent(items, conn, bank, cfg, val) for _ in range(2)]
    (agent, summary), (again, _) = runs
    assert [e["iter"] for e in summary["log"]] == [2, 4] and np.isfinite(summary["final_loss"])
    assert all(torch.equal(a, b) for a, b in zip(agent.state_dict().values(), again.state_dict().values()))
    eps = rollouts.rollouts(agent, val["val_seen"], conn, bank, batch_size=4)
    assert len(eps) == 6 and all(r.actions[-1] == "stop" or len(r.actions) == 15 for r in eps)
    metrics = rollouts.evaluate(agent, val["val_seen"], conn, bank, batch_size=4)
    assert metrics["n"] == 6 and metrics["SR"] == np.mean([r.metrics["SR"] for r in eps])


def test_tokenizer_lives_in_avln_text_and_old_pickles_still_load():
    import avln.agent.tokenizer as old
    from avln.text import Tokenizer

    assert old.Tokenizer is Tokenizer and old.PAD_ID == 0
    tok = Tokenizer.build(["walk to the door", "walk past the door"], min_count=1)
    blob = pickle.dumps(tok, protocol=2)  # GLOBAL opcode: the class by "module\nname\n"
    assert b"avln.text\nTokenizer\n" in blob
    restored = pickle.loads(blob.replace(b"avln.text\nTokenizer\n", b"avln.agent.tokenizer\nTokenizer\n"))
    assert restored.words == tok.words and restored.encode("walk to the door") == tok.encode("walk to the door")


def test_shipped_checkpoints_load_with_the_moved_tokenizer():
    from avln.agent.checkpoint import load_reference
    from avln.continuous.agent import load_agent

    ref = load_reference()
    assert len(ref.agent.tokenizer) > 4 and ref.agent.tokenizer.encode("go")[0] == 2  # CLS
    ce = load_agent()
    assert len(ce.tokenizer) > 4 and type(ce.tokenizer) is type(ref.agent.tokenizer)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_continuous_package_does_not_import_the_discrete_agent():
    res = _run("import importlib, pkgutil, sys, avln.continuous as c\n"
               "for m in pkgutil.iter_modules(c.__path__): importlib.import_module('avln.continuous.' + m.name)\n"
               "print(sorted(m for m in sys.modules if m.startswith('avln.agent')))")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_python_dash_m_avln_runs_the_cli():
    res = subprocess.run([sys.executable, "-m", "avln", "--help"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "usage: avln" in res.stdout and "train" in res.stdout
