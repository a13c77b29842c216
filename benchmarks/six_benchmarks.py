"""The paper's six-benchmark table from whichever task reports exist: R2R, R2R-Back, R2R-Last, REVERIE, CVDN,
SOON, each agent, base vs kext vs all, with the average MACs reduction and relative SR drop beside the
paper's (HAMT/DUET over six benchmarks: 2.3x fewer GMACs at an 11.7% relative SR drop).

    python benchmarks/six_benchmarks.py [--out benchmarks/results/tasks/six_benchmarks]
    python benchmarks/six_benchmarks.py --run [--rerun] [--print-commands] [--world worlds/default]

``--run`` first runs the (task, agent) evaluations whose reports are missing (``--rerun``: all of them), in
one ``benchmarks/sweeps.py`` process sharing one feature bank, each with the agent trained for the task
(:data:`TASK_CHECKPOINTS`): ``avln eval --task T [--agent duet] [--checkpoint C] --methods base,kext,all
--lsh-cache honest,paper`` and the calibrated setting ``--methods base,kext --k 0``; REVERIE / SOON use
the grounding head beside the checkpoint (``python benchmarks/tasks_grounding.py --checkpoint ...``
trains a missing one). ``--print-commands`` only lists them.

Each (task, agent) report is an ``avln eval --json`` file: ``benchmarks/results/tasks/<task>_<agent>.json``
first (the task-trained agents: the R2R-Back / CVDN fine-tunes, the REVERIE / SOON grounding heads), else
the R2R-trained agent's main tables (``eval_paper_methods.json``, ``eval_r2r_last.json``, the DUET-like
agent's under ``duet/``; R2R and R2R-Last are the tasks that agent was trained for). A missing report is a
missing row, said so in the markdown, never a guessed one. Reductions are each method's GMACs per
trajectory against its own base; the relative SR drop is (base SR - SR) / base SR; the paired interval is
the report's own (``paired_vs_base``, same episodes). The averages are plain means over the tasks present,
as the paper averages its six benchmarks.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

RESULTS = Path("benchmarks/results")
TASKS = ("r2r", "r2r_back", "r2r_last", "reverie", "cvdn", "soon")
NAMES = {"r2r": "R2R", "r2r_back": "R2R-Back", "r2r_last": "R2R-Last", "reverie": "REVERIE", "cvdn": "CVDN",
         "soon": "SOON"}
AGENTS = ("reference", "duet")
AGENT_NAMES = {"reference": "reference (HAMT-like)", "duet": "DUET-like"}
#: the task's own metric beside SR, as the benchmark reports it
TASK_METRIC = {"reverie": "RGS", "soon": "RGSPL", "cvdn": "GP"}
#: the R2R-trained agents' reports of the tasks they were trained for, where no tasks/ report exists
FALLBACK = {("r2r", "reference"): "eval_paper_methods.json", ("r2r_last", "reference"): "eval_r2r_last.json",
            ("r2r", "duet"): "duet/eval_paper_methods.json", ("r2r_last", "duet"): "duet/eval_r2r_last.json"}
PAPER = {"reduction": 2.3, "relative_sr_drop": 0.117}
#: this project's budget: a setting is within it when its mean relative SR drop over the tasks is at most 5%
#: (``within_budget``); ``beats_paper_on_both`` is the other question, a comparison with the paper's 2.3x / 11.7%
SR_BUDGET = 0.05
#: the checkpoint trained for each (task, agent) (names in avln/checkpoints; None: the agent's packaged R2R one)
TASK_CHECKPOINTS = {
    ("r2r", "reference"): None, ("r2r_last", "reference"): None, ("r2r_back", "reference"): "reference_r2r_back",
    ("cvdn", "reference"): "reference_cvdn", ("reverie", "reference"): "reference_reverie_soon",
    ("soon", "reference"): "reference_reverie_soon",
    ("r2r", "duet"): None, ("r2r_last", "duet"): None, ("r2r_back", "duet"): "duet_tasks", ("cvdn", "duet"): "duet_tasks",
    ("reverie", "duet"): "duet_tasks", ("soon", "duet"): "duet_tasks"}
MAIN_METHODS = "--methods base,kext,all --lsh-cache honest,paper"
CALIBRATED_METHODS = "--methods base,kext --k 0"  # the joint held-out calibration's choice (see CALIBRATED)
#: methods compared with base: k-extension, all three mechanisms with the honest cache (the default), and
#: with the paper's raw-RGB cache where the report has it (``--lsh-cache honest,paper``)
METHODS = ("kext", "all", "all_paper_cache", "calibrated")
#: the calibrated setting: the one ``benchmarks/joint_calibration.py`` picked for both agents on held-out houses
#: (k = 0: navigable views only, no rank thresholds, no cache; ``results/calibrate_joint_heldout.json``),
#: applied unchanged to every task, each in its own report ``tasks/<task>_<agent>_calibrated.json``
#: (base + that setting, so its interval is paired on the same episodes)
CALIBRATED = "calibrate_joint_heldout.json"


def report_path(task: str, agent: str, results: Path = RESULTS) -> Path | None:
    """Where the (task, agent) report is, or None."""
    first = results / "tasks" / f"{task}_{agent}.json"
    if first.is_file():
        return first
    fb = FALLBACK.get((task, agent))
    return results / fb if fb and (results / fb).is_file() else None


def calibrated_path(task: str, agent: str, results: Path = RESULTS) -> Path | None:
    """Where the (task, agent) calibrated report is, or None."""
    path = results / "tasks" / f"{task}_{agent}_calibrated.json"
    return path if path.is_file() else None


def calibrated_row(data: dict) -> dict | None:
    """The calibrated method's row of a calibrated report (its one non-base row), relabelled with its
    parameters, or None."""
    rows = [r for r in data["results"] if r["label"] != "base"]
    if len(rows) != 1:
        return None
    from avln.evaluation import relevant_params

    p = data.get("config", {}).get("params", {})
    keys = [k for k in relevant_params(rows[0]["label"].split("[")[0]) if p.get(k) is not None
            and not (k == "fidelity" and p[k] == "avln")]  # fidelity named only when it is not avln's
    return {**rows[0], "label": rows[0]["label"].split("[")[0] + "[" + ",".join(f"{k}={p[k]}" for k in keys) + "]"}


def pick(rows: list[dict], method: str) -> dict | None:
    """The row of ``method``: its own label, else the honest-cache run of a cache sweep (``all[lsh_cache=honest]``);
    ``all_paper_cache`` is ``all[lsh_cache=paper]``."""
    if method == "all_paper_cache":
        return next((r for r in rows if r["label"] == "all[lsh_cache=paper]"), None)
    for r in rows:
        if r["label"] == method:
            return r
    return next((r for r in rows if r["label"] == f"{method}[lsh_cache=honest]"), None)


def task_rows(task: str, agent: str, data: dict, source: str, calibrated: tuple[dict, str] | None = None) -> list[dict]:
    """base / kext / all of one report (and the calibrated row of ``calibrated``, (report, path)), each with
    its reduction, relative SR drop and paired SR interval against its own report's base."""
    base = pick(data["results"], "base")
    if base is None:
        raise SystemExit(f"{source}: no base row")
    metric = TASK_METRIC.get(task)
    out = []
    for method in ("base",) + METHODS:
        ref, src, rep = base, source, data  # the row's own report: its base, path and config
        if method == "calibrated":
            if calibrated is None:
                continue
            rep, src = calibrated
            r, ref = calibrated_row(rep), pick(rep["results"], "base")
            if r is None or ref is None:
                raise SystemExit(f"{src}: a calibrated report holds base and one calibrated method")
        else:
            r = pick(data["results"], method)
        if r is None:
            continue
        paired = (r.get("paired_vs_base") or {}).get("SR")
        drop = (ref["SR"] - r["SR"]) / ref["SR"] if ref["SR"] else math.nan
        row = {"task": task, "agent": agent, "method": method, "label": r["label"], "episodes": r["episodes"],
               "SR": r["SR"], "OSR": r.get("OSR"), "SPL": r["SPL"], "GMACs": r["GMACs"],
               "GMACs_vit_b16_equiv": r.get("GMACs_vit_b16_equiv"), "reduction": ref["GMACs"] / r["GMACs"],
               "relative_sr_drop": drop, "paired_SR": paired, "source": src,
               "dataset": rep.get("config", {}).get("dataset"), "checkpoint": rep.get("config", {}).get("checkpoint")}
        if metric and metric in r:
            row[metric] = r[metric]
            row[f"paired_{metric}"] = (r.get("paired_vs_base") or {}).get(metric)
        out.append(row)
    return out


def collect(results: Path = RESULTS) -> dict:
    rows, missing = [], []
    for agent in AGENTS:
        for task in TASKS:
            path = report_path(task, agent, results)
            if path is None:
                missing.append(f"{task}_{agent}")
                continue
            cpath = calibrated_path(task, agent, results)
            cal = (json.loads(cpath.read_text()), str(cpath)) if cpath else None
            rows += task_rows(task, agent, json.loads(path.read_text()), str(path), cal)
    averages = {}
    for agent in AGENTS:
        for method in METHODS:
            sel = [r for r in rows if r["agent"] == agent and r["method"] == method]
            if sel:
                drops = [r["relative_sr_drop"] for r in sel if math.isfinite(r["relative_sr_drop"])]
                averages[f"{agent}/{method}"] = {
                    "tasks": [r["task"] for r in sel], "reduction": sum(r["reduction"] for r in sel) / len(sel),
                    "relative_sr_drop": sum(drops) / len(drops) if drops else math.nan,
                    "beats_paper_on_both": None, "within_budget": None}
                a = averages[f"{agent}/{method}"]
                a["beats_paper_on_both"] = bool(a["reduction"] > PAPER["reduction"]
                                                and a["relative_sr_drop"] < PAPER["relative_sr_drop"])
                a["within_budget"] = bool(a["relative_sr_drop"] <= SR_BUDGET)  # nan (no finite drop): False
    cal = results / CALIBRATED
    setting = json.loads(cal.read_text()).get("chosen") if cal.is_file() else None
    return {"paper": PAPER, "rows": rows, "averages": averages, "missing": missing,
            "calibrated_setting": {"chosen": setting, "source": str(cal) if setting else None}}


def planned_runs(world: str, results: Path = RESULTS, tasks=TASKS, agents=AGENTS, rerun: bool = False) -> list[str]:
    """``avln eval`` argument strings of the table's missing reports (all of them with ``rerun``)."""
    runs = []
    for agent in agents:
        for task in tasks:
            ckpt = TASK_CHECKPOINTS[(task, agent)]
            common = (f"--world {world} --task {task}" + ("" if agent == "reference" else f" --agent {agent}")
                      + ("" if ckpt is None else f" --checkpoint {ckpt}"))
            if rerun or report_path(task, agent, results) is None:
                runs.append(f"{common} {MAIN_METHODS} --json {results / 'tasks' / f'{task}_{agent}.json'}")
            if rerun or calibrated_path(task, agent, results) is None:
                runs.append(f"{common} {CALIBRATED_METHODS} --json {results / 'tasks' / f'{task}_{agent}_calibrated.json'}")
    return runs


def run_missing(runs: list[str], threads: int = 1, bank: Path | None = None) -> int:
    """The runs in one ``benchmarks/sweeps.py`` process (one bank for every run with the same ViT)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("sweeps", Path(__file__).with_name("sweeps.py"))
    sweeps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweeps)
    return sweeps.main(["--threads", str(threads)] + (["--bank", str(bank)] if bank else []) + runs)


def _ci(d: dict | None, unit: str = "") -> str:
    return "-" if not d else f"{d['diff']:+.1f}{unit} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]"


def markdown(summary: dict) -> str:
    lines = ["| agent | task | method | episodes | SR | task metric | GMACs/traj. | MACs reduction | rel. SR drop | "
             "SR - base, paired [95% CI] | task metric - base, paired |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary["rows"]:
        m = TASK_METRIC.get(r["task"])
        val = "-" if not m or m not in r else (f"{m} {r[m]:.2f} m" if m == "GP" else f"{m} {r[m]:.1f}")
        pm = "-" if not m else _ci(r.get(f"paired_{m}"), " m" if m == "GP" else "")
        lines.append(f"| {AGENT_NAMES[r['agent']]} | {NAMES[r['task']]} | {r['method']} | {r['episodes']} | {r['SR']:.1f} | "
                     f"{val} | {r['GMACs']:.1f} | {r['reduction']:.2f}x | {100 * r['relative_sr_drop']:.1f}% | "
                     f"{_ci(r['paired_SR'])} | {pm} |")
    lines += ["", f"| agent / method | tasks | mean MACs reduction | mean rel. SR drop | within the {100 * SR_BUDGET:g}% "
                  "budget | beats the paper on both | paper (HAMT/DUET, six benchmarks) |",
              "|---|---|---|---|---|---|---|"]
    for key, a in summary["averages"].items():
        agent, method = key.split("/")
        lines.append(f"| {AGENT_NAMES[agent]} / {method} | {len(a['tasks'])}: {', '.join(NAMES[t] for t in a['tasks'])} | "
                     f"{a['reduction']:.2f}x | {100 * a['relative_sr_drop']:.1f}% | "
                     f"{'yes' if a['within_budget'] else 'no'} | {'yes' if a['beats_paper_on_both'] else 'no'} | "
                     f"{PAPER['reduction']}x at {100 * PAPER['relative_sr_drop']:.1f}% |")
    chosen = (summary.get("calibrated_setting") or {}).get("chosen")
    if chosen and any(r["method"] == "calibrated" for r in summary["rows"]):
        lines += ["", f"calibrated: the setting the joint held-out calibration chose for both agents ({chosen}; "
                      f"{summary['calibrated_setting']['source']}), applied unchanged to every task, paired against "
                      "the base of its own report"]
    if summary["missing"]:
        lines += ["", "No report (no row): " + ", ".join(summary["missing"])]
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    markers = {"kext": "o", "all": "s", "all_paper_cache": "^", "calibrated": "D"}
    colours = {"reference": "tab:blue", "duet": "tab:orange"}
    for r in summary["rows"]:
        if r["method"] == "base":
            continue
        ax.scatter(r["reduction"], 100 * r["relative_sr_drop"], marker=markers[r["method"]], color=colours[r["agent"]],
                   alpha=0.8)
        ax.annotate(NAMES[r["task"]], (r["reduction"], 100 * r["relative_sr_drop"]), fontsize=7,
                    xytext=(3, 3), textcoords="offset points")
    for key, a in summary["averages"].items():
        agent, method = key.split("/")
        ax.scatter(a["reduction"], 100 * a["relative_sr_drop"], marker=markers[method], s=140, facecolors="none",
                   edgecolors=colours[agent], linewidths=2, label=f"{AGENT_NAMES[agent]} {method}: mean")
    ax.scatter(PAPER["reduction"], 100 * PAPER["relative_sr_drop"], marker="*", s=220, color="black",
               label="paper: 2.3x at 11.7%")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_xlabel("MACs reduction vs base (x)")
    ax.set_ylabel("relative SR drop (%)")
    ax.set_title("Six benchmarks: savings against the SR they cost (each point one task)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--out", type=Path, default=RESULTS / "tasks" / "six_benchmarks",
                   help="writes OUT.json, OUT.md and OUT.png")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--run", action="store_true", help="first run the evaluations whose reports are missing")
    p.add_argument("--rerun", action="store_true", help="with --run: every evaluation of the table")
    p.add_argument("--print-commands", action="store_true", help="list the evaluations --run would run, and stop")
    p.add_argument("--world", default="worlds/default")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bank", type=Path, default=None, help="sweeps.py --bank: a replay bank kept across processes")
    args = p.parse_args(argv)
    if args.run or args.print_commands:
        runs = planned_runs(args.world, args.results, rerun=args.rerun)
        if args.print_commands:
            print("\n".join(f"avln eval {r}" for r in runs) or "every report exists (--rerun runs them again)")
            return 0
        if runs and run_missing(runs, args.threads, args.bank) != 0:
            return 1
    summary = collect(args.results)
    if not summary["rows"]:
        print("no task reports found", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    md = markdown(summary)
    args.out.with_suffix(".md").write_text(md + "\n")
    if not args.no_plot:
        plot(summary, args.out.with_suffix(".png"))
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
