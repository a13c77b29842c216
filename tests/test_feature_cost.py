"""Feature-file runs are priced, never infinitely cheap: ``avln eval --features F`` prices each view the agent
is given as one full pass of the backbone the file records (avln exports keep its cost model) or of
``--cost-model`` (HAMT-style files record none); with neither, GMACs are 0 and no reduction is printed."""

import json

import h5py
import pytest

from avln.cli import main
from avln.compute import named_cost_model

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def files(one_thread, tiny_world, tiny_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("feature_cost")
    exported = root / "avln.hdf5"
    assert main(["features", "export", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint),
                 "--method", "base", "--out", str(exported), "--no-progress"]) == 0
    hamt = root / "hamt.hdf5"  # the same features as HAMT writes them: datasets only, no provenance
    with h5py.File(exported, "r") as src, h5py.File(hamt, "w") as dst:
        for key in src:
            dst[key] = src[key][...]
    return {"avln": exported, "hamt": hamt}


def _eval(world, ckpt, features, out, *extra):
    assert main(["eval", "--world", str(world), "--split", "val_unseen", "--limit", "3", "--checkpoint", str(ckpt),
                 "--source", "none", "--features", str(features), "--methods", "base,kext", "--k", "1",
                 "--json", str(out), *extra]) == 0
    report = json.loads(out.read_text())
    rows = [json.loads(l) for l in out.with_suffix(".episodes.jsonl").read_text().splitlines()]
    return report, rows


def _full_views(rows, label):
    """Views the agent was given (not masked) per trajectory, from the episode rows."""
    kept = [sum(v != "3" for step in r["view_status"] for v in step) if r["view_status"] else 36 * r["panoramas"]
            for r in rows if r["label"] == label]
    return sum(kept) / len(kept)


def test_an_avln_export_is_priced_by_its_recorded_backbone(files, tiny_world, tiny_checkpoint, tmp_path, capsys):
    from avln.agent.checkpoint import load_reference
    from avln.compute import cost_model

    report, rows = _eval(tiny_world, tiny_checkpoint, files["avln"], tmp_path / "a.json")
    view = cost_model(load_reference(tiny_checkpoint).vit).full_view_macs("paper")
    base, kext = report["results"]
    assert report["agent"]["features_cost_model"] == "recorded"
    for r in (base, kext):
        assert r["GMACs"] == pytest.approx(_full_views(rows, r["label"]) * view / 1e9)
    assert 1 < kext["GMACs_reduction"] < 36  # k = 1 keeps a few views of 36
    assert "inf" not in capsys.readouterr().out


def test_a_file_without_provenance_takes_a_cost_model_and_never_prints_inf(files, tiny_world, tiny_checkpoint,
                                                                            tmp_path, capsys):
    report, _ = _eval(tiny_world, tiny_checkpoint, files["hamt"], tmp_path / "none.json")
    out = capsys.readouterr().out
    assert [r["GMACs"] for r in report["results"]] == [0.0, 0.0]
    assert [r["GMACs_reduction"] for r in report["results"]] == [None, None] and "inf" not in out
    report, rows = _eval(tiny_world, tiny_checkpoint, files["hamt"], tmp_path / "b16.json", "--cost-model", "vit-b16")
    assert report["agent"]["features_cost_model"] == "vit-b16"
    view = named_cost_model("vit-b16").full_view_macs("paper")
    for r in report["results"]:
        assert r["GMACs"] == pytest.approx(_full_views(rows, r["label"]) * view / 1e9)
        assert r["GMACs_vit_b16_equiv"] == pytest.approx(r["GMACs"])
    assert "inf" not in capsys.readouterr().out


def test_cost_model_is_refused_where_it_prices_nothing(files, tiny_world, tiny_checkpoint, capsys):
    common = ["eval", "--world", str(tiny_world), "--checkpoint", str(tiny_checkpoint), "--methods", "base"]
    assert main(common + ["--cost-model", "vit-b16"]) == 2  # no --features: the backbone prices itself
    assert "--cost-model" in capsys.readouterr().err
    assert main(common + ["--source", "none", "--features", str(files["avln"]), "--cost-model", "vit-b16"]) == 2
    assert "records its backbone's cost" in capsys.readouterr().err
