"""On-disk panorama store: one HDF5 file per house with uint8 RGB views and compact per-view labels.

Layout of ``DIR/panoramas/<scan>.h5``: ``viewpoints`` (N,) ids, ``rgb`` (N, 36, H, W, 3) uint8 chunked one
panorama per chunk (lzf), ``room`` (N, 36) int8 room-type id (-1 none), ``objects`` (N, 36, B) uint8 bit-packed
multi-hot object categories, ``depth`` (N, 36) float16 mean depth in metres, and (format 2) dense
``seg_class`` / ``seg_colour`` (N, 36, S, S) uint8 label maps at the label size (ids: :func:`dense_classes`,
and 1 + index into ``COLOURS``). Attributes carry the vocabularies so a store can be read without
world.json; format-1 stores (no dense maps) still read.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geometry import NUM_VIEWS
from ..graph import DataError
from .furniture import COLOURS, OBJECT_CATEGORIES, ROOM_TYPES
from .textures import FLOOR_KINDS, WALL_KINDS

#: dense per-pixel label maps of a format-2 store
DENSE_LABELS = ("seg_class", "seg_colour")

FORMAT_VERSION = 2


def dense_classes() -> tuple[str, ...]:
    """Names of the ``seg_class`` ids (id 0 = nothing labelled: ceiling, background)."""
    return ("none", *OBJECT_CATEGORIES, *(f"floor:{k}" for k in FLOOR_KINDS), *(f"wall:{k}" for k in WALL_KINDS))


class StoreWriter:
    """Writes one house's panoramas as they are rendered (so memory stays at one panorama)."""

    def __init__(self, path: Path, scan: str, viewpoints: list[str], image_size: int, label_size: int = 32):
        import h5py

        path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = path.with_suffix(".h5.part")
        self.path = path
        self.f = h5py.File(self.tmp, "w")
        n, s = len(viewpoints), image_size
        self.f.attrs.update({"scan": scan, "image_size": s, "label_size": label_size, "format_version": FORMAT_VERSION,
                             "room_types": json.dumps(ROOM_TYPES), "object_categories": json.dumps(OBJECT_CATEGORIES)})
        self.f.create_dataset("viewpoints", data=np.array([v.encode() for v in viewpoints]))
        self.rgb = self.f.create_dataset("rgb", (n, NUM_VIEWS, s, s, 3), np.uint8, chunks=(1, NUM_VIEWS, s, s, 3),
                                         compression="lzf")
        self.room = self.f.create_dataset("room", (n, NUM_VIEWS), np.int8)
        nbytes = (len(OBJECT_CATEGORIES) + 7) // 8
        self.objects = self.f.create_dataset("objects", (n, NUM_VIEWS, nbytes), np.uint8)
        self.depth = self.f.create_dataset("depth", (n, NUM_VIEWS), np.float16)
        ls = label_size
        self.f.attrs.update({"dense_classes": json.dumps(dense_classes()), "colours": json.dumps(list(COLOURS))})
        self.dense = {name: self.f.create_dataset(name, (n, NUM_VIEWS, ls, ls), np.uint8,
                                                  chunks=(1, NUM_VIEWS, ls, ls), compression="lzf")
                      for name in DENSE_LABELS}

    def write(self, i: int, rgb: np.ndarray, room: np.ndarray, objects: np.ndarray, depth: np.ndarray,
              seg_class: np.ndarray | None = None, seg_colour: np.ndarray | None = None) -> None:
        self.rgb[i] = rgb
        self.room[i] = room
        self.objects[i] = np.packbits(objects.astype(bool), axis=-1)
        self.depth[i] = depth
        for name, value in zip(DENSE_LABELS, (seg_class, seg_colour)):
            if value is not None:
                self.dense[name][i] = value

    def close(self) -> None:
        self.f.close()
        self.tmp.replace(self.path)


class PanoramaStore:
    """Read access to the panoramas and labels of an embedded world directory."""

    def __init__(self, world_dir: str | Path):
        self.root = Path(world_dir)
        self.dir = self.root / "panoramas"
        if not self.dir.is_dir():
            raise DataError(f"no panorama store in {self.root} (expected {self.dir}; run `avln world build`)")
        self._files: dict = {}
        self._index: dict[str, dict[str, int]] = {}
        self.scans = sorted(p.stem for p in self.dir.glob("*.h5"))
        if not self.scans:
            raise DataError(f"panorama store {self.dir} holds no <scan>.h5 files")

    def _file(self, scan: str):
        if scan not in self._files:
            if scan not in self.scans:
                raise DataError(f"unknown scan {scan!r} in panorama store {self.dir}")
            import h5py

            f = h5py.File(self.dir / f"{scan}.h5", "r")
            self._files[scan] = f
            self._index[scan] = {v.decode(): i for i, v in enumerate(f["viewpoints"][:])}
        return self._files[scan]

    def _row(self, scan: str, vp: str) -> int:
        self._file(scan)
        try:
            return self._index[scan][vp]
        except KeyError:
            raise DataError(f"viewpoint {vp!r} not in panorama store of scan {scan!r}") from None

    def viewpoints(self, scan: str) -> list[str]:
        self._file(scan)
        return list(self._index[scan])

    def image_size(self, scan: str) -> int:
        return int(self._file(scan).attrs["image_size"])

    def panorama(self, scan: str, vp: str) -> np.ndarray:
        """(36, H, W, 3) uint8 views in the simulator's view order."""
        return self._file(scan)["rgb"][self._row(scan, vp)]

    def all_panoramas(self, scan: str) -> tuple[list[str], np.ndarray]:
        """Viewpoint ids and all their panoramas (N, 36, H, W, 3) in one read (for feature extraction)."""
        return self.viewpoints(scan), self._file(scan)["rgb"][:]

    def labels(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        """{'room': (36,) int64 room-type id or -1, 'objects': (36, C) bool, 'depth': (36,) float32 metres}."""
        f, i = self._file(scan), self._row(scan, vp)
        objects = np.unpackbits(f["objects"][i], axis=-1)[:, : len(OBJECT_CATEGORIES)].astype(bool)
        return {"room": f["room"][i].astype(np.int64), "objects": objects, "depth": f["depth"][i].astype(np.float32)}

    def dense_labels(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        """Per-pixel label maps {'seg_class', 'seg_colour'}: (36, S, S) uint8 each; {} for a format-1 store."""
        f, i = self._file(scan), self._row(scan, vp)
        return {name: f[name][i] for name in DENSE_LABELS if name in f}

    @property
    def dense_sizes(self) -> dict[str, int]:
        """Number of ids of each dense label map (0 = nothing labelled)."""
        return {"seg_class": len(dense_classes()), "seg_colour": 1 + len(COLOURS)}

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __enter__(self) -> "PanoramaStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def room_types(self) -> tuple[str, ...]:
        return ROOM_TYPES

    @property
    def object_categories(self) -> tuple[str, ...]:
        return OBJECT_CATEGORIES
