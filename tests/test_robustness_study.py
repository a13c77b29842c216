"""The robustness study on a tiny embedded world with an untrained agent: corrupted conditions really
change what the encoder sees, the study's numbers are the harness's numbers for those images, the
tables are complete, and ``avln robustness`` runs end to end with clear errors for bad arguments."""

import json

import numpy as np
import pytest
import torch

from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder
from avln.episodes import EncoderObserver, run_episodes
from avln.evaluation import COMBINATIONS, EvalConfig, Evaluator, MethodParams, method_config, summarise
from avln.tasks import task_for
from avln.robustness import CORRUPTIONS, CorruptionConfig, corruption_figure
from avln.datasets import load_dataset
from avln.world.store import PanoramaStore
from matplotlib.image import imread
from avln.compute import ViTCost
from avln.geometry import NUM_VIEWS
from avln.robustness_study import (
    _add_relative_metrics,
    Condition,
    MeasuredTransform,
    label_params,
    StudyConfig,
    conditions,
    derived_evaluator,
    markdown,
    planned_runs,
    run_study,
    tables,
    write_study,
)

pytest.importorskip("mujoco")

PARAMS = MethodParams(k=2, aggressiveness=0.02, lsh_threshold=0.85)
LIMIT, STEPS = 2, 3


@pytest.fixture(scope="module", autouse=True)
def _fast_cpu(one_thread):
    """Every test of the module on one torch thread (conftest's ``one_thread``)."""


@pytest.fixture(scope="module")
def checkpoint(walking_checkpoints):
    """An untrained agent that walks rather than stopping at once on the study's episodes, so the LSH cache
    has a history."""
    return walking_checkpoints(LIMIT)


def _study(world, checkpoint, **kw) -> StudyConfig:
    return StudyConfig(str(world), severity=3, split="val_seen", limit=LIMIT, checkpoint=str(checkpoint),
                       params=PARAMS, max_steps=STEPS, **kw)


@pytest.fixture(scope="module")
def proto(tiny_world, checkpoint):
    cfg = EvalConfig(str(tiny_world), split="val_seen", params=PARAMS, max_steps=STEPS, limit=LIMIT,
                     checkpoint=str(checkpoint))
    return Evaluator(cfg, progress=False)


@pytest.fixture(scope="module")
def study(tiny_world, checkpoint, proto):
    cfg = _study(tiny_world, checkpoint, corruptions=("low_lighting", "motion_blur"), denoise="median5")
    return cfg, run_study(cfg, progress=False, log=lambda msg: None, evaluator=proto)


def test_plan_covers_both_tables_once():
    cfg = StudyConfig("w")
    labels = [c.label for c in conditions(cfg)]
    assert labels == ["clean"] + [f"{c}-s3" for c in CORRUPTIONS]
    runs = planned_runs(cfg)
    assert len(runs) == len(set(runs))
    # table 1: 6 conditions x (base, all); table 2: clean + 2 corruptions x 6 further combinations
    assert len(runs) == 6 * 2 + 3 * (len(COMBINATIONS) - 1)
    planned = {(c.label, m) for c, m in runs}
    for table in tables(cfg).values():
        assert {tuple(r) for r in table["rows"]} <= planned
    dn = StudyConfig("w", denoise="median5", severity=5)
    assert [c.label for c in conditions(dn)][6:] == ["clean+median5"] + [f"{c}-s5+median5" for c in CORRUPTIONS]
    assert set(tables(dn)) == {"table1", "table2", "table1_median5", "table2_median5"}
    assert Condition(None, 3).transform() is None and Condition(None, 3, denoise="median5").transform() is not None


def test_two_cache_designs_run_every_cached_method_once_per_design():
    one, two = StudyConfig("w"), StudyConfig("w", lsh_caches=("honest", "paper"))
    cached = [m for m in COMBINATIONS if "lsh" in m or m == "all"]
    runs1, runs2 = planned_runs(one), planned_runs(two)
    assert len(runs2) == len(set(runs2)) == len(runs1) + sum(1 for _, m in runs1 if m in cached)
    assert ("clean", "all[paper]") in {(c.label, m) for c, m in runs2}
    assert ["clean", "all[honest]"] in tables(two)["table1"]["rows"]
    method, params = label_params(two, "kext+lsh[paper]")
    assert method == "kext+lsh" and params.lsh_cache == "paper" and params.k == two.params.k
    assert label_params(two, "kext") == ("kext", two.params)
    assert label_params(StudyConfig("w", lsh_caches=("paper",)), "all")[1].lsh_cache == "paper"


def test_config_rejects_bad_values():
    for bad in (dict(severity=0), dict(severity=6), dict(limit=0), dict(denoise="gauss"),
                dict(corruptions=("fog",)), dict(corruptions=("spatter",)), dict(max_steps=0),
                dict(lsh_caches=("grey",)), dict(lsh_caches=())):
        with pytest.raises(ValueError):
            StudyConfig("w", **bad)


def test_corrupted_conditions_change_what_the_encoder_sees(proto):
    item = proto.items[0]
    vp = item.path[0]
    clean = proto.panorama(item.scan, vp)
    nav = proto.graph(item.scan).navigable_views(vp)
    encoder = AdaptivePanoramaEncoder(proto.vit, AdaptiveConfig())
    clean_features = encoder.encode(clean, nav).features
    for name in CORRUPTIONS:
        measured = MeasuredTransform(Condition(name, 3).transform())
        ev = derived_evaluator(proto, measured)
        assert ev.bank is None and ev.transform is measured  # corrupted runs never replay clean features
        _, logs = ev.evaluate("base", PARAMS, online=True)
        assert measured.panoramas == sum(log.panoramas for log in logs) > 0  # every panorama went through it
        assert measured.pixel_shift > 1.0, name
        corrupted = measured.fn(clean, (item.instr_id, 0))
        assert corrupted.shape == clean.shape and not np.array_equal(corrupted, clean)
        diff = (encoder.encode(corrupted, nav).features - clean_features).abs().max().item()
        assert diff > 1e-3, name
    assert proto.bank is not None and proto.transform is None  # the prototype is left as it was


def test_the_lsh_cache_sees_the_corrupted_pixels(proto):
    """Along a fixed path (no agent in the loop) every corruption changes the cache's hits."""
    item = proto.items[0]
    graph = proto.graph(item.scan)

    def hits(cond: Condition) -> tuple[int, int]:
        fn = cond.transform()
        encoder = AdaptivePanoramaEncoder(proto.vit, method_config("lsh", PARAMS))
        encoder.reset_episode()
        for step, vp in enumerate(item.path):
            images = proto.panorama(item.scan, vp)
            encoder.encode(images if fn is None else fn(images, (item.instr_id, step)), graph.navigable_views(vp))
        return encoder.cache.stats.lookups, encoder.cache.stats.hits

    lookups, clean_hits = hits(Condition(None, 3))
    assert clean_hits > 0
    for name in CORRUPTIONS:
        n, h = hits(Condition(name, 3))
        assert n == lookups and h != clean_hits, name


def test_study_numbers_are_the_harness_numbers_for_those_images(study, proto):
    cfg, report = study
    by = {(r["condition"], r["method"]): r for r in report["results"]}
    # replay one corrupted run by hand: same images (keyed by instruction and step), same encoder
    cc = CorruptionConfig("low_lighting", 3, cfg.seed)
    encoder = AdaptivePanoramaEncoder(proto.vit, method_config("all", PARAMS))
    torch.manual_seed(cfg.seed)
    observer = EncoderObserver(encoder, proto.panorama, None, lambda im, key: cc.apply(im, *key))
    logs = run_episodes(proto.items, task_for("r2r", STEPS), proto.env, proto.agent, observer, seed=cfg.seed)
    expect = summarise(logs, encoder, timed=True)
    got = by[("low_lighting-s3", "all")]
    assert got["SR"] == expect["SR"] and got["GMACs"] == pytest.approx(expect["GMACs"])
    assert got["cache"]["lookups"] == expect["cache"]["lookups"] > 0 and got["hit_rate"] == expect["cache"]["hit_rate"]


def test_relative_metrics_pair_each_row_with_its_base_and_its_clean_run():
    """Reduction vs base under the *same* condition, SR change vs the *same method* on clean images."""
    rows = [dict(condition="clean", method="base", SR=50.0, GMACs=10.0),
            dict(condition="clean", method="all", SR=40.0, GMACs=2.5),
            dict(condition="blur", method="base", SR=30.0, GMACs=12.0),
            dict(condition="blur", method="all", SR=25.0, GMACs=4.0),
            dict(condition="blur", method="kext", SR=20.0, GMACs=6.0)]  # no clean kext run
    _add_relative_metrics(rows)
    got = {(r["condition"], r["method"]): (r["GMACs_reduction"], r["SR_delta_vs_clean"]) for r in rows}
    assert got == {("clean", "base"): (1.0, 0.0), ("clean", "all"): (4.0, 0.0), ("blur", "base"): (1.0, -20.0),
                   ("blur", "all"): (3.0, -15.0), ("blur", "kext"): (2.0, None)}


def test_study_tables_and_relative_metrics(study, proto, tmp_path):
    cfg, report = study
    by = {(r["condition"], r["method"]): r for r in report["results"]}
    for table in report["tables"].values():
        for cond, method in table["rows"]:
            assert (cond, method) in by
    view = ViTCost.from_config(proto.vit.cfg).full_view_macs("paper")
    for (cond, method), r in by.items():
        base = by[(cond, "base")]
        # base encodes all 36 views of every panorama in full: its GMACs follow from the panorama count alone
        base_gmacs = base["panoramas_per_trajectory"] * NUM_VIEWS * view / 1e9
        assert base["GMACs"] == pytest.approx(base_gmacs, rel=1e-9)
        assert r["GMACs_reduction"] == pytest.approx(base_gmacs / r["GMACs"], rel=1e-9)
        if cond == "clean":
            assert r["SR_delta_vs_clean"] == 0.0
        assert (r["hit_rate"] is not None) == ("lsh" in method or method == "all")
        if "kext" in method or method == "all":  # masks views: never more compute per panorama than base
            per = r["GMACs"] / r["panoramas_per_trajectory"]
            assert per < base["GMACs"] / base["panoramas_per_trajectory"]
        assert (r["pixel_shift"] == 0.0) == (cond == "clean")
    assert by[("clean+median5", "base")]["pixel_shift"] > 0  # the denoiser alone changes the input too
    assert len([k for k in by if k[0] == "motion_blur-s3+median5"]) == len(COMBINATIONS) + 1
    assert report["estimate_seconds"] > 0 and report["episodes"] == LIMIT

    paths = write_study(report, cfg, tmp_path / "out")
    assert json.loads(paths["json"].read_text())["results"][0]["condition"] == "clean"
    md = paths["markdown"].read_text()
    assert md.count("## Table") == 4 and "| Low Lighting (s3) + median5 | kext+lsh |" in md
    # the figures show the split's first start panorama, clean and under each corruption at the study's
    # severity and seed; the second one denoised with the study's denoiser
    pano, where = _first_start_panorama(cfg.world_dir, cfg.split)
    assert json.loads(paths["json"].read_text())["figure_panorama"] == where
    plain = imread(corruption_figure(pano, cfg.severity, tmp_path / "plain.png", seed=cfg.seed))
    denoised = imread(corruption_figure(pano, cfg.severity, tmp_path / "dn.png", seed=cfg.seed, denoise_method="median5"))
    assert np.array_equal(imread(paths["figure"]), plain) and np.array_equal(imread(paths["figure_denoised"]), denoised)
    assert not np.array_equal(plain, denoised)
    assert markdown(report) == md


def _first_start_panorama(world_dir: str, split: str) -> tuple[np.ndarray, str]:
    """The panorama the study's figures show: where the split's first instruction starts."""
    item = load_dataset("r2r", split, world_dir)[0]
    with PanoramaStore(world_dir) as store:
        return store.panorama(item.scan, item.path[0]), f"{item.scan}/{item.path[0]}"


def test_cli_end_to_end(tiny_world, checkpoint, tmp_path, capsys):
    from avln.cli import main

    out = tmp_path / "rob"
    rc = main(["robustness", "--world", str(tiny_world), "--out", str(out), "--limit", "1", "--max-steps", "2",
               "--split", "val_seen", "--checkpoint", str(checkpoint), "--no-progress"])
    assert rc == 0
    report = json.loads((out / "robustness.json").read_text())
    assert {c["label"] for c in report["conditions"]} == {"clean"} | {f"{c}-s3" for c in CORRUPTIONS}
    assert {(r["condition"], r["method"]) for r in report["results"]} >= {(f"{c}-s3", "all") for c in CORRUPTIONS}
    assert report["config"]["severity"] == 3 and report["config"]["params"]["k"] == MethodParams().k
    assert (out / "robustness.md").is_file() and not (out / "corruptions_median5.png").exists()
    pano, where = _first_start_panorama(str(tiny_world), "val_seen")
    assert report["figure_panorama"] == where
    assert np.array_equal(imread(out / "corruptions.png"), imread(corruption_figure(pano, 3, tmp_path / "c.png", seed=0)))
    captured = capsys.readouterr()
    assert "Table 2" in captured.out and "estimate" in captured.err


def test_cli_bad_arguments(tiny_world, checkpoint, tmp_path, capsys):
    from avln.cli import main

    common = ["robustness", "--world", str(tiny_world), "--out", str(tmp_path / "x"), "--checkpoint", str(checkpoint)]
    for extra, words in ((["--severity", "6"], "severity"), (["--limit", "0"], "limit"),
                         (["--denoise", "gauss"], "denoiser"), (["--k=-1"], "--k"),
                         (["--lsh-threshold", "1.5"], "--lsh-threshold"), (["--lsh-cache", "grey"], "LSH cache")):
        assert main(common + extra) == 2
        assert words in capsys.readouterr().err
    assert main(["robustness", "--world", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    assert "avln world build" in capsys.readouterr().err
    assert main(["robustness", "--world", str(tiny_world), "--out", str(tmp_path / "x"),
                 "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    for argv in (["robustness", "--world", str(tiny_world)], common + ["--severity", "high"]):
        with pytest.raises(SystemExit) as exc:  # argparse: missing --out, non-integer severity
            main(argv)
        assert exc.value.code == 2
    assert not (tmp_path / "x").exists()
