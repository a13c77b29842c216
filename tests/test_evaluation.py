"""The evaluation harness on a tiny embedded world with an untrained agent: the bank replays online
encoding exactly, compute is accounted exactly, reports are written, the CLI runs end to end."""

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest

import avln.evaluation as evaluation
import torch

from avln.compute import ViTCost
from avln.encoder import AdaptivePanoramaEncoder, ViewStatus
from avln.evaluation import (
    EvalConfig, Evaluator, MethodParams, expand_runs, method_config, method_mechanisms, plot_sr_vs_gmacs,
    summarise, write_report,
)
from avln.plots import Z95
from matplotlib.image import imread
from avln.graph import NavGraph, Viewpoint
from avln.metrics import dtw, episode_metrics, ndtw

pytest.importorskip("mujoco")


PARAMS = MethodParams(k=2, aggressiveness=0.02, mue_threshold=0.97, lsh_threshold=0.85)


@pytest.fixture(scope="module")
def evaluator(tiny_world, tiny_checkpoint):
    cfg = EvalConfig(str(tiny_world), split="val_unseen", methods=("base", "kext", "kext+thresholds", "mue", "all"),
                     params=PARAMS, limit=4, checkpoint=str(tiny_checkpoint))
    return Evaluator(cfg, progress=False)


def test_bank_replays_online_encoding_exactly(evaluator):
    scan = evaluator.items[0].scan
    graph = evaluator.graph(scan)
    for name in ("base", "kext", "kext+thresholds", "mue", "all"):
        online = AdaptivePanoramaEncoder(evaluator.vit, method_config(name, PARAMS))
        banked = AdaptivePanoramaEncoder(evaluator.vit, method_config(name, PARAMS))
        for vp in list(graph.viewpoints)[:6]:
            images, nav = evaluator.panorama(scan, vp), graph.navigable_views(vp)
            a = online.encode(images, nav)
            b = banked.encode(images, nav, bank=evaluator.bank.get(scan, vp))
            assert np.array_equal(a.status, b.status) and np.array_equal(a.layers, b.layers), name
            torch.testing.assert_close(a.features, b.features, atol=1e-5, rtol=1e-5)
            assert a.block_rows == b.block_rows and a.overhead_macs == b.overhead_macs


def test_vit1_cache_metric_banked_equals_online_and_pays_for_its_probes(evaluator):
    """First-layer-activation similarity: the bank's stored probes give what the online encoder computes,
    each cache hit costs its probe (patch embedding plus one block), misses resume from the probe's block 1
    and give the features of a plain encode, and repeated views hit the cache."""
    scan = evaluator.items[0].scan
    graph = evaluator.graph(scan)
    params = MethodParams(k=2, lsh_metric="vit1", lsh_threshold=0.9)
    online = AdaptivePanoramaEncoder(evaluator.vit, method_config("kext+lsh", params))
    banked = AdaptivePanoramaEncoder(evaluator.vit, method_config("kext+lsh", params))
    cost = ViTCost.from_config(evaluator.vit.cfg)
    vps = list(graph.viewpoints)[:3]
    for vp in vps + vps:  # second pass: the same panoramas again
        images, nav = evaluator.panorama(scan, vp), graph.navigable_views(vp)
        a = online.encode(images, nav)
        b = banked.encode(images, nav, bank=evaluator.bank.get(scan, vp))
        assert np.array_equal(a.status, b.status)
        torch.testing.assert_close(a.features, b.features, atol=1e-5, rtol=1e-5)
        cached = int((a.status == ViewStatus.CACHED).sum())  # misses reuse their probe's block 1
        assert a.overhead_macs >= cached * (cost.patch_embed + cost.block("full")) == a.probe_macs(cost)
        assert a.probe_views == b.probe_views == cached and a.overhead_macs == b.overhead_macs
    assert online.cache.stats.hits == banked.cache.stats.hits > 0
    # resuming from the probe's block 1 gives what a fresh encode gives
    for name in ("kext+lsh", "all"):
        reuse = AdaptivePanoramaEncoder(evaluator.vit, method_config(name, params))
        plain = AdaptivePanoramaEncoder(evaluator.vit, method_config(name.replace("+lsh", "").replace("all", "kext+thresholds"), params))
        images, nav = evaluator.panorama(scan, vps[0]), graph.navigable_views(vps[0])
        r, p = reuse.encode(images, nav), plain.encode(images, nav)  # empty cache: every view misses
        assert np.array_equal(r.layers, p.layers) and r.block_rows == p.block_rows
        torch.testing.assert_close(r.features, p.features, atol=1e-5, rtol=1e-5)
    x = torch.from_numpy(evaluator.panorama(scan, vps[0])[:2])
    from avln.models.vit import preprocess
    vit = evaluator.vit
    by_hand = vit.blocks[0](vit.embed(preprocess(x.numpy()))).mean(1)
    torch.testing.assert_close(evaluator.bank.get(scan, vps[0]).probes[:2], by_hand, atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def walking_evaluator(tiny_world, walking_checkpoint):
    """An untrained agent that walks rather than stopping at once, so the episode's cache has a history."""
    return Evaluator(EvalConfig(str(tiny_world), split="val_seen", limit=4, checkpoint=str(walking_checkpoint)),
                     progress=False)


@pytest.mark.parametrize("name", ["kext+thresholds", "mue", "all", "kext+lsh"])
def test_whole_episodes_replayed_from_the_bank_equal_online_episodes(walking_evaluator, name):
    """Whole episodes, not single panoramas: with exits and cache hits really happening, the bank-replayed
    run takes the same trajectories with the same per-step view statuses, exit layers and compute."""
    evaluator = walking_evaluator
    params = MethodParams(k=2, aggressiveness=0.02, mue_threshold=0.97, lsh_threshold=0.85)
    banked, bl = evaluator.evaluate(name, params, online=False)
    online, ol = evaluator.evaluate(name, params, online=True)
    assert [l.trajectory for l in bl] == [l.trajectory for l in ol]
    assert [l.view_status for l in bl] == [l.view_status for l in ol]
    assert [l.exit_layers for l in bl] == [l.exit_layers for l in ol]
    assert [l.macs_paper for l in bl] == [l.macs_paper for l in ol] and banked["GMACs"] == online["GMACs"]
    if "thresholds" in name or name in ("mue", "all"):
        assert banked["views_per_step"]["exited"] > 0, "no view exited: the test would not test exits"
    if "lsh" in name or name == "all":
        assert banked["cache"]["hits"] == online["cache"]["hits"] > 0, "no cache hit: the test would not test the cache"


def test_methods_agree_online_and_banked_and_account_compute(evaluator):
    cost = ViTCost.from_config(evaluator.vit.cfg)
    base_bank, logs = evaluator.evaluate("base", PARAMS, online=False)
    base_online, logs_online = evaluator.evaluate("base", PARAMS, online=True)
    assert [l.trajectory for l in logs] == [l.trajectory for l in logs_online]
    assert base_bank["SR"] == base_online["SR"] and base_bank["GMACs"] == base_online["GMACs"]
    for log in logs:  # base: every panorama costs 36 full views, nothing else
        assert log.macs_paper == log.panoramas * 36 * cost.full_view_macs("paper")
        assert log.views["full"] == 36 * log.panoramas
        assert 1 <= log.panoramas <= 15 and len(log.trajectory) <= log.panoramas + 1
    assert base_online["wall_ms_per_step"] > 0 and base_bank["wall_ms_per_step"] is None
    kext, _ = evaluator.evaluate("kext", PARAMS, online=False)
    assert kext["views_per_step"]["masked"] > 0
    allm, _ = evaluator.evaluate("all", PARAMS, online=False)
    assert allm["cache"]["lookups"] > 0


def test_report_files(evaluator, tmp_path):
    report = evaluator.run()
    labels = [r["label"] for r in report["results"]]
    assert labels == ["base", "kext", "kext+thresholds", "mue", "all"]
    base = report["results"][0]
    assert base["GMACs_reduction"] == 1.0
    assert all(r["GMACs"] <= base["GMACs"] + 1e-9 for r in report["results"][1:3])
    # the cache judged by what it adds: `all` against `kext+thresholds` (the same run, cache off), paired
    by = {r["label"]: r for r in report["results"]}
    added = by["all"]["cache_vs_uncached"]
    assert added["against"] == "kext+thresholds" and "cache_vs_uncached" not in by["kext"]
    from avln.mechanisms.lsh import LSHConfig

    assert by["kext"]["lsh_config"] is None  # the resolved cache design is recorded with each cached run
    p = by["all"]["params"]
    assert by["all"]["lsh_config"] == dataclasses.asdict(LSHConfig.preset(
        p["lsh_cache"], threshold=p["lsh_threshold"], metric=p["lsh_metric"], bits=p["lsh_bits"]))
    assert added["GMACs_saving"] == pytest.approx(by["kext+thresholds"]["GMACs"] / by["all"]["GMACs"])
    assert added["SR"]["diff"] == pytest.approx(by["all"]["SR"] - by["kext+thresholds"]["SR"])
    fake = [{"method": "kext", "label": "a", "params": {"k": 2, "lsh_threshold": 0.8}},
            {"method": "kext", "label": "b", "params": {"k": 4, "lsh_threshold": 0.8}},
            {"method": "kext+lsh", "label": "c", "params": {"k": 4, "lsh_threshold": 0.9}},
            {"method": "lsh", "label": "d", "params": {"k": 4, "lsh_threshold": 0.9}},
            {"method": "base", "label": "e", "params": {"k": 4, "lsh_threshold": 0.8}}]
    assert [evaluation.uncached_twin(r, fake)["label"] if evaluation.uncached_twin(r, fake) else None
            for r in fake] == [None, None, "b", "e", None]
    paths = write_report(report, tmp_path / "eval.json")
    assert json.loads(paths["json"].read_text())["results"][0]["method"] == "base"
    assert "| base |" in paths["markdown"].read_text()
    # what the plot shows: every method at its (GMACs, SR) with base's binomial 95% interval and every other
    # method's paired one (base SR + the paired interval of its difference), every method named once, the
    # frontier exactly the non-dominated methods
    shown = plot_sr_vs_gmacs(report, tmp_path / "again.png")
    rows = report["results"]
    assert [(p.label, p.GMACs, p.SR) for p in shown.points] == [(r["label"], r["GMACs"], r["SR"]) for r in rows]
    for p, r in zip(shown.points, rows):
        sr = r["SR"] / 100
        assert r["SR_se"] == pytest.approx(100 * math.sqrt(sr * (1 - sr) / r["episodes"]), abs=1e-9)
        if r["label"] == "base":
            assert not p.paired and p.ci95 == pytest.approx(Z95 * r["SR_se"], abs=1e-9)
        else:
            d = r["paired_vs_base"]["SR"]
            assert p.paired and p.interval == pytest.approx((base["SR"] + d["ci_low"], base["SR"] + d["ci_high"]))
    assert sorted(m for l in shown.labels for m in l.members) == sorted(labels)
    for a, b in itertools.combinations([l.bbox for l in shown.labels], 2):
        assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (a, b)
    beats = lambda o, r: o["GMACs"] <= r["GMACs"] and o["SR"] >= r["SR"] and (o["GMACs"], o["SR"]) != (r["GMACs"], r["SR"])
    front = [r for r in rows if r["label"] in shown.frontier]
    assert not any(beats(o, f) for o in rows for f in front)  # nothing beats a frontier point
    assert all(any(f["GMACs"] <= r["GMACs"] and f["SR"] >= r["SR"] for f in front) for r in rows)  # it covers all
    assert shown.axes.get_title() == f"SR vs compute: r2r val_unseen ({base['episodes']} instr.)"
    # write_report draws that same figure
    assert np.array_equal(imread(paths["plot"]), imread(tmp_path / "again.png"))


def test_summary_sr_standard_error_is_binomial_over_episodes(evaluator):
    summary, logs = evaluator.evaluate("base", PARAMS, online=False)
    assert summary["SR_se"] == pytest.approx(100 * math.sqrt(summary["SR"] / 100 * (1 - summary["SR"] / 100) / len(logs)))
    # with successes and failures mixed (the untrained agent may fail every episode): 1 of 4 -> sqrt(3/16)/2
    mixed = [dataclasses.replace(l, metrics={**l.metrics, "SR": float(i == 0)}) for i, l in enumerate(logs)]
    again = summarise(mixed, None, timed=False)
    assert len(mixed) == 4 and again["SR"] == 25.0
    assert again["SR_se"] == pytest.approx(100 * math.sqrt(0.25 * 0.75 / 4))


def test_eval_cli_end_to_end(tiny_world, tiny_checkpoint, tmp_path, capsys):
    from avln.cli import main

    out = tmp_path / "r.json"
    rc = main(["eval", "--world", str(tiny_world), "--methods", "base,kext", "--k", "1,3", "--limit", "2",
               "--checkpoint", str(tiny_checkpoint), "--json", str(out)])
    assert rc == 0
    labels = [r["label"] for r in json.loads(out.read_text())["results"]]
    assert labels == ["base", "kext[k=1]", "kext[k=3]"]
    assert main(["eval", "--world", str(tmp_path / "nope"), "--checkpoint", str(tiny_checkpoint)]) == 2
    assert main(["eval", "--world", str(tiny_world), "--methods", "kext+bogus", "--checkpoint",
                 str(tiny_checkpoint)]) == 2


def test_method_names_and_sweeps():
    assert method_mechanisms("all") == {"kext", "thresholds", "lsh"}
    assert method_mechanisms("base") == set()
    assert method_config("kext+lsh", MethodParams(k=3)).kext.k == 3
    with pytest.raises(ValueError):
        method_mechanisms("mue+thresholds")
    with pytest.raises(ValueError):
        method_mechanisms("fast")
    runs = expand_runs(["base", "kext", "all"], MethodParams(), {"k": (1, 2), "aggressiveness": (0.0, 0.009)})
    assert [(m, p.k, p.aggressiveness) for m, p in runs] == [
        ("base", 4, 9e-4), ("kext", 1, 9e-4), ("kext", 2, 9e-4),
        ("all", 1, 0.0), ("all", 1, 0.009), ("all", 2, 0.0), ("all", 2, 0.009)]


def _line_graph():
    # a -- b -- c -- d, 2 m apart along x
    vps = {n: Viewpoint(n, np.array([2.0 * i, 0, 1.5]), 1.5, True) for i, n in enumerate("abcd")}
    g = NavGraph("line", vps)
    for u, v in zip("abc", "bcd"):
        g.edges.setdefault(u, {})[v] = 2.0
        g.edges.setdefault(v, {})[u] = 2.0
    return g


def test_metrics_by_hand():
    g = _line_graph()
    ref = list("abcd")
    m = episode_metrics(g, list("abcd"), ref)
    assert m["SR"] == 1 and m["NE"] == 0 and m["SPL"] == 1 and m["nDTW"] == 1 and m["TL"] == 6
    m = episode_metrics(g, list("abc"), ref)  # stops 2 m short: success within 3 m
    assert m["SR"] == 1 and m["NE"] == 2 and m["SPL"] == pytest.approx(1.0)
    assert dtw(g, list("abc"), ref) == 2.0
    assert m["nDTW"] == pytest.approx(math.exp(-2.0 / (4 * 3.0)))
    m = episode_metrics(g, list("abcba"), ref)  # overshoots back to start: oracle success only
    assert m["SR"] == 0 and m["OSR"] == 1 and m["SDTW"] == 0 and m["TL"] == 8
    assert ndtw(g, list("a"), ref) < ndtw(g, list("ab"), ref)


def test_r2r_back_metrics_need_the_midstop():
    """R2R-Back (goal = start, midstop = the R2R goal): staying at the start is not a success, walking
    to the midstop and back is, and SPL's shortest length is the round trip (without the midstop the
    shortest length would be 0 and every SPL 0)."""
    g = _line_graph()
    ref = list("abcdcba")
    stay = episode_metrics(g, list("a"), ref, goal="a", midstop="d")
    assert stay["SR"] == 0 and stay["NE"] == 0
    there_and_back = episode_metrics(g, list("abcdcba"), ref, goal="a", midstop="d")
    assert there_and_back["SR"] == 1 and there_and_back["SPL"] == pytest.approx(1.0)
    near_enough = episode_metrics(g, list("abcba"), ref, goal="a", midstop="d")  # c is 2 m from d
    assert near_enough["SR"] == 1 and near_enough["SPL"] == pytest.approx(1.0)  # 8 m walked, 12 m shortest
    not_back = episode_metrics(g, list("abcd"), ref, goal="a", midstop="d")
    assert not_back["SR"] == 0 and not_back["OSR"] == 0  # it began at the goal, but before the midstop
    assert stay["OSR"] == 0 and there_and_back["OSR"] == 1
    passed_back = episode_metrics(g, list("abcdcbab"), ref, goal="a", midstop="d")  # ends 2 m past a: c-b-a-b
    assert passed_back["OSR"] == 1 and passed_back["SR"] == 1  # b is within 3 m of a
