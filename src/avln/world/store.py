"""On-disk panorama store: one HDF5 file per house with uint8 RGB views and compact per-view labels.

Layout of ``DIR/panoramas/<scan>.h5``: ``viewpoints`` (N,) ids, ``rgb`` (N, 36, H, W, 3) uint8 chunked one
panorama per chunk (lzf), ``room`` (N, 36) int8 room-type id (-1 none), ``objects`` (N, 36, B) uint8 bit-packed
multi-hot object categories, ``depth`` (N, 36) float16 mean depth in metres, and (format 2) dense
``seg_class`` / ``seg_colour`` (N, 36, S, S) uint8 label maps at the label size (ids: :func:`dense_classes`,
and 1 + index into ``COLOURS``). Attributes carry the vocabularies so a store can be read without
world.json; format-1 stores (no dense maps) still read.

A house's file is checked when it is first opened (:func:`check_layout`): every dataset there, of its dtype
and of one shape per viewpoint, ``image_size`` matching ``rgb``, viewpoint ids unique; a file that is not HDF5,
is cut short or holds anything else is refused with a :class:`DataError` naming it and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geometry import NUM_VIEWS
from ..errors import DataError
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


#: dataset -> (its dtype's name, shape after (N, 36)); "S" = the image size, "L" = the label size; depth
#: takes any float
_LAYOUT = {"rgb": ("uint8", ("S", "S", 3)), "room": ("int8", ()),
           "objects": ("uint8", ((len(OBJECT_CATEGORIES) + 7) // 8,)), "depth": ("float", ())}


def check_layout(f, path: Path) -> dict[str, int]:
    """Viewpoint id -> row of an open house file, once its layout is checked (see the module doc)."""
    image_size = f.attrs.get("image_size")
    if not isinstance(image_size, (int, np.integer)) or isinstance(image_size, (bool, np.bool_)) or image_size < 1:
        raise DataError(f"{path}: attribute 'image_size' must be a positive integer, got {image_size!r}"[:200])
    version = f.attrs.get("format_version", 1)
    if version not in (1, FORMAT_VERSION):
        raise DataError(f"{path}: panorama store format {version!r} is not 1 or {FORMAT_VERSION}"[:200])
    if "viewpoints" not in f or not isinstance(f["viewpoints"], _h5py().Dataset) or f["viewpoints"].ndim != 1 \
            or f["viewpoints"].dtype.kind != "S":
        raise DataError(f"{path}: no 'viewpoints' dataset of (N,) byte strings")
    try:
        ids = [v.decode() for v in f["viewpoints"][:]]
    except UnicodeDecodeError:
        raise DataError(f"{path}: a viewpoint id is not UTF-8 text") from None
    if len(set(ids)) != len(ids):
        dup = next(v for v in ids if ids.count(v) > 1)
        raise DataError(f"{path}: viewpoint {dup!r} is listed twice")
    n = len(ids)
    label_size = f.attrs.get("label_size")
    dense = {name: ("uint8", ("L", "L")) for name in DENSE_LABELS if name in f}
    for name, (dtype, tail) in {**_LAYOUT, **dense}.items():
        obj = f.get(name)
        if not isinstance(obj, _h5py().Dataset):
            raise DataError(f"{path}: no {name!r} dataset")
        sizes = {"S": int(image_size), "L": label_size}
        want = (n, NUM_VIEWS, *(sizes.get(t, t) if isinstance(t, str) else t for t in tail))
        if (obj.dtype.kind != "f") if dtype == "float" else (obj.dtype != np.dtype(dtype)):
            raise DataError(f"{path}: dataset {name!r} holds {obj.dtype}, expected {dtype}")
        if tuple(obj.shape) != want:
            raise DataError(f"{path}: dataset {name!r} has shape {tuple(obj.shape)}, expected {want}")
    return {v: i for i, v in enumerate(ids)}


def _h5py():
    import h5py

    return h5py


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
            path = self.dir / f"{scan}.h5"
            try:
                f = _h5py().File(path, "r")
            except OSError as exc:
                raise DataError(f"{path}: not a readable HDF5 file ({' '.join(str(exc).split())[:160]})") from exc
            try:
                self._index[scan] = check_layout(f, path)
            except (OSError, RuntimeError, KeyError) as exc:
                f.close()
                raise DataError(f"{path}: cannot read the HDF5 file ({' '.join(str(exc).split())[:160]})") from exc
            except DataError:
                f.close()
                raise
            self._files[scan] = f
        return self._files[scan]

    def _read(self, scan: str, name: str, row: int | slice) -> np.ndarray:
        """``dataset[row]`` of a house's file; a file cut short (h5py's OSError) is refused, naming it."""
        try:
            return self._file(scan)[name][row]
        except (OSError, RuntimeError) as exc:
            raise DataError(f"{self.dir / f'{scan}.h5'}: dataset {name!r} cannot be read "
                            f"({' '.join(str(exc).split())[:160]})") from exc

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
        return self._read(scan, "rgb", self._row(scan, vp))

    def all_panoramas(self, scan: str) -> tuple[list[str], np.ndarray]:
        """Viewpoint ids and all their panoramas (N, 36, H, W, 3) in one read (for feature extraction)."""
        return self.viewpoints(scan), self._read(scan, "rgb", slice(None))

    def labels(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        """{'room': (36,) int64 room-type id or -1, 'objects': (36, C) bool, 'depth': (36,) float32 metres}."""
        i = self._row(scan, vp)
        objects = np.unpackbits(self._read(scan, "objects", i), axis=-1)[:, : len(OBJECT_CATEGORIES)].astype(bool)
        return {"room": self._read(scan, "room", i).astype(np.int64), "objects": objects,
                "depth": self._read(scan, "depth", i).astype(np.float32)}

    def dense_labels(self, scan: str, vp: str) -> dict[str, np.ndarray]:
        """Per-pixel label maps {'seg_class', 'seg_colour'}: (36, S, S) uint8 each; {} for a format-1 store."""
        f, i = self._file(scan), self._row(scan, vp)
        return {name: self._read(scan, name, i) for name in DENSE_LABELS if name in f}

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
