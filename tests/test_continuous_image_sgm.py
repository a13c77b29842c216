"""The image subgoal module (Sim2Sim's base): inputs from all 36 views, initialisation from the scan-only
module, and the shipped checkpoint (its image branch matters; it reproduces its recorded numbers)."""

import math

import numpy as np
import pytest
import torch

from avln.continuous.image_sgm import (ALL_ROWS, DEFAULT_IMAGE_SGM, ImageSGM, init_from_scan, load_image_sgm,
                                       per_pose_numbers, probe_samples)
from avln.continuous.sgm import SGMConfig, SubgoalUNet, sector_features, sector_views
from avln.continuous.sgm_data import SGMSamples
from avln.geometry import view_index
from avln.models.resnet import ResNet, ResNetConfig

SMALL = (4, 4, 4, 4, 4)


def test_sector_input_concatenates_the_three_rows_of_each_heading():
    feats = torch.arange(36 * 2, dtype=torch.float32).reshape(36, 2)
    sec = sector_features(feats, math.radians(90), rows=ALL_ROWS)
    assert sec.shape == (6, 48)
    # the sector straight ahead (bin 24) of an agent facing 90 degrees is heading step 3, in rows 0, 1, 2
    assert sector_views(math.radians(90))[24] == 3
    for r in ALL_ROWS:
        assert torch.equal(sec[2 * r: 2 * r + 2, 24], feats[view_index(r, 3)])
    assert torch.equal(sector_features(feats, 0.0), sector_features(feats, 0.0, rows=(1,)))  # the old default


def test_initialised_from_the_scan_module_it_predicts_what_the_scan_module_predicts():
    torch.manual_seed(0)
    scan = SubgoalUNet(SGMConfig(widths=SMALL)).eval()
    img = init_from_scan(scan, SGMConfig(widths=SMALL, image_dim=6, image_rows=ALL_ROWS)).eval()
    grid = torch.rand(2, 4, 24, 48)
    with torch.no_grad():
        torch.testing.assert_close(img(grid, torch.randn(2, 6, 48)), scan(grid))
    with pytest.raises(ValueError):
        init_from_scan(scan, SGMConfig(widths=(4, 4, 4, 4, 8), image_dim=6))


def test_view_features_resize_to_the_cnn_and_describe_costs():
    torch.manual_seed(0)
    cnn = ResNet(ResNetConfig("basic", (1, 1, 1, 1), 8)).eval()
    unet = SubgoalUNet(SGMConfig(widths=SMALL, image_dim=3 * cnn.feature_dim, image_rows=ALL_ROWS))
    m = ImageSGM(unet, cnn, (32, 32))
    images = np.random.default_rng(0).integers(0, 256, (36, 112, 112, 3), dtype=np.uint8)
    f = m.view_features(images)
    assert f.shape == (36, cnn.feature_dim)
    assert m.macs_per_decision() > 36 * cnn.macs(32, 32) and m.r152_macs_per_decision() > 36 * 10e9
    with pytest.raises(ValueError, match="image_dim"):
        ImageSGM(SubgoalUNet(SGMConfig(widths=SMALL, image_dim=5)), cnn)


@pytest.fixture(scope="module")
def shipped():
    if not DEFAULT_IMAGE_SGM.is_file():
        pytest.skip("no shipped image SGM")
    return load_image_sgm(DEFAULT_IMAGE_SGM)


def test_shipped_checkpoint_reproduces_its_recorded_numbers(shipped):
    """Its probe poses (held-out houses, inputs stored in the checkpoint): the same per-pose Sinkhorn
    divergence and 1 m matches as when it was trained; its recorded metrics beat chance and say what ran."""
    probe = shipped.extra["probe"]
    got = per_pose_numbers(shipped.unet, probe_samples(probe))
    np.testing.assert_allclose(got["sinkhorn"], probe["sinkhorn"], rtol=1e-4, atol=1e-5)
    assert got["counts"] == probe["counts"]
    ex = shipped.extra
    assert ex["poses"] >= 100 and 0 < ex["val_loss"] < 2 and ex["precision@1m"] > 0.5 and ex["recall@1m"] > 0.4
    assert set(ex["scan_only_same_poses"]) >= {"val_loss", "precision@1m", "recall@1m"}


def test_image_branch_changes_the_predictions(shipped):
    """Not a no-op: other view features (shuffled between the probe poses, or all zero) move the predicted
    distribution, and the module no longer predicts what the scan-only module it started from predicts."""
    from avln.continuous.sgm import load_sgm
    from avln.continuous.train_sgm import DEFAULT_CHECKPOINT, predict

    data = probe_samples(shipped.extra["probe"])
    p = predict(shipped.unet, data)
    shuffled = SGMSamples(data.grids, data.cells, data.polar, np.roll(data.views, 1, axis=0), data.headings)
    zeros = SGMSamples(data.grids, data.cells, data.polar, np.zeros_like(data.views), data.headings)
    tv = lambda a, b: 0.5 * np.abs(a - b).sum(1)  # total variation per pose
    assert tv(p, predict(shipped.unet, shuffled)).mean() > 0.05
    assert tv(p, predict(shipped.unet, zeros)).mean() > 0.05
    assert tv(p, predict(load_sgm(DEFAULT_CHECKPOINT), data.grids)).mean() > 0.05
