"""HAMT/DUET feature files (``avln features export / diff``, ``avln eval --features``) on the tiny world:
an export is exactly the adaptive encoder's output with its provenance; a plain h5py HAMT-style reader reads
it; importing it into ``avln eval`` walks the same episodes as the feature bank; malformed files and methods
a file cannot hold are refused with one-line errors (status 2)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

from avln.cli import main
from avln.graph import DataError, MissingDataError

pytest.importorskip("mujoco")

K = 2
EXIT_A = 0.05  # rank thresholds that exit views of the untrained tiny ViT, so exits are exercised


@pytest.fixture(scope="module")
def setup(tiny_world, walking_checkpoint, tmp_path_factory):
    """Tiny world, an untrained agent that walks (so trajectories are worth comparing), the reference
    models, and two exports: plain features (base) and kext+thresholds."""
    from avln.agent.checkpoint import load_reference

    root = tmp_path_factory.mktemp("features_io")
    world, ckpt = tiny_world, walking_checkpoint
    common = ["--world", str(world), "--checkpoint", str(ckpt), "--no-progress"]
    files = {}
    for name, extra in (("base", ["--method", "base"]),
                        ("kext+thresholds", ["--method", "kext+thresholds", "--k", str(K), "--aggressiveness", str(EXIT_A)])):
        files[name] = root / f"{name}.hdf5"
        assert main(["features", "export", *common, *extra, "--out", str(files[name])]) == 0
    return {"root": root, "world": world, "ckpt": ckpt, "files": files, "vit": load_reference(ckpt).vit}


def _encoder_output(setup, method: str, params):
    """What the adaptive encoder gives at every viewpoint of the world, encoded here independently."""
    from avln.encoder import AdaptivePanoramaEncoder
    from avln.evaluation import method_config
    from avln.graph import load_graph
    from avln.world.store import PanoramaStore

    store, conn = PanoramaStore(setup["world"]), setup["world"] / "connectivity"
    out = {}
    for scan in (conn / "scans.txt").read_text().split():
        g = load_graph(conn, scan)
        for vp in g.viewpoints:
            enc = AdaptivePanoramaEncoder(setup["vit"], method_config(method, params))
            out[(scan, vp)] = enc.encode(store.panorama(scan, vp), g.navigable_views(vp))
    return out


def test_export_is_exactly_the_encoders_output_with_its_provenance(setup):
    from avln import __version__
    from avln.bank import vit_fingerprint
    from avln.evaluation import MethodParams
    from avln.features_io import HDF5Features, sidecar_path

    params = MethodParams(k=K, aggressiveness=EXIT_A)
    expected = _encoder_output(setup, "kext+thresholds", params)
    path = setup["files"]["kext+thresholds"]
    source = HDF5Features(path, dim=192)
    assert len(source) == len(expected) == 38
    exited = 0
    side = json.loads(sidecar_path(path).read_text())
    for (scan, vp), res in expected.items():
        got = source(scan, vp)
        assert got.dtype == np.float32 and got.shape == (36, 192)
        assert np.array_equal(got, res.features.numpy()), (scan, vp)  # exactly, not approximately
        row = side["viewpoints"][f"{scan}_{vp}"]
        counts = res.counts()
        assert row["views"] == {"full": counts["full"], "exited": counts["exited"], "masked": counts["masked"]}
        assert row["GMACs"] == pytest.approx(res.macs(setup_cost(setup)) / 1e9)
        assert (got[res.status == 3] == 0).all() and (np.abs(got[res.status != 3]).sum(1) > 0).all()
        exited += counts["exited"]
    assert exited > 0 and side["totals"]["viewpoints"] == 38
    attrs = source.attrs
    assert attrs["method"] == "kext+thresholds" and attrs["method_config"] == "kext+exit"
    assert attrs["settings"] == {"k": K, "aggressiveness": EXIT_A, "kext_mode": "index", "kext_seed": 0}
    assert attrs["mechanisms"]["exit"]["aggressiveness"] == EXIT_A
    assert attrs["weights_sha256"] == vit_fingerprint(setup["vit"])
    assert attrs["torch_version"] == torch.__version__ and attrs["avln_version"] == __version__
    assert attrs["preprocess"] == {"view_size": [32, 32], "input_size": [32, 32], "resize": "none",
                                   "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225], "custom": None,
                                   "channels": "RGB"}
    assert attrs["model"] == {"class": "VisionTransformer", "embed_dim": 192, "depth": 12}
    assert side["attrs"]["weights_sha256"] == attrs["weights_sha256"]
    assert not any(p.name.endswith(".partial") for p in path.parent.iterdir())


def setup_cost(setup):
    from avln.compute import cost_model

    return cost_model(setup["vit"])


def test_a_hamt_style_reader_reads_the_file(setup):
    """What HAMT's and DUET's dataloaders do, with nothing of avln: h5py, key <scan>_<viewpoint>."""
    path = setup["files"]["base"]
    with h5py.File(path, "r") as f:
        key = "house02_house02_03"
        ft = f[key][...][:, :192].astype(np.float32)
        assert ft.shape == (36, 192) and np.isfinite(ft).all() and (np.abs(ft).sum(1) > 0).all()
        assert f[key].attrs["scanId"] == "house02" and f[key].attrs["viewpointId"] == "house02_03"
        assert int(f[key].attrs["vfov"]) == 60 and int(f[key].attrs["image_w"]) == 32
        assert len(f.keys()) == 38 and f.attrs["method"] == "base"


def test_cache_methods_are_refused_on_export(setup, capsys):
    for method in ("kext+lsh", "all", "lsh"):
        out = setup["root"] / f"refused_{method}.hdf5"
        assert main(["features", "export", "--world", str(setup["world"]), "--method", method, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("avln: error:") and "\n" not in err
        assert "episode's history" in err and "Agent interface" in err
        assert not out.exists()
    assert main(["features", "export", "--world", str(setup["world"]), "--method", "kext+bogus", "--out",
                 str(setup["root"] / "x.hdf5")]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_export_with_timm_weights_gives_the_same_file(setup):
    """``--weights`` (a timm-layout state dict, here the reference ViT's own) encodes with that model."""
    from avln.features_io import HDF5Features

    weights = setup["root"] / "timm_state_dict.pt"
    torch.save(setup["vit"].state_dict(), weights)
    out = setup["root"] / "weights.hdf5"
    assert main(["features", "export", "--world", str(setup["world"]), "--weights", str(weights), "--method", "base",
                 "--scans", "house02", "--no-progress", "--out", str(out)]) == 0
    a, b = HDF5Features(out), HDF5Features(setup["files"]["base"])
    assert len(a) == 11 and a.attrs["weights_sha256"] == b.attrs["weights_sha256"]
    for key in a.keys:
        assert np.array_equal(a._f[key][...], b._f[key][...])
    assert main(["features", "export", "--world", str(setup["world"]), "--weights", str(setup["root"] / "nope.pt"),
                 "--out", str(out)]) == 2


def test_export_resizes_views_to_the_models_input_and_records_the_preprocessing(setup):
    """A ViT built for 64 px (here a small random one in timm layout) gets the 32 px views resized as
    ``--source-option size=`` resizes simulator views; mean / std are the ones passed."""
    import functools

    from avln.encoder import AdaptivePanoramaEncoder
    from avln.evaluation import MethodParams, method_config
    from avln.features_io import HDF5Features
    from avln.graph import load_graph
    from avln.models.vit import ViTConfig, VisionTransformer, preprocess
    from avln.sources import ResizedPanoramas
    from avln.world.store import PanoramaStore

    torch.manual_seed(3)
    vit = VisionTransformer(ViTConfig(img_size=64, patch_size=16, embed_dim=64, depth=3, num_heads=1)).eval()
    weights = setup["root"] / "vit64.pt"
    torch.save(vit.state_dict(), weights)
    out = setup["root"] / "vit64.hdf5"
    assert main(["features", "export", "--world", str(setup["world"]), "--weights", str(weights), "--method", "kext",
                 "--k", "1", "--scans", "house01", "--mean", "0.5,0.5,0.5", "--std", "0.5,0.5,0.5", "--no-progress",
                 "--out", str(out)]) == 0
    f = HDF5Features(out, dim=64)
    assert f.attrs["preprocess"]["view_size"] == [32, 32] and f.attrs["preprocess"]["input_size"] == [64, 64]
    assert f.attrs["preprocess"]["resize"].startswith("bilinear") and f.attrs["preprocess"]["mean"] == [0.5] * 3
    assert f.attrs["weights"] == str(weights)
    g = load_graph(setup["world"] / "connectivity", "house01")
    views = ResizedPanoramas(PanoramaStore(setup["world"]), 64)
    enc = AdaptivePanoramaEncoder(vit, method_config("kext", MethodParams(k=1)),
                                  functools.partial(preprocess, mean=(0.5,) * 3, std=(0.5,) * 3))
    for vp in g.viewpoints:
        assert np.array_equal(f("house01", vp), enc.encode(views.panorama("house01", vp), g.navigable_views(vp)).features.numpy())


def test_malformed_files_are_refused_clearly(setup, tmp_path):
    from avln.features_io import HDF5Features

    with pytest.raises(MissingDataError, match="feature file not found"):
        HDF5Features(tmp_path / "missing.hdf5")
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(DataError, match="not an HDF5 file"):
        HDF5Features(text)
    bad = tmp_path / "shape.hdf5"
    with h5py.File(bad, "w") as f:
        f["s_a"] = np.zeros((36, 8), np.float32)
        f["s_b"] = np.zeros((12, 8), np.float32)
    with pytest.raises(DataError, match=r"'s_b' has shape \(12, 8\), expected \(36, D\)"):
        HDF5Features(bad)
    widths = tmp_path / "widths.hdf5"
    with h5py.File(widths, "w") as f:
        f["s_a"] = np.zeros((36, 8), np.float32)
        f["s_b"] = np.zeros((36, 9), np.float32)
    with pytest.raises(DataError, match="different widths"):
        HDF5Features(widths)
    bank = tmp_path / "bank.hdf5"
    with h5py.File(bank, "w") as f:
        f["features"] = np.zeros((2, 3, 36, 8), np.float16)
        f["keys"] = np.array([b"s/a", b"s/b"])
    with pytest.raises(DataError, match="avln feature bank"):
        HDF5Features(bank)
    good = setup["files"]["base"]
    with pytest.raises(DataError, match="192 wide, the agent reads 768"):
        HDF5Features(good, dim=768)
    with pytest.raises(DataError, match="--features-columns 96"):
        HDF5Features(good, dim=96)
    assert HDF5Features(good, dim=96, columns=96)("house02", "house02_03").shape == (36, 96)
    with pytest.raises(DataError, match="no features for viewpoint 'nowhere' of scan 'house02'"):
        HDF5Features(good)("house02", "nowhere")


def _eval(setup, methods: str, features: Path | None, out: Path, *extra: str) -> dict:
    argv = ["eval", "--world", str(setup["world"]), "--split", "val_seen", "--limit", "6", "--checkpoint",
            str(setup["ckpt"]), "--methods", methods, "--k", str(K), "--json", str(out), *extra]
    assert main(argv + (["--features", str(features)] if features else [])) == 0
    report = json.loads(out.read_text())
    rows = [json.loads(l) for l in out.with_suffix(".episodes.jsonl").read_text().splitlines()]
    return {r["method"]: (r["SR"], [x["trajectory"] for x in rows if x["label"] == r["label"]])
            for r in report["results"]} | {"agent": report["agent"]}


def test_eval_on_an_imported_file_matches_eval_from_the_bank(setup, tmp_path):
    """base and kext on imported plain features walk the same episodes as the bank-replayed encoder; and an
    exported kext+thresholds file read as 'base' walks what kext+thresholds walks online."""
    banked = _eval(setup, "base,kext", None, tmp_path / "bank.json")
    imported = _eval(setup, "base,kext", setup["files"]["base"], tmp_path / "imported.json")
    for m in ("base", "kext"):
        assert imported[m] == banked[m], m
    assert any(len(t) > 1 for t in banked["base"][1])  # the agent walks: the comparison means something
    assert imported["agent"]["features_file"] == str(setup["files"]["base"])
    assert imported["agent"]["features_agent"] == "reference"
    exits_banked = _eval(setup, "kext+thresholds", None, tmp_path / "exits.json", "--aggressiveness", str(EXIT_A))
    exits_file = _eval(setup, "base", setup["files"]["kext+thresholds"], tmp_path / "exits_file.json")
    assert exits_file["base"] == exits_banked["kext+thresholds"]


def test_eval_from_a_feature_file_needs_no_panorama_source(setup, tmp_path, capsys):
    """--source none: a HAMT-style file on graphs + annotations alone (real R2R without images) walks the
    same episodes as with the world's panorama store; an agent that encodes pixels is refused clearly."""
    with_store = _eval(setup, "base,kext", setup["files"]["base"], tmp_path / "store.json")
    without = _eval(setup, "base,kext", setup["files"]["base"], tmp_path / "none.json", "--source", "none")
    for m in ("base", "kext"):
        assert without[m] == with_store[m], m
    argv = ["eval", "--world", str(setup["world"]), "--split", "val_seen", "--limit", "2", "--checkpoint",
            str(setup["ckpt"]), "--methods", "base", "--source", "none"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--source none" in err and "--features" in err


def test_calibrate_over_k_from_a_feature_file(setup, tmp_path, capsys):
    """avln calibrate --features searches k on the file (no images: --source none), its chosen command
    reproduces with avln eval, and exits / the cache are refused (a file has neither layers nor pixels)."""
    common = ["calibrate", "--world", str(setup["world"]), "--split", "val_seen", "--limit", "6", "--checkpoint",
              str(setup["ckpt"]), "--features", str(setup["files"]["base"]), "--source", "none",
              "--max-sr-drop", "1.0", "--k-values", "1,2,35", "--no-progress"]
    out = tmp_path / "cal.json"
    assert main(common + ["--a-values", "0", "--lsh-values", "off", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    ch = report["chosen"]
    assert ch is not None and ch["method"] == "kext" and "--source" in ch["eval_args"]
    capsys.readouterr()
    ev_out = tmp_path / "ev.json"
    assert main(["eval", *ch["eval_args"], "--json", str(ev_out)]) == 0
    base, chosen = json.loads(ev_out.read_text())["results"]
    assert base["SR"] == report["base"]["SR"] and chosen["SR"] == ch["SR"]
    banked = _eval(setup, "base,kext", None, tmp_path / "bank.json", "--k", str(ch["k"]))
    assert chosen["SR"] == banked["kext"][0]  # the file's kext is the bank's kext
    for extra in (["--a-values", "0,0.02", "--lsh-values", "off"], ["--a-values", "0", "--lsh-values", "off,0.9"]):
        assert main(common + extra) == 2
        assert "only k can be calibrated" in capsys.readouterr().err


def test_eval_refuses_what_a_feature_file_cannot_give(setup, tmp_path, capsys):
    common = ["eval", "--world", str(setup["world"]), "--split", "val_seen", "--limit", "2", "--checkpoint",
              str(setup["ckpt"]), "--features"]
    for methods, words in (("base,kext+thresholds", ("per-layer states",)), ("mue", ("per-layer states",)),
                           ("kext+lsh", ("pixels",)), ("all", ("per-layer states", "pixels"))):
        assert main(common + [str(setup["files"]["base"]), "--methods", methods]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("avln: error: --features") and "\n" not in err
        assert all(w in err for w in words) and "only base and kext" in err
    # a file without every viewpoint the episodes may reach: refused before any episode runs
    partial = tmp_path / "partial.hdf5"
    assert main(["features", "export", "--world", str(setup["world"]), "--checkpoint", str(setup["ckpt"]),
                 "--scans", "house00", "--limit", "5", "--no-progress", "--out", str(partial)]) == 0
    assert main(common + [str(partial), "--methods", "base"]) == 2
    err = capsys.readouterr().err
    assert "viewpoint(s) the episodes may reach have no features" in err and "house00_house00_05" in err
    wide = tmp_path / "wide.hdf5"
    with h5py.File(wide, "w") as f:
        f["house00_house00_00"] = np.zeros((36, 768 + 1000))
    assert main(common + [str(wide), "--methods", "base"]) == 2
    assert "1768 wide, the agent reads 192" in capsys.readouterr().err
    text = tmp_path / "x.hdf5"
    text.write_text("hello")
    assert main(common + [str(text), "--methods", "base"]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err
    assert main(common + [str(tmp_path / "none.hdf5"), "--methods", "base"]) == 2
    assert "feature file not found" in capsys.readouterr().err
    base = str(setup["files"]["base"])
    assert main(common + [base, "--methods", "base", "--corruption", "motion_blur"]) == 2
    assert "act on pixels" in capsys.readouterr().err
    assert main(["eval", "--world", str(tmp_path), "--features", base, "--methods", "base"]) == 2
    assert "no panorama store" in capsys.readouterr().err


def test_diff_reports_identity_and_a_perturbation(setup, tmp_path, capsys):
    from avln.features_io import diff_feature_files

    path = setup["files"]["base"]
    same = diff_feature_files(path, path)
    assert same["common_keys"] == 38 and same["identical_keys"] == 38 and same["views"] == 38 * 36
    assert same["cosine"]["min"] == 1.0 and same["max_abs_diff"] == 0.0
    assert same["only_in_a"] == same["only_in_b"] == 0 and same["attrs_differ"] == {}

    copy = tmp_path / "perturbed.hdf5"
    shutil.copy(path, copy)
    with h5py.File(copy, "r+") as f:
        row = f["house01_house01_02"][...]
        row[7] += 0.5
        f["house01_house01_02"][...] = row
        del f["house02_house02_00"]
        f["elsewhere_vp"] = np.zeros((36, 192), np.float32)
        f.attrs["torch_version"] = "0.0"
    d = diff_feature_files(path, copy)
    assert d["common_keys"] == 37 and d["identical_keys"] == 36
    assert d["max_abs_diff"] == pytest.approx(0.5, abs=1e-6)
    assert d["worst"]["key"] == "house01_house01_02" and d["worst"]["view"] == 7 and d["cosine"]["min"] < 1.0
    assert d["cosine"]["median"] == pytest.approx(1.0, abs=1e-12)
    assert (d["only_in_a"], d["only_in_a_keys"]) == (1, ["house02_house02_00"])
    assert (d["only_in_b"], d["only_in_b_keys"]) == (1, ["elsewhere_vp"])
    assert d["attrs_differ"]["torch_version"] == [torch.__version__, "0.0"]

    assert main(["features", "diff", str(path), str(copy), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["worst"]["view"] == 7
    assert main(["features", "diff", str(path), str(copy)]) == 0
    out = capsys.readouterr().out
    assert "worst view: house01_house01_02 view 7" in out and "keys only in B: 1: elsewhere_vp" in out
    # a kext export against plain features: masked views are zero in one file only
    k = diff_feature_files(path, setup["files"]["kext+thresholds"])
    assert k["zero_in_one_file_views"] > 0 and k["cosine"]["min"] == 0.0
    assert main(["features", "diff", str(path), str(tmp_path / "missing.hdf5")]) == 2


def test_eval_cvdn_from_a_feature_file_reports_goal_progress(setup, tmp_path):
    """`avln eval --dataset cvdn --features F --source none`: CVDN's NDH on graphs, annotations and a feature
    file alone (as a user runs real NDH), here an NDH file made from the tiny world's paths (target room: the
    goal and its neighbours); every episode has GP, and GP is the region distance gained."""
    import shutil

    from avln.datasets import load_dataset
    from avln.graph import load_graph

    data = tmp_path / "data"
    shutil.copytree(setup["world"] / "connectivity", data / "connectivity")
    r2r = load_dataset("r2r", "val_seen", setup["world"])[:3]
    ndh = []
    for i, it in enumerate(r2r):
        g = load_graph(data / "connectivity", it.scan)
        ndh.append({"scan": it.scan, "game_idx": i, "inst_idx": 0, "target": "lamp",
                    "start_pano": {"pano": it.path[0], "heading": it.heading}, "planner_path": list(it.path),
                    "player_path": list(it.path), "end_panos": [it.path[-1], *g.neighbours(it.path[-1])],
                    "dialog_history": [{"role": "navigator", "message": "where?"},
                                       {"role": "oracle", "message": it.instruction}]})
    (data / "cvdn").mkdir()
    (data / "cvdn" / "NDH_val_seen.json").write_text(json.dumps(ndh))
    out = tmp_path / "cvdn.json"
    assert main(["eval", "--world", str(data), "--dataset", "cvdn", "--split", "val_seen", "--checkpoint",
                 str(setup["ckpt"]), "--methods", "base,kext", "--k", str(K), "--features", str(setup["files"]["base"]),
                 "--source", "none", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["dataset"] == "cvdn" and {r["method"] for r in report["results"]} == {"base", "kext"}
    rows = [json.loads(l) for l in out.with_suffix(".episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 6
    for row, it in zip(rows, ndh + ndh):
        g = load_graph(data / "connectivity", it["scan"])
        dist = lambda v: min(g.distance(v, e) for e in it["end_panos"])  # noqa: E731
        assert row["metrics"]["GP"] == pytest.approx(dist(row["trajectory"][0]) - dist(row["trajectory"][-1]))
    assert all(r["GP"] == pytest.approx(np.mean([x["metrics"]["GP"] for x in rows if x["label"] == r["label"]]))
               for r in report["results"])
