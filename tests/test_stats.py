"""``avln stats``: exact numbers on a hand-built world, sanity on the real data, CLI end to end."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from avln.cli import main
from avln.datasets import DATA_DIR_ENV
from avln.stats import dataset_stats


def _data_dir() -> Path:
    env = os.environ.get("AVLN_DATA_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA = _data_dir()
needs_data = pytest.mark.skipif(not (DATA / "r2r").is_dir(), reason=f"no R2R data at {DATA}")
KS = [str(k) for k in range(7)]


def _viewpoint(vid: str, xyz: tuple[float, float, float], unobstructed: list[bool]) -> dict:
    pose = [1.0, 0, 0, xyz[0], 0, 1.0, 0, xyz[1], 0, 0, 1.0, xyz[2], 0, 0, 0, 1.0]
    return {"image_id": vid, "pose": pose, "included": True, "visible": unobstructed,
            "unobstructed": unobstructed, "height": 1.5}


def write_world(root: Path) -> Path:
    """Viewpoints a - b - c on a line along +y (heading 0 = view 12 forward, 180 deg = view 18 back), one
    R2R path a->b->c with two instructions."""
    (root / "connectivity").mkdir(parents=True)
    (root / "r2r").mkdir()
    conn = [
        _viewpoint("a", (0.0, 0.0, 1.5), [False, True, False]),
        _viewpoint("b", (0.0, 2.0, 1.5), [True, False, True]),
        _viewpoint("c", (0.0, 4.0, 1.5), [False, True, False]),
    ]
    (root / "connectivity" / "tiny_connectivity.json").write_text(json.dumps(conn))
    items = [{"distance": 4.0, "scan": "tiny", "path_id": 1, "path": ["a", "b", "c"], "heading": 0.0,
              "instructions": ["Walk forward. Stop.", "Go straight."]}]
    (root / "r2r" / "R2R_val_unseen.json").write_text(json.dumps(items))
    return root


def test_stats_by_hand(tmp_path):
    stats = dataset_stats("r2r", "val_unseen", write_world(tmp_path / "w"))
    assert (stats["paths"], stats["instructions"], stats["scans"]) == (1, 2, 1)
    assert stats["panoramas_per_path"] == 3 and stats["path_length_m"] == 4.0
    # a sees b in view 12; b sees a (view 18) and c (view 12); c sees b in view 18
    assert stats["navigable_views_per_panorama"] == pytest.approx(4 / 3)
    assert stats["neighbours_per_panorama"] == pytest.approx(4 / 3)
    kept = stats["kept_fraction"]
    assert kept["index"]["0"] == pytest.approx(4 / 3 / 36)
    # k=1: a and c keep 3 views, b keeps 6 (11..13 and 17..19); same for the angular form here
    assert kept["index"]["1"] == pytest.approx(12 / 3 / 36) == kept["angular"]["1"]
    # k=6, angular: each navigable view keeps its whole row -> 12 views everywhere
    assert kept["angular"]["6"] == pytest.approx(12 / 36)
    # k=6, index: a / c keep 6..18 / 12..24 (13 views); b keeps 6..24 (19 views)
    assert kept["index"]["6"] == pytest.approx((13 + 19 + 13) / 3 / 36)


def test_stats_r2r_back_doubles_the_path(tmp_path):
    stats = dataset_stats("r2r_back", "val_unseen", write_world(tmp_path / "w"))
    assert stats["panoramas_per_path"] == 5 and stats["path_length_m"] == 8.0
    # visits a, b, c, b, a -> 1 + 2 + 1 + 2 + 1 navigable views
    assert stats["navigable_views_per_panorama"] == pytest.approx(7 / 5)


def _check_sane(stats: dict) -> None:
    kept = stats["kept_fraction"]
    assert set(kept) == {"index", "angular"}
    for mode, by_k in kept.items():
        assert list(by_k) == KS
        values = [by_k[k] for k in KS]
        assert all(0.0 <= v <= 1.0 for v in values), mode
        assert all(a <= b + 1e-12 for a, b in zip(values, values[1:])), mode
        assert by_k["0"] == pytest.approx(stats["navigable_views_per_panorama"] / 36)
    assert 1.0 <= stats["navigable_views_per_panorama"] <= stats["neighbours_per_panorama"]


@needs_data
def test_cli_stats_json_real_data(capsys):
    assert main(["stats", "r2r", "--split", "val_unseen", "--data-dir", str(DATA), "--json"]) == 0
    out = capsys.readouterr().out
    stats = json.loads(out)  # exactly one JSON object
    assert (stats["paths"], stats["instructions"]) == (783, 2349)
    assert 5.0 < stats["panoramas_per_path"] < 7.0
    assert 2.0 < stats["navigable_views_per_panorama"] < 6.0
    _check_sane(stats)
    # k-extension with k>=1 keeps strictly more than the navigable views on real panoramas
    assert stats["kept_fraction"]["index"]["1"] > stats["kept_fraction"]["index"]["0"]


@needs_data
def test_cli_stats_reverie_table(capsys):
    assert main(["stats", "reverie", "--split", "val_unseen", "--data-dir", str(DATA)]) == 0
    out = capsys.readouterr().out
    assert "reverie / val_unseen" in out and "navigable views per panorama" in out
    assert "index" in out and "angular" in out


def test_cli_stats_env_data_dir_and_ks(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(DATA_DIR_ENV, str(write_world(tmp_path / "w")))
    assert main(["stats", "r2r_last", "--json", "--ks", "0,2"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["dataset"] == "r2r_last" and stats["instructions"] == 2
    assert list(stats["kept_fraction"]["index"]) == ["0", "2"]


def test_cli_stats_errors(tmp_path, capsys):
    root = write_world(tmp_path / "w")
    assert main(["stats", "r2r", "--split", "train", "--data-dir", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("avln: error:") and "R2R_train.json" in err and "Traceback" not in err
    (root / "r2r" / "R2R_val_unseen.json").write_text("[{]")
    assert main(["stats", "r2r", "--data-dir", str(root)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["stats", "r4r"])


def test_stats_cvdn_by_hand(tmp_path):
    """NDH has no annotated distances: lengths from the graph, for the planner path and the player path."""
    root = write_world(tmp_path / "w")
    (root / "cvdn").mkdir()
    item = {"scan": "tiny", "game_idx": 1, "inst_idx": 0, "target": "mug", "start_pano": {"pano": "a", "heading": 0.0},
            "planner_path": ["a", "b"], "player_path": ["a", "b", "c", "b"], "end_panos": ["c"],
            "dialog_history": [{"role": "navigator", "message": "where?"}, {"role": "oracle", "message": "ahead"}]}
    (root / "cvdn" / "NDH_val_unseen.json").write_text(json.dumps([item]))
    stats = dataset_stats("cvdn", "val_unseen", root)
    assert stats["path_length_m"] == 2.0 and stats["panoramas_per_path"] == 2 and stats["dialog_turns_per_item"] == 2
    player = stats["player_path"]
    assert player["path_length_m"] == 6.0 and player["panoramas_per_path"] == 4 and player["unique_panoramas"] == 3
    # a, b, c, b: navigable views 1, 2, 1, 2
    assert player["navigable_views_per_panorama"] == pytest.approx(6 / 4)


@pytest.mark.skipif(not (DATA / "cvdn").is_dir(), reason=f"no CVDN data at {DATA}")
def test_cli_stats_cvdn_has_r2rs_keys(capsys):
    assert main(["stats", "cvdn", "--split", "val_unseen", "--data-dir", str(DATA), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert main(["stats", "r2r", "--split", "val_unseen", "--data-dir", str(DATA), "--json"]) == 0
    r2r = json.loads(capsys.readouterr().out)
    assert set(r2r) <= set(stats) and stats["instructions"] == 907
    assert set(stats["player_path"]) >= {"path_length_m", "panoramas_per_path", "kept_fraction"}
    assert stats["player_path"]["panoramas_per_path"] > stats["panoramas_per_path"]  # the navigator wanders
    _check_sane(stats)
