"""Panorama geometry, navigation graphs and k-extension on the real Matterport3D graphs.

Expected view indices were derived by hand from the pose translations (heading = atan2(dx, dy) clockwise
from +y, elevation = atan2(dz, horizontal distance)); the test recomputes the angles from the raw JSON
so that a wrong convention in ``avln.geometry`` cannot agree with itself.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from avln.geometry import (
    CAMERA_HFOV,
    CAMERA_VFOV,
    NUM_VIEWS,
    heading_elevation,
    navigable_candidates,
    view_elevation,
    view_heading,
    view_index,
    view_index_for_heading,
    wrap_angle,
)
from avln.graph import load_graph
from avln.mechanisms.kext import kext_keep, view_rank


def _data_dir() -> Path:
    env = os.environ.get("AVLN_DATA_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA = _data_dir()
CONN = DATA / "connectivity"
needs_data = pytest.mark.skipif(not (CONN.is_dir() and (DATA / "r2r").is_dir()), reason=f"no MP3D data at {DATA}")


def _raw_positions(scan: str) -> dict[str, tuple[float, float, float]]:
    """Camera positions straight from the connectivity file (pose is row-major 4x4; translation column)."""
    items = json.loads((CONN / f"{scan}_connectivity.json").read_text())
    return {it["image_id"]: (it["pose"][3], it["pose"][7], it["pose"][11]) for it in items}


def _hand_angles(src, dst) -> tuple[float, float]:
    dx, dy, dz = dst[0] - src[0], dst[1] - src[1], dst[2] - src[2]
    heading = math.degrees(math.atan2(dx, dy)) % 360.0
    elevation = math.degrees(math.atan2(dz, math.sqrt(dx * dx + dy * dy)))
    return heading, elevation


# (scan, viewpoint, {neighbour: (heading deg, elevation deg, expected view)}, expected navigable views)
CASES = [
    # Lobby, flat floor: the R2R path 4332 starts here facing its first step (heading 4.055 rad).
    # 171.71 deg -> step 6 (180), 232.33 -> step 8 (240), 257.58 -> step 9 (270); all on the horizon row.
    (
        "8194nk5LbLH",
        "c9e8dc09263e4d0da77d16de0ecddd39",
        {
            "71bf74df": (171.71, 0.07, 18),
            "f33c718a": (232.33, 0.18, 20),
            "be8a2eda": (257.58, 0.01, 21),
        },
        [18, 20, 21],
    ),
    # Stairs on R2R path 2390 ("go up the stairs"): the step down lies at -17.15 deg, closer to the -30 row
    # than to the horizon (12.85 < 17.15) -> row 0, step 0 (357.87 deg wraps to 0) = view 0; the step up at
    # +37.85 deg, heading 176.47 -> row 2, step 6 = view 30.
    (
        "EU6Fwq7SyZv",
        "5b2de972faea4ca381cd72140f77b0c0",
        {
            "659c8443": (357.87, -17.15, 0),
            "062a2a53": (None, None, 13),
            "06bd0a2d": (None, None, 23),
            "930cbd6d": (176.47, 37.85, 30),
        },
        [0, 13, 23, 30],
    ),
    # Near-tie at a 15 deg boundary, across the 0/360 wrap: 345.0002 deg is 14.9998 deg from view 12
    # (heading 0) and 15.0002 deg from view 23 (heading 330). The smaller angular distance wins.
    (
        "Uxmj2M2itWa",
        "78aa4d3dfb8c4c8581a8709e7b9bcde0",
        {
            "b9e5b469": (345.0002, 2.04, 12),
            "bf2cce0a": (62.29, -0.31, 14),
        },
        [12, 14],
    ),
    # Top of a staircase: two neighbours share view 30, so 3 neighbours give 2 distinct navigable views.
    (
        "EU6Fwq7SyZv",
        "2c9141f7b24547c3808608bf9ad54b4d",
        {
            "930cbd6d": (None, None, 0),
            "2086a9c9": (None, None, 30),
            "ec0a7a6c": (None, None, 30),
        },
        [0, 30],
    ),
]


@needs_data
@pytest.mark.parametrize("scan,vp,expected,views", CASES, ids=[c[0] + "/" + c[1][:6] for c in CASES])
def test_navigable_views_by_hand(scan, vp, expected, views):
    graph = load_graph(CONN, scan)
    raw = _raw_positions(scan)
    cands = graph.candidates(vp)
    by_prefix = {c.viewpoint[:8]: c for c in cands}
    assert sorted(by_prefix) == sorted(expected)
    for prefix, (h_deg, e_deg, view) in expected.items():
        cand = by_prefix[prefix]
        hand_h, hand_e = _hand_angles(raw[vp], raw[cand.viewpoint])
        if h_deg is not None:
            assert hand_h == pytest.approx(h_deg, abs=0.005)
            assert hand_e == pytest.approx(e_deg, abs=0.005)
        assert math.degrees(cand.heading) == pytest.approx(hand_h, abs=1e-6)
        assert math.degrees(cand.elevation) == pytest.approx(hand_e, abs=1e-6)
        # hand rule: nearest elevation row, nearest 30-degree heading step
        row = min(range(3), key=lambda r: abs(hand_e - (-30 + 30 * r)))
        step = round(hand_h / 30.0) % 12
        assert cand.view_index == view == view_index(row, step)
    assert graph.navigable_views(vp) == views


@needs_data
def test_r2r_heading_points_at_first_step():
    """R2R path 4332 starts facing its second viewpoint, which the panorama shows in view 20 (240 deg)."""
    item = next(it for it in json.loads((DATA / "r2r" / "R2R_val_unseen.json").read_text()) if it["path_id"] == 4332)
    graph = load_graph(CONN, item["scan"])
    start, nxt = item["path"][0], item["path"][1]
    cand = next(c for c in graph.candidates(start) if c.viewpoint == nxt)
    assert cand.heading == pytest.approx(item["heading"], abs=1e-3)
    assert cand.view_index == 20 == view_index_for_heading(item["heading"])


@needs_data
def test_visibility_half_fov_never_changes_assignment():
    """The nearest heading step is at most 15 deg away, so any half-HFOV >= 15 deg (ours: 37.6 deg from the
    640x480 pinhole; MatterSim's cos(vfov*w/h/2) test: 40 deg; or no limit) gives identical views."""
    matter_sim_hfov = CAMERA_VFOV * 640 / 480
    for scan, vp, _, views in CASES:
        graph = load_graph(CONN, scan)
        nbs = [(n, graph.position(n)) for n in graph.neighbours(vp)]
        ours = navigable_candidates(graph.position(vp), nbs)
        for hfov in (2 * math.radians(15.001), CAMERA_HFOV, matter_sim_hfov, 2 * math.pi):
            other = navigable_candidates(graph.position(vp), nbs, hfov=hfov)
            assert [(c.viewpoint, c.view_index) for c in other] == [(c.viewpoint, c.view_index) for c in ours]


T15 = math.tan(math.radians(15))
#: views that tie and a point family p(t) passing through the tie at t ~ T15
TIES = {
    "heading 15 (12|13)": ((12, 13), lambda t: (t, 1.0, 0.0)),
    "heading 165 (17|18)": ((17, 18), lambda t: (t, -1.0, 0.0)),
    "elevation +15 (12|24)": ((12, 24), lambda t: (0.0, 1.0, t)),
    "elevation -15 (0|12)": ((0, 12), lambda t: (0.0, 1.0, -t)),
}


def _score(h: float, e: float, ix: int) -> float:
    return math.hypot(wrap_angle(h - view_heading(ix)), e - view_elevation(ix))


def _exact_tie_position(views: tuple[int, int], family) -> tuple[float, float, float]:
    """A point that scores exactly the same (in floating point, with the module's own angle arithmetic) for
    two views; found by stepping the family parameter one ulp at a time around tan(15 deg)."""
    up = down = T15
    for _ in range(5000):
        for t in (up, down):
            pos = family(t)
            h, e = heading_elevation((0.0, 0.0, 0.0), pos)
            if _score(h, e, views[0]) == _score(h, e, views[1]):
                return pos
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
    raise AssertionError(f"no exact tie between views {views}")


@pytest.mark.parametrize("name", list(TIES))
def test_exact_tie_goes_to_lower_view_index(name):
    views, family = TIES[name]
    pos = _exact_tie_position(views, family)
    [cand] = navigable_candidates((0.0, 0.0, 0.0), [("b", pos)])
    assert math.hypot(cand.rel_heading, cand.rel_elevation) == pytest.approx(math.radians(15), abs=1e-9)
    assert cand.view_index == min(views)


def test_half_fov_rule_hides_neighbours_between_narrow_views():
    pos = _exact_tie_position(*TIES["heading 15 (12|13)"])  # 15 deg from both neighbouring views
    assert navigable_candidates((0, 0, 0), [("b", pos)], hfov=math.radians(20)) == []
    assert navigable_candidates((0, 0, 0), [("b", pos)], hfov=math.radians(31))[0].view_index == 12
    # a neighbour right on a view axis is still seen
    [cand] = navigable_candidates((0, 0, 0), [("b", (0.0, 2.0, 0.0))], hfov=math.radians(20))
    assert cand.view_index == 12 and cand.distance == pytest.approx(2.0)


def _r2r_items() -> list[dict]:
    items = []
    for split in ("train", "val_seen", "val_unseen"):
        items += json.loads((DATA / "r2r" / f"R2R_{split}.json").read_text())
    return items


@needs_data
def test_graph_distances_match_r2r():
    items = _r2r_items()
    agree = 0
    for it in items:
        graph = load_graph(CONN, it["scan"])
        path = it["path"]
        # the annotated distance is the length of the annotated path (rounded to cm) ...
        assert graph.path_length(path) == pytest.approx(it["distance"], abs=0.01), it["path_id"]
        # ... which can never beat the geodesic distance
        geo = graph.distance(path[0], path[-1])
        assert geo <= it["distance"] + 0.01, it["path_id"]
        agree += abs(geo - it["distance"]) <= 0.01
    assert len(items) > 5000
    assert agree / len(items) > 0.99


@needs_data
def test_shortest_path_reproduces_r2r_paths():
    items = _r2r_items()
    same = 0
    for it in items:
        graph = load_graph(CONN, it["scan"])
        sp = graph.shortest_path(it["path"][0], it["path"][-1])
        assert sp[0] == it["path"][0] and sp[-1] == it["path"][-1]
        assert all(b in graph.neighbours(a) for a, b in zip(sp, sp[1:]))
        same += sp == it["path"]
    assert same / len(items) > 0.99


# ---------------------------------------------------------------- k-extension


def _index_reference(navigable: list[int], k: int) -> np.ndarray:
    """The paper's formula in 1-based indices: navigable view i keeps max(1, i-k) .. min(i+k, 36)."""
    keep = np.zeros(NUM_VIEWS, dtype=bool)
    for j in range(1, NUM_VIEWS + 1):
        for i0 in navigable:
            i = i0 + 1
            if max(1, i - k) <= j <= min(i + k, 36):
                keep[j - 1] = True
    return keep


def _angular_reference(navigable: list[int], k: int, neighbour_rows: bool = False) -> np.ndarray:
    keep = np.zeros(NUM_VIEWS, dtype=bool)
    for v in range(NUM_VIEWS):
        for n in navigable:
            d_step = abs(v % 12 - n % 12)
            d_step = min(d_step, 12 - d_step)
            d_row = abs(v // 12 - n // 12)
            if d_step <= k and (d_row == 0 or (neighbour_rows and d_row == 1)):
                keep[v] = True
    return keep


def _random_navigable_sets(n: int = 150) -> list[list[int]]:
    rng = np.random.default_rng(0)
    sets = [[], [0], [35], [11], [12], [23], [0, 35]]
    for _ in range(n):
        sets.append(sorted(rng.choice(NUM_VIEWS, size=int(rng.integers(1, 7)), replace=False).tolist()))
    return sets


@pytest.mark.parametrize("k", [0, 1, 2, 3, 4, 6, 8, 40])
def test_kext_index_matches_paper_formula(k):
    for nav in _random_navigable_sets():
        np.testing.assert_array_equal(kext_keep(nav, k, "index"), _index_reference(nav, k), err_msg=f"{nav} k={k}")


@pytest.mark.parametrize("k", [0, 1, 2, 5, 6, 7])
def test_kext_angular_matches_reference(k):
    for nav in _random_navigable_sets(60):
        np.testing.assert_array_equal(kext_keep(nav, k, "angular"), _angular_reference(nav, k))
        np.testing.assert_array_equal(
            kext_keep(nav, k, "angular", neighbour_rows=True), _angular_reference(nav, k, neighbour_rows=True)
        )


def test_kext_boundaries():
    def kept(nav, k, mode):
        return np.flatnonzero(kext_keep(nav, k, mode)).tolist()

    # index form: a flat window, crossing rows (11 -> 12) and clipped at 0 / 35, never wrapping
    assert kept([12], 1, "index") == [11, 12, 13]
    assert kept([0], 2, "index") == [0, 1, 2]
    assert kept([35], 2, "index") == [33, 34, 35]
    # angular form: same row, wrapping around 360 degrees
    assert kept([12], 1, "angular") == [12, 13, 23]
    assert kept([0], 2, "angular") == [0, 1, 2, 10, 11]
    assert kept([35], 1, "angular") == [24, 34, 35]
    assert kept([12], 6, "angular") == list(range(12, 24))
    assert kept([12], 0, "angular") == kept([12], 0, "index") == [12]


def test_view_rank_agrees_with_kext():
    for nav in _random_navigable_sets(30):
        for mode in ("index", "angular"):
            rank = view_rank(nav, mode)
            for k in range(0, 8):
                np.testing.assert_array_equal(rank <= k, kext_keep(nav, k, mode))
