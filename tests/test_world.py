"""Embedded world: layout, graph, renderer, store, tasks, CLI and the continuous environment."""

from __future__ import annotations

import json
import math
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import numpy as np
import pytest

from avln.commands import world as world_command
from avln.geometry import CAMERA_VFOV, NUM_VIEWS, view_elevation, view_heading, wrap_angle
from avln.graph import DataError, list_scans, load_graph
from avln.world.build import WorldConfig
from avln.world.continuous import Action, ContinuousEnv, Pose
from avln.world.house import generate_house, load_house, wall_boxes
from avln.world.navgraph import build_navgraph, connectivity_json
from avln.world.render import Scene, camera_frame, render_panorama
from avln.world.furniture import COLOURS
from avln.world.store import PanoramaStore, dense_classes
from avln.world.tasks import sample_tasks

TINY = WorldConfig.from_preset("tiny")


def cli_main(argv: list[str]) -> int:
    """Run ``avln world ...`` through the command module alone (independent of other command groups)."""
    import argparse

    parser = argparse.ArgumentParser(prog="avln")
    world_command.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DataError as exc:
        print(f"avln: error: {exc}", file=sys.stderr)
        return 2


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """A tiny world built once through the CLI (3 houses, 32 px)."""
    out = tmp_path_factory.mktemp("world") / "tiny"
    assert cli_main(["world", "build", "--preset", "tiny", "--seed", "5", "--out", str(out), "--workers", "1",
                     "--quiet"]) == 0
    return out


@pytest.fixture(scope="session")
def scene(world):
    return Scene(load_house(world / "houses" / "house00.json"))


def _segments_cross(p, q, box) -> bool:
    """Does the 2D segment p-q pass through the axis-aligned rectangle box = (x0, y0, x1, y1)? (slab test)"""
    t0, t1 = 0.0, 1.0
    for a in range(2):
        d = q[a] - p[a]
        lo, hi = box[a], box[a + 2]
        if abs(d) < 1e-12:
            if not lo < p[a] < hi:
                return False
            continue
        ta, tb = sorted(((lo - p[a]) / d, (hi - p[a]) / d))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 >= t1:
            return False
    return True


# ------------------------------------------------------------------------------------------ layout


def test_generation_is_deterministic_and_seed_dependent():
    a = generate_house("h", 11, TINY.house_size, TINY.rooms).to_json()
    b = generate_house("h", 11, TINY.house_size, TINY.rooms).to_json()
    c = generate_house("h", 12, TINY.house_size, TINY.rooms).to_json()
    assert a == b
    assert a != c
    house = generate_house("h", 11)
    s1, s2 = Scene(house), Scene(house)
    n1 = build_navgraph(house, s1, np.random.default_rng(0))
    n2 = build_navgraph(house, s2, np.random.default_rng(0))
    assert connectivity_json(n1) == connectivity_json(n2)
    t1 = sample_tasks(house, n1, 3, np.random.default_rng(1))
    t2 = sample_tasks(house, n2, 3, np.random.default_rng(1))
    assert [t["instructions"] for t in t1] == [t["instructions"] for t in t2]


def test_houses_have_varied_rooms_objects_and_textures():
    houses = [generate_house(f"h{i}", 100 + i) for i in range(6)]
    types = {r.type for h in houses for r in h.rooms}
    floors = {r.floor.kind for h in houses for r in h.rooms}
    walls = {r.wall.kind for h in houses for r in h.rooms}
    cats = {o.category for h in houses for o in h.objects}
    assert {"kitchen", "bedroom", "bathroom", "living room"} <= types
    assert len(floors) >= 4 and len(walls) >= 4 and len(cats) >= 12
    for h in houses:
        assert len(h.doors) >= len(h.rooms) - 1  # spanning tree of doorways
        for o in h.objects:  # furniture stays inside its room
            room = next(r for r in h.rooms if r.id == o.room)
            x0, y0, x1, y1 = o.footprint()
            assert room.x0 - 1e-6 <= x0 and x1 <= room.x1 + 1e-6 and room.y0 - 1e-6 <= y0 and y1 <= room.y1 + 1e-6


# ------------------------------------------------------------------------------------------ graph


def test_connectivity_files_load_and_edges_never_cross_walls(world):
    scans = list_scans(world / "connectivity")
    assert scans == sorted(json.loads((world / "world.json").read_text())["splits"]["train"] +
                           json.loads((world / "world.json").read_text())["splits"]["val_unseen"])
    for scan in scans:
        house = load_house(world / "houses" / f"{scan}.json")
        scene = Scene(house)
        graph = load_graph(world / "connectivity", scan)
        assert len(graph.viewpoints) >= 5
        solid = [b[2:6] for b in wall_boxes(house) if b[6] < 1.0]
        solid += [o.footprint() for o in house.objects if o.category != "painting"]
        for a in graph.viewpoints:
            pa = graph.position(a)
            assert pa[2] == pytest.approx(1.5)
            assert not any(_segments_cross(pa[:2], pa[:2] + 1e-3, b) for b in solid)  # viewpoint on free floor
            assert graph.neighbours(a), f"{a} is isolated"
            for b in graph.neighbours(a):
                pb = graph.position(b)
                assert 0.5 < np.linalg.norm(pa - pb) <= 2.7 + 1e-6
                for z in (0.15, 0.5, 1.0, 1.5):  # MuJoCo ray casts
                    assert scene.segment_clear([pa[0], pa[1], z], [pb[0], pb[1], z])
                assert not any(_segments_cross(pa[:2], pb[:2], box) for box in solid), (a, b)
        # the graph is connected
        start = next(iter(graph.viewpoints))
        assert all(math.isfinite(graph.distance(start, v)) for v in graph.viewpoints)


def test_mp3d_pose_format(world):
    items = json.loads((world / "connectivity" / "house00_connectivity.json").read_text())
    for it in items:
        assert set(it) == {"image_id", "pose", "included", "visible", "unobstructed", "height"}
        pose = np.array(it["pose"]).reshape(4, 4)
        assert np.allclose(pose[3], [0, 0, 0, 1]) and pose[2, 3] == pytest.approx(it["height"])
        assert len(it["unobstructed"]) == len(items) == len(it["visible"])
        assert all(v for u, v in zip(it["unobstructed"], it["visible"]) if u)  # reachable implies visible


# ------------------------------------------------------------------------------------------ tasks


def test_tasks_are_shortest_paths_in_r2r_format(world):
    meta = json.loads((world / "world.json").read_text())
    train_scans, unseen_scans = set(meta["splits"]["train"]), set(meta["splits"]["val_unseen"])
    assert train_scans and unseen_scans and not train_scans & unseen_scans
    ids = set()
    pairs = {}
    for split in ("train", "val_seen", "val_unseen"):
        items = json.loads((world / "r2r" / f"R2R_{split}.json").read_text())
        assert items, split
        pairs[split] = {(t["scan"], t["path"][0], t["path"][-1]) for t in items}
        for t in items:
            assert set(t) == {"distance", "scan", "path_id", "path", "heading", "instructions"}
            assert t["scan"] in (unseen_scans if split == "val_unseen" else train_scans)
            g = load_graph(world / "connectivity", t["scan"])
            assert 4 <= len(t["path"]) <= 7 and 5.0 <= t["distance"] <= 20.0
            assert g.path_length(t["path"]) == pytest.approx(g.distance(t["path"][0], t["path"][-1]), abs=1e-6)
            assert t["distance"] == pytest.approx(g.path_length(t["path"]), abs=0.01)
            for u, v in zip(t["path"], t["path"][1:]):
                assert v in g.neighbours(u)
            assert len(t["instructions"]) == 3 and len(set(t["instructions"])) == 3
            assert 0.0 <= t["heading"] < 2 * math.pi
            assert t["path_id"] not in ids
            ids.add(t["path_id"])
    assert not pairs["train"] & pairs["val_seen"]


def test_instructions_name_goal_room_and_turns_match_geometry(world):
    from avln.world.instructions import path_facts, turn_word
    from avln.world.navgraph import NavData, NavViewpoint

    assert turn_word(math.radians(90)) == "right" and turn_word(math.radians(-90)) == "left"
    assert turn_word(math.radians(10)) is None and turn_word(math.radians(180)) == "around"
    items = json.loads((world / "r2r" / "R2R_train.json").read_text())
    for t in items:
        house = load_house(world / "houses" / f"{t['scan']}.json")
        layout = json.loads((world / "houses" / f"{t['scan']}.json").read_text())
        vps = [NavViewpoint(**v) for v in layout["viewpoints"]]
        nav = NavData(t["scan"], vps)
        index = {v.id: i for i, v in enumerate(vps)}
        facts = path_facts(house, nav, [index[v] for v in t["path"]], t["heading"])
        goal_room = facts.rooms[-1].type
        assert any(goal_room in s for s in t["instructions"])  # the goal room is named
        if facts.goal_obj is not None:
            assert any(facts.goal_obj.category in s.lower() or "tv" in s.lower() for s in t["instructions"])
        # the goal object really is next to the goal viewpoint
        if facts.goal_obj is not None:
            goal = vps[index[t["path"][-1]]]
            assert math.dist((goal.x, goal.y), (facts.goal_obj.x, facts.goal_obj.y)) < 2.3
        # a start turn word agrees with the heading change to the first step
        g = load_graph(world / "connectivity", t["scan"])
        p0, p1 = g.position(t["path"][0]), g.position(t["path"][1])
        rel = wrap_angle(math.atan2(p1[0] - p0[0], p1[1] - p0[1]) - t["heading"])
        if 0.9 < rel < 2.5:
            assert facts.start_turn == "right"
        elif -2.5 < rel < -0.9:
            assert facts.start_turn == "left"
        # turns along the path: clockwise heading change = right
        pts = [g.position(v) for v in t["path"]]
        hs = [math.atan2(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:])]
        for k, turn in enumerate(facts.turns):
            change = wrap_angle(hs[k + 1] - hs[k])
            if 0.9 < change < 2.5:
                assert turn == "right"
            elif -2.5 < change < -0.9:
                assert turn == "left"
            elif abs(change) < 0.8:
                assert turn is None


# ------------------------------------------------------------------------------------------ rendering


def test_camera_convention_and_overlap(scene):
    # heading 0 looks along +y, heading 90 degrees along +x, positive elevation looks up
    assert np.allclose(-camera_frame(0.0, 0.0)[:, 2], [0, 1, 0])
    assert np.allclose(-camera_frame(math.pi / 2, 0.0)[:, 2], [1, 0, 0], atol=1e-12)
    assert -camera_frame(0.0, 0.5)[2, 2] > 0
    house = scene.house
    room = max(house.rooms, key=lambda r: r.area)
    pos = (*room.centre, 1.5)
    size = 128
    # consecutive horizon views overlap: the ray 15 degrees right of view i is 15 degrees left of view i+1
    # (pixel centres 93.5 and 34.5 sit 14.9 degrees either side of the optical axis; depth is z-depth)
    col_r = int(size / 2 * (1 + math.tan(math.radians(15)) / math.tan(CAMERA_VFOV / 2)))
    col_l = size - 1 - col_r
    deps = [scene.render(pos, view_heading(12 + k), 0.0, (size, size), "depth") for k in range(12)]
    match = sum(deps[k][size // 2, col_r] == pytest.approx(deps[(k + 1) % 12][size // 2, col_l], rel=0.03)
                for k in range(12))
    assert match >= 10  # allow a depth edge falling between the two pixels
    # and the two pixels are not always the same (the test would pass on a blank scene otherwise)
    assert len({round(float(d[size // 2, col_r]), 2) for d in deps}) > 4


def test_segmentation_sees_objects_where_geometry_puts_them(scene):
    house = scene.house
    checked = 0
    for o in house.objects:
        room = next(r for r in house.rooms if r.id == o.room)
        cam = np.array([*room.centre, 1.5])
        target = np.array([o.x, o.y, o.z + o.h * 0.5 if o.category == "painting" else o.h * 0.4])
        direction = target - cam
        dist = float(np.linalg.norm(direction))
        hit, gid = scene.ray(cam, direction / dist)
        if gid < 0 or scene.geom_object[gid] != o.id:
            continue  # hidden behind something
        h = math.atan2(direction[0], direction[1])
        e = math.atan2(direction[2], math.hypot(direction[0], direction[1]))
        seg = scene.segment(cam, h, e, (33, 33))
        assert seg["object"][16, 16] == o.id, o.name
        assert seg["room"][16, 16] == o.room
        assert (seg["object"] == o.id).sum() < 33 * 33  # the object does not fill the view: the mask is local
        checked += 1
    assert checked >= 2


def test_navigable_views_agree_with_renderer(world):
    scan = "house00"
    graph = load_graph(world / "connectivity", scan)
    scene = Scene(load_house(world / "houses" / f"{scan}.json"))
    size = 48
    f = size / 2 / math.tan(CAMERA_VFOV / 2)
    for vp in list(graph.viewpoints)[:6]:
        pos = graph.position(vp)
        for cand in graph.candidates(vp):
            ix = cand.view_index
            frame = camera_frame(view_heading(ix), view_elevation(ix))
            rel = frame.T @ (graph.position(cand.viewpoint) - pos)  # camera coords: right, up, backward
            z = -rel[2]
            assert z > 0
            u, v = size / 2 + f * rel[0] / z, size / 2 - f * rel[1] / z
            assert 0 <= u < size and 0 <= v < size, (vp, cand)
            depth = scene.render(pos, view_heading(ix), view_elevation(ix), (size, size), "depth")
            assert depth[int(v), int(u)] >= z - 0.3  # nothing in front of the neighbour: free line of sight


def test_render_panorama_headless(scene):
    room = max(scene.house.rooms, key=lambda r: r.area)
    pano = render_panorama(scene, (*room.centre, 1.5), 40)
    assert pano.shape == (NUM_VIEWS, 40, 40, 3) and pano.dtype == np.uint8
    assert pano.std() > 10  # textured, lit scene, not a blank buffer
    assert not np.array_equal(pano[12], pano[18])
    with pytest.raises(ValueError, match="render mode"):
        scene.render((*room.centre, 1.5), 0.0, 0.0, (8, 8), "normals")
    with pytest.raises(ValueError, match="image size"):
        scene.render((*room.centre, 1.5), 0.0, 0.0, (4000, 4000))
    # image rows run top to bottom: looking up (+30) the top pixel is ceiling, looking down the bottom is floor
    import mujoco

    def name(gid: int) -> str:
        return mujoco.mj_id2name(scene.model, mujoco.mjtObj.mjOBJ_GEOM, int(gid)) or ""

    for k in range(0, 12, 3):
        up = scene.render((*room.centre, 1.5), view_heading(24 + k), view_elevation(24 + k), (40, 40), "seg")
        down = scene.render((*room.centre, 1.5), view_heading(k), view_elevation(k), (40, 40), "seg")
        assert name(up[0, 20]).endswith("ceiling")
        # the bottom row looks 60 degrees down from 1.5 m (the floor 0.9 m ahead), the top row straight
        # ahead: the one is mostly floor, the other shows none (furniture may cover a few bottom pixels)
        bottom, top = [name(g) for g in down[39]], [name(g) for g in down[0]]
        assert sum(n.endswith("floor") for n in bottom) > len(bottom) / 2, bottom
        assert not any(n.endswith(("floor", "ceiling")) for n in top), top
        assert not any(n.endswith("ceiling") for n in bottom) and not any(n.endswith("floor") for n in (name(g) for g in up[0]))


# ------------------------------------------------------------------------------------------ store


def test_store_panoramas_and_labels(world):
    meta = json.loads((world / "world.json").read_text())
    store = PanoramaStore(world)
    assert store.scans == sorted(meta["splits"]["train"] + meta["splits"]["val_unseen"])
    graph = load_graph(world / "connectivity", "house00")
    assert sorted(store.viewpoints("house00")) == sorted(graph.viewpoints)
    layout = json.loads((world / "houses" / "house00.json").read_text())
    house = load_house(world / "houses" / "house00.json")
    rooms = {r.id: r.type for r in house.rooms}
    agree = total = 0
    for v in layout["viewpoints"]:
        pano = store.panorama("house00", v["id"])
        assert pano.shape == (NUM_VIEWS, meta["image_size"], meta["image_size"], 3) and pano.dtype == np.uint8
        lab = store.labels("house00", v["id"])
        assert lab["room"].shape == (NUM_VIEWS,) and lab["objects"].shape == (NUM_VIEWS, len(meta["object_categories"]))
        assert lab["objects"].dtype == bool and np.all(lab["depth"] > 0.05) and np.all(lab["depth"] < 20)
        assert lab["objects"].any()
        if v["room"] >= 0:
            # looking down (row 0) a viewpoint sees mostly its own room's floor
            agree += int(np.sum(lab["room"][:12] == meta["room_types"].index(rooms[v["room"]])))
            total += 12
    assert agree / total > 0.7
    ids, allp = store.all_panoramas("house00")
    assert allp.shape[0] == len(ids) and np.array_equal(allp[ids.index(layout["viewpoints"][0]["id"])],
                                                        store.panorama("house00", layout["viewpoints"][0]["id"]))
    # stored RGB equals a fresh render
    vp = layout["viewpoints"][0]
    fresh = render_panorama(Scene(house), (vp["x"], vp["y"], 1.5), meta["image_size"])
    assert np.array_equal(fresh, store.panorama("house00", vp["id"]))


def test_store_dense_label_maps_agree_with_view_labels(world):
    """seg_class ids name what the per-view labels say is visible; looking down shows the room's floor kind."""
    store = PanoramaStore(world)
    meta = json.loads((world / "world.json").read_text())
    house = load_house(world / "houses" / "house00.json")
    classes = dense_classes()
    n_cat = len(meta["object_categories"])
    rooms = {r.id: r for r in house.rooms}
    floor_ok = floor_total = 0
    layout = json.loads((world / "houses" / "house00.json").read_text())
    for v in layout["viewpoints"]:
        dense = store.dense_labels("house00", v["id"])
        lab = store.labels("house00", v["id"])
        size = meta["label_size"]
        assert dense["seg_class"].shape == (NUM_VIEWS, size, size) and dense["seg_colour"].dtype == np.uint8
        assert dense["seg_class"].max() < len(classes) and dense["seg_colour"].max() <= len(COLOURS)
        thresh = max(1, int(0.01 * size * size))
        for i in range(NUM_VIEWS):
            counts = np.bincount(dense["seg_class"][i].ravel(), minlength=len(classes))[1:1 + n_cat]
            np.testing.assert_array_equal(counts >= thresh, lab["objects"][i])
            # every object pixel has a colour, no structure pixel has one
            is_obj = (dense["seg_class"][i] >= 1) & (dense["seg_class"][i] <= n_cat)
            assert np.array_equal(is_obj, dense["seg_colour"][i] > 0)
        if v["room"] >= 0:
            want = classes.index(f"floor:{rooms[v['room']].floor.kind}")
            floors = [i for i in range(len(classes)) if classes[i].startswith("floor:")]
            for i in range(12):  # looking down: of the floor pixels, most are this room's floor kind
                counts = np.bincount(dense["seg_class"][i].ravel(), minlength=len(classes))[floors]
                if counts.sum():
                    floor_ok += int(floors[int(counts.argmax())] == want)
                    floor_total += 1
    assert floor_total > 0 and floor_ok / floor_total > 0.7


def test_store_errors(world, tmp_path):
    store = PanoramaStore(world)
    with pytest.raises(DataError, match="unknown scan"):
        store.panorama("nohouse", "x")
    with pytest.raises(DataError, match="not in panorama store"):
        store.labels("house00", "house00_999")
    with pytest.raises(DataError, match="no panorama store"):
        PanoramaStore(tmp_path)


def test_world_json_and_config_errors(world):
    meta = json.loads((world / "world.json").read_text())
    assert meta["seed"] == 5 and meta["preset"] == "tiny" and meta["image_size"] == 32
    assert meta["counts"]["instructions"]["val_unseen"] == 3 * meta["counts"]["paths"]["val_unseen"]
    assert "sofa" in meta["object_categories"] and "kitchen" in meta["room_types"]
    with pytest.raises(ValueError, match="unknown world preset"):
        WorldConfig.from_preset("huge")
    with pytest.raises(ValueError):
        WorldConfig.from_preset("tiny").with_houses(1)
    assert WorldConfig.from_preset("default").with_houses(24).val_unseen_houses == 6


# ------------------------------------------------------------------------------------------ CLI


def test_cli_show_and_map(world, tmp_path, capsys, monkeypatch):
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    vp = load_graph(world / "connectivity", "house00").viewpoints
    first = next(iter(vp))
    assert cli_main(["world", "show", str(world), "--scan", "house00", "--viewpoint", first,
                     "--out", str(tmp_path / "p.png")]) == 0
    img = mpimg.imread(tmp_path / "p.png")
    assert img.shape[0] == 3 * 32 + 4 and img.shape[1] == 12 * 32 + 22
    pid = json.loads((world / "r2r" / "R2R_train.json").read_text())[0]
    figures = []  # the map's figure, kept for inspection instead of closed
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))
    assert cli_main(["world", "map", str(world), "--scan", pid["scan"], "--path-id", str(pid["path_id"]),
                     "--out", str(tmp_path / "m.png")]) == 0
    monkeypatch.undo()
    assert (tmp_path / "m.png").stat().st_size > 5000
    # what the map shows: the house's rooms, every graph edge, every viewpoint, the path from start to goal
    (fig,) = figures
    (ax,) = fig.axes
    graph = load_graph(world / "connectivity", pid["scan"])
    house = load_house(world / "houses" / f"{pid['scan']}.json")
    xy = {v: graph.position(v)[:2] for v in graph.viewpoints}
    edges = {frozenset(map(tuple, np.round(l.get_xydata(), 6))) for l in ax.lines if l.get_color() == "#3a7bd5"}
    assert edges == {frozenset({tuple(np.round(xy[a], 6)), tuple(np.round(xy[b], 6))})
                     for a in graph.viewpoints for b in graph.neighbours(a) if a < b}
    (route,) = [l for l in ax.lines if l.get_color() == "#e02020"]
    np.testing.assert_allclose(route.get_xydata(), [xy[v] for v in pid["path"]])
    points, start, goal = ax.collections
    assert {tuple(np.round(p, 6)) for p in points.get_offsets()} == {tuple(np.round(p, 6)) for p in xy.values()}
    np.testing.assert_allclose(start.get_offsets(), [xy[pid["path"][0]]])
    np.testing.assert_allclose(goal.get_offsets(), [xy[pid["path"][-1]]])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["start", "goal"]
    x0, y0, x1, y1 = house.bounds
    assert ax.get_xlim() == pytest.approx((x0 - 0.3, x1 + 0.3)) and ax.get_ylim() == pytest.approx((y0 - 0.3, y1 + 0.3))
    room_labels = [t.get_text().split("\n")[0] for t in ax.texts if "\n" in t.get_text()]
    assert sorted(room_labels) == sorted(r.type for r in house.rooms)
    assert ax.get_title().startswith(f"{pid['scan']} path {pid['path_id']}: {pid['instructions'][0][:40]}")
    plt.close(fig)
    assert cli_main(["world", "show", str(world), "--scan", "nohouse", "--viewpoint", first,
                     "--out", str(tmp_path / "x.png")]) == 2
    assert cli_main(["world", "map", str(world), "--scan", "house00", "--path-id", "99999",
                     "--out", str(tmp_path / "x.png")]) == 2
    assert "error" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ continuous


@pytest.fixture(scope="session")
def cenv(world):
    return ContinuousEnv(world, "house00")


def _free_pose(env: ContinuousEnv) -> Pose:
    vp = next(iter(env.graph.viewpoints))
    p = env.graph.position(vp)
    return Pose(float(p[0]), float(p[1]), 0.0)


def test_continuous_actions_and_collision(cenv):
    cenv.reset(_free_pose(cenv))
    h0 = cenv.pose.heading
    cenv.step(Action.TURN_RIGHT)
    assert cenv.pose.heading == pytest.approx((h0 + math.radians(15)) % (2 * math.pi))
    cenv.step(Action.TURN_LEFT)
    cenv.step(Action.TURN_LEFT)
    assert wrap_angle(cenv.pose.heading - h0) == pytest.approx(-math.radians(15))
    # forward moves exactly 0.25 m along the heading when free
    for _ in range(24):
        start = (cenv.pose.x, cenv.pose.y)
        _, _, info = cenv.step(Action.FORWARD)
        if not info["collided"]:
            expect = (start[0] + 0.25 * math.sin(cenv.pose.heading), start[1] + 0.25 * math.cos(cenv.pose.heading))
            assert (cenv.pose.x, cenv.pose.y) == pytest.approx(expect)
    # walking into walls for a long time never leaves the navigable floor or passes through a wall
    house = cenv.house
    solid = [b[2:6] for b in wall_boxes(house) if b[6] < 1.0]
    rng = np.random.default_rng(0)
    collided = 0
    for _ in range(300):
        prev = (cenv.pose.x, cenv.pose.y)
        a = Action.FORWARD if rng.random() < 0.8 else Action(int(rng.integers(2, 4)))
        _, done, info = cenv.step(a)
        collided += info["collided"]
        assert cenv.plan.is_navigable(cenv.pose.x, cenv.pose.y)
        assert not any(_segments_cross(prev, (cenv.pose.x, cenv.pose.y), b) for b in solid)
    assert collided > 0
    obs, done, _ = cenv.step(Action.STOP)
    assert done
    with pytest.raises(RuntimeError):
        cenv.step(Action.FORWARD)


def test_laser_scan_convention(cenv):
    pose = _free_pose(cenv)
    cenv.reset(pose)
    scan = cenv.laser_scan()
    assert scan.shape == (1440,) and scan.dtype == np.float32
    assert np.all(scan > 0) and np.all(scan <= 4.8)
    # beam i points i/4 degrees clockwise: after turning right 90 degrees, beam 0 sees what beam 360 saw
    turned = cenv.laser_scan(Pose(pose.x, pose.y, pose.heading + math.pi / 2))
    assert turned[0] == pytest.approx(scan[360], abs=1e-4)
    assert np.allclose(np.roll(scan, -360), turned, atol=1e-4)
    # beam 0 agrees with a direct MuJoCo ray along the heading (+y at heading 0)
    d, _ = cenv.scene.ray([pose.x, pose.y, cenv.cfg.laser_height], [0.0, 1.0, 0.0])
    assert scan[0] == pytest.approx(min(d, 4.8), abs=1e-4)
    # and never exceeds the distance to the walls of the room (furniture can only shorten it)
    room = cenv.house.room_at(pose.x, pose.y)
    if room is not None:
        assert scan[0] <= room.y1 - pose.y + 1e-3


def test_subgoals_geodesic_and_episodes(world, cenv):
    eps = ContinuousEnv.load_episodes(world, "train", "house00")
    items = [t for t in json.loads((world / "r2r" / "R2R_train.json").read_text()) if t["scan"] == "house00"]
    assert len(eps) == 3 * len(items) and eps[0].instruction == items[0]["instructions"][0]
    ep = eps[0]
    obs = cenv.reset(ep)
    assert obs["pose"].heading == pytest.approx(ep.start.heading)
    for sg in obs["subgoals"]:
        p = cenv.graph.position(sg.viewpoint)
        h = cenv.pose.heading + sg.rel_heading
        assert (cenv.pose.x + sg.distance * math.sin(h), cenv.pose.y + sg.distance * math.cos(h)) == \
            pytest.approx((p[0], p[1]), abs=1e-6)
        assert sg.distance <= 4.8
    assert obs["subgoals"], "a viewpoint always has reachable neighbours"
    arr = cenv.subgoal_array()
    assert arr.shape == (len(obs["subgoals"]), 2) and arr[0, 0] == pytest.approx(obs["subgoals"][0].distance)
    geo = cenv.distance_to_goal()
    euclid = math.dist((ep.start.x, ep.start.y), ep.goal)
    assert geo >= euclid - 0.1
    ref = sum(math.dist(a, b) for a, b in zip(ep.reference_path, ep.reference_path[1:]))
    assert geo <= ref + 0.5
    cenv.pose = Pose(ep.goal[0], ep.goal[1], 0.0)
    _, done, info = cenv.step(Action.STOP)
    assert done and info["success"] and info["distance_to_goal"] < 0.2
    with pytest.raises(DataError):
        cenv.reset(ContinuousEnv.load_episodes(world, "val_unseen")[0])  # another house
    with pytest.raises(DataError):
        cenv.reset(Pose(-50.0, -50.0, 0.0))
    with pytest.raises(DataError):
        ContinuousEnv(world, "nohouse")


def test_continuous_render_sizes(cenv):
    cenv.reset(_free_pose(cenv))
    out = cenv.render(size=(48, 64))
    assert out["rgb"].shape == (48, 64, 3) and out["depth"].shape == (48, 64)
    assert out["depth"].min() > 0.1


def test_rebuild_with_keep_is_identical_and_reuses_stores(world, tmp_path):
    import shutil

    copy = tmp_path / "w"
    shutil.copytree(world, copy)
    before = {p.name: p.read_bytes() for p in (copy / "r2r").glob("*.json")}
    conn = (copy / "connectivity" / "house00_connectivity.json").read_bytes()
    store_mtime = (copy / "panoramas" / "house00.h5").stat().st_mtime_ns
    shutil.copy(copy / "panoramas" / "house00.h5", copy / "panoramas" / "house99.h5")  # left by a bigger build
    assert cli_main(["world", "build", "--preset", "tiny", "--seed", "5", "--out", str(copy), "--workers", "1",
                     "--quiet", "--keep"]) == 0
    meta = json.loads((copy / "world.json").read_text())
    assert all(h["reused"] for h in meta["houses"].values())
    assert (copy / "panoramas" / "house00.h5").stat().st_mtime_ns == store_mtime
    assert {p.name: p.read_bytes() for p in (copy / "r2r").glob("*.json")} == before  # deterministic tasks
    assert (copy / "connectivity" / "house00_connectivity.json").read_bytes() == conn
    assert "house99" not in PanoramaStore(copy).scans


@pytest.fixture(scope="module")
def other_world(tmp_path_factory) -> Path:
    """A second tiny world (another seed, 2 houses): extra training data for `world`."""
    other = tmp_path_factory.mktemp("other") / "other"
    assert cli_main(["world", "build", "--preset", "tiny", "--seed", "6", "--houses", "2", "--out", str(other),
                     "--workers", "1", "--quiet"]) == 0
    return other


def test_vit_world_for_pretraining_must_not_hold_held_out_houses(world, other_world, tmp_path):
    """`avln train vit --vit-world`: every house of another world, refused if it repeats a val_unseen house."""
    from avln.agent.pretrain_vit import house_seeds, pretraining_scans, train_scans

    assert pretraining_scans(world, None) == (world, train_scans(world))
    with pytest.raises(ValueError, match="held-out houses"):
        pretraining_scans(world, world)  # same seed: the same houses, val_unseen included
    other = other_world
    source, scans = pretraining_scans(world, other)
    assert source == other and scans == sorted(house_seeds(other)) and len(scans) == 2  # train and unseen alike
    with pytest.raises(FileNotFoundError, match="embedded world"):
        pretraining_scans(world, tmp_path)


def test_agent_world_items_graphs_and_training_steps(world, other_world, tmp_path):
    """`avln train agent --agent-world`: another world's houses join the training set under renamed scans,
    with their graphs merged next to WORLD's; a world repeating a val_unseen house is refused."""

    from avln.agent.augment import extra_world_items, merged_connectivity
    from avln.agent.data import load_items
    from avln.agent.features import FeatureBank
    from avln.agent.train import AgentTrainConfig, Trainer, build_agent, evaluate
    from avln.graph import load_graph

    with pytest.raises(ValueError, match="held-out houses"):
        extra_world_items(world, world, 1)
    from avln.agent.train import with_agent_worlds

    with pytest.raises(ValueError, match="distinct names"):  # would share scan names and a feature cache
        with_agent_worlds(None, world, tmp_path, AgentTrainConfig(agent_worlds=(str(other_world),) * 2), None, ())
    items = extra_world_items(world, other_world, paths_per_house=2)
    own = [it for s in ("train", "val_seen", "val_unseen") for it in load_items(other_world, s)]
    n_train_houses = len(json.loads((other_world / "world.json").read_text())["splits"]["train"])
    assert len(items) == len(own) + 3 * 2 * n_train_houses
    assert {it.scan for it in items} == {f"{it.scan}@other" for it in own}
    assert len({it.instr_id for it in items}) == len(items)
    conn = merged_connectivity(world, [other_world], tmp_path / "conn")
    for it in items[:3] + own[:1]:
        scan = it.scan.split("@")[0]
        assert load_graph(conn, f"{scan}@other").viewpoints.keys() == \
            load_graph(other_world / "connectivity", scan).viewpoints.keys()
    assert load_graph(conn, "house00").viewpoints.keys() == load_graph(world / "connectivity", "house00").viewpoints.keys()
    # a training step and a rollout over both worlds' items (random features: only the plumbing is tested)
    mine = load_items(world, "train")[:4]
    rng = np.random.default_rng(0)
    keys = [(s, v) for s in {it.scan for it in mine + items} for v in load_graph(conn, s).viewpoints]
    bank = FeatureBank((12,), {k: i for i, k in enumerate(keys)},
                       rng.normal(size=(len(keys), 1, 36, 8)).astype(np.float16))
    cfg = AgentTrainConfig(hidden=16, heads=2, xmodal_layers=1, lang_layers=1, min_word_count=1)
    agent = build_agent(mine + items, cfg, img_dim=8)
    loss = Trainer(agent, mine + items, conn, bank, cfg).teacher_loss(mine[:2] + items[:2])
    assert bool(loss.isfinite())
    assert evaluate(agent, items[:3], conn, bank)["n"] == 3


def test_world_sha256_ignores_build_timings_only(world, tmp_path):
    """A world's name (card, feature-cache file) survives a rebuild, which only changes the timings in
    world.json, and changes with anything else in it."""
    from avln.agent.data import world_sha256

    meta = json.loads((world / "world.json").read_text())
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "world.json").write_text(json.dumps({**meta, "build_seconds": meta["build_seconds"] + 9.0,
                                                 "render_seconds_per_panorama": 1.5}, indent=3))
    assert world_sha256(copy) == world_sha256(world)
    (copy / "world.json").write_text(json.dumps({**meta, "seed": meta["seed"] + 1}))
    assert world_sha256(copy) != world_sha256(world)
    assert world_sha256(tmp_path / "nothing") is None


def test_pretrain_preset_shares_no_house_with_the_agent_worlds():
    from avln.world import WorldConfig

    pre = WorldConfig.from_preset("pretrain")
    seeds = {pre.house_seed(i) for i in range(pre.train_houses + pre.val_unseen_houses)}
    assert pre.seed != 0 and len(seeds) == 160
    for name in ("default", "large"):
        cfg = WorldConfig.from_preset(name)
        assert not seeds & {cfg.house_seed(i) for i in range(cfg.train_houses + cfg.val_unseen_houses)}
    assert WorldConfig.from_preset("pretrain", seed=None).seed == 1 and WorldConfig.from_preset("default", seed=None).seed == 0
