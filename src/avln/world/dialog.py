"""CVDN-style navigation from dialog history (NDH) on the embedded world; deterministic from the world seed.

A *game* names a target room (its type, with a floor or wall detail where the house has two of that type)
and a start viewpoint in another room. The navigator walks the shortest path to the room's nearest
viewpoint; it asks a question ("which way now?", "should I go through the door?") and the oracle, who sees
the next few steps of that shortest path (:attr:`DialogConfig.lookahead`), answers by describing them with
the R2R generator's own phrases (turns, doorways and rooms entered, objects passed:
:func:`avln.world.instructions.path_facts`). The navigator follows the answer to its end, then asks again,
until it is in the room.

Each answer is one NDH instance, as CVDN splits a game: the start is where the question was asked, the
dialog history every turn so far (this answer included), ``planner_path`` the steps the oracle described,
``player_path`` the rest of the game's path (both shortest paths), ``nav_history`` the viewpoints walked
before, ``end_panos`` every viewpoint of the target room (Goal Progress is measured to the nearest).
Files: ``<world>/cvdn/NDH_<split>.json`` in the public NDH layout, read by ``avln.datasets`` as ``cvdn``.
val_seen games use train houses with (start, room) pairs train does not; val_unseen the held-out houses.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..atomic import atomic_write_text
from ..geometry import heading_elevation
from ..graph import DataError, NavGraph, parse_connectivity
from .house import House, Room
from .instructions import _cap, _join, _pick, _start, obj_name, path_facts, room_name
from .navgraph import NavData, connectivity_json, load_built_house
from .tasks import spread_sample

SPLITS = ("train", "val_seen", "val_unseen")


@dataclass(frozen=True)
class DialogConfig:
    """Games per house and split, how far the oracle sees, and the bounds of a game's path."""

    train_per_house: int = 22
    val_seen_per_house: int = 4
    val_unseen_per_house: int = 14
    #: steps of the shortest path one answer describes (drawn per answer, both ends included)
    lookahead: tuple[int, int] = (2, 4)
    min_distance: float = 4.0  # metres from the start to the target room
    max_distance: float = 20.0
    min_steps: int = 3  # moves from the start to the target room


@dataclass
class Game:
    """One dialog game: its path (viewpoint ids, a shortest path into the room) and its exchanges."""

    scan: str
    target: str
    room: int
    end_panos: tuple[str, ...]
    path: tuple[str, ...]
    heading: float  # the navigator's heading at the start
    #: per exchange: (index into ``path`` where it is asked, steps described, question, answer, heading)
    exchanges: list[tuple[int, int, str, str, float]]


def load_house_nav(root: Path, scan: str) -> tuple[House, NavData, NavGraph]:
    """A house's layout, its NavData (viewpoints with rooms, edges) and its graph, from a built world."""
    house, nav = load_built_house(root, scan)
    return house, nav, parse_connectivity(scan, connectivity_json(nav))


def room_regions(nav: NavData, graph: NavGraph) -> dict[int, tuple[str, ...]]:
    """room id -> its viewpoints (doorway viewpoints belong to no room)."""
    out: dict[int, list[str]] = {}
    for v in nav.viewpoints:
        if v.room >= 0 and v.id in graph:
            out.setdefault(v.room, []).append(v.id)
    return {r: tuple(sorted(vs)) for r, vs in sorted(out.items())}


def candidate_games(nav: NavData, graph: NavGraph, cfg: DialogConfig) -> list[tuple[str, int, tuple[str, ...]]]:
    """Every (start, room, shortest path to the room's nearest viewpoint) within the config's bounds."""
    regions = room_regions(nav, graph)
    room_of = {v.id: v.room for v in nav.viewpoints}
    out = []
    for start in sorted(graph.viewpoints):
        dist = graph.distances_from(start)
        for room, region in regions.items():
            if room_of.get(start) == room:
                continue
            goal = min(region, key=lambda g: (dist.get(g, math.inf), g))
            d = dist.get(goal, math.inf)
            if not cfg.min_distance <= d <= cfg.max_distance:
                continue
            path = tuple(graph.shortest_path(start, goal))
            if len(path) - 1 >= cfg.min_steps and not set(path[:-1]) & set(region):
                out.append((start, room, path))
    return out


def target_name(house: House, room: Room, rng: np.random.Generator) -> str:
    """The room's type; with a floor or wall detail when the house has another room of that type."""
    if sum(r.type == room.type for r in house.rooms) == 1:
        return room.type
    return room_name(room, rng, detail=1.0)


def _question(rng: np.random.Generator, first: bool, target: str, door_soon: bool) -> tuple[str, str]:
    """(question, the answer's opening) of the navigator's turn."""
    if first:
        return _pick(rng, ["where should I go?", "which way do I go?", "hi, where do I start?",
                           f"where is the {target}?", "which way should I head first?"]), ""
    if door_soon and rng.random() < 0.5:
        return _pick(rng, ["should I go through the door?", "do I go through this doorway?"]), "yes, "
    if rng.random() < 0.3:
        return _pick(rng, ["am I going the right way?", "is this the right direction?"]), "yes. "
    return _pick(rng, ["which way now?", "where next?", "what now?", "where do I go from here?",
                       "should I keep going?"]), ""


def describe_steps(house: House, nav: NavData, segment: Sequence[int], heading: float, reaches: bool, target: str,
                   rng: np.random.Generator) -> str:
    """The oracle's answer for the path ``segment`` (indices into ``nav.viewpoints``), walked from
    ``heading``: the start turn, rooms entered, objects passed and turns, then whether that is the room."""
    facts = path_facts(house, nav, list(segment), heading)
    clauses = []
    s = _start(rng, facts.start_turn)
    if s:
        clauses.append(s)
    trans = {k for k in range(1, len(facts.rooms)) if facts.rooms[k].id != facts.rooms[k - 1].id}
    passed = {k: (o, side) for k, o, side in facts.passed}
    for k in range(1, len(facts.rooms)):
        if k in trans:
            b = facts.rooms[k]
            clauses.append(_pick(rng, [f"go through the doorway into the {room_name(b, rng)}",
                                       f"walk into the {room_name(b, rng)}", f"enter the {room_name(b, rng)}"]))
        if k in passed:
            o, side = passed[k]
            n = obj_name(o, house, rng)
            clauses.append(_pick(rng, [f"walk past the {n}", f"pass the {n} on your {side}", f"go past the {n}"]))
        if k - 1 < len(facts.turns) and facts.turns[k - 1] and k < len(facts.rooms) - 1:
            t = facts.turns[k - 1]
            clauses.append(f"turn {t}" if t != "around" else "turn around")
    if not clauses or (len(clauses) == 1 and facts.start_turn):  # nothing but a turn: say to walk on
        clauses.append(_pick(rng, ["keep walking forward", "go straight ahead", "continue straight"]))
    if reaches:
        clauses.append(_pick(rng, [f"then you are in the {target}", f"the {target} is right there",
                                   f"stop once you are in the {target}", f"that is the {target}"]))
    else:
        clauses.append(_pick(rng, ["then ask me again", "then check with me", "and then I will tell you more"]))
    return _join(rng, clauses).strip()


def play_game(house: House, nav: NavData, start: str, room: int, path: Sequence[str], cfg: DialogConfig,
              rng: np.random.Generator) -> Game:
    """The dialog of one game: questions along ``path``, each answered with the next few steps of it."""
    index = {v.id: i for i, v in enumerate(nav.viewpoints)}
    rooms = {r.id: r for r in house.rooms}
    target = target_name(house, rooms[room], rng)
    region = tuple(sorted(v.id for v in nav.viewpoints if v.room == room))
    heading = float(rng.uniform(0, 2 * math.pi))
    game = Game(nav.scan, target, room, region, tuple(path), round(heading, 3), [])
    pos, facing = 0, heading
    while pos < len(path) - 1:
        steps = min(int(rng.integers(cfg.lookahead[0], cfg.lookahead[1] + 1)), len(path) - 1 - pos)
        seg = [index[v] for v in path[pos: pos + steps + 1]]
        seg_rooms = [nav.viewpoints[i].room for i in seg]
        door_soon = any(r != seg_rooms[0] for r in seg_rooms[1:3])
        question, opening = _question(rng, pos == 0, target, door_soon)
        answer = describe_steps(house, nav, seg, facing, pos + steps == len(path) - 1, target, rng)
        game.exchanges.append((pos, steps, _cap(question), opening + answer[:1].lower() + answer[1:] if opening else answer,
                               round(facing, 3)))
        a, b = nav.viewpoints[seg[-2]].position, nav.viewpoints[seg[-1]].position
        facing = heading_elevation(a, b)[0]
        pos += steps
    return game


def ndh_instances(game: Game, game_idx: int) -> list[dict]:
    """The game's NDH instances (one per answer), in the public NDH layout."""
    out, turns = [], []
    for inst, (pos, steps, question, answer, heading) in enumerate(game.exchanges):
        turns = turns + [{"nav_idx": pos, "role": "navigator", "message": question},
                         {"nav_idx": pos, "role": "oracle", "message": answer}]
        out.append({"game_idx": game_idx, "inst_idx": inst, "scan": game.scan, "target": game.target,
                    "start_pano": {"heading": heading, "elevation": 0.0, "pano": game.path[pos]},
                    "end_panos": list(game.end_panos), "dialog_history": list(turns),
                    "nav_history": list(game.path[: pos + 1]),
                    "planner_path": list(game.path[pos: pos + steps + 1]),
                    "player_path": list(game.path[pos:])})
    return out



def house_seed(world_seed: int, index: int, salt: int = 0) -> int:
    """A seed per (world seed, house index): the dialog games are reproducible on their own."""
    return int(np.random.SeedSequence([int(world_seed), int(index), 4243, int(salt)]).generate_state(1)[0])


def _world_meta(root: Path) -> dict:
    path = root / "world.json"
    if not path.is_file():
        raise DataError(f"{root} is not an embedded world (no world.json)")
    return json.loads(path.read_text())


def generate_games(world_dir: str | Path, cfg: DialogConfig | None = None, salt: int = 0,
                   ) -> dict[str, list[Game]]:
    """Games per split for the world in ``world_dir`` (seed and houses from its world.json). ``salt`` != 0
    draws other games (extra training data) with the same val_seen pairs held out."""
    cfg = cfg or DialogConfig()
    root = Path(world_dir)
    meta = _world_meta(root)
    train, unseen = list(meta["splits"]["train"]), list(meta["splits"]["val_unseen"])
    out: dict[str, list[Game]] = {s: [] for s in SPLITS}
    for i, scan in enumerate(train + unseen):
        house, nav, graph = load_house_nav(root, scan)
        cands = candidate_games(nav, graph, cfg)
        plan = ([("val_seen", cfg.val_seen_per_house), ("train", cfg.train_per_house)] if scan in train
                else [("val_unseen", cfg.val_unseen_per_house)])
        rng = np.random.default_rng(house_seed(meta["seed"], i))
        used: set = set()
        for split, count in plan:
            if salt and split != "val_seen":  # other games, still none of val_seen's (start, room) pairs
                rng = np.random.default_rng(house_seed(meta["seed"], i, salt))
            for start, room, path in spread_sample(cands, count, rng, used):
                used.add((start, room))
                out[split].append(play_game(house, nav, start, room, path, cfg, rng))
    return out


def write_ndh(world_dir: str | Path, cfg: DialogConfig | None = None) -> dict[str, int]:
    """``avln world tasks --kind cvdn``: ``<world>/cvdn/NDH_<split>.json`` (atomically); instances per split.
    Game indices are unique across splits."""
    root = Path(world_dir)
    games = generate_games(root, cfg)
    folder = root / "cvdn"
    folder.mkdir(parents=True, exist_ok=True)
    counts, game_idx = {}, 0
    for split, gs in games.items():
        rows = []
        for g in gs:
            rows += ndh_instances(g, game_idx)
            game_idx += 1
        atomic_write_text(folder / f"NDH_{split}.json", json.dumps(rows, indent=1) + "\n")
        counts[split] = len(rows)
    return counts


def generated_ndh_items(world_dir: str | Path, games_per_house: int, salt: int, all_houses: bool = False,
                        tag: bool = False, held_out_world: str | Path | None = None) -> list:
    """Extra NDH training items (NavItems): ``games_per_house`` other games (drawn with ``salt``) in every train
    house, none of val_seen's (start, room) pairs; with ``all_houses`` in the held-out houses too (an extra
    training world, whose houses are all training houses). ``tag`` renames scans ``<scan>@<tag>`` as the R2R
    recipe renames an extra world's, refused if the world holds a house of ``held_out_world``."""
    from dataclasses import replace

    from ..datasets import _parse_cvdn

    if games_per_house <= 0:
        return []
    if not salt:
        raise ValueError("salt 0 would redraw the world's own games")
    rename = (lambda s: s)
    if tag:
        from ..agent.augment import tagged_scan, world_tag
        from ..agent.data import check_no_held_out_houses

        if held_out_world is not None:
            check_no_held_out_houses(held_out_world, world_dir, "--agent-world")
        t = world_tag(world_dir)
        rename = (lambda s, t=t: tagged_scan(s, t))
    cfg = DialogConfig(train_per_house=games_per_house, val_unseen_per_house=games_per_house if all_houses else 0)
    games = generate_games(world_dir, cfg, salt=salt)
    items = []
    for gi, game in enumerate(games["train"] + games["val_unseen"]):
        for raw in ndh_instances(game, gi):
            (it,) = _parse_cvdn(raw, "train_aug")
            items.append(replace(it, scan=rename(it.scan), instr_id=f"aug{salt}_{rename(it.scan)}_{it.instr_id}"))
    return items
