"""Fuzzed annotation files: every dataset :func:`avln.datasets.load_dataset` reads (R2R and the R2R-Last /
R2R-Back derived from its file, REVERIE, CVDN/NDH, SOON in avln's layout and in the public one, both DUET's
JSON lines and the official lists). Generated valid files load to exactly the items they describe;
generated malformed ones (a key missing, a value of the wrong type or out of range, a heading of NaN or
more than a turn, an item twice, a path that leaves the graph, a SOON item without its boxes, a file cut
short or not text) are refused with a one-line DataError naming the file (:func:`fuzz_support.refused`)."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import given as hypothesis_given
from hypothesis import strategies as st

from avln.datasets import (MAX_HEADING, RETURN_PHRASE, SOON_PUBLIC_SPLITS, SOON_START_HEADING, NavItem,
                           dialog_text, last_sentence, load_dataset)
from fuzz_support import broken_bytes, fuzz, fuzz_counts, given, refused  # noqa: F401  (fuzz_counts: the module's counter)

#: the graph every generated file's scan ``s`` has: viewpoints v0 .. v5 on a line, each joined to the next
VIEWPOINTS = [f"v{i}" for i in range(6)]
SCAN = "s"


def _connectivity() -> list[dict]:
    n = len(VIEWPOINTS)
    return [{"image_id": v, "pose": [1, 0, 0, 2.0 * i, 0, 1, 0, 0, 0, 0, 1, 1.5, 0, 0, 0, 1], "included": True,
             "unobstructed": [abs(i - j) == 1 for j in range(n)], "height": 1.5} for i, v in enumerate(VIEWPOINTS)]


@pytest.fixture(scope="module")
def connectivity(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz_conn") / "connectivity"
    folder.mkdir()
    (folder / f"{SCAN}_connectivity.json").write_text(json.dumps(_connectivity()))
    return folder


def write_files(connectivity: Path, files: dict[str, bytes]) -> tuple[Path, tempfile.TemporaryDirectory]:
    """A fresh data directory with the shared connectivity and ``files`` (relative path -> bytes)."""
    tmp = tempfile.TemporaryDirectory(dir=connectivity.parent)
    root = Path(tmp.name)
    (root / "connectivity").symlink_to(connectivity)
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return root, tmp


# ------------------------------------------------------------------ values

texts = st.text(max_size=12)
names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789", min_size=1, max_size=6)
headings = st.floats(-MAX_HEADING, MAX_HEADING)
distances = st.floats(0, 1e6)
ids = st.one_of(st.integers(-10**9, 10**9), names)
bad_headings = st.one_of(st.floats(min_value=MAX_HEADING, exclude_min=True),
                         st.floats(max_value=-MAX_HEADING, exclude_max=True),
                         st.just(math.nan), st.sampled_from(["1.5", None, True, [1.0], {}]))
bad_distances = st.one_of(st.floats(max_value=0, exclude_max=True), st.sampled_from([math.nan, math.inf]),
                          st.sampled_from(["3", True, [1], {}]))
bad_scans = st.sampled_from([None, 1, "", "..", "a/b", "a\\b", "x\0", "nope", [SCAN], {}])
bad_viewpoint_lists = st.sampled_from([None, [], "v0", [1], ["v0", None], {}, [["v0"]]])
bad_texts = st.sampled_from([None, [], "go", [1], ["go", None], {}])


@st.composite
def walks(draw, min_size: int = 1) -> list[str]:
    """A walk along the line graph (each step to a neighbour), ``min_size`` viewpoints or more."""
    at = draw(st.integers(0, len(VIEWPOINTS) - 1))
    path = [at]
    for step in draw(st.lists(st.sampled_from([-1, 1]), min_size=min_size - 1, max_size=4)):
        at = at + step if 0 <= at + step < len(VIEWPOINTS) else at - step
        path.append(at)
    return [VIEWPOINTS[i] for i in path]


def unique_ids(n: int):
    return st.lists(ids, min_size=n, max_size=n, unique_by=str)


# ------------------------------------------------------------------ formats: valid items and their NavItems


@st.composite
def r2r_file(draw, need_goal: bool = False) -> tuple[list[dict], list[NavItem]]:
    n = draw(st.integers(1, 3))
    raws, expected = [], []
    for pid in draw(unique_ids(n)):
        raw = {"scan": SCAN, "path_id": pid, "path": draw(walks(2 if need_goal else 1)), "heading": draw(headings),
               "instructions": draw(st.lists(texts, min_size=1, max_size=3))}
        distance = draw(st.one_of(st.none(), distances))
        if distance is not None or draw(st.booleans()):
            raw["distance"] = distance
        raws.append(raw)
        goal = raw["path"][-1] if distance is not None or len(raw["path"]) > 1 else None
        expected += [NavItem(f"{pid}_{k}", SCAN, pid, tuple(raw["path"]), raw["heading"], text, distance, k, "r2r",
                             "train", goal) for k, text in enumerate(raw["instructions"])]
    return raws, expected


@st.composite
def reverie_file(draw) -> tuple[list[dict], list[NavItem]]:
    n = draw(st.integers(1, 3))
    raws, expected = [], []
    for ident in draw(st.lists(names, min_size=n, max_size=n, unique=True)):
        raw = {"id": ident, "scan": SCAN, "path": draw(walks()), "heading": draw(headings),
               "instructions": draw(st.lists(texts, min_size=1, max_size=3)), "distance": draw(distances)}
        extra = {}
        if draw(st.booleans()):
            raw["objId"] = draw(st.integers(0, 10**6))
        if draw(st.booleans()):
            raw["end_panos"] = draw(st.lists(st.sampled_from(VIEWPOINTS), min_size=1, max_size=3))
            extra["end_panos"] = tuple(raw["end_panos"])
        for key in ("path_id", "ix"):
            if draw(st.booleans()):
                raw[key] = extra[key] = draw(st.integers(0, 99))
        raws.append(raw)
        expected += [NavItem(f"{ident}_{k}", SCAN, ident, tuple(raw["path"]), raw["heading"], text, raw["distance"], k,
                             "reverie", "val_seen", raw["path"][-1], obj_id=raw.get("objId"), extra=extra)
                     for k, text in enumerate(raw["instructions"])]
    return raws, expected


turns = st.lists(st.fixed_dictionaries({"role": st.sampled_from(["navigator", "oracle"]), "message": texts}),
                 max_size=3)


@st.composite
def cvdn_file(draw) -> tuple[list[dict], list[NavItem]]:
    n = draw(st.integers(1, 3))
    games = draw(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 99)), min_size=n, max_size=n, unique=True))
    raws, expected = [], []
    for game, inst in games:
        planner = draw(walks())
        raw = {"scan": SCAN, "game_idx": game, "inst_idx": inst, "target": draw(texts),
               "start_pano": {"pano": planner[0], "heading": draw(headings), "elevation": 0.0},
               "planner_path": planner, "player_path": draw(st.one_of(st.just([]), walks())),
               "end_panos": draw(st.lists(st.sampled_from(VIEWPOINTS), min_size=1, max_size=3)),
               "dialog_history": draw(turns), "nav_history": draw(st.lists(st.sampled_from(VIEWPOINTS), max_size=3))}
        raws.append(raw)
        extra = {"player_path": tuple(raw["player_path"]), "end_panos": tuple(raw["end_panos"]), "target": raw["target"],
                 "dialog_history": raw["dialog_history"],
                 "dialog": tuple((t["role"], t["message"].strip()) for t in raw["dialog_history"]),
                 "nav_history": tuple(raw["nav_history"]), "game_idx": game}
        expected.append(NavItem(f"{game}_{inst}", SCAN, f"{game}_{inst}", tuple(planner), raw["start_pano"]["heading"],
                                dialog_text(raw["target"], raw["dialog_history"]), None, inst, "cvdn", "val_seen",
                                planner[-1], extra=extra))
    return raws, expected


@st.composite
def soon_avln_file(draw) -> tuple[list[dict], list[NavItem]]:
    n = draw(st.integers(1, 3))
    raws, expected = [], []
    for ident in draw(unique_ids(n)):
        path = draw(walks())
        instructions = draw(st.lists(texts, min_size=1, max_size=3))
        target = {"obj_id": draw(st.integers(0, 10**6)), "category": draw(names)}
        raw = {"id": ident, "scan": SCAN, "start": path[0], "path": path, "target": target,
               "end_panos": draw(st.lists(st.sampled_from(VIEWPOINTS), min_size=1, max_size=3)),
               "instructions": instructions, "heading": draw(headings), "distance": draw(distances)}
        if draw(st.booleans()):
            raw["description_parts"] = [{"room": draw(names)} for _ in instructions]
        raws.append(raw)
        extra = {"end_panos": tuple(raw["end_panos"]), "target_object": target,
                 "description_parts": raw.get("description_parts")}
        expected += [NavItem(f"{ident}_{k}", SCAN, str(ident), tuple(path), raw["heading"], text, raw["distance"], k,
                             "soon", "val_seen", path[-1], obj_id=target["obj_id"], extra=extra)
                     for k, text in enumerate(instructions)]
    return raws, expected


@st.composite
def soon_public_file(draw, official: bool, split: str) -> tuple[list[dict], list[NavItem]]:
    """DUET's JSON lines (one path per item, its ``path_id``, instructions as objects) or the official lists
    (several paths per item, numbered per file, instructions as five strings, the scan on the boxes)."""
    n = draw(st.integers(1, 3))
    raws, expected = [], []
    numbered = 0
    for pid in draw(unique_ids(n)):
        paths = draw(st.lists(walks(), min_size=1, max_size=2)) if official else [draw(walks())]
        parts = draw(st.lists(st.fixed_dictionaries({"full": texts}, optional={"attr": texts, "region": texts}),
                              min_size=1, max_size=2))
        with_boxes = split != "test" or draw(st.booleans())
        obj_id = draw(st.one_of(st.none(), st.integers(0, 10**6)))
        boxes = [{"image_id": vp, "obj_name": "mug", **({} if obj_id is None else {"obj_id": obj_id}),
                  **({"scan": SCAN} if official else {})}
                 for vp in draw(st.lists(st.sampled_from(VIEWPOINTS), min_size=1, max_size=3))] if with_boxes else []
        if official:
            raw = {"path": paths, "instructions": [[d.get("attr", ""), "", d.get("region", ""), "", d["full"]]
                                                   for d in parts]}
            parts = [{"attr": r[0], "relation": r[1], "region": r[2], "nb_region": r[3], "full": r[4]}
                     for r in raw["instructions"]]
            if not boxes:
                raw["scan"] = SCAN
        else:
            raw = {"path_id": pid, "scan": SCAN, "path": paths[0], "instructions": parts}
        if boxes:
            raw["bboxes"] = boxes
        heading = SOON_START_HEADING
        if draw(st.booleans()):
            heading = raw["heading"] = draw(headings)
        distance = draw(st.one_of(st.none(), distances))
        if distance is not None:
            raw["distance"] = distance
        raws.append(raw)
        for path in paths:
            ident = f"{SOON_PUBLIC_SPLITS.index(split)}-{numbered}" if official else pid
            numbered += 1
            extra = {"description_parts": [{own: d[pub] for pub, own in (("attr", "attributes"), ("relation", "neighbours"),
                                                                         ("region", "room"), ("nb_region", "region"))
                                            if pub in d} for d in parts],
                     "bboxes": boxes}
            if boxes:
                extra["end_panos"] = tuple(dict.fromkeys(b["image_id"] for b in boxes))
                extra["target_object"] = {"obj_id": obj_id, "category": "mug"}
            expected += [NavItem(f"{ident}_{k}", SCAN, ident, tuple(path), heading, d["full"], distance, k, "soon", split,
                                 path[-1] if boxes else None, obj_id=obj_id if boxes else None, extra=extra)
                         for k, d in enumerate(parts)]
    return raws, expected


# ------------------------------------------------------------------ what breaks each format


def _not_at(vp: str) -> str:
    return "v1" if vp == "v0" else "v0"


#: per format: key -> strategy of values that must be refused there (a function of the item for those that
#: depend on it); the keys a file's items must have
BAD: dict[str, dict] = {
    "r2r": {"scan": bad_scans, "path_id": st.sampled_from([None, 1.5, True, [1], {}]), "path": bad_viewpoint_lists,
            "heading": bad_headings, "instructions": bad_texts, "distance": bad_distances},
    "reverie": {"id": st.sampled_from([None, 1.5, True, ["a"], {}]), "scan": bad_scans, "path": bad_viewpoint_lists,
                "heading": bad_headings, "instructions": bad_texts, "distance": bad_distances,
                "objId": st.sampled_from(["7", 7.5, True, [7]]),
                "end_panos": st.sampled_from([[], "v0", [1], ["v0", None], {}, [["v0"]]])},  # None: no end_panos
    "cvdn": {"scan": bad_scans, "game_idx": st.sampled_from([None, "1", 1.5, True]),
             "inst_idx": st.sampled_from([None, "1", 1.5, False]), "target": st.sampled_from([None, 1, ["x"]]),
             "start_pano": lambda raw: st.one_of(
                 st.sampled_from([None, "v0", {}, {"pano": 1}]),
                 st.just({"pano": _not_at(raw["planner_path"][0])}),
                 bad_headings.map(lambda h: {"pano": raw["planner_path"][0], "heading": h})),
             "planner_path": lambda raw: st.one_of(bad_viewpoint_lists,
                                                   st.just([_not_at(raw["planner_path"][0])] + raw["planner_path"])),
             "player_path": st.sampled_from(["v0", [1], {"a": 1}]), "end_panos": bad_viewpoint_lists,
             "dialog_history": st.sampled_from([None, "hi", [{"role": "pilot", "message": "x"}], [{"role": "oracle"}],
                                                [1], {"a": 1}]),
             "nav_history": st.sampled_from(["v0", [1], {"a": 1}])},
    "soon_avln": {"id": st.sampled_from([None, 1.5, True, ["a"], {}]), "scan": bad_scans,
                  "start": lambda raw: st.just(_not_at(raw["path"][0])), "path": bad_viewpoint_lists,
                  "target": st.sampled_from([None, 5, {}, {"obj_id": "5"}, {"obj_id": True}, {"obj_id": 1.5}]),
                  "end_panos": bad_viewpoint_lists, "instructions": bad_texts, "heading": bad_headings,
                  "distance": st.one_of(bad_distances, st.none()),
                  "description_parts": lambda raw: st.one_of(st.sampled_from(["x", 5, {}]),
                                                             st.just([1] * len(raw["instructions"])),
                                                             st.just([{}] * (len(raw["instructions"]) + 1)))},
    "soon_duet": {"path_id": st.sampled_from([None, 1.5, True, [1], {}]), "scan": bad_scans,
                  "path": st.sampled_from([None, [], "v0", [1], [[]], {}]),
                  "instructions": st.sampled_from([None, [], "x", [{"attr": "a"}], [{"full": 1}], [["a", "b"]],
                                                   [{"full": "x", "attr": 1}], ["x"]]),
                  "bboxes": st.sampled_from([None, [], "c", [{"obj_name": "m"}], [1], {}, [{"image_id": 3}],
                                             [{"image_id": "v0", "obj_id": 1}, {"image_id": "v1", "obj_id": 2}],
                                             [{"image_id": "v0", "obj_id": "5"}], [{"image_id": "v0", "obj_id": True}]]),
                  "heading": bad_headings, "distance": bad_distances,
                  "instr_encodings": lambda raw: st.one_of(st.just("x"),
                                                           st.just([[1]] * (len(raw["instructions"]) + 1)))},
    "soon_official": {"path": st.sampled_from([None, [], "v0", [1], [[]], [["v0"], []], {}]),
                      "instructions": st.sampled_from([None, [], [["a", "b", "c", "d"]], [[1, "", "", "", "x"]],
                                                       [["", "", "", "", None]]]),
                      "bboxes": st.sampled_from([None, [], "c", [{"image_id": "v0"}], [{"image_id": "v0", "scan": 1}],
                                                 [{"image_id": "v0", "scan": "nope"}]])},
}
REQUIRED = {"r2r": ("scan", "path_id", "path", "heading", "instructions"),
            "reverie": ("id", "scan", "path", "heading", "instructions"),
            "cvdn": ("scan", "game_idx", "inst_idx", "target", "start_pano", "planner_path", "end_panos",
                     "dialog_history"),
            "soon_avln": ("id", "scan", "start", "path", "target", "end_panos", "instructions", "heading", "distance"),
            "soon_duet": ("scan", "path", "instructions", "bboxes"),
            "soon_official": ("path", "instructions", "bboxes")}


@st.composite
def broken_file(draw, fmt: str, valid, serialise) -> bytes:
    """A file of ``fmt`` (``valid``: a strategy of (items, NavItems)) broken one way."""
    raws = [dict(r) for r in draw(valid)[0]]
    i = draw(st.integers(0, len(raws) - 1))
    how = draw(st.sampled_from(["drop", "bad", "bad", "bad", "not an object", "twice", "file"]))
    if how == "twice" and fmt == "soon_official":  # the official files' items have no ids: a copy is new paths
        how = "bad"
    if how == "drop":
        del raws[i][draw(st.sampled_from(REQUIRED[fmt]))]
    elif how == "bad":
        key = draw(st.sampled_from(sorted(BAD[fmt])))
        spec = BAD[fmt][key]
        raws[i][key] = draw(spec(raws[i]) if callable(spec) else spec)
    elif how == "not an object":
        raws[i] = draw(st.sampled_from([None, 1, "item", [], [raws[i]]]))
    elif how == "twice":
        raws.insert(draw(st.integers(0, len(raws))), dict(raws[i]))
    else:
        return draw(broken_bytes(serialise(raws), lines=serialise is as_jsonl))
    return serialise(raws)


def as_json(raws: list) -> bytes:
    return json.dumps(raws).encode()


def as_jsonl(raws: list) -> bytes:
    return b"\n".join(json.dumps(r).encode() for r in raws) + b"\n"


def _same(got: list[NavItem], want: list[NavItem]) -> None:
    assert got == want
    assert [it.extra for it in got] == [it.extra for it in want]


# ------------------------------------------------------------------ R2R, R2R-Last, R2R-Back


@fuzz(80)
@hypothesis_given(file=r2r_file(need_goal=True))
def test_valid_r2r_files_load_to_their_items(connectivity, file):
    raws, expected = file
    given("r2r", "valid")
    root, tmp = write_files(connectivity, {"r2r/R2R_train.json": as_json(raws)})
    with tmp:
        _same(load_dataset("r2r", "train", root, validate=True), expected)
        last = load_dataset("r2r_last", "train", root)
        assert [(it.instr_id, it.path, it.instruction) for it in last] == \
            [(it.instr_id, it.path, last_sentence(it.instruction)) for it in expected]
        back = load_dataset("r2r_back", "train", root, validate=True)
        assert [(it.path, it.goal, it.midstop, it.distance, it.instruction.endswith(RETURN_PHRASE)) for it in back] == \
            [(it.path + it.path[-2::-1], it.path[0], it.goal, None if it.distance is None else 2 * it.distance, True)
             for it in expected]


@fuzz(150)
@hypothesis_given(data=st.data(), name=st.sampled_from(["r2r", "r2r_last", "r2r_back"]))
def test_malformed_r2r_files_are_refused(connectivity, data, name):
    bad = data.draw(broken_file("r2r", r2r_file(), as_json))
    given("r2r", "malformed")
    root, tmp = write_files(connectivity, {"r2r/R2R_train.json": bad})
    with tmp:
        refused(lambda: load_dataset(name, "train", root), root / "r2r" / "R2R_train.json")


@fuzz(60)
@hypothesis_given(file=r2r_file(), data=st.data())
def test_an_r2r_path_that_leaves_the_graph_is_refused_when_validated(connectivity, file, data):
    raws = [dict(r) for r in file[0]]
    i = data.draw(st.integers(0, len(raws) - 1))
    path = list(raws[i]["path"])
    at = data.draw(st.integers(0, len(path) - 1))
    if data.draw(st.booleans()):
        path[at] = data.draw(st.sampled_from(["zz", "V0", "v6", ""]))  # not a viewpoint of the scan
    else:  # a jump: to a viewpoint no edge joins to the one before
        here = VIEWPOINTS.index(path[at])
        path.insert(at + 1, VIEWPOINTS[data.draw(st.sampled_from([j for j in range(len(VIEWPOINTS))
                                                                  if abs(j - here) > 1]))])
    raws[i]["path"] = path
    given("r2r", "malformed")
    root, tmp = write_files(connectivity, {"r2r/R2R_train.json": as_json(raws)})
    with tmp:
        refused(lambda: load_dataset("r2r", "train", root, validate=True), root / "r2r" / "R2R_train.json")


# ------------------------------------------------------------------ REVERIE, CVDN

#: format -> (its val_seen file, a valid file)
LISTS = {"reverie": ("reverie/REVERIE_val_seen.json", reverie_file), "cvdn": ("cvdn/NDH_val_seen.json", cvdn_file)}


@pytest.mark.parametrize("fmt", sorted(LISTS))
@fuzz(60)
@hypothesis_given(data=st.data())
def test_valid_reverie_and_cvdn_files_load_to_their_items(connectivity, fmt, data):
    rel, valid = LISTS[fmt]
    raws, expected = data.draw(valid())
    given(fmt, "valid")
    root, tmp = write_files(connectivity, {rel: as_json(raws)})
    with tmp:
        _same(load_dataset(fmt, "val_seen", root, validate=True), expected)


@pytest.mark.parametrize("fmt", sorted(LISTS))
@fuzz(150)
@hypothesis_given(data=st.data())
def test_malformed_reverie_and_cvdn_files_are_refused(connectivity, fmt, data):
    rel, valid = LISTS[fmt]
    bad = data.draw(broken_file(fmt, valid(), as_json))
    given(fmt, "malformed")
    root, tmp = write_files(connectivity, {rel: bad})
    with tmp:
        refused(lambda: load_dataset(fmt, "val_seen", root), root / rel)


# ------------------------------------------------------------------ SOON, both layouts

#: layout -> (where its val_seen-like split lives, the split, the items' serialisation, a valid file)
SOON_LAYOUTS = {
    "soon_avln": ("soon/SOON_val_seen.json", "val_seen", as_json, lambda: soon_avln_file()),
    "soon_duet": ("soon/bert_enc/val_seen_enc.jsonl", "val_seen", as_jsonl,
                  lambda: soon_public_file(official=False, split="val_seen")),
    "soon_official": ("soon/val_seen_instrs.json", "val_seen_instrs", as_json,
                      lambda: soon_public_file(official=True, split="val_seen_instrs")),
}


@pytest.mark.parametrize("layout", sorted(SOON_LAYOUTS))
@fuzz(40)
@hypothesis_given(data=st.data())
def test_valid_soon_files_load_to_their_items(connectivity, layout, data):
    rel, split, serialise, valid = SOON_LAYOUTS[layout]
    raws, expected = data.draw(valid())
    given(layout, "valid")
    root, tmp = write_files(connectivity, {rel: serialise(raws)})
    with tmp:
        _same(load_dataset("soon", split, root, validate=True), expected)


@fuzz(20)
@hypothesis_given(official=st.booleans(), data=st.data())
def test_public_soon_test_items_may_lack_boxes_and_then_have_no_goal(connectivity, official, data):
    raws, expected = data.draw(soon_public_file(official=official, split="test"))
    given("soon_official" if official else "soon_duet", "valid")
    rel = "soon/test.json" if official else "soon/bert_enc/test_enc.jsonl"
    root, tmp = write_files(connectivity, {rel: (as_json if official else as_jsonl)(raws)})
    with tmp:
        _same(load_dataset("soon", "test", root), expected)


@pytest.mark.parametrize("layout", sorted(SOON_LAYOUTS))
@fuzz(80)
@hypothesis_given(data=st.data())
def test_malformed_soon_files_are_refused(connectivity, layout, data):
    rel, split, serialise, valid = SOON_LAYOUTS[layout]
    bad = data.draw(broken_file(layout, valid(), serialise))
    given(layout, "malformed")
    root, tmp = write_files(connectivity, {rel: bad})
    with tmp:
        refused(lambda: load_dataset("soon", split, root), root / rel)


@fuzz(30)
@hypothesis_given(official=st.booleans(), data=st.data())
def test_a_public_soon_file_missing_its_boxes_is_refused_outside_test(connectivity, official, data):
    layout = "soon_official" if official else "soon_duet"
    rel, split, serialise, valid = SOON_LAYOUTS[layout]
    raws = [dict(r) for r in data.draw(valid())[0]]
    for raw in data.draw(st.lists(st.sampled_from(raws), min_size=1, unique_by=id)):
        box_scan = raw["bboxes"][0].get("scan")
        del raw["bboxes"]
        if box_scan is not None:
            raw["scan"] = box_scan  # still a readable item: only the boxes are gone
    given(layout, "malformed")
    root, tmp = write_files(connectivity, {rel: serialise(raws)})
    with tmp:
        assert "bboxes" in str(refused(lambda: load_dataset("soon", split, root), root / rel))
