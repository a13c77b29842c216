"""Dataset loaders on the real annotations and on small hand-written files (embedded-world layout, errors)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from avln.datasets import (
    DATA_DIR_ENV,
    RETURN_PHRASE,
    NavItem,
    back_path,
    default_data_dir,
    last_sentence,
    load_dataset,
)
from avln.graph import DataError


def _data_dir() -> Path:
    env = os.environ.get("AVLN_DATA_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA = _data_dir()
needs_data = pytest.mark.skipif(not (DATA / "r2r").is_dir(), reason=f"no R2R data at {DATA}")
needs_reverie = pytest.mark.skipif(not (DATA / "reverie").is_dir(), reason=f"no REVERIE data at {DATA}")


# ------------------------------------------------------------------ a tiny world in the shared layout


def _viewpoint(vid: str, xyz: tuple[float, float, float], unobstructed: list[bool]) -> dict:
    pose = [1.0, 0, 0, xyz[0], 0, 1.0, 0, xyz[1], 0, 0, 1.0, xyz[2], 0, 0, 0, 1.0]
    return {"image_id": vid, "pose": pose, "included": True, "visible": unobstructed,
            "unobstructed": unobstructed, "height": 1.5}


def write_world(root: Path, items: list[dict] | None = None, split: str = "train") -> Path:
    """Three viewpoints a, b, c in a line along +y (2 m apart) in scan 'tiny', plus R2R_<split>.json."""
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "r2r").mkdir(exist_ok=True)
    conn = [
        _viewpoint("a", (0.0, 0.0, 1.5), [False, True, False]),
        _viewpoint("b", (0.0, 2.0, 1.5), [True, False, True]),
        _viewpoint("c", (0.0, 4.0, 1.5), [False, True, False]),
    ]
    (root / "connectivity" / "tiny_connectivity.json").write_text(json.dumps(conn))
    (root / "connectivity" / "scans.txt").write_text("tiny\n")
    if items is None:
        items = [
            {"distance": 4.0, "scan": "tiny", "path_id": 7, "path": ["a", "b", "c"], "heading": 0.0,
             "instructions": ["Walk forward. Stop at the end. ", "Go straight ahead and wait."]},
            {"distance": 2.0, "scan": "tiny", "path_id": 8, "path": ["c", "b"], "heading": 3.14,
             "instructions": ["Take one step back!  Then stop."]},
        ]
    (root / "r2r" / f"R2R_{split}.json").write_text(json.dumps(items))
    return root


# ------------------------------------------------------------------ real data


@needs_data
@pytest.mark.parametrize(
    "split,paths,instructions",
    [("train", 4675, 14039), ("val_seen", 340, 1021), ("val_unseen", 783, 2349), ("test", 1391, 4173)],
)
def test_r2r_counts(split, paths, instructions):
    items = load_dataset("r2r", split, DATA)
    assert len(items) == instructions
    assert len({it.path_id for it in items}) == paths
    assert len({it.instr_id for it in items}) == instructions


@needs_data
def test_r2r_item_fields():
    items = load_dataset("r2r", "val_unseen", DATA, validate=True)
    first = items[0]
    assert isinstance(first, NavItem)
    assert (first.instr_id, first.scan, first.path_id) == ("4332_0", "8194nk5LbLH", 4332)
    assert first.path[0] == "c9e8dc09263e4d0da77d16de0ecddd39" and len(first.path) == 4
    assert first.heading == pytest.approx(4.055) and first.distance == pytest.approx(10.86)
    assert first.instruction.startswith("Walk to the other end of the lobby")
    assert first.goal == first.path[-1] and first.midstop is None
    assert [it.instr_id for it in items[:3]] == ["4332_0", "4332_1", "4332_2"]
    assert [it.instr_index for it in items[:3]] == [0, 1, 2]
    assert all(it.split == "val_unseen" and it.dataset == "r2r" for it in items)


@needs_data
def test_r2r_test_split_has_no_goal():
    items = load_dataset("r2r", "test", DATA, validate=True)
    assert all(len(it.path) == 1 and it.goal is None and it.distance is None for it in items)
    assert items[0].instr_id == f"{items[0].path_id}_0"


@needs_reverie
@pytest.mark.parametrize("split,entries,instructions", [("val_seen", 515, 1423), ("val_unseen", 1328, 3521),
                                                        ("test", 2304, 6292)])
def test_reverie_counts(split, entries, instructions):
    items = load_dataset("reverie", split, DATA, validate=True)
    assert len(items) == instructions
    assert len({it.path_id for it in items}) == entries
    assert len({it.instr_id for it in items}) == instructions


@needs_reverie
def test_reverie_fields():
    raw = json.loads((DATA / "reverie" / "REVERIE_val_unseen.json").read_text())[0]
    items = [it for it in load_dataset("reverie", "val_unseen", DATA) if it.path_id == raw["id"]]
    assert [it.instr_id for it in items] == [f"{raw['id']}_{k}" for k in range(len(raw["instructions"]))]
    assert [it.instruction for it in items] == raw["instructions"]  # the short REVERIE ones, not instructions_l
    assert all(it.obj_id == raw["objId"] and it.path == tuple(raw["path"]) for it in items)
    assert items[0].extra["path_id"] == raw["path_id"]
    test = load_dataset("reverie", "test", DATA)
    assert all(it.obj_id is None and it.goal is None for it in test)


@needs_data
def test_r2r_last_on_real_data():
    full = load_dataset("r2r", "val_unseen", DATA)
    last = load_dataset("r2r_last", "val_unseen", DATA)
    assert len(last) == len(full)
    for a, b in zip(full, last):
        assert (b.instr_id, b.path, b.goal, b.dataset) == (a.instr_id, a.path, a.goal, "r2r_last")
        assert b.instruction and b.instruction in a.instruction
        tail = a.instruction[a.instruction.rindex(b.instruction) + len(b.instruction):]
        assert not re.search(r"\w", tail), a.instr_id  # nothing but punctuation / space after it
    assert last[1].instruction == "Turn left and wait near the couch."
    assert sum(a.instruction.strip() != b.instruction for a, b in zip(full, last)) > len(full) // 2


@needs_data
def test_r2r_back_on_real_data():
    full = load_dataset("r2r", "val_unseen", DATA)
    back = load_dataset("r2r_back", "val_unseen", DATA, validate=True)
    assert len(back) == len(full)
    for a, b in zip(full, back):
        n = len(a.path)
        assert len(b.path) == 2 * n - 1
        assert b.path[:n] == a.path and b.path[n - 1:] == a.path[::-1]
        assert b.goal == b.path[-1] == a.path[0] and b.midstop == a.goal
        assert b.instruction.startswith(a.instruction.rstrip()) and b.instruction.endswith(RETURN_PHRASE)
        assert b.distance == pytest.approx(2 * a.distance)
    with pytest.raises(DataError, match="test"):
        load_dataset("r2r_back", "test", DATA)


# ------------------------------------------------------------------ semantics on hand-written files


def test_last_sentence():
    assert last_sentence("Walk forward. Stop at the end. ") == "Stop at the end."
    assert last_sentence("Take one step back!  Then stop.") == "Then stop."
    assert last_sentence("Go up the stairs? Yes. wait there") == "wait there"
    assert last_sentence("no punctuation at all ") == "no punctuation at all"
    assert last_sentence("Turn left. . ") == "Turn left."


def test_back_path():
    assert back_path(["a"]) == ("a",)
    assert back_path(["a", "b"]) == ("a", "b", "a")
    assert back_path(("a", "b", "c")) == ("a", "b", "c", "b", "a")


def test_embedded_world_layout(tmp_path):
    root = write_world(tmp_path / "world")
    r2r = load_dataset("r2r", "train", root, validate=True)
    assert [it.instr_id for it in r2r] == ["7_0", "7_1", "8_0"]
    assert r2r[0].path == ("a", "b", "c") and r2r[0].goal == "c" and r2r[2].heading == pytest.approx(3.14)
    last = load_dataset("r2r_last", "train", root)
    assert [it.instruction for it in last] == ["Stop at the end.", "Go straight ahead and wait.", "Then stop."]
    back = load_dataset("r2r_back", "train", root, validate=True)
    assert back[0].path == ("a", "b", "c", "b", "a") and back[0].midstop == "c" and back[0].goal == "a"
    assert back[2].path == ("c", "b", "c") and back[2].distance == pytest.approx(4.0)
    assert back[1].instruction == f"Go straight ahead and wait. {RETURN_PHRASE}"


def test_default_data_dir(monkeypatch, tmp_path):
    monkeypatch.delenv(DATA_DIR_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert default_data_dir() == tmp_path.parent / "shared" / "data"
    root = write_world(tmp_path / "elsewhere")
    monkeypatch.setenv(DATA_DIR_ENV, str(root))
    assert default_data_dir() == root
    assert len(load_dataset("r2r", "train")) == 3


# ------------------------------------------------------------------ errors


def _items() -> list[dict]:
    return [
        {"distance": 4.0, "scan": "tiny", "path_id": 7, "path": ["a", "b", "c"], "heading": 0.0,
         "instructions": ["Walk."]},
        {"distance": 2.0, "scan": "tiny", "path_id": 8, "path": ["c", "b"], "heading": 0.0,
         "instructions": ["Back."]},
    ]


def test_missing_file(tmp_path):
    root = write_world(tmp_path)
    with pytest.raises(DataError, match=r"R2R_val_seen\.json"):
        load_dataset("r2r", "val_seen", root)
    with pytest.raises(DataError, match=r"REVERIE_val_seen\.json"):
        load_dataset("reverie", "val_seen", root)


def test_unknown_dataset_name(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset"):
        load_dataset("r4r", "train", write_world(tmp_path))


def test_bad_json(tmp_path):
    root = write_world(tmp_path)
    (root / "r2r" / "R2R_train.json").write_text('[{"scan": "tiny", ')
    with pytest.raises(DataError, match=r"R2R_train\.json.*not valid JSON"):
        load_dataset("r2r", "train", root)
    (root / "r2r" / "R2R_train.json").write_text('{"scan": "tiny"}')
    with pytest.raises(DataError, match="expected a JSON list"):
        load_dataset("r2r", "train", root)


def test_unknown_scan(tmp_path):
    items = _items()
    items[1]["scan"] = "nowhere"
    root = write_world(tmp_path, items)
    with pytest.raises(DataError) as err:
        load_dataset("r2r", "train", root)
    msg = str(err.value)
    assert "R2R_train.json" in msg and "item #1" in msg and "path_id 8" in msg and "nowhere" in msg


@pytest.mark.parametrize(
    "field,value",
    [("path", None), ("path", []), ("path", ["a", 3]), ("instructions", "Walk."), ("heading", "north"),
     ("path_id", None), ("scan", None)],
)
def test_malformed_item(tmp_path, field, value):
    items = _items()
    if value is None:
        del items[1][field]
    else:
        items[1][field] = value
    root = write_world(tmp_path, items)
    with pytest.raises(DataError) as err:
        load_dataset("r2r_last", "train", root)
    msg = str(err.value)
    assert "R2R_train.json" in msg and "malformed item #1" in msg


def test_item_not_an_object(tmp_path):
    root = write_world(tmp_path, [_items()[0], ["a", "b"]])
    with pytest.raises(DataError, match=r"malformed item #1"):
        load_dataset("r2r", "train", root)


def test_viewpoint_not_in_graph_only_when_validating(tmp_path):
    items = _items()
    items[1]["path"] = ["c", "zzz"]
    root = write_world(tmp_path, items)
    assert len(load_dataset("r2r", "train", root)) == 2
    with pytest.raises(DataError) as err:
        load_dataset("r2r_back", "train", root, validate=True)
    msg = str(err.value)
    assert "R2R_train.json" in msg and "item #1" in msg and "path_id 8" in msg and "'zzz'" in msg


def test_reverie_error_names_id(tmp_path):
    root = write_world(tmp_path)
    (root / "reverie").mkdir()
    bad = [{"id": "5_9", "scan": "tiny", "path": ["a"], "heading": 0.0}]  # no instructions
    (root / "reverie" / "REVERIE_val_seen.json").write_text(json.dumps(bad))
    with pytest.raises(DataError, match=r"REVERIE_val_seen\.json: malformed item #0 \(id 5_9\)"):
        load_dataset("reverie", "val_seen", root)


# ------------------------------------------------------------------ CVDN (NDH)

needs_cvdn = pytest.mark.skipif(not (DATA / "cvdn").is_dir(), reason=f"no CVDN data at {DATA}")


def _ndh_item(**over) -> dict:
    item = {"scan": "tiny", "game_idx": 7, "inst_idx": 2, "target": "mug",
            "start_pano": {"pano": "a", "heading": 0.5, "elevation": 0.0},
            "planner_path": ["a", "b"], "player_path": ["a", "b", "c"], "end_panos": ["c"], "nav_history": ["a"],
            "dialog_history": [{"nav_idx": 0, "role": "navigator", "message": "Where to?"},
                               {"nav_idx": 0, "role": "oracle", "message": " Go straight. "}]}
    item.update(over)
    return item


def _write_ndh(root: Path, items: list) -> Path:
    (root / "cvdn").mkdir(exist_ok=True)
    (root / "cvdn" / "NDH_val_seen.json").write_text(json.dumps(items))
    return root


def test_cvdn_item_fields(tmp_path):
    root = _write_ndh(write_world(tmp_path), [_ndh_item()])
    (it,) = load_dataset("cvdn", "val_seen", root, validate=True)
    assert (it.instr_id, it.dataset, it.path, it.goal, it.heading) == ("7_2", "cvdn", ("a", "b"), "b", 0.5)
    assert it.instruction == "target: mug. navigator: Where to? oracle: Go straight."
    assert it.extra["player_path"] == ("a", "b", "c") and it.extra["end_panos"] == ("c",)
    assert it.extra["target"] == "mug" and len(it.extra["dialog_history"]) == 2
    assert it.extra["dialog"] == (("navigator", "Where to?"), ("oracle", "Go straight."))


@pytest.mark.parametrize("over,words", [
    ({"planner_path": []}, "planner_path"),
    ({"end_panos": "c"}, "end_panos"),
    ({"start_pano": "a"}, "start_pano"),
    ({"planner_path": ["b", "a"]}, "starts at 'b'"),
    ({"dialog_history": [{"role": "driver", "message": "hi"}]}, "dialog_history"),
    ({"dialog_history": "hi"}, "dialog_history"),
    ({"target": 3}, "target"),
    ({"game_idx": None}, "game_idx"),
])
def test_cvdn_malformed_items_name_file_item_and_field(tmp_path, over, words):
    item = _ndh_item(**over)
    if over.get("game_idx", 0) is None:
        del item["game_idx"]
    root = _write_ndh(write_world(tmp_path), [_ndh_item(), item])
    with pytest.raises(DataError) as err:
        load_dataset("cvdn", "val_seen", root)
    msg = str(err.value)
    assert "NDH_val_seen.json" in msg and "malformed item #1" in msg and words in msg


def test_cvdn_validate_checks_the_player_path_and_the_target_room(tmp_path):
    for key, value in (("player_path", ["a", "zzz"]), ("end_panos", ["yyy"])):
        root = _write_ndh(write_world(tmp_path / key), [_ndh_item(**{key: value})])
        assert len(load_dataset("cvdn", "val_seen", root)) == 1
        with pytest.raises(DataError, match=f"'{value[-1]}' is not in the graph"):
            load_dataset("cvdn", "val_seen", root, validate=True)


@needs_cvdn
@pytest.mark.parametrize("split,n", [("val_seen", 382), ("val_unseen", 907)])
def test_cvdn_real_counts(split, n):
    items = load_dataset("cvdn", split, DATA, validate=True)
    assert len(items) == n and len({it.instr_id for it in items}) == n
    raw = json.loads((DATA / "cvdn" / f"NDH_{split}.json").read_text())
    assert [it.path for it in items] == [tuple(r["planner_path"]) for r in raw]
    assert all(it.instruction.startswith(f"target: {r['target']}.") for it, r in zip(items, raw))
