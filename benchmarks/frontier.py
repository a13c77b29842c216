"""The SR-vs-GMACs frontier of one agent: every method, peer and calibrated setting from several saved
``avln eval`` reports, on one plot and in one table (issue 25).

    python benchmarks/frontier.py benchmarks/results/eval_paper_methods.json benchmarks/results/eval_k_sweep.json \
        ... --title "reference agent" --json benchmarks/results/frontier_reference.json

Reports are merged only when they evaluated the same episodes: every report's ``base`` row must agree (SR,
SPL, GMACs and episode count; bank replay is deterministic, so the same agent, world and split always give
the same base). Each row keeps its own report's paired interval against that base, so rows from different
reports are comparable. A setting measured in several reports (``kext`` at k = 4 in the main table and
``kext[k=4]`` in the k sweep) is kept once, from the first report that has it. Rows are labelled by method
and the parameters that method reads (``avln.evaluation.relevant_params``), so labels do not depend on which
sweep a row came from.

``within budget`` is the interval rule ``avln calibrate`` decides by: the lower end of the paired 95%
interval of (SR - base SR) is above -budget x base SR (``--budget 0.05``: a 5% relative drop).
Writes JSON, a markdown table and the plot (``avln.plots.plot_sr_vs_compute``, the shared figure).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import fields
from pathlib import Path

from avln.evaluation import MethodParams, method_mechanisms, relevant_params
from avln.plots import pareto_front, plot_sr_vs_compute

#: plot groups, by what a method is (the first matching rule wins)
GROUPS = {
    "base": {"color": "black", "marker": "s", "label": "base"},
    "peer": {"color": "tab:green", "marker": "D", "label": "peers (navigable-only, random views)"},
    "tome": {"color": "tab:purple", "marker": "P", "label": "with token merging"},
    "cache": {"color": "tab:red", "marker": "v", "label": "with the LSH cache"},
    "avln": {"color": "tab:blue", "marker": "o", "label": "k-extension / exits"},
}
BASE_KEYS = ("SR", "SPL", "GMACs", "episodes")


#: runs of ``benchmarks/side_views.py``'s agent study that are harness methods (name -> method, params)
SIDE_VIEW_RUNS = {"navigable only (kext k=0)": ("kext", {"k": 0}),
                  "navigable + random (kext random k=4)": ("kext", {"k": 4, "kext_mode": "random"}),
                  "kext k=4 (index)": ("kext", {"k": 4})}


def as_eval_report(report: dict) -> dict:
    """An ``avln eval`` report as is; ``benchmarks/side_views.py``'s report as the eval rows of its agent
    runs that are harness methods (navigable-only, random views, k = 4), each with its paired interval."""
    if "results" in report or "agent_runs" not in report:
        return report
    runs = report["agent_runs"]
    rows = [{"method": "base", "label": "base", "params": {}, **runs["results"]["base"]}]
    for name, (method, params) in SIDE_VIEW_RUNS.items():
        if name in runs["results"]:
            rows.append({"method": method, "label": name, "params": params, **runs["results"][name],
                         "paired_vs_base": runs["paired_vs_base"].get(name)})
    return {"results": rows}


def canonical_label(row: dict) -> str:
    """``method[param=value,...]`` over the parameters the method reads (all of them, swept or not)."""
    known = {f.name for f in fields(MethodParams)}
    params = {k: v for k, v in row.get("params", {}).items() if k in known}
    p = MethodParams(**params)
    rel = [f for f in relevant_params(row["method"]) if getattr(p, f) is not None
           and not (f == "fidelity" and p.fidelity == MethodParams().fidelity)]  # named only when not avln's
    if "kext" in row["method"].split("+") and p.kext_mode != MethodParams().kext_mode and "kext_mode" not in rel:
        rel.append("kext_mode")  # random views are another method than k-extension's neighbours
    if not rel:
        return row["method"]
    return row["method"] + "[" + ",".join(f"{f}={getattr(p, f)}" for f in rel) + "]"


def group_of(row: dict) -> str:
    name = row["method"]
    if name == "base":
        return "base"
    parts = set(name.split("+"))
    params = row.get("params", {})
    if "tome" in parts:  # merging on top of any view selection
        return "tome"
    if parts & {"nav-only", "random-k"} or (name == "kext" and (params.get("k") == 0
                                                                 or params.get("kext_mode") == "random")):
        return "peer"  # kext at k = 0 is navigable-only encoding, whatever it was called
    try:
        if "lsh" in method_mechanisms(name):
            return "cache"
    except Exception:  # a method this version cannot parse is still plotted
        pass
    return "avln"


def merge(reports: list[tuple[str, dict]]) -> tuple[dict, list[dict]]:
    """(base row, other rows with their source) of reports that share one base; raises ValueError otherwise."""
    base, rows, seen = None, [], set()
    for path, report in reports:
        results = report.get("results") or []
        b = next((r for r in results if r["method"] == "base"), None)
        if b is None:
            raise ValueError(f"{path}: no base row, so its rows have no paired interval to base")
        if base is None:
            base = {**b, "source": path}
        elif any(not math.isclose(float(b[k]), float(base[k]), rel_tol=1e-9) for k in BASE_KEYS):
            raise ValueError(f"{path}: its base ({', '.join(f'{k} {b[k]}' for k in BASE_KEYS)}) differs from "
                             f"{base['source']}'s: not the same agent / episodes")
        for r in results:
            if r["method"] == "base":
                continue
            label = canonical_label(r)
            if label in seen:
                continue
            seen.add(label)
            rows.append({**r, "label": label, "source": path})
    assert base is not None
    return base, rows


def frontier_rows(base: dict, rows: list[dict], budget: float) -> list[dict]:
    """One dict per setting (base first), cheapest first, with reduction, relative drop, the paired
    interval, the budget verdict and whether it is on the Pareto frontier."""
    allowed = budget * float(base["SR"])
    out = [{**base, "label": "base", "group": "base"}] + [{**r, "group": group_of(r)} for r in rows]
    on_front = set(pareto_front(out))
    table = []
    for i, r in enumerate(out):
        paired = (r.get("paired_vs_base") or {}).get("SR")
        table.append({
            "label": r["label"], "group": r["group"], "source": r["source"], "method": r["method"],
            "params": r.get("params"), "SR": r["SR"], "SPL": r["SPL"], "GMACs": r["GMACs"],
            "episodes": r.get("episodes"), "SR_se": r.get("SR_se"),
            "GMACs_reduction": float(base["GMACs"]) / float(r["GMACs"]) if r["GMACs"] else math.inf,
            "SR_drop_relative": (float(base["SR"]) - float(r["SR"])) / float(base["SR"]) if base["SR"] else None,
            "paired_vs_base": r.get("paired_vs_base"),
            "within_budget": None if paired is None else bool(paired["ci_low"] >= -allowed - 1e-9),
            "pareto": i in on_front,
        })
    return [table[0]] + sorted(table[1:], key=lambda r: r["GMACs"])


def markdown(rows: list[dict], budget: float) -> str:
    lines = [f"| setting | SR | SPL | GMACs/traj. | MACs reduction | rel. SR drop | SR - base, paired [95% CI] | "
             f"inside {budget:.0%} | Pareto |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = (r.get("paired_vs_base") or {}).get("SR")
        cell = "-" if p is None else f"{p['diff']:+.1f} [{p['ci_low']:+.1f}, {p['ci_high']:+.1f}]"
        inside = "-" if r["within_budget"] is None else ("yes" if r["within_budget"] else "no")
        drop = "-" if r["SR_drop_relative"] is None or r["label"] == "base" else f"{100 * r['SR_drop_relative']:+.1f}%"
        lines.append(f"| {r['label']} | {r['SR']:.1f} | {r['SPL']:.1f} | {r['GMACs']:.1f} | {r['GMACs_reduction']:.2f}x | "
                     f"{drop} | {cell} | {inside} | {'*' if r['pareto'] else ''} |")
    return "\n".join(lines)


def best_within_budget(rows: list[dict]) -> dict | None:
    ok = [r for r in rows if r["within_budget"]]
    return max(ok, key=lambda r: r["GMACs_reduction"]) if ok else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", type=Path, help="avln eval JSON reports of one agent, world and split")
    ap.add_argument("--title", default="SR vs GMACs")
    ap.add_argument("--budget", type=float, default=0.05, help="relative SR drop allowed (interval rule)")
    ap.add_argument("--json", dest="out", type=Path, required=True, help="output JSON (+ .md, .png beside it)")
    args = ap.parse_args(argv)
    loaded = []
    for p in args.reports:
        try:
            loaded.append((str(p), as_eval_report(json.loads(p.read_text()))))
        except (OSError, json.JSONDecodeError) as exc:
            ap.error(f"{p}: {exc}")
    try:
        base, rows = merge(loaded)
    except ValueError as exc:
        ap.error(str(exc))
    table = frontier_rows(base, rows, args.budget)
    best = best_within_budget(table)
    report = {"title": args.title, "budget": args.budget, "reports": [str(p) for p in args.reports],
              "rows": table, "best_within_budget": None if best is None else best["label"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str))
    md = markdown(table, args.budget)
    args.out.with_suffix(".md").write_text(md + "\n")
    floor = float(base["SR"]) * (1.0 - args.budget)

    def budget_line(ax) -> None:  # a bar whose lower end stays above it is inside the budget
        ax.axhline(floor, color="grey", ls="--", lw=1.0, zorder=1,
                   label=f"base SR - {args.budget:.0%} (interval rule: bar above the line)")

    plot_sr_vs_compute(table, args.title, args.out.with_suffix(".png"), groups=GROUPS, decorate=budget_line,
                       labelled=lambda r: r["pareto"] or r["group"] in ("base", "peer"))
    print(md)
    print(f"best inside the {args.budget:.0%} budget: "
          + ("none" if best is None else f"{best['label']} at {best['GMACs_reduction']:.2f}x"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
