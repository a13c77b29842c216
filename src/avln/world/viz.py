"""Pictures for humans: the 3x12 panorama montage and a top-down map with the graph and a path."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import NUM_HEADINGS
from .furniture import COLOURS, ROOM_TYPES
from .house import House

_ROOM_TINT = {t: c for t, c in zip(ROOM_TYPES, ("#f4e3c1", "#cfe8d5", "#d8d4f0", "#c9e4f2", "#eeeeee", "#f2d6d6", "#efe1f5"))}


def panorama_montage(pano: np.ndarray, gap: int = 2) -> np.ndarray:
    """(36, H, W, 3) views -> one image of 3 rows x 12 columns; top row = +30 degrees, columns heading 0..330."""
    n, h, w, _ = pano.shape
    out = np.full((3 * h + 2 * gap, NUM_HEADINGS * w + (NUM_HEADINGS - 1) * gap, 3), 255, np.uint8)
    for r, row in enumerate((2, 1, 0)):
        for c in range(NUM_HEADINGS):
            out[r * (h + gap): r * (h + gap) + h, c * (w + gap): c * (w + gap) + w] = pano[row * NUM_HEADINGS + c]
    return out


def save_png(img: np.ndarray, path: str | Path) -> None:
    import matplotlib.pyplot as plt

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(str(path), img)


def _draw_house(ax, house: House, labels: bool = True) -> None:
    """Rooms (tinted by type), walls and furniture onto ``ax``, in metres."""
    from matplotlib.patches import Rectangle

    from .house import wall_boxes

    for r in house.rooms:
        ax.add_patch(Rectangle((r.x0, r.y0), r.x1 - r.x0, r.y1 - r.y0, color=_ROOM_TINT[r.type], zorder=0))
        ax.text(r.x0 + 0.1, r.y1 - 0.1, f"{r.type}\n{r.floor.kind}/{r.wall.kind}" if labels else r.type, va="top",
                fontsize=7, color="#555")
    for _, _, bx0, by0, bx1, by1, z0, _ in wall_boxes(house):
        if z0 < 0.5:
            ax.add_patch(Rectangle((bx0, by0), bx1 - bx0, by1 - by0, color="#333", zorder=1))
    for o in house.objects:
        fx0, fy0, fx1, fy1 = o.footprint()
        ax.add_patch(Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, color=COLOURS[o.colour], ec="k", lw=0.5, zorder=2))
        if labels:
            ax.text((fx0 + fx1) / 2, (fy0 + fy1) / 2, o.category, fontsize=5, ha="center", va="center", zorder=3)


#: margin (metres) a house plan leaves around the house's bounds
PLAN_MARGIN = 0.3


def draw_house_plan(house: House, out: str | Path, px_per_m: float = 48.0) -> tuple[float, float, float, float]:
    """The house alone (rooms, walls, furniture; no graph, axes or title) on an image that spans exactly
    its bounds plus :data:`PLAN_MARGIN`, so a page can draw trajectories over it in metres; returns that
    extent (x0, y0, x1, y1)."""
    from matplotlib.figure import Figure

    x0, y0, x1, y1 = house.bounds
    ext = (x0 - PLAN_MARGIN, y0 - PLAN_MARGIN, x1 + PLAN_MARGIN, y1 + PLAN_MARGIN)
    dpi = 100.0
    fig = Figure(figsize=((ext[2] - ext[0]) * px_per_m / dpi, (ext[3] - ext[1]) * px_per_m / dpi), dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    _draw_house(ax, house, labels=False)
    ax.set_xlim(ext[0], ext[2])
    ax.set_ylim(ext[1], ext[3])
    ax.set_axis_off()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(out), dpi=dpi)
    return ext


def draw_map(house: House, positions: dict[str, np.ndarray], edges: Sequence[tuple[str, str]],
             path: Sequence[str] = (), out: str | Path = "map.png", title: str = "") -> None:
    """Top-down map: rooms (tinted by type, labelled), walls, furniture, graph and an optional path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, y0, x1, y1 = house.bounds
    fig, ax = plt.subplots(figsize=(max(4.0, (x1 - x0) * 0.9), max(4.0, (y1 - y0) * 0.9)))
    _draw_house(ax, house)
    for a, b in edges:
        pa, pb = positions[a], positions[b]
        ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color="#3a7bd5", lw=0.8, zorder=4)
    pts = np.array([positions[v][:2] for v in positions]) if positions else np.zeros((0, 2))
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], s=10, color="#3a7bd5", zorder=5)
    if path:
        pp = np.array([positions[v][:2] for v in path])
        ax.plot(pp[:, 0], pp[:, 1], color="#e02020", lw=2.5, zorder=6)
        ax.scatter(pp[:1, 0], pp[:1, 1], s=60, color="#20a020", zorder=7, label="start")
        ax.scatter(pp[-1:, 0], pp[-1:, 1], s=80, marker="*", color="#e02020", zorder=7, label="goal")
        ax.legend(loc="lower right", fontsize=7)
    ax.set_xlim(x0 - 0.3, x1 + 0.3)
    ax.set_ylim(y0 - 0.3, y1 + 0.3)
    ax.set_aspect("equal")
    ax.set_title(title or house.scan, fontsize=9)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(out), dpi=110)
    plt.close(fig)
