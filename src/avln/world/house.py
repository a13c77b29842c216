"""Procedural house layouts: rooms from a seed, doorways between them, textures and furniture.

A house is a rectangle split into axis-aligned rooms (optionally with a hallway strip), so walls are
axis-aligned boxes and the floor plan is easy to rasterise for the continuous environment. The layout is
plain data (JSON-serialisable) so the renderer, the navigation graph, the instructions and the continuous
environment all work from the same description.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from .furniture import KINDS, ROOM_FURNITURE
from .textures import WALL_KINDS, TextureSpec

WALL_HEIGHT = 2.6
WALL_THICKNESS = 0.05  # each room's wall skin; two skins back to back make a 10 cm wall
DOOR_HEIGHT = 2.1

_FLOOR_PREF = {
    "living room": ("wood", "parquet", "carpet", "stone"),
    "kitchen": ("tile", "stone", "wood"),
    "bedroom": ("carpet", "wood", "parquet"),
    "bathroom": ("tile", "stone"),
    "hallway": ("wood", "stone", "tile", "parquet"),
    "office": ("carpet", "wood", "parquet"),
    "dining room": ("wood", "parquet", "tile", "stone"),
}
_WALL_PREF = {
    "bathroom": ("tile", "plaster", "stone"),
    "kitchen": ("tile", "brick", "plaster"),
}
_FLOOR_COLOURS = {
    "wood": [((0.55, 0.36, 0.2), (0.35, 0.22, 0.12)), ((0.75, 0.58, 0.38), (0.5, 0.36, 0.22)), ((0.35, 0.22, 0.14), (0.2, 0.12, 0.08))],
    "parquet": [((0.68, 0.48, 0.28), (0.45, 0.3, 0.16)), ((0.8, 0.66, 0.46), (0.6, 0.46, 0.3))],
    "tile": [((0.9, 0.9, 0.88), (0.55, 0.55, 0.55)), ((0.3, 0.3, 0.32), (0.8, 0.8, 0.8)), ((0.75, 0.85, 0.9), (0.4, 0.45, 0.5)),
             ((0.85, 0.75, 0.6), (0.5, 0.42, 0.35))],
    "carpet": [((0.7, 0.2, 0.2), (0.4, 0.1, 0.1)), ((0.3, 0.4, 0.65), (0.15, 0.2, 0.4)), ((0.75, 0.7, 0.6), (0.5, 0.45, 0.4)),
               ((0.35, 0.5, 0.3), (0.2, 0.3, 0.18)), ((0.5, 0.5, 0.52), (0.3, 0.3, 0.32))],
    "stone": [((0.6, 0.6, 0.58), (0.4, 0.4, 0.38)), ((0.7, 0.62, 0.5), (0.5, 0.42, 0.32))],
}
_WALL_COLOURS = {
    "brick": [((0.62, 0.26, 0.18), (0.8, 0.78, 0.72)), ((0.85, 0.82, 0.78), (0.6, 0.6, 0.58)), ((0.45, 0.42, 0.4), (0.75, 0.75, 0.72))],
    "plaster": [((0.93, 0.9, 0.82), (0, 0, 0)), ((0.8, 0.88, 0.92), (0, 0, 0)), ((0.95, 0.85, 0.75), (0, 0, 0)),
                ((0.85, 0.92, 0.8), (0, 0, 0)), ((0.9, 0.9, 0.9), (0, 0, 0))],
    "wallpaper": [((0.85, 0.75, 0.55), (0.7, 0.55, 0.35)), ((0.6, 0.75, 0.65), (0.85, 0.9, 0.85)), ((0.75, 0.55, 0.65), (0.9, 0.8, 0.85)),
                  ((0.55, 0.65, 0.85), (0.85, 0.88, 0.95))],
    "tile": [((0.95, 0.95, 0.95), (0.6, 0.6, 0.62)), ((0.55, 0.75, 0.8), (0.9, 0.9, 0.9)), ((0.85, 0.8, 0.5), (0.95, 0.95, 0.9))],
    "wood": [((0.6, 0.42, 0.26), (0.4, 0.26, 0.14)), ((0.8, 0.7, 0.55), (0.6, 0.5, 0.38))],
    "stone": [((0.65, 0.63, 0.6), (0.45, 0.43, 0.4)), ((0.72, 0.65, 0.55), (0.5, 0.45, 0.38))],
}


@dataclass
class Room:
    id: int
    type: str
    x0: float
    y0: float
    x1: float
    y1: float
    floor: TextureSpec
    wall: TextureSpec

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass
class Door:
    """An opening in the wall between rooms ``a`` and ``b``; ``axis`` is the wall's direction ('x' or 'y')."""

    a: int
    b: int
    axis: str
    x: float  # centre of the opening
    y: float
    width: float
    height: float = DOOR_HEIGHT


@dataclass
class Obj:
    """A furniture object; (x, y) is its footprint centre, yaw in multiples of 90 degrees (front direction)."""

    id: int
    category: str
    colour: str
    room: int
    x: float
    y: float
    yaw: int  # 0: front faces +y, 90: +x, 180: -y, 270: -x (clockwise like headings)
    w: float
    d: float
    h: float
    z: float = 0.0  # base height (paintings hang on the wall)
    accent: int = 0

    @property
    def name(self) -> str:
        return f"{self.colour} {self.category}"

    def footprint(self) -> tuple[float, float, float, float]:
        """Axis-aligned (x0, y0, x1, y1) of the object on the floor."""
        ex, ey = (self.w / 2, self.d / 2) if self.yaw in (0, 180) else (self.d / 2, self.w / 2)
        return (self.x - ex, self.y - ey, self.x + ex, self.y + ey)


@dataclass
class House:
    scan: str
    seed: int
    rooms: list[Room]
    doors: list[Door]
    objects: list[Obj] = field(default_factory=list)

    def room_at(self, x: float, y: float) -> Room | None:
        for r in self.rooms:
            if r.contains(x, y, 1e-6):
                return r
        return None

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (min(r.x0 for r in self.rooms), min(r.y0 for r in self.rooms),
                max(r.x1 for r in self.rooms), max(r.y1 for r in self.rooms))

    def doors_of(self, room_id: int) -> list[Door]:
        return [d for d in self.doors if room_id in (d.a, d.b)]

    def to_json(self) -> dict:
        return {
            "scan": self.scan,
            "seed": self.seed,
            "rooms": [{**{k: v for k, v in asdict(r).items() if k not in ("floor", "wall")},
                       "floor": r.floor.to_json(), "wall": r.wall.to_json()} for r in self.rooms],
            "doors": [asdict(d) for d in self.doors],
            "objects": [asdict(o) for o in self.objects],
        }

    @staticmethod
    def from_json(d: dict) -> "House":
        rooms = [Room(**{**{k: v for k, v in r.items() if k not in ("floor", "wall")},
                         "floor": TextureSpec.from_json(r["floor"]), "wall": TextureSpec.from_json(r["wall"])})
                 for r in d["rooms"]]
        return House(d["scan"], int(d["seed"]), rooms, [Door(**x) for x in d["doors"]], [Obj(**o) for o in d["objects"]])


def save_house(house: House, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(house.to_json(), indent=1))


def load_house(path: Path) -> House:
    if not path.is_file():
        raise DataError(f"no house layout {path}")
    try:
        return House.from_json(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: malformed house layout ({exc!r})") from exc


# --------------------------------------------------------------------------------------------- layout


def _split_rects(rng: np.random.Generator, w: float, d: float, n_rooms: int) -> tuple[list[list[float]], int | None]:
    """Split the footprint into rectangles; returns them and the index of a hallway strip (or None)."""
    rects: list[list[float]] = []
    hallway = None
    min_side = 2.5
    if rng.random() < 0.65 and max(w, d) >= 8.5:
        hw = rng.uniform(1.4, 1.8)
        if w >= d:  # hallway strip running along x in the middle
            yc = rng.uniform(d * 0.4, d * 0.6)
            rects = [[0, 0, w, yc - hw / 2], [0, yc - hw / 2, w, yc + hw / 2], [0, yc + hw / 2, w, d]]
        else:
            xc = rng.uniform(w * 0.4, w * 0.6)
            rects = [[0, 0, xc - hw / 2, d], [xc - hw / 2, 0, xc + hw / 2, d], [xc + hw / 2, 0, w, d]]
        hallway = 1
    else:
        rects = [[0, 0, w, d]]
    while len(rects) < n_rooms:
        order = sorted((i for i in range(len(rects)) if i != hallway),
                       key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
        done = False
        for i in order:
            x0, y0, x1, y1 = rects[i]
            along_x = (x1 - x0) >= (y1 - y0)
            length = (x1 - x0) if along_x else (y1 - y0)
            if length < 2 * min_side:
                continue
            cut = round(rng.uniform(max(min_side, 0.35 * length), min(length - min_side, 0.65 * length)), 2)
            if along_x:
                rects[i] = [x0, y0, x0 + cut, y1]
                rects.append([x0 + cut, y0, x1, y1])
            else:
                rects[i] = [x0, y0, x1, y0 + cut]
                rects.append([x0, y0 + cut, x1, y1])
            done = True
            break
        if not done:
            break
    return rects, hallway


def _assign_types(rng: np.random.Generator, rects: list[list[float]], hallway: int | None) -> list[str]:
    areas = [(r[2] - r[0]) * (r[3] - r[1]) for r in rects]
    types = [""] * len(rects)
    free = [i for i in range(len(rects)) if i != hallway]
    if hallway is not None:
        types[hallway] = "hallway"
    free.sort(key=lambda i: -areas[i])
    types[free[0]] = "living room"
    rest = free[1:]
    if rest:
        small = rest[-1]
        types[small] = "bathroom"
        rest = rest[:-1]
    rng.shuffle(rest)
    wanted = ["kitchen", "bedroom"] + list(rng.permutation(["bedroom", "office", "dining room", "bedroom"]))
    for i, t in zip(rest, wanted):
        types[i] = str(t)
    if hallway is None and len(rest) > 2 and rng.random() < 0.5:
        # a long thin room reads as a hallway even without the strip
        thin = [i for i in rest if max(rects[i][2] - rects[i][0], rects[i][3] - rects[i][1])
                >= 2.2 * min(rects[i][2] - rects[i][0], rects[i][3] - rects[i][1])]
        if thin:
            types[thin[0]] = "hallway"
    return types


def _shared_edge(a: list[float], b: list[float]) -> tuple[str, float, float, float] | None:
    """(axis, fixed coordinate, lo, hi) of the wall segment two rectangles share, if long enough."""
    eps = 1e-6
    for fa, fb in ((a[2], b[0]), (b[2], a[0])):
        if abs(fa - fb) < eps:
            lo, hi = max(a[1], b[1]), min(a[3], b[3])
            if hi - lo >= 1.3:
                return ("y", fa, lo, hi)
    for fa, fb in ((a[3], b[1]), (b[3], a[1])):
        if abs(fa - fb) < eps:
            lo, hi = max(a[0], b[0]), min(a[2], b[2])
            if hi - lo >= 1.3:
                return ("x", fa, lo, hi)
    return None


def _make_doors(rng: np.random.Generator, rects: list[list[float]], types: list[str]) -> list[Door]:
    n = len(rects)
    edges = {}
    for i in range(n):
        for j in range(i + 1, n):
            e = _shared_edge(rects[i], rects[j])
            if e:
                edges[(i, j)] = e
    # random spanning tree (hallway edges first, so hallways connect the rooms like real houses)
    order = list(edges)
    rng.shuffle(order)
    order.sort(key=lambda ij: 0 if "hallway" in (types[ij[0]], types[ij[1]]) else 1)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    for ij in order:
        ra, rb = find(ij[0]), find(ij[1])
        if ra != rb:
            parent[ra] = rb
            chosen.append(ij)
        elif rng.random() < 0.2 and "bathroom" not in (types[ij[0]], types[ij[1]]):
            chosen.append(ij)
    doors = []
    open_plan = {"living room", "dining room", "kitchen", "hallway"}
    for i, j in chosen:
        axis, fixed, lo, hi = edges[(i, j)]
        span = hi - lo
        if types[i] in open_plan and types[j] in open_plan and span >= 2.6 and rng.random() < 0.3:
            width = min(span - 0.5, rng.uniform(1.8, 2.6))
            height = WALL_HEIGHT - 0.2
        else:
            width = min(rng.uniform(0.95, 1.2), span - 0.5)
            height = DOOR_HEIGHT
        c = rng.uniform(lo + width / 2 + 0.2, max(lo + width / 2 + 0.2, hi - width / 2 - 0.2))
        x, y = (c, fixed) if axis == "x" else (fixed, c)
        doors.append(Door(i, j, axis, round(x, 3), round(y, 3), round(width, 3), round(height, 3)))
    return doors


def _pick_texture(rng: np.random.Generator, kinds, colours: dict) -> TextureSpec:
    kind = str(rng.choice(list(kinds)))
    c1, c2 = colours[kind][int(rng.integers(len(colours[kind])))]
    jitter = rng.uniform(0.9, 1.08, 3)
    c1 = tuple(round(float(min(1.0, v * j)), 3) for v, j in zip(c1, jitter))
    return TextureSpec(kind, c1, tuple(float(v) for v in c2), int(rng.integers(2**31)))


def _rect_overlap(a, b, gap: float = 0.0) -> bool:
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


def _door_zones(room: Room, doors: list[Door]) -> list[tuple[float, float, float, float]]:
    """Floor areas in front of doorways that furniture must leave free."""
    zones = []
    for d in doors:
        half = d.width / 2 + 0.25
        if d.axis == "x":
            zones.append((d.x - half, d.y - 1.1, d.x + half, d.y + 1.1))
        else:
            zones.append((d.x - 1.1, d.y - half, d.x + 1.1, d.y + half))
    return zones


def _place_objects(rng: np.random.Generator, house: House, room: Room, start_id: int,
                   used_names: set[str]) -> list[Obj]:
    required, optional = ROOM_FURNITURE[room.type]
    n_opt = int(rng.integers(1, 4)) if room.type != "hallway" else int(rng.integers(1, 3))
    wanted = list(required) + list(rng.choice(optional, size=min(n_opt, len(optional)), replace=False))
    zones = _door_zones(room, house.doors_of(room.id))
    placed: list[Obj] = []
    wall_spans: list[tuple[int, float, float]] = []  # paintings: (side, lo, hi)
    for cat in wanted:
        kind = KINDS[cat]
        options = [c for c in kind.colours if f"{c} {cat}" not in used_names] or list(kind.colours)
        colour = str(rng.choice(options))
        w, d, h = (round(float(rng.uniform(*r)), 2) for r in (kind.width, kind.depth, kind.height))
        for _ in range(40):
            side = int(rng.integers(4))  # 0: south wall (front +y), 1: west (+x), 2: north (-y), 3: east (-x)
            yaw = (0, 90, 180, 270)[side]
            inset = 0.06 + d / 2
            if kind.placement == "centre":
                if min(room.x1 - room.x0, room.y1 - room.y0) < 3.4:
                    inset = 0.06 + d / 2  # small room: table goes along a wall
                else:
                    yaw = int(rng.choice([0, 90]))
                    cx, cy = room.centre
                    x, y = cx + rng.uniform(-0.4, 0.4), cy + rng.uniform(-0.4, 0.4)
                    obj = Obj(start_id + len(placed), cat, colour, room.id, round(x, 3), round(y, 3), yaw, w, d, h)
                    fp = obj.footprint()
                    if _fits(fp, room, placed, zones):
                        placed.append(obj)
                        break
                    continue
            ex = w / 2 + 0.06
            if side in (0, 2):
                if room.x1 - room.x0 < 2 * ex:
                    continue
                x = rng.uniform(room.x0 + ex, room.x1 - ex)
                y = room.y0 + inset if side == 0 else room.y1 - inset
            else:
                if room.y1 - room.y0 < 2 * ex:
                    continue
                y = rng.uniform(room.y0 + ex, room.y1 - ex)
                x = room.x0 + inset if side == 1 else room.x1 - inset
            obj = Obj(start_id + len(placed), cat, colour, room.id, round(float(x), 3), round(float(y), 3), yaw, w, d, h,
                      accent=int(rng.integers(8)))
            fp = obj.footprint()
            if kind.placement == "onwall":
                lo, hi = (fp[0], fp[2]) if side in (0, 2) else (fp[1], fp[3])
                if any(s == side and lo < b + 0.2 and a < hi + 0.2 for s, a, b in wall_spans):
                    continue
                if any(_rect_overlap(fp, z) for z in zones):
                    continue
                obj.z = round(float(rng.uniform(1.45, 1.7)), 2)
                wall_spans.append((side, lo, hi))
                placed.append(obj)
                break
            if _fits(fp, room, [p for p in placed if p.category != "painting"], zones):
                placed.append(obj)
                if cat in ("desk", "table") and "chair" not in wanted and rng.random() < 0.7:
                    wanted.append("chair")
                break
        if placed and placed[-1].category == cat:
            used_names.add(placed[-1].name)
    return placed


def _fits(fp, room: Room, placed: list[Obj], zones) -> bool:
    if not (fp[0] >= room.x0 + 0.05 and fp[2] <= room.x1 - 0.05 and fp[1] >= room.y0 + 0.05 and fp[3] <= room.y1 - 0.05):
        return False
    if any(_rect_overlap(fp, z) for z in zones):
        return False
    return not any(_rect_overlap(fp, p.footprint(), 0.15) for p in placed if p.category != "painting")


def generate_house(scan: str, seed: int, size: tuple[float, float] = (10.0, 8.5), n_rooms: tuple[int, int] = (5, 7)) -> House:
    """Generate one house deterministically from ``seed``; ``size`` is the mean footprint (m)."""
    rng = np.random.default_rng(seed)
    w = round(float(size[0] * rng.uniform(0.85, 1.2)), 2)
    d = round(float(size[1] * rng.uniform(0.85, 1.2)), 2)
    if rng.random() < 0.5:
        w, d = d, w
    n = int(rng.integers(n_rooms[0], n_rooms[1] + 1))
    rects, hallway = _split_rects(rng, w, d, n)
    types = _assign_types(rng, rects, hallway)
    doors = _make_doors(rng, rects, types)
    rooms = []
    for i, (r, t) in enumerate(zip(rects, types)):
        floor = _pick_texture(rng, _FLOOR_PREF[t], _FLOOR_COLOURS)
        wall = _pick_texture(rng, _WALL_PREF.get(t, WALL_KINDS), _WALL_COLOURS)
        rooms.append(Room(i, t, round(r[0], 3), round(r[1], 3), round(r[2], 3), round(r[3], 3), floor, wall))
    house = House(scan, seed, rooms, doors)
    used: set[str] = set()
    for room in rooms:
        house.objects.extend(_place_objects(rng, house, room, len(house.objects), used))
    return house


def wall_boxes(house: House) -> list[tuple[int, str, float, float, float, float, float, float]]:
    """Wall skins of every room as (room id, axis, x0, y0, x1, y1, z0, z1) boxes, with door openings cut out.

    Each room owns the skins on its side of a wall, so every wall face shows its own room's texture and
    segmentation attributes it to that room.
    """
    t = WALL_THICKNESS
    boxes = []
    for room in house.rooms:
        sides = [
            ("x", room.y0, room.y0, room.y0 + t, room.x0, room.x1),
            ("x", room.y1, room.y1 - t, room.y1, room.x0, room.x1),
            ("y", room.x0, room.x0, room.x0 + t, room.y0, room.y1),
            ("y", room.x1, room.x1 - t, room.x1, room.y0, room.y1),
        ]
        for axis, fixed, a0, a1, lo, hi in sides:
            cuts = []
            for d in house.doors_of(room.id):
                if d.axis == axis and abs((d.y if axis == "x" else d.x) - fixed) < 1e-6:
                    c = d.x if axis == "x" else d.y
                    cuts.append((c - d.width / 2, c + d.width / 2, d.height))
            cuts.sort()
            pos = lo
            for c0, c1, dh in cuts:
                if c0 > pos + 1e-6:
                    boxes.append(_mk(room.id, axis, pos, c0, a0, a1, 0.0, WALL_HEIGHT))
                if dh < WALL_HEIGHT - 1e-6:
                    boxes.append(_mk(room.id, axis, c0, c1, a0, a1, dh, WALL_HEIGHT))
                pos = c1
            if hi > pos + 1e-6:
                boxes.append(_mk(room.id, axis, pos, hi, a0, a1, 0.0, WALL_HEIGHT))
    return boxes


def _mk(room: int, axis: str, lo: float, hi: float, a0: float, a1: float, z0: float, z1: float):
    if axis == "x":
        return (room, axis, lo, a0, hi, a1, z0, z1)
    return (room, axis, a0, lo, a1, hi, z0, z1)
