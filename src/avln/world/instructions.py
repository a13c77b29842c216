"""Natural-sounding R2R-style instructions generated from a path through a house.

The generator walks the path and collects what a follower would see: the rooms left and entered (with
floor/wall descriptions), turns at each viewpoint (left/right relative to the current heading, which is
clockwise from +y, so a positive heading change is a right turn), landmarks passed (with the side they are
on) and the goal object. Three styles (step-by-step, room-by-room, goal-first) with many phrasings per event
make the instructions vary in length and word order, so they cannot be parsed by position alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import heading_elevation, wrap_angle
from .house import House, Obj, Room
from .navgraph import NavData
from .textures import FLOOR_ADJECTIVES, FLOOR_WORDS, WALL_WORDS

SALIENCE = {"sofa": 3, "bed": 3, "fridge": 3, "tv": 3, "bathtub": 3, "bookshelf": 2, "wardrobe": 2, "table": 2,
            "desk": 2, "stove": 2, "counter": 2, "plant": 2, "lamp": 2, "armchair": 2, "painting": 1, "cabinet": 1,
            "bench": 2, "toilet": 2, "sink": 1, "chair": 1}
SINGULAR_NAMES = {"tv": "TV", "counter": "kitchen counter", "plant": "potted plant"}


def turn_word(rel: float) -> str | None:
    """'left' / 'right' / 'around' for a heading change ``rel`` (radians, positive = clockwise = right)."""
    deg = math.degrees(wrap_angle(rel))
    if abs(deg) < 50:  # lattice jitter makes small wiggles; people do not mention them
        return None
    if abs(deg) > 150:
        return "around"
    return "right" if deg > 0 else "left"


def side_word(rel: float) -> str:
    return "right" if wrap_angle(rel) > 0 else "left"


@dataclass
class PathFacts:
    rooms: list[Room]  # room of each path viewpoint (doorways take the room they lead into)
    headings: list[float]  # heading of each step
    start_turn: str | None
    turns: list[str | None]  # turn at path[k] for k = 1..n-2
    passed: list[tuple[int, Obj, str]]  # (path index, object, side)
    goal_obj: Obj | None


def obj_name(o: Obj, house: House, rng: np.random.Generator) -> str:
    base = SINGULAR_NAMES.get(o.category, o.category)
    unique = sum(p.category == o.category for p in house.objects) == 1
    if unique and rng.random() < 0.3:
        return base
    if o.category == "plant":
        return f"plant in the {o.colour} pot" if rng.random() < 0.5 else f"{o.colour} potted plant"
    return f"{o.colour} {base}"


def room_name(r: Room, rng: np.random.Generator, detail: float = 0.5) -> str:
    u = rng.random()
    if u > detail:
        return r.type
    v = rng.random()
    if v < 0.4:
        return f"{FLOOR_ADJECTIVES[r.floor.kind]} {r.type}"
    if v < 0.75:
        return f"{r.type} with {WALL_WORDS[r.wall.kind]}"
    return f"{r.type} with the {FLOOR_WORDS[r.floor.kind]}"


def path_facts(house: House, nav: NavData, path: list[int], start_heading: float) -> PathFacts:
    vps = nav.viewpoints
    rooms_by_id = {r.id: r for r in house.rooms}
    eff: list[int] = []
    for k, i in enumerate(path):
        rid = vps[i].room
        if rid < 0:
            j = next((vps[p].room for p in path[k + 1:] if vps[p].room >= 0), None)
            if j is None:
                j = next((vps[p].room for p in reversed(path[:k]) if vps[p].room >= 0), 0)
            rid = j
        eff.append(rid)
    pos = [vps[i].position for i in path]
    headings = [heading_elevation(pos[k], pos[k + 1])[0] for k in range(len(path) - 1)]
    start_turn = turn_word(headings[0] - start_heading)
    turns = [turn_word(headings[k] - headings[k - 1]) for k in range(1, len(headings))]
    goal = pos[-1]
    goal_room = eff[-1]
    goal_cands = [o for o in house.objects if o.room == goal_room and
                  math.dist((o.x, o.y), goal[:2]) < 2.3]
    goal_obj = max(goal_cands, key=lambda o: (SALIENCE[o.category] - math.dist((o.x, o.y), goal[:2]), o.id)) \
        if goal_cands else None
    passed, used = [], {goal_obj.id if goal_obj else -1}
    for k in range(1, len(path) - 1):
        p = pos[k]
        near = [o for o in house.objects if o.room == eff[k] and o.id not in used and
                math.dist((o.x, o.y), p[:2]) < 1.9]
        if not near:
            continue
        o = max(near, key=lambda o: (SALIENCE[o.category] - 0.5 * math.dist((o.x, o.y), p[:2]), o.id))
        used.add(o.id)
        h_obj = heading_elevation(p, (o.x, o.y, p[2]))[0]
        passed.append((k, o, side_word(h_obj - headings[k])))
    return PathFacts([rooms_by_id[r] for r in eff], headings, start_turn, turns, passed, goal_obj)


def _cap(s: str) -> str:
    return s[:1].upper() + s[1:]


def _pick(rng: np.random.Generator, options: list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _start(rng, turn: str | None) -> str | None:
    if turn == "around":
        return _pick(rng, ["turn around", "turn around first", "face the other way", "turn all the way around"])
    if turn:
        return _pick(rng, [f"turn {turn}", f"turn to your {turn}", f"make a {turn} turn", f"face {turn}"])
    return _pick(rng, ["walk straight ahead", "go forward", "head straight", None])


def _goal(rng, facts: PathFacts, house: House) -> str:
    room = facts.rooms[-1]
    if facts.goal_obj is not None:
        o = obj_name(facts.goal_obj, house, rng)
        return _pick(rng, [f"stop by the {o}", f"wait next to the {o}", f"stop in front of the {o}",
                           f"stop near the {o} in the {room_name(room, rng)}", f"you are done when you reach the {o}",
                           f"wait beside the {o}", f"stop when you get to the {o}"])
    return _pick(rng, [f"stop in the {room_name(room, rng)}", f"wait inside the {room_name(room, rng)}",
                       f"stop once you are in the {room_name(room, rng)}"])


def _transitions(facts: PathFacts) -> list[tuple[int, Room, Room]]:
    return [(k, facts.rooms[k - 1], facts.rooms[k]) for k in range(1, len(facts.rooms))
            if facts.rooms[k].id != facts.rooms[k - 1].id]


def step_by_step(rng: np.random.Generator, facts: PathFacts, house: House) -> str:
    clauses = []
    s = _start(rng, facts.start_turn)
    if s:
        clauses.append(s)
    trans = {k: (a, b) for k, a, b in _transitions(facts)}
    passed = {k: (o, side) for k, o, side in facts.passed}
    for k in range(1, len(facts.rooms)):
        if k in trans:
            a, b = trans[k]
            clauses.append(_pick(rng, [f"leave the {room_name(a, rng)}", f"exit the {room_name(a, rng, 0.2)}",
                                       f"go into the {room_name(b, rng)}", f"walk into the {room_name(b, rng)}",
                                       f"go through the doorway into the {room_name(b, rng)}",
                                       f"enter the {room_name(b, rng)}"]))
        if k in passed:
            o, side = passed[k]
            n = obj_name(o, house, rng)
            clauses.append(_pick(rng, [f"walk past the {n}", f"pass the {n} on your {side}", f"go past the {n}",
                                       f"continue past the {n}", f"keep the {n} on your {side}"]))
        if k - 1 < len(facts.turns) and facts.turns[k - 1] and k < len(facts.rooms) - 1:
            t = facts.turns[k - 1]
            clauses.append(f"turn {t}" if t != "around" else "turn around" if rng.random() < 0.5 else "double back")
    clauses.append(_goal(rng, facts, house))
    return _join(rng, clauses)


def room_by_room(rng: np.random.Generator, facts: PathFacts, house: House) -> str:
    clauses = []
    s = _start(rng, facts.start_turn)
    if s and rng.random() < 0.7:
        clauses.append(s)
    trans = _transitions(facts)
    if not trans:
        clauses.append(_pick(rng, [f"stay in the {room_name(facts.rooms[0], rng)}",
                                   f"walk across the {room_name(facts.rooms[0], rng)}"]))
    for k, a, b in trans:
        clauses.append(_pick(rng, [f"leave the {room_name(a, rng)} and enter the {room_name(b, rng)}",
                                   f"go from the {a.type} into the {room_name(b, rng)}",
                                   f"head into the {room_name(b, rng)}"]))
    if facts.passed and rng.random() < 0.6:
        _, o, side = facts.passed[int(rng.integers(len(facts.passed)))]
        clauses.append(f"pass the {obj_name(o, house, rng)} on your {side}")
    clauses.append(_goal(rng, facts, house))
    return _join(rng, clauses)


def goal_first(rng: np.random.Generator, facts: PathFacts, house: House) -> str:
    room = facts.rooms[-1]
    first = _pick(rng, [f"head to the {room_name(room, rng, 0.8)}", f"go to the {room_name(room, rng, 0.8)}",
                        f"make your way to the {room_name(room, rng, 0.8)}"])
    if facts.passed:
        _, o, side = facts.passed[-1] if rng.random() < 0.5 else facts.passed[0]
        first += _pick(rng, [f", passing the {obj_name(o, house, rng)} on the way",
                             f" by walking past the {obj_name(o, house, rng)}", f" past the {obj_name(o, house, rng)}"])
    clauses = []
    s = _start(rng, facts.start_turn)
    if s and facts.start_turn:
        clauses.append(s)
    clauses.append(first)
    clauses.append(_goal(rng, facts, house))
    return _join(rng, clauses)


def _join(rng: np.random.Generator, clauses: list[str]) -> str:
    out = []
    i = 0
    while i < len(clauses):
        if i + 1 < len(clauses) and rng.random() < 0.45:
            conj = _pick(rng, [" and ", ", then ", " and then ", ", "])
            out.append(_cap(clauses[i]) + conj + clauses[i + 1])
            i += 2
        else:
            out.append(_cap(clauses[i]))
            i += 1
    return ". ".join(out) + ". "


STYLES = (step_by_step, room_by_room, goal_first)


def instructions_for(house: House, nav: NavData, path: list[int], start_heading: float,
                     rng: np.random.Generator, n: int = 3) -> list[str]:
    """``n`` different instructions for ``path`` (indices into nav.viewpoints)."""
    facts = path_facts(house, nav, path, start_heading)
    order = list(rng.permutation(len(STYLES)))
    out: list[str] = []
    for k in range(n * 4):
        text = STYLES[order[k % len(STYLES)]](rng, facts, house)
        if text not in out:
            out.append(text)
        if len(out) == n:
            break
    return out


# ------------------------------------------------------------------ object goals (REVERIE- and SOON-style)
# A remote object goal is named by what a person would say to send someone there: REVERIE-style, a short
# high-level command (room, target colour and category, maybe a neighbour); SOON-style, a longer
# coarse-to-fine description (attributes, neighbours, room, region of the house). Generated text only.

#: what one may be asked to do with an object of each category (REVERIE instructions are commands)
OBJECT_VERBS: dict[str, tuple[str, ...]] = {
    "sofa": ("sit on", "tidy the cushions on", "vacuum"), "armchair": ("sit in", "move", "dust"),
    "bed": ("make", "change the sheets on", "sit on"), "table": ("wipe", "clear", "set"),
    "chair": ("push in", "sit on", "wipe"), "desk": ("tidy", "clean", "wipe"),
    "lamp": ("turn on", "switch off", "dust"), "plant": ("water", "move", "check on"),
    "fridge": ("open", "clean", "check"), "stove": ("turn off", "clean", "check"),
    "counter": ("wipe", "clean", "clear"), "tv": ("turn on", "switch off", "dust"),
    "bookshelf": ("dust", "tidy", "get a book from"), "wardrobe": ("open", "tidy", "close"),
    "toilet": ("clean", "flush", "check"), "bathtub": ("clean", "fill", "rinse"),
    "sink": ("clean", "rinse", "turn off the tap at"), "bench": ("sit on", "wipe", "move"),
    "painting": ("straighten", "look at", "dust"), "cabinet": ("open", "dust", "close"),
}
_GENERIC_VERBS = ("find", "look at", "walk up to")


def object_words(o: Obj) -> str:
    """``colour category``, with the category's everyday name (REVERIE always names the target this way)."""
    base = SINGULAR_NAMES.get(o.category, o.category)
    return f"{o.colour} {base}"


def relation(o: Obj, other: Obj) -> str:
    """A spatial word for ``o`` relative to a neighbouring object: paintings hang above, the rest stand by."""
    if o.z > 0.5 and other.z <= 0.5:
        return "above"
    if other.z > 0.5 and o.z <= 0.5:
        return "below"
    return "next to" if math.dist((o.x, o.y), (other.x, other.y)) < 1.5 else "near"


def neighbours(o: Obj, house: House, k: int = 2, radius: float = 2.5) -> list[Obj]:
    """Up to ``k`` other objects of the same room within ``radius`` metres, nearest first."""
    near = [p for p in house.objects if p.id != o.id and p.room == o.room and math.dist((o.x, o.y), (p.x, p.y)) < radius]
    return sorted(near, key=lambda p: (math.dist((o.x, o.y), (p.x, p.y)), p.id))[:k]


def _room_words(o: Obj, house: House, rng: np.random.Generator) -> str:
    room = next(r for r in house.rooms if r.id == o.room)
    same = sum(r.type == room.type for r in house.rooms)
    return room_name(room, rng, detail=0.9 if same > 1 else 0.3)


def reverie_instruction(o: Obj, house: House, rng: np.random.Generator) -> str:
    """A short high-level command for a remote object goal: room, colour and category, maybe a neighbour."""
    verb = _pick(rng, list(OBJECT_VERBS.get(o.category, ()) + _GENERIC_VERBS))
    room = _room_words(o, house, rng)
    target = f"the {object_words(o)}"
    near = neighbours(o, house, k=1)
    if near and rng.random() < 0.5:
        target += f" {relation(o, near[0])} the {object_words(near[0])}"
    form = int(rng.integers(4))
    if form == 0:
        text = f"go to the {room} and {verb} {target}"
    elif form == 1:
        text = f"{verb} {target} in the {room}"
    elif form == 2:
        text = f"in the {room}, {verb} {target}"
    else:
        text = f"please {verb} {target} that is in the {room}"
    return _cap(text) + "."


def region_words(o: Obj, house: House) -> str:
    """Where in the house the target's room lies (compass words, +y = north), or 'the middle'."""
    x0, y0, x1, y1 = house.bounds
    room = next(r for r in house.rooms if r.id == o.room)
    cx, cy = room.centre
    fx, fy = (cx - x0) / max(x1 - x0, 1e-9), (cy - y0) / max(y1 - y0, 1e-9)
    ns = "north" if fy > 0.62 else "south" if fy < 0.38 else ""
    ew = "east" if fx > 0.62 else "west" if fx < 0.38 else ""
    if not ns and not ew:
        return "the middle of the house"
    return f"the {ns + '-' + ew if ns and ew else ns or ew} side of the house"


def size_word(o: Obj) -> str | None:
    """'tall' / 'low' / 'large' / 'small' where the object stands out for its category."""
    if o.h >= 1.6:
        return "tall"
    if o.h <= 0.6 and o.category not in ("painting",):
        return "low"
    if o.w * o.d >= 2.0:
        return "large"
    if o.w * o.d <= 0.25 and o.category not in ("painting",):
        return "small"
    return None


def soon_description(o: Obj, house: House, rng: np.random.Generator) -> tuple[str, dict[str, str]]:
    """A coarse-to-fine SOON-style target description and its parts (attributes, neighbours, room,
    region): the object, what stands around it, the room it is in, and where that room is."""
    size = size_word(o)
    base = SINGULAR_NAMES.get(o.category, o.category)
    attributes = " ".join(w for w in (size, o.colour, base) if w)
    near = neighbours(o, house, k=2)
    neigh = " and ".join(f"the {object_words(p)}" for p in near)
    rel = relation(o, near[0]) if near else ""
    room = _room_words(o, house, rng)
    region = region_words(o, house)
    parts = {"attributes": attributes, "neighbours": f"{rel} {neigh}".strip(), "room": room, "region": region}
    opening = _pick(rng, [f"I am looking for a {attributes}.", f"Find the {attributes}.",
                          f"There is a {attributes} I need you to find.", f"Please go to a {attributes}."])
    sentences = [opening]
    if near:
        sentences.append(_pick(rng, [f"It is {rel} {neigh}.", f"You will see it {rel} {neigh}.",
                                     f"The {base} stands {rel} {neigh}."]))
    sentences.append(_pick(rng, [f"It is in the {room}, on {region}.", f"The {base} is in the {room} on {region}.",
                                 f"Look in the {room}; that room is on {region}."]))
    return " ".join(sentences), parts
