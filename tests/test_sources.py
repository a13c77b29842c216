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

    def newEpisode(self, scan, vp, heading, elevation):
        if self.batched != isinstance(scan, list):
            raise TypeError("wrong API flavour")
        heading = heading[0] if self.batched else heading
        elevation = elevation[0] if self.batched else elevation
        self.heading_step = int(round(heading / math.radians(30))) % 12
        self.row = int(round(elevation / math.radians(30))) + 1

    def makeAction(self, index, heading, elevation):
        if self.batched != isinstance(index, list):
            raise TypeError("wrong API flavour")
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
    pano = MatterSimPanoramas(FakeDiscretizedSim(batched)).panorama("scan", "vp")
    assert pano.shape == (NUM_VIEWS, 4, 6, 3) and pano.dtype == np.uint8
    assert pano[:, 0, 0, 2].tolist() == list(range(36))  # BGR -> RGB: index now in the last channel
    assert (pano[..., 0] == 0).all()


def test_mattersim_without_discretized_views_is_refused():
    class Continuous(FakeDiscretizedSim):
        def getState(self):
            s = super().getState()
            s[0].viewIndex = 0
            return s

    with pytest.raises(RuntimeError, match="discretized"):
        MatterSimPanoramas(Continuous(True)).panorama("scan", "vp")
