"""REVERIE- and SOON-style tasks on the embedded world, both agents, base / kext / all, in one process.

Why one process: every evaluator of worlds/default builds a lazy feature bank of the viewpoints it visits
(minutes on a shared CPU); the two agents share their ViT (DUET's was copied from reference.pt), so one
bank serves the grounding heads' training (train-split goal viewpoints) and all four evaluations.

Steps: (1) train each agent's grounding head (``avln.grounding.train_head``) unless it exists (``--retrain``
forces it) and install it beside the packaged checkpoint; (2) evaluate each (task, agent) with
``avln.evaluation.Evaluator`` exactly as ``avln eval --dataset TASK --agent AGENT --methods base,kext,all``
does, writing ``benchmarks/results/tasks/<task>_<agent>.{json,md,png}``; (3) at every stop that reached a
goal viewpoint, look up the target's view and the status the encoder gave it at that step
(full / exited / cached / masked), and re-score the head's choice with full-depth features of the same
viewpoint: the difference is what the mechanisms' features cost grounding with navigation held fixed.
Writes ``benchmarks/results/tasks/grounding_summary.{json,md}``.

    python benchmarks/tasks_grounding.py --world worlds/default --threads 1 [--limit N]
        [--checkpoint reference=reference_reverie_soon --checkpoint duet=duet_tasks]

``--checkpoint AGENT=CKPT`` evaluates a task-trained checkpoint of that agent instead of the packaged
R2R-trained one (its head lives beside it, ``<stem>_grounding.pt``, trained here if missing). Reports go
to ``<task>_<agent>.json`` either way (the six-benchmark table's task-trained rows); ``--suffix`` names
them otherwise (``--suffix _r2r_trained``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from avln.episodes import VIEW_STATUS_NAMES
from avln.evaluation import EvalConfig, Evaluator, write_report
from avln.grounding import GroundingTrainConfig, head_path, train_head

OUT = Path("benchmarks/results/tasks")
TASKS = ("reverie", "soon")
AGENTS = ("reference", "duet")


def target_view_rows(ev: Evaluator, records, full_features) -> list[dict]:
    """Per episode that stopped at a viewpoint listing its target: the target's view, its status at the
    final step, and whether the head picks the target with the method's features (the recorded stop) and
    with full-depth ones."""
    from avln.interfaces import EpisodeStart

    agent = ev.agent
    items = {ev.task.start(it).episode_id: it for it in ev.items}
    rows = []
    for r in records:
        it = items[r.episode_id]
        vp = r.trajectory[-1]
        if not r.actions or not r.actions[-1].startswith("stop") or vp != r.viewpoints[-1]:
            continue
        objs = ev.env.objects(r.scan, vp)
        target = next((o for o in objs if o.object_id == str(it.obj_id)), None)
        if target is None:
            continue
        status = VIEW_STATUS_NAMES[r.view_status[-1][target.view_index]] if r.view_status else "full"
        state = agent.start([EpisodeStart(r.episode_id, r.scan, it.path[0], 0.0, instruction=it.instruction)])[0]
        full_pick = objs[agent.pick(state, _Obs(full_features(r.scan, vp), objs))].object_id
        rows.append({"episode_id": r.episode_id, "SR": r.metrics["SR"], "status": status,
                     "right": float(r.stop_object == target.object_id), "right_full": float(full_pick == target.object_id),
                     "candidates": len(objs)})
    return rows


class _Obs:
    """The two fields :meth:`GroundedAgent.pick` reads."""

    def __init__(self, features, objects):
        self.features, self.objects = features, objects


def summarise_views(rows: list[dict]) -> dict:
    out = {"stops_with_target_listed": len(rows)}
    for s in VIEW_STATUS_NAMES:
        sub = [r for r in rows if r["status"] == s]
        out[s] = {"share": len(sub) / len(rows) if rows else None, "n": len(sub),
                  "grounding_acc": float(np.mean([r["right"] for r in sub])) if sub else None,
                  "grounding_acc_full_features": float(np.mean([r["right_full"] for r in sub])) if sub else None}
    out["grounding_acc"] = float(np.mean([r["right"] for r in rows])) if rows else None
    out["grounding_acc_full_features"] = float(np.mean([r["right_full"] for r in rows])) if rows else None
    out["chance"] = float(np.mean([1.0 / r["candidates"] for r in rows])) if rows else None
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--world", default="worlds/default")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--methods", default="base,kext,all")
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--agents", default=",".join(AGENTS))
    p.add_argument("--retrain", action="store_true")
    p.add_argument("--checkpoint", action="append", default=[], metavar="AGENT=CKPT",
                   help="a task-trained checkpoint for AGENT (repeatable); default: the packaged R2R-trained one")
    p.add_argument("--suffix", default="", help="appended to each report's name (<task>_<agent><suffix>.json)")
    p.add_argument("--bank", default=None, help="HDF5 feature bank to load first / save at the end (a cache)")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from avln.agents import load_agent
    from avln.bank import FeatureBank, encode_layers, vit_fingerprint
    from avln.interfaces import AgentContext
    from avln.world.store import PanoramaStore

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = PanoramaStore(args.world)
    agents, tasks = args.agents.split(","), args.tasks.split(",")
    checkpoints: dict[str, str | None] = {a: None for a in agents}
    for spec in args.checkpoint:
        a, sep, ckpt = spec.partition("=")
        if not sep or a not in checkpoints:
            raise SystemExit(f"--checkpoint {spec!r}: expected AGENT=CKPT with AGENT one of {', '.join(agents)}")
        checkpoints[a] = ckpt
    bundles = {a: load_agent(a, AgentContext(args.world, checkpoints[a])) for a in agents}
    prints = {a: vit_fingerprint(b.backbone) for a, b in bundles.items()}
    if len(set(prints.values())) != 1:
        raise SystemExit(f"the agents' ViTs differ ({prints}): one bank cannot serve both")
    vit = bundles[agents[0]].backbone.eval()
    pre = bundles[agents[0]].preprocess
    encode = lambda scan, vp: encode_layers(vit, store.panorama(scan, vp), pre)  # noqa: E731
    bank = FeatureBank.load(args.bank) if args.bank and Path(args.bank).is_file() else FeatureBank.lazy(vit, store.panorama, pre)
    if bank.source and bank.source != prints[agents[0]]:
        raise SystemExit(f"--bank {args.bank}: made by another backbone; remove it or pass another file")
    bank.source = prints[agents[0]]  # saved with the bank: sweeps.py --bank reuses it only for this backbone
    bank.encode = encode
    full = lambda scan, vp: bank.get(scan, vp).features[:, -1].float().numpy()  # noqa: E731  (36, D) full depth
    t0 = time.perf_counter()
    heads = {}
    for a in agents:
        path = head_path(a, checkpoints[a])
        if args.retrain or not path.is_file():
            cfg = GroundingTrainConfig(world=args.world, agent=a, checkpoint=checkpoints[a],
                                       extra={"command": "python benchmarks/tasks_grounding.py --retrain"
                                              + "".join(f" --checkpoint {c}" for c in args.checkpoint)})
            _, meta = train_head(cfg, out=path, features=full, bundle=bundles[a])
            print(f"{a} head: {json.dumps(meta['accuracy'])} chance {json.dumps(meta['chance'])} "
                  f"({meta['feature_seconds']} s features, {meta['train_seconds']} s training)", flush=True)
        heads[a] = json.loads(path.with_suffix(".json").read_text())
    if args.bank and len(bank):  # the goal viewpoints' features survive a crash of the evaluations
        bank.save(args.bank)
    summary: dict = {"world": args.world, "split": args.split, "limit": args.limit, "methods": args.methods,
                     "checkpoints": checkpoints,
                     "heads": {a: {k: heads[a][k] for k in ("accuracy", "chance", "train_seconds", "feature_seconds",
                                                             "samples", "params")} for a in agents},
                     "runs": {}}
    panos: dict = {}
    for task in tasks:
        for a in agents:
            cfg = EvalConfig(args.world, split=args.split, dataset=task, methods=tuple(args.methods.split(",")),
                             limit=args.limit, agent=a, checkpoint=checkpoints[a])
            ev = Evaluator(cfg)
            ev.bank, ev._panos = bank, panos  # one bank and one panorama cache for every run
            captured: dict = {}  # the records (the report's rows drop the per-step view statuses)

            def evaluate(name, params, online, label=None, _orig=ev.evaluate, _cap=captured):
                summary_, recs = _orig(name, params, online, label)
                _cap[label or name] = recs
                return summary_, recs

            ev.evaluate = evaluate
            t1 = time.perf_counter()
            report = ev.run()
            report["wall_seconds"] = round(time.perf_counter() - t1, 1)
            name = f"{task}_{a}{args.suffix}" + (f"_limit{args.limit}" if args.limit else "")
            write_report(report, out / f"{name}.json")
            views = {lab: summarise_views(target_view_rows(ev, recs, full)) for lab, recs in captured.items()}
            summary["runs"][name] = {
                "results": {r["label"]: {k: r.get(k) for k in ("SR", "OSR", "SPL", "RGS", "RGSPL", "NE", "GMACs",
                                                                  "GMACs_reduction", "episodes")}
                            | {"paired_vs_base": r.get("paired_vs_base")} for r in report["results"]},
                "target_view": views, "wall_seconds": report["wall_seconds"]}
            print(f"{name}: " + ", ".join(f"{r['label']} SR {r['SR']:.1f} RGS {r['RGS']:.1f} GMACs {r['GMACs']:.1f}"
                                          for r in report["results"]), flush=True)
            (out / f"grounding_summary{args.suffix}.json").write_text(json.dumps(summary, indent=1, default=str))
            if args.bank:
                bank.save(args.bank)
    summary["total_seconds"] = round(time.perf_counter() - t0, 1)
    (out / f"grounding_summary{args.suffix}.json").write_text(json.dumps(summary, indent=1, default=str))
    (out / f"grounding_summary{args.suffix}.md").write_text(summary_markdown(summary) + "\n")
    print(summary_markdown(summary))
    return 0


def _cell(d: dict | None, key: str) -> str:
    v = (d or {}).get(key) or {}
    if not v:
        return "-"
    return f"{v['diff']:+.1f} [{v['ci_low']:+.1f}, {v['ci_high']:+.1f}]"


def summary_markdown(summary: dict) -> str:
    lines = ["| task | agent | method | SR | OSR | SPL | RGS | RGSPL | GMACs | reduction | SR - base [95% CI] | "
             "RGS - base [95% CI] | target view at stop (full/exited/cached/masked) | grounding acc. (method / full "
             "features) |", "|" + "---|" * 14]
    for name, run in summary["runs"].items():
        task, agent = name.split("_")[0], "_".join(name.split("_")[1:])
        for label, r in run["results"].items():
            v = run["target_view"].get(label, {})
            shares = "/".join("-" if v.get(s, {}).get("share") is None else f"{100 * v[s]['share']:.0f}%"
                              for s in VIEW_STATUS_NAMES)
            acc = ("-" if v.get("grounding_acc") is None else
                   f"{100 * v['grounding_acc']:.1f} / {100 * v['grounding_acc_full_features']:.1f}")
            red = r.get("GMACs_reduction")
            lines.append(f"| {task} | {agent} | {label} | {r['SR']:.1f} | {r['OSR']:.1f} | {r['SPL']:.1f} | "
                         f"{r['RGS']:.1f} | {r['RGSPL']:.1f} | {r['GMACs']:.1f} | "
                         f"{'-' if red is None else f'{red:.2f}x'} | {_cell(r.get('paired_vs_base'), 'SR')} | "
                         f"{_cell(r.get('paired_vs_base'), 'RGS')} | {shares} (n {v.get('stops_with_target_listed', 0)}) | "
                         f"{acc} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
