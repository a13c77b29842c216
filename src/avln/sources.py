"""Panorama sources for real simulators: the 36 views in avln's order, from MatterSim or Habitat.

The embedded world stores its panoramas on disk; users with Matterport3D data get theirs from the
simulator. Both adapters produce uint8 (36, H, W, 3) arrays in the view order of ``avln.geometry``
(index = row * 12 + heading step, rows -30/0/+30 degrees), which is what HAMT's feature extraction walks
through, so ``AdaptivePanoramaEncoder.encode(source.panorama(scan, vp), navigable)`` works unchanged.
Neither simulator is a dependency: the adapters take an already-built simulator object.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .geometry import ELEVATIONS, NUM_HEADINGS, NUM_VIEWS, view_elevation, view_heading


class MatterSimPanoramas:
    """36-view panoramas from a MatterSim ``Simulator`` (built by the caller, e.g. 640x480, VFOV 60,
    ``setDiscretizedViewingAngles(True)``, ``setDepthEnabled(False)``, ``initialize()``).

    Walks the views as HAMT's precompute script does: start at heading 0, elevation -30 degrees, turn
    right 30 degrees per view, and look up one row every 12 views.
    """

    def __init__(self, sim: Any, rgb_order: str = "bgr"):
        self.sim = sim
        self.rgb_order = rgb_order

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

    # MatterSim >= 0.2 takes and returns lists (batched API); older versions take scalars.
    def _new_episode(self, scan: str, vp: str, heading: float, elevation: float) -> None:
        try:
            self.sim.newEpisode([scan], [vp], [heading], [elevation])
        except TypeError:
            self.sim.newEpisode(scan, vp, heading, elevation)

    def _act(self, heading: float, elevation: float) -> None:
        try:
            self.sim.makeAction([0], [heading], [elevation])
        except TypeError:
            self.sim.makeAction(0, heading, elevation)

    def _state(self):
        state = self.sim.getState()
        return state[0] if isinstance(state, (list, tuple)) else state


class HabitatPanoramas:
    """36-view panoramas from a habitat-sim ``Simulator`` with one RGB camera sensor (hfov matching a
    VFOV of 60 degrees at your aspect ratio). The agent is placed at the viewpoint's camera position and
    the camera rotated to each view's heading/elevation; Habitat is y-up with -z forward, so the
    Matterport (x, y, z) z-up position maps to (x, z, -y) and a clockwise heading h to a yaw of -h.
    """

    def __init__(self, sim: Any, sensor: str = "rgb", agent_id: int = 0):
        self.sim, self.sensor, self.agent_id = sim, sensor, agent_id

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

