"""benchmarks/six_benchmarks.py: which report each (task, agent) row comes from, reductions and relative SR
drops against each report's own base, the averages beside the paper's, and missing reports said so."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("six_benchmarks", ROOT / "benchmarks" / "six_benchmarks.py")
six = importlib.util.module_from_spec(spec)
spec.loader.exec_module(six)


def _row(label: str, sr: float, gmacs: float, **extra) -> dict:
    paired = None if label == "base" else {"SR": {"diff": sr - 50.0, "ci_low": sr - 53.0, "ci_high": sr - 47.0}}
    return {"label": label, "SR": sr, "OSR": sr + 10, "SPL": sr - 5, "GMACs": gmacs, "episodes": 10,
            "paired_vs_base": paired, **extra}


def _write(path: Path, dataset: str, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"config": {"dataset": dataset}, "results": rows}))


def test_rows_averages_and_missing_reports(tmp_path):
    res = tmp_path / "results"
    _write(res / "eval_paper_methods.json", "r2r", [_row("base", 50.0, 80.0), _row("kext", 49.0, 40.0),
                                                    _row("all[lsh_cache=honest]", 48.0, 32.0),
                                                    _row("all[lsh_cache=paper]", 45.0, 16.0)])
    # a tasks/ report wins over the fallback; cvdn carries GP and its paired interval
    _write(res / "tasks" / "cvdn_reference.json", "cvdn",
           [_row("base", 40.0, 100.0, GP=2.0), _row("kext", 40.0, 25.0, GP=1.5,
                                                     paired_vs_base={"SR": {"diff": 0.0, "ci_low": -1, "ci_high": 1},
                                                                     "GP": {"diff": -0.5, "ci_low": -0.9, "ci_high": -0.1}}),
            _row("all", 30.0, 20.0, GP=1.0)])
    summary = six.collect(res)
    by = {(r["task"], r["method"]): r for r in summary["rows"]}
    assert by[("r2r", "all")]["label"] == "all[lsh_cache=honest]" and by[("r2r", "all")]["reduction"] == 2.5
    assert by[("r2r", "all_paper_cache")]["reduction"] == 5.0
    assert by[("cvdn", "kext")]["reduction"] == 4.0 and by[("cvdn", "kext")]["paired_GP"]["diff"] == -0.5
    assert by[("cvdn", "all")]["relative_sr_drop"] == pytest.approx(0.25)
    avg = summary["averages"]["reference/all"]
    assert avg["tasks"] == ["r2r", "cvdn"] and avg["reduction"] == pytest.approx((2.5 + 5.0) / 2)
    assert avg["relative_sr_drop"] == pytest.approx((0.04 + 0.25) / 2) and avg["beats_paper_on_both"] is False
    assert avg["within_budget"] is False
    assert "reference/all_paper_cache" in summary["averages"]  # only r2r has it
    # 5.0x at a 10% drop beats the paper's 2.3x at 11.7% on both, yet is outside the 5% budget: two flags
    paper_cache = summary["averages"]["reference/all_paper_cache"]
    assert paper_cache["relative_sr_drop"] == pytest.approx(0.10)
    assert paper_cache["beats_paper_on_both"] is True and paper_cache["within_budget"] is False
    kext = summary["averages"]["reference/kext"]  # 2x at 2% and 4x at 0%: within budget, and beats the paper
    assert kext["relative_sr_drop"] == pytest.approx(0.01) and kext["within_budget"] is True
    assert kext["beats_paper_on_both"] is True
    assert "r2r_back_reference" in summary["missing"] and "cvdn_reference" not in summary["missing"]
    md = six.markdown(summary)
    assert "GP 1.50 m" in md and "-0.5 m [-0.9, -0.1]" in md and "No report (no row)" in md
    assert six.main(["--results", str(res), "--out", str(tmp_path / "out" / "six"), "--no-plot"]) == 0
    assert json.loads((tmp_path / "out" / "six.json").read_text())["paper"] == {"reduction": 2.3, "relative_sr_drop": 0.117}


def test_the_calibrated_row_comes_from_its_own_report_against_its_own_base(tmp_path):
    res = tmp_path / "results"
    _write(res / "tasks" / "soon_duet.json", "soon", [_row("base", 50.0, 80.0), _row("kext", 49.0, 40.0)])
    # the calibrated report's base is its own (same episodes, same agent): reduction and drop against it
    (res / "tasks" / "soon_duet_calibrated.json").write_text(json.dumps({
        "config": {"dataset": "soon", "params": {"k": 1, "aggressiveness": 0.015, "lsh_threshold": None}},
        "results": [_row("base", 40.0, 100.0), _row("kext+thresholds", 38.0, 10.0)]}))
    _write(res / "duet" / "eval_paper_methods.json", "r2r", [_row("base", 50.0, 80.0), _row("kext", 49.0, 40.0)])
    summary = six.collect(res)
    by = {(r["task"], r["method"]): r for r in summary["rows"]}
    cal = by[("soon", "calibrated")]
    assert cal["label"] == "kext+thresholds[k=1,aggressiveness=0.015]" and cal["reduction"] == 10.0
    assert cal["relative_sr_drop"] == pytest.approx(0.05) and cal["source"].endswith("soon_duet_calibrated.json")
    assert by[("soon", "kext")]["reduction"] == 2.0  # the main report's rows keep their own base
    assert ("r2r", "calibrated") not in by  # no calibrated report for duet/r2r here: no row, no guess
    (res / "calibrate_joint_heldout.json").write_text(json.dumps({"chosen": "k=0,A=0,lsh=off"}))
    assert "joint held-out calibration chose for both agents (k=0,A=0,lsh=off" in six.markdown(six.collect(res))
    assert summary["averages"]["duet/calibrated"]["tasks"] == ["soon"]
    bad = res / "tasks" / "soon_duet_calibrated.json"
    bad.write_text(json.dumps({"config": {}, "results": [_row("base", 40.0, 100.0), _row("a", 1.0, 1.0),
                                                         _row("b", 1.0, 1.0)]}))
    with pytest.raises(SystemExit, match="one calibrated method"):
        six.collect(res)


def test_run_plans_the_missing_reports_with_each_tasks_trained_agent(tmp_path, capsys):
    res = tmp_path / "results"
    _write(res / "tasks" / "cvdn_reference.json", "cvdn", [_row("base", 40.0, 100.0)])
    (res / "tasks" / "cvdn_reference_calibrated.json").write_text("{}")
    runs = six.planned_runs("W", res)
    assert len(runs) == 2 * 12 - 2  # every (task, agent) twice (main + calibrated) but CVDN's reference pair
    assert not any("--task cvdn --checkpoint reference_cvdn" in r for r in runs)
    duet_back = [r for r in runs if "--task r2r_back --agent duet" in r]
    assert len(duet_back) == 2 and all("--checkpoint duet_tasks" in r for r in duet_back)
    assert any(r.endswith(f"--json {res / 'tasks' / 'r2r_back_duet_calibrated.json'}") and "--methods base,kext --k 0" in r
               for r in duet_back)
    r2r = [r for r in runs if "--task r2r " in r and "--agent" not in r]
    assert r2r and not any("--checkpoint" in r for r in r2r)  # the packaged R2R agent
    assert len(six.planned_runs("W", res, rerun=True)) == 24
    # every planned line parses as avln eval arguments
    import shlex

    from avln.cli import build_parser

    for r in runs:
        build_parser().parse_args(["eval", *shlex.split(r)])
    assert six.main(["--results", str(res), "--print-commands", "--world", "W"]) == 0
    assert capsys.readouterr().out.count("avln eval --world W") == len(runs)
