"""The markdown tables of README.md / benchmarks/README.md, printed from the saved `avln eval` results.

    python benchmarks/tables.py benchmarks/results/eval_k_sweep.json [--style sweep|main|lsh|mue|timed|tasks|robustness]

Tables in the READMEs are pasted from this output, each with the command that prints it beside it;
tests/test_readme_tables.py re-runs those commands and fails when a README table differs from its JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _views(r: dict) -> str:
    v = r["views_per_step"]
    return "/".join(f"{v[k]:.1f}" for k in ("full", "exited", "cached", "masked"))


def _exit(r: dict) -> str:
    return "-" if r.get("mean_exit_layer") is None else f"{r['mean_exit_layer']:.1f}"


def _hit(r: dict) -> str:
    return "-" if not r.get("cache") else f"{r['cache']['hit_rate']:.2f}"


def sweep(rows: list[dict], base: dict | None) -> list[str]:
    out = ["| method | SR | SPL | GMACs/traj. | B/16-eq. GMACs | MACs reduction | mean exit layer | cache hit | views/step full/exited/cached/masked |",
           "|---|---|---|---|---|---|---|---|---|"]
    ref = base or rows[0]
    for r in rows:
        out.append(f"| {r['label']} | {r['SR']:.1f} | {r['SPL']:.1f} | {r['GMACs']:.1f} | {r['GMACs_vit_b16_equiv']:.0f} | "
                   f"{ref['GMACs'] / r['GMACs']:.2f}x | {_exit(r)} | {_hit(r)} | {_views(r)} |")
    return out


def main_table(rows: list[dict], base: dict | None) -> list[str]:
    ref = base or rows[0]
    out = ["| method | SR | SPL | nDTW | GMACs/traj. (ViT-Tiny/112) | B/16-equiv. GMACs | MACs reduction | rel. SR drop | SR - base, paired [95% CI] | views/step full/exited/cached/masked | cache hit | hit fidelity median / p10 |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        drop = (ref["SR"] - r["SR"]) / ref["SR"] * 100 if ref["SR"] else 0.0
        out.append(f"| {r['label']} | {r['SR']:.1f} | {r['SPL']:.1f} | {r['nDTW']:.1f} | {r['GMACs']:.1f} | "
                   f"{r['GMACs_vit_b16_equiv']:.0f} | {ref['GMACs'] / r['GMACs']:.2f}x | {drop:.1f}% | {_paired(r)} | "
                   f"{_views(r)} | {_hit(r)} | {_fidelity(r)} |")
    return out


def _fidelity(r: dict) -> str:
    """Median and 10th percentile of the cosine between what a hit served and the view's own embedding."""
    c = r.get("cache") or {}
    return "-" if c.get("fidelity_median") is None else f"{c['fidelity_median']:.2f} / {c['fidelity_p10']:.2f}"


def _paired(r: dict) -> str:
    """The paired SR difference to base in points with its bootstrap 95% interval (``-`` without one)."""
    d = (r.get("paired_vs_base") or {}).get("SR")
    return "-" if not d else f"{d['diff']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]"


def lsh(rows: list[dict], base: dict | None) -> list[str]:
    metrics = sorted({r["params"]["lsh_metric"] for r in rows}, key=["cosine", "ssim", "vit1"].index)
    out = ["| threshold | " + " | ".join(f"{m}: SR / GMACs / hit rate" for m in metrics) + " |",
           "|---|" + "---|" * len(metrics)]
    for t in sorted({r["params"]["lsh_threshold"] for r in rows}):
        cells = []
        for m in metrics:
            r = next(x for x in rows if x["params"]["lsh_threshold"] == t and x["params"]["lsh_metric"] == m)
            cells.append(f"{r['SR']:.1f} / {r['GMACs']:.1f} / {_hit(r)}")
        out.append(f"| {t:.2f} | " + " | ".join(cells) + " |")
    return out


def mue(rows: list[dict], base: dict | None) -> list[str]:
    out = ["| MuE threshold (all views) | SR | GMACs/traj. | mean exit layer |", "|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['params']['mue_threshold']} | {r['SR']:.1f} | {r['GMACs']:.1f} | {_exit(r)} |")
    return out


def timed(rows: list[dict], base: dict | None) -> list[str]:
    """Online runs (`--online`): wall time per step next to the MACs reduction it should follow."""
    ref = base or rows[0]
    out = ["| method | SR | GMACs/traj. | MACs reduction | encoder+agent ms/step | wall speedup | wall speedup / MACs reduction |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        red, speed = ref["GMACs"] / r["GMACs"], ref["wall_ms_per_step"] / r["wall_ms_per_step"]
        out.append(f"| {r['label']} | {r['SR']:.1f} | {r['GMACs']:.1f} | {red:.2f}x | {r['wall_ms_per_step']:.0f} | "
                   f"{speed:.2f}x | {speed / red:.2f} |")
    return out


def tasks(rows: list[dict], base: dict | None, task: str = "") -> list[str]:
    """One results file per task (R2R-Back, R2R-Last): rows are appended under a shared header by main()."""
    ref = base or rows[0]
    return [f"| {task} | {r['label']} | {r['SR']:.1f} | {r['GMACs']:.1f} | {ref['GMACs'] / r['GMACs']:.2f}x | {_hit(r)} |"
            for r in rows]


def robustness(rows: list[dict], base: dict | None) -> list[str]:
    """`avln robustness` (robustness.json): base and `all` under each condition without a denoiser."""
    by = {(r["condition"], r["method"]): r for r in rows}
    out = ["| condition | base SR | all SR | all: MACs reduction vs base | all: cache hit rate |",
           "|---|---|---|---|---|"]
    for cond in dict.fromkeys(r["condition"] for r in rows):
        if "+" in cond or (cond, "all") not in by:  # denoised conditions are "<corruption>+<denoiser>"
            continue
        b, a = by[(cond, "base")], by[(cond, "all")]
        name = cond.rsplit("-s", 1)[0].replace("_", " ")
        out.append(f"| {name} | {b['SR']:.1f} | {a['SR']:.1f} | {a['GMACs_reduction']:.2f}x | {a['hit_rate']:.2f} |")
    return out


STYLES = {"sweep": sweep, "main": main_table, "lsh": lsh, "mue": mue, "timed": timed, "tasks": tasks,
          "robustness": robustness}
TASK_HEADER = ["| task | method | SR | GMACs/traj. | MACs reduction | cache hit |", "|---|---|---|---|---|---|"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", type=Path, help="JSON files written by `avln eval --json`")
    p.add_argument("--style", choices=list(STYLES), default="sweep")
    p.add_argument("--base", type=Path, default=None, help="results file whose first row is the reference "
                   "for MACs reduction / SR drop (default: the first row)")
    return p


def render(results: list[Path], style: str = "sweep", base_file: Path | None = None) -> str:
    """The table these results files make in ``style``, as printed (without the trailing newline)."""
    base = json.loads(Path(base_file).read_text())["results"][0] if base_file else None
    lines = list(TASK_HEADER) if style == "tasks" else []
    for path in results:
        data = json.loads(Path(path).read_text())
        if style == "tasks":
            lines += tasks(data["results"], base, task=_task_name(data))
        else:
            lines += STYLES[style](data["results"], base)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    print(render(args.results, args.style, args.base))


def _task_name(data: dict) -> str:
    names = {"r2r": "R2R", "r2r_back": "R2R-Back", "r2r_last": "R2R-Last"}
    ds = data.get("config", {}).get("dataset", "r2r")
    return names.get(ds, ds)


if __name__ == "__main__":
    main()
