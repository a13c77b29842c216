"""Furniture catalogue: object categories, the rooms they appear in, their sizes and primitive parts.

Each object is a few MuJoCo primitives in a local frame whose front faces local +y and whose back sits at
local -d/2 (against a wall when placed along one); the object's colour names its most visible part, which is
what instructions refer to ("the red sofa").
"""

from __future__ import annotations

from dataclasses import dataclass

ROOM_TYPES = ("living room", "kitchen", "bedroom", "bathroom", "hallway", "office", "dining room")

OBJECT_CATEGORIES = (
    "sofa", "armchair", "bed", "table", "chair", "desk", "lamp", "plant", "fridge", "stove",
    "counter", "tv", "bookshelf", "wardrobe", "toilet", "bathtub", "sink", "bench", "painting", "cabinet",
)

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.14, 0.12),
    "blue": (0.16, 0.32, 0.78),
    "green": (0.18, 0.58, 0.24),
    "yellow": (0.92, 0.8, 0.18),
    "orange": (0.93, 0.5, 0.1),
    "purple": (0.5, 0.24, 0.62),
    "pink": (0.92, 0.56, 0.66),
    "white": (0.93, 0.93, 0.9),
    "black": (0.09, 0.09, 0.1),
    "grey": (0.5, 0.5, 0.53),
    "brown": (0.45, 0.29, 0.16),
    "teal": (0.08, 0.55, 0.56),
}


@dataclass(frozen=True)
class Kind:
    """How one category is sized, coloured and placed."""

    width: tuple[float, float]  # along local x (m)
    depth: tuple[float, float]  # along local y (m)
    height: tuple[float, float]
    colours: tuple[str, ...]
    placement: str  # "wall": back against a wall, "centre": free-standing, "onwall": hung on a wall


_ALL = tuple(COLOURS)
_BRIGHT = ("red", "blue", "green", "yellow", "orange", "purple", "pink", "teal")
_WOODY = ("brown", "white", "black", "grey", "red", "blue")

KINDS: dict[str, Kind] = {
    "sofa": Kind((1.6, 2.2), (0.8, 0.95), (0.8, 0.9), _BRIGHT + ("grey", "brown"), "wall"),
    "armchair": Kind((0.8, 0.95), (0.8, 0.9), (0.8, 0.9), _BRIGHT + ("grey", "brown"), "wall"),
    "bed": Kind((1.4, 1.7), (1.9, 2.1), (0.9, 1.0), _BRIGHT + ("white", "grey"), "wall"),
    "table": Kind((1.0, 1.6), (0.7, 1.0), (0.72, 0.76), _WOODY, "centre"),
    "chair": Kind((0.45, 0.5), (0.45, 0.5), (0.9, 0.95), _ALL, "wall"),
    "desk": Kind((1.1, 1.5), (0.6, 0.7), (0.74, 0.76), _WOODY, "wall"),
    "lamp": Kind((0.35, 0.4), (0.35, 0.4), (1.45, 1.7), _BRIGHT + ("white", "black"), "wall"),
    "plant": Kind((0.45, 0.6), (0.45, 0.6), (0.9, 1.4), _BRIGHT + ("white", "black", "brown"), "wall"),
    "fridge": Kind((0.7, 0.8), (0.65, 0.7), (1.75, 1.9), ("white", "grey", "black", "red", "blue"), "wall"),
    "stove": Kind((0.6, 0.7), (0.6, 0.62), (0.9, 0.92), ("white", "grey", "black"), "wall"),
    "counter": Kind((1.3, 2.0), (0.6, 0.62), (0.9, 0.92), _WOODY + ("green", "yellow"), "wall"),
    "tv": Kind((1.1, 1.5), (0.4, 0.45), (1.05, 1.2), ("black", "white", "brown", "grey", "red"), "wall"),
    "bookshelf": Kind((0.8, 1.2), (0.35, 0.4), (1.7, 1.9), _WOODY, "wall"),
    "wardrobe": Kind((1.0, 1.5), (0.6, 0.62), (1.95, 2.05), _WOODY + ("yellow", "green"), "wall"),
    "toilet": Kind((0.45, 0.5), (0.65, 0.7), (0.75, 0.8), ("white",), "wall"),
    "bathtub": Kind((0.75, 0.8), (1.6, 1.7), (0.55, 0.6), ("white", "blue", "pink", "yellow"), "wall"),
    "sink": Kind((0.6, 0.8), (0.5, 0.55), (0.85, 0.9), ("white", "blue", "brown", "grey"), "wall"),
    "bench": Kind((1.1, 1.4), (0.4, 0.45), (0.45, 0.5), _WOODY, "wall"),
    "painting": Kind((0.6, 1.1), (0.04, 0.04), (0.5, 0.8), _BRIGHT, "onwall"),
    "cabinet": Kind((0.8, 1.2), (0.45, 0.5), (0.85, 1.2), _WOODY + ("green", "yellow", "teal"), "wall"),
}

#: (required, optional) categories per room type.
ROOM_FURNITURE: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "living room": (("sofa", "tv"), ("armchair", "table", "lamp", "plant", "bookshelf", "painting", "cabinet")),
    "kitchen": (("fridge", "stove", "counter"), ("table", "plant", "cabinet", "sink", "painting")),
    "bedroom": (("bed",), ("wardrobe", "lamp", "desk", "plant", "painting", "cabinet", "chair")),
    "bathroom": (("toilet", "sink"), ("bathtub", "plant", "cabinet", "painting")),
    "hallway": (("painting",), ("plant", "painting", "lamp", "bench")),
    "office": (("desk", "chair"), ("bookshelf", "lamp", "plant", "cabinet", "painting")),
    "dining room": (("table",), ("cabinet", "plant", "lamp", "painting", "chair", "bookshelf")),
}

Part = tuple[str, tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
# (geom type, half sizes (or radius, half-height, _) , local centre, rgb)


def _box(hx: float, hy: float, hz: float, x: float, y: float, z: float, rgb) -> Part:
    return ("box", (hx, hy, hz), (x, y, z), tuple(rgb))


def _cyl(r: float, hz: float, x: float, y: float, z: float, rgb) -> Part:
    return ("cylinder", (r, hz, 0.0), (x, y, z), tuple(rgb))


def _shade(rgb, f: float) -> tuple[float, float, float]:
    return tuple(min(1.0, max(0.0, c * f)) for c in rgb)


def parts(category: str, w: float, d: float, h: float, colour: str, accent: int = 0) -> list[Part]:
    """Primitive parts of one object in its local frame (z = 0 on the floor, front towards +y)."""
    c = COLOURS[colour]
    dark = _shade(c, 0.6)
    wood = (0.42, 0.28, 0.16)
    white = COLOURS["white"]
    black = COLOURS["black"]
    steel = (0.7, 0.7, 0.72)
    x, y = w / 2, d / 2
    if category in ("sofa", "armchair"):
        arm = 0.14
        return [
            _box(x, y, 0.22, 0, 0, 0.22, c),
            _box(x, 0.1, h / 2, 0, -y + 0.1, h / 2, dark),
            _box(arm / 2, y, 0.3, -x + arm / 2, 0, 0.3, dark),
            _box(arm / 2, y, 0.3, x - arm / 2, 0, 0.3, dark),
        ]
    if category == "bed":
        return [
            _box(x, y, 0.18, 0, 0, 0.18, wood),
            _box(x - 0.03, y - 0.12, 0.1, 0, 0.05, 0.45, c),
            _box(x * 0.7, 0.15, 0.06, 0, -y + 0.3, 0.6, white),
            _box(x, 0.05, h / 2, 0, -y + 0.05, h / 2, dark),
        ]
    if category in ("table", "desk"):
        parts_ = [_box(x, y, 0.025, 0, 0, h - 0.025, c)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts_.append(_box(0.03, 0.03, (h - 0.05) / 2, sx * (x - 0.06), sy * (y - 0.06), (h - 0.05) / 2, dark))
        if category == "desk":
            parts_.append(_box(0.22, 0.02, 0.16, 0, -y + 0.1, h + 0.18, black))  # monitor
        return parts_
    if category == "chair":
        return [
            _box(x, y, 0.03, 0, 0, 0.45, c),
            _box(x, 0.03, (h - 0.48) / 2, 0, -y + 0.03, 0.48 + (h - 0.48) / 2, c),
        ] + [_box(0.02, 0.02, 0.21, sx * (x - 0.03), sy * (y - 0.03), 0.21, dark) for sx in (-1, 1) for sy in (-1, 1)]
    if category == "lamp":
        return [
            _cyl(x * 0.7, 0.02, 0, 0, 0.02, black),
            _cyl(0.02, (h - 0.3) / 2, 0, 0, (h - 0.3) / 2, steel),
            _cyl(x, 0.15, 0, 0, h - 0.15, c),
        ]
    if category == "plant":
        leaf = (0.13, 0.45, 0.15) if accent % 2 == 0 else (0.25, 0.55, 0.12)
        return [
            _cyl(x * 0.6, 0.18, 0, 0, 0.18, c),
            ("sphere", (x, 0, 0), (0, 0, h - x), leaf),
            ("sphere", (x * 0.7, 0, 0), (x * 0.3, 0.05, h - 1.6 * x), _shade(leaf, 0.8)),
        ]
    if category == "fridge":
        return [_box(x, y, h / 2, 0, 0, h / 2, c), _box(0.02, 0.02, 0.3, x - 0.1, y + 0.02, h * 0.6, steel),
                _box(x, 0.005, 0.01, 0, y + 0.005, h * 0.35, dark)]
    if category == "stove":
        return [_box(x, y, h / 2 - 0.02, 0, 0, h / 2 - 0.02, c), _box(x, y, 0.02, 0, 0, h - 0.02, black),
                _box(x * 0.8, 0.005, 0.12, 0, y + 0.005, h * 0.45, black)]
    if category == "counter":
        return [_box(x, y, h / 2 - 0.02, 0, 0, h / 2 - 0.02, c), _box(x + 0.01, y + 0.02, 0.02, 0, 0.01, h - 0.02, (0.8, 0.8, 0.78))]
    if category == "tv":
        stand_h = 0.5
        return [_box(x, y, stand_h / 2, 0, 0, stand_h / 2, c),
                _box(x * 0.9, 0.03, (h - stand_h - 0.05) / 2, 0, -y + 0.1, stand_h + 0.05 + (h - stand_h - 0.05) / 2, black),
                _box(x * 0.84, 0.005, (h - stand_h - 0.05) / 2 - 0.04, 0, -y + 0.135, stand_h + 0.05 + (h - stand_h - 0.05) / 2, (0.1, 0.12, 0.22))]
    if category == "bookshelf":
        ps = [_box(x, 0.02, h / 2, 0, -y + 0.02, h / 2, dark), _box(0.02, y, h / 2, -x + 0.02, 0, h / 2, c),
              _box(0.02, y, h / 2, x - 0.02, 0, h / 2, c)]
        book_cols = [COLOURS[k] for k in ("red", "blue", "yellow", "green", "white")]
        for i in range(4):
            z = 0.05 + i * (h - 0.1) / 4
            ps.append(_box(x, y, 0.015, 0, 0, z, c))
            ps.append(_box(x * 0.8, y * 0.7, 0.12, 0, 0, z + 0.135, book_cols[(i + accent) % 5]))
        return ps
    if category == "wardrobe":
        return [_box(x, y, h / 2, 0, 0, h / 2, c), _box(0.01, 0.005, h / 2 - 0.05, 0, y + 0.005, h / 2, dark),
                _box(0.015, 0.02, 0.1, -0.06, y + 0.02, h * 0.55, steel), _box(0.015, 0.02, 0.1, 0.06, y + 0.02, h * 0.55, steel)]
    if category == "toilet":
        return [_box(0.18, 0.22, 0.2, 0, 0.08, 0.2, white), _box(x, 0.1, 0.2, 0, -y + 0.1, 0.55, white),
                _cyl(0.2, 0.03, 0, 0.12, 0.42, (0.85, 0.85, 0.85))]
    if category == "bathtub":
        return [_box(x, y, h / 2, 0, 0, h / 2, c), _box(x - 0.08, y - 0.08, 0.01, 0, 0, h + 0.001, (0.75, 0.85, 0.95))]
    if category == "sink":
        return [_box(x, y, (h - 0.1) / 2, 0, 0, (h - 0.1) / 2, c), _box(x, y, 0.05, 0, 0, h - 0.05, white),
                _cyl(0.03, 0.12, 0, -y + 0.08, h + 0.12, steel), _box(x * 0.6, 0.02, 0.3, 0, -y + 0.02, h + 0.5, (0.75, 0.85, 0.9))]
    if category == "bench":
        return [_box(x, y, 0.03, 0, 0, h - 0.03, c), _box(0.03, y, (h - 0.06) / 2, -x + 0.05, 0, (h - 0.06) / 2, dark),
                _box(0.03, y, (h - 0.06) / 2, x - 0.05, 0, (h - 0.06) / 2, dark)]
    if category == "painting":
        second = COLOURS[_BRIGHT[(accent + 3) % len(_BRIGHT)]]
        return [_box(x, y, h / 2, 0, 0, 0, (0.3, 0.2, 0.1)), _box(x - 0.05, 0.005, h / 2 - 0.05, 0, y, 0, c),
                _box(x * 0.35, 0.006, h * 0.2, x * 0.2, y + 0.001, h * 0.05, second)]
    if category == "cabinet":
        return [_box(x, y, h / 2, 0, 0, h / 2, c), _box(0.005, 0.005, h / 2 - 0.04, 0, y + 0.004, h / 2, dark),
                _box(x - 0.02, 0.005, 0.01, 0, y + 0.004, h - 0.15, dark)]
    raise ValueError(f"unknown object category {category!r}")
