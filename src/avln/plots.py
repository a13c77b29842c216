"""The one SR-against-compute plot that every report draws (``avln eval``, ``avln calibrate``, the
committed figures in ``benchmarks/results``).

Why one function: a few hundred episodes move SR by about three points per standard error, so a plot
without SR's interval invites reading noise as a difference; methods that measure the same (``all`` and
``kext+lsh`` when no view exits) printed their labels on top of each other; and the question a reader asks
of such a plot, which settings are worth their compute, is answered by the Pareto frontier. Every report
gets all three the same way.

The function returns an :class:`SRComputePlot`: the matplotlib figure and axes plus a description of
what was drawn (points with their intervals, label texts and where they went, the frontier), so tests can
check what the plot shows rather than that a file exists. It uses matplotlib's object API (no pyplot), so
it is safe in headless and threaded runs.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: two-sided 95% normal quantile: the interval drawn is SR +- Z95 * standard error
Z95 = 1.959963984540054
#: points closer than this fraction of both axis spans coincide: one marker position, one merged label
MERGE_FRACTION = 0.01
X_LABEL = "GMACs per trajectory (paper convention)"
Y_LABEL = "SR (%), bars: 95% interval (paired vs base where measured)"
DPI = 130
_LABEL_FONT = 7.0
#: a label crossing another point's error bar is as bad as one moved this many points from its own
BAR_COST = 4.0
_DEFAULT_STYLE = {"color": "tab:blue", "marker": "o", "label": "SR, 95% interval"}
_FRONTIER_COLOUR = "tab:orange"


def sr_standard_error(row: Mapping) -> float | None:
    """SR's standard error in points: the row's ``SR_se`` where it has one, else the binomial
    sqrt(p(1-p)/n) from ``SR`` (percent) and ``episodes``; None when the row has neither."""
    se = row.get("SR_se")
    if se is not None:
        return float(se)
    n = row.get("episodes")
    if not n:
        return None
    p = float(row["SR"]) / 100.0
    return 100.0 * math.sqrt(max(p * (1.0 - p), 0.0) / n)


def pareto_front(rows: Sequence[Mapping], x: str = "GMACs", y: str = "SR") -> list[int]:
    """Indices of the rows no other row beats on both ``x`` (lower) and ``y`` (higher), cheapest first.

    Of rows equal on both, only the first counts, so every frontier point is strictly better in SR than
    the cheaper ones before it."""
    order = sorted(range(len(rows)), key=lambda i: (rows[i][x], -rows[i][y]))
    front, best = [], -math.inf
    for i in order:
        if rows[i][y] > best:
            front.append(i)
            best = rows[i][y]
    return front


_SWEEP_LABEL = re.compile(r"^(?P<name>[^\[\]=,]+)\[(?P<params>[^\[\]]+)\]$")


def _parse(label: str) -> tuple[str | None, dict[str, str]] | None:
    """``method[k=v,...]`` (a sweep row's label, :func:`avln.evaluation.run_label`) or a bare ``k=v,...``
    as (method or None, parameters); None for anything else."""
    m = _SWEEP_LABEL.match(label)
    name, params = (m["name"], m["params"]) if m else (None, label)
    pairs = [kv.split("=", 1) for kv in params.split(",")]
    if not all(len(kv) == 2 and kv[0] for kv in pairs):
        return None
    return name, dict(pairs)


def short_labels(labels: Sequence[str]) -> tuple[list[str], str | None]:
    """The sweep labels without what every one of them shares, so texts stay short enough to place:
    the method (returned, for the title) when all rows run one, and parameters equal in every row."""
    parsed = [_parse(l) for l in labels]
    if not labels or any(p is None or p[0] is None for p in parsed):
        return list(labels), None
    keys = list(dict.fromkeys(k for _, ps in parsed for k in ps))
    varying = [k for k in keys if len({ps.get(k) for _, ps in parsed}) > 1] or keys
    names = {n for n, _ in parsed}
    common = names.pop() if len(names) == 1 else None
    values_only = common is not None and len(varying) > 1 and all(set(varying) <= set(ps) for _, ps in parsed)
    out = []
    for name, ps in parsed:
        body = ",".join(ps[k] if values_only else f"{k}={ps[k]}" for k in varying if k in ps)
        out.append(body if common else f"{name}[{body}]")
    return out, None if common is None else (f"{common}[{','.join(varying)}]" if values_only else common)


def merged_text(texts: Sequence[str]) -> str:
    """One label for coinciding points: parameter rows of one method name the differing values once
    (``lsh_threshold=0.7|0.8,lsh_metric=ssim``, or ``0.7|0.8,ssim`` for values-only labels); other names
    are joined, sorted (``all = kext+lsh``)."""
    if len(texts) == 1:
        return texts[0]
    parsed = [_parse(t) for t in texts]
    if all(p is not None for p in parsed) and len({(n, tuple(ps)) for n, ps in parsed}) == 1:
        name, first = parsed[0]
        body = ",".join(f"{k}=" + "|".join(dict.fromkeys(ps[k] for _, ps in parsed)) for k in first)
        return body if name is None else f"{name}[{body}]"
    fields = [t.split(",") for t in texts]
    if all("=" not in t and "[" not in t for t in texts) and len({len(f) for f in fields}) == 1 and len(fields[0]) > 1:
        return ",".join("|".join(dict.fromkeys(f[i] for f in fields)) for i in range(len(fields[0])))
    return " = ".join(sorted(texts))


def sr_interval(row: Mapping) -> tuple[tuple[float, float] | None, bool]:
    """The 95% interval drawn for a row, in SR points, and whether it is paired.

    A row with a paired comparison to base (``paired_vs_base["SR"]``: the bootstrap interval of the
    difference on the same episodes) gets base SR + that interval, i.e. ``SR - diff + [ci_low, ci_high]``:
    where the method's SR lies *relative to base*, with the paired uncertainty, which is far narrower than
    two independent intervals. Any other row (base itself, a report without base) gets the binomial
    SR +- Z95 * :func:`sr_standard_error`. (None, False) when neither is known."""
    paired = (row.get("paired_vs_base") or {}).get("SR")
    if paired is not None:
        origin = float(row["SR"]) - float(paired["diff"])
        return (origin + float(paired["ci_low"]), origin + float(paired["ci_high"])), True
    se = sr_standard_error(row)
    if se is None:
        return None, False
    return (float(row["SR"]) - Z95 * se, float(row["SR"]) + Z95 * se), False


@dataclass(frozen=True)
class PlotPoint:
    """One row as drawn: ``interval`` the (low, high) of its 95% interval in SR points (None: no bar),
    ``paired`` whether that interval is the paired one (:func:`sr_interval`)."""

    label: str
    GMACs: float
    SR: float
    interval: tuple[float, float] | None
    group: str
    frontier: bool
    paired: bool = False

    @property
    def ci95(self) -> float | None:
        """Half-width of the interval (its mean distance from SR for an asymmetric paired one)."""
        return None if self.interval is None else (self.interval[1] - self.interval[0]) / 2.0


@dataclass(frozen=True)
class PlotLabel:
    """One text label: ``members`` are the (full) labels of the rows it names, several when their points
    coincide; ``text`` is what is printed (:func:`short_labels`, :func:`merged_text`);
    ``offset`` is from ``anchor`` in points, ``bbox`` its extent in display pixels (x0, y0, x1, y1)."""

    text: str
    members: tuple[str, ...]
    anchor: tuple[float, float]
    offset: tuple[float, float]
    bbox: tuple[float, float, float, float]


@dataclass
class SRComputePlot:
    """What :func:`plot_sr_vs_compute` drew, with the figure it drew it on."""

    figure: "Figure"
    axes: "Axes"
    points: list[PlotPoint]
    labels: list[PlotLabel]
    #: labels of the frontier's points, cheapest first
    frontier: list[str]
    #: the legend's extent in display pixels (x0, y0, x1, y1), None without a legend
    legend_bbox: tuple[float, float, float, float] | None

    def save(self, out_png: str | Path) -> Path:
        """Write the figure as PNG (fixed size, so the stored label extents stay true)."""
        out_png = Path(out_png)
        out_png.parent.mkdir(parents=True, exist_ok=True)
        self.figure.savefig(out_png, dpi=DPI)
        return out_png


def plot_sr_vs_compute(rows: Sequence[Mapping], title: str, out_png: str | Path | None = None, *,
                       groups: Mapping[str, Mapping] | None = None,
                       labelled: Callable[[Mapping], bool] | None = None,
                       decorate: Callable[["Axes"], None] | None = None) -> SRComputePlot:
    """SR against GMACs per trajectory for ``rows`` (dicts with ``label``, ``GMACs``, ``SR``, and
    ``SR_se`` or ``episodes`` for the interval; optional ``group``).

    ``groups`` maps a row's ``group`` to its style (``color``, ``marker``, legend ``label``); ``labelled``
    picks the rows that get a text label (default all; the frontier is computed over every row);
    ``decorate`` draws extra artists (a budget line, a highlighted point) before the limits are fixed and
    the labels placed, so the labels avoid nothing they cannot see. Saved to ``out_png`` when given.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not rows:
        raise ValueError("nothing to plot: no result rows")
    groups = dict(groups or {})
    fig = Figure(figsize=(7.0, 4.8), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    on_front = set(pareto_front(rows))
    points = []
    for i, r in enumerate(rows):
        interval, paired = sr_interval(r)
        points.append(PlotPoint(str(r["label"]), float(r["GMACs"]), float(r["SR"]), interval,
                                str(r.get("group", "")), i in on_front, paired))

    for name in dict.fromkeys(p.group for p in points):  # groups in first-seen order
        style = {**_DEFAULT_STYLE, **groups.get(name, {})}
        for front_only in (True, False):  # the frontier's intervals in full, the others' faint
            pts = [p for p in points if p.group == name and p.frontier == front_only]
            if pts:
                yerr = [[p.SR - p.interval[0] if p.interval else 0.0 for p in pts],
                        [p.interval[1] - p.SR if p.interval else 0.0 for p in pts]]
                bar = ax.errorbar([p.GMACs for p in pts], [p.SR for p in pts], yerr=yerr,
                                  fmt=style["marker"], color=style["color"], ms=5, capsize=3, lw=0,
                                  elinewidth=1.2 if front_only else 0.8, zorder=3,
                                  label=style["label"] if front_only or not any(
                                      q.group == name and q.frontier for q in points) else None)
                for part in (*bar[1], *bar[2]):  # caps and bars; the markers stay opaque
                    part.set_alpha(1.0 if front_only else 0.4)
    front = sorted((p for p in points if p.frontier), key=lambda p: p.GMACs)
    ax.step([p.GMACs for p in front], [p.SR for p in front], where="post", color=_FRONTIER_COLOUR, lw=1.6,
            alpha=0.85, zorder=2, label="Pareto frontier (more SR for fewer GMACs)")
    ax.scatter([p.GMACs for p in front], [p.SR for p in front], s=110, facecolors="none",
               edgecolors=_FRONTIER_COLOUR, linewidths=1.4, zorder=4)
    if decorate is not None:
        decorate(ax)

    ax.set_xlabel(X_LABEL)
    ax.set_ylabel(Y_LABEL)
    shown, method = short_labels([p.label for p in points])
    ax.set_title(title if method is None else f"{title}: {method}", fontsize=10)
    ax.grid(alpha=0.3)
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    ax.set_xlim(0.0, x1 + 0.06 * (x1 - min(x0, 0.0)))  # compute starts at zero; room for labels on the right
    ax.set_ylim(y0, y1 + 0.06 * (y1 - y0))
    legend = ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    renderer = fig.canvas.get_renderer()
    legend_bbox = _extent(legend.get_window_extent(renderer))

    keep = [i for i, r in enumerate(rows) if labelled is None or labelled(r)]
    labels = _place_labels(ax, renderer, points, shown, keep, legend_bbox)
    plot = SRComputePlot(fig, ax, points, labels, [p.label for p in front], legend_bbox)
    if out_png is not None:
        plot.save(out_png)
    return plot


def _extent(bbox) -> tuple[float, float, float, float]:
    return (float(bbox.x0), float(bbox.y0), float(bbox.x1), float(bbox.y1))


def _text_extent(ann, renderer) -> tuple[float, float, float, float]:
    """The text's own extent, without its leader line (which ``Annotation.get_window_extent`` adds)."""
    from matplotlib.text import Text

    ann.update_positions(renderer)
    return _extent(Text.get_window_extent(ann, renderer))


def _overlap(a: Sequence[float], b: Sequence[float]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def coinciding(points: Sequence[PlotPoint], xspan: float, yspan: float,
               fraction: float = MERGE_FRACTION) -> list[list[int]]:
    """Clusters (indices into ``points``) whose markers coincide: chained pairs closer than ``fraction``
    of both axis spans. Each cluster gets one label, so no two texts are printed over one spot."""
    parent = list(range(len(points)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, p in enumerate(points):
        for j in range(i):
            q = points[j]
            if abs(p.GMACs - q.GMACs) <= fraction * xspan and abs(p.SR - q.SR) <= fraction * yspan:
                parent[root(i)] = root(j)
    clusters: dict[int, list[int]] = {}
    for i in range(len(points)):
        clusters.setdefault(root(i), []).append(i)
    return list(clusters.values())


def _place_labels(ax: "Axes", renderer, points: Sequence[PlotPoint], shown: Sequence[str], keep: Sequence[int],
                  legend_bbox: tuple[float, float, float, float]) -> list[PlotLabel]:
    """Merge the labels of coinciding points among ``points[keep]``, then put each text at the first of
    a ring of offsets around its point where it stays inside the axes and overlaps no other label, no
    other point's marker and not the legend; texts moved off their point get a thin leader line."""
    (xa, xb), (ya, yb) = ax.get_xlim(), ax.get_ylim()
    clusters = [[keep[i] for i in c] for c in coinciding([points[i] for i in keep], xb - xa, yb - ya)]
    clusters.sort(key=lambda c: (-max(points[i].SR for i in c), min(points[i].GMACs for i in c)))
    axes_box = _extent(ax.get_window_extent(renderer))
    r_px = 5.5 * DPI / 72.0  # the frontier ring's radius (the largest marker drawn), in pixels
    to_px = ax.transData.transform
    centres = [to_px((p.GMACs, p.SR)) for p in points]
    markers = [(x - r_px, y - r_px, x + r_px, y + r_px) for x, y in centres]
    bars = [(x - 2.0, to_px((p.GMACs, p.interval[0]))[1], x + 2.0, to_px((p.GMACs, p.interval[1]))[1])
            if p.interval and p.interval[1] > p.interval[0] else None for p, (x, _) in zip(points, centres)]
    taken: list[tuple[float, float, float, float]] = [legend_bbox]
    step = _LABEL_FONT + 2.0
    near = (6.0, 4.0)  # just above right of the point: no leader line needed
    candidates = sorted(((sx * dx, sy * (near[1] + ring * step)) for ring in range(16) for dx in (6.0, 24.0, 48.0)
                         for sy in (1, -1) for sx in (1, -1)), key=lambda o: (math.hypot(*o), -o[1], -o[0]))
    out = []
    for cluster in clusters:
        members = sorted(points[i].label for i in cluster)
        text = merged_text([shown[i] for i in sorted(cluster)])
        anchor = (sum(points[i].GMACs for i in cluster) / len(cluster),
                  sum(points[i].SR for i in cluster) / len(cluster))
        hard = taken + [m for i, m in enumerate(markers) if i not in cluster]
        soft = [b for i, b in enumerate(bars) if b is not None and i not in cluster]
        ax_px, ay_px = to_px(anchor)
        probe = ax.annotate(text, anchor, fontsize=_LABEL_FONT)
        w, h = (lambda b: (b[2] - b[0], b[3] - b[1]))(_text_extent(probe, renderer))
        probe.remove()
        best = None
        for dx, dy in candidates:  # boxes from the text's size, nearest candidates first
            distance = math.hypot(dx, dy)
            if best is not None and best[0][:2] == (False, 0) and best[0][2] <= distance:
                break  # none further on can cost less
            x0 = ax_px + dx * DPI / 72.0 - (0.0 if dx > 0 else w)
            y0 = ay_px + dy * DPI / 72.0 - (0.0 if dy > 0 else h)
            box = (x0, y0, x0 + w, y0 + h)
            inside = box[0] >= axes_box[0] and box[2] <= axes_box[2] and box[1] >= axes_box[1] and box[3] <= axes_box[3]
            # crossing another point's interval is allowed but costs as much as moving BAR_COST points away
            cost = distance + BAR_COST * sum(_overlap(box, b) for b in soft)
            score = (not inside, sum(_overlap(box, o) for o in hard), cost)
            if best is None or score < best[0]:
                best = (score, (dx, dy))
        dx, dy = best[1]
        ann = ax.annotate(text, anchor, xytext=(dx, dy), textcoords="offset points", fontsize=_LABEL_FONT,
                          ha="left" if dx > 0 else "right", va="bottom" if dy > 0 else "top", zorder=5,
                          arrowprops=None if (abs(dx), abs(dy)) == near else dict(
                              arrowstyle="-", lw=0.5, color="0.4", shrinkA=0, shrinkB=4))
        box, offset = _text_extent(ann, renderer), (dx, dy)
        taken.append(box)
        out.append(PlotLabel(text, tuple(members), anchor, offset, box))
    return out
