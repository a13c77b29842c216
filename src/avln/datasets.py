"""Instruction datasets: R2R, R2R-Last, R2R-Back, REVERIE and CVDN (NDH), one :class:`NavItem` per instruction.

The loaders read the public annotation files (``DIR/r2r/R2R_<split>.json``,
``DIR/reverie/REVERIE_<split>.json``, ``DIR/cvdn/NDH_<split>.json``) and the embedded world's files, which use the same layout, so every
experiment runs the same code on both. ``DIR/connectivity/<scan>_connectivity.json`` must exist for every
scan an item names.

Derived datasets (following HAMT's definitions):

* ``r2r_last``: the instruction is reduced to its last sentence; the path is unchanged.
* ``r2r_back``: the agent walks to the R2R goal and then back to the start. The ground-truth path is the R2R
  path followed by its reverse without repeating the goal (``p0..pn..p0``), ``midstop`` is the R2R goal (HAMT
  counts success only if the agent stops there first and ends within 3 m of the start), ``goal`` is the start.
  HAMT shipped pre-generated files whose exact return sentence we do not have; we keep the original
  instruction and append :data:`RETURN_PHRASE`.

CVDN's NDH task (navigation from dialog history): one item per NDH instance. Its ``path`` is the
``planner_path`` (the shortest path the oracle saw, a few steps towards the target room), ``goal`` its last
viewpoint; ``extra`` keeps the ``player_path`` (what the navigator walked), ``end_panos`` (the target room's
viewpoints: Goal Progress is measured towards the nearest of them), ``target`` (the object the game names),
``dialog_history`` and ``nav_history``. The instruction text is the target followed by the dialog turns,
oldest first, each as ``role: message`` (our choice; HAMT/VLN-BERT join the same parts with separator tokens).

Object goals (``avln.world.object_tasks``): the embedded world's REVERIE files add ``end_panos``, every
viewpoint that sees the target within 3 m (kept in ``extra``: success is stopping at one of them).

SOON reads two layouts, told apart per item by its keys (:func:`soon_layout`), into the same fields: one item
per (path, description), ``extra["end_panos"]`` the goal viewpoints (success: stopping within 3 m of one),
``obj_id`` the target, ``extra["description_parts"]`` every description's parts in avln's names
(:data:`SOON_PART_KEYS`), ``extra["target_object"]``.

* avln's (the embedded world's ``SOON_<split>.json``): ``id``, ``start``, ``path``, ``target`` (``obj_id``,
  ``category``, ...), ``end_panos``, ``instructions`` (strings), ``description_parts``.
* the public release's (Zhu et al., CVPR 2021), as its own code base (ZhuFengdaaa/SOON) and DUET
  (cshizhe/VLN-DUET, ``SOON/annotations/bert_enc/<split>_enc.jsonl``) read it: ``bboxes`` (the target's
  annotation at each viewpoint it was marked from: ``image_id`` = that viewpoint, ``obj_name``, ``scan``,
  ``target`` with the angles of its centre and corners, ``mouse_left_top`` / ``mouse_right_bottom`` pixels,
  DUET's ``pseudo_label``), ``instructions`` (DUET: objects ``full`` / ``attr`` / ``relation`` / ``region``
  / ``nb_region``; the official files: lists of those five strings, ``full`` last), ``path`` (DUET: one
  path with its ``path_id`` and ``scan``; the official files: several paths, each an item, numbered
  ``<split index>-<n>`` per file as the SOON code numbers them, the scan taken from the boxes). The goal
  viewpoints are the boxes' ``image_id`` viewpoints; the instruction is the full description. avln has no use for
  the boxes' angles and pixels (they are Matterport3D image coordinates) nor DUET's ``instr_encodings``
  (BERT ids; avln tokenizes itself): they are kept in ``extra["bboxes"]`` / ``extra["instr_encoding"]``,
  and top-level keys avln does not read are kept in ``extra`` under their names. Public items have no
  heading (both code bases start evaluation at :data:`SOON_START_HEADING`) and no distance (None); their
  target id is the boxes' ``obj_id`` where they carry one (avln's public writer adds it,
  :func:`avln.world.object_tasks.to_public_soon`), else None, so RGS is 0: the release scores grounding
  by a direction inside the box, which avln's object-id grounding cannot. DUET's SOON success measures
  the distance to ``path[-1]`` unless the stop is an annotated viewpoint; avln measures it to the nearest
  annotated viewpoint, so where ``path[-1]`` is annotated every stop DUET counts avln counts too, and a
  few more. Test items without ``bboxes`` have no goal (``goal`` None, no ``end_panos``).

Every value is checked as it is read: a heading must be a finite number of radians within one turn either way
(``|heading| <= 2 pi``: more is taken for degrees or a broken file), a distance a finite number >= 0, a scan
a plain name (no path separators: it names a file), ids of the types the public files use; two items of one
file with the same ``instr_id`` are refused (their episodes would overwrite each other's records), and so is a
public SOON item without ``bboxes`` outside the test split (it would have no goal). ``validate`` also refuses
a path that steps between viewpoints no edge joins (it leaves the graph). Problems raise :class:`DataError`,
one line naming the file and the item.

:func:`annotation_path` finds a SOON split under ``DIR/soon`` as ``SOON_<split>.json`` (either layout),
``<split>.json`` (the official file names) or DUET's ``bert_enc/<split>_enc_pseudo_obj_label.jsonl`` /
``bert_enc/<split>_enc.jsonl`` (JSON lines), the first that exists.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

from .graph import DataError, connectivity_path, load_graph
from .registry import Registry

#: Names accepted by :func:`load_dataset`.
DATASETS = Registry.of_names("dataset", ("r2r", "r2r_last", "r2r_back", "reverie", "cvdn", "soon"))
#: Splits of the public files; the embedded world writes train / val_seen / val_unseen only.
R2R_SPLITS = ("train", "val_seen", "val_unseen", "test")
REVERIE_SPLITS = ("train", "val_seen", "val_unseen", "test")  # train: the embedded world's
#: the embedded world's SOON-style splits (``avln world tasks --kind soon``)
SOON_SPLITS = ("train", "val_seen", "val_unseen")
#: the public SOON release's splits; a split's index prefixes the path ids of its official file's paths
SOON_PUBLIC_SPLITS = ("train", "val_seen_instrs", "val_unseen_instrs", "val_unseen_house", "test")
#: start heading of public SOON items, which have none (the SOON and DUET evaluations start every episode here)
SOON_START_HEADING = 1.52
#: public SOON description parts -> avln's ``description_parts`` names (object attributes, its relations to
#: neighbouring objects, the room (region) it is in, where that room lies (the neighbouring regions))
SOON_PART_KEYS = {"attr": "attributes", "relation": "neighbours", "region": "room", "nb_region": "region"}
#: the official SOON files give each instruction as these five strings, in this order
SOON_OFFICIAL_PARTS = ("attr", "relation", "region", "nb_region", "full")
CVDN_SPLITS = ("train", "val_seen", "val_unseen", "test")
#: NDH dialog roles, in the order a turn pair comes
CVDN_ROLES = ("navigator", "oracle")
#: Appended to every R2R-Back instruction (our choice; see module docstring).
RETURN_PHRASE = "Then go back to where you started."
#: the largest heading magnitude accepted (radians): one turn either way
MAX_HEADING = 2 * math.pi
#: Environment variable that overrides the default data directory.
DATA_DIR_ENV = "AVLN_DATA_DIR"


@dataclass(frozen=True)
class NavItem:
    """One instruction with its ground-truth trajectory.

    ``path`` is the ground-truth viewpoint sequence (a single viewpoint on test splits, where the goal is
    hidden, so ``goal`` is None there). ``distance`` is the annotated length of ``path`` in metres (None on
    test). ``path_id`` identifies the annotated trajectory: the R2R ``path_id`` (int), or REVERIE's ``id``
    string ("<path_id>_<objId>"), since REVERIE reuses one R2R path id for several target objects.
    """

    instr_id: str
    scan: str
    path_id: int | str
    path: tuple[str, ...]
    heading: float
    instruction: str
    distance: float | None
    instr_index: int = 0
    dataset: str = "r2r"
    split: str = ""
    goal: str | None = None
    midstop: str | None = None  # r2r_back: where the agent must stop before returning
    obj_id: int | None = None  # reverie: the target object
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def start(self) -> str:
        return self.path[0]


def default_data_dir() -> Path:
    """``$AVLN_DATA_DIR`` if set, else ``../shared/data`` relative to the current directory."""
    env = os.environ.get(DATA_DIR_ENV)
    return Path(env) if env else Path.cwd().parent / "shared" / "data"


def annotation_path(name: str, split: str, data_dir: str | Path) -> Path:
    """File holding the annotations of ``name``/``split`` (derived datasets read the R2R file)."""
    _check_name(name)
    if name == "reverie":
        return Path(data_dir) / "reverie" / f"REVERIE_{split}.json"
    if name == "cvdn":
        return Path(data_dir) / "cvdn" / f"NDH_{split}.json"
    if name == "soon":
        candidates = soon_annotation_paths(split, data_dir)
        return next((p for p in candidates if p.is_file()), candidates[0])
    return Path(data_dir) / "r2r" / f"R2R_{split}.json"


def soon_public_path(split: str, data_dir: str | Path) -> Path:
    """DUET's SOON file of ``split`` under ``DIR/soon`` (JSON lines); avln's public writer writes it."""
    return Path(data_dir) / "soon" / "bert_enc" / f"{split}_enc.jsonl"


def soon_annotation_paths(split: str, data_dir: str | Path) -> tuple[Path, ...]:
    """Where a SOON split may be, in the order :func:`annotation_path` tries them: avln's file name, the
    official release's, DUET's (which prefers its pseudo-labelled copy, as DUET does)."""
    root = Path(data_dir) / "soon"
    return (root / f"SOON_{split}.json", root / f"{split}.json",
            root / "bert_enc" / f"{split}_enc_pseudo_obj_label.jsonl", soon_public_path(split, data_dir))


def _check_name(name: str) -> None:
    DATASETS.check(name)


def _read_json_list(path: Path) -> list:
    """The items of a JSON list file, or of a JSON-lines file (``.jsonl``: one item per non-blank line)."""
    if not path.is_file():
        raise DataError(f"annotation file not found: {path}")
    if path.suffix == ".jsonl":
        return _read_json_lines(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise DataError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of items, got {type(data).__name__}")
    return data


def _read_json_lines(path: Path) -> list:
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not valid JSON lines ({exc})") from exc
    items = []
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                items.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise DataError(f"{path}: line {n} is not valid JSON ({exc})") from exc
            except RecursionError:
                raise DataError(f"{path}: line {n} is not valid JSON (nested too deeply)") from None
    return items


def _item_label(i: int, raw: Any) -> str:
    if isinstance(raw, dict):
        for key in ("id", "path_id", "inst_idx"):
            value = raw.get(key)
            if value is not None:
                shown = str(value) if isinstance(value, (int, str)) and str(value).isprintable() else repr(value)
                return f"item #{i} ({key} {shown if len(shown) <= 60 else shown[:57] + '...'})"
    return f"item #{i}"


def _number(value: Any, key: str) -> float:
    """A finite JSON number (not a bool, not a string) as float."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"'{key}' must be a finite number, got {_shown(value)}")
    return float(value)


def _heading(value: Any, key: str = "heading") -> float:
    heading = _number(value, key)
    if abs(heading) > MAX_HEADING:
        raise ValueError(f"'{key}' {heading!r} is more than a turn (|heading| <= 2 pi radians)")
    return heading


def _distance(value: Any, key: str = "distance") -> float | None:
    if value is None:
        return None
    distance = _number(value, key)
    if distance < 0:
        raise ValueError(f"'{key}' {distance!r} is negative")
    return distance


def _integer(value: Any, key: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"'{key}' must be an integer, got {_shown(value)}")
    return value


def _scan(value: Any) -> str:
    """A scan name: it names ``<scan>_connectivity.json``, so no path separators, NUL or dot names."""
    if not isinstance(value, str) or not value or value in (".", "..") or any(c in value for c in "/\\\0"):
        raise ValueError(f"'scan' must be a scan name (no path separators), got {_shown(value)}")
    return value


def _shown(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


def _parse_r2r(raw: dict, split: str) -> list[NavItem]:
    path = _viewpoint_list(raw["path"])
    instructions = _instruction_list(raw["instructions"])
    path_id = raw["path_id"]
    if not isinstance(path_id, (int, str)) or isinstance(path_id, bool):
        raise TypeError(f"path_id must be int or str, got {type(path_id).__name__}")
    distance = _distance(raw.get("distance"))
    goal = path[-1] if (distance is not None or len(path) > 1) else None
    scan, heading = _scan(raw["scan"]), _heading(raw["heading"])
    return [
        NavItem(
            instr_id=f"{path_id}_{k}",
            scan=scan,
            path_id=path_id,
            path=path,
            heading=heading,
            instruction=text,
            distance=distance,
            instr_index=k,
            dataset="r2r",
            split=split,
            goal=goal,
        )
        for k, text in enumerate(instructions)
    ]


def _parse_reverie(raw: dict, split: str) -> list[NavItem]:
    path = _viewpoint_list(raw["path"])
    instructions = _instruction_list(raw["instructions"])
    if not isinstance(raw["id"], (int, str)) or isinstance(raw["id"], bool):
        raise TypeError(f"'id' must be a string or an integer, got {_shown(raw['id'])}")
    ident = str(raw["id"])
    distance = _distance(raw.get("distance"))
    obj_id = None if raw.get("objId") is None else _integer(raw["objId"], "objId")
    goal = path[-1] if (distance is not None or len(path) > 1) else None
    scan, heading = _scan(raw["scan"]), _heading(raw["heading"])
    extra = {k: raw[k] for k in ("path_id", "ix", "instructions_l") if k in raw}
    if raw.get("end_panos") is not None:  # the embedded world's: every viewpoint that sees the target within 3 m
        extra["end_panos"] = _viewpoint_list(raw["end_panos"], "end_panos")
    return [
        NavItem(
            instr_id=f"{ident}_{k}",
            scan=scan,
            path_id=ident,
            path=path,
            heading=heading,
            instruction=text,
            distance=distance,
            instr_index=k,
            dataset="reverie",
            split=split,
            goal=goal,
            obj_id=obj_id,
            extra=extra,
        )
        for k, text in enumerate(instructions)
    ]


def soon_layout(raw: dict) -> str:
    """``"public"`` (the release's ``bboxes``, or structured instructions on a test item without them) or
    ``"avln"`` (``target`` / ``end_panos`` / ``start``): which layout a SOON item is in."""
    if "bboxes" in raw:
        return "public"
    if any(key in raw for key in ("target", "end_panos", "start")):
        return "avln"
    instructions = raw.get("instructions")
    if isinstance(instructions, list) and instructions and isinstance(instructions[0], (dict, list)):
        return "public"
    raise ValueError("neither avln's SOON layout ('target', 'end_panos') nor the public one ('bboxes')")


def _parse_soon(raw: dict, split: str, numbering: Iterator[int] | None = None) -> list[NavItem]:
    """A SOON item in either layout (see the module docstring). ``numbering`` counts the official files'
    paths across one file (their path ids); a fresh count when None."""
    if soon_layout(raw) == "avln":
        return _parse_soon_avln(raw, split)
    return _parse_soon_public(raw, split, itertools.count() if numbering is None else numbering)


def _parse_soon_avln(raw: dict, split: str) -> list[NavItem]:
    """The embedded world's SOON-style item: a start, a target object (``target.obj_id``), the viewpoints that
    see it within 3 m (``end_panos``: success is stopping within 3 m of one of them) and descriptions."""
    path = _viewpoint_list(raw["path"])
    if raw["start"] != path[0]:
        raise ValueError(f"'path' starts at {path[0]!r}, not at start {raw['start']!r}")
    target = raw["target"]
    if not isinstance(target, dict) or not isinstance(target.get("obj_id"), int) or isinstance(target["obj_id"], bool):
        raise ValueError("'target' must be an object with an integer 'obj_id'")
    end_panos = _viewpoint_list(raw["end_panos"], "end_panos")
    if not isinstance(raw["id"], (int, str)) or isinstance(raw["id"], bool):
        raise TypeError(f"'id' must be a string or an integer, got {_shown(raw['id'])}")
    ident = str(raw["id"])
    instructions = _instruction_list(raw["instructions"])
    parts = raw.get("description_parts")
    if parts is not None and (not isinstance(parts, list) or len(parts) != len(instructions)
                              or not all(p is None or isinstance(p, dict) for p in parts)):
        raise ValueError(f"'description_parts' must be a list of one object per instruction ({len(instructions)})")
    distance = _distance(raw["distance"])
    if distance is None:
        raise ValueError("'distance' must be a finite number, got None")
    scan, heading = _scan(raw["scan"]), _heading(raw["heading"])
    extra = {"end_panos": end_panos, "target_object": dict(target), "description_parts": parts}
    return [NavItem(instr_id=f"{ident}_{k}", scan=scan, path_id=ident, path=path,
                    heading=heading, instruction=text, distance=distance, instr_index=k,
                    dataset="soon", split=split, goal=path[-1], obj_id=int(target["obj_id"]), extra=extra)
            for k, text in enumerate(instructions)]


#: top-level keys of a public SOON item that :func:`_parse_soon_public` maps (the others go to ``extra``)
_SOON_PUBLIC_KEYS = ("scan", "path", "path_id", "heading", "distance", "instructions", "instr_encodings", "bboxes")


def _parse_soon_public(raw: dict, split: str, numbering: Iterator[int]) -> list[NavItem]:
    """A public SOON item (DUET's: one path with its ``path_id``; the official files': several paths,
    numbered from ``numbering``): one NavItem per (path, description)."""
    boxes = [] if raw.get("bboxes") is None else raw["bboxes"]
    if not isinstance(boxes, list) or not all(isinstance(b, dict) and isinstance(b.get("image_id"), str)
                                              for b in boxes):
        raise ValueError("'bboxes' must be a list of objects, each with an 'image_id' viewpoint")
    if not boxes and split != "test":
        raise ValueError(f"no 'bboxes': the goal's boxes may be missing only from test items, not {split!r}")
    scan = raw["scan"] if "scan" in raw else (boxes[0].get("scan") if boxes else None)
    if not isinstance(scan, str):
        raise KeyError("scan (neither the item nor its first box names a scan)")
    scan = _scan(scan)
    paths = _soon_paths(raw["path"])
    if "path_id" in raw:
        path_id = raw["path_id"]
        if not isinstance(path_id, (int, str)) or isinstance(path_id, bool):
            raise TypeError(f"path_id must be int or str, got {type(path_id).__name__}")
        ids: list[int | str] = [path_id] if len(paths) == 1 else [f"{path_id}-{k}" for k in range(len(paths))]
    else:  # the official files have none: their code numbers the paths "<split index>-<n>" per file
        prefix = SOON_PUBLIC_SPLITS.index(split) if split in SOON_PUBLIC_SPLITS else split
        ids = [f"{prefix}-{next(numbering)}" for _ in paths]
    descriptions = _soon_descriptions(raw["instructions"])
    encodings = raw.get("instr_encodings")
    if encodings is not None and (not isinstance(encodings, list) or len(encodings) != len(descriptions)):
        raise ValueError(f"'instr_encodings' must be a list with one entry per instruction ({len(descriptions)})")
    end_panos = tuple(dict.fromkeys(b["image_id"] for b in boxes))
    obj_id = _soon_target_id(boxes)
    distance = _distance(raw.get("distance"))
    heading = _heading(raw.get("heading", SOON_START_HEADING))
    extra: dict[str, Any] = {k: v for k, v in raw.items() if k not in _SOON_PUBLIC_KEYS}
    extra["description_parts"] = [{own: d[pub] for pub, own in SOON_PART_KEYS.items() if pub in d}
                                  for d in descriptions]
    extra["bboxes"] = list(boxes)
    if boxes:
        extra["end_panos"] = end_panos
    obj_name = boxes[0].get("obj_name") if boxes else None
    if obj_id is not None or obj_name is not None:
        extra["target_object"] = {"obj_id": obj_id, **({"category": obj_name} if obj_name is not None else {})}
    items = []
    for path, ident in zip(paths, ids):
        for k, d in enumerate(descriptions):
            more = {} if encodings is None else {"instr_encoding": encodings[k]}
            items.append(NavItem(instr_id=f"{ident}_{k}", scan=scan, path_id=ident, path=path, heading=heading,
                                 instruction=d["full"], distance=distance, instr_index=k, dataset="soon",
                                 split=split, goal=path[-1] if boxes else None, obj_id=obj_id,
                                 extra={**extra, **more}))
    return items


def _soon_paths(value: Any) -> list[tuple[str, ...]]:
    """A public item's ``path``: one viewpoint list (DUET) or a non-empty list of them (the official files)."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        return [_viewpoint_list(v, "path") for v in value]
    return [_viewpoint_list(value, "path")]


def _soon_descriptions(value: Any) -> list[dict[str, str]]:
    """A public item's ``instructions`` as dicts with ``full`` (DUET's objects, or the official five strings)."""
    shape = "a non-empty list of {'full': str, ...} objects or of five-string lists (attr, relation, region, " \
            "nb_region, full)"
    if not isinstance(value, list) or not value:
        raise ValueError(f"'instructions' must be {shape}")
    out = []
    for d in value:
        if isinstance(d, list) and len(d) == len(SOON_OFFICIAL_PARTS):
            d = dict(zip(SOON_OFFICIAL_PARTS, d))
        if not isinstance(d, dict) or not isinstance(d.get("full"), str) or \
                not all(isinstance(d[k], str) for k in SOON_PART_KEYS if k in d):
            raise ValueError(f"'instructions' must be {shape}")
        out.append(d)
    return out


def _soon_target_id(boxes: list[dict]) -> int | None:
    """The target's object id: the one integer ``obj_id`` the boxes carry (None when none carries one)."""
    ids = {b["obj_id"] for b in boxes if "obj_id" in b}
    if not ids:
        return None
    if len(ids) > 1 or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise ValueError(f"the boxes' 'obj_id' must be one integer, got {', '.join(sorted(map(repr, ids)))}")
    return ids.pop()


def dialog_text(target: str, turns: list[dict]) -> str:
    """The NDH instruction text: the target, then every dialog turn oldest first as ``role: message``."""
    parts = [f"target: {target}."] if target else []
    parts += [f"{t['role']}: {str(t['message']).strip()}" for t in turns]
    return " ".join(parts)


def _parse_cvdn(raw: dict, split: str) -> list[NavItem]:
    planner = _viewpoint_list(raw["planner_path"], "planner_path")
    player = _viewpoint_list(raw["player_path"], "player_path") if raw.get("player_path") else ()
    end_panos = _viewpoint_list(raw["end_panos"], "end_panos")
    start = raw["start_pano"]
    if not isinstance(start, dict) or not isinstance(start.get("pano"), str):
        raise ValueError("'start_pano' must be an object with a 'pano' viewpoint id")
    if planner[0] != start["pano"]:
        raise ValueError(f"'planner_path' starts at {planner[0]!r}, not at start_pano {start['pano']!r}")
    turns = raw["dialog_history"]
    if not isinstance(turns, list) or not all(
            isinstance(t, dict) and t.get("role") in CVDN_ROLES and isinstance(t.get("message"), str) for t in turns):
        raise ValueError(f"'dialog_history' must be a list of {{'role': {'/'.join(CVDN_ROLES)}, 'message': str}}")
    target = raw["target"]
    if not isinstance(target, str):
        raise TypeError(f"'target' must be a string, got {type(target).__name__}")
    game, inst = _integer(raw["game_idx"], "game_idx"), _integer(raw["inst_idx"], "inst_idx")
    history = raw.get("nav_history") or []
    if not isinstance(history, list) or not all(isinstance(v, str) for v in history):
        raise ValueError("'nav_history' must be a list of viewpoint ids")
    heading = _heading(start.get("heading", 0.0), "start_pano.heading")
    extra = {"player_path": player, "end_panos": end_panos, "target": target, "dialog_history": list(turns),
             # what the harness hands a dialog-reading agent (avln.tasks.Task.start): (speaker, utterance) pairs
             "dialog": tuple((t["role"], str(t["message"]).strip()) for t in turns),
             "nav_history": tuple(history), "game_idx": game}
    return [NavItem(instr_id=f"{game}_{inst}", scan=_scan(raw["scan"]), path_id=f"{game}_{inst}", path=planner,
                    heading=heading, instruction=dialog_text(target, turns), distance=None,
                    instr_index=inst, dataset="cvdn", split=split, goal=planner[-1], extra=extra)]


def item_viewpoints(item: NavItem) -> tuple[str, ...]:
    """Every viewpoint an item names (the path; CVDN also the player path and the target room's viewpoints):
    what ``load_dataset(validate=True)`` checks against the scan's graph."""
    return item.path + tuple(item.extra.get("player_path", ())) + tuple(item.extra.get("end_panos", ()))


def _viewpoint_list(value: Any, key: str = "path") -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ValueError(f"'{key}' must be a non-empty list of viewpoint ids")
    return tuple(value)


def _instruction_list(value: Any) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ValueError("'instructions' must be a non-empty list of strings")
    return value


_SENTENCE_END = re.compile(r"(?<=[.!?])\s+")


def last_sentence(text: str) -> str:
    """Last sentence of ``text`` (split after . ! ?), ignoring trailing fragments without any word."""
    parts = [p.strip() for p in _SENTENCE_END.split(text.strip())]
    parts = [p for p in parts if re.search(r"\w", p)]
    return parts[-1] if parts else text.strip()


def to_last(item: NavItem) -> NavItem:
    """R2R-Last item: same trajectory, instruction cut to its last sentence."""
    return replace(item, instruction=last_sentence(item.instruction), dataset="r2r_last")


def back_path(path: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``p0..pn`` -> ``p0..pn..p0`` (the goal appears once)."""
    path = tuple(path)
    return path + path[-2::-1]


def to_back(item: NavItem) -> NavItem:
    """R2R-Back item: walk to the goal (``midstop``), then return to the start along the reversed path."""
    if item.goal is None:
        raise DataError(f"r2r_back needs a ground-truth goal; {item.split} item {item.instr_id} has none")
    instruction = item.instruction.rstrip()
    return replace(
        item,
        path=back_path(item.path),
        instruction=f"{instruction} {RETURN_PHRASE}" if instruction else RETURN_PHRASE,
        distance=None if item.distance is None else 2.0 * item.distance,
        dataset="r2r_back",
        goal=item.path[0],
        midstop=item.goal,
    )


_PARSERS: dict[str, Callable[[dict, str], list[NavItem]]] = {"r2r": _parse_r2r, "reverie": _parse_reverie,
                                                              "cvdn": _parse_cvdn, "soon": _parse_soon}
_DERIVE: dict[str, Callable[[NavItem], NavItem]] = {"r2r_last": to_last, "r2r_back": to_back}


def load_dataset(
    name: str,
    split: str,
    data_dir: str | Path | None = None,
    validate: bool = False,
) -> list[NavItem]:
    """All instructions of ``name``/``split``, in file order.

    Every item's scan must have a connectivity file. With ``validate`` the scan graphs are loaded, every
    viewpoint an item names must be in its scan's graph and every step of its path (and CVDN's player path)
    must follow one of the graph's edges. Problems raise :class:`DataError` naming file and item.
    """
    _check_name(name)
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir()
    src = annotation_path(name, split, data_dir)
    if name == "soon" and not src.is_file():
        tried = ", ".join(str(p) for p in soon_annotation_paths(split, data_dir))
        raise DataError(f"annotation file not found for soon split {split!r}: none of {tried}")
    raw_items = _read_json_list(src)
    if name == "r2r_back" and split == "test":
        raise DataError(f"{src}: r2r_back needs ground-truth goals, which split 'test' does not have")
    parse = _PARSERS[name if name in _PARSERS else "r2r"]
    if name == "soon":  # one count per file: the official files' path ids
        parse = functools.partial(_parse_soon, numbering=itertools.count())
    derive = _DERIVE.get(name)
    conn_dir = data_dir / "connectivity"
    known_scans: dict[str, bool] = {}
    items: list[NavItem] = []
    first_item: dict[str, str] = {}  # instr_id -> the label of the item that gave it
    for i, raw in enumerate(raw_items):
        label = _item_label(i, raw)
        try:
            if not isinstance(raw, dict):
                raise TypeError(f"expected an object, got {type(raw).__name__}")
            parsed = parse(raw, split)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{src}: malformed {label}: {exc!r}") from exc
        scan = parsed[0].scan
        if scan not in known_scans:
            known_scans[scan] = connectivity_path(conn_dir, scan).is_file()
        if not known_scans[scan]:
            raise DataError(f"{src}: {label}: unknown scan {scan!r} (no {connectivity_path(conn_dir, scan)})")
        for it in parsed:
            if first_item.setdefault(it.instr_id, label) != label:
                raise DataError(f"{src}: {label}: instr_id {it.instr_id!r} is {first_item[it.instr_id]}'s too (two "
                                "episodes with one id would overwrite each other's records)")
        if validate:
            graph = load_graph(conn_dir, scan)
            missing = [vp for it in parsed for vp in item_viewpoints(it) if vp not in graph]
            if missing:
                raise DataError(f"{src}: {label}: viewpoint {missing[0]!r} is not in the graph of scan {scan!r}")
            for it in parsed:
                for key, walk in (("path", it.path), ("player_path", it.extra.get("player_path", ()))):
                    jump = next(((a, b) for a, b in zip(walk, walk[1:]) if a != b and b not in graph.edges.get(a, {})),
                                None)
                    if jump is not None:
                        raise DataError(f"{src}: {label}: '{key}' leaves the graph of scan {scan!r}: no edge joins "
                                        f"{jump[0]!r} and {jump[1]!r}")
        if derive is not None:
            try:
                parsed = [derive(it) for it in parsed]
            except DataError as exc:
                raise DataError(f"{src}: {label}: {exc}") from exc
        items.extend(parsed)
    return items


def splits_for(name: str) -> tuple[str, ...]:
    """Public splits of a dataset (the embedded world has train / val_seen / val_unseen of R2R, and of
    SOON: :data:`SOON_SPLITS`)."""
    _check_name(name)
    return {"reverie": REVERIE_SPLITS, "cvdn": CVDN_SPLITS, "soon": SOON_PUBLIC_SPLITS}.get(name, R2R_SPLITS)
