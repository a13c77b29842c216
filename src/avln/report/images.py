"""The page's pictures, written beside it: one thumbnail sprite per viewpoint (its 36 views as the 12 x 3
grid the page draws, shared by every method and episode that observed it) and one plan per house of the
embedded world. Browsers load ``<img>`` and CSS backgrounds from ``file://`` (unlike ``fetch``), so the page
needs no server."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..geometry import NUM_HEADINGS, NUM_VIEWS

#: side of one view's thumbnail in the sprite (pixels)
THUMB = 40
JPEG_QUALITY = 72


def sprite(pano: np.ndarray, size: int = THUMB) -> "PIL.Image.Image":  # noqa: F821
    """(36, H, W, 3) uint8 views -> one (3 size, 12 size) image: top row the +30 degree views (24..35),
    bottom row the -30 degree ones (0..11), columns heading 0..330 degrees, as the page's grid."""
    from PIL import Image

    if pano.ndim != 4 or pano.shape[0] != NUM_VIEWS or pano.shape[-1] != 3:
        raise ValueError(f"expected (36, H, W, 3) views, got {pano.shape}")
    out = Image.new("RGB", (NUM_HEADINGS * size, 3 * size))
    for v in range(NUM_VIEWS):
        row, col = 2 - v // NUM_HEADINGS, v % NUM_HEADINGS
        img = Image.fromarray(np.ascontiguousarray(pano[v])).resize((size, size), Image.BILINEAR)
        out.paste(img, (col * size, row * size))
    return out


def write_sprites(panorama: Callable[[str, str], np.ndarray], wanted: Iterable[tuple[str, str, str]],
                  size: int = THUMB) -> int:
    """Write ``panorama(scan, viewpoint)``'s sprite to each ``(scan, viewpoint, path)`` in ``wanted``;
    returns how many were written."""
    n = 0
    for scan, vp, path in wanted:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        sprite(np.asarray(panorama(scan, vp)), size).save(out, "JPEG", quality=JPEG_QUALITY, optimize=True)
        n += 1
    return n


def write_plan(world: Path, scan: str, out: Path) -> list[float] | None:
    """The house plan of ``scan`` from the embedded world's ``houses/<scan>.json`` (its renderer,
    :func:`avln.world.viz.draw_house_plan`); returns its extent in metres, None where the world has no
    house file for the scan (another dataset: the page draws the graph's node positions alone)."""
    house_file = world / "houses" / f"{scan}.json"
    if not house_file.is_file():
        return None
    from ..world.house import load_house
    from ..world.viz import draw_house_plan

    return [round(float(v), 3) for v in draw_house_plan(load_house(house_file), out)]
