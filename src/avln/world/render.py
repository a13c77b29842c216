"""Headless MuJoCo rendering of a house: views, 36-view panoramas, depth, segmentation and ray casts.

``MUJOCO_GL`` defaults to ``egl`` (``osmesa`` when no EGL library is installed). The camera is a free
``MjvCamera`` aimed along the view direction, so no kinematics run per view.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..geometry import CAMERA_VFOV, NUM_VIEWS, view_elevation, view_heading
from ..errors import DataError
from .furniture import COLOURS, OBJECT_CATEGORIES, ROOM_TYPES
from .house import House
from .mjcf import house_mjcf
from .store import dense_classes



def _choose_gl() -> None:
    """Default MUJOCO_GL to egl, or osmesa when no EGL library is installed (must precede ``import mujoco``)."""
    if "MUJOCO_GL" in os.environ:
        return
    import ctypes.util

    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
        os.environ["MUJOCO_GL"] = "osmesa"
    else:
        os.environ["MUJOCO_GL"] = "egl"


_choose_gl()
import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)

CAMERA_HEIGHT = 1.5


def camera_frame(heading: float, elevation: float) -> np.ndarray:
    """3x3 camera-to-world rotation (columns right, up, backward) for the avln heading/elevation convention."""
    ch, sh, ce, se = math.cos(heading), math.sin(heading), math.cos(elevation), math.sin(elevation)
    fwd = np.array([sh * ce, ch * ce, se])
    right = np.array([ch, -sh, 0.0])
    up = np.cross(right, fwd)
    return np.stack([right, up, -fwd], axis=1)


@dataclass
class Labels:
    """Per-view labels of one panorama: room type id (-1 none), multi-hot object categories, mean depth (m)."""

    room: np.ndarray  # (36,) int8
    objects: np.ndarray  # (36, len(OBJECT_CATEGORIES)) bool
    depth: np.ndarray  # (36,) float32
    #: (36, S, S) uint8 per-pixel class: 0 none, then object categories, floor kinds, wall kinds
    #: (see :func:`dense_classes`); dense targets give a from-scratch ViT ~S*S times more signal per view
    seg_class: np.ndarray | None = None
    #: (36, S, S) uint8 per-pixel object colour: 0 none, 1 + index into COLOURS
    seg_colour: np.ndarray | None = None


class Scene:
    """A compiled house with one or more offscreen renderers (created lazily per image size)."""

    def __init__(self, house: House, vfov: float = CAMERA_VFOV, offscreen: tuple[int, int] = (640, 480),
                 antialias: bool = False):
        self.house = house
        src = house_mjcf(house, offscreen=offscreen, antialias=antialias)
        self.model = mujoco.MjModel.from_xml_string(src.xml, src.assets)
        self.model.vis.global_.fovy = math.degrees(vfov)  # the free camera uses the global field of view
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.vfov = vfov
        self._renderers: dict[tuple[int, int, str], mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        n = self.model.ngeom
        self.geom_room = np.full(n, -1, np.int32)
        self.geom_object = np.full(n, -1, np.int32)
        rooms = {r.id: r for r in house.rooms}
        objs = {o.id: o for o in house.objects}
        room_type_ix = {t: i for i, t in enumerate(ROOM_TYPES)}
        cat_ix = {c: i for i, c in enumerate(OBJECT_CATEGORIES)}
        self.geom_room_type = np.full(n, -1, np.int32)
        self.geom_category = np.full(n, -1, np.int32)
        self.geom_dense = np.zeros(n, np.uint8)  # seg_class id per geom
        self.geom_colour = np.zeros(n, np.uint8)  # seg_colour id per geom
        dense_ix = {name: i for i, name in enumerate(dense_classes())}
        colour_ix = {c: i for i, c in enumerate(COLOURS)}
        for g in range(n):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            head = name.split("_")[0]
            if head.startswith("r"):
                self.geom_room[g] = int(head[1:])
                room = rooms[int(head[1:])]
                part = name.split("_")[1] if "_" in name else ""
                if part == "floor":
                    self.geom_dense[g] = dense_ix[f"floor:{room.floor.kind}"]
                elif part.startswith("wall"):
                    self.geom_dense[g] = dense_ix[f"wall:{room.wall.kind}"]
            elif head.startswith("o"):
                o = objs[int(head[1:])]
                self.geom_object[g] = o.id
                self.geom_room[g] = o.room
                self.geom_category[g] = cat_ix[o.category]
                self.geom_dense[g] = dense_ix[o.category]
                self.geom_colour[g] = 1 + colour_ix[o.colour] if o.colour in colour_ix else 0
            if self.geom_room[g] >= 0:
                self.geom_room_type[g] = room_type_ix[rooms[int(self.geom_room[g])].type]

    # ----------------------------------------------------------------------------------- rendering
    def _renderer(self, height: int, width: int, mode: str) -> mujoco.Renderer:
        key = (height, width, mode)
        if key not in self._renderers:
            r = mujoco.Renderer(self.model, height, width)
            if mode == "depth":
                r.enable_depth_rendering()
            elif mode == "seg":
                r.enable_segmentation_rendering()
            self._renderers[key] = r
        return self._renderers[key]

    def _place(self, position, heading: float, elevation: float) -> None:
        # MuJoCo's free camera looks along (cos el cos az, cos el sin az, sin el) from lookat - distance*fwd
        fwd = -camera_frame(heading, elevation)[:, 2]
        cam = self._camera
        cam.lookat[:] = np.asarray(position, np.float64) + fwd
        cam.distance = 1.0
        cam.azimuth = math.degrees(math.atan2(fwd[1], fwd[0]))
        cam.elevation = math.degrees(elevation)

    def render(self, position, heading: float, elevation: float = 0.0, size: tuple[int, int] = (224, 224),
               mode: str = "rgb") -> np.ndarray:
        """One view at camera ``position`` (x, y, z); size is (height, width); mode rgb | depth | seg.

        rgb -> (H, W, 3) uint8; depth -> (H, W) float32 metres; seg -> (H, W) int32 geom id (-1 background).
        """
        if mode not in ("rgb", "depth", "seg"):
            raise ValueError(f"unknown render mode {mode!r} (rgb, depth or seg)")
        if not (0 < size[0] <= self.model.vis.global_.offheight and 0 < size[1] <= self.model.vis.global_.offwidth):
            raise DataError(f"image size {size} outside 1..{self.model.vis.global_.offheight} x "
                             f"1..{self.model.vis.global_.offwidth} (raise Scene(offscreen=...))")
        r = self._renderer(size[0], size[1], mode)
        self._place(position, heading, elevation)
        r.update_scene(self.data, camera=self._camera, scene_option=self._option)
        out = r.render()
        if mode == "seg":
            ids = out[..., 0].astype(np.int32)
            ids[out[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
            return ids
        if mode == "depth":
            return out.astype(np.float32)
        return out

    def segment(self, position, heading: float, elevation: float = 0.0, size: tuple[int, int] = (224, 224)
                ) -> dict[str, np.ndarray]:
        """Per-pixel ids: 'geom', 'object' (house object id, -1 none) and 'room' (room id, -1 none)."""
        geom = self.render(position, heading, elevation, size, "seg")
        valid = geom >= 0
        obj = np.where(valid, self.geom_object[np.maximum(geom, 0)], -1)
        room = np.where(valid, self.geom_room[np.maximum(geom, 0)], -1)
        return {"geom": geom, "object": obj, "room": room}

    def panorama(self, position, size: tuple[int, int] = (224, 224), mode: str = "rgb") -> np.ndarray:
        """The 36 views of a panorama at ``position`` in the simulator's order (see avln.geometry)."""
        return np.stack([self.render(position, view_heading(i), view_elevation(i), size, mode) for i in range(NUM_VIEWS)])

    def labels(self, position, size: int = 32, min_fraction: float = 0.01) -> Labels:
        """Room type (pixel majority), visible object categories (>= min_fraction of pixels), mean depth."""
        seg = self.panorama(position, (size, size), "seg")
        depth = self.panorama(position, (size, size), "depth")
        room = np.full(NUM_VIEWS, -1, np.int8)
        objects = np.zeros((NUM_VIEWS, len(OBJECT_CATEGORIES)), bool)
        thresh = max(1, int(min_fraction * size * size))
        for i in range(NUM_VIEWS):
            ids = seg[i][seg[i] >= 0]
            rt = self.geom_room_type[ids]
            rt = rt[rt >= 0]
            if rt.size:
                room[i] = np.bincount(rt, minlength=len(ROOM_TYPES)).argmax()
            cats = self.geom_category[ids]
            counts = np.bincount(cats[cats >= 0], minlength=len(OBJECT_CATEGORIES))
            objects[i] = counts >= thresh
        valid = seg >= 0
        safe = np.maximum(seg, 0)
        seg_class = np.where(valid, self.geom_dense[safe], 0).astype(np.uint8)
        seg_colour = np.where(valid, self.geom_colour[safe], 0).astype(np.uint8)
        return Labels(room, objects, depth.reshape(NUM_VIEWS, -1).mean(1).astype(np.float32), seg_class, seg_colour)

    # ----------------------------------------------------------------------------------- ray casts
    def ray(self, start, direction, exclude_objects: bool = False) -> tuple[float, int]:
        """Distance along unit ``direction`` to the first surface (inf if none) and the geom hit (-1)."""
        geomid = np.array([-1], np.int32)
        group = np.array([1, 0, 0, 0, 0, 0], np.uint8) if exclude_objects else None
        d = mujoco.mj_ray(self.model, self.data, np.asarray(start, np.float64), np.asarray(direction, np.float64),
                          group, True, -1, geomid)
        return (math.inf if d < 0 else float(d)), int(geomid[0])

    def segment_clear(self, a, b) -> bool:
        """True if no geometry lies on the straight segment a -> b (3D points)."""
        a = np.asarray(a, np.float64)
        v = np.asarray(b, np.float64) - a
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            return True
        d, _ = self.ray(a, v / n)
        return d >= n

    def multi_ray(self, start, directions: np.ndarray, cutoff: float) -> np.ndarray:
        """Distances (inf when nothing within ``cutoff``) of many rays from one point."""
        dirs = np.ascontiguousarray(directions, np.float64)
        n = dirs.shape[0]
        geomid = np.zeros(n, np.int32)
        dist = np.zeros(n, np.float64)
        mujoco.mj_multiRay(self.model, self.data, np.asarray(start, np.float64), dirs.reshape(-1), None, True, -1,
                           geomid, dist, None, n, cutoff)
        dist[(dist < 0) | (dist > cutoff)] = math.inf
        return dist

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def render_panorama(scene: Scene, position, size: int | tuple[int, int] = 224) -> np.ndarray:
    """(36, H, W, 3) uint8 panorama rendered on the fly at camera ``position`` (x, y, z)."""
    hw = (size, size) if isinstance(size, int) else tuple(size)
    return scene.panorama(position, hw, "rgb")
