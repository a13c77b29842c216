"""Training-data plumbing shared by ViT pretraining, feature extraction and agent training.

The embedded world is read through ``avln.world.store.PanoramaStore`` (panoramas + free per-view labels)
and the dataset loaders; this module only adapts them, so a synthetic store with the same two methods
(``panorama(scan, vp)``, ``labels(scan, vp)``) works in tests.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..geometry import NUM_VIEWS
from ..errors import DataError, MissingDataError
from ..interfaces import LabelledPanoramaSource


#: class target of views without a label (e.g. room type -1: the view sees no room surface)
IGNORE = -1


#: what ViT pretraining reads: panoramas and free per-view labels (the harness's protocol, one definition)
PanoramaSource = LabelledPanoramaSource


def open_store(world_dir: str | Path) -> PanoramaSource:
    from ..world.store import PanoramaStore  # the world engineer's module

    return PanoramaStore(world_dir)


def load_items(world_dir: str | Path, split: str) -> list:
    """R2R items of the world's ``split`` through avln.datasets (one item per instruction)."""
    from ..datasets import load_dataset

    return load_dataset("r2r", split, world_dir)


def scan_viewpoints(world_dir: str | Path, scans: Iterable[str]) -> list[tuple[str, str]]:
    """All included viewpoints of ``scans`` (sorted), from the connectivity graphs."""
    from ..graph import load_graph

    out = []
    for scan in sorted(set(scans)):
        g = load_graph(Path(world_dir) / "connectivity", scan)
        out.extend((scan, vp) for vp in sorted(g.viewpoints))
    return out


def house_seeds(world_dir: str | Path) -> dict[str, int]:
    """scan -> generator seed of every house of an embedded world (from its world.json)."""
    path = Path(world_dir) / "world.json"
    if not path.is_file():
        raise MissingDataError(f"{path} not found: not an embedded world (`avln world build`)")
    return {scan: int(h["seed"]) for scan, h in json.loads(path.read_text())["houses"].items()}


BUILD_TIMING_KEYS = ("build_seconds", "render_seconds_per_panorama")


def world_sha256(world_dir: str | Path) -> str | None:
    """SHA-256 naming an embedded world's content (None if it has no world.json): its world.json minus the
    build timings, so two builds of one preset and seed get one name while any change of houses, splits or
    rendering settings gets another."""
    import hashlib

    path = Path(world_dir) / "world.json"
    if not path.is_file():
        return None
    meta = {k: v for k, v in json.loads(path.read_text()).items() if k not in BUILD_TIMING_KEYS}
    return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()


def check_no_held_out_houses(world_dir: str | Path, other_world: str | Path, option: str) -> None:
    """Refuse ``other_world`` (extra training data) if it holds a house of ``world_dir``'s val_unseen split
    (same generator seed = same house), else val_unseen would not be unseen."""
    unseen = {it.scan for it in load_items(world_dir, "val_unseen")}
    held_out = {seed for scan, seed in house_seeds(world_dir).items() if scan in unseen}
    leaked = sorted(scan for scan, seed in house_seeds(other_world).items() if seed in held_out)
    if leaked:
        raise DataError(f"{option} {other_world} contains held-out houses of {world_dir} ({', '.join(leaked[:5])}): "
                         "build it with another --seed")


# ------------------------------------------------------------------ labels
@dataclass(frozen=True)
class LabelSpec:
    """One supervised target the world gives per view.

    kind: ``class`` (int id per view, -1 = unlabelled, cross-entropy), ``multi`` (0/1 vector per view, BCE) or ``scalar``
    (float per view, regression on the standardised value).
    """

    name: str
    kind: str
    size: int  # classes / vector width / 1
    mean: float = 0.0
    std: float = 1.0

    def to_dict(self) -> dict:
        return dict(name=self.name, kind=self.kind, size=self.size, mean=self.mean, std=self.std)


def _as_view_array(value: Any) -> np.ndarray | None:
    """``value`` as a per-view numeric array, or None when it is not one (e.g. ragged per-view lists)."""
    try:
        arr = np.asarray(value)
    except ValueError:  # numpy refuses inhomogeneous nesting ("setting an array element with a sequence")
        return None
    if arr.ndim == 0 or arr.shape[0] != NUM_VIEWS or arr.dtype.kind not in "biuf":
        return None
    return arr


def infer_label_specs(samples: Sequence[Mapping[str, Any]]) -> list[LabelSpec]:
    """Targets from a sample of ``labels()`` dicts: every per-view numeric entry becomes a head."""
    specs = []
    for name in sorted(samples[0]):
        arrs = [_as_view_array(s.get(name)) for s in samples]
        if any(a is None for a in arrs) or len({a.shape for a in arrs}) != 1:
            continue
        stack = np.stack(arrs)
        if stack.ndim == 2 and stack.dtype.kind in "iu" and stack.min() >= -1 and stack.max() >= 0:
            specs.append(LabelSpec(name, "class", int(stack.max()) + 1))  # -1 = no label (ignored)
        elif stack.ndim == 3 and stack.dtype.kind in "biu" and stack.min() >= 0 and stack.max() <= 1:
            specs.append(LabelSpec(name, "multi", int(stack.shape[2]), float(stack.mean())))
        elif stack.ndim == 2 and stack.dtype.kind == "f":
            finite = stack[np.isfinite(stack)]
            specs.append(LabelSpec(name, "scalar", 1, float(finite.mean()), float(finite.std() + 1e-6)))
        elif stack.ndim == 3 and stack.dtype.kind == "f" and np.isin(stack, (0.0, 1.0)).all():
            specs.append(LabelSpec(name, "multi", int(stack.shape[2]), float(stack.mean())))
    return specs


def label_targets(labels: Mapping[str, Any], specs: Sequence[LabelSpec]) -> dict[str, np.ndarray]:
    """Per-view target arrays in the form the losses expect (int64 ids, float32 vectors / scalars)."""
    out = {}
    for s in specs:
        arr = np.asarray(labels[s.name])
        if s.kind == "class":
            ids = arr.astype(np.int64)
            out[s.name] = np.where((ids >= 0) & (ids < s.size), ids, IGNORE)
        elif s.kind == "multi":
            out[s.name] = arr.astype(np.float32)
        else:
            out[s.name] = ((arr.astype(np.float32) - s.mean) / s.std).clip(-5, 5)
    return out


def write_json(path: str | Path, obj: Any) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
