"""Object-goal tasks: per-view object instances projected from house layouts (checked against an
independent ray caster), REVERIE- / SOON-style generation on a tiny world, their loaders, success rules,
RGS / RGSPL, the grounding head's agent wrapper and ``avln eval --dataset reverie``."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from avln.datasets import load_dataset
from avln.episodes import FeatureObserver, GraphEnv, run_episodes
from avln.geometry import CAMERA_VFOV, NUM_VIEWS, view_elevation, view_heading
from avln.graph import DataError, NavGraph, Viewpoint, load_graph
from avln.interfaces import Move, ObjectCandidate, StepObservation, Stop
from avln.tasks import task_for
from avln.world.furniture import OBJECT_CATEGORIES
from avln.world.objects import (ObjectBox, ObjectIndex, camera_axes, house_objects, objects_path, panorama_sightings,
                                view_sightings, write_objects)

WALL = 1 + len(OBJECT_CATEGORIES) + 5  # some wall class id (anything that is not an object category)
CHAIR, SOFA = OBJECT_CATEGORIES.index("chair"), OBJECT_CATEGORIES.index("sofa")


# ------------------------------------------------------------------ hand-made geometry


def raycast_classes(camera, view: int, boxes: list[ObjectBox], walls: list[tuple], size: int = 32) -> np.ndarray:
    """An independent renderer of class maps: one ray per pixel centre (pinhole, VFOV 60, u right, v down),
    nearest hit among object boxes (class 1 + category) and wall boxes (x0, y0, z0, x1, y1, z1)."""
    right, up, fwd = camera_axes(view_heading(view), view_elevation(view))
    f = 0.5 / math.tan(CAMERA_VFOV / 2)
    out = np.zeros((size, size), np.uint8)
    solids = [((b.x - b.ex, b.y - b.ey, b.z0), (b.x + b.ex, b.y + b.ey, b.z1), 1 + b.category) for b in boxes]
    solids += [((w[0], w[1], w[2]), (w[3], w[4], w[5]), WALL) for w in walls]
    for r in range(size):
        for c in range(size):
            u, v = (c + 0.5) / size, (r + 0.5) / size
            d = fwd + (u - 0.5) / f * right - (v - 0.5) / f * up
            best = math.inf
            for lo, hi, cls in solids:
                t0, t1 = 0.0, math.inf
                for k in range(3):
                    if abs(d[k]) < 1e-12:
                        if not lo[k] <= camera[k] <= hi[k]:
                            t0, t1 = 1.0, 0.0
                        continue
                    a, b = (lo[k] - camera[k]) / d[k], (hi[k] - camera[k]) / d[k]
                    t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
                if t0 <= t1 and t0 < best:
                    best, out[r, c] = t0, cls
    return out


CAM = np.array([0.0, 0.0, 1.5])


def test_camera_axes_are_the_renderers():
    from avln.world.render import camera_frame

    for h, e in ((0.0, 0.0), (1.2, -0.5), (4.0, 0.5)):
        right, up, fwd = camera_axes(h, e)
        frame = camera_frame(h, e)
        assert np.allclose(frame[:, 0], right) and np.allclose(frame[:, 1], up) and np.allclose(-frame[:, 2], fwd)


def test_an_object_straight_ahead_is_seen_in_the_right_view_with_a_sane_box():
    """A 1 m wide, 1 m tall box 3 m ahead (+y is heading 0): the horizon view 12 sees it centred and in
    its lower half; the view behind (18) does not; the box matches the ray-cast pixels."""
    sofa = ObjectBox(7, SOFA, 0.0, 3.0, 0.5, 0.25, 0.0, 1.0)
    seen = {}
    for view in (12, 18, 0):
        seg = raycast_classes(CAM, view, [sofa], [])
        seen[view] = view_sightings([sofa], CAM, view, seg)
    (s,) = seen[12]
    x0, y0, x1, y1 = s.box
    assert s.object_id == 7 and abs((x0 + x1) / 2 - 0.5) < 0.04 and y0 > 0.5 and y1 > 0.9
    assert 0.25 < x1 - x0 < 0.4  # 1 m at 2.75-3.25 m with f = 0.866: ~0.29-0.31 of the width
    assert s.distance == pytest.approx(math.dist(CAM, (0.0, 3.0, 0.5)), abs=1e-3)
    assert seen[18] == [] and seen[0] and seen[0][0].object_id == 7  # looking down ahead sees it too
    # the box is exactly the ray-cast pixels' bounding box
    seg = raycast_classes(CAM, 12, [sofa], [])
    rows, cols = np.nonzero(seg == 1 + SOFA)
    assert s.box == pytest.approx((cols.min() / 32, rows.min() / 32, (cols.max() + 1) / 32, (rows.max() + 1) / 32),
                                  abs=1e-4)  # the sidecar keeps 4 decimals
    assert s.pixels == len(rows)


def test_an_object_behind_a_wall_or_a_nearer_twin_is_occluded():
    sofa = ObjectBox(1, SOFA, 0.0, 4.0, 0.5, 0.25, 0.0, 1.0)
    wall = (-3.0, 2.0, 0.0, 3.0, 2.1, 2.5)  # a wall across the line of sight at y = 2
    seg = raycast_classes(CAM, 12, [sofa], [wall])
    assert view_sightings([sofa], CAM, 12, seg) == []
    # a wall with a gap: part of the sofa shows through, so it is seen, with a smaller box than unoccluded
    left, right_part = (-3.0, 2.0, 0.0, 0.0, 2.1, 2.5), (0.3, 2.0, 0.0, 3.0, 2.1, 2.5)
    part = view_sightings([sofa], CAM, 12, raycast_classes(CAM, 12, [sofa], [left, right_part]))
    free = view_sightings([sofa], CAM, 12, raycast_classes(CAM, 12, [sofa], []))
    assert len(part) == 1 and part[0].pixels < free[0].pixels and part[0].box[0] >= 0.5
    # two chairs in line: the class map cannot tell them apart; the nearer one claims the pixels
    near, far = ObjectBox(2, CHAIR, 0.0, 2.0, 0.3, 0.3, 0.0, 1.4), ObjectBox(3, CHAIR, 0.0, 4.0, 0.2, 0.2, 0.0, 0.8)
    seg = raycast_classes(CAM, 12, [near, far], [])
    assert [s.object_id for s in view_sightings([far, near], CAM, 12, seg)] == [2]
    # a depth-ordered twin beside it is still seen
    beside = ObjectBox(4, CHAIR, 1.5, 4.0, 0.2, 0.2, 0.0, 0.8)
    seg = raycast_classes(CAM, 12, [near, beside], [])
    assert sorted(s.object_id for s in view_sightings([near, beside], CAM, 12, seg)) == [2, 4]


def test_panorama_sightings_need_36_maps():
    with pytest.raises(DataError, match="36"):
        panorama_sightings([], CAM, np.zeros((12, 32, 32), np.uint8))


# ------------------------------------------------------------------ a tiny world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from tiny_setup import build_tiny_world

    return build_tiny_world(tmp_path_factory.mktemp("objworld") / "tiny")


def test_world_build_writes_deterministic_sidecars_and_tasks(world):
    sidecar = objects_path(world, "house00")
    first = sidecar.read_bytes()
    data = json.loads(first)
    assert data["format"] == "avln-objects" and data["version"] == 1 and data["label_size"] == 16
    assert any(data["viewpoints"].values())  # objects are seen
    write_objects(world, ["house00"])
    assert sidecar.read_bytes() == first
    assert house_objects(world, "house00") == data
    from avln.world.object_tasks import generate

    for kind in ("reverie", "soon"):
        assert generate(world, kind) == generate(world, kind)
    meta = json.loads((world / "world.json").read_text())
    assert set(meta["counts"]["object_tasks"]) == {"reverie", "soon"}
    # the commands rewrite the same bytes: sidecars and task files depend on the world (and its seed) only
    from avln.cli import main

    files = [sidecar, world / "reverie" / "REVERIE_val_unseen.json", world / "soon" / "SOON_train.json"]
    before = [f.read_bytes() for f in files]
    assert main(["world", "objects", "--world", str(world)]) == 0
    assert main(["world", "tasks", "--world", str(world), "--kind", "reverie", "--kind", "soon"]) == 0
    assert [f.read_bytes() for f in files] == before


def test_the_sidecar_agrees_with_the_stores_class_maps(world):
    """Every sighting's pixels are pixels of its category in the stored map (none are invented)."""
    from avln.world.store import PanoramaStore

    index = ObjectIndex(world)
    cats = {i: OBJECT_CATEGORIES.index(o["category"]) for i, o in index.layout("house00").items()}
    with PanoramaStore(world) as store:
        for vp in store.viewpoints("house00"):
            seg = store.dense_labels("house00", vp)["seg_class"]
            for s in index.sightings("house00", vp):
                x0, y0, x1, y1 = (int(round(v * 16)) for v in s.box)
                assert (seg[s.view, y0:y1, x0:x1] == 1 + cats[s.object_id]).sum() >= s.pixels


@pytest.mark.parametrize("kind", ["reverie", "soon"])
def test_generated_paths_are_shortest_and_end_where_the_target_is_seen(world, kind):
    index = ObjectIndex(world)
    layouts = {}
    items = [it for split in ("train", "val_seen", "val_unseen") for it in load_dataset(kind, split, world, validate=True)]
    assert items and len({it.instr_id for it in items}) == len(items)
    for it in items:
        g = load_graph(world / "connectivity", it.scan)
        assert g.path_length(list(it.path)) == pytest.approx(g.distance(it.path[0], it.path[-1]), abs=1e-6)
        goals = it.extra["end_panos"]
        assert it.path[-1] in goals
        # the goal set is exactly the viewpoints seeing the target within 3 m; the path ends at the nearest
        for vp in g.viewpoints:
            near = any(s.object_id == it.obj_id and s.distance <= 3.0 for s in index.best(it.scan, vp))
            assert near == (vp in goals)
        assert g.distance(it.path[0], it.path[-1]) == pytest.approx(min(g.distance(it.path[0], v) for v in goals))
        if kind == "reverie":  # the target is not visible from the start, which is in another room
            assert not any(s.object_id == it.obj_id for s in index.best(it.scan, it.path[0]))
            layouts.setdefault(it.scan, json.loads((world / "houses" / f"{it.scan}.json").read_text()))
            rooms = {v["id"]: v["room"] for v in layouts[it.scan]["viewpoints"]}
            assert rooms[it.path[0]] != index.layout(it.scan)[it.obj_id]["room"]
        else:
            assert g.distance(it.path[0], it.path[-1]) > 3.0
        obj = index.layout(it.scan)[it.obj_id]
        assert obj["colour"] in it.instruction  # the target is named by its colour (and category)


def test_soon_loader_refuses_malformed_items(tmp_path):
    (tmp_path / "soon").mkdir()
    (tmp_path / "connectivity").mkdir()
    good = {"id": "0_1", "scan": "s", "start": "a", "heading": 0.0, "path": ["a", "b"], "distance": 2.0,
            "target": {"obj_id": 1}, "end_panos": ["b"], "instructions": ["find it"]}
    (tmp_path / "connectivity" / "s_connectivity.json").write_text("[]")
    for bad, msg in (({**good, "start": "b"}, "not at start"), ({**good, "target": {"obj_id": "x"}}, "obj_id"),
                     ({**good, "end_panos": []}, "end_panos")):
        (tmp_path / "soon" / "SOON_train.json").write_text(json.dumps([bad]))
        with pytest.raises(DataError, match=msg):
            load_dataset("soon", "train", tmp_path)
    (tmp_path / "soon" / "SOON_train.json").write_text(json.dumps([good]))
    (it,) = load_dataset("soon", "train", tmp_path)
    assert it.obj_id == 1 and it.extra["end_panos"] == ("b",) and it.dataset == "soon"


# ------------------------------------------------------------------ success rules and metrics


def line_graph() -> NavGraph:
    """a - b - c - d along x, 2 m apart."""
    pos = {"a": 0, "b": 2, "c": 4, "d": 6}
    g = NavGraph("hand", {n: Viewpoint(n, np.array([x, 0, 1.5], float), 1.5, True) for n, x in pos.items()})
    for u, v in (("a", "b"), ("b", "c"), ("c", "d")):
        g.edges.setdefault(u, {})[v] = 2.0
        g.edges.setdefault(v, {})[u] = 2.0
    return g


def goal_item(instr_id, goals=("d",)):
    return SimpleNamespace(instr_id=instr_id, scan="hand", path=("a", "b", "c", "d"), heading=0.0, instruction="go",
                           goal="d", midstop=None, obj_id=17, extra={"end_panos": goals})


def test_reverie_succeeds_only_where_the_target_is_seen_soon_within_3_m():
    g = line_graph()
    reverie, soon = task_for("reverie"), task_for("soon")
    at_goal = reverie.metrics(g, ["a", "b", "c", "d"], goal_item("1"), Stop("17"))
    assert at_goal["SR"] == 1.0 and at_goal["RGS"] == 1.0 and at_goal["RGSPL"] == pytest.approx(1.0)
    near = reverie.metrics(g, ["a", "b", "c"], goal_item("2"), Stop("17"))  # 2 m short of the goal set
    assert near["SR"] == 0.0 and near["RGS"] == 0.0 and near["NE"] == 2.0
    assert soon.metrics(g, ["a", "b", "c"], goal_item("3"), Stop("17"))["SR"] == 1.0  # SOON: within 3 m
    wrong = reverie.metrics(g, ["a", "b", "c", "d"], goal_item("4"), Stop("18"))
    assert wrong["SR"] == 1.0 and wrong["RGS"] == 0.0 and wrong["RGSPL"] == 0.0
    unnamed = reverie.metrics(g, ["a", "b", "c", "d"], goal_item("5"), Stop())
    assert unnamed["RGS"] == 0.0
    # a detour: success and grounding, weighted by path efficiency (6 m shortest over 10 m walked)
    detour = reverie.metrics(g, ["a", "b", "c", "d", "c", "d"], goal_item("6"), Stop("17"))
    assert detour["RGS"] == 1.0 and detour["RGSPL"] == pytest.approx(0.6) and detour["SPL"] == pytest.approx(0.6)
    # oracle success: the goal set passed on the way
    passed = reverie.metrics(g, ["a", "b", "c", "d", "c"], goal_item("7"), Stop("17"))
    assert passed["OSR"] == 1.0 and passed["SR"] == 0.0
    # any viewpoint of the set counts
    assert reverie.metrics(g, ["a", "b", "c"], goal_item("8", ("c", "d")), Stop("17"))["RGS"] == 1.0
    # the teacher walks to the nearest goal viewpoint and stops there
    cands = g.candidates("b")
    assert cands[reverie.teacher_action(g, "b", cands, goal_item("9", ("c", "d")))].viewpoint == "c"
    assert reverie.teacher_action(g, "c", g.candidates("c"), goal_item("9", ("c", "d"))) == -1


# ------------------------------------------------------------------ grounding


class StopAt:
    """Moves along x until viewpoint ``goal``, then stops; its states carry language like the agents'."""

    def __init__(self, goal):
        self.goal = goal

    def start(self, episodes):
        return [SimpleNamespace(lang=torch.randn(1, 5, 8), lang_pad=torch.zeros(1, 5, dtype=torch.bool)) for _ in episodes]

    def act(self, states, observations):
        out = []
        for o in observations:
            if o.viewpoint == self.goal:
                out.append(Stop())
            else:
                out.append(Move(next((i for i, c in enumerate(o.candidates) if c.viewpoint > o.viewpoint), 0)))
        return out


def test_a_grounded_agent_names_an_object_when_it_stops(tmp_path):
    from avln.grounding import GroundedAgent, GroundingConfig, GroundingHead, load_head, save_head

    objects = {("hand", "d"): (ObjectCandidate("17", 13, "lamp", (0.4, 0.4, 0.6, 0.9), 2.0),
                               ObjectCandidate("18", 14, "chair", (0.1, 0.5, 0.3, 0.7), 2.5))}
    env = GraphEnv(graphs={"hand": line_graph()}, objects=lambda s, v: objects.get((s, v), ()))
    zeros = lambda scan, vp: np.zeros((NUM_VIEWS, 4), np.float32)  # noqa: E731
    rec, = run_episodes([goal_item("1")], task_for("reverie"), env, GroundedAgent(StopAt("d")), FeatureObserver(zeros))
    assert rec.stop_object == "17" and rec.metrics["RGS"] == 1.0  # no head: the largest box
    # no objects listed where it stops: a plain stop
    rec, = run_episodes([goal_item("2")], task_for("reverie"), env, GroundedAgent(StopAt("c")), FeatureObserver(zeros))
    assert rec.stop_object is None and rec.metrics["RGS"] == 0.0
    # a head round-trips through its file and names one of the candidates
    torch.manual_seed(0)
    head = GroundingHead(GroundingConfig(lang_dim=8, img_dim=4, hidden=16))
    path = save_head(tmp_path / "x_grounding.pt", head, {"recipe": {"note": "test"}})
    loaded, meta = load_head(path)
    assert meta["recipe"] == {"note": "test"} and json.loads(path.with_suffix(".json").read_text()) == meta
    rec, = run_episodes([goal_item("3")], task_for("reverie"), env, GroundedAgent(StopAt("d"), loaded),
                        FeatureObserver(zeros))
    assert rec.stop_object in ("17", "18")
    # at the step limit the last decision is a stop that names an object (DUET's REVERIE / SOON protocol) ...
    rec, = run_episodes([goal_item("4")], task_for("reverie", max_steps=4), env, GroundedAgent(StopAt("e")),
                        FeatureObserver(zeros))
    assert rec.trajectory == ["a", "b", "c", "d"] and rec.actions[-1] == "stop:17" and rec.metrics["RGS"] == 1.0
    # ... unless switched off: then the episode is cut on a move and names nothing
    rec, = run_episodes([goal_item("5")], task_for("reverie", max_steps=3), env,
                        GroundedAgent(StopAt("e"), stop_at_limit=False), FeatureObserver(zeros))
    assert rec.trajectory == ["a", "b", "c", "d"] and rec.stop_object is None and rec.metrics["RGS"] == 0.0
    with pytest.raises(DataError, match="not a grounding head"):
        torch.save({"format": "other"}, tmp_path / "bad.pt")
        load_head(tmp_path / "bad.pt")


def test_a_head_learns_to_pick_the_named_object():
    """Synthetic check that the head can read the language: the target is the object whose view feature
    matches the instruction's 'word', among three, with boxes that carry no information."""
    from avln.grounding import GEOM_DIM, GroundingConfig, GroundingHead

    torch.manual_seed(0)
    words = torch.randn(6, 8)
    views = torch.randn(6, 4)
    head = GroundingHead(GroundingConfig(lang_dim=8, img_dim=4, hidden=32, dropout=0.0))
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    g = torch.Generator().manual_seed(1)

    def batch(n):
        cats = torch.stack([torch.randperm(6, generator=g)[:3] for _ in range(n)])
        target = torch.randint(0, 3, (n,), generator=g)
        lang = words[cats[torch.arange(n), target]][:, None]
        return (lang, torch.zeros(n, 1, dtype=torch.bool), views[cats], torch.zeros(n, 3, GEOM_DIM),
                torch.ones(n, 3, dtype=torch.bool)), target

    for _ in range(300):
        x, y = batch(64)
        loss = torch.nn.functional.cross_entropy(head(*x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x, y = batch(500)
    assert (head(*x).argmax(-1) == y).float().mean() > 0.9


def test_eval_reverie_reports_grounding(world, tmp_path):
    """``avln eval --dataset reverie|soon``: the harness lists objects, the agent names one, the report has
    RGS / RGSPL with paired intervals."""
    from avln.cli import main
    from tiny_setup import untrained_checkpoint

    ckpt = untrained_checkpoint(world, tmp_path / "ref.pt")
    for dataset in ("soon", "reverie"):
        if dataset == "reverie":  # ``avln train grounding`` puts a head beside the checkpoint; eval finds it
            assert main(["train", "grounding", "--world", str(world), "--checkpoint", str(ckpt), "--epochs", "2",
                         "--threads", "1"]) == 0
            card = json.loads((tmp_path / "ref_grounding.json").read_text())
            assert card["samples"]["train"] > 0 and card["recipe"]["epochs"] == 2
        out = tmp_path / f"{dataset}.json"
        assert main(["eval", "--world", str(world), "--dataset", dataset, "--split", "val_unseen", "--limit", "3",
                     "--methods", "base,kext", "--checkpoint", str(ckpt), "--threads", "1", "--json", str(out)]) == 0
        report = json.loads(out.read_text())
        if dataset == "soon":
            assert "largest box" in report["agent"]["grounding"]["rule"]  # no head beside this checkpoint yet
        else:
            assert report["agent"]["grounding"]["head"] == str(tmp_path / "ref_grounding.pt")
        base, kext = report["results"]
        assert {"RGS", "RGSPL", "SR"} <= set(base) and "RGS" in kext["paired_vs_base"]
        header = out.with_suffix(".md").read_text().splitlines()[0]
        assert "| RGS | RGSPL |" in header and "RGS - base" in header
        rows = [json.loads(l) for l in out.with_suffix(".episodes.jsonl").read_text().splitlines()]
        assert all(r["metrics"]["RGS"] <= r["metrics"]["SR"] for r in rows)


# ------------------------------------------------------------------ object-goal fine-tunes


def test_an_empty_split_writes_its_own_empty_file(world, tmp_path):
    """Regression: the writer named a split's file from its last row, so an empty split overwrote the
    previous split's file."""
    import os

    from avln.world.object_tasks import ObjectTaskConfig, write_tasks

    for name in ("houses", "connectivity", "objects", "world.json"):
        os.symlink((world / name).resolve(), tmp_path / name)
    meta = json.loads((world / "world.json").read_text())
    cfg = ObjectTaskConfig(train_per_house=3, val_seen_per_house=0, val_unseen_per_house=0)
    counts = write_tasks(tmp_path, "reverie", cfg, houses=(list(meta["splits"]["train"]), []))
    assert counts["train"] > 0 and counts["val_seen"] == counts["val_unseen"] == 0
    assert len(load_dataset("reverie", "train", tmp_path)) == counts["train"]
    assert load_dataset("reverie", "val_seen", tmp_path) == []


@pytest.mark.parametrize("kind", ["reverie", "soon"])
def test_generated_object_items_are_new_episodes_of_train_houses(world, kind):
    from avln.agent.finetune import generated_object_items

    items = generated_object_items(world, kind, 6, salt=1)
    assert items == generated_object_items(world, kind, 6, salt=1)  # deterministic
    assert items != generated_object_items(world, kind, 6, salt=2)
    meta = json.loads((world / "world.json").read_text())
    own = {(it.scan, it.path[0], it.obj_id) for s in ("train", "val_seen") for it in load_dataset(kind, s, world)}
    assert items and all(it.dataset == kind and it.scan in meta["splits"]["train"] for it in items)
    assert not own & {(it.scan, it.path[0], it.obj_id) for it in items}  # validation stays unseen
    assert len({it.instr_id for it in items}) == len(items)
    for it in items:
        assert it.path[-1] in it.extra["end_panos"]
    with pytest.raises(ValueError, match="salt 0"):
        generated_object_items(world, kind, 6, salt=0)


def test_a_multi_task_trainer_teaches_each_item_its_own_task(world):
    from avln.agent.finetune import parse_tasks, training_items
    from avln.agent.train_config import AgentTrainConfig
    from avln.agent.trainer import Trainer
    from avln.graph import DataError

    assert parse_tasks("reverie, soon,reverie") == ("reverie", "soon")
    with pytest.raises(Exception, match="no fine-tune recipe for r2r"):
        parse_tasks("reverie,r2r")
    cfg = AgentTrainConfig(task="reverie,soon,cvdn", aug_paths=0)
    trainer = Trainer(None, [], world / "connectivity", None, cfg)
    assert trainer.max_steps == 30 and list(trainer.tasks) == ["reverie", "soon", "cvdn"]
    items = training_items("reverie,soon", world, AgentTrainConfig(task="reverie,soon", aug_paths=2))
    assert {it.dataset for it in items} == {"reverie", "soon"}
    eps = trainer.new_episodes(items[:1] + items[-1:])
    assert [ep.env.max_steps for ep in eps] == [15, 20]  # each item's own step limit
    for ep, it in zip(eps, (items[0], items[-1])):  # the teacher walks to a viewpoint that sees the target
        while not ep.env.done:
            a = ep.task.teacher_action(ep.obs, ep.env.trajectory)
            if a < 0:
                break
            ep.obs = ep.env.step(a)
        assert ep.env.trajectory[-1] in it.extra["end_panos"]
    r2r = load_dataset("r2r", "val_seen", world)[0]
    with pytest.raises(DataError, match="trains for reverie, soon, cvdn"):
        trainer.task_of(r2r)


def test_finetune_for_two_object_tasks_ships_one_checkpoint(world, tmp_path):
    from tiny_setup import untrained_checkpoint

    from avln.agent.checkpoint import load_reference
    from avln.cli import main

    init = untrained_checkpoint(world, tmp_path / "ref.pt")
    out = tmp_path / "run"
    assert main(["train", "finetune", "--task", "reverie,soon", "--world", str(world), "--init", str(init),
                 "--out", str(out), "--teacher-iters", "2", "--mixed-iters", "1", "--aug-paths", "1",
                 "--agent-batch-size", "4", "--eval-every", "100", "--eval-items", "4"]) == 0
    tuned = load_reference(out / "reference_reverie_soon.pt")
    card = json.loads((out / "reference_reverie_soon.json").read_text())
    assert card["task"] == "reverie,soon" and tuned.agent.cfg.max_history == 30
    assert set(card["paired_vs_base"]) == {f"{t}/{s}" for t in ("reverie", "soon") for s in ("val_seen", "val_unseen")}
    for t in ("reverie", "soon"):
        assert card["paired_vs_base"][f"{t}/val_unseen"]["n"] == len(load_dataset(t, "val_unseen", world))


def test_a_packaged_checkpoints_head_lives_beside_it(tmp_path):
    from avln.agent.checkpoint import default_checkpoint_path
    from avln.grounding import head_path

    packaged = default_checkpoint_path().parent
    assert head_path("reference", None) == packaged / "reference_grounding.pt"
    assert head_path("reference", "reference_cvdn") == packaged / "reference_cvdn_grounding.pt"  # a bare name
    assert head_path("duet", str(tmp_path / "run" / "duet.pt")) == tmp_path / "run" / "duet_grounding.pt"
