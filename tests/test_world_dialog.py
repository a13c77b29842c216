"""CVDN-style dialog games on the embedded world (avln.world.dialog): deterministic from the world seed,
every path a shortest path into the target room, read back by the NDH loader; GP on a hand-built graph;
what the reference agent reads of a long dialog."""

from __future__ import annotations

import json
import math

import pytest


from avln.cli import main as cli_main
from avln.datasets import dialog_text, load_dataset
from avln.graph import load_graph, parse_connectivity
from avln.world.dialog import DialogConfig, generate_games, generated_ndh_items, ndh_instances, write_ndh


@pytest.fixture(scope="module")
def written(tiny_world_copy) -> dict:
    assert cli_main(["world", "tasks", "--world", str(tiny_world_copy), "--kind", "cvdn"]) == 0
    return {s: json.loads((tiny_world_copy / "cvdn" / f"NDH_{s}.json").read_text())
            for s in ("train", "val_seen", "val_unseen")}


def test_games_are_deterministic_from_the_world_seed(tiny_world_copy, written):
    first = (tiny_world_copy / "cvdn" / "NDH_val_unseen.json").read_bytes()
    write_ndh(tiny_world_copy)
    assert (tiny_world_copy / "cvdn" / "NDH_val_unseen.json").read_bytes() == first
    again = generate_games(tiny_world_copy)
    rows = [r for g in again["val_unseen"] for r in ndh_instances(g, 0)]
    assert [r["dialog_history"] for r in rows] == [r["dialog_history"] for r in written["val_unseen"]]
    # another salt draws other games (extra training data)
    extra = generated_ndh_items(tiny_world_copy, 3, salt=7)
    assert extra and {it.path for it in extra} != {tuple(r["planner_path"]) for r in written["train"]}


def test_every_path_is_a_shortest_path_into_the_target_room(tiny_world_copy, written):
    meta = json.loads((tiny_world_copy / "world.json").read_text())
    assert all(written[s] for s in written)
    for split, rows in written.items():
        houses = meta["splits"]["val_unseen" if split == "val_unseen" else "train"]
        for r in rows:
            assert r["scan"] in houses
            g = load_graph(tiny_world_copy / "connectivity", r["scan"])
            region = set(r["end_panos"])
            player, planner = r["player_path"], r["planner_path"]
            for path in (player, planner):
                assert math.isclose(g.path_length(path), g.distance(path[0], path[-1]), abs_tol=1e-6)
            assert player[0] == planner[0] == r["start_pano"]["pano"] == r["nav_history"][-1]
            assert player[: len(planner)] == planner and player[-1] in region and not region & set(player[:-1])
            # the whole game's path (walked so far + what is left) is a shortest path too
            game = r["nav_history"][:-1] + player
            assert math.isclose(g.path_length(game), g.distance(game[0], game[-1]), abs_tol=1e-6)
            turns = r["dialog_history"]
            assert len(turns) == 2 * (r["inst_idx"] + 1) and [t["role"] for t in turns[:2]] == ["navigator", "oracle"]
            assert turns[-1]["nav_idx"] == len(r["nav_history"]) - 1


def test_val_seen_games_are_not_train_games(written):
    pairs = lambda rows: {(r["scan"], r["nav_history"][0], tuple(r["end_panos"])) for r in rows}  # noqa: E731
    assert not pairs(written["train"]) & pairs(written["val_seen"])


def test_the_ndh_loader_reads_the_generated_files(tiny_world_copy, written):
    for split, rows in written.items():
        items = load_dataset("cvdn", split, tiny_world_copy, validate=True)
        assert len(items) == len(rows)
        for it, r in zip(items, rows):
            assert it.path == tuple(r["planner_path"]) and it.extra["end_panos"] == tuple(r["end_panos"])
            assert it.extra["player_path"] == tuple(r["player_path"]) and it.heading == r["start_pano"]["heading"]
            assert it.instruction == dialog_text(r["target"], r["dialog_history"])
    ids = [it.instr_id for s in written for it in load_dataset("cvdn", s, tiny_world_copy)]
    assert len(ids) == len(set(ids))  # game indices are unique across splits


def _line(n: int, step: float = 2.0):
    ids = [f"v{i}" for i in range(n)]
    conn = [{"image_id": v, "pose": [1, 0, 0, step * i, 0, 1, 0, 0, 0, 0, 1, 1.5, 0, 0, 0, 1], "included": True,
             "unobstructed": [abs(i - j) == 1 for j in range(n)], "height": 1.5} for i, v in enumerate(ids)]
    return parse_connectivity("line", conn)


def test_goal_progress_is_negative_when_moving_away():
    from avln.datasets import NavItem
    from avln.tasks import task_for

    g = _line(6)  # v0 - v1 - ... - v5, 2 m apart; the target room is {v4, v5}
    item = NavItem("0_0", "line", "0_0", ("v2", "v3", "v4"), 0.0, "target: kitchen.", None, dataset="cvdn",
                   goal="v4", extra={"end_panos": ("v4", "v5")})
    task = task_for("cvdn")
    away = task.metrics(g, ["v2", "v1", "v0"], item)
    assert away["GP"] == pytest.approx(-4.0) and away["SR"] == 0.0
    towards = task.metrics(g, ["v2", "v3", "v4", "v5"], item)
    assert towards["GP"] == pytest.approx(4.0) and towards["SR"] == 1.0
    assert task.metrics(g, ["v2"], item)["GP"] == 0.0 and task.max_steps == 30


def test_a_long_dialog_keeps_its_newest_turns():
    from avln.agent.dialog import dialog_ids
    from avln.text import Tokenizer

    turns = [("navigator", "which way now?"), ("oracle", "turn left"), ("navigator", "which way now?"),
             ("oracle", "go into the hall")]
    text = dialog_text("kitchen", [{"role": r, "message": m} for r, m in turns])
    tok = Tokenizer.build([text], min_count=1)
    # short enough: exactly the dataset's text
    assert dialog_ids(tok, "kitchen", turns, 80) == tok.encode(text, 80)
    ids = dialog_ids(tok, "kitchen", turns, 16)
    words = tok.decode(ids).split()
    assert words[:3] == ["target", ":", "kitchen"] and words[-4:] == ["go", "into", "the", "hall"]
    assert "left" not in words and len(ids) <= 16  # the oldest answer went, whole


def test_dialog_config_bounds_the_games(tiny_world_copy):
    cfg = DialogConfig(train_per_house=2, val_seen_per_house=1, val_unseen_per_house=2, lookahead=(1, 1))
    games = generate_games(tiny_world_copy, cfg)
    for g in games["train"] + games["val_unseen"]:
        assert len(g.exchanges) == len(g.path) - 1  # one step per answer
        assert len(g.path) - 1 >= cfg.min_steps


@pytest.mark.parametrize("task", ["cvdn", "r2r_back"])
def test_finetune_grows_the_agent_and_ships_it_agent_only(tiny_world_copy, written, tmp_path, task):
    from tiny_setup import untrained_checkpoint

    from avln.agent.checkpoint import load_reference

    init = untrained_checkpoint(tiny_world_copy, tmp_path / "ref.pt")
    out = tmp_path / "run"
    assert cli_main(["train", "finetune", "--task", task, "--world", str(tiny_world_copy), "--init", str(init),
                     "--out", str(out), "--teacher-iters", "2", "--mixed-iters", "1", "--aug-paths", "1",
                     "--agent-batch-size", "4", "--eval-every", "100", "--eval-items", "4"]) == 0
    tuned = load_reference(out / f"reference_{task}.pt")  # the ViT comes from --init, checked by fingerprint
    base = load_reference(init)
    assert tuned.agent.cfg.max_history == 30 and base.agent.cfg.max_history == 16
    assert (len(tuned.agent.tokenizer) > len(base.agent.tokenizer)) == (task == "cvdn")  # dialog words added
    card = json.loads((out / f"reference_{task}.json").read_text())
    paired = card["paired_vs_base"]["val_unseen"]
    assert paired["n"] == len(load_dataset(task, "val_unseen", tiny_world_copy))
    assert ("GP" in paired) == (task == "cvdn") and paired["SR"]["difference"]["n"] == paired["n"]
    assert (out / f"reference_{task}.pt").stat().st_size < (init.stat().st_size)
