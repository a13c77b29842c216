"""The MatterSim adapter walks the 36 views in avln's order (checked against a fake discretized simulator)."""

import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from avln.geometry import NUM_VIEWS
from avln.sources import MatterSimPanoramas


class FakeDiscretizedSim:
    """MatterSim's discretized-view semantics: each makeAction moves one 30-degree step by the sign of its
    heading / elevation arguments; views are labelled so the test can read back which one was rendered."""

    def __init__(self, batched: bool):
        self.batched = batched
        self.heading_step = self.row = 0
        self.calls = {"newEpisode": 0, "makeAction": 0}

    def _check_flavour(self, method: str, first) -> None:
        """What pybind11 raises for arguments of the other API's types (before the C++ code runs)."""
        self.calls[method] += 1
        if self.batched != isinstance(first, list):
            raise TypeError(f"{method}(): incompatible function arguments. The following argument types are "
                            f"supported:\n    1. (self: MatterSim.Simulator, ...) -> None\n\nInvoked with: {first!r}")

    def newEpisode(self, scan, vp, heading, elevation):
        self._check_flavour("newEpisode", scan)
        heading = heading[0] if self.batched else heading
        elevation = elevation[0] if self.batched else elevation
        self.heading_step = int(round(heading / math.radians(30))) % 12
        self.row = int(round(elevation / math.radians(30))) + 1

    def makeAction(self, index, heading, elevation):
        self._check_flavour("makeAction", index)
        h = heading[0] if self.batched else heading
        e = elevation[0] if self.batched else elevation
        self.heading_step = (self.heading_step + int(np.sign(h))) % 12
        self.row = min(2, max(0, self.row + int(np.sign(e))))

    def getState(self):
        ix = self.row * 12 + self.heading_step
        bgr = np.zeros((4, 6, 3), np.uint8)
        bgr[..., 0] = ix  # blue channel carries the index (MatterSim returns BGR)
        state = SimpleNamespace(viewIndex=ix, rgb=bgr)
        return [state] if self.batched else state


@pytest.mark.parametrize("batched", [True, False])
def test_mattersim_panorama_order_and_channels(batched):
    sim = FakeDiscretizedSim(batched)
    source = MatterSimPanoramas(sim)
    pano = source.panorama("scan", "vp")
    assert pano.shape == (NUM_VIEWS, 4, 6, 3) and pano.dtype == np.uint8
    assert pano[:, 0, 0, 2].tolist() == list(range(36))  # BGR -> RGB: index now in the last channel
    assert (pano[..., 0] == 0).all()
    assert source.batched is batched
    # the API is found once, by the first newEpisode (the scalar sim refuses the batched call first):
    # no call is ever retried after that
    assert sim.calls == {"newEpisode": 1 if batched else 2, "makeAction": NUM_VIEWS - 1}
    assert np.array_equal(source.panorama("scan", "vp"), pano)
    assert sim.calls == {"newEpisode": 2 if batched else 3, "makeAction": 2 * (NUM_VIEWS - 1)}


@pytest.mark.parametrize("batched", [True, False])
def test_mattersim_errors_of_the_simulator_itself_propagate(batched):
    """A TypeError raised inside the simulator is not taken for the other API and retried."""

    class Broken(FakeDiscretizedSim):
        def __init__(self, batched, where):
            super().__init__(batched)
            self.where = where

        def newEpisode(self, scan, vp, heading, elevation):
            super().newEpisode(scan, vp, heading, elevation)
            if self.where == "newEpisode":
                raise TypeError("unsupported operand type(s) for +: 'float' and 'NoneType'")

        def makeAction(self, index, heading, elevation):
            super().makeAction(index, heading, elevation)
            if self.where == "makeAction" and self.calls["makeAction"] == 5:
                raise TypeError("unsupported operand type(s) for +: 'float' and 'NoneType'")

    for where in ("newEpisode", "makeAction"):
        sim = Broken(batched, where)
        with pytest.raises(TypeError, match="unsupported operand"):
            MatterSimPanoramas(sim).panorama("scan", "vp")
        # raised once and not retried with the other API's arguments
        assert sim.calls == ({"newEpisode": 1 if batched else 2, "makeAction": 0} if where == "newEpisode"
                             else {"newEpisode": 1 if batched else 2, "makeAction": 5})


def test_mattersim_without_discretized_views_is_refused():
    class Continuous(FakeDiscretizedSim):
        def getState(self):
            s = super().getState()
            s[0].viewIndex = 0
            return s

    with pytest.raises(RuntimeError, match="discretized"):
        MatterSimPanoramas(Continuous(True)).panorama("scan", "vp")


def test_habitat_graph_panoramas_stand_on_the_floor_below_each_viewpoint(tmp_path, monkeypatch):
    """``HabitatGraphPanoramas.panorama(scan, vp)``: the agent stands at the viewpoint's camera position minus
    its height, in habitat's y-up frame (x, z, -y), turned through the 36 views; one simulator per scan."""
    import json
    import types

    from avln.geometry import view_elevation, view_heading
    from avln.sources import HabitatGraphPanoramas

    class Quat:
        def __init__(self, rv):
            self.rv = tuple(rv)

        def __mul__(self, other):
            return ("yaw", self.rv[1], "pitch", other.rv[0])

    monkeypatch.setitem(sys.modules, "quaternion", types.SimpleNamespace(from_rotation_vector=Quat))

    class Agent:
        def __init__(self):
            self.states = []

        def get_state(self):
            return types.SimpleNamespace(position=None, rotation=None, sensor_states=None)

        def set_state(self, state, reset_sensors=True, infer_sensor_states=True):
            self.states.append((tuple(state.position), state.rotation))

    class Sim:
        def __init__(self, scan):
            self.scan, self.agent, self.closed = scan, Agent(), False

        def get_agent(self, i):
            return self.agent

        def get_sensor_observations(self):
            return {"rgb": np.full((8, 8, 4), len(self.agent.states), np.uint8)}

        def close(self):
            self.closed = True

    conn = tmp_path / "connectivity"
    conn.mkdir()
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 1.6)
    other = np.eye(4)
    other[:3, 3] = (3.0, 2.0, 1.6)
    items = [{"image_id": n, "pose": p.reshape(-1).tolist(), "included": True, "visible": [True, True],
              "unobstructed": [i != j for j in range(2)], "height": 1.5} for i, (n, p) in enumerate([("a", pose), ("b", other)])]
    (conn / "s1_connectivity.json").write_text(json.dumps(items))
    (conn / "s2_connectivity.json").write_text(json.dumps(items))
    sims = []
    src = HabitatGraphPanoramas(conn, lambda scan: sims.append(Sim(scan)) or sims[-1])
    pano = src.panorama("s1", "a")
    assert pano.shape == (36, 8, 8, 3) and pano.dtype == np.uint8
    assert [int(pano[i, 0, 0, 0]) for i in (0, 35)] == [1, 36]  # one observation per view, in view order
    for p, _ in sims[0].agent.states:  # floor z = 1.6 - 1.5, in habitat's (x, z, -y)
        assert p == pytest.approx((1.0, 0.1, -2.0))
    for ix, (_, rot) in enumerate(sims[0].agent.states):
        assert rot == ("yaw", pytest.approx(-view_heading(ix)), "pitch", pytest.approx(view_elevation(ix)))
    src.panorama("s1", "b")
    assert len(sims) == 1  # same scan, same simulator
    src.panorama("s2", "a")
    assert len(sims) == 2 and sims[0].closed and sims[1].scan == "s2"
