"""Which per-view label entries become pretraining heads: numeric per-view arrays do, anything numpy cannot
make an array of is skipped, and an error inside a label value is not mistaken for "not an array"."""

import numpy as np
import pytest

from avln.agent.data import infer_label_specs
from avln.geometry import NUM_VIEWS


def _sample(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "room": rng.integers(-1, 4, NUM_VIEWS),  # class ids, -1 = unlabelled
        "depth": rng.uniform(0.5, 5.0, NUM_VIEWS).astype(np.float32),
        # per-view lists of different lengths: no array, so no head (numpy raises ValueError for these)
        "object_names": [["sofa"] * (i % 3) for i in range(NUM_VIEWS)],
        "scan": "house00",  # not per view
    }


def test_ragged_and_non_view_entries_are_skipped():
    specs = infer_label_specs([_sample(0), _sample(1)])
    assert [(s.name, s.kind) for s in specs] == [("depth", "scalar"), ("room", "class")]


def test_an_error_inside_a_label_value_propagates():
    class Broken:
        def __array__(self, dtype=None, copy=None):
            raise RuntimeError("label store read failed")

    samples = [_sample(0), {**_sample(1), "depth": Broken()}]
    with pytest.raises(RuntimeError, match="label store read failed"):
        infer_label_specs(samples)
