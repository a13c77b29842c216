"""What the run page shows, extracted from a finished run (``OUT.json`` + ``OUT.episodes.jsonl``) as plain
JSON-ready data, so it can be tested without a browser and the page's script only draws.

A step's views are decoded here once (:func:`decode_steps`): the record keeps the statuses packed one
string per step, the exit layers of the exited views and the cache hits' origins as flat lists in step then
view order (:func:`avln.evaluation.episode_row`); the page gets them per step. Rows written before those
fields existed still load: their steps are ``None`` (the page says the statuses were not recorded).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..episodes import VIEW_STATUS_NAMES, unpack_view_status
from ..geometry import NUM_VIEWS
from ..errors import DataError

#: result columns of the run table: (key, header, decimals); ``cache.`` keys read the result's cache entry
TABLE_COLUMNS = (("label", "method", None), ("episodes", "episodes", 0), ("SR", "SR", 1), ("SPL", "SPL", 1),
                 ("NE", "NE", 2), ("TL", "TL", 2), ("nDTW", "nDTW", 1), ("GMACs", "GMACs", 2),
                 ("GMACs_reduction", "MACs red. (x)", 2), ("mean_exit_layer", "exit layer", 1),
                 ("cache.hit_rate", "cache hit", 2), ("cache.fidelity_median", "hit fidelity", 2),
                 ("views.full", "full/step", 1), ("views.exited", "exited/step", 1),
                 ("views.cached", "cached/step", 1), ("views.masked", "masked/step", 1))


@dataclass
class Run:
    """A finished run read back: the report JSON and its episode rows by label, in the report's order."""

    path: Path
    report: dict
    rows: dict[str, list[dict]] = field(default_factory=dict)
    _by_episode: dict | None = field(default=None, repr=False)

    @property
    def labels(self) -> list[str]:
        return [r["label"] for r in self.report["results"]]

    @property
    def base(self) -> str | None:
        return next((r["label"] for r in self.report["results"] if r.get("method") == "base"), None)

    def by_episode(self) -> dict[str, dict[str, dict]]:
        """label -> episode id -> row (built once)."""
        if self._by_episode is None:
            self._by_episode = {label: {r["episode_id"]: r for r in rows} for label, rows in self.rows.items()}
        return self._by_episode


def load_run(path: str | Path) -> Run:
    """``OUT.json`` and the ``OUT.episodes.jsonl`` beside it; a missing or unreadable file is a DataError."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"run report {path} not found (the --json OUT of avln eval)")
    try:
        report = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not JSON ({exc})") from exc
    if not isinstance(report, dict) or not isinstance(report.get("results"), list) or not report["results"]:
        raise DataError(f"{path}: not an avln eval report (no results)")
    episodes = path.with_suffix(".episodes.jsonl")
    if not episodes.is_file():
        raise DataError(f"{episodes} not found: the report's per-episode rows are needed")
    run = Run(path, report, {label: [] for label in [r["label"] for r in report["results"]]})
    for n, line in enumerate(episodes.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{episodes}:{n}: not JSON ({exc})") from exc
        run.rows.setdefault(row.get("label"), []).append(row)
    return run


def select_episodes(run: Run, spec: str | None) -> list[str]:
    """Episode ids the browser shows: all (None), the first N (an integer), or a comma list of ids."""
    order = list(dict.fromkeys(r["episode_id"] for rows in run.rows.values() for r in rows))
    if spec is None or spec == "":
        return order
    if spec.isdigit():
        return order[: int(spec)] if int(spec) > 0 else order
    wanted = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [e for e in wanted if e not in set(order)]
    if unknown:
        raise DataError(f"--episodes: no episode {unknown[0]!r} in {run.path} ({len(unknown)} unknown)")
    return wanted


def decode_steps(row: Mapping) -> list[dict] | None:
    """Per observed panorama: ``s`` the 36 statuses as digits (``avln.encoder.ViewStatus``), ``x`` the exit
    layer of each exited view in view order, ``h`` per cache hit ``[view, source step, source view,
    fidelity]`` (source -1 / fidelity None where not recorded). None when the row has no per-step statuses
    (a run written before they were kept); features read from a file (no statuses, every view full) give
    all-full steps."""
    if "view_status" not in row:
        return None
    status = unpack_view_status(row["view_status"])
    panos = int(row.get("panoramas", 0))
    if not status and panos:
        if (row.get("views") or {}).get("full") != NUM_VIEWS * panos:
            return None
        status = [[0] * NUM_VIEWS for _ in range(panos)]
    exits = list(row.get("exit_layers") or [])
    sources = list(row.get("hit_sources") or [])
    fidelity = list(row.get("hit_fidelity") or [])
    steps, e, h = [], 0, 0
    for st in status:
        if len(st) != NUM_VIEWS:
            raise DataError(f"episode {row.get('episode_id')}: a step with {len(st)} view statuses, not {NUM_VIEWS}")
        x, hits = [], []
        for v, s in enumerate(st):
            if s == 1:
                x.append(int(exits[e]) if e < len(exits) else None)
                e += 1
            elif s == 2:
                src = sources[h] if h < len(sources) else (-1, -1)
                fid = fidelity[h] if h < len(fidelity) else None
                hits.append([v, int(src[0]), int(src[1]), None if fid is None else round(float(fid), 3)])
                h += 1
        steps.append({"s": "".join(str(int(s)) for s in st), "x": x, "h": hits})
    return steps


def status_counts(step: Mapping) -> dict[str, int]:
    """How many of a decoded step's views have each status (what the page must colour)."""
    return {name: step["s"].count(str(i)) for i, name in enumerate(VIEW_STATUS_NAMES)}


def first_difference(a: Mapping, b: Mapping) -> int | None:
    """The first decision at which two runs of one episode differ (its observed viewpoint or the action
    taken there), or None when they are the same throughout."""
    va, vb = list(a.get("viewpoints") or []), list(b.get("viewpoints") or [])
    xa, xb = list(a.get("actions") or []), list(b.get("actions") or [])
    for i in range(max(len(va), len(vb), len(xa), len(xb))):
        if i >= len(va) or i >= len(vb) or va[i] != vb[i] or (xa[i:i + 1] != xb[i:i + 1]):
            return i
    return None


def discordant(run: Run, base: str, label: str, metric: str = "SR") -> dict[str, list[str]]:
    """The episodes ``label`` lost (base succeeded, it failed) and gained against ``base``: McNemar's
    discordant pairs, in episode order."""
    b = {r["episode_id"]: r["metrics"].get(metric) for r in run.rows.get(base, [])}
    lost, gained = [], []
    for r in run.rows.get(label, []):
        eid, m = r["episode_id"], r["metrics"].get(metric)
        if eid not in b or m is None or b[eid] is None:
            continue
        if b[eid] >= 0.5 > m:
            lost.append(eid)
        elif m >= 0.5 > b[eid]:
            gained.append(eid)
    return {"lost": lost, "gained": gained}


def _cell(result: Mapping, key: str):
    if key.startswith("cache."):
        return (result.get("cache") or {}).get(key[6:])
    if key.startswith("views."):
        return (result.get("views_per_step") or {}).get(key[6:])
    return result.get(key)


def _finite(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def run_table(run: Run) -> dict:
    """The run's table: columns (key, header, decimals) and one row of raw values per result."""
    cols = [c for c in TABLE_COLUMNS if any(_cell(r, c[0]) is not None for r in run.report["results"])]
    return {"columns": [list(c) for c in cols],
            "rows": [[_finite(_cell(r, c[0])) for c in cols] for r in run.report["results"]]}


def plot_points(run: Run) -> list[dict]:
    """The SR-vs-GMACs points as :func:`avln.plots.plot_sr_vs_compute` draws them: each row's 95% interval
    (paired against base where measured, :func:`avln.plots.sr_interval`) and whether it is on the Pareto
    frontier (:func:`avln.plots.pareto_front`)."""
    from ..plots import MERGE_FRACTION, merged_text, pareto_front, sr_interval

    rows = [r for r in run.report["results"] if r.get("GMACs") is not None and r.get("SR") is not None]
    front = set(pareto_front(rows))
    xs, ys = [float(r["GMACs"]) for r in rows], [float(r["SR"]) for r in rows]
    span_x, span_y = (max(xs) - min(xs) or 1.0) if xs else 1.0, (max(ys) - min(ys) or 1.0) if ys else 1.0
    # coinciding points share one label, as the PNG plot merges them (the first point of a group carries it)
    group: dict[int, int] = {}
    for i in range(len(rows)):
        group[i] = next((j for j in range(i) if group[j] == j and abs(xs[i] - xs[j]) <= MERGE_FRACTION * span_x
                         and abs(ys[i] - ys[j]) <= MERGE_FRACTION * span_y), i)
    out = []
    for i, r in enumerate(rows):
        interval, paired = sr_interval(r)
        members = [rows[j]["label"] for j in range(len(rows)) if group[j] == i]
        out.append({"label": r["label"], "GMACs": xs[i], "SR": ys[i],
                    "lo": None if interval is None else interval[0], "hi": None if interval is None else interval[1],
                    "paired": paired, "frontier": i in front, "text": merged_text(members) if members else ""})
    return out


def paired_rows(run: Run) -> list[dict]:
    """Each method's paired differences against base (SR, SPL, ... in points; McNemar's p and discordant
    count for the binary metrics), as the report JSON holds them."""
    out = []
    for r in run.report["results"]:
        p = r.get("paired_vs_base")
        if p:
            out.append({"label": r["label"], **{m: {k: _finite(v) for k, v in d.items()} for m, d in p.items()}})
    return out


def _goal(task, item) -> list[str]:
    if task.uses_region(item):
        return list(task.region(item))
    return [task.goal(item)]


def episode_items(run: Run, world: Path | None) -> dict[str, dict]:
    """Instruction, goal viewpoint(s) and ground-truth path of each episode, from the run's dataset in
    ``world`` (empty where the annotations cannot be read: the page shows what the records hold)."""
    from ..datasets import load_dataset
    from ..tasks import task_for

    cfg = run.report.get("config") or {}
    if world is None or not world.is_dir():
        return {}
    try:
        items = load_dataset(cfg.get("dataset", "r2r"), cfg.get("split", "val_unseen"), world)
        task = task_for(cfg.get("dataset", "r2r"), cfg.get("max_steps"))
    except (DataError, OSError, ValueError, KeyError):
        return {}
    out = {}
    for it in items:
        eid = task.start(it).episode_id
        try:
            goal = _goal(task, it)
        except DataError:
            goal = [it.path[-1]]
        out[eid] = {"instruction": it.instruction or "", "goal": goal, "path": list(it.path)}
    return out


def resolve_world(run: Run, world: str | Path | None) -> Path | None:
    """The world the run used: ``world`` if given, else its config's ``world_dir`` as written (relative
    to the current folder, then to the report's folder); None if neither is a folder."""
    if world is not None:
        p = Path(world)
        if not p.is_dir():
            raise DataError(f"--world {p}: not a folder")
        return p
    wd = (run.report.get("config") or {}).get("world_dir")
    if not wd:
        return None
    for p in (Path(wd), run.path.parent / wd):
        if p.is_dir():
            return p
    return None


def episode_payload(run: Run, eid: str, items: Mapping[str, dict], node_index: Mapping[str, dict[str, int]]) -> dict:
    """One episode for the page: instruction, goal and path as node indices of its scan, and per method
    its trajectory, observed viewpoints, actions, metrics and decoded steps."""
    runs: dict[str, dict] = {}
    scan = None
    by_label = run.by_episode()
    for label in run.labels:
        r = by_label.get(label, {}).get(eid)
        if r is None:
            continue
        scan = r["scan"]
        idx = node_index.get(scan, {})
        runs[label] = {"traj": [idx.get(v, -1) for v in r.get("trajectory", [])],
                       "obs": [idx.get(v, -1) for v in r.get("viewpoints", [])],
                       "act": list(r.get("actions", [])),
                       "m": {k: _finite(v) for k, v in (r.get("metrics") or {}).items()},
                       "gmacs": round(r.get("macs_paper", 0) / 1e9, 3), "steps": decode_steps(r)}
    it = items.get(eid, {})
    idx = node_index.get(scan, {})
    base = run.base
    diff = {label: first_difference(by_label[base][eid], by_label[label][eid])
            for label in runs if base is not None and label != base and eid in by_label.get(base, {})}
    return {"id": eid, "scan": scan, "instruction": it.get("instruction", ""),
            "goal": [idx.get(v, -1) for v in it.get("goal", [])], "path": [idx.get(v, -1) for v in it.get("path", [])],
            "runs": runs, "first_diff": diff}


def scan_graphs(world: Path | None, scans: Iterable[str], rows: Mapping[str, Sequence[dict]]) -> dict[str, dict]:
    """Per scan: node ids, top-down (x, y), edges, and each node's navigable views, from the world's
    connectivity files; where a scan's graph cannot be read, the nodes the records name, without positions."""
    from ..graph import load_graph

    out = {}
    for scan in scans:
        graph = None
        if world is not None and (world / "connectivity").is_dir():
            try:
                graph = load_graph(world / "connectivity", scan)
            except (DataError, OSError, KeyError, ValueError):
                graph = None
        if graph is None:
            ids = list(dict.fromkeys(v for rs in rows.values() for r in rs if r["scan"] == scan
                                     for v in (*r.get("trajectory", []), *r.get("viewpoints", []))))
            out[scan] = {"ids": ids, "xy": None, "edges": [], "nav": None}
            continue
        ids = list(graph.viewpoints)
        index = {v: i for i, v in enumerate(ids)}
        xy = [[round(float(graph.position(v)[0]), 3), round(float(graph.position(v)[1]), 3)] for v in ids]
        edges = sorted({(min(index[a], index[b]), max(index[a], index[b])) for a in ids for b in graph.neighbours(a)})
        out[scan] = {"ids": ids, "xy": xy, "edges": [list(e) for e in edges],
                     "nav": [graph.navigable_views(v) for v in ids]}
    return out
