"""The MatterSim adapter walks the 36 views in avln's order (checked against a fake discretized simulator)."""

import math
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
