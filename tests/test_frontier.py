"""benchmarks/frontier.py: reports merge only on one base, settings are kept once under a label that does not
depend on the sweep they came from, the budget verdict is the interval rule, and the frontier is Pareto."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("benchmark_frontier", ROOT / "benchmarks" / "frontier.py")
frontier = importlib.util.module_from_spec(spec)
spec.loader.exec_module(frontier)


def _row(method, sr, gmacs, diff=None, lo=None, hi=None, **params):
    r = {"method": method, "label": method, "params": params, "SR": sr, "SPL": sr / 2, "GMACs": gmacs, "episodes": 100}
    if diff is not None:
        r["paired_vs_base"] = {"SR": {"diff": diff, "ci_low": lo, "ci_high": hi}}
    return r


BASE = _row("base", 50.0, 60.0)


def test_merge_keeps_each_setting_once_and_refuses_another_base():
    main = {"results": [BASE, _row("kext", 49.0, 30.0, -1.0, -3.0, 1.0, k=4)]}
    sweep = {"results": [BASE, _row("kext", 49.0, 30.0, -1.0, -3.0, 1.0, k=4), _row("kext", 50.0, 6.0, 0.0, -2.0, 2.0, k=0)]}
    sweep["results"].append(_row("kext", 50.0, 30.0, 0.0, -2.0, 2.0, k=4, kext_mode="random"))
    base, rows = frontier.merge([("main", main), ("sweep", sweep)])
    assert [r["label"] for r in rows] == ["kext[k=4]", "kext[k=0]", "kext[k=4,kext_mode=random]"]
    assert rows[0]["source"] == "main" and frontier.group_of(rows[2]) == "peer"
    other = {"results": [_row("base", 48.0, 60.0)]}
    with pytest.raises(ValueError, match="differs"):
        frontier.merge([("main", main), ("other", other)])
    with pytest.raises(ValueError, match="no base row"):
        frontier.merge([("x", {"results": [_row("kext", 1.0, 1.0, k=4)]})])


def test_budget_is_the_interval_rule_and_the_frontier_is_pareto():
    rows = [_row("kext", 49.5, 6.0, -0.5, -2.4, 1.4, k=0),   # inside 5% of 50 (2.5 points)
            _row("kext", 49.0, 10.0, -1.0, -2.6, 0.6, k=1),  # point estimate fine, interval not
            _row("kext", 50.5, 20.0, 0.5, -1.0, 2.0, k=2)]
    table = frontier.frontier_rows({**BASE, "source": "r"}, [{**r, "label": frontier.canonical_label(r), "source": "r"}
                                                             for r in rows], 0.05)
    by = {r["label"]: r for r in table}
    assert [r["label"] for r in table] == ["base", "kext[k=0]", "kext[k=1]", "kext[k=2]"]
    assert by["kext[k=0]"]["within_budget"] and not by["kext[k=1]"]["within_budget"] and by["base"]["within_budget"] is None
    assert [r["label"] for r in table if r["pareto"]] == ["kext[k=0]", "kext[k=2]"]
    assert by["kext[k=0]"]["GMACs_reduction"] == pytest.approx(10.0) and by["kext[k=0]"]["group"] == "peer"
    assert frontier.best_within_budget(table)["label"] == "kext[k=0]"


def test_cli_writes_json_markdown_and_plot(tmp_path):
    report = {"results": [BASE, _row("kext", 49.5, 6.0, -0.5, -2.4, 1.4, k=0), _row("kext", 50.5, 20.0, 0.5, -1.0, 2.0, k=2)]}
    src = tmp_path / "r.json"
    src.write_text(json.dumps(report))
    out = tmp_path / "f.json"
    assert frontier.main([str(src), "--json", str(out), "--title", "t"]) == 0
    saved = json.loads(out.read_text())
    assert saved["best_within_budget"] == "kext[k=0]" and len(saved["rows"]) == 3
    assert "kext[k=0]" in out.with_suffix(".md").read_text() and out.with_suffix(".png").stat().st_size > 0
