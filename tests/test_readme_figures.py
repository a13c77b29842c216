"""Prose figures of README.md and benchmarks/README.md that issue 34 found wrong, each recomputed from the
JSON it comes from and looked up in the text at its printed precision (so the text cannot drift again)."""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def _text() -> str:
    return " ".join(((ROOT / "README.md").read_text() + (ROOT / "benchmarks" / "README.md").read_text()).split())


def test_onnxruntime_int8_worst_cosine_is_the_json_s():
    rows = [r for r in json.loads((RESULTS / "backends" / "reference.json").read_text())["results"]
            if r["backend"] == "onnxruntime-int8"]
    speedups = sorted(r["speedup_median"] for r in rows)
    worst = min(rows, key=lambda r: r["cosine_min"])
    base = next(r for r in rows if r["method"] == "base")
    means = sorted(r["cosine_mean"] for r in rows)
    expected = (f"{speedups[0]:.2f}-{speedups[-1]:.2f}x at feature cosine {means[0]:.4f}-{means[-1]:.4f} mean / "
                f"{worst['cosine_min']:.4f} worst (the {worst['speedup_median']:.2f}x row, with exits; "
                f"{base['cosine_min']:.4f} without)")
    assert expected in _text()


def test_navigable_only_reduction_and_budget_margin_are_the_json_s():
    runs = json.loads((RESULTS / "side_views.json").read_text())["agent_runs"]
    base, nav = runs["results"]["base"], runs["results"]["navigable only (kext k=0)"]
    paired = runs["paired_vs_base"]["navigable only (kext k=0)"]["SR"]
    text = _text()
    reduction = f"{base['GMACs'] / nav['GMACs']:.2f}x"
    assert reduction == "8.98x" and f"at {reduction} fewer GMACs" in text and f"({reduction})" in text
    allowed = 0.05 * base["SR"]  # the 5% relative budget, in SR points
    outside = -paired["ci_low"] - allowed
    assert f"outside it by {outside:.2f} points ({paired['ci_low']:.2f} against the -{allowed:.2f} it allows)" in text
    assert f"outside by {outside:.2f} points** at the interval's lower end ({paired['ci_low']:.2f}; {allowed:.2f}" in text


def test_side_view_citation_shares_name_what_they_are_over():
    d = json.loads((RESULTS / "side_views.json").read_text())
    marks = d["landmarks"]["10"]
    total, goal = d["citations"]["total"], d["citations"]["goal"]
    every = 100 * marks["all cited"]["only_non_navigable"]
    with_side = 100 * marks["passed, cited with a side"]["only_non_navigable"]
    without = 100 * marks["passed, cited without a side"]["only_non_navigable"]
    text = _text()
    assert (f"{every:.1f}% are visible only in side views where they are cited (all {total} citations, {goal} of "
            f"them goal objects; of the passed landmarks alone, {with_side:.1f}-{without:.1f}%)") in text
    assert (f"Of all {total} citations ({goal} of them the goal object), {every:.1f}% are visible only in side views "
            f"where they are cited; of the passed landmarks alone, {with_side:.1f}% (cited with a side) and "
            f"{without:.1f}% (without)") in text
