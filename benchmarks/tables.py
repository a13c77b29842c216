"""The markdown tables of README.md / benchmarks/README.md, printed from the saved `avln eval` results.

    python benchmarks/tables.py benchmarks/results/eval_k_sweep.json [--style sweep|main|lsh|mue|timed|tasks]

Tables in the READMEs are pasted from this output, so they always match the JSON next to them.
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
    out = ["| method | SR | SPL | nDTW | GMACs/traj. (ViT-Tiny/112) | B/16-equiv. GMACs | MACs reduction | rel. SR drop | views/step full/exited/cached/masked | cache hit |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        drop = (ref["SR"] - r["SR"]) / ref["SR"] * 100 if ref["SR"] else 0.0
        out.append(f"| {r['label']} | {r['SR']:.1f} | {r['SPL']:.1f} | {r['nDTW']:.1f} | {r['GMACs']:.1f} | "
                   f"{r['GMACs_vit_b16_equiv']:.0f} | {ref['GMACs'] / r['GMACs']:.2f}x | {drop:.1f}% | {_views(r)} | {_hit(r)} |")
    return out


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


STYLES = {"sweep": sweep, "main": main_table, "lsh": lsh, "mue": mue, "timed": timed, "tasks": tasks}
TASK_HEADER = ["| task | method | SR | GMACs/traj. | MACs reduction | cache hit |", "|---|---|---|---|---|---|"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", type=Path, help="JSON files written by `avln eval --json`")
    p.add_argument("--style", choices=list(STYLES), default="sweep")
    p.add_argument("--base", type=Path, default=None, help="results file whose first row is the reference "
                   "for MACs reduction / SR drop (default: the first row)")
    args = p.parse_args()
    base = json.loads(args.base.read_text())["results"][0] if args.base else None
    if args.style == "tasks":
        print("\n".join(TASK_HEADER))
    for path in args.results:
        data = json.loads(path.read_text())
        if args.style == "tasks":
            lines = tasks(data["results"], base, task=_task_name(data))
        else:
            lines = STYLES[args.style](data["results"], base)
        print("\n".join(lines))


def _task_name(data: dict) -> str:
    names = {"r2r": "R2R", "r2r_back": "R2R-Back", "r2r_last": "R2R-Last"}
    ds = data.get("config", {}).get("dataset", "r2r")
    return names.get(ds, ds)


if __name__ == "__main__":
    main()
