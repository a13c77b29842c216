"""Procedural surface textures (brick, wood, tile, carpet, plaster, wallpaper, stone, parquet).

Textures are generated in code from a seed so the embedded world needs no image assets; each texture is a
small RGB array that MuJoCo tiles in world units (``texuniform``), and is handed to MuJoCo as in-memory PNG.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

#: Texture kinds and the words instructions use for a floor / wall made of them.
FLOOR_KINDS = ("wood", "tile", "carpet", "stone", "parquet")
WALL_KINDS = ("brick", "plaster", "wallpaper", "tile", "wood", "stone")
FLOOR_WORDS = {
    "wood": "wooden floor",
    "tile": "tiled floor",
    "carpet": "carpeted floor",
    "stone": "stone floor",
    "parquet": "parquet floor",
}
FLOOR_ADJECTIVES = {"wood": "wood-floored", "tile": "tiled", "carpet": "carpeted", "stone": "stone-floored",
                    "parquet": "parquet-floored"}
WALL_WORDS = {
    "brick": "brick walls",
    "plaster": "plain walls",
    "wallpaper": "striped wallpaper",
    "tile": "tiled walls",
    "wood": "wood-panelled walls",
    "stone": "stone walls",
}

#: Metres covered by one texture image (MuJoCo repeats it 1/size times per metre).
TEXTURE_METRES = {"brick": 1.0, "wood": 1.2, "tile": 0.8, "carpet": 1.0, "plaster": 2.0, "wallpaper": 1.0,
                  "stone": 1.2, "parquet": 1.0}


@dataclass(frozen=True)
class TextureSpec:
    """What is needed to regenerate a texture: kind, two base colours (0..1 RGB) and a seed."""

    kind: str
    color1: tuple[float, float, float]
    color2: tuple[float, float, float]
    seed: int

    def to_json(self) -> dict:
        return {"kind": self.kind, "color1": list(self.color1), "color2": list(self.color2), "seed": self.seed}

    @staticmethod
    def from_json(d: dict) -> "TextureSpec":
        return TextureSpec(d["kind"], tuple(d["color1"]), tuple(d["color2"]), int(d["seed"]))


def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] (bilinear upsampling of a random grid), tileable."""
    grid = rng.random((cells, cells))
    grid = np.concatenate([grid, grid[:1]], 0)
    grid = np.concatenate([grid, grid[:, :1]], 1)
    t = np.linspace(0, cells, size, endpoint=False)
    i = t.astype(int)
    f = t - i
    f = f * f * (3 - 2 * f)
    a = grid[i][:, i] * (1 - f)[None, :] + grid[i][:, i + 1] * f[None, :]
    b = grid[i + 1][:, i] * (1 - f)[None, :] + grid[i + 1][:, i + 1] * f[None, :]
    return a * (1 - f)[:, None] + b * f[:, None]


def generate(spec: TextureSpec, size: int = 64) -> np.ndarray:
    """RGB uint8 image (size, size, 3) of the texture."""
    rng = np.random.default_rng(spec.seed)
    c1 = np.asarray(spec.color1, np.float64)
    c2 = np.asarray(spec.color2, np.float64)
    yy, xx = np.mgrid[0:size, 0:size] / size
    k = spec.kind
    if k == "brick":
        rows = 8
        row = np.floor(yy * rows).astype(int)
        shift = (row % 2) * 0.125
        col = np.floor((xx + shift) * 4).astype(int)
        jitter = rng.uniform(0.8, 1.15, (rows, 6))[row, col % 6]
        img = c1[None, None] * jitter[..., None]
        mortar = ((yy * rows) % 1 < 0.14) | (((xx + shift) * 4) % 1 < 0.06)
        img[mortar] = c2
    elif k in ("wood", "parquet"):
        planks = 5 if k == "wood" else 4
        p = np.floor(xx * planks).astype(int)
        offs = rng.random(planks)
        grain = 0.5 + 0.5 * np.sin((yy * 9 + offs[p] * 7 + 0.35 * _noise(rng, size, 4)) * 2 * np.pi * 1.5)
        tone = rng.uniform(0.85, 1.1, planks)[p]
        img = (c1[None, None] * (1 - 0.35 * grain[..., None]) + c2[None, None] * 0.35 * grain[..., None])
        img = img * tone[..., None]
        if k == "parquet":
            block = (np.floor(yy * 4).astype(int) + p) % 2 == 0
            img[block] = img[block] * 0.82
        img[(xx * planks) % 1 < 0.04] *= 0.55
    elif k == "tile":
        n = 4
        cell = (np.floor(xx * n) + np.floor(yy * n)).astype(int) % 2
        img = np.where(cell[..., None] == 0, c1[None, None], c1[None, None] * 0.88 + c2[None, None] * 0.12)
        img = img * (0.96 + 0.06 * _noise(rng, size, 8))[..., None]
        grout = ((xx * n) % 1 < 0.06) | ((yy * n) % 1 < 0.06)
        img[grout] = c2
    elif k == "carpet":
        speck = rng.random((size, size))
        img = c1[None, None] * (0.8 + 0.3 * speck[..., None]) + 0.15 * (c2 - c1)[None, None] * _noise(rng, size, 4)[..., None]
    elif k == "plaster":
        n = _noise(rng, size, 4) * 0.6 + _noise(rng, size, 16) * 0.4
        img = c1[None, None] * (0.9 + 0.15 * n[..., None])
    elif k == "wallpaper":
        stripes = (np.floor(xx * 6) % 2).astype(bool)
        img = np.where(stripes[..., None], c1[None, None], c2[None, None])
        dots = ((xx * 12) % 1 - 0.5) ** 2 + ((yy * 12) % 1 - 0.5) ** 2 < 0.04
        img[dots & ~stripes] = c1 * 0.85
    elif k == "stone":
        n = _noise(rng, size, 6)
        slabs = (np.floor(xx * 3) + 2 * np.floor(yy * 3)).astype(int)
        tone = rng.uniform(0.8, 1.15, 9)[slabs % 9]
        img = (c1[None, None] * (1 - n[..., None]) + c2[None, None] * n[..., None]) * tone[..., None]
        img[((xx * 3) % 1 < 0.03) | ((yy * 3) % 1 < 0.03)] *= 0.5
    else:
        raise ValueError(f"unknown texture kind {k!r}")
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def png_bytes(img: np.ndarray) -> bytes:
    """Encode an RGB uint8 image as PNG (MuJoCo reads textures from in-memory PNG assets)."""
    h, w, c = img.shape
    if c != 3 or img.dtype != np.uint8:
        raise ValueError("png_bytes expects an (H, W, 3) uint8 image")
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
