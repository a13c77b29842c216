"""NaN / Inf at the encoder's input or output is counted per panorama, per episode and per run, and
reported (the run's ``nonfinite_views`` and one warning line), never passed on silently into SR."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from avln.encoder import AdaptiveConfig, AdaptivePanoramaEncoder, BankEntry
from avln.episodes import FeatureObserver, nonfinite_views
from avln.mechanisms.kext import KExtConfig
from avln.models.vit import preprocess, vit_tiny


def _images(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (36, 32, 32, 3), dtype=np.uint8)


def _nan_views(views):
    def pre(images):
        x = preprocess(images)
        # which rows hold the poisoned views: the encoder passes only the views it encodes, in view order
        for row in views:
            if row < len(x):
                x[row, 0, 0, 0] = float("nan")
        return x
    return pre


def test_clean_panorama_counts_nothing():
    enc = AdaptivePanoramaEncoder(vit_tiny(img_size=32).eval())
    res = enc.encode(_images(), [3, 14])
    assert res.nonfinite_inputs == 0 and res.nonfinite_outputs == 0


def test_nan_input_views_are_counted_at_input_and_output():
    enc = AdaptivePanoramaEncoder(vit_tiny(img_size=32).eval(), preprocess=_nan_views([0, 5]))
    res = enc.encode(_images(), [3, 14])
    assert res.nonfinite_inputs == 2
    # a NaN pixel spreads through attention to the whole view, and to no other view
    assert res.nonfinite_outputs == 2
    bad = np.flatnonzero(~torch.isfinite(res.features).all(1).numpy())
    assert list(bad) == [0, 5]
    # k-extension masks what it does not encode: the poisoned rows are now other views' (kept ones only)
    kext = AdaptivePanoramaEncoder(vit_tiny(img_size=32).eval(), AdaptiveConfig(kext=KExtConfig(1)),
                                   preprocess=_nan_views([0]))
    res = kext.encode(_images(), [14])
    assert res.nonfinite_inputs == 1 and res.nonfinite_outputs == 1
    assert not torch.isfinite(res.features[13]).all()  # the first kept view (13, 14, 15) is row 0


def test_a_bank_with_inf_rows_counts_outputs():
    vit = vit_tiny(img_size=32).eval()
    feats = torch.zeros(36, vit.depth, vit.embed_dim)
    feats[7, -1, 3] = float("inf")
    entry = BankEntry(feats, torch.zeros(36, vit.depth))
    res = AdaptivePanoramaEncoder(vit).encode(_images(), [7], bank=entry)
    assert res.nonfinite_inputs == 0 and res.nonfinite_outputs == 1


def test_feature_file_rows_count_as_outputs():
    feats = np.zeros((36, 8), np.float32)
    feats[[2, 9, 9], [0, 1, 2]] = [np.nan, np.inf, -np.inf]
    assert nonfinite_views(feats) == 2
    obs = FeatureObserver(lambda scan, vp: feats)

    class _Ep:
        start = type("S", (), {"scan": "s"})()
        viewpoint = "v"

    _, cost = obs.observe(_Ep())
    assert cost.nonfinite_outputs == 2 and cost.nonfinite_inputs == 0


def test_a_run_reports_its_nonfinite_views_and_warns(tiny_world, tiny_checkpoint, capsys):
    pytest.importorskip("mujoco")
    from avln.evaluation import EvalConfig, Evaluator, MethodParams

    ev = Evaluator(EvalConfig(str(tiny_world), split="val_unseen", methods=("base",), limit=2,
                              checkpoint=str(tiny_checkpoint)), progress=False)
    clean, _ = ev.evaluate("base", MethodParams(), online=True)
    assert clean["nonfinite_views"] == {"inputs": 0, "outputs": 0}
    assert "NaN" not in capsys.readouterr().err
    poisoned = copy.copy(ev)
    poisoned.bank = None
    poisoned.bundle = dataclasses.replace(ev.bundle, preprocess=_nan_views([0]))
    summary, records = poisoned.evaluate("base", MethodParams(), online=True)
    steps = sum(r.panoramas for r in records)
    assert summary["nonfinite_views"]["inputs"] == steps  # one poisoned view per panorama
    assert summary["nonfinite_views"]["outputs"] == steps
    assert sum(r.nonfinite_inputs for r in records) == steps
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "NaN/Inf" in err


def test_exit_check_macs_count_the_checks_the_vit_makes(monkeypatch):
    """The encoder prices exactly the similarity checks the budgeted batch runs: views that may exit
    (threshold < 1), after each block from min_layers until they leave; navigable views are never checked."""
    from avln.mechanisms.early_exit import ExitConfig
    from avln.models.vit import VisionTransformer

    vit = vit_tiny(img_size=32).eval()
    checked = []
    original = VisionTransformer._exit_check

    def counting(self, new, old, movable, *args, **kwargs):
        checked.append(int(movable))
        return original(self, new, old, movable, *args, **kwargs)

    monkeypatch.setattr(VisionTransformer, "_exit_check", counting)
    for aggressiveness, min_layers in ((0.02, 1), (0.2, 3), (9e-4, 1)):
        enc = AdaptivePanoramaEncoder(vit, AdaptiveConfig(kext=KExtConfig(3), exit=ExitConfig(
            aggressiveness=aggressiveness, min_layers=min_layers)))
        checked.clear()
        res = enc.encode(_images(1), [3, 14, 27])
        # the overhead is the exit checks alone here (no cache)
        assert res.overhead_macs == sum(checked) * enc.cost.exit_check_macs(), (aggressiveness, min_layers)
