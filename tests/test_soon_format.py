"""The public SOON annotation layout (DUET's JSON lines and the official files): hand-built items load to the
fields the soon task uses, malformed ones are refused naming file and item, and the embedded world's SOON
tasks written in the public layout load to the same items as avln's own files."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from avln.datasets import SOON_START_HEADING, load_dataset, soon_public_path
from avln.graph import DataError, NavGraph, Viewpoint
from avln.interfaces import Stop
from avln.tasks import task_for


def corners(h: float, e: float) -> dict:
    """A box's angles as the release gives them (radians): centre and four corners."""
    offsets = {"center": (0, 0), "left_top": (-0.1, 0.1), "right_top": (0.1, 0.1), "right_bottom": (0.1, -0.1),
               "left_bottom": (-0.1, -0.1)}
    return {k: {"heading": h + dh, "elevation": e + de} for k, (dh, de) in offsets.items()}


def box(vp: str, **more) -> dict:
    return {"image_id": vp, "obj_name": "mug", "heading": 0.5, "elevation": -0.2, "target": corners(0.5, -0.2),
            "mouse_left_top": {"x": 100, "y": 80}, "mouse_right_bottom": {"x": 160, "y": 130}, **more}


def duet_item(**more) -> dict:
    """One item as DUET's ``bert_enc/<split>_enc.jsonl`` holds it."""
    return {"path_id": "3-12", "scan": "s", "path": ["a", "b", "c"],
            "instructions": [{"full": "Find the red mug on the desk in the study.", "attr": "red mug",
                              "relation": "on the desk", "region": "study", "nb_region": "next to the hall"},
                             {"full": "A red mug; it is in the study.", "attr": "red mug", "relation": "",
                              "region": "study", "nb_region": ""}],
            "instr_encodings": [{"full": [101, 2424, 102]}, {"full": [101, 1037, 102]}],
            "bboxes": [box("d", pseudo_label={"idx": 4, "obj_id": "17"}), box("c"), box("d")],
            "split_note": "kept", **more}


def data_dir(root: Path, files: dict[str, object], scans=("s",)) -> Path:
    """``root/soon/<name>`` for each file (a list: JSON, or JSON lines for ``.jsonl``) and empty graphs."""
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    for scan in scans:
        (root / "connectivity" / f"{scan}_connectivity.json").write_text("[]")
    for name, items in files.items():
        path = root / "soon" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        text = items if isinstance(items, str) else (
            "".join(json.dumps(i) + "\n" for i in items) if name.endswith(".jsonl") else json.dumps(items))
        path.write_text(text)
    return root


def line_graph() -> NavGraph:
    """a - b - c - d - e along x, 2 m apart."""
    g = NavGraph("s", {n: Viewpoint(n, np.array([2.0 * k, 0, 1.5]), 1.5, True) for k, n in enumerate("abcde")})
    for u, v in zip("abcd", "bcde"):
        g.edges.setdefault(u, {})[v] = 2.0
        g.edges.setdefault(v, {})[u] = 2.0
    return g


def test_a_duet_item_loads_to_the_soon_task_fields(tmp_path):
    root = data_dir(tmp_path, {"bert_enc/val_unseen_house_enc.jsonl": [duet_item()]})
    first, second = load_dataset("soon", "val_unseen_house", root)
    assert [first.instr_id, second.instr_id] == ["3-12_0", "3-12_1"]
    assert (first.scan, first.path, first.path_id, first.goal) == ("s", ("a", "b", "c"), "3-12", "c")
    assert first.dataset == "soon" and first.split == "val_unseen_house"
    assert first.instruction == "Find the red mug on the desk in the study."
    assert second.instruction == "A red mug; it is in the study." and second.instr_index == 1
    assert first.heading == SOON_START_HEADING and first.distance is None and first.obj_id is None
    # goal viewpoints: where the target is annotated, each once, in file order
    assert first.extra["end_panos"] == ("d", "c")
    assert first.extra["description_parts"][0] == {"attributes": "red mug", "neighbours": "on the desk",
                                                   "room": "study", "region": "next to the hall"}
    assert first.extra["target_object"] == {"obj_id": None, "category": "mug"}
    # what avln cannot use is kept: the boxes (angles, pixels, DUET's pseudo label), the BERT ids, other keys
    assert first.extra["bboxes"][0]["mouse_right_bottom"] == {"x": 160, "y": 130}
    assert first.extra["bboxes"][0]["pseudo_label"] == {"idx": 4, "obj_id": "17"}
    assert [first.extra["instr_encoding"], second.extra["instr_encoding"]] == [{"full": [101, 2424, 102]},
                                                                               {"full": [101, 1037, 102]}]
    assert first.extra["split_note"] == "kept" and "instructions" not in first.extra
    # the soon task succeeds within 3 m of an annotated viewpoint; without a target id, RGS is 0
    task, g = task_for("soon"), line_graph()
    assert task.uses_region(first) and task.region(first) == ("d", "c")
    assert task.metrics(g, ["a", "b"], first, Stop())["SR"] == 1.0  # b is 2 m from c
    assert task.metrics(g, ["a"], first, Stop())["SR"] == 0.0  # 4 m
    assert task.metrics(g, ["a", "b", "c"], first, Stop("17"))["RGS"] == 0.0


def test_a_target_id_on_the_boxes_is_the_items_object(tmp_path):
    item = duet_item(bboxes=[box("c", obj_id=5), box("d", obj_id=5)], heading=0.25, distance=4.0)
    root = data_dir(tmp_path, {"SOON_val_seen.json": [item]})  # the avln file name may hold the public layout
    it = load_dataset("soon", "val_seen", root)[0]
    assert (it.obj_id, it.heading, it.distance) == (5, 0.25, 4.0)
    assert task_for("soon").metrics(line_graph(), ["a", "b", "c"], it, Stop("5"))["RGS"] == 1.0


def test_the_official_files_split_their_paths_and_number_them_per_file(tmp_path):
    parts = ["a white toilet", "beside the sink", "in the bathroom", "near the bedroom",
             "Find the white toilet beside the sink in the bathroom near the bedroom."]
    two = {"path": [["a", "b", "c"], ["e", "d", "c"]], "instructions": [parts],
           "bboxes": [{**box("c"), "scan": "s"}]}
    one = {"path": [["a", "b"]], "instructions": [parts, [""] * 4 + ["Toilet."]],
           "bboxes": [{**box("b"), "scan": "t"}]}
    root = data_dir(tmp_path, {"val_unseen_house.json": [two, one]}, scans=("s", "t"))
    items = load_dataset("soon", "val_unseen_house", root)
    # val_unseen_house is the release's split 3: paths numbered 3-0, 3-1, ... across the file, as its code does
    assert [(it.instr_id, it.scan, it.path) for it in items] == [
        ("3-0_0", "s", ("a", "b", "c")), ("3-1_0", "s", ("e", "d", "c")),
        ("3-2_0", "t", ("a", "b")), ("3-2_1", "t", ("a", "b"))]
    assert items[0].instruction == parts[4] and items[3].instruction == "Toilet."
    assert items[0].extra["description_parts"] == [{"attributes": parts[0], "neighbours": parts[1],
                                                    "room": parts[2], "region": parts[3]}]
    assert items[1].extra["end_panos"] == ("c",) and items[1].goal == "c"
    # numbering restarts with each file; a split outside the release's names prefixes its own name
    root2 = data_dir(tmp_path / "other", {"mine.json": [one]}, scans=("t",))
    assert [it.path_id for it in load_dataset("soon", "mine", root2)] == ["mine-0", "mine-0"]


def test_a_test_item_without_boxes_has_no_goal(tmp_path):
    item = {"scan": "s", "path": [["a"]], "instructions": [["", "", "", "", "Find the lamp."]]}
    root = data_dir(tmp_path, {"test.json": [item]})
    (it,) = load_dataset("soon", "test", root)
    assert it.instr_id == "4-0_0" and it.goal is None and "end_panos" not in it.extra
    assert it.instruction == "Find the lamp."


def test_avln_files_come_first_and_a_missing_split_names_every_place_looked(tmp_path):
    own = {"id": "0_1", "scan": "s", "start": "a", "heading": 0.0, "path": ["a", "b"], "distance": 2.0,
           "target": {"obj_id": 1}, "end_panos": ["b"], "instructions": ["find it"]}
    root = data_dir(tmp_path, {"SOON_train.json": [own], "bert_enc/train_enc.jsonl": [duet_item()],
                               "bert_enc/val_unseen_instrs_enc.jsonl": [duet_item()],
                               "bert_enc/val_unseen_instrs_enc_pseudo_obj_label.jsonl": [duet_item(path_id="9")]})
    assert [it.instr_id for it in load_dataset("soon", "train", root)] == ["0_1_0"]
    assert load_dataset("soon", "val_unseen_instrs", root)[0].path_id == "9"  # DUET's preference
    with pytest.raises(DataError, match=r"SOON_nope\.json.*nope\.json.*nope_enc_pseudo_obj_label\.jsonl.*nope_enc"):
        load_dataset("soon", "nope", root)


MALFORMED = [
    ({"bboxes": "c"}, "'bboxes' must be a list"),
    ({"bboxes": [{"obj_name": "mug"}]}, "'image_id'"),
    ({"scan": None, "bboxes": [box("c")]}, "scan"),
    ({"path": []}, "'path' must be a non-empty list"),
    ({"path": [["a"], []]}, "'path' must be a non-empty list"),
    ({"path_id": True}, "path_id must be int or str"),
    ({"instructions": [{"attr": "red mug"}]}, "'instructions' must be"),
    ({"instructions": [["a", "b", "c", "full"]]}, "'instructions' must be"),
    ({"instructions": [{"full": "x", "region": 3}]}, "'instructions' must be"),
    ({"instr_encodings": [[101]]}, "one entry per instruction"),
    ({"bboxes": [box("c", obj_id=1), box("d", obj_id=2)]}, "'obj_id' must be one integer"),
    ({"bboxes": [box("c", obj_id="1")]}, "'obj_id' must be one integer"),
]


@pytest.mark.parametrize("change,message", MALFORMED)
def test_malformed_public_items_are_refused_naming_file_and_item(tmp_path, change, message):
    bad = duet_item(**change)
    if change.get("scan", "") is None:
        del bad["scan"]
    name = "bert_enc/val_unseen_instrs_enc.jsonl"
    root = data_dir(tmp_path, {name: [duet_item(path_id="ok"), bad]})
    with pytest.raises(DataError, match=rf"val_unseen_instrs_enc\.jsonl: malformed item #1 \(path_id .*{message}"):
        load_dataset("soon", "val_unseen_instrs", root)


def test_unreadable_files_and_items_of_neither_layout_are_refused(tmp_path):
    lines = json.dumps(duet_item()) + "\n" + '{"path_id": "x", "scan": \n'
    root = data_dir(tmp_path, {"bert_enc/train_enc.jsonl": lines, "val_seen.json": [{"scan": "s", "path": ["a"]}]})
    with pytest.raises(DataError, match=r"train_enc\.jsonl: line 2 is not valid JSON"):
        load_dataset("soon", "train", root)
    with pytest.raises(DataError, match=r"val_seen\.json: malformed item #0.*neither avln's SOON layout"):
        load_dataset("soon", "val_seen", root)
    root = data_dir(tmp_path / "scan", {"test.json": [{"path": [["a"]], "instructions": [{"full": "x"}],
                                                       "bboxes": [box("a", scan="zz")]}]})
    with pytest.raises(DataError, match=r"test\.json: item #0: unknown scan 'zz'"):
        load_dataset("soon", "test", root)


# ------------------------------------------------------------------ the embedded world's tasks, both layouts


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from tiny_setup import build_tiny_world

    return build_tiny_world(tmp_path_factory.mktemp("soonworld") / "tiny")


def test_world_tasks_in_the_public_layout_load_to_the_same_items(world, tmp_path):
    from avln.cli import main

    own_files = sorted((world / "soon").glob("SOON_*.json"))
    before = [f.read_bytes() for f in own_files]
    out = tmp_path / "public"
    assert main(["world", "tasks", "--world", str(world), "--kind", "soon", "--format", "public",
                 "--out", str(out)]) == 0
    assert [f.read_bytes() for f in own_files] == before  # the avln files are not rewritten
    assert not (out / "soon" / "SOON_train.json").exists()
    (out / "connectivity").symlink_to(world / "connectivity")
    for split in ("train", "val_seen", "val_unseen"):
        lines = soon_public_path(split, out).read_text().splitlines()
        assert lines and all(set(json.loads(x)) >= {"path_id", "scan", "path", "instructions", "bboxes"} for x in lines)
        own = load_dataset("soon", split, world, validate=True)
        public = load_dataset("soon", split, out, validate=True)
        assert own and public == own  # instr ids, scans, paths, headings, instructions, distances, goals, targets
        for a, b in zip(own, public):
            assert b.extra["end_panos"] == a.extra["end_panos"]
            assert b.extra["description_parts"] == a.extra["description_parts"]
            assert b.extra["target_object"]["category"] == a.extra["target_object"]["category"]
    # --out belongs to --format public
    assert main(["world", "tasks", "--world", str(world), "--kind", "soon", "--out", str(out)]) == 2


def test_only_soon_has_a_second_layout(tmp_path):
    from avln.world.object_tasks import write_tasks

    with pytest.raises(DataError, match="reverie has no second layout"):
        write_tasks(tmp_path, "reverie", layout="public")
    with pytest.raises(DataError, match="unknown task file layout"):
        write_tasks(tmp_path, "soon", layout="duet")
    assert not list(tmp_path.iterdir())  # refused before anything is generated or written
