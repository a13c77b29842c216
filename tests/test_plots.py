"""The one SR-vs-compute plot every report draws: what it shows (points, intervals, merged and separated
labels, the Pareto frontier), checked on the figure's own artists, not on a file's size."""

import itertools
import math

import numpy as np
import pytest

from avln.plots import (
    X_LABEL, Y_LABEL, Z95, merged_text, pareto_front, plot_sr_vs_compute, short_labels, sr_standard_error,
)

#: the embedded world's paper-methods rows (eval_paper_methods.json): all/kext+lsh and
#: kext/kext+thresholds measure the same SR at GMACs that differ in the fourth digit
PAPER = [("base", 73.0027, 47.2222), ("mue", 66.1774, 41.2698), ("kext", 34.5071, 41.2698),
         ("kext+lsh", 12.5258, 45.2381), ("kext+thresholds", 34.5369, 41.2698), ("all", 12.5287, 45.2381)]


def _rows(spec, episodes=252):
    return [{"label": l, "GMACs": g, "SR": s, "episodes": episodes} for l, g, s in spec]


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _drawn(plot):
    """(x, y, y_low, y_high) of every errorbar the axes hold, read back from the artists themselves."""
    out = []
    for c in plot.axes.containers:
        line, _, (bars,) = c.lines[0], c.lines[1], c.lines[2]
        for (x, y), seg in zip(line.get_xydata(), bars.get_segments()):
            out.append((float(x), float(y), float(seg[0][1]), float(seg[1][1])))
    return sorted(out)


def test_standard_error_prefers_the_rows_own_then_binomial():
    assert sr_standard_error({"SR": 40.0, "episodes": 100, "SR_se": 1.5}) == 1.5
    assert sr_standard_error({"SR": 40.0, "episodes": 100}) == pytest.approx(100 * math.sqrt(0.4 * 0.6 / 100))
    assert sr_standard_error({"SR": 0.0, "episodes": 10}) == 0.0
    assert sr_standard_error({"SR": 40.0}) is None


def test_rows_with_a_paired_comparison_get_base_plus_the_paired_interval(tmp_path):
    """A method's bar is base SR + the paired interval of its difference (asymmetric, narrower than its
    binomial one); base, with no pairing, keeps its binomial bar. Read back from the drawn artists."""
    from avln.plots import sr_interval

    rows = _rows([("base", 73.0, 47.2), ("kext", 34.5, 41.3), ("all", 12.5, 45.2)], episodes=1092)
    rows[1]["paired_vs_base"] = {"SR": {"diff": -5.9, "ci_low": -8.0, "ci_high": -4.1}}
    rows[2]["paired_vs_base"] = {"SR": {"diff": -2.0, "ci_low": -3.0, "ci_high": 0.5}}
    plot = plot_sr_vs_compute(rows, "paired", tmp_path / "p.png")
    by = {p.label: p for p in plot.points}
    assert not by["base"].paired and by["kext"].paired and by["all"].paired
    assert by["kext"].interval == pytest.approx((47.2 - 8.0, 47.2 - 4.1))
    assert by["all"].interval == pytest.approx((47.2 - 3.0, 47.2 + 0.5))
    se = 100 * math.sqrt(0.472 * 0.528 / 1092)
    assert by["base"].interval == pytest.approx((47.2 - Z95 * se, 47.2 + Z95 * se))
    assert sr_interval(rows[0]) == (by["base"].interval, False)
    assert _drawn(plot) == pytest.approx(sorted((p.GMACs, p.SR, *p.interval) for p in plot.points))
    assert by["all"].ci95 == pytest.approx(1.75)


def test_pareto_front_is_exactly_the_non_dominated_rows():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rows = [{"GMACs": float(g), "SR": float(s)} for g, s in rng.integers(0, 6, size=(8, 2))]
        front = pareto_front(rows)
        key = lambda i: (rows[i]["GMACs"], rows[i]["SR"])
        dominated = {i for i, j in itertools.permutations(range(len(rows)), 2)
                     if rows[j]["GMACs"] <= rows[i]["GMACs"] and rows[j]["SR"] >= rows[i]["SR"] and key(i) != key(j)}
        # one representative (the first) of each non-dominated (GMACs, SR) pair, cheapest first
        expect = sorted({key(i): i for i in reversed(range(len(rows))) if i not in dominated}.values(), key=key)
        assert front == expect


def test_paper_methods_plot_shows_points_intervals_merged_labels_and_frontier(tmp_path):
    rows = _rows(PAPER)
    rows[1]["SR_se"] = 2.0  # a row that brings its own standard error is drawn with it
    plot = plot_sr_vs_compute(rows, "SR vs compute: test", tmp_path / "p.png")

    assert [(p.label, p.GMACs, p.SR) for p in plot.points] == [(l, g, s) for l, g, s in PAPER]
    for p, r in zip(plot.points, rows):
        se = 2.0 if p.label == "mue" else 100 * math.sqrt(r["SR"] / 100 * (1 - r["SR"] / 100) / 252)
        assert p.ci95 == pytest.approx(Z95 * se)
    # the figure draws those: one errorbar per row at (GMACs, SR), spanning SR +- ci95
    assert _drawn(plot) == pytest.approx(sorted((p.GMACs, p.SR, p.SR - p.ci95, p.SR + p.ci95) for p in plot.points))

    # coinciding methods share one label; the others keep their own
    assert sorted(l.text for l in plot.labels) == ["all = kext+lsh", "base", "kext = kext+thresholds", "mue"]
    assert {l.text: l.members for l in plot.labels}["all = kext+lsh"] == ("all", "kext+lsh")
    boxes = [l.bbox for l in plot.labels]
    assert not any(_overlap(a, b) for a, b in itertools.combinations(boxes, 2))
    assert not any(_overlap(b, plot.legend_bbox) for b in boxes)
    ax_box = plot.axes.get_window_extent(plot.figure.canvas.get_renderer())
    assert all(ax_box.x0 <= b[0] and b[2] <= ax_box.x1 and ax_box.y0 <= b[1] and b[3] <= ax_box.y1 for b in boxes)

    # frontier: the cheaper of the coinciding pair, then base; drawn as a post-step line through them
    assert plot.frontier == ["kext+lsh", "base"]
    assert [p.label for p in plot.points if p.frontier] == ["base", "kext+lsh"]
    handles, names = plot.axes.get_legend_handles_labels()
    (step,) = [h for h, n in zip(handles, names) if n.startswith("Pareto frontier")]
    assert step.get_drawstyle() == "steps-post"
    assert step.get_xydata().tolist() == [[12.5258, 45.2381], [73.0027, 47.2222]]

    assert plot.axes.get_xlabel() == X_LABEL and plot.axes.get_ylabel() == Y_LABEL
    assert plot.axes.get_title() == "SR vs compute: test" and plot.axes.get_xlim()[0] == 0.0

    from matplotlib.image import imread

    assert imread(tmp_path / "p.png").shape[:2] == (round(4.8 * 130), round(7.0 * 130))


def test_close_but_distinct_points_get_separate_labels_that_do_not_overlap():
    """Six settings one episode apart at about the same compute: none coincide, all six labels are placed
    without touching each other or any marker."""
    spec = [(f"k={k}", 10.0 + 0.05 * k, 40.0 + 100 / 252 * k) for k in range(6)] + [("base", 70.0, 47.0)]
    plot = plot_sr_vs_compute(_rows(spec), "t")
    assert sorted(l.text for l in plot.labels) == sorted(l for l, _, _ in spec)
    assert all(len(l.members) == 1 for l in plot.labels)
    boxes = [l.bbox for l in plot.labels]
    assert not any(_overlap(a, b) for a, b in itertools.combinations(boxes, 2))
    to_px = plot.axes.transData.transform
    r = 5.5 * 130 / 72
    for label, (x, y) in itertools.product(plot.labels, (to_px((p.GMACs, p.SR)) for p in plot.points)):
        assert not _overlap(label.bbox, (x - r, y - r, x + r, y + r))
    assert plot.frontier == [l for l, _, _ in spec]  # each costs more and gains an episode


def test_groups_labelled_rows_and_decorations():
    rows = _rows([("a", 5.0, 40.0), ("b", 20.0, 50.0), ("c", 30.0, 45.0)])
    rows[2]["group"] = "over"
    plot = plot_sr_vs_compute(rows, "t", groups={"over": {"color": "0.6", "label": "over budget"}},
                              labelled=lambda r: r["label"] != "c",
                              decorate=lambda ax: ax.axhline(42.0, label="budget"))
    assert [l.text for l in plot.labels] == ["b", "a"]  # c is drawn, not named; highest SR placed first
    assert [p.group for p in plot.points] == ["", "", "over"] and plot.frontier == ["a", "b"]
    names = plot.axes.get_legend_handles_labels()[1]
    assert {"over budget", "budget", "SR, 95% interval"} <= set(names)
    with pytest.raises(ValueError):
        plot_sr_vs_compute([], "t")


def test_sweep_labels_drop_what_they_share():
    labels = ["kext+lsh[lsh_threshold=0.7,lsh_metric=cosine]", "kext+lsh[lsh_threshold=0.8,lsh_metric=ssim]"]
    assert short_labels(labels) == (["0.7,cosine", "0.8,ssim"], "kext+lsh[lsh_threshold,lsh_metric]")
    assert short_labels(["kext[k=1]", "kext[k=2]"]) == (["k=1", "k=2"], "kext")
    assert short_labels(["base", "kext[k=1]"]) == (["base", "kext[k=1]"], None)
    assert merged_text(["kext+lsh", "all"]) == "all = kext+lsh"
    assert merged_text(["0.7,ssim", "0.8,ssim"]) == "0.7|0.8,ssim"
    assert merged_text(["k=1,A=0,lsh=0.8", "k=1,A=0,lsh=0.9"]) == "k=1,A=0,lsh=0.8|0.9"


def test_committed_reports_replot_with_merged_labels_and_frontier(tmp_path):
    """benchmarks/replot.py on the committed JSON: the paper-methods figure names the coinciding pairs once
    and puts kext+lsh and base on the frontier; the calibration report is replotted too, a bench one not."""
    import importlib.util
    import json
    import shutil
    from pathlib import Path

    from avln.evaluation import plot_sr_vs_gmacs

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    report = json.loads((results / "eval_paper_methods.json").read_text())
    plot = plot_sr_vs_gmacs(report, tmp_path / "p.png")
    # session 10: both cache designs; all and kext+lsh coincide per design (no view exits at the paper's A)
    assert sorted(l.text for l in plot.labels) == [
        "all[lsh_cache=honest] = kext+lsh[lsh_cache=honest]", "all[lsh_cache=paper] = kext+lsh[lsh_cache=paper]",
        "base", "kext = kext+thresholds", "mue"]
    assert plot.frontier == ["kext+lsh[lsh_cache=paper]", "all[lsh_cache=paper]", "kext+lsh[lsh_cache=honest]", "base"]
    base = plot.points[0]
    sr = report["results"][0]["SR"] / 100
    assert base.label == "base" and report["results"][0]["episodes"] == 1092
    assert base.ci95 == pytest.approx(Z95 * 100 * math.sqrt(sr * (1 - sr) / 1092), rel=1e-3)
    assert all(p.paired for p in plot.points[1:])  # every method's bar is its paired interval

    spec = importlib.util.spec_from_file_location("replot", results.parent / "replot.py")
    replot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(replot)
    for name, drawn in (("calibrate.json", True), ("eval_k_sweep.json", True), ("bench_vit_tiny_k4.json", False)):
        shutil.copy(results / name, tmp_path / name)
        out = replot.replot(tmp_path / name)
        assert (out == (tmp_path / name).with_suffix(".png")) if drawn else out is None
        assert out is None or out.is_file()
