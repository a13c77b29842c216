"""Panorama sources for real simulators: the 36 views in avln's order, from MatterSim or Habitat.

The embedded world stores its panoramas on disk; users with Matterport3D data get theirs from the
simulator. Both adapters produce uint8 (36, H, W, 3) arrays in the view order of ``avln.geometry``
(index = row * 12 + heading step, rows -30/0/+30 degrees), which is what HAMT's feature extraction walks
through, so ``AdaptivePanoramaEncoder.encode(source.panorama(scan, vp), navigable)`` works unchanged.
Neither simulator is a dependency: the adapters take an already-built simulator object.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import ELEVATIONS, NUM_HEADINGS, NUM_VIEWS, view_elevation, view_heading
from .registry import Registry


class MatterSimPanoramas:
    """36-view panoramas from a MatterSim ``Simulator`` (built by the caller, e.g. 640x480, VFOV 60,
    ``setDiscretizedViewingAngles(True)``, ``setDepthEnabled(False)``, ``initialize()``).

    Walks the views as HAMT's precompute script does: start at heading 0, elevation -30 degrees, turn
    right 30 degrees per view, and look up one row every 12 views.
    """

    def __init__(self, sim: Any, rgb_order: str = "bgr"):
        self.sim = sim
        self.rgb_order = rgb_order
        self.batched: bool | None = None  # which MatterSim API ``sim`` has; found on the first newEpisode

    def panorama(self, scan: str, viewpoint: str) -> np.ndarray:
        views = []
        for ix in range(NUM_VIEWS):
            if ix == 0:
                self._new_episode(scan, viewpoint, 0.0, ELEVATIONS[0])
            elif ix % NUM_HEADINGS == 0:
                self._act(1.0, 1.0)  # discretized mode: one 30-degree step right and one row up
            else:
                self._act(1.0, 0.0)  # (HAMT's precompute passes these same values)
            state = self._state()
            if state.viewIndex != ix:
                raise RuntimeError(f"MatterSim is at view {state.viewIndex}, expected {ix}: enable discretized viewing angles")
            img = np.array(state.rgb, copy=False)
            views.append(img[..., ::-1] if self.rgb_order == "bgr" else img)
        return np.ascontiguousarray(np.stack(views)).astype(np.uint8, copy=False)

    # MatterSim >= 0.2 takes and returns lists (batched API); older versions take scalars. The first
    # newEpisode finds out which: MatterSim is a pybind11 module, which refuses arguments of the other
    # API's types with a TypeError saying "incompatible function arguments" before running any code. Any
    # other TypeError, and any error once the API is known, is the simulator's own and propagates.
    def _new_episode(self, scan: str, vp: str, heading: float, elevation: float) -> None:
        if self.batched is None:
            try:
                self.sim.newEpisode([scan], [vp], [heading], [elevation])
            except TypeError as exc:
                if not _wrong_signature(exc):
                    raise
                self.sim.newEpisode(scan, vp, heading, elevation)
                self.batched = False
            else:
                self.batched = True
        elif self.batched:
            self.sim.newEpisode([scan], [vp], [heading], [elevation])
        else:
            self.sim.newEpisode(scan, vp, heading, elevation)

    def _act(self, heading: float, elevation: float) -> None:
        if self.batched:
            self.sim.makeAction([0], [heading], [elevation])
        else:
            self.sim.makeAction(0, heading, elevation)

    def _state(self):
        state = self.sim.getState()
        return state[0] if isinstance(state, (list, tuple)) else state


def _wrong_signature(exc: TypeError) -> bool:
    """Is ``exc`` pybind11 refusing the argument types (the other MatterSim API), not an error inside a call?"""
    return "incompatible function arguments" in str(exc)


class HabitatPanoramas:
    """36-view panoramas from a habitat-sim ``Simulator`` with one RGB camera sensor (hfov matching a
    VFOV of 60 degrees at your aspect ratio). The agent is placed at the viewpoint's camera position and
    the camera rotated to each view's heading/elevation; Habitat is y-up with -z forward, so the
    Matterport (x, y, z) z-up position maps to (x, z, -y) and a clockwise heading h to a yaw of -h.
    """

    def __init__(self, sim: Any, sensor: str = "rgb", agent_id: int = 0, connectivity_dir=None):
        self.sim, self.sensor, self.agent_id = sim, sensor, agent_id
        self.connectivity_dir = connectivity_dir

    def panorama(self, scan: str, viewpoint: str) -> np.ndarray:
        """The :class:`~avln.interfaces.PanoramaSource` call, named as on :class:`MatterSimPanoramas`: the
        panorama at a graph viewpoint (needs ``connectivity_dir``; ``sim`` must hold ``scan``'s scene; for
        several scans use :class:`HabitatGraphPanoramas`). habitat-sim has no viewpoint ids, so this places
        the agent on the floor below the viewpoint's camera and calls :meth:`panorama_at`."""
        if self.connectivity_dir is None:
            raise ValueError("HabitatPanoramas.panorama(scan, viewpoint) needs connectivity_dir (the MP3D graphs); "
                             "or call panorama_at(floor_xyz)")
        from .graph import load_graph

        vp = load_graph(self.connectivity_dir, scan).viewpoints[viewpoint]
        return self.panorama_at(np.asarray(vp.position, dtype=np.float64) - np.array([0.0, 0.0, vp.height]))

    def panorama_at(self, floor_xyz: np.ndarray) -> np.ndarray:
        """Panorama from the agent standing at ``floor_xyz`` (Matterport z-up coordinates of the floor below
        the camera: pose translation minus the viewpoint's ``height``); the sensor adds its own height."""
        import quaternion  # numpy-quaternion, a habitat-sim dependency

        agent = self.sim.get_agent(self.agent_id)
        state = agent.get_state()
        x, y, z = (float(v) for v in floor_xyz)
        views = []
        for ix in range(NUM_VIEWS):
            yaw, pitch = -view_heading(ix), view_elevation(ix)
            rot = quaternion.from_rotation_vector([0.0, yaw, 0.0]) * quaternion.from_rotation_vector([pitch, 0.0, 0.0])
            state.position = np.array([x, z, -y])
            state.rotation = rot
            state.sensor_states = {}
            agent.set_state(state, reset_sensors=True, infer_sensor_states=True)
            obs = self.sim.get_sensor_observations()
            views.append(np.asarray(obs[self.sensor])[..., :3])
        return np.stack(views).astype(np.uint8, copy=False)



# ------------------------------------------------------------------ choosing a source by name

def open_source(name: str, world_dir, options: dict | None = None):
    """The panorama source ``name`` for a world or data directory (``connectivity/`` + annotations).

    * ``world``: the embedded world's HDF5 panorama stores (``avln world build``).
    * ``mattersim``: a MatterSim simulator over Matterport3D skyboxes; options ``mp3d_dir`` (the
      ``v1/scans`` folder, default ``$MATTERPORT_DATA_DIR``), ``width`` / ``height`` (640 x 480), ``size``
      (square side the views are resized to, default 224), ``resize`` (``squash``, the default, or ``crop``:
      the reference HAMT's transform; with ``width=330 height=248`` and mean = std = 0.5 it feeds the ViT
      what the reference code's ViT saw).
    * ``habitat``: habitat-sim over MP3D ``.glb`` scenes; options ``scenes_dir`` (holding
      ``<scan>/<scan>.glb``), ``size`` as above.
    * ``none``: no panoramas (returns None), for agents fed from a feature file (HAMT/DUET HDF5): the
      real R2R annotations and graphs then need neither Matterport3D images nor a simulator.
    """
    return SOURCES.get(name)(world_dir, dict(options or {}))


def _open_world(world_dir, options: dict):
    from .world.store import PanoramaStore

    return PanoramaStore(world_dir)


def _open_mattersim(world_dir, options: dict):
    import os

    from .errors import DataError

    size = int(options.get("size", 224))
    try:
        import MatterSim  # type: ignore[import-not-found]
    except ImportError as exc:
        raise DataError("--source mattersim needs the MatterSim Python module (build Matterport3DSimulator "
                        "and put its build dir on PYTHONPATH)") from exc
    mp3d = options.get("mp3d_dir") or os.environ.get("MATTERPORT_DATA_DIR")
    if not mp3d:
        raise DataError("--source mattersim needs --source-option mp3d_dir=DIR (or $MATTERPORT_DATA_DIR)")
    sim = MatterSim.Simulator()
    sim.setNavGraphPath(str(Path(world_dir) / "connectivity"))
    sim.setDatasetPath(str(mp3d))
    sim.setCameraResolution(int(options.get("width", 640)), int(options.get("height", 480)))
    sim.setCameraVFOV(math.radians(60.0))
    sim.setDiscretizedViewingAngles(True)
    sim.setDepthEnabled(False)
    sim.setRenderingEnabled(True)
    sim.setBatchSize(1)
    sim.initialize()
    return ResizedPanoramas(MatterSimPanoramas(sim), size, options.get("resize", "squash"))


def _open_habitat(world_dir, options: dict):
    from .errors import DataError

    size = int(options.get("size", 224))
    try:
        import habitat_sim  # type: ignore[import-not-found]  # noqa: F401
    except ImportError as exc:
        raise DataError("--source habitat needs habitat-sim (conda install habitat-sim)") from exc
    scenes = options.get("scenes_dir")
    if not scenes:
        raise DataError("--source habitat needs --source-option scenes_dir=DIR (holding <scan>/<scan>.glb)")
    return ResizedPanoramas(HabitatGraphPanoramas(Path(world_dir) / "connectivity",
                                                  lambda scan: _habitat_sim(scenes, scan, size)), size,
                            options.get("resize", "squash"))


#: ``avln eval --source NAME``: where panoramas come from (name -> opener(world_dir, options));
#: ``none``: no pixels, only agents that read precomputed features (``avln eval --features``)
SOURCES: Registry = Registry("panorama source", {"world": _open_world, "mattersim": _open_mattersim,
                                                 "habitat": _open_habitat, "none": lambda world_dir, options: None})


#: how :class:`ResizedPanoramas` makes a square view: ``squash`` (the whole view resized to the square,
#: bilinear) or ``crop`` (HAMT's end-to-end ViT transform: shorter side to size / 0.9, bicubic, then the
#: centre size x size crop; on its 248 x 330 renders that keeps about 55 x 55 of the 75 x 60 degrees)
RESIZE_MODES = Registry.of_names("resize mode", ("squash", "crop"))
CROP_PCT = 0.9


class ResizedPanoramas:
    """A source's views as ``size`` x ``size`` squares (:data:`RESIZE_MODES`): ``squash`` resizes the whole
    view (bilinear, antialiased); ``crop`` follows the reference HAMT's transform (shorter side to
    ``size / 0.9``, bicubic, centre crop)."""

    def __init__(self, source, size: int, mode: str = "squash"):
        RESIZE_MODES.check(mode)
        self.source, self.size, self.mode = source, int(size), mode

    def panorama(self, scan: str, viewpoint: str) -> np.ndarray:
        views = np.asarray(self.source.panorama(scan, viewpoint))
        return resize_views(views, self.size, self.mode)


def resize_views(views: np.ndarray, size: int, mode: str = "squash") -> np.ndarray:
    """uint8 (N, H, W, 3) views as (N, size, size, 3) (see :class:`ResizedPanoramas`)."""
    import torch

    if views.shape[1:3] == (size, size):
        return views
    x = torch.from_numpy(np.ascontiguousarray(views)).permute(0, 3, 1, 2).float()
    if mode == "crop":
        h, w = x.shape[-2:]
        short = int(math.floor(size / CROP_PCT))  # 224 / 0.9 -> 248
        nh, nw = (short, int(short * w / h)) if h <= w else (int(short * h / w), short)
        if (nh, nw) != (h, w):
            x = torch.nn.functional.interpolate(x, size=(nh, nw), mode="bicubic", antialias=True, align_corners=False)
        top, left = int(round((nh - size) / 2.0)), int(round((nw - size) / 2.0))
        y = x[..., top : top + size, left : left + size]
    else:
        y = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True,
                                            align_corners=False)
    return y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


class HabitatGraphPanoramas:
    """``panorama(scan, viewpoint)`` over :class:`HabitatPanoramas`: places the agent on the floor below the
    viewpoint's camera (connectivity pose minus its height), one simulator per scan (``make_sim(scan)``)."""

    def __init__(self, connectivity_dir, make_sim):
        self.connectivity_dir, self.make_sim = connectivity_dir, make_sim
        self._scan: str | None = None
        self._panos: HabitatPanoramas | None = None

    def panorama(self, scan: str, viewpoint: str) -> np.ndarray:
        if scan != self._scan:
            if self._panos is not None and hasattr(self._panos.sim, "close"):
                self._panos.sim.close()
            self._panos = HabitatPanoramas(self.make_sim(scan), connectivity_dir=self.connectivity_dir)
            self._scan = scan
        return self._panos.panorama(scan, viewpoint)


def _habitat_sim(scenes_dir, scan: str, size: int):  # tests/test_sources.py runs it on a fake habitat_sim
    import habitat_sim  # type: ignore[import-not-found]

    from .geometry import CAMERA_VFOV

    backend = habitat_sim.SimulatorConfiguration()
    backend.scene_id = str(Path(scenes_dir) / scan / f"{scan}.glb")
    sensor = habitat_sim.CameraSensorSpec()
    sensor.uuid, sensor.sensor_type = "rgb", habitat_sim.SensorType.COLOR
    sensor.resolution = [size, size]
    sensor.hfov = math.degrees(CAMERA_VFOV)  # square views: horizontal = vertical field of view
    agent = habitat_sim.agent.AgentConfiguration(sensor_specifications=[sensor])
    return habitat_sim.Simulator(habitat_sim.Configuration(backend, [agent]))
