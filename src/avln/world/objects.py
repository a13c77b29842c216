"""Per-view object instances of the embedded world, without re-rendering: each house object's 3D box is
projected into the 36 views of every viewpoint with the renderer's camera (``render.camera_frame``, VFOV
from world.json, square views), and checked against the store's dense class maps for occlusion.

Why projection plus the class map: the store keeps per-pixel object *categories* (``seg_class``), not
instances. The projected silhouette (convex hull of the box's corners) says where an instance could be;
the class map says which of those pixels really show its category. Objects claim pixels nearest first, so
of two same-category objects along one line of sight only the nearer gets them, and an object behind a
wall gets none (the map shows wall there). What is left is the object's visible mask in that view: its
2D box (normalised [0, 1] x0, y0, x1, y1, x right, y down) and pixel count.

The sidecar ``<world>/objects/<scan>.json`` (:func:`write_objects`) lists, per viewpoint, one row per
(view, object) it sees: ``[view, object id, x0, y0, x1, y1, pixels, distance]``, distance in metres from
the camera to the box's centre. Rows are sorted and rounded, so a rebuild writes the same bytes; the
panorama stores are read, never changed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..atomic import atomic_write_text
from ..geometry import CAMERA_VFOV, NUM_VIEWS, view_elevation, view_heading
from ..errors import DataError
from .furniture import OBJECT_CATEGORIES

FORMAT = "avln-objects"
VERSION = 1
#: fewest class-matching pixels (of the S x S label map) that make an object visible in a view
MIN_PIXELS = 2
#: nearest camera depth a box corner may have and still be projected (metres)
NEAR = 0.05


@dataclass(frozen=True)
class ObjectBox:
    """An object's 3D box: footprint centre, axis-aligned extents (yaw is a multiple of 90 degrees),
    base height and height; ``category`` indexes :data:`OBJECT_CATEGORIES`."""

    id: int
    category: int
    x: float
    y: float
    ex: float  # half extent along x
    ey: float  # half extent along y
    z0: float
    z1: float

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.x, self.y, (self.z0 + self.z1) / 2])

    def corners(self) -> np.ndarray:
        xs, ys, zs = (self.x - self.ex, self.x + self.ex), (self.y - self.ey, self.y + self.ey), (self.z0, self.z1)
        return np.array([[x, y, z] for x in xs for y in ys for z in zs], np.float64)


@dataclass(frozen=True)
class Sighting:
    """One object seen in one view."""

    view: int
    object_id: int
    box: tuple[float, float, float, float]
    pixels: int
    distance: float


def boxes_of(house_json: dict) -> list[ObjectBox]:
    """The objects of a house layout (``houses/<scan>.json``) as boxes."""
    cat = {c: i for i, c in enumerate(OBJECT_CATEGORIES)}
    out = []
    for o in house_json.get("objects", ()):
        if o["category"] not in cat:
            raise DataError(f"object {o.get('id')} of {house_json.get('scan')}: unknown category {o['category']!r}")
        w, d = float(o["w"]) / 2, float(o["d"]) / 2
        ex, ey = (w, d) if int(o["yaw"]) % 180 == 0 else (d, w)
        z0 = float(o.get("z", 0.0))
        out.append(ObjectBox(int(o["id"]), cat[o["category"]], float(o["x"]), float(o["y"]), ex, ey, z0,
                             z0 + float(o["h"])))
    return out


def camera_axes(heading: float, elevation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) unit vectors of a view, as ``render.camera_frame`` (kept here so projecting
    needs no MuJoCo import)."""
    ch, sh, ce, se = math.cos(heading), math.sin(heading), math.cos(elevation), math.sin(elevation)
    fwd = np.array([sh * ce, ch * ce, se])
    right = np.array([ch, -sh, 0.0])
    return right, np.cross(right, fwd), fwd


def project(points: np.ndarray, camera: np.ndarray, heading: float, elevation: float, vfov: float = CAMERA_VFOV
            ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (N, 2) (u right, v down, [0, 1] inside a square view) and camera depth
    (N,) of world points."""
    right, up, fwd = camera_axes(heading, elevation)
    d = np.asarray(points, np.float64) - np.asarray(camera, np.float64)
    depth = d @ fwd
    f = 0.5 / math.tan(vfov / 2)
    z = np.maximum(depth, NEAR)
    u = 0.5 + f * (d @ right) / z
    v = 0.5 - f * (d @ up) / z
    return np.stack([u, v], axis=1), depth


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise in (u, v)) of 2D points, Andrew's monotone chain."""
    pts = sorted(set(map(tuple, np.round(points, 9))))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def silhouette(box: ObjectBox, camera: np.ndarray, heading: float, elevation: float, size: int,
               vfov: float = CAMERA_VFOV) -> np.ndarray:
    """(size, size) bool: pixel centres inside the projected box (the hull of its corners in front of the
    camera; a box partly behind the camera is clipped to the near plane by sampling its edges)."""
    corners = box.corners()
    _, depth = project(corners, camera, heading, elevation, vfov)
    if (depth <= NEAR).all():
        return np.zeros((size, size), bool)
    if (depth <= NEAR).any():  # sample the 12 edges so the part in front is outlined
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        t = np.linspace(0.0, 1.0, 17)[:, None]
        corners = np.concatenate([corners[a] + t * (corners[b] - corners[a]) for a, b in edges])
        _, depth = project(corners, camera, heading, elevation, vfov)
        corners = corners[depth > NEAR]
    uv, _ = project(corners, camera, heading, elevation, vfov)
    hull = _hull(uv)
    grid = (np.arange(size) + 0.5) / size
    gu, gv = np.meshgrid(grid, grid)  # rows = v (down), columns = u (right)
    if len(hull) < 3:
        return np.zeros((size, size), bool)
    inside = np.ones((size, size), bool)
    for k in range(len(hull)):
        a, b = hull[k], hull[(k + 1) % len(hull)]
        inside &= (b[0] - a[0]) * (gv - a[1]) - (b[1] - a[1]) * (gu - a[0]) >= -1e-12
    return inside


def _may_overlap(box: ObjectBox, camera: np.ndarray, heading: float, elevation: float, vfov: float) -> bool:
    """Cheap reject: False when the box is wholly behind the camera or wholly off one side of the view."""
    uv, depth = project(box.corners(), camera, heading, elevation, vfov)
    if (depth <= NEAR).all():
        return False
    if (depth <= NEAR).any():
        return True
    return not ((uv[:, 0] < 0).all() or (uv[:, 0] > 1).all() or (uv[:, 1] < 0).all() or (uv[:, 1] > 1).all())


def view_sightings(boxes: Sequence[ObjectBox], camera: np.ndarray, view: int, seg_class: np.ndarray,
                   vfov: float = CAMERA_VFOV, min_pixels: int = MIN_PIXELS) -> list[Sighting]:
    """The objects visible in one view: each object's silhouette pixels that show its class and that no
    nearer object of the same class claimed; ``seg_class`` is the view's (S, S) map (ids of
    :func:`avln.world.store.dense_classes`: 0 none, 1 + category index for objects)."""
    size = seg_class.shape[0]
    h, e = view_heading(view), view_elevation(view)
    dist = [float(np.linalg.norm(b.centre - camera)) for b in boxes]
    claimed = np.zeros(seg_class.shape, bool)
    out = []
    present = set(np.unique(seg_class).tolist())
    for i in sorted(range(len(boxes)), key=lambda i: (dist[i], boxes[i].id)):
        b = boxes[i]
        if 1 + b.category not in present or not _may_overlap(b, camera, h, e, vfov):
            continue
        mask = silhouette(b, camera, h, e, size, vfov) & (seg_class == 1 + b.category) & ~claimed
        n = int(mask.sum())
        if n == 0:
            continue
        claimed |= mask
        if n < min_pixels:
            continue
        rows, cols = np.nonzero(mask)
        box = (cols.min() / size, rows.min() / size, (cols.max() + 1) / size, (rows.max() + 1) / size)
        out.append(Sighting(view, b.id, tuple(round(float(v), 4) for v in box), n, round(dist[i], 3)))
    return out


def panorama_sightings(boxes: Sequence[ObjectBox], camera: np.ndarray, seg_class: np.ndarray,
                       vfov: float = CAMERA_VFOV, max_range: float = 8.0) -> list[Sighting]:
    """Every view's sightings of one viewpoint (``seg_class`` (36, S, S)); objects farther than
    ``max_range`` (beyond any room) are skipped."""
    if seg_class.shape[0] != NUM_VIEWS:
        raise DataError(f"expected {NUM_VIEWS} class maps, got {seg_class.shape[0]}")
    near = [b for b in boxes if np.linalg.norm(b.centre - camera) <= max_range]
    return [s for v in range(NUM_VIEWS) for s in view_sightings(near, camera, v, seg_class[v], vfov)]


def house_objects(world_dir: str | Path, scan: str, store=None) -> dict:
    """The sidecar content of one house (see the module docstring), from its layout and its store."""
    from .store import PanoramaStore

    root = Path(world_dir)
    layout_path = root / "houses" / f"{scan}.json"
    if not layout_path.is_file():
        raise DataError(f"no house layout {layout_path}")
    layout = json.loads(layout_path.read_text())
    meta_path = root / "world.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    camera = meta.get("camera", {})
    vfov = math.radians(float(camera.get("vfov_deg", math.degrees(CAMERA_VFOV))))
    boxes = boxes_of(layout)
    own = store is None
    store = store or PanoramaStore(root)
    try:
        rows: dict[str, list] = {}
        size = None
        for vp in layout["viewpoints"]:
            dense = store.dense_labels(scan, vp["id"])
            if "seg_class" not in dense:
                raise DataError(f"the panorama store of {scan} has no dense class maps (format 1): rebuild it with "
                                "`avln world build`")
            size = int(dense["seg_class"].shape[-1])
            cam = np.array([float(vp["x"]), float(vp["y"]), float(camera.get("height_m", 1.5))])
            rows[vp["id"]] = [[s.view, s.object_id, *s.box, s.pixels, s.distance]
                              for s in panorama_sightings(boxes, cam, dense["seg_class"], vfov)]
    finally:
        if own:
            store.close()
    return {"format": FORMAT, "version": VERSION, "scan": scan, "label_size": size,
            "vfov_deg": round(math.degrees(vfov), 6), "min_pixels": MIN_PIXELS,
            "columns": ["view", "object", "x0", "y0", "x1", "y1", "pixels", "distance"], "viewpoints": rows}


def objects_path(world_dir: str | Path, scan: str) -> Path:
    return Path(world_dir) / "objects" / f"{scan}.json"


def write_objects(world_dir: str | Path, scans: Iterable[str] | None = None) -> dict[str, int]:
    """Write ``objects/<scan>.json`` for every house (or ``scans``), atomically; sightings per scan."""
    from .store import PanoramaStore

    root = Path(world_dir)
    store = PanoramaStore(root)
    counts = {}
    try:
        for scan in (list(scans) if scans is not None else store.scans):
            data = house_objects(root, scan, store)
            path = objects_path(root, scan)
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(data, separators=(",", ":"), sort_keys=True) + "\n")
            counts[scan] = sum(len(r) for r in data["viewpoints"].values())
    finally:
        store.close()
    return counts


class ObjectIndex:
    """Read side of the sidecars: per (scan, viewpoint) the sightings, loaded lazily per scan."""

    def __init__(self, world_dir: str | Path):
        self.root = Path(world_dir)
        self._scans: dict[str, dict[str, list[Sighting]]] = {}
        self._layouts: dict[str, dict[int, dict]] = {}

    def _load(self, scan: str) -> dict[str, list[Sighting]]:
        if scan not in self._scans:
            path = objects_path(self.root, scan)
            if not path.is_file():
                raise DataError(f"no object sidecar {path}: run `avln world objects --world {self.root}`")
            data = json.loads(path.read_text())
            if data.get("format") != FORMAT or int(data.get("version", -1)) != VERSION:
                raise DataError(f"{path}: format {data.get('format')!r} version {data.get('version')!r}, expected "
                                f"{FORMAT!r} version {VERSION}: rebuild with `avln world objects`")
            self._scans[scan] = {vp: [Sighting(int(r[0]), int(r[1]), tuple(r[2:6]), int(r[6]), float(r[7]))
                                      for r in rows] for vp, rows in data["viewpoints"].items()}
        return self._scans[scan]

    def sightings(self, scan: str, viewpoint: str) -> list[Sighting]:
        table = self._load(scan)
        if viewpoint not in table:
            raise DataError(f"viewpoint {viewpoint!r} not in the object sidecar of {scan}")
        return table[viewpoint]

    def best(self, scan: str, viewpoint: str, max_distance: float | None = None) -> list[Sighting]:
        """One sighting per object: the view with most of its pixels (ties: lower view index), objects in id
        order; ``max_distance`` keeps objects at most that far (REVERIE lists those within 3 m)."""
        by_obj: dict[int, Sighting] = {}
        for s in self.sightings(scan, viewpoint):
            if max_distance is not None and s.distance > max_distance:
                continue
            prev = by_obj.get(s.object_id)
            if prev is None or (s.pixels, -s.view) > (prev.pixels, -prev.view):
                by_obj[s.object_id] = s
        return [by_obj[k] for k in sorted(by_obj)]

    def layout(self, scan: str) -> dict[int, dict]:
        """Object id -> its entry of ``houses/<scan>.json`` (category, colour, room, ...)."""
        if scan not in self._layouts:
            layout = json.loads((self.root / "houses" / f"{scan}.json").read_text())
            self._layouts[scan] = {int(o["id"]): o for o in layout["objects"]}
        return self._layouts[scan]


def object_source(world_dir: str | Path, max_distance: float = 3.0):
    """``objects(scan, viewpoint) -> ObjectCandidate``s for :class:`avln.episodes.GraphEnv`: the objects a
    viewpoint sees within ``max_distance`` (REVERIE's candidates: those within 3 m), each in its best view."""
    from ..interfaces import ObjectCandidate

    index = ObjectIndex(world_dir)
    if not (Path(world_dir) / "objects").is_dir():
        raise DataError(f"no object sidecars in {world_dir}: run `avln world objects --world {world_dir}`")

    def objects(scan: str, viewpoint: str) -> tuple:
        layout = index.layout(scan)
        return tuple(ObjectCandidate(str(s.object_id), s.view, layout[s.object_id]["category"], s.box, s.distance)
                     for s in index.best(scan, viewpoint, max_distance))

    return objects
