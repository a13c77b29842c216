"""One mechanism setting for several agents, picked on held-out houses (issue 20: "the same mechanism
settings for both agents, no per-agent tuning unless avln calibrate picks it on held-out houses").

    OMP_NUM_THREADS=1 python benchmarks/joint_calibration.py --world worlds/calib --split train \
        --agents reference,duet --relative --max-sr-drop 0.05 --json benchmarks/results/calibrate_joint.json

The search is ``avln calibrate``'s coordinate descent (``avln.calibrate.coordinate_descent``, same axes,
same start, same interval rule) over a joint measurement: a setting is within budget only if it is within
every agent's budget (each against its own base on the same held-out episodes), and its cost is the largest
of the agents' GMACs relative to their own base, so "cheapest" means the best worst-case reduction. The
chosen setting is then checked on val_unseen with ``avln eval`` for each agent (the report prints the
commands). Writes JSON + markdown.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from avln.calibrate import (A_VALUES, K_VALUES, LSH_VALUES, Budget, Runs, Setting, coordinate_descent,
                            paired_with_base)
from avln.cli_common import floats, ints, strs
from avln.evaluation import EvalConfig, Evaluator, MethodParams


class JointRuns(Runs):
    """Runs whose summary is per agent: within budget when every agent is, cost = worst relative GMACs."""

    def __init__(self, measure, budgets: dict[str, Budget]):
        super().__init__(measure, next(iter(budgets.values())), "interval")
        self.budgets = budgets

    def within(self, summary: dict) -> bool:
        return all(self.budgets[a].interval_within(s["paired_vs_base"]["SR"]["ci_low"])
                   for a, s in summary["agents"].items())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="worlds/calib")
    ap.add_argument("--split", default="train")
    ap.add_argument("--agents", type=strs, default=("reference", "duet"))
    ap.add_argument("--max-sr-drop", type=float, default=0.05)
    ap.add_argument("--relative", action="store_true")
    ap.add_argument("--k-values", type=ints, default=K_VALUES)
    ap.add_argument("--a-values", type=floats, default=A_VALUES)
    ap.add_argument("--lsh-values", type=lambda t: tuple(None if v.strip() in ("off", "none") else float(v)
                                                         for v in t.split(",") if v.strip()), default=LSH_VALUES)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", dest="out", type=Path, required=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    params = MethodParams()
    evaluators, bases, base_logs, budgets = {}, {}, {}, {}
    for agent in args.agents:
        ev = Evaluator(EvalConfig(args.world, split=args.split, methods=("base",), params=params, limit=args.limit,
                                  use_bank=True, agent=agent), progress=False)
        evaluators[agent] = ev
        bases[agent], base_logs[agent] = ev.evaluate("base", params, online=False)
        budgets[agent] = Budget(bases[agent]["SR"], args.max_sr_drop, args.relative)
        print(f"{agent}: base SR {bases[agent]['SR']:.1f} on {len(ev.items)} episodes, budget "
              f"{budgets[agent].points:.2f} points", file=sys.stderr, flush=True)

    def measure(s: Setting) -> dict:
        per = {}
        for agent, ev in evaluators.items():
            summary, logs = ev.evaluate(s.method, s.params(params), online=False)
            per[agent] = {**summary, "paired_vs_base": paired_with_base(base_logs[agent], logs, 0),
                          "GMACs_reduction": bases[agent]["GMACs"] / summary["GMACs"]}
        worst = max(per[a]["GMACs"] / bases[a]["GMACs"] for a in per)
        cells = ", ".join(f"{a} {p['SR']:.1f} ({p['paired_vs_base']['SR']['ci_low']:+.1f}) {p['GMACs_reduction']:.2f}x"
                          for a, p in per.items())
        print(f"  {s.label}: {cells}", file=sys.stderr, flush=True)
        return {"SR": min(p["SR"] for p in per.values()), "GMACs": worst, "agents": per}

    runs = JointRuns(measure, budgets)
    endpoint = coordinate_descent(runs, args.k_values, args.a_values, args.lsh_values)
    chosen = runs.cheapest(list(runs.records))
    records = []
    for r in runs.records.values():
        s = r["setting"]
        records.append({"label": s.label, "method": s.method, "k": s.k, "aggressiveness": s.aggressiveness,
                        "lsh_threshold": s.lsh_threshold, "step": r["step"], "within_budget": r["within_budget"],
                        "worst_relative_GMACs": r["GMACs"], "chosen": s == chosen,
                        "agents": {a: {"SR": p["SR"], "SPL": p["SPL"], "GMACs": p["GMACs"],
                                       "GMACs_reduction": p["GMACs_reduction"], "paired_SR": p["paired_vs_base"]["SR"]}
                                   for a, p in r["summary"]["agents"].items()}})
    report = {
        "command": "python benchmarks/joint_calibration.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "world": args.world, "split": args.split, "agents": list(args.agents),
        "episodes": {a: len(ev.items) for a, ev in evaluators.items()},
        "base": {a: {"SR": b["SR"], "SPL": b["SPL"], "GMACs": b["GMACs"]} for a, b in bases.items()},
        "budget": {"max_sr_drop": args.max_sr_drop, "relative": args.relative,
                   "points": {a: b.points for a, b in budgets.items()},
                   "rule": "every agent: lower bound of the paired 95% interval of (SR - its base SR) >= -budget"},
        "descent_endpoint": None if endpoint is None else endpoint.label,
        "records": records,
        "chosen": None if chosen is None else chosen.label,
        "check_commands": None if chosen is None else [
            "avln eval --world worlds/default --threads 1 " + " ".join(chosen.eval_flags())
            + ("" if a == "reference" else f" --agent {a}") for a in args.agents],
        "seconds": time.perf_counter() - t0,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str))
    args.out.with_suffix(".md").write_text(markdown(report) + "\n")
    print(markdown(report))
    return 0


def markdown(report: dict) -> str:
    agents = report["agents"]
    head = " | ".join(f"{a} SR / paired [95% CI] / reduction" for a in agents)
    lines = [f"Joint calibration on {report['world']} {report['split']} ({', '.join(f'{a}: {n} episodes' for a, n in report['episodes'].items())}); "
             f"bases: " + ", ".join(f"{a} {b['SR']:.1f}" for a, b in report["base"].items())
             + f"; budget {report['budget']['max_sr_drop']:g}" + (" relative" if report["budget"]["relative"] else ""),
             "", f"**chosen: {report['chosen'] or 'nothing within every budget'}**", "",
             f"| setting | {head} | within every budget |", "|---|" + "---|" * len(agents) + "---|"]
    for r in sorted(report["records"], key=lambda r: r["worst_relative_GMACs"]):
        cells = []
        for a in agents:
            p = r["agents"][a]
            ci = p["paired_SR"]
            cells.append(f"{p['SR']:.1f} / {ci['diff']:+.1f} [{ci['ci_low']:+.1f}, {ci['ci_high']:+.1f}] / "
                         f"{p['GMACs_reduction']:.2f}x")
        name = f"**{r['label']}**" if r["chosen"] else r["label"]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'yes' if r['within_budget'] else 'no'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
