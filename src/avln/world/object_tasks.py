"""REVERIE- and SOON-style object-goal tasks on the embedded world, from the object sidecars
(:mod:`avln.world.objects`) and the navigation graphs; deterministic from the world seed.

A target is an object some viewpoint sees within :data:`GOAL_RANGE` (3 m, as REVERIE); its goal set is
every viewpoint that does (``end_panos`` in the files). REVERIE-style: the start is a viewpoint of another
room from which the target is not visible at all, the path a shortest path to the nearest goal viewpoint,
the instruction a short command (:func:`avln.world.instructions.reverie_instruction`). SOON-style: the
start is anywhere more than 3 m (geodesic) from the goal set, the instruction a coarse-to-fine description
(:func:`avln.world.instructions.soon_description`).

Files: ``<world>/reverie/REVERIE_<split>.json`` in the public REVERIE layout (``id`` = "<path_id>_<objId>",
``objId``, ``path``, ``heading``, ``instructions``, ...) plus ``end_panos``; ``<world>/soon/SOON_<split>.json``
in avln's own layout (read by ``avln.datasets`` as ``soon``), or on request the same tasks in the public SOON
layout as DUET reads it (:func:`to_public_soon`, ``soon/bert_enc/<split>_enc.jsonl``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..graph import DataError, NavGraph, load_graph
from ..registry import Registry
from .house import House, load_house
from .instructions import reverie_instruction, soon_description
from .objects import ObjectIndex
from .tasks import spread_sample

#: an object is a goal from viewpoints that see it this close (metres, camera to box centre)
GOAL_RANGE = 3.0
KINDS = Registry.of_names("object task kind", ("reverie", "soon"))
SPLITS = ("train", "val_seen", "val_unseen")


@dataclass(frozen=True)
class ObjectTaskConfig:
    """Targets per house and split (val_seen: train houses, other (start, target) pairs), instructions per
    target, and the path bounds (viewpoints) of each kind."""

    train_per_house: int = 22
    val_seen_per_house: int = 4
    val_unseen_per_house: int = 14
    instructions: int = 2
    reverie_vps: tuple[int, int] = (3, 8)
    soon_vps: tuple[int, int] = (3, 10)


@dataclass(frozen=True)
class Target:
    obj: int
    room: int
    goals: tuple[str, ...]  # viewpoints that see it within GOAL_RANGE
    seen_from: frozenset[str]  # viewpoints that see it at all


def targets(index: ObjectIndex, scan: str, viewpoints: list[str], house: House) -> list[Target]:
    """Every object some viewpoint sees within :data:`GOAL_RANGE`, in id order."""
    goals: dict[int, list[str]] = {}
    seen: dict[int, set[str]] = {}
    for vp in viewpoints:
        for s in index.best(scan, vp):
            seen.setdefault(s.object_id, set()).add(vp)
            if s.distance <= GOAL_RANGE:
                goals.setdefault(s.object_id, []).append(vp)
    rooms = {o.id: o.room for o in house.objects}
    return [Target(o, rooms[o], tuple(sorted(goals[o])), frozenset(seen[o])) for o in sorted(goals)]


def nearest_goal(graph: NavGraph, start: str, goals: tuple[str, ...]) -> tuple[str, float]:
    dist = graph.distances_from(start)
    best = min(goals, key=lambda g: (dist.get(g, math.inf), g))
    return best, dist.get(best, math.inf)


def candidate_episodes(kind: str, graph: NavGraph, rooms: dict[str, int], tgts: list[Target],
                       cfg: ObjectTaskConfig) -> list[tuple[str, int, tuple[str, ...]]]:
    """(start, target object, path) of every admissible start for every target, in a fixed order."""
    lo, hi = cfg.reverie_vps if kind == "reverie" else cfg.soon_vps
    out = []
    for t in tgts:
        for start in sorted(rooms):
            if start in t.goals:
                continue
            if kind == "reverie" and (start in t.seen_from or rooms[start] == t.room):
                continue
            goal, d = nearest_goal(graph, start, t.goals)
            if not math.isfinite(d) or (kind == "soon" and d <= GOAL_RANGE):
                continue
            path = tuple(graph.shortest_path(start, goal))
            if lo <= len(path) <= hi:
                out.append((start, t.obj, path))
    return out



def house_seed(world_seed: int, index: int, kind: str) -> int:
    """A seed per (world seed, house index, task kind): each kind's tasks are reproducible on their own."""
    return int(np.random.SeedSequence([world_seed, index, 7919, KINDS.names().index(kind)]).generate_state(1)[0])


def generate(world_dir: str | Path, kind: str, cfg: ObjectTaskConfig | None = None, seed: int | None = None,
             houses: tuple[list[str], list[str]] | None = None) -> dict[str, list[dict]]:
    """Episodes per split of ``kind`` (reverie / soon) for the world in ``world_dir``; the world seed and the
    (train, val_unseen) houses default to world.json's."""
    KINDS.check(kind)
    cfg = cfg or ObjectTaskConfig()
    root = Path(world_dir)
    if seed is None or houses is None:
        meta_path = root / "world.json"
        if not meta_path.is_file():
            raise DataError(f"{root} is not an embedded world (no world.json)")
        meta = json.loads(meta_path.read_text())
        seed = int(meta["seed"]) if seed is None else seed
        houses = houses or (list(meta["splits"]["train"]), list(meta["splits"]["val_unseen"]))
    train, unseen = list(houses[0]), list(houses[1])
    index = ObjectIndex(root)
    out: dict[str, list[dict]] = {s: [] for s in SPLITS}
    for i, scan in enumerate(train + unseen):
        layout = json.loads((root / "houses" / f"{scan}.json").read_text())
        house = load_house(root / "houses" / f"{scan}.json")
        graph = load_graph(root / "connectivity", scan)
        rooms = {v["id"]: int(v["room"]) for v in layout["viewpoints"] if v["id"] in graph}
        tgts = targets(index, scan, sorted(rooms), house)
        cands = candidate_episodes(kind, graph, rooms, tgts, cfg)
        rng = np.random.default_rng(house_seed(int(seed), i, kind))
        objs = {o.id: o for o in house.objects}
        goals = {t.obj: t.goals for t in tgts}
        plan = ([("train", cfg.train_per_house), ("val_seen", cfg.val_seen_per_house)] if scan in train
                else [("val_unseen", cfg.val_unseen_per_house)])
        used: set = set()
        for split, count in plan:
            for start, obj, path in spread_sample(cands, count, rng, used):
                used.add((start, obj))
                o = objs[obj]
                heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
                ep = {"scan": scan, "path": list(path), "heading": heading, "objId": obj,
                      "distance": round(graph.path_length(list(path)), 2), "end_panos": list(goals[obj]),
                      "target": {"category": o.category, "colour": o.colour, "room": o.room}}
                texts: list[str] = []
                parts: list[dict] = []
                for _ in range(cfg.instructions * 6):
                    if kind == "reverie":
                        text, part = reverie_instruction(o, house, rng), None
                    else:
                        text, part = soon_description(o, house, rng)
                    if text not in texts:
                        texts.append(text)
                        parts.append(part)
                    if len(texts) == cfg.instructions:
                        break
                ep["instructions"] = texts
                if kind == "soon":
                    ep["description_parts"] = parts
                out[split].append(ep)
    return out


def task_rows(kind: str, episodes: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """Each split's file rows in avln's layout (REVERIE: the public one plus ``end_panos``); path ids run
    across the splits in order."""
    out: dict[str, list[dict]] = {}
    pid = 0
    for split, eps in episodes.items():
        rows = []
        for ix, ep in enumerate(eps):
            if kind == "reverie":
                row = {"distance": ep["distance"], "ix": ix, "scan": ep["scan"], "heading": ep["heading"],
                       "path_id": pid, "objId": ep["objId"], "id": f"{pid}_{ep['objId']}", "path": ep["path"],
                       "instructions": ep["instructions"], "end_panos": ep["end_panos"]}
            else:
                row = {"id": f"{pid}_{ep['objId']}", "scan": ep["scan"], "start": ep["path"][0],
                       "heading": ep["heading"], "path": ep["path"], "distance": ep["distance"],
                       "target": {"obj_id": ep["objId"], **ep["target"]}, "end_panos": ep["end_panos"],
                       "instructions": ep["instructions"], "description_parts": ep["description_parts"]}
            rows.append(row)
            pid += 1
        out[split] = rows
    return out


def to_public_soon(rows: list[dict]) -> list[dict]:
    """avln-layout SOON rows in the public layout as DUET reads it (``avln.datasets`` reads both the same):
    ``path_id``, ``scan``, ``path``, ``instructions`` as ``full`` + parts, and one box per goal viewpoint
    (``image_id``, ``scan``, ``obj_name``). avln adds ``obj_id`` to each box (the release identifies its
    target by boxes only; grounding here is scored by id), and ``heading`` / ``distance`` (DUET reads a
    ``heading`` where there is one). The boxes have no angles or pixels and there are no BERT
    ``instr_encodings``: DUET's own loader needs both, avln's does not."""
    from ..datasets import SOON_PART_KEYS

    out = []
    for row in rows:
        target = row["target"]
        parts = row.get("description_parts") or [{}] * len(row["instructions"])
        instructions = [{"full": text, **{pub: p[own] for pub, own in SOON_PART_KEYS.items() if own in p}}
                        for text, p in zip(row["instructions"], parts)]
        name = {"obj_name": target["category"]} if "category" in target else {}
        boxes = [{"image_id": vp, "scan": row["scan"], **name, "obj_id": target["obj_id"]} for vp in row["end_panos"]]
        out.append({"path_id": row["id"], "scan": row["scan"], "path": row["path"], "heading": row["heading"],
                    "distance": row["distance"], "instructions": instructions, "bboxes": boxes})
    return out


#: how ``write_tasks`` can write the files: avln's layout, or (soon) the public release's as DUET reads it
LAYOUTS = Registry.of_names("task file layout", ("avln", "public"))


def write_tasks(world_dir: str | Path, kind: str, cfg: ObjectTaskConfig | None = None, seed: int | None = None,
                houses: tuple[list[str], list[str]] | None = None, layout: str = "avln",
                out_dir: str | Path | None = None) -> dict[str, int]:
    """Generate and write ``kind``'s files (atomically) under ``out_dir`` (default: the world); instructions
    per split. ``layout="public"`` (soon only) writes DUET's ``soon/bert_enc/<split>_enc.jsonl``
    (:func:`to_public_soon`) instead of ``soon/SOON_<split>.json``, which it leaves as they are."""
    from ..datasets import soon_public_path

    LAYOUTS.check(layout)
    if layout == "public" and kind != "soon":
        raise DataError(f"{kind} has no second layout: its files are in the public {kind.upper()} layout already")
    root = Path(world_dir)
    out = Path(out_dir) if out_dir is not None else root
    rows_by_split = task_rows(kind, generate(root, kind, cfg, seed, houses))
    counts = {}
    for split, rows in rows_by_split.items():
        if layout == "public":
            target = soon_public_path(split, out)
            text = "".join(json.dumps(item) + "\n" for item in to_public_soon(rows))
        else:
            target = out / kind / f"{'REVERIE' if kind == 'reverie' else 'SOON'}_{split}.json"
            text = json.dumps(rows, indent=1) + "\n"
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(target, text)
        counts[split] = sum(len(r["instructions"]) for r in rows)
    return counts


def write_reverie(world_dir: str | Path) -> dict[str, int]:
    """``avln world tasks --kind reverie``."""
    return write_tasks(world_dir, "reverie")


def write_soon(world_dir: str | Path, layout: str = "avln", out_dir: str | Path | None = None) -> dict[str, int]:
    """``avln world tasks --kind soon [--format public] [--out DIR]``."""
    return write_tasks(world_dir, "soon", layout=layout, out_dir=out_dir)
