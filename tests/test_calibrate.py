"""Calibration: the search on synthetic landscapes (where the optimum is known), then on a tiny embedded
world with an untrained agent (budget respected on the runs made, cheapest of those within budget, the
reported ``avln eval`` flags reproduce the numbers), and the CLI's errors."""

import itertools
import json
from pathlib import Path
import math

import numpy as np
import pytest
from matplotlib.image import imread

import avln.evaluation as evaluation
from avln.calibrate import (
    A_VALUES,
    K_VALUES,
    LSH_VALUES,
    Budget,
    DECISION_RULES,
    CalibrationConfig,
    Runs,
    Setting,
    calibrate,
    coordinate_descent,
    grid_search,
    markdown,
    pareto,
    plot,
    plot_calibration,
    write_calibration,
)
from avln.graph import DataError
from avln.plots import Z95
from avln.evaluation import EvalConfig, Evaluator, MethodParams
from tiny_setup import untrained_checkpoint

BASE_SR, BASE_GMACS = 60.0, 100.0


def _gmacs(s: Setting) -> float:
    """Monotone cost: fewer views with small k, more exits with large A, more hits with a loose threshold."""
    lsh = 1.0 if s.lsh_threshold is None else 0.4 + 0.6 * (s.lsh_threshold - 0.75) / 0.25
    return BASE_GMACS * (0.1 + 0.15 * s.k) * (1 - 20 * s.aggressiveness) * lsh


def _separable_sr(s: Setting) -> float:
    loose = s.lsh_threshold is not None and s.lsh_threshold < 0.85
    return BASE_SR - 10 * (s.k < 3) - 8 * (s.aggressiveness > 0.01) - 6 * loose


def _coupled_sr(s: Setting) -> float:
    """Small k is fine alone but not with aggressive exits: the axes interact."""
    return BASE_SR - 12 * (s.k <= 2 and s.aggressiveness >= 0.009) - 3 * (s.lsh_threshold == 0.8)


class FakeEvaluator:
    """Duck-typed Evaluator: a synthetic SR/GMACs landscape, counting the runs it is asked for."""

    def __init__(self, sr=_separable_sr, episodes: int = 10):
        self.sr, self.items, self.meta, self.bank, self.calls = sr, [None] * episodes, {}, object(), []

    def evaluate(self, name: str, params: MethodParams, online: bool):
        assert not online
        self.calls.append((name, params))
        if name == "base":
            return {"SR": BASE_SR, "SPL": BASE_SR / 2, "GMACs": BASE_GMACS}, []
        s = Setting(params.k, params.aggressiveness if "thresholds" in name else 0.0,
                    params.lsh_threshold if "lsh" in name else None)
        assert s.method == name
        return {"SR": self.sr(s), "SPL": self.sr(s) / 2, "GMACs": _gmacs(s)}, []


def _brute_force(sr, budget: Budget) -> Setting:
    grid = [Setting(k, a, t) for k, a, t in itertools.product(K_VALUES, A_VALUES, LSH_VALUES)]
    return min((s for s in grid if budget.within(sr(s))), key=_gmacs)


def test_budget_absolute_and_relative():
    b = Budget(60.0, 0.05)
    assert b.within(55.0) and not b.within(54.9) and b.min_sr == pytest.approx(55.0)
    assert b.drop(50.0) == pytest.approx(0.10) and b.within(70.0)
    r = Budget(60.0, 0.05, relative=True)
    assert r.within(57.0) and not r.within(56.9) and r.min_sr == pytest.approx(57.0)
    assert Budget(0.0, 0.0, relative=True).within(0.0)  # base never succeeds: nothing can drop


@pytest.mark.parametrize("max_drop", [0.0, 0.05, 0.1, 0.2])
def test_descent_finds_the_grid_optimum_on_a_separable_landscape(max_drop):
    budget = Budget(BASE_SR, max_drop)
    runs = Runs(lambda s: {"SR": _separable_sr(s), "GMACs": _gmacs(s)}, budget)
    end = coordinate_descent(runs, K_VALUES, A_VALUES, LSH_VALUES)
    assert end == runs.cheapest(list(runs.records)) == _brute_force(_separable_sr, budget)
    assert len(runs.records) < 40  # vs 150 for the grid


def test_search_never_picks_over_budget_and_picks_the_cheapest_it_measured():
    for sr, max_drop, relative in itertools.product((_separable_sr, _coupled_sr), (0.0, 0.05, 0.1), (False, True)):
        budget = Budget(BASE_SR, max_drop, relative)
        runs = Runs(lambda s, sr=sr: {"SR": sr(s), "GMACs": _gmacs(s)}, budget)
        coordinate_descent(runs, K_VALUES, A_VALUES, LSH_VALUES)
        chosen = runs.cheapest(list(runs.records))
        ok = [s for s, r in runs.records.items() if budget.within(r["SR"])]
        assert budget.within(sr(chosen)) and _gmacs(chosen) == min(_gmacs(s) for s in ok)
        grid = Runs(runs.measure, budget)
        grid_search(grid, K_VALUES, A_VALUES, LSH_VALUES)
        best = grid.cheapest(list(grid.records))
        assert len(grid.records) == len(K_VALUES) * len(A_VALUES) * len(LSH_VALUES) and best == _brute_force(sr, budget)
        assert _gmacs(best) <= _gmacs(chosen)


def test_the_search_starts_at_k_0_navigable_only():
    """k = 0 (navigable views only, the NAP-style peer) is in the default space and is chosen where it is
    within budget: on R2R-style graphs it can be the cheapest setting there is."""
    assert K_VALUES[0] == 0
    budget = Budget(BASE_SR, 0.05)
    def sr(s: Setting) -> float:
        return BASE_SR - 8 * (s.aggressiveness > 0.01) - 8 * (s.lsh_threshold == 0.8)

    runs = Runs(lambda s: {"SR": sr(s), "GMACs": _gmacs(s)}, budget)
    end = coordinate_descent(runs, K_VALUES, A_VALUES, LSH_VALUES)
    assert end is not None and end.k == 0 and end == _brute_force(sr, budget)


def test_tome_r_is_an_axis_of_the_search():
    """``--tome-values``: settings with merging name the tome method and its flag, the descent walks the
    axis last and picks merging where it is within budget; a space without it is searched as before."""
    s = Setting(1, 0.015, None, 4)
    assert s.method == "kext+thresholds+tome" and s.label == "k=1,A=0.015,lsh=off,r=4"
    assert s.params().tome_r == 4 and s.eval_flags()[-2:] == ["--tome-r", "4"]
    assert Setting(2).label == "k=2,A=0,lsh=off" and "--tome-r" not in Setting(2).eval_flags()

    def gmacs(s: Setting) -> float:
        return _gmacs(s) / (1 + 0.25 * s.tome_r)

    def sr(s: Setting) -> float:
        return _separable_sr(s) - 10 * (s.tome_r > 4)

    budget = Budget(BASE_SR, 0.05)
    runs = Runs(lambda s: {"SR": sr(s), "GMACs": gmacs(s)}, budget)
    end = coordinate_descent(runs, K_VALUES, A_VALUES, LSH_VALUES, tome_values=(0, 2, 4, 8))
    grid = [Setting(k, a, t, r) for k, a, t, r in itertools.product(K_VALUES, A_VALUES, LSH_VALUES, (0, 2, 4, 8))]
    best = min((s for s in grid if budget.within(sr(s))), key=gmacs)
    assert end == best and end.tome_r == 4
    with pytest.raises(DataError, match="ToMe r"):
        CalibrationConfig("w", tome_values=(-1,))


def test_nothing_within_budget():
    runs = Runs(lambda s: {"SR": 0.0, "GMACs": _gmacs(s)}, Budget(BASE_SR, 0.05))
    assert coordinate_descent(runs, K_VALUES, A_VALUES, LSH_VALUES) is None
    assert runs.cheapest(list(runs.records)) is None


def test_calibrate_report_on_a_synthetic_landscape(tmp_path):
    ev = FakeEvaluator(_coupled_sr)
    report = calibrate(CalibrationConfig("/", max_sr_drop=0.05, decide="point"), progress=False, log=lambda m: None,
                       evaluator=ev)
    names = [(n, p) for n, p in ev.calls]
    assert len(names) == len(set(names)) == report["search"]["runs"] + 1  # memoised; +1 for base
    recs = report["records"]
    ch = report["chosen"]
    assert ch["within_budget"] and ch["SR"] >= report["budget"]["min_SR"] - 1e-9
    assert ch["GMACs"] == min(r["GMACs"] for r in recs if r["within_budget"])
    assert sum(r["chosen"] for r in recs) == 1 and ch["GMACs_reduction"] == pytest.approx(BASE_GMACS / ch["GMACs"])
    front = pareto(recs)
    assert all(r["pareto"] == (r in front) for r in recs)
    assert all(not (o["GMACs"] <= f["GMACs"] and o["SR"] > f["SR"]) for f in front for o in recs)
    assert ch["eval_command"].startswith("avln eval --world / --split val_seen --methods base,")
    paths = write_calibration(report, tmp_path / "cal.json")
    assert json.loads(paths["json"].read_text())["chosen"]["label"] == ch["label"]
    assert f"**chosen: {ch['label']}**" in paths["markdown"].read_text()
    # what the plot shows: base and every setting at their (GMACs, SR), grouped by the budget, with the
    # binomial 95% interval over the report's episodes; the frontier is the records' one
    shown = plot_calibration(report)
    by = {p.label: p for p in shown.points}
    assert len(by) == len(shown.points) == len(recs) + 1
    for r in recs + [dict(report["base"], label="base")]:
        group = "base" if r["label"] == "base" else "within" if r["within_budget"] else "over"
        sr = r["SR"] / 100
        assert (by[r["label"]].GMACs, by[r["label"]].SR, by[r["label"]].group) == (r["GMACs"], r["SR"], group)
        assert by[r["label"]].ci95 == pytest.approx(Z95 * 100 * math.sqrt(sr * (1 - sr) / report["episodes"]))
    assert [l for l in shown.frontier if l != "base"] == [r["label"] for r in front]
    assert ("base" in shown.frontier) == (not any(r["GMACs"] <= BASE_GMACS and r["SR"] >= BASE_SR for r in recs))
    # named: the frontier, base and the chosen setting; the budget line and the chosen star are drawn
    assert sorted(m for l in shown.labels for m in l.members) == sorted(set(shown.frontier) | {"base", ch["label"]})
    handles, names = shown.axes.get_legend_handles_labels()
    drawn = dict(zip(names, handles))
    assert list(drawn["SR budget"].get_ydata()) == [report["budget"]["min_SR"]] * 2
    assert drawn[f"chosen {ch['label']}"].get_offsets().tolist() == [[ch["GMACs"], ch["SR"]]]
    assert {"within budget", "over budget", "base"} <= set(names)
    assert np.array_equal(imread(paths["plot"]), imread(shown.save(tmp_path / "again.png")))


class EpisodeEvaluator:
    """Duck-typed Evaluator with per-episode outcomes: base succeeds on the first ``base_hits`` of ``n``
    episodes; a setting's outcomes are ``outcomes(setting)`` (a 0/1 list), so paired intervals are known."""

    def __init__(self, outcomes, n: int = 200, base_hits: int = 120):
        self.outcomes, self.n = outcomes, n
        self.base = [1.0] * base_hits + [0.0] * (n - base_hits)
        self.items, self.meta, self.bank = [None] * n, {}, object()

    def _run(self, succ, gmacs):
        from types import SimpleNamespace

        logs = [SimpleNamespace(episode_id=str(i), metrics={"SR": v, "SPL": v}) for i, v in enumerate(succ)]
        sr = 100 * sum(succ) / len(succ)
        return {"SR": sr, "SPL": sr, "GMACs": gmacs}, logs

    def evaluate(self, name: str, params: MethodParams, online: bool):
        if name == "base":
            return self._run(self.base, BASE_GMACS)
        s = Setting(params.k, params.aggressiveness if "thresholds" in name else 0.0,
                    params.lsh_threshold if "lsh" in name else None)
        return self._run(self.outcomes(self.base, s), _gmacs(s))


def test_the_interval_rule_refuses_a_drop_the_data_cannot_bound():
    """k=1 loses 8 of 200 episodes (4 points, inside a 5-point budget as a point estimate, but its paired
    interval reaches past -5); k=2 changes 4 episodes each way (SR equal to base); everything else is base.
    The interval rule must pick k=2, the point rule k=1; both agree with the bootstrap recomputed here."""
    from avln.paired import paired_difference

    def outcomes(base, s: Setting):
        out = list(base)
        if s.k == 1:
            out[:8] = [0.0] * 8
        elif s.k == 2:
            out[:4] = [0.0] * 4
            out[-4:] = [1.0] * 4
        return out

    space = dict(k_values=(1, 2, 4), a_values=(0.0,), lsh_values=(None,))
    chosen = {}
    for decide in ("interval", "point"):
        ev = EpisodeEvaluator(outcomes)
        rep = calibrate(CalibrationConfig("/", max_sr_drop=0.05, decide=decide, **space), progress=False,
                        log=lambda m: None, evaluator=ev)
        chosen[decide] = rep["chosen"]["k"]
        assert rep["budget"]["decide"] == decide and rep["budget"]["points"] == pytest.approx(5.0)
        for r in rep["records"]:
            mine = paired_difference([100 * v for v in ev.base], [100 * v for v in outcomes(ev.base, Setting(r["k"]))])
            assert r["paired_SR"]["ci_low"] == pytest.approx(mine["ci_low"])
            assert r["within_budget"] == (mine["ci_low"] >= -5.0 if decide == "interval" else r["SR"] >= 55.0)
        assert "lower bound of the paired" in markdown(rep) or decide == "point"
    k1 = paired_difference([100 * v for v in ev.base], [100 * v for v in outcomes(ev.base, Setting(1))])
    assert k1["diff"] == pytest.approx(-4.0) and k1["ci_low"] < -5.0  # the premise of the test
    assert chosen == {"interval": 2, "point": 1}
    with pytest.raises(ValueError, match="paired"):  # no per-episode records: the interval rule cannot judge
        Runs(lambda s: {"SR": 60.0, "GMACs": 1.0}, Budget(60.0, 0.05), "interval")(Setting(1), "x")
    with pytest.raises(ValueError, match="decision"):
        CalibrationConfig("/", max_sr_drop=0.05, decide="median")
    # relative budgets convert to points of base SR
    assert Budget(60.0, 0.05, relative=True).points == pytest.approx(3.0)
    assert Budget(60.0, 0.05, relative=True).interval_within(-3.0) and not Budget(60.0, 0.05, True).interval_within(-3.1)


def test_eval_flags_parse_back_to_the_setting():
    import argparse

    from avln.commands.eval import add_eval_arguments, build_config

    for s in (Setting(3), Setting(1, 0.022), Setting(6, 0.0, 0.8), Setting(2, 0.009, 0.95)):
        p = argparse.ArgumentParser()
        add_eval_arguments(p)
        cfg = build_config(p.parse_args(s.eval_flags()))
        assert cfg.methods == ("base", s.method) and not cfg.sweeps
        assert evaluation.method_config(s.method, cfg.params) == evaluation.method_config(s.method, s.params())


def test_cli_defaults_are_the_module_search_space():
    from avln.cli import build_parser

    args = build_parser().parse_args(["calibrate", "--max-sr-drop", "0.05"])
    assert (args.k_values, args.a_values, args.lsh_values) == (K_VALUES, A_VALUES, LSH_VALUES)
    assert args.split == "val_seen" and args.search == "descent" and not args.relative
    assert args.decide == "interval" == CalibrationConfig("/", max_sr_drop=0.05).decide


# ----------------------------------------------------------------------------- on a tiny world

LIMIT = 6  # instructions come three per path: six give two paths
#: k = 35 keeps all 36 views around any navigable view, and with A = 0 and the cache off that setting
#: encodes exactly what base does: its SR is base's, so every budget has a setting within it
BASE_K = 35
SPACE = dict(k_values=(1, 2, 4, BASE_K), a_values=(0.0, 0.009, 0.022), lsh_values=(None, 0.8, 0.9))


@pytest.fixture(scope="module")
def checkpoint(one_thread, tiny_world, tmp_path_factory):
    """An untrained agent that walks and succeeds on some but not all instructions, so SR budgets could bind."""
    return untrained_checkpoint(tiny_world, tmp_path_factory.mktemp("ckpt") / "ref.pt", limit=LIMIT,
                                accept=lambda s: s["panoramas_per_trajectory"] > 2 and 0 < s["SR"] < 100)


@pytest.fixture(scope="module")
def evaluator(tiny_world, checkpoint):
    return Evaluator(EvalConfig(str(tiny_world), split="val_seen", limit=LIMIT, checkpoint=str(checkpoint)),
                     progress=False)


@pytest.mark.parametrize("max_drop", [0.0, 0.34])
def test_calibrate_on_a_world_respects_the_budget(tiny_world, checkpoint, evaluator, max_drop):
    kw = dict(world_dir=str(tiny_world), max_sr_drop=max_drop, limit=LIMIT, checkpoint=str(checkpoint), **SPACE)
    report = calibrate(CalibrationConfig(**kw), progress=False, log=lambda m: None, evaluator=evaluator)
    base_sr, recs = report["base"]["SR"], report["records"]
    for r in recs:  # the verdict is the budget applied to the paired interval that run measured
        assert r["within_budget"] == (r["paired_SR"]["ci_low"] >= -100 * max_drop - 1e-9)
        assert r["paired_SR"]["diff"] == pytest.approx(r["SR"] - base_sr)
    ok = [r for r in recs if r["within_budget"]]
    ch = report["chosen"]
    as_base = next(r for r in recs if r["label"] == f"k={BASE_K},A=0,lsh=off")  # where the descent starts
    assert (as_base["SR"], as_base["GMACs"]) == (base_sr, pytest.approx(report["base"]["GMACs"]))
    assert ch is not None and ok  # so the checks below always run
    assert ch["within_budget"] and ch["GMACs"] == min(r["GMACs"] for r in ok)
    grid = calibrate(CalibrationConfig(search="grid", **kw), progress=False, log=lambda m: None, evaluator=evaluator)
    assert grid["search"]["runs"] == 4 * 3 * 3 > report["search"]["runs"]
    by_label = {r["label"]: r for r in grid["records"]}
    for r in recs:  # bank replay is deterministic: the same setting measures the same in both searches
        assert (r["SR"], r["GMACs"]) == (by_label[r["label"]]["SR"], by_label[r["label"]]["GMACs"])
    assert grid["chosen"]["GMACs"] <= ch["GMACs"]  # the full grid can only do as well or better


def test_cli_end_to_end_and_reproducible_with_avln_eval(tiny_world, checkpoint, tmp_path, capsys):
    from avln.cli import main

    out = tmp_path / "cal.json"
    rc = main(["calibrate", "--world", str(tiny_world), "--checkpoint", str(checkpoint), "--limit", str(LIMIT),
               "--max-sr-drop", "0.05", "--k-values", f"1,4,{BASE_K}", "--a-values", "0,0.022", "--lsh-values", "off,0.9",
               "--json", str(out), "--no-progress"])
    report = json.loads(out.read_text())
    assert report["chosen"] is not None and rc == 0  # k=35 (= base) is always within budget
    assert out.with_suffix(".md").is_file()  # and the plot beside it is the one of this report:
    assert np.array_equal(imread(out.with_suffix(".png")), imread(plot(report, tmp_path / "again.png")))
    assert report["budget"] == {"max_sr_drop": 0.05, "relative": False, "min_SR": report["base"]["SR"] - 5.0,
                                "points": 5.0, "decide": "interval", "rule": DECISION_RULES["interval"]}
    ch = report["chosen"]
    assert capsys.readouterr().out.strip().endswith(ch["eval_command"])
    ev_out = tmp_path / "eval.json"
    assert main(["eval", *ch["eval_args"], "--json", str(ev_out)]) == 0
    base, chosen = json.loads(ev_out.read_text())["results"]
    assert (base["SR"], base["GMACs"]) == (report["base"]["SR"], report["base"]["GMACs"])
    assert (chosen["method"], chosen["SR"], chosen["GMACs"]) == (ch["method"], ch["SR"], ch["GMACs"])


def test_cli_searches_tome_r_with_the_real_encoder(tiny_world, checkpoint, tmp_path):
    """``--tome-values 0,2``: the merging setting is measured online (its features are not the bank's),
    priced by its token schedule, and its eval command carries ``--tome-r``."""
    from avln.cli import main

    out = tmp_path / "cal_tome.json"
    assert main(["calibrate", "--world", str(tiny_world), "--checkpoint", str(checkpoint), "--limit", str(LIMIT),
                 "--max-sr-drop", "1.0", "--k-values", "2", "--a-values", "0", "--lsh-values", "off",
                 "--tome-values", "0,2", "--json", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    recs = {r["label"]: r for r in report["records"]}
    plain, merged = recs["k=2,A=0,lsh=off"], recs["k=2,A=0,lsh=off,r=2"]
    assert merged["method"] == "kext+tome" and merged["tome_r"] == 2 and merged["GMACs"] < plain["GMACs"]
    assert report["chosen"]["label"] == merged["label"] and "--tome-r 2" in report["chosen"]["eval_command"]


def test_calibrate_any_agent_and_reproduce_with_avln_eval(one_thread, tiny_world, tmp_path, monkeypatch, capsys):
    """--agent: the README's user agent (its own ViT) is calibrated through the same harness, and the chosen
    setting's command names the agent, so avln eval reproduces its numbers."""
    from avln.cli import main

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "examples"))
    out = tmp_path / "cal_user.json"
    rc = main(["calibrate", "--world", str(tiny_world), "--agent", "my_agent:make_agent", "--agent-option",
               "max_moves=3", "--limit", str(LIMIT), "--max-sr-drop", "0.5", "--k-values", f"1,{BASE_K}", "--a-values", "0",
               "--lsh-values", "off", "--json", str(out), "--no-progress"])
    report = json.loads(out.read_text())
    assert rc == 0 and report["chosen"] is not None
    ch = report["chosen"]
    assert ch["eval_args"][ch["eval_args"].index("--agent") + 1] == "my_agent:make_agent"
    assert "max_moves=3" in ch["eval_args"]
    capsys.readouterr()
    ev_out = tmp_path / "eval_user.json"
    assert main(["eval", *ch["eval_args"], "--json", str(ev_out)]) == 0
    ev = json.loads(ev_out.read_text())
    assert ev["agent"]["name"] == "heading rule"
    base, chosen = ev["results"]
    assert (base["SR"], base["GMACs"]) == (report["base"]["SR"], report["base"]["GMACs"])
    assert (chosen["SR"], chosen["GMACs"]) == (ch["SR"], ch["GMACs"])


def test_cli_bad_arguments(tiny_world, checkpoint, tmp_path, capsys):
    from avln.cli import main

    common = ["calibrate", "--world", str(tiny_world), "--checkpoint", str(checkpoint)]
    for extra, words in ((["--max-sr-drop", "5"], "fraction"), (["--max-sr-drop", "-0.1"], "fraction"),
                         (["--max-sr-drop", "0.05", "--limit", "0"], "limit"),
                         (["--max-sr-drop", "0.05", "--k-values=-1,2"], "k values"),
                         (["--max-sr-drop", "0.05", "--lsh-values", "off,1.5"], "LSH thresholds"),
                         (["--max-sr-drop", "0.05", "--a-values", "-0.01"], "A values")):
        assert main(common + extra) == 2
        assert words in capsys.readouterr().err
    assert main(["calibrate", "--world", str(tmp_path / "nope"), "--max-sr-drop", "0.05"]) == 2
    assert "avln world build" in capsys.readouterr().err
    for extra in ([], ["--max-sr-drop", "0.05", "--a-values", "fast"], ["--max-sr-drop", "0.05", "--search", "random"]):
        with pytest.raises(SystemExit) as exc:  # argparse: required flag, malformed list, unknown search
            main(common + extra)
        assert exc.value.code == 2
