"""Seeded visual corruptions (RobustNav / ImageNet-C definitions) applied to raw RGB views.

The robustness study asks whether the savings of input-adaptive inference survive realistic image
damage, so corruptions act on the raw uint8 views (H,W,3) or batches (N,H,W,3) *before* the encoder
and the LSH cache, exactly where a real camera would deliver a damaged frame.

Why everything is implemented here (numpy + scipy only):
``imagecorruptions`` 1.1.2 (the packaged ImageNet-C code, last released 2020) does not import with
current setuptools (it needs ``pkg_resources``, removed in setuptools 81) and draws from numpy's global
random state, which cannot give per-(episode, step, view) streams. The five corruptions below are
therefore written from the published formulas and parameters; ``tests/test_robustness.py`` checks them
against ``imagecorruptions`` (loaded through a test-only ``pkg_resources`` stub) and against
ImageMagick's motion blur (via Wand) whenever those optional packages are installed.

Units: every parameter is applied as published, in pixels. ImageNet-C tuned them on 224-px crops, so
at the 112-px views used here a given severity removes about twice as much detail relative to the
image (a radius-6 defocus disk spans 1/19 of a 112-px view, 1/37 of a 224-px one), and spatter drops
keep their pixel size, so smaller views carry fewer drops rather than smaller ones.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, Union

import numpy as np
from scipy import ndimage
from scipy.signal import fftconvolve

from .errors import DataError
from .registry import Registry

__all__ = [
    "CORRUPTIONS",
    "DENOISERS",
    "SEVERITIES",
    "Corruption",
    "CorruptionConfig",
    "corrupt",
    "corruption_figure",
    "denoise",
    "rng_for",
    "seed_sequence",
]

SEVERITIES = (1, 2, 3, 4, 5)
#: smallest accepted view side; below this the 3x3 stencils and reflected borders degenerate.
MIN_SIDE = 8

RNG = Union[np.random.Generator, np.random.RandomState]
Key = Union[int, str]
#: a batch corruption: float images in [0, 1] (N,H,W,3), the severity's parameters, one rng per view.
CorruptionFn = Callable[[np.ndarray, Any, Sequence[RNG]], np.ndarray]


# ----------------------------------------------------------------------------- seeding

def _key_int(key: Any, what: str = "key") -> int:
    """Map a seed or key to a non-negative int; strings via a stable hash (not Python's salted hash())."""
    if isinstance(key, (bool, np.bool_)):
        raise ValueError(f"{what} must be a non-negative int or a str, got bool {key!r}")
    if isinstance(key, (int, np.integer)):
        if key < 0:
            raise ValueError(f"{what} must be non-negative, got {key}")
        return int(key)
    if isinstance(key, str):
        return int.from_bytes(hashlib.blake2b(key.encode("utf-8"), digest_size=8).digest(), "little")
    raise ValueError(f"{what} must be a non-negative int or a str, got {type(key).__name__} {key!r}")


def seed_sequence(seed: Key, *keys: Key) -> np.random.SeedSequence:
    """SeedSequence for ``seed`` spawned along ``keys``, e.g. (episode, step, view).

    Uses numpy's spawn-key mechanism, so streams for different keys are independent and a stream does
    not depend on how many other views, steps or episodes were drawn before it.
    """
    return np.random.SeedSequence(_key_int(seed, "seed"), spawn_key=tuple(_key_int(k) for k in keys))


def rng_for(seed: Key, *keys: Key) -> np.random.Generator:
    """Reproducible generator for one (seed, *keys) cell, e.g. ``rng_for(seed, episode_id, step, view)``."""
    return np.random.Generator(np.random.PCG64(seed_sequence(seed, *keys)))


# ----------------------------------------------------------------------------- validation

def _check_images(images: Any) -> np.ndarray:
    if not isinstance(images, np.ndarray):
        raise ValueError(f"images must be a numpy uint8 array (H,W,3) or (N,H,W,3), got {type(images).__name__}")
    if images.dtype != np.uint8:
        raise ValueError(f"images must have dtype uint8 (raw RGB), got {images.dtype}")
    if images.ndim not in (3, 4) or images.shape[-1] != 3:
        raise ValueError(f"images must have shape (H,W,3) or (N,H,W,3), got {images.shape}")
    h, w = images.shape[-3:-1]
    if h < MIN_SIDE or w < MIN_SIDE:
        raise ValueError(f"views must be at least {MIN_SIDE}x{MIN_SIDE} px, got {h}x{w}")
    return images


def _check_severity(severity: Any) -> int:
    if isinstance(severity, (bool, np.bool_)) or not isinstance(severity, (int, np.integer)) or not (
        SEVERITIES[0] <= severity <= SEVERITIES[-1]
    ):
        raise DataError(f"severity must be an integer in 1..5, got {severity!r}")
    return int(severity)


# ----------------------------------------------------------------------------- corruptions

def _speckle_noise(x: np.ndarray, c: float, rngs: Sequence[RNG]) -> np.ndarray:
    """Multiplicative noise x + x*N(0, c), drawn per pixel and channel: noise grows with intensity."""
    noise = np.stack([rng.normal(loc=0.0, scale=c, size=x.shape[1:]) for rng in rngs])
    return x + x * noise


def _disk_kernel(radius: int, alias_blur: float) -> np.ndarray:
    """ImageNet-C's defocus kernel: a normalised pixel disk, then a small Gaussian to anti-alias it.

    The support is 17x17 for radius <= 8 (Gaussian 3x3) and (2r+1)^2 above (Gaussian 5x5), as published;
    the Gaussian is applied with reflected borders and not renormalised, matching the reference. At
    radius 8 and 10 the disk touches the support's edge, the reflection adds mass, and the kernel sums
    to 1.013 / 1.011: severities 4-5 also brighten the view by about 1%, as the ImageNet-C code does.
    """
    half = max(8, radius)
    ksize = 3 if radius <= 8 else 5
    coords = np.arange(-half, half + 1)
    yy, xx = np.meshgrid(coords, coords, indexing="ij")
    disk = (xx**2 + yy**2 <= radius**2).astype(np.float64)
    disk /= disk.sum()
    t = np.arange(ksize) - (ksize - 1) / 2
    g = np.exp(-(t**2) / (2 * alias_blur**2))
    g /= g.sum()
    disk = ndimage.correlate1d(disk, g, axis=0, mode="mirror")
    return ndimage.correlate1d(disk, g, axis=1, mode="mirror")


def _defocus_blur(x: np.ndarray, c: tuple[int, float], rngs: Sequence[RNG]) -> np.ndarray:
    """Disk (out-of-focus lens) blur; deterministic. FFT over the whole batch, reflected borders."""
    kernel = _disk_kernel(*c)
    p = kernel.shape[0] // 2
    padded = np.pad(x, ((0, 0), (p, p), (p, p), (0, 0)), mode="reflect")
    return fftconvolve(padded, kernel[None, :, :, None], mode="valid", axes=(1, 2))


def _motion_offsets(radius: int, angle_deg: float) -> list[tuple[int, int]]:
    """Pixel offsets (dy, dx) of the 2r+1 taps of ImageMagick's one-sided motion blur along angle."""
    width = 2 * radius + 1
    py, px = width * math.sin(math.radians(angle_deg)), width * math.cos(math.radians(angle_deg))
    hyp = math.hypot(py, px)
    return [(math.ceil(i * py / hyp - 0.5), math.ceil(i * px / hyp - 0.5)) for i in range(width)]


def _motion_blur(x: np.ndarray, c: tuple[int, float], rngs: Sequence[RNG]) -> np.ndarray:
    """Camera-shake blur: a one-sided Gaussian-weighted streak of length 2r+1 px at an angle in [-45, 45].

    Tap i (i = 0..2r) samples the pixel i steps along the angle with weight exp(-i^2 / 2 sigma^2),
    weights normalised to 1, borders clamped (ImageMagick's MotionBlurImage, as ImageNet-C used it).
    Deviation from ``imagecorruptions``: it stops adding taps once an offset leaves the image, which
    darkens views narrower than 2r+1 px; here clamped taps keep the weights summing to 1. Identical
    for views wider than 2r+1 (41 px at severity 5).
    """
    radius, sigma = c
    _, h, w, _ = x.shape
    i = np.arange(2 * radius + 1)
    weights = np.exp(-(i**2) / (2 * sigma**2))
    weights /= weights.sum()
    p = 2 * radius + 1  # no offset reaches further; edge padding makes every tap a plain slice
    out = np.zeros_like(x)
    for v, rng in enumerate(rngs):
        angle = float(rng.uniform(-45, 45))
        padded = np.pad(x[v], ((p, p), (p, p), (0, 0)), mode="edge")
        for wt, (dy, dx) in zip(weights, _motion_offsets(radius, angle)):
            out[v] += wt * padded[p + dy : p + dy + h, p + dx : p + dx + w]
    return out


def _equalize_hist(img: np.ndarray) -> np.ndarray:
    """8-bit histogram equalisation with OpenCV's mapping (lowest occupied level -> 0, cdf scaled to 255)."""
    hist = np.bincount(img.ravel(), minlength=256)
    first = int(np.flatnonzero(hist)[0])
    if hist[first] == img.size:
        return img.copy()
    cdf = np.cumsum(hist) - hist[first]
    lut = np.clip(np.rint(cdf * (255.0 / (img.size - hist[first]))), 0, 255).astype(np.uint8)
    lut[: first + 1] = 0
    return lut[img]


_TG22 = 13573  # round(tan(22.5 deg) * 2**15): OpenCV's fixed-point direction threshold


def _canny(img: np.ndarray, low: float, high: float) -> np.ndarray:
    """Canny edges (bool) of a uint8 image with OpenCV's conventions, so spatter matches the reference.

    3x3 Sobel with replicated borders, L1 magnitude, non-maximum suppression in four directions with
    OpenCV's tie-breaking (strict on one side, non-strict on the other), then hysteresis: pixels above
    ``low`` are kept when 8-connected to one above ``high``.
    """
    p = np.pad(img.astype(np.int64), 1, mode="edge")
    gx = (p[:-2, 2:] + 2 * p[1:-1, 2:] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[1:-1, :-2] + p[2:, :-2])
    gy = (p[2:, :-2] + 2 * p[2:, 1:-1] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[:-2, 1:-1] + p[:-2, 2:])
    mag = np.abs(gx) + np.abs(gy)
    m = np.pad(mag, 1)  # zero magnitude outside the image
    c = m[1:-1, 1:-1]
    ax, ay = np.abs(gx), np.abs(gy) << 15
    horiz = ay < ax * _TG22
    vert = ~horiz & (ay > ax * _TG22 + (ax << 16))
    diag = ~horiz & ~vert
    anti = (gx ^ gy) < 0  # gradient signs differ: compare up-right / down-left instead of up-left / down-right
    peak = (
        (horiz & (c > m[1:-1, :-2]) & (c >= m[1:-1, 2:]))
        | (vert & (c > m[:-2, 1:-1]) & (c >= m[2:, 1:-1]))
        | (diag & ~anti & (c > m[:-2, :-2]) & (c > m[2:, 2:]))
        | (diag & anti & (c > m[:-2, 2:]) & (c > m[2:, :-2]))
    )
    weak = peak & (mag > math.floor(low))
    labels, n = ndimage.label(weak, structure=np.ones((3, 3), dtype=bool))
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(labels[weak & (mag > math.floor(high))])] = True
    keep[0] = False
    return keep[labels]


_CHAMFER = (1.0, 1.4, 2.1969)  # OpenCV's 5x5 mask for DIST_L2: axis, diagonal and knight steps


def _chamfer_distance(sources: np.ndarray) -> np.ndarray:
    """5x5 chamfer distance (px) of every pixel to the nearest ``True`` pixel, as OpenCV's
    ``distanceTransform(DIST_L2, 5)`` used by the reference (paths may not leave the image).

    Two raster passes; the in-row recurrence t[j] = min(base[j], t[j-1] + a) is solved in one
    vectorised step as a*j + cummin(base[k] - a*k), so a pass costs one numpy call per row.
    """
    a, b, c = _CHAMFER
    h, w = sources.shape
    t = np.full((h + 4, w + 4), np.inf)
    ramp = a * np.arange(w)
    for y in range(2, h + 2):
        base = np.minimum.reduce([
            t[y - 2, 1 : w + 1] + c, t[y - 2, 3 : w + 3] + c, t[y - 1, 0:w] + c, t[y - 1, 1 : w + 1] + b,
            t[y - 1, 2 : w + 2] + a, t[y - 1, 3 : w + 3] + b, t[y - 1, 4 : w + 4] + c,
        ])
        base[sources[y - 2]] = 0.0
        t[y, 2 : w + 2] = ramp + np.minimum.accumulate(base - ramp)
    for y in range(h + 1, 1, -1):
        base = np.minimum.reduce([
            t[y, 2 : w + 2], t[y + 2, 3 : w + 3] + c, t[y + 2, 1 : w + 1] + c, t[y + 1, 4 : w + 4] + c,
            t[y + 1, 3 : w + 3] + b, t[y + 1, 2 : w + 2] + a, t[y + 1, 1 : w + 1] + b, t[y + 1, 0:w] + c,
        ])[::-1]
        t[y, 2 : w + 2] = (ramp + np.minimum.accumulate(base - ramp))[::-1]
    return t[2 : h + 2, 2 : w + 2]


_EMBOSS = np.array([[-2, -1, 0], [-1, 1, 1], [0, 1, 2]], dtype=np.float64)
_WATER = np.array([175, 238, 238]) / 255.0  # pale turquoise
_MUD = np.array([63, 42, 20]) / 255.0  # mud brown


def _water_drops(layer: np.ndarray, intensity: float) -> np.ndarray:
    """Shaded water-drop alpha map (H,W) for one view, following ImageNet-C's water branch.

    Steps: drops' contour -> distance to it (capped at 20 px) -> 3x3 box blur -> histogram equalisation
    -> emboss (light from one side) -> 3x3 box blur, times the drop layer, normalised to ``intensity``.
    Deviations: a view with no drop gets no spatter (the reference divides by zero there and returns a
    black image), and whole-number distances are not nudged below the integer by float32 rounding
    before the 8-bit truncation, as they sometimes are in OpenCV.
    """
    layer8 = np.clip(layer * 255, 0, 255).astype(np.uint8)
    contour = _canny(layer8, 50, 150)
    if not contour.any():
        return np.zeros(layer.shape)
    dist = np.minimum(_chamfer_distance(contour), 20.0)
    # truncated to 8 bits as in the reference; the tolerance keeps exact whole numbers whole
    dist = np.floor(ndimage.uniform_filter(dist, size=3, mode="mirror") + 1e-6).astype(np.uint8)
    dist = _equalize_hist(dist).astype(np.float64)
    dist = np.clip(ndimage.correlate(dist, _EMBOSS, mode="mirror"), 0, 255)
    dist = ndimage.uniform_filter(dist, size=3, mode="mirror")
    m = layer8 * dist
    peak = m.max()
    return m / peak * intensity if peak > 0 else np.zeros(layer.shape)


def _spatter(x: np.ndarray, c: tuple[float, float, float, float, float, int], rngs: Sequence[RNG]) -> np.ndarray:
    """Liquid on the lens: smoothed Gaussian noise thresholded into drops; water (added) or mud (opaque).

    Parameters per severity are ImageNet-C's (mean, std, smoothing sigma, threshold, intensity or
    mask sigma, mud?). Water drops add pale turquoise; mud replaces the view by brown where the blurred
    drop mask exceeds 0.8.
    """
    loc, scale, sigma, threshold, strength, mud = c
    out = np.empty_like(x)
    for v, rng in enumerate(rngs):
        layer = rng.normal(loc=loc, scale=scale, size=x.shape[1:3])
        layer = ndimage.gaussian_filter(layer, sigma=sigma, mode="nearest", truncate=4.0)
        layer[layer < threshold] = 0
        if not mud:
            out[v] = x[v] + _water_drops(layer, strength)[..., None] * _WATER
        else:
            m = ndimage.gaussian_filter((layer > threshold).astype(np.float64), sigma=strength, mode="nearest")
            m[m < 0.8] = 0
            out[v] = x[v] * (1 - m[..., None]) + m[..., None] * _MUD
    return out


def _low_lighting(x: np.ndarray, c: float, rngs: Sequence[RNG]) -> np.ndarray:
    """RobustNav's Low Lighting: HSV value V -> max(V - c, 0) with hue and saturation kept.

    Since RGB = V * f(H, S), this is exactly a per-pixel scaling of RGB by max(V - c, 0) / V,
    computed here without a colour-space round trip.
    """
    v = x.max(axis=-1, keepdims=True)
    scale = np.divide(np.maximum(v - c, 0.0), v, out=np.zeros_like(v), where=v > 0)
    return x * scale


@dataclass(frozen=True)
class Corruption:
    """One registered corruption: its published parameters per severity and its batch implementation."""

    name: str
    title: str
    #: parameters for severities 1..5 (index severity-1), in the units the docstring of ``fn`` gives.
    params: tuple
    fn: CorruptionFn
    #: whether it draws random numbers (defocus blur and low lighting are deterministic).
    random: bool

    def __call__(self, x: np.ndarray, severity: int, rngs: Sequence[RNG]) -> np.ndarray:
        return self.fn(x, self.params[severity - 1], rngs)


CORRUPTIONS: Registry[Corruption] = Registry("corruption", {
    c.name: c
    for c in (
        Corruption("speckle_noise", "Speckle Noise", (0.15, 0.2, 0.35, 0.45, 0.6), _speckle_noise, True),
        Corruption(
            "defocus_blur", "Defocus Blur", ((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5)), _defocus_blur, False
        ),
        Corruption(
            "motion_blur", "Motion Blur", ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15)), _motion_blur, True
        ),
        Corruption(
            "spatter",
            "Spatter",
            (
                (0.65, 0.3, 4, 0.69, 0.6, 0),
                (0.65, 0.3, 3, 0.68, 0.6, 0),
                (0.65, 0.3, 2, 0.68, 0.5, 0),
                (0.65, 0.3, 1, 0.65, 1.5, 1),
                (0.67, 0.4, 1, 0.65, 1.5, 1),
            ),
            _spatter,
            True,
        ),
        Corruption("low_lighting", "Low Lighting", (0.1, 0.2, 0.3, 0.4, 0.5), _low_lighting, False),
    )
})


def corrupt(
    images: np.ndarray,
    name: str,
    severity: int,
    seed: Key | RNG = 0,
    keys: Sequence[Key] = (),
) -> np.ndarray:
    """Corrupt raw uint8 RGB view(s) (H,W,3) or (N,H,W,3); returns a new array of the same shape/dtype.

    With an int (or str) ``seed``, a single view draws from ``rng_for(seed, *keys)`` and view i of a
    batch from ``rng_for(seed, *keys, i)``, so ``corrupt(batch, ..)[i]`` does not depend on the other
    views and a panorama corrupted with ``keys=(episode, step)`` is reproducible cell by cell.
    A Generator/RandomState ``seed`` is used as is, views drawing from it in order.
    Output is rounded to the nearest level (the reference truncates, biasing results 0.5 level dark).
    """
    images = _check_images(images)
    corruption = CORRUPTIONS.get(name)
    severity = _check_severity(severity)
    batch = images if images.ndim == 4 else images[None]
    n = len(batch)
    rngs: list[Any]
    if isinstance(seed, (np.random.Generator, np.random.RandomState)):
        rngs = [seed] * n
    else:
        seed_sequence(seed, *keys)  # validates seed and keys even for deterministic corruptions
        if not corruption.random:
            rngs = [None] * n
        elif images.ndim == 4:
            rngs = [rng_for(seed, *keys, i) for i in range(n)]
        else:
            rngs = [rng_for(seed, *keys)]
    if n == 0:
        return images.copy()
    out = corruption(batch.astype(np.float64) / 255.0, severity, rngs)
    out = np.rint(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
    return out if images.ndim == 4 else out[0]


# ----------------------------------------------------------------------------- denoising

def _median5(images: np.ndarray) -> np.ndarray:
    """5x5 median per channel, edges replicated (as OpenCV's medianBlur): removes speckle, keeps edges."""
    return ndimage.median_filter(images, size=(1, 5, 5, 1), mode="nearest")


DENOISERS: Registry[Callable[[np.ndarray], np.ndarray]] = Registry("denoiser", {"median5": _median5})


def denoise(images: np.ndarray, method: str = "median5") -> np.ndarray:
    """Denoise raw uint8 view(s) (H,W,3) or (N,H,W,3) before encoding; returns a new array."""
    images = _check_images(images)
    batch = images if images.ndim == 4 else images[None]
    out = DENOISERS.get(method)(batch)
    return out if images.ndim == 4 else out[0]


# ----------------------------------------------------------------------------- config

@dataclass(frozen=True)
class CorruptionConfig:
    """What the evaluation applies to every raw panorama: one corruption, its severity, a seed, and an
    optional denoiser run afterwards (the camera damages the frame, the agent may then clean it)."""

    name: str
    severity: int
    seed: int = 0
    denoise: str | None = None

    def __post_init__(self) -> None:
        CORRUPTIONS.get(self.name)
        _check_severity(self.severity)
        _key_int(self.seed, "seed")
        if self.denoise is not None:
            DENOISERS.check(self.denoise)

    @property
    def label(self) -> str:
        """Short tag for result files and tables, e.g. ``speckle_noise-s3`` or ``spatter-s5+median5``."""
        return f"{self.name}-s{self.severity}" + (f"+{self.denoise}" if self.denoise else "")

    def apply(self, images: np.ndarray, *keys: Key) -> np.ndarray:
        """Corrupt (then denoise) views; ``keys`` such as (episode_id, step) pick the random streams,
        view i of a batch using ``rng_for(seed, *keys, i)``."""
        out = corrupt(images, self.name, self.severity, self.seed, keys)
        return denoise(out, self.denoise) if self.denoise else out


# ----------------------------------------------------------------------------- figure

def _mosaic(views: np.ndarray, gap: int = 2) -> np.ndarray:
    """Tile views with white gaps; a 36-view panorama as 3 rows x 12 headings, looking up (+30 deg) on
    top, so the mosaic reads like the scene (view index = row*12 + heading, row 0 = -30 deg)."""
    n, h, w, _ = views.shape
    grid = views.reshape(3, 12, h, w, 3)[::-1] if n == 36 else views[None]
    rows, cols = grid.shape[:2]
    canvas = np.full((rows * (h + gap) - gap, cols * (w + gap) - gap, 3), 255, dtype=np.uint8)
    for r in range(rows):
        for c in range(cols):
            canvas[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = grid[r, c]
    return canvas


def corruption_figure(
    panorama: np.ndarray,
    severity: int,
    out_png: str | Path,
    seed: int = 0,
    denoise_method: str | None = None,
) -> Path:
    """Draw a panorama (36,H,W,3) clean and under each corruption at ``severity`` into a PNG grid.

    One row per condition (clean first); a 36-view panorama is shown as its 3x12 view mosaic, any other
    batch as one row of views. ``denoise_method`` additionally denoises the corrupted rows.
    Uses matplotlib's object API (no pyplot), so it is safe in headless and threaded runs.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panorama = _check_images(panorama)
    views = panorama if panorama.ndim == 4 else panorama[None]
    severity = _check_severity(severity)
    rows = [("clean", views)]
    for name, c in CORRUPTIONS.items():
        cfg = CorruptionConfig(name, severity, seed, denoise_method)
        rows.append((f"{c.title}, severity {severity}" + (f" + {denoise_method}" if denoise_method else ""),
                     cfg.apply(views)))
    mosaics = [(title, _mosaic(v)) for title, v in rows]
    mh, mw = mosaics[0][1].shape[:2]
    width_in = 14.0
    row_in = width_in * mh / mw + 0.35
    fig = Figure(figsize=(width_in, row_in * len(mosaics)), dpi=max(72, int(mw / width_in)))
    FigureCanvasAgg(fig)
    for k, (title, img) in enumerate(mosaics):
        ax = fig.add_subplot(len(mosaics), 1, k + 1)
        ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=11, loc="left")
        ax.set_axis_off()
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    return out_png
